//! Pictures of maps people would rather look at than read: depth, confidence
//! and error maps as colour PNGs, and line plots ([`plot`]).

pub mod plot;

use crate::error::{MvsError, Result};
use crate::io::image::write_rgb8;
use std::path::Path;
use tensor::Tensor;

/// Control points of the colour ramp (dark blue → cyan → green → yellow →
/// red), evenly spaced on `[0, 1]`. Perceptually ordered enough to read depth.
const RAMP: [[f32; 3]; 6] = [
    [0.19, 0.07, 0.23],
    [0.16, 0.47, 0.93],
    [0.10, 0.83, 0.69],
    [0.58, 0.96, 0.22],
    [0.98, 0.73, 0.21],
    [0.80, 0.16, 0.05],
];

/// The ramp colour of `t ∈ [0, 1]` (clamped), linearly interpolated.
pub fn ramp_colour(t: f32) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (RAMP.len() - 1) as f32;
    let i = (x.floor() as usize).min(RAMP.len() - 2);
    let f = x - i as f32;
    let mut rgb = [0u8; 3];
    for (c, out) in rgb.iter_mut().enumerate() {
        let v = RAMP[i][c] * (1.0 - f) + RAMP[i + 1][c] * f;
        *out = (v * 255.0).round() as u8;
    }
    rgb
}

/// An 8-bit RGB picture, row-major `height · width · 3` bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

impl Picture {
    /// Writes the picture as PNG (atomically).
    pub fn write_png(&self, path: &Path) -> Result<()> {
        write_rgb8(path, self.height, self.width, &self.rgb)
    }

    /// A `[3, h, w]` image in `[0, 1]` as a picture (values clamped).
    pub fn from_image(image: &Tensor) -> Result<Picture> {
        let &[3, h, w] = image.shape() else {
            return Err(MvsError::invalid(
                "image",
                format!("expected [3, h, w], got {:?}", image.shape()),
            ));
        };
        let plane = h * w;
        let mut rgb = vec![0u8; plane * 3];
        for i in 0..plane {
            for c in 0..3 {
                rgb[3 * i + c] = (image.data()[c * plane + i].clamp(0.0, 1.0) * 255.0) as u8;
            }
        }
        Ok(Picture {
            height: h,
            width: w,
            rgb,
        })
    }

    /// Pictures of equal height side by side, separated by `gap` white columns.
    pub fn side_by_side(pictures: &[Picture], gap: usize) -> Result<Picture> {
        let height = pictures.first().map_or(0, |p| p.height);
        if pictures.is_empty() || pictures.iter().any(|p| p.height != height) {
            return Err(MvsError::invalid(
                "pictures",
                "need at least one picture, all of the same height",
            ));
        }
        let width = pictures.iter().map(|p| p.width).sum::<usize>() + gap * (pictures.len() - 1);
        let mut rgb = vec![255u8; height * width * 3];
        for y in 0..height {
            let mut x0 = 0;
            for p in pictures {
                let src = &p.rgb[3 * y * p.width..3 * (y + 1) * p.width];
                let start = 3 * (y * width + x0);
                rgb[start..start + src.len()].copy_from_slice(src);
                x0 += p.width + gap;
            }
        }
        Ok(Picture { height, width, rgb })
    }
}

/// Writes a `[h, w]` (or `[1, h, w]`) map as a colour PNG (see [`colour_map`]).
pub fn write_map_png(
    path: &Path,
    map: &Tensor,
    lo: f32,
    hi: f32,
    valid: Option<&Tensor>,
) -> Result<()> {
    colour_map(map, lo, hi, valid)?.write_png(path)
}

/// A `[h, w]` (or `[1, h, w]`) map in colour, mapping `lo` to the cold end
/// and `hi` to the hot end. Pixels where `valid` is given and `≤ 0.5`, or
/// whose value is not finite, are black.
pub fn colour_map(map: &Tensor, lo: f32, hi: f32, valid: Option<&Tensor>) -> Result<Picture> {
    let (h, w) = match map.shape() {
        [h, w] | [1, h, w] => (*h, *w),
        s => {
            return Err(MvsError::invalid(
                "map",
                format!("expected [h, w] or [1, h, w], got {s:?}"),
            ))
        }
    };
    if let Some(v) = valid {
        if v.numel() != map.numel() {
            return Err(MvsError::invalid(
                "valid",
                format!("mask {:?} does not match map {:?}", v.shape(), map.shape()),
            ));
        }
    }
    // Written so that NaN bounds fail too.
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return Err(MvsError::invalid(
            "range",
            format!("need lo < hi, got {lo} .. {hi}"),
        ));
    }
    let mut rgb = vec![0u8; h * w * 3];
    for (i, &value) in map.data().iter().enumerate() {
        let shown = value.is_finite() && valid.is_none_or(|v| v.data()[i] > 0.5);
        if shown {
            rgb[3 * i..3 * i + 3].copy_from_slice(&ramp_colour((value - lo) / (hi - lo)));
        }
    }
    Ok(Picture {
        height: h,
        width: w,
        rgb,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_are_the_control_points() {
        assert_eq!(ramp_colour(0.0), [48, 18, 59]);
        assert_eq!(ramp_colour(1.0), [204, 41, 13]);
        assert_eq!(ramp_colour(-3.0), ramp_colour(0.0));
        assert_eq!(ramp_colour(f32::NAN), ramp_colour(0.0));
    }

    #[test]
    fn bad_shapes_and_ranges_are_errors() {
        let dir = std::env::temp_dir().join(format!("lamvs_viz_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let map = Tensor::zeros(&[2, 3, 4]);
        assert!(write_map_png(&dir.join("a.png"), &map, 0.0, 1.0, None).is_err());
        let map = Tensor::zeros(&[3, 4]);
        assert!(write_map_png(&dir.join("a.png"), &map, 1.0, 1.0, None).is_err());
        let mask = Tensor::zeros(&[2, 2]);
        assert!(write_map_png(&dir.join("a.png"), &map, 0.0, 1.0, Some(&mask)).is_err());
        write_map_png(&dir.join("ok.png"), &map, 0.0, 1.0, None).unwrap();
        let a = colour_map(&map, 0.0, 1.0, None).unwrap();
        let panel = Picture::side_by_side(&[a.clone(), a.clone()], 2).unwrap();
        assert_eq!((panel.height, panel.width), (3, 10));
        assert_eq!(&panel.rgb[3 * 4..3 * 6], &[255; 6]); // the gap, row 0
        assert_eq!(&panel.rgb[3 * 6..3 * 7], &a.rgb[..3]);
        let taller = colour_map(&Tensor::zeros(&[4, 4]), 0.0, 1.0, None).unwrap();
        assert!(Picture::side_by_side(&[a, taller], 2).is_err());
        assert!(dir.join("ok.png").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
