//! The preservation ratio of the paper's analysis (SPEC §1.3, §12.8): does the
//! regulariser keep the depth that a single source view's pairwise cost already
//! points at?
//!
//! Per stage and valid pixel `p` (GT mask > 0.5 and the GT depth inside one of
//! the stage's hypothesis bins, the bin of the classification target
//! [`one_hot_target`]: `d_k − I/2 ≤ g < d_k + I/2`, index `k*`):
//!
//! * `p` is **informative** if some source `i` has `argmax_k c_i[k, p] = k*`
//!   (first maximum on ties), `c_i` the per-source pairwise cost of
//!   [`Intermediates::pairwise`](crate::model::Intermediates::pairwise) — larger
//!   means a better match (late aggregation: `g_s(F_0 ⊙ warp(F_i))`; variance
//!   baseline: `−Σ_c ((F_0 − F_i)/2)²`);
//! * `p` is **preserved** if it is informative and the stage's final depth (the
//!   winner-take-all hypothesis) lies in bin `k*` too.
//!
//! Informative share = informative / valid; preservation ratio = preserved /
//! informative. The same counts are kept for the uninformative pixels
//! (correct = in bin `k*` without any source pointing there).

use serde::Serialize;
use tensor::Tensor;

use crate::error::{MvsError, Result};
use crate::model::one_hot_target;

/// What one pixel of one stage is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelClass {
    /// No GT, masked out, or the GT outside every hypothesis bin of the stage.
    Invalid,
    /// No source's pairwise cost peaks in the GT bin; the prediction misses it.
    Uninformative,
    /// No source's cost peaks in the GT bin, yet the prediction is in it.
    UninformativeCorrect,
    /// Some source's cost peaks in the GT bin; the prediction misses it.
    Lost,
    /// Some source's cost peaks in the GT bin and so does the prediction.
    Preserved,
}

impl PixelClass {
    /// Colour of the class in the per-pixel map: black, dark grey, blue, red, green.
    pub fn colour(self) -> [u8; 3] {
        match self {
            PixelClass::Invalid => [0, 0, 0],
            PixelClass::Uninformative => [70, 70, 70],
            PixelClass::UninformativeCorrect => [60, 110, 230],
            PixelClass::Lost => [220, 40, 40],
            PixelClass::Preserved => [40, 200, 60],
        }
    }
}

/// Pixel counts of one stage (summed over samples with [`StageCounts::add`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StageCounts {
    pub pixels: u64,
    pub valid: u64,
    pub informative: u64,
    pub preserved: u64,
    /// Valid pixels whose prediction lies in the GT bin (informative or not).
    pub correct: u64,
}

impl StageCounts {
    pub fn add(&mut self, other: &StageCounts) {
        self.pixels += other.pixels;
        self.valid += other.valid;
        self.informative += other.informative;
        self.preserved += other.preserved;
        self.correct += other.correct;
    }

    /// informative / valid (NaN without valid pixels).
    pub fn informative_share(&self) -> f64 {
        self.informative as f64 / self.valid as f64
    }

    /// preserved / informative (NaN without informative pixels).
    pub fn preservation_ratio(&self) -> f64 {
        self.preserved as f64 / self.informative as f64
    }

    /// correct / valid.
    pub fn accuracy(&self) -> f64 {
        self.correct as f64 / self.valid as f64
    }

    /// (correct − preserved) / (valid − informative): how often the network
    /// finds the GT bin where no single source points at it.
    pub fn uninformative_accuracy(&self) -> f64 {
        (self.correct - self.preserved) as f64 / (self.valid - self.informative) as f64
    }
}

