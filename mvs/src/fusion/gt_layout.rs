//! The per-view files of SPEC §8.4 made from a test-layout scene's ground
//! truth instead of the network: `depth_est` = GT depth (plus optional
//! Gaussian noise of known σ), every confidence = 1, the scene's cameras with
//! the zeroed depth line, the images as JPEG; and, as infer does, an
//! `infer.json` whose settings key names the noise and seed and each view's
//! completion marker last, so fusion and `eval depth` take these views as
//! one current run. Fusing them checks the filter
//! and the scores end to end with known answers (tests, `scripts/bench_fuse.sh`).

use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, write_cam};
use crate::io::image::{read_gray, read_rgb8, write_rgb8};
use crate::io::pair::read_pair;
use crate::io::pfm::{read_pfm, write_pfm};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tensor::Tensor;

use super::ViewFiles;
use crate::infer::outputs::{official_files, remove_marker, write_marker};

/// Settings of [`write_gt_as_inference`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtLayoutConfig {
    /// σ of the Gaussian added to every valid GT depth (scene units). Default 0.
    pub noise_sigma: f64,
    /// Seed of the noise (view `v` uses `seed ^ v`).
    pub seed: u64,
}

/// Writes `out_view_dir/{depth_est,confidence,cams,images}` for every view of
/// `scene_dir/pair.txt` from `scene_dir/depth_gt/{id:08}.pfm` (pixels whose
/// `_mask.png` value is ≤ 10, or whose depth is ≤ 0, get depth 0). Returns
/// the view ids written.
pub fn write_gt_as_inference(
    scene_dir: &Path,
    out_view_dir: &Path,
    config: GtLayoutConfig,
) -> Result<Vec<usize>> {
    let pair = read_pair(&scene_dir.join("pair.txt"))?;
    let mut ids: Vec<usize> = pair
        .entries
        .iter()
        .flat_map(|e| std::iter::once(e.ref_id).chain(e.source_ids()))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    // The manifest first (as infer writes it): readers take the views whose
    // markers carry its key.
    let key = format!(
        "gt-as-inference sigma={} seed={}",
        config.noise_sigma, config.seed
    );
    let manifest = serde_json::json!({
        "format": "lamvs gt-as-inference 1",
        "scene_dir": crate::io::path_text(scene_dir),
        "noise_sigma": config.noise_sigma,
        "seed": config.seed,
        "settings_key": key,
    });
    crate::io::write_atomic(
        &out_view_dir.join("infer.json"),
        format!("{manifest:#}\n").as_bytes(),
    )?;
    for &id in &ids {
        remove_marker(out_view_dir, id)?;
        let gt_path = scene_dir.join("depth_gt").join(format!("{id:08}.pfm"));
        let gt = read_pfm(&gt_path)?;
        let &[h, w] = gt.shape() else {
            return Err(MvsError::dataset(
                &gt_path,
                "expected a 1-channel depth map",
            ));
        };
        let mask_path = scene_dir.join("depth_gt").join(format!("{id:08}_mask.png"));
        let mask = if mask_path.is_file() {
            let m = read_gray(&mask_path)?;
            if (m.height, m.width) != (h, w) {
                return Err(MvsError::dataset(
                    &mask_path,
                    format!("expected {h} x {w}, got {} x {}", m.height, m.width),
                ));
            }
            m.data.iter().map(|&v| v > 10).collect()
        } else {
            vec![true; h * w]
        };
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ id as u64);
        let depth: Vec<f32> = gt
            .data()
            .iter()
            .zip(&mask)
            .map(|(&d, &ok)| {
                if !(ok && d > 0.0) {
                    return 0.0;
                }
                if config.noise_sigma == 0.0 {
                    return d;
                }
                let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
                let n = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
                (d as f64 + config.noise_sigma * n).max(0.0) as f32
            })
            .collect();
        let files = ViewFiles::new(out_view_dir, id);
        write_pfm(&files.depth, &Tensor::from_vec(&[h, w], depth)?)?;
        let ones = Tensor::from_vec(&[h, w], vec![1.0f32; h * w])?;
        for p in &files.conf {
            write_pfm(p, &ones)?;
        }
        let mut cam = read_cam(&scene_dir.join("cams").join(format!("{id:08}_cam.txt")))?;
        cam.depth = None;
        write_cam(&files.cam, &cam)?;
        let image = crate::data::test_layout::find_image(scene_dir, id)?;
        let (ih, iw, rgb) = read_rgb8(&image)?;
        if (ih, iw) != (h, w) {
            return Err(MvsError::dataset(
                &image,
                format!("expected {h} x {w} (the GT depth size), got {ih} x {iw}"),
            ));
        }
        write_rgb8(&files.image, h, w, &rgb)?;
        let names = official_files(id);
        let written = [0, 3, 4, 5, 6, 7]
            .iter()
            .map(|&i| {
                let p = out_view_dir.join(&names[i]);
                let len = std::fs::metadata(&p)
                    .map_err(|e| MvsError::io(&p, "reading the size of", e))?
                    .len();
                Ok((names[i].clone(), len))
            })
            .collect::<Result<Vec<_>>>()?;
        write_marker(out_view_dir, id, &key, &written, 0.0)?;
    }
    Ok(ids)
}
