//! Differentiable homography warping (SPEC §4.3–4.5).
//!
//! For every reference pixel `(x, y)` (integer = pixel centre) and hypothesis
//! `k` with depth `d = hyp[b, k, y, x]`:
//!
//! ```text
//! q = R'·[x, y, 1]ᵀ·d + t'          q_z == 0 exactly → q_z + 1e-5 (no other masking)
//! u = q_x / q_z,  v = q_y / q_z
//! grid = (u / ((w − 1)/2) − 1,  v / ((h − 1)/2) − 1)      (align_corners=True normalisation)
//! ```
//!
//! then `grid_sample(src, grid, mode="bilinear", padding_mode="zeros",
//! align_corners=True)`. The grid is a constant: gradients flow only into the
//! sampled source feature (reference: the grid is built under `no_grad`).

use autograd::Var;
use tensor::ops::cost_volume;
use tensor::{Element, Tensor};

use super::camera::RelativeProjection;
use crate::error::{MvsError, Result};

/// The sampling grid `[B, D·h, w, 2]` (x then y, normalised) for depth
/// hypotheses `hyp [B, D, h, w]`, one [`RelativeProjection`] per batch
/// element: the tensor kernel [`cost_volume::homography_grid`], whose warp
/// arithmetic the fused cost kernel shares, so both sample the same points.
///
/// Precision follows the reference: `R'`, `t'` are rounded to `T`, the ray
/// `R'·[x, y, 1]ᵀ` is computed exactly and rounded to `T` (float32 GEMM), and
/// the rest (`ray·d + t'`, the divisions, the normalisation) runs in `T`.
pub fn homography_grid<T: Element>(
    poses: &[RelativeProjection],
    hyp: &Tensor<T>,
) -> Result<Tensor<T>> {
    Ok(cost_volume::homography_grid(poses, hyp)?) // [B, D·h, w, 2]
}

/// Warps `src [B, C, h, w]` into the reference view at every hypothesis:
/// `[B, C, D, h, w]`. Reference: `homography_warp`.
pub fn warp_source<T: Element>(
    src: &Var<T>,
    poses: &[RelativeProjection],
    hyp: &Tensor<T>,
) -> Result<Var<T>> {
    let (&[b, d, h, w], &[sb, c, sh, sw]) = (hyp.shape(), src.shape()) else {
        return Err(MvsError::invalid(
            "features",
            format!(
                "expected source [B, C, h, w] and hypotheses [B, D, h, w], got {:?} and {:?}",
                src.shape(),
                hyp.shape()
            ),
        ));
    };
    if (sb, sh, sw) != (b, h, w) {
        return Err(MvsError::invalid(
            "features",
            format!(
                "source feature {:?} does not match hypotheses {:?}",
                src.shape(),
                hyp.shape()
            ),
        ));
    }
    let grid = Var::constant(homography_grid(poses, hyp)?); // [B, D·h, w, 2]
    let warped = src.grid_sample(&grid, true)?; // [B, C, D·h, w]
    Ok(warped.reshape(&[b, c, d, h, w])?) // [B, C, D, h, w]
}
