//! Cost construction (SPEC §1.3, §5.1–5.2): late (view-preserved) pairwise
//! costs, and the early variance aggregation of the ablation baseline.

use autograd::Var;
use layers::modules::{Conv, ConvConfig, ParamVars};
use layers::{Init, Params};
use tensor::{Element, Tensor};

use super::camera::RelativeProjection;
use super::config::FEATURE_CHANNELS;
use super::warp::warp_source;
use crate::error::{MvsError, Result};

/// The per-stage convolutions `g_s = cost_aggregation.prob.{s}`:
/// `Conv3d(C_s → 1, 3×3×3, padding 1, no bias)`, shared by all source views.
#[derive(Debug, Clone)]
pub struct CostAggregation {
    probs: [Conv; 3],
}

impl CostAggregation {
    /// Registers the three stage convolutions
    /// `cost_aggregation.prob.{0,1,2}.weight` under the official names.
    pub fn new<T: Element>(params: &mut Params<T>, init: &mut Init) -> Result<Self> {
        let mut conv = |s: usize| {
            let g = ConvConfig::conv3d(FEATURE_CHANNELS[s], 1, 3)
                .padding(1)
                .bias(false);
            Conv::new(params, init, &format!("cost_aggregation.prob.{s}"), g)
        };
        Ok(CostAggregation {
            probs: [conv(0)?, conv(1)?, conv(2)?],
        })
    }

    /// Stage `s`'s `g_s`.
    pub fn conv(&self, stage: usize) -> &Conv {
        &self.probs[stage]
    }
}

/// How [`pairwise_cost`] evaluates `c_i = g_s(F_0 ⊙ warp(F_i))`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CostPath {
    /// The fused kernel ([`Var::cost_volume`]): warp, bilinear sampling,
    /// product and the `C → 1` convolution in one pass per depth plane; no
    /// `[B, C, D, h, w]` tensor exists in the forward or the backward.
    #[default]
    Fused,
    /// The composed naive twin (the test oracle): `warp_source` builds the
    /// warped volume, then the product volume, then `Conv3d` — the
    /// reference's literal steps. Same sample points; the convolution sums
    /// in another order (f32 ~1e-6 relative).
    Composed,
}

/// `c_i = g_s(F_0 ⊙ warp(F_i))` for one source view: reference feature
/// `ref_feat [B, C, h, w]` broadcast along D, source feature
/// `src_feat [B, C, h, w]`, hypotheses `[B, D, h, w]` → `[B, 1, D, h, w]`.
///
/// PyTorch: `g(ref[:, :, None] * F.grid_sample(src, grid, mode="bilinear",
/// padding_mode="zeros", align_corners=True).view(B, C, D, h, w))` with `g =
/// nn.Conv3d(C, 1, 3, padding=1, bias=False)` and the grid of
/// [`homography_grid`](super::warp::homography_grid) (a constant: gradients
/// reach `ref_feat`, `src_feat` and `g`'s weight, not the cameras).
/// `path` picks the fused kernel or the composed twin; both give the same
/// result up to the summation order of the convolution.
pub fn pairwise_cost<T: Element>(
    g: &Conv,
    vars: &ParamVars<T>,
    ref_feat: &Var<T>,
    src_feat: &Var<T>,
    poses: &[RelativeProjection],
    hyp: &Tensor<T>,
    path: CostPath,
) -> Result<Var<T>> {
    let &[b, c, h, w] = ref_feat.shape() else {
        return Err(MvsError::invalid(
            "features",
            format!(
                "reference feature must be [B, C, h, w], got {:?}",
                ref_feat.shape()
            ),
        ));
    };
    match path {
        CostPath::Fused => {
            // The kernel's warp is `homography_grid`'s, so the sample points
            // are those of the composed path.
            let weight = vars.get(g.weight())?; // [1, C, 3, 3, 3]
            let _module = autograd::module_scope(g.prefix());
            Ok(ref_feat.cost_volume(src_feat, poses, hyp, weight)?) // [B, 1, D, h, w]
        }
        CostPath::Composed => {
            let ref_vol = ref_feat.reshape(&[b, c, 1, h, w])?; // [B, C, 1, h, w]
            let warped = warp_source(src_feat, poses, hyp)?; // [B, C, D, h, w]
            let pairwise = ref_vol.mul(&warped)?; // [B, C, D, h, w]
            drop(warped);
            Ok(g.forward(vars, &pairwise)?) // [B, 1, D, h, w]
        }
    }
}

/// Early aggregation: `V = (1/N)·Σ_i F_i² − ((1/N)·Σ_i F_i)²` over the
/// reference and every warped source, `[B, C, D, h, w]`. Reference: `variance_cost`.
pub fn variance_cost<T: Element>(
    ref_feat: &Var<T>,
    src_feats: &[Var<T>],
    poses: &[Vec<RelativeProjection>],
    hyp: &Tensor<T>,
) -> Result<Var<T>> {
    let &[b, c, h, w] = ref_feat.shape() else {
        return Err(MvsError::invalid(
            "features",
            format!(
                "reference feature must be [B, C, h, w], got {:?}",
                ref_feat.shape()
            ),
        ));
    };
    let d = hyp.shape().get(1).copied().unwrap_or(0);
    let ref_vol = ref_feat
        .reshape(&[b, c, 1, h, w])?
        .broadcast_to(&[b, c, d, h, w])?; // [B, C, D, h, w]
    let mut sum = ref_vol.clone(); // [B, C, D, h, w]
    let mut sum_sq = ref_vol.mul(&ref_vol)?; // [B, C, D, h, w]
    for (src, pose) in src_feats.iter().zip(poses) {
        let warped = warp_source(src, pose, hyp)?; // [B, C, D, h, w]
        sum = sum.add(&warped)?;
        sum_sq = sum_sq.add(&warped.mul(&warped)?)?;
    }
    let n = Var::constant(Tensor::scalar(T::of((src_feats.len() + 1) as f64)));
    let mean = sum.div(&n)?; // [B, C, D, h, w]
    Ok(sum_sq.div(&n)?.sub(&mean.mul(&mean)?)?) // [B, C, D, h, w]
}
