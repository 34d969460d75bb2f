//! `lamvs audit --pictures`: what each step of the cascade holds, for the
//! reference view and one pixel — the pictures a learner needs to see the
//! hypothesis range narrow stage by stage.
//!
//! Per stage `s = 1, 2, 3` (pixel `(r, c)` of the input maps to
//! `(r / k, c / k)`, `k = 4, 2, 1`):
//! * `features_stage{s}.png`: every channel of the reference view's
//!   FeatureNet output at that level, each colour-mapped over its own range,
//!   tiled 8 per row;
//! * `cost_stage{s}.png`: the pairwise cost of each source view over the
//!   hypothesis depths at the pixel (x = depth), one colour per source, the
//!   ground-truth depth as a black vertical line when the input has one;
//! * `volume_stage{s}.png`: the view-preserved volume's channels (one per
//!   source), each the `D × w` slice along the pixel's row (rows = hypotheses
//!   near to far), stacked top to bottom, enlarged to at least 48 × 160 pixels;
//! * `prob_stage{s}.png`: the probability over the hypotheses at the pixel
//!   (x spans exactly the stage's hypothesis range), GT line as above;
//! * `depth_stage{s}.png`, `confidence_stage{s}.png`: the stage's maps
//!   (depth over the stage-1 hypothesis range, confidence over 0 … 1);
//!
//! and `prob_all_stages.png`: the three probability curves on one depth axis
//! (stage 1 blue, 2 green, 3 red), where the narrowing shows.

use std::path::{Path, PathBuf};

use tensor::Tensor;

use crate::data::Sample;
use crate::error::{MvsError, Result};
use crate::model::{Inputs, LamvsNet, Mode, STAGE_SCALE};
use crate::viz::plot::{plot, Series};
use crate::viz::{colour_map, Picture};

const SOURCE_COLOURS: [[u8; 3]; 6] = [
    [31, 100, 200],
    [30, 150, 60],
    [210, 40, 30],
    [240, 150, 0],
    [140, 50, 170],
    [0, 160, 170],
];
const STAGE_COLOURS: [[u8; 3]; 3] = [[31, 100, 200], [30, 150, 60], [210, 40, 30]];

/// Tiles pictures of equal size into rows of `per_row`, 2 px white gaps.
fn grid(tiles: &[Picture], per_row: usize) -> Result<Picture> {
    let Some(first) = tiles.first() else {
        return Err(MvsError::invalid("pictures", "nothing to tile"));
    };
    let (th, tw, gap) = (first.height, first.width, 2);
    let cols = per_row.min(tiles.len()).max(1);
    let rows = tiles.len().div_ceil(cols);
    let (height, width) = (rows * th + (rows - 1) * gap, cols * tw + (cols - 1) * gap);
    let mut rgb = vec![255u8; height * width * 3];
    for (i, t) in tiles.iter().enumerate() {
        if (t.height, t.width) != (th, tw) {
            return Err(MvsError::invalid("pictures", "tiles of different sizes"));
        }
        let (y0, x0) = ((i / cols) * (th + gap), (i % cols) * (tw + gap));
        for y in 0..th {
            let src = &t.rgb[3 * y * tw..3 * (y + 1) * tw];
            let at = 3 * ((y0 + y) * width + x0);
            rgb[at..at + src.len()].copy_from_slice(src);
        }
    }
    Ok(Picture { height, width, rgb })
}

/// Each pixel repeated `fy` times down and `fx` times across (nearest).
fn enlarge(p: Picture, fy: usize, fx: usize) -> Picture {
    if fy <= 1 && fx <= 1 {
        return p;
    }
    let (height, width) = (p.height * fy, p.width * fx);
    let mut rgb = Vec::with_capacity(height * width * 3);
    for y in 0..height {
        for x in 0..width {
            let at = 3 * ((y / fy) * p.width + x / fx);
            rgb.extend_from_slice(&p.rgb[at..at + 3]);
        }
    }
    Picture { height, width, rgb }
}

