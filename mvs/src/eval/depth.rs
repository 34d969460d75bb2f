//! Depth maps against ground truth: mean absolute error and the share of
//! pixels with error above 2, 4 and 8, both in scene units (SPEC §6.2's
//! `thres2mm` … on DTU) and in hypothesis intervals (`interval'` of the
//! view's camera depth line, SPEC §8.2), per view and per scene (the mean
//! over views, as the training logs average per image).
//!
//! The estimate is at the network resolution `h × w`, the GT at the image
//! resolution `H × W`; since the test loader scales `K` by `w / W` and
//! `h / H` without a half-pixel shift, estimate pixel `(x, y)` looks along
//! the ray of GT pixel `(x · W / w, y · H / h)`, which is sampled at the
//! nearest GT pixel. Valid: GT mask > 10 (or GT depth > 0 without a mask).

use crate::error::{MvsError, Result};
use crate::io::image::read_gray;
use crate::io::pfm::read_pfm;
use crate::model::metrics::{depth_metrics, DepthMetrics};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use tensor::Tensor;

/// Errors of one view (or the mean over views).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthScores {
    pub valid_pixels: usize,
    /// In scene units.
    pub units: DepthMetrics,
    /// In hypothesis intervals (error / interval').
    pub intervals: DepthMetrics,
    pub interval: f64,
}

fn metrics_json(m: &DepthMetrics) -> Value {
    json!({"abs_error": m.abs_error, "thres2": m.thres2, "thres4": m.thres4, "thres8": m.thres8})
}

impl DepthScores {
    pub fn json(&self) -> Value {
        json!({
            "valid_pixels": self.valid_pixels,
            "interval": self.interval,
            "units": metrics_json(&self.units),
            "intervals": metrics_json(&self.intervals),
        })
    }
}

/// A GT depth map and its validity.
pub struct GroundTruthMap {
    pub height: usize,
    pub width: usize,
    pub depth: Vec<f32>,
    pub valid: Vec<bool>,
}

/// Where the GT of a view is: `dir/{id:08}.pfm` (+ `_mask.png`, test layout)
/// or DTU's `dir/depth_map_{id:04}.pfm` (+ `depth_visual_{id:04}.png`).
pub fn gt_files(dir: &Path, id: usize) -> Option<(PathBuf, Option<PathBuf>)> {
    let candidates = [
        (format!("{id:08}.pfm"), format!("{id:08}_mask.png")),
        (
            format!("depth_map_{id:04}.pfm"),
            format!("depth_visual_{id:04}.png"),
        ),
    ];
    candidates.into_iter().find_map(|(d, m)| {
        let d = dir.join(d);
        let m = dir.join(m);
        d.is_file().then(|| (d, m.is_file().then_some(m)))
    })
}

/// Reads a GT depth map and mask (> 10 valid; without a mask, depth > 0).
pub fn read_gt(depth: &Path, mask: Option<&Path>) -> Result<GroundTruthMap> {
    let t = read_pfm(depth)?;
    let &[h, w] = t.shape() else {
        return Err(MvsError::dataset(
            depth,
            format!("expected a 1-channel depth map, got {:?}", t.shape()),
        ));
    };
    let data = t.into_data();
    let valid = match mask {
        Some(m) => {
            let g = read_gray(m)?;
            if (g.height, g.width) != (h, w) {
                return Err(MvsError::dataset(
                    m,
                    format!(
                        "expected a {h} x {w} mask (the size of {}), got {} x {}",
                        depth.display(),
                        g.height,
                        g.width
                    ),
                ));
            }
            g.data
                .iter()
                .zip(&data)
                .map(|(&v, &d)| v > 10 && d > 0.0 && d.is_finite())
                .collect()
        }
        None => data.iter().map(|&d| d > 0.0 && d.is_finite()).collect(),
    };
    Ok(GroundTruthMap {
        height: h,
        width: w,
        depth: data,
        valid,
    })
}

