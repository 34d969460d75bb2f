//! Per-stage cameras → the relative projection of every source view (SPEC §4.1–4.2).
//!
//! Each view's stage camera is a `2 × 4 × 4` array `P`: `P[0]` = extrinsic
//! `E` (world → camera), `P[1][0:3, 0:3]` = stage intrinsic `K`. The folded
//! projection is `M = [K·E[0:3, :]; E[3, :]]` and the source-from-reference
//! map `T_i = M_i · M_0⁻¹`, split into `R' = T[0:3, 0:3]` and `t' = T[0:3, 3]`:
//! a reference pixel `(x, y)` at depth `d` lands at `q = R'·[x, y, 1]ᵀ·d + t'`
//! (homogeneous source pixel).
//!
//! Precision: the reference composes in three float32 steps (matmul,
//! `torch.inverse`, matmul); here the composition runs in f64 from the stored
//! values and is rounded once, which is at least as accurate. The per-pixel
//! math (warp.rs) then runs in the network's precision like the reference.

use nalgebra::Matrix4;
use tensor::ops::cost_volume::Homography;
use tensor::{Element, Tensor};

use crate::error::{MvsError, Result};

/// `q = R' · [x, y, 1]ᵀ · d + t'` for one (reference, source) pair: the
/// tensor kernels' [`Homography`] (the same struct feeds the fused cost
/// kernel and [`homography_grid`](super::warp::homography_grid)).
pub type RelativeProjection = Homography;

/// `R' = T[0:3, 0:3]`, `t' = T[0:3, 3]` of a 4×4 `T = M_src · M_ref⁻¹`.
pub fn split_relative(t: &Matrix4<f64>) -> RelativeProjection {
    Homography {
        rot: std::array::from_fn(|r| std::array::from_fn(|c| t[(r, c)])),
        trans: std::array::from_fn(|r| t[(r, 3)]),
    }
}

/// `M = [K·E[0:3, 0:4]; E[3, 0:4]]` from one view's 32 stage-camera values
/// (`P[0]` row-major, then `P[1]` row-major). Reference: `fold_projection`.
pub fn fold_projection<T: Element>(p: &[T]) -> Matrix4<f64> {
    let e = Matrix4::from_fn(|r, c| p[r * 4 + c].as_f64());
    let mut m = e;
    for r in 0..3 {
        for c in 0..4 {
            m[(r, c)] = (0..3).map(|j| p[16 + r * 4 + j].as_f64() * e[(j, c)]).sum();
        }
    }
    m
}

/// For cameras `proj [B, N, 2, 4, 4]` of one stage: `result[b][i]` maps the
/// reference (view 0) to source view `i + 1`. Errors on a bad shape, a
/// non-finite value or a singular reference projection.
pub fn relative_projections<T: Element>(proj: &Tensor<T>) -> Result<Vec<Vec<RelativeProjection>>> {
    let (b, n) = match proj.shape() {
        &[b, n, 2, 4, 4] if n >= 1 => (b, n),
        other => {
            return Err(MvsError::invalid(
                "proj",
                format!("stage cameras must be [B, N, 2, 4, 4] with N >= 1, got {other:?}"),
            ))
        }
    };
    if !proj.all_finite() {
        return Err(MvsError::invalid(
            "proj",
            "stage cameras contain a non-finite value",
        ));
    }
    let data = proj.data();
    let view = |bi: usize, v: usize| &data[(bi * n + v) * 32..(bi * n + v + 1) * 32];
    (0..b)
        .map(|bi| {
            let m_ref = fold_projection(view(bi, 0));
            let inv = m_ref.try_inverse().ok_or_else(|| {
                MvsError::invalid(
                    "proj",
                    format!(
                        "batch {bi}: the reference view's projection [K·E; 0 0 0 1] is singular"
                    ),
                )
            })?;
            Ok((1..n)
                .map(|v| split_relative(&(fold_projection(view(bi, v)) * inv)))
                .collect())
        })
        .collect()
}
