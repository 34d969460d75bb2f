//! Depth metrics for training and validation logs (SPEC §6.2).

use tensor::{Element, Tensor};

use crate::error::{MvsError, Result};

/// Final-stage depth errors, each computed per image over its masked pixels
/// and averaged over the batch. NaN for an image without masked pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthMetrics {
    /// Mean `|depth − gt|` (dataset units, mm on DTU).
    pub abs_error: f64,
    /// Fraction of masked pixels with `|depth − gt| > 2` (an error rate).
    pub thres2: f64,
    /// … `> 4`.
    pub thres4: f64,
    /// … `> 8`.
    pub thres8: f64,
}

/// Metrics of `depth`, `depth_gt`, `mask` (each `[B, h, w]`; `mask > 0.5` selects).
pub fn depth_metrics<T: Element>(
    depth: &Tensor<T>,
    depth_gt: &Tensor<T>,
    mask: &Tensor<T>,
) -> Result<DepthMetrics> {
    let b = depth.shape().first().copied().unwrap_or(0);
    depth_metrics_in_units(depth, depth_gt, mask, &vec![1.0; b])
}

/// [`depth_metrics`] with image `b`'s errors measured in units of `unit[b]`
/// (`|depth − gt| / unit[b]`; thresholds 2, 4, 8 units). With the
/// hypothesis spacing Δ as unit the figures are in depth intervals, which
/// compare across scenes of any scale.
pub fn depth_metrics_in_units<T: Element>(
    depth: &Tensor<T>,
    depth_gt: &Tensor<T>,
    mask: &Tensor<T>,
    unit: &[f64],
) -> Result<DepthMetrics> {
    let &[b, h, w] = depth.shape() else {
        return Err(MvsError::invalid(
            "depth",
            format!("expected [B, h, w], got {:?}", depth.shape()),
        ));
    };
    if depth_gt.shape() != depth.shape() || mask.shape() != depth.shape() || b == 0 {
        return Err(MvsError::invalid(
            "depth_gt",
            format!(
                "depth {:?}, gt {:?} and mask {:?} must agree",
                depth.shape(),
                depth_gt.shape(),
                mask.shape()
            ),
        ));
    }
    if unit.len() != b || unit.iter().any(|u| !(u.is_finite() && *u > 0.0)) {
        return Err(MvsError::invalid(
            "unit",
            format!("need {b} finite positive units, got {unit:?}"),
        ));
    }
    let plane = h * w;
    let mut sums = [0.0f64; 4];
    for (bi, &unit) in unit.iter().enumerate() {
        let (mut n, mut abs, mut over) = (0usize, 0.0f64, [0usize; 3]);
        for p in bi * plane..(bi + 1) * plane {
            if mask.data()[p].as_f64() > 0.5 {
                let err = (depth.data()[p].as_f64() - depth_gt.data()[p].as_f64()).abs() / unit;
                n += 1;
                abs += err;
                for (count, x) in over.iter_mut().zip([2.0, 4.0, 8.0]) {
                    *count += usize::from(err > x);
                }
            }
        }
        let n = n as f64;
        sums[0] += abs / n;
        for i in 0..3 {
            sums[i + 1] += over[i] as f64 / n;
        }
    }
    let b = b as f64;
    Ok(DepthMetrics {
        abs_error: sums[0] / b,
        thres2: sums[1] / b,
        thres4: sums[2] / b,
        thres8: sums[3] / b,
    })
}

/// The cascade's coverage: the share of masked pixels (`mask > 0.5`) whose GT
/// depth lies inside the stage's hypothesis range, i.e. in some bin
/// `[d_k − I/2, d_k + I/2)` of the classification target (SPEC §6.1) — the
/// pixels whose loss can pull the depth to the GT. Averaged per image, then
/// over the batch. `hyp [B, D, h, w]`, `depth_gt`, `mask [B, h, w]`.
pub fn coverage<T: Element>(
    hyp: &Tensor<T>,
    interval: T,
    depth_gt: &Tensor<T>,
    mask: &Tensor<T>,
) -> Result<f64> {
    let &[b, d, h, w] = hyp.shape() else {
        return Err(MvsError::invalid(
            "hypotheses",
            format!("expected [B, D, h, w], got {:?}", hyp.shape()),
        ));
    };
    if depth_gt.shape() != [b, h, w] || mask.shape() != [b, h, w] {
        return Err(MvsError::invalid(
            "depth_gt",
            format!(
                "gt {:?} and mask {:?} must be [{b}, {h}, {w}]",
                depth_gt.shape(),
                mask.shape()
            ),
        ));
    }
    let half = interval.as_f64() / 2.0;
    let plane = h * w;
    let mut sum = 0.0;
    for bi in 0..b {
        let (mut n, mut inside) = (0usize, 0usize);
        for p in 0..plane {
            if mask.data()[bi * plane + p].as_f64() <= 0.5 {
                continue;
            }
            n += 1;
            let g = depth_gt.data()[bi * plane + p].as_f64();
            let hit = (0..d).any(|k| {
                let dk = hyp.data()[(bi * d + k) * plane + p].as_f64();
                dk - half <= g && dk + half > g
            });
            inside += usize::from(hit);
        }
        sum += inside as f64 / n as f64;
    }
    Ok(sum / b as f64)
}
