//! The fused per-source cost of LAMVSNet: homography warp of the source
//! features, bilinear sampling, product with the reference features and the
//! `C → 1` 3-D convolution, in one kernel (`tensor::ops::cost_volume`, whose
//! module docs hold the math). Gradients flow to the reference features, the
//! source features and the weight; the warp (homographies, hypotheses) is a
//! constant, as in the reference (SPEC §4.2).
//!
//! Saved: the three differentiable inputs, the homographies and the
//! hypotheses — the backward kernel recomputes the sampled volume from them
//! rather than keeping a `[B, C, D, H, W]` tensor.

use crate::error::Result;
use crate::op::{Backward, Grads, Input, Saved};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::cost_volume::{self as kernel, Homography};
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// The fused cost of one source view, `self` = `ref_feat [B, C, H, W]`,
    /// `src_feat [B, C, H, W]`, one homography per batch element,
    /// `hypotheses [B, D, H, W]` (depths), `weight [1, C, 3, 3, 3]` →
    /// `[B, 1, D, H, W]`.
    ///
    /// PyTorch: `F.conv3d(ref[:, :, None] * homography_warp(src, …), weight,
    /// padding=1)` with `F.grid_sample(mode="bilinear", padding_mode="zeros",
    /// align_corners=True)` inside the warp, the grid built under `no_grad`.
    pub fn cost_volume(
        &self,
        src_feat: &Var<T>,
        homographies: &[Homography],
        hypotheses: &Tensor<T>,
        weight: &Var<T>,
    ) -> Result<Var<T>> {
        let ctx = OpCtx::new("cost_volume", &[self, src_feat, weight])?;
        let out = kernel::cost_volume(
            self.value(),
            src_feat.value(),
            homographies,
            hypotheses,
            weight.value(),
        );
        let out = Rc::new(ctx.check(out)?);
        Ok(ctx.finish(out, || CostVolume {
            ref_value: self.shared_value().clone(),
            src_value: src_feat.shared_value().clone(),
            weight_value: weight.shared_value().clone(),
            homographies: homographies.to_vec(),
            hypotheses: hypotheses.clone(),
        }))
    }
}

/// The fused cost, inputs `[ref_feat, src_feat, weight]`: saves the three
/// and the warp (homographies and hypotheses), from which the fused backward
/// kernel recomputes the sampled volume and gives `(d_ref_feat, d_src_feat,
/// d_weight)`.
pub(crate) struct CostVolume<T: Element> {
    ref_value: Saved<T>,
    src_value: Saved<T>,
    weight_value: Saved<T>,
    homographies: Vec<Homography>,
    hypotheses: Tensor<T>,
}

impl<T: Element> Backward<T> for CostVolume<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (d_ref, d_src, d_weight) = kernel::cost_volume_backward(
            &self.ref_value,
            &self.src_value,
            &self.homographies,
            &self.hypotheses,
            &self.weight_value,
            &d_out,
        )?;
        Ok(vec![Some(d_ref), Some(d_src), Some(d_weight)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

#[cfg(test)]
mod tests {
    use crate::gradcheck::{gradcheck, GradcheckConfig};
    use crate::{no_grad, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tensor::ops::cost_volume::{naive_cost_volume, Homography};
    use tensor::Tensor;

    fn uniform(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
    }

    /// A general warp (some points outside) and one whose points at depth < 2
    /// lie behind the source camera.
    fn homographies() -> [Homography; 2] {
        [
            Homography {
                rot: [[0.97, 0.06, 0.5], [-0.05, 1.01, -0.4], [0.003, -0.002, 1.0]],
                trans: [0.6, -0.3, 0.04],
            },
            Homography {
                rot: [[-1.0, 0.3, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
                trans: [0.0, 0.0, -2.0],
            },
        ]
    }

    #[test]
    fn gradcheck_through_a_downstream_op() {
        let (b, c, d, h, w) = (2, 2, 3, 4, 5);
        let hyp = uniform(&[b, d, h, w], 1, 1.0, 3.0);
        let homs = homographies();
        let inputs = [
            uniform(&[b, c, h, w], 2, -1.0, 1.0),
            uniform(&[b, c, h, w], 3, -1.0, 1.0),
            uniform(&[1, c, 3, 3, 3], 4, -1.0, 1.0),
        ];
        // The cost feeds a nonlinear op, so d_out is not constant.
        let f = |v: &[Var<f64>]| v[0].cost_volume(&v[1], &homs, &hyp, &v[2])?.exp();
        let report = gradcheck(f, &inputs, &GradcheckConfig::default()).unwrap();
        assert!(report.passed(), "{report:?}");
        // Only the source feature needs a gradient (the others are constants).
        let (r, wt) = (
            Var::constant(inputs[0].clone()),
            Var::constant(inputs[2].clone()),
        );
        let f = |v: &[Var<f64>]| r.cost_volume(&v[0], &homs, &hyp, &wt);
        let report = gradcheck(f, &inputs[1..2], &GradcheckConfig::default()).unwrap();
        assert!(report.passed(), "{report:?}");
    }

    #[test]
    fn value_matches_the_unfused_kernels_and_no_grad_records_nothing() {
        let (b, c, d, h, w) = (2, 3, 2, 3, 4);
        let hyp = uniform(&[b, d, h, w], 5, 1.0, 3.0);
        let homs = homographies();
        let ref_feat = Var::leaf(uniform(&[b, c, h, w], 6, -1.0, 1.0));
        let src_feat = Var::leaf(uniform(&[b, c, h, w], 7, -1.0, 1.0));
        let weight = Var::leaf(uniform(&[1, c, 3, 3, 3], 8, -1.0, 1.0));
        let want = naive_cost_volume(
            ref_feat.value(),
            src_feat.value(),
            &homs,
            &hyp,
            weight.value(),
        )
        .unwrap();
        let out = ref_feat
            .cost_volume(&src_feat, &homs, &hyp, &weight)
            .unwrap();
        assert_eq!(out.shape(), &[b, 1, d, h, w]);
        for (x, y) in out.value().data().iter().zip(want.data()) {
            assert!((x - y).abs() < 1e-12, "{x} vs {y}");
        }
        assert!(out.dump_graph().contains("cost_volume"));
        let out = no_grad(|| {
            ref_feat
                .cost_volume(&src_feat, &homs, &hyp, &weight)
                .unwrap()
        });
        assert!(out.node_id().is_none());
        // A bad weight shape is an error naming the op, not a panic.
        let bad = Var::constant(Tensor::zeros(&[1, c + 1, 3, 3, 3]));
        let err = ref_feat
            .cost_volume(&src_feat, &homs, &hyp, &bad)
            .unwrap_err();
        assert!(err.to_string().contains("cost_volume"), "{err}");
    }
}
