//! The classification loss (SPEC §6.1) and its targets.

use autograd::Var;
use tensor::{Element, Tensor};

use super::lamvsnet::Outputs;
use crate::error::{MvsError, Result};

/// Probabilities `≤ 0` are replaced by this before the logarithm ("NEAR_0"):
/// an underflowed softmax entry would otherwise give `0 · ln 0 = NaN`.
pub const NEAR_ZERO: f64 = 1e-4;

/// Reference-view ground truth per stage (coarse → fine), batched.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets<T: Element = f32> {
    /// `[B, h_s, w_s]` depth (dataset units).
    pub depth: [Tensor<T>; 3],
    /// `[B, h_s, w_s]`; pixels with `mask > 0.5` are supervised.
    pub mask: [Tensor<T>; 3],
}

impl<T: Element> Targets<T> {
    /// The same targets in another precision.
    pub fn cast<U: Element>(&self) -> Targets<U> {
        Targets {
            depth: [
                self.depth[0].cast(),
                self.depth[1].cast(),
                self.depth[2].cast(),
            ],
            mask: [
                self.mask[0].cast(),
                self.mask[1].cast(),
                self.mask[2].cast(),
            ],
        }
    }
}

/// The one-hot target `y_k = [d_k − I/2 ≤ g < d_k + I/2]`, `[B, D, h, w]` (all
/// zero where the GT lies outside every bin).
pub fn one_hot_target<T: Element>(
    hyp: &Tensor<T>,
    interval: T,
    depth_gt: &Tensor<T>,
) -> Result<Tensor<T>> {
    let &[b, d, h, w] = hyp.shape() else {
        return Err(MvsError::invalid(
            "hypotheses",
            format!("expected [B, D, h, w], got {:?}", hyp.shape()),
        ));
    };
    if depth_gt.shape() != [b, h, w] {
        return Err(MvsError::invalid(
            "depth_gt",
            format!(
                "expected [{b}, {h}, {w}] to match the hypotheses, got {:?}",
                depth_gt.shape()
            ),
        ));
    }
    let half = interval / T::of(2.0);
    let plane = h * w;
    let (hv, g) = (hyp.data(), depth_gt.data());
    Ok(Tensor::from_fn(hyp.shape(), |i| {
        let gt = g[(i / (d * plane)) * plane + i % plane];
        let hk = hv[i];
        if hk - half <= gt && hk + half > gt {
            T::one()
        } else {
            T::zero()
        }
    }))
}

/// One stage's loss: `mean over pixels with mask > 0.5 of −Σ_k y_k · ln P'_k`,
/// `P' = P` where `P > 0`, else [`NEAR_ZERO`]. `prob [B, D, h, w]` (recorded),
/// `hyp [B, D, h, w]`, `depth_gt`, `mask [B, h, w]`. An all-false mask gives
/// NaN, as the reference. Reference: `classification_loss` (without the weight).
pub fn classification_loss<T: Element>(
    prob: &Var<T>,
    hyp: &Tensor<T>,
    interval: T,
    depth_gt: &Tensor<T>,
    mask: &Tensor<T>,
) -> Result<Var<T>> {
    if prob.shape() != hyp.shape() {
        return Err(MvsError::invalid(
            "prob_volume",
            format!(
                "probabilities {:?} must match the hypotheses {:?} (N' > N_t passes have no loss)",
                prob.shape(),
                hyp.shape()
            ),
        ));
    }
    if mask.shape() != depth_gt.shape() {
        return Err(MvsError::invalid(
            "mask",
            format!(
                "mask {:?} must match depth_gt {:?}",
                mask.shape(),
                depth_gt.shape()
            ),
        ));
    }
    let target = Var::constant(one_hot_target(hyp, interval, depth_gt)?); // [B, D, h, w]
    let selected = mask.map(|m| if m > T::of(0.5) { T::one() } else { T::zero() }); // [B, h, w]
    let count = selected.data().iter().filter(|&&m| m > T::zero()).count();
    let non_positive = prob
        .value()
        .map(|p| if p <= T::zero() { T::one() } else { T::zero() });
    let clamped = Var::where_(
        &Var::constant(non_positive),
        &Var::constant(Tensor::scalar(T::of(NEAR_ZERO))),
        prob,
    )?; // [B, D, h, w]
    let per_pixel = clamped.log()?.mul(&target)?.sum(&[1], false)?; // [B, h, w]
    let total = per_pixel.mul(&Var::constant(selected))?.sum_all()?; // []
    Ok(total
        .div(&Var::constant(Tensor::scalar(T::of(count as f64))))?
        .neg()?) // []
}

/// `L = Σ_s w_s · L_s` over the three stages (default weights 0.5 / 1 / 2).
/// Reference: `lamvs_loss`.
pub fn lamvs_loss<T: Element>(
    outputs: &Outputs<T>,
    targets: &Targets<T>,
    stage_weights: [f32; 3],
) -> Result<Var<T>> {
    let stages = stage_losses(outputs, targets)?;
    weighted_loss(&stages, stage_weights)
}

/// The unweighted per-stage losses `L_s`, coarse → fine (each `[]`).
pub fn stage_losses<T: Element>(outputs: &Outputs<T>, targets: &Targets<T>) -> Result<Vec<Var<T>>> {
    outputs
        .stages
        .iter()
        .enumerate()
        .map(|(s, stage)| {
            classification_loss(
                &stage.prob_volume,
                &stage.hypotheses,
                stage.interval,
                &targets.depth[s],
                &targets.mask[s],
            )
        })
        .collect()
}

/// `Σ_s w_s · L_s` of [`stage_losses`].
pub fn weighted_loss<T: Element>(stages: &[Var<T>], stage_weights: [f32; 3]) -> Result<Var<T>> {
    let mut total: Option<Var<T>> = None;
    for (s, l) in stages.iter().enumerate() {
        let l = l.mul_scalar(T::of(stage_weights[s] as f64))?; // []
        total = Some(match total {
            None => l,
            Some(t) => t.add(&l)?,
        });
    }
    total.ok_or_else(|| MvsError::invalid("outputs", "no stage to take the loss of"))
}