/// Scores an `h × w` estimate against `gt`; returns the scores and the
/// per-pixel `|error|` map (NaN where not valid).
pub fn score_depth(
    estimate: &[f32],
    h: usize,
    w: usize,
    gt: &GroundTruthMap,
    interval: f64,
) -> Result<(DepthScores, Vec<f32>)> {
    if estimate.len() != h * w || h == 0 || w == 0 {
        return Err(MvsError::invalid(
            "estimate",
            format!("{} values for {h} x {w}", estimate.len()),
        ));
    }
    if !(interval > 0.0 && interval.is_finite()) {
        return Err(MvsError::invalid(
            "interval",
            format!("expected a positive interval, got {interval}"),
        ));
    }
    let mut gt_r = vec![0.0f32; h * w];
    let mut mask = vec![0.0f32; h * w];
    let mut error = vec![f32::NAN; h * w];
    for y in 0..h {
        let gy = ((y as f64 * gt.height as f64 / h as f64).round() as usize).min(gt.height - 1);
        for x in 0..w {
            let gx = ((x as f64 * gt.width as f64 / w as f64).round() as usize).min(gt.width - 1);
            let g = gy * gt.width + gx;
            let i = y * w + x;
            if gt.valid[g] && estimate[i].is_finite() {
                gt_r[i] = gt.depth[g];
                mask[i] = 1.0;
                error[i] = (estimate[i] - gt.depth[g]).abs();
            }
        }
    }
    let valid_pixels = mask.iter().filter(|&&m| m > 0.5).count();
    let t = |v: Vec<f32>| Tensor::from_vec(&[1, h, w], v);
    let est_t = t(estimate.to_vec())?;
    let gt_t = t(gt_r.clone())?;
    let mask_t = t(mask)?;
    let units = depth_metrics(&est_t, &gt_t, &mask_t)?;
    let inv = (1.0 / interval) as f32;
    let intervals = depth_metrics(
        &t(estimate.iter().map(|v| v * inv).collect())?,
        &t(gt_r.iter().map(|v| v * inv).collect())?,
        &mask_t,
    )?;
    Ok((
        DepthScores {
            valid_pixels,
            units,
            intervals,
            interval,
        },
        error,
    ))
}

/// The mean of per-view scores (each metric averaged over the views that
/// have valid pixels).
pub fn mean_scores(views: &[DepthScores]) -> Option<DepthScores> {
    let used: Vec<&DepthScores> = views.iter().filter(|v| v.valid_pixels > 0).collect();
    if used.is_empty() {
        return None;
    }
    let n = used.len() as f64;
    let avg = |f: &dyn Fn(&DepthScores) -> f64| used.iter().map(|v| f(v)).sum::<f64>() / n;
    let m = |f: &dyn Fn(&DepthScores) -> &DepthMetrics| DepthMetrics {
        abs_error: avg(&|v| f(v).abs_error),
        thres2: avg(&|v| f(v).thres2),
        thres4: avg(&|v| f(v).thres4),
        thres8: avg(&|v| f(v).thres8),
    };
    Some(DepthScores {
        valid_pixels: used.iter().map(|v| v.valid_pixels).sum(),
        units: m(&|v| &v.units),
        intervals: m(&|v| &v.intervals),
        interval: avg(&|v| v.interval),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_in_units_and_intervals() {
        let gt = GroundTruthMap {
            height: 2,
            width: 2,
            depth: vec![100.0, 100.0, 100.0, 0.0],
            valid: vec![true, true, true, false],
        };
        let est = [101.0, 103.0, 109.0, 5.0];
        let (s, err) = score_depth(&est, 2, 2, &gt, 2.0).unwrap();
        assert_eq!(s.valid_pixels, 3);
        assert!((s.units.abs_error - 13.0 / 3.0).abs() < 1e-9);
        assert!((s.units.thres2 - 2.0 / 3.0).abs() < 1e-9);
        assert!((s.units.thres8 - 1.0 / 3.0).abs() < 1e-9);
        // In intervals of 2: errors 0.5, 1.5, 4.5.
        assert!((s.intervals.thres2 - 1.0 / 3.0).abs() < 1e-9);
        assert_eq!(s.intervals.thres8, 0.0);
        assert!(err[3].is_nan() && err[1] == 3.0);
        // A half-size estimate samples every other GT pixel.
        let big = GroundTruthMap {
            height: 4,
            width: 4,
            depth: (0..16).map(|i| i as f32).collect(),
            valid: vec![true; 16],
        };
        let (s, err) = score_depth(&[0.0, 2.0, 8.0, 10.0], 2, 2, &big, 1.0).unwrap();
        assert_eq!(s.units.abs_error, 0.0);
        assert_eq!(err, vec![0.0; 4]);
    }
}