/// Classifies every pixel of one stage of one sample (batch of one).
///
/// * `pairwise`: `[n, 1, D, h, w]` (or `[n, D, h, w]`), the `n` sources' costs;
/// * `hyp`: `[1, D, h, w]` hypothesis depths, `interval` their bin width;
/// * `depth_gt`, `mask`: `[1, h, w]` (mask > 0.5 = supervised);
/// * `depth`: `[1, h, w]` the stage's predicted depth.
///
/// Returns the per-pixel classes (row-major `h × w`) and their counts.
pub fn classify_stage(
    pairwise: &Tensor,
    hyp: &Tensor,
    interval: f32,
    depth_gt: &Tensor,
    mask: &Tensor,
    depth: &Tensor,
) -> Result<(Vec<PixelClass>, StageCounts)> {
    let &[1, d, h, w] = hyp.shape() else {
        return Err(MvsError::invalid(
            "hypotheses",
            format!("expected [1, D, h, w], got {:?}", hyp.shape()),
        ));
    };
    let n = match pairwise.shape() {
        &[n, 1, pd, ph, pw] | &[n, pd, ph, pw] if (pd, ph, pw) == (d, h, w) && n > 0 => n,
        s => {
            return Err(MvsError::invalid(
                "pairwise",
                format!("expected [n, 1, {d}, {h}, {w}] with n >= 1, got {s:?}"),
            ))
        }
    };
    for (name, t) in [("depth_gt", depth_gt), ("mask", mask), ("depth", depth)] {
        if t.shape() != [1, h, w] {
            return Err(MvsError::invalid(
                name,
                format!("expected [1, {h}, {w}], got {:?}", t.shape()),
            ));
        }
    }
    if !(interval > 0.0 && interval.is_finite()) {
        return Err(MvsError::invalid(
            "interval",
            format!("need a positive bin width, got {interval}"),
        ));
    }
    let target = one_hot_target(hyp, interval, depth_gt)?; // [1, D, h, w]
    let plane = h * w;
    let (t, hv, c) = (target.data(), hyp.data(), pairwise.data());
    let half = interval / 2.0;
    let mut classes = Vec::with_capacity(plane);
    let mut counts = StageCounts {
        pixels: plane as u64,
        ..StageCounts::default()
    };
    for p in 0..plane {
        let gt_bin = (0..d).find(|&k| t[k * plane + p] > 0.5);
        let Some(k_gt) = gt_bin.filter(|_| mask.data()[p] > 0.5) else {
            classes.push(PixelClass::Invalid);
            continue;
        };
        counts.valid += 1;
        let informative = (0..n).any(|i| {
            let vol = &c[i * d * plane..(i + 1) * d * plane];
            let mut best = 0;
            for k in 1..d {
                // `>`: the first maximum wins ties; NaN never wins.
                if vol[k * plane + p] > vol[best * plane + p] {
                    best = k;
                }
            }
            best == k_gt
        });
        let centre = hv[k_gt * plane + p];
        let pred = depth.data()[p];
        let correct = centre - half <= pred && pred < centre + half;
        counts.informative += informative as u64;
        counts.correct += correct as u64;
        counts.preserved += (informative && correct) as u64;
        classes.push(match (informative, correct) {
            (true, true) => PixelClass::Preserved,
            (true, false) => PixelClass::Lost,
            (false, true) => PixelClass::UninformativeCorrect,
            (false, false) => PixelClass::Uninformative,
        });
    }
    Ok((classes, counts))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 1 × 4 pixels, D = 3 bins at depths 10, 20, 30 (interval 10), two sources.
    fn case() -> (Tensor, Tensor, Tensor, Tensor) {
        let (d, plane) = (3, 4);
        let hyp = Tensor::from_fn(&[1, d, 1, 4], |i| 10.0 * (i / plane + 1) as f32);
        // GT bins: pixel 0 → bin 0 (12), 1 → bin 1 (21), 2 → bin 2 (29),
        // 3 → outside every bin (40, so invalid).
        let gt = Tensor::from_vec(&[1, 1, 4], vec![12.0, 21.0, 29.0, 40.0]).unwrap();
        let mask = Tensor::from_vec(&[1, 1, 4], vec![1.0; 4]).unwrap();
        // Source argmaxes per pixel: source 0 → [0, 2, 0, 1], source 1 → [2, 2, 2, 1].
        // So pixel 0 is informative (source 0), pixel 1 is not, pixel 2 is (source 1).
        let argmax = [[0usize, 2, 0, 1], [2, 2, 2, 1]];
        let cost = Tensor::from_fn(&[2, 1, d, 1, 4], |i| {
            let (src, k, p) = (i / (d * plane), (i / plane) % d, i % plane);
            if argmax[src][p] == k {
                1.0
            } else {
                -(k as f32)
            }
        });
        (hyp, gt, mask, cost)
    }

    #[test]
    fn counts_informative_and_preserved_pixels() {
        let (hyp, gt, mask, cost) = case();
        // Predictions: pixel 0 in its bin (preserved), 1 in its bin without an
        // informative source, 2 off (lost), 3 irrelevant.
        let depth = Tensor::from_vec(&[1, 1, 4], vec![10.0, 20.0, 10.0, 40.0]).unwrap();
        let (classes, counts) = classify_stage(&cost, &hyp, 10.0, &gt, &mask, &depth).unwrap();
        assert_eq!(
            classes,
            vec![
                PixelClass::Preserved,
                PixelClass::UninformativeCorrect,
                PixelClass::Lost,
                PixelClass::Invalid
            ]
        );
        assert_eq!(
            counts,
            StageCounts {
                pixels: 4,
                valid: 3,
                informative: 2,
                preserved: 1,
                correct: 2
            }
        );
        assert_eq!(counts.preservation_ratio(), 0.5);
        assert!((counts.informative_share() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(counts.uninformative_accuracy(), 1.0);
    }

    #[test]
    fn the_mask_excludes_pixels_and_ties_take_the_first_maximum() {
        let (hyp, gt, _, _) = case();
        let mask = Tensor::from_vec(&[1, 1, 4], vec![0.0, 1.0, 1.0, 1.0]).unwrap();
        // One source, constant cost: argmax = bin 0 everywhere (first maximum),
        // so no pixel whose GT bin is 1 or 2 is informative.
        let flat = Tensor::from_fn(&[1, 1, 3, 1, 4], |_| 0.5);
        let depth = Tensor::from_vec(&[1, 1, 4], vec![10.0, 20.0, 30.0, 0.0]).unwrap();
        let (classes, counts) = classify_stage(&flat, &hyp, 10.0, &gt, &mask, &depth).unwrap();
        assert_eq!(classes[0], PixelClass::Invalid);
        assert_eq!(counts.valid, 2);
        assert_eq!(counts.informative, 0);
        assert_eq!(counts.correct, 2);
        assert!(counts.preservation_ratio().is_nan());
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let (hyp, gt, mask, cost) = case();
        let depth = Tensor::from_vec(&[1, 2, 2], vec![0.0; 4]).unwrap();
        let err = classify_stage(&cost, &hyp, 10.0, &gt, &mask, &depth).unwrap_err();
        assert!(err.to_string().contains("depth"), "{err}");
        let bad = Tensor::from_fn(&[2, 1, 2, 1, 4], |_| 0.0);
        assert!(classify_stage(&bad, &hyp, 10.0, &gt, &mask, &gt).is_err());
        assert!(classify_stage(&cost, &hyp, 0.0, &gt, &mask, &gt).is_err());
    }
}
