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
    let plane = h * w;
    let mut sums = [0.0f64; 4];
    for bi in 0..b {
        let (mut n, mut abs, mut over) = (0usize, 0.0f64, [0usize; 3]);
        for p in bi * plane..(bi + 1) * plane {
            if mask.data()[p].as_f64() > 0.5 {
                let err = (depth.data()[p].as_f64() - depth_gt.data()[p].as_f64()).abs();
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