/// A `[h, w]` slice in colour over its own finite range.
fn auto_map(values: Vec<f32>, h: usize, w: usize) -> Result<Picture> {
    let finite = values.iter().copied().filter(|v| v.is_finite());
    let lo = finite.clone().fold(f32::INFINITY, f32::min);
    let hi = finite.fold(f32::NEG_INFINITY, f32::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    colour_map(&Tensor::from_vec(&[h, w], values)?, lo, hi, None)
}

/// A vertical line at `x` spanning the curves' y range.
fn vertical(x: f64, curves: &[Series], colour: [u8; 3]) -> Series {
    let ys = curves.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let lo = ys.clone().fold(f64::INFINITY, f64::min);
    let hi = ys.fold(f64::NEG_INFINITY, f64::max);
    Series {
        colour,
        points: vec![(x, lo), (x, hi)],
    }
}

/// Writes the pictures listed in the module docs into `dir`; returns the files.
/// `pixel` is in network-input pixels (default: the centre).
pub fn write_pictures(
    net: &mut LamvsNet,
    inputs: &Inputs,
    sample: Option<&Sample>,
    pixel: Option<(usize, usize)>,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    let (_, n, height, width) = inputs.dims()?;
    let (row, col) = pixel.unwrap_or((height / 2, width / 2));
    if row >= height || col >= width {
        return Err(MvsError::invalid(
            "pixel",
            format!("({row}, {col}) is outside the {height}x{width} input"),
        ));
    }
    std::fs::create_dir_all(dir)
        .map_err(|e| MvsError::io(dir, "creating the pictures folder", e))?;
    let out = autograd::no_grad(|| net.forward_with_intermediates(inputs, Mode::Eval))?;
    let Some(inter) = &out.intermediates else {
        return Err(MvsError::invalid(
            "pictures",
            "the run kept no intermediates",
        ));
    };
    let mut written = Vec::new();
    let mut save = |name: String, pic: Picture| -> Result<()> {
        let path = dir.join(name);
        pic.write_png(&path)?;
        written.push(path);
        Ok(())
    };
    let d_range = {
        let h1 = out.stages[0].hypotheses.data();
        let lo = h1.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = h1.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (lo, if hi > lo { hi } else { lo + 1.0 })
    };
    let mut all_probs = Vec::new();
    let mut gt_depth = None;
    for (s, stage) in out.stages.iter().enumerate() {
        let k = STAGE_SCALE[s];
        let (h, w) = (height / k, width / k);
        let (r, c) = (row / k, col / k);
        let gt = sample
            .and_then(|smp| smp.gt.as_ref())
            .map(|g| g.depth[s].data()[r * w + c])
            .filter(|d| *d > 0.0);
        if s == 2 {
            gt_depth = gt;
        }
        // Features of the reference view (batch element 0 = view 0 first).
        let f = &inter.features[s]; // [N·B, C, h, w]
        let ch = f.shape()[1];
        let plane = h * w;
        let tiles = (0..ch)
            .map(|i| auto_map(f.data()[i * plane..(i + 1) * plane].to_vec(), h, w))
            .collect::<Result<Vec<_>>>()?;
        save(format!("features_stage{}.png", s + 1), grid(&tiles, 8)?)?;
        // Hypotheses at the pixel, [1, D, h, w].
        let d = stage.hypotheses.shape()[1];
        let hyp: Vec<f64> = (0..d)
            .map(|i| stage.hypotheses.data()[i * plane + r * w + c] as f64)
            .collect();
        // The regulariser input [Q·B, C_in, D, h, w]: channel j = source j + 1's cost.
        let vol = &inter.cost[s];
        let cin = vol.shape()[1];
        let sources = (n - 1).min(cin);
        let vplane = d * plane;
        let curves: Vec<Series> = (0..sources)
            .map(|j| Series {
                colour: SOURCE_COLOURS[j % SOURCE_COLOURS.len()],
                points: (0..d)
                    .map(|i| {
                        (
                            hyp[i],
                            vol.data()[j * vplane + i * plane + r * w + c] as f64,
                        )
                    })
                    .collect(),
            })
            .collect();
        let mut series = curves;
        if let Some(g) = gt {
            let line = vertical(g as f64, &series, [0, 0, 0]);
            series.push(line);
        }
        save(
            format!("cost_stage{}.png", s + 1),
            plot(600, 240, &series, false),
        )?;
        // View-preserved volume: per channel the D × w slice along row r.
        let tiles = (0..cin)
            .map(|j| {
                let slice: Vec<f32> = (0..d)
                    .flat_map(|i| {
                        let at = j * vplane + i * plane + r * w;
                        vol.data()[at..at + w].to_vec()
                    })
                    .collect();
                // Small slices (few hypotheses, coarse stages) enlarged to be seen.
                Ok(enlarge(
                    auto_map(slice, d, w)?,
                    48usize.div_ceil(d),
                    160usize.div_ceil(w),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        save(format!("volume_stage{}.png", s + 1), grid(&tiles, 1)?)?;
        // Probability at the pixel over the stage's hypotheses.
        let prob = stage.prob_volume.value(); // [Q·B, D, h, w]
        let curve = Series {
            colour: STAGE_COLOURS[s],
            points: (0..d)
                .map(|i| (hyp[i], prob.data()[i * plane + r * w + c] as f64))
                .collect(),
        };
        let mut series = vec![Series {
            colour: curve.colour,
            points: curve.points.clone(),
        }];
        if let Some(g) = gt {
            let line = vertical(g as f64, &series, [0, 0, 0]);
            series.push(line);
        }
        save(
            format!("prob_stage{}.png", s + 1),
            plot(600, 240, &series, false),
        )?;
        all_probs.push(curve);
        save(
            format!("depth_stage{}.png", s + 1),
            colour_map(&stage.depth, d_range.0, d_range.1, None)?,
        )?;
        save(
            format!("confidence_stage{}.png", s + 1),
            colour_map(&stage.confidence, 0.0, 1.0, None)?,
        )?;
    }
    if let Some(g) = gt_depth {
        let line = vertical(g as f64, &all_probs, [0, 0, 0]);
        all_probs.push(line);
    }
    save(
        "prob_all_stages.png".into(),
        plot(900, 300, &all_probs, false),
    )?;
    Ok(written)
}

/// `true` if the picture has more than one colour (a blank one has one).
pub fn is_blank(p: &Picture) -> bool {
    p.rgb.chunks(3).all(|px| px == &p.rgb[..3])
}
