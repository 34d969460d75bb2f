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
use rayon::prelude::*;
use tensor::{Element, Tensor};

use super::camera::RelativeProjection;
use crate::error::{MvsError, Result};

/// The sampling grid `[B, D·h, w, 2]` (x then y, normalised) for depth
/// hypotheses `hyp [B, D, h, w]`, one [`RelativeProjection`] per batch element.
///
/// Precision follows the reference: `R'`, `t'` are rounded to `T`, the ray
/// `R'·[x, y, 1]ᵀ` is computed exactly and rounded to `T` (float32 GEMM), and
/// the rest (`ray·d + t'`, the divisions, the normalisation) runs in `T`.
pub fn homography_grid<T: Element>(
    poses: &[RelativeProjection],
    hyp: &Tensor<T>,
) -> Result<Tensor<T>> {
    let &[b, d, h, w] = hyp.shape() else {
        return Err(MvsError::invalid(
            "hypotheses",
            format!("expected [B, D, h, w], got {:?}", hyp.shape()),
        ));
    };
    if poses.len() != b {
        return Err(MvsError::invalid(
            "proj",
            format!("{} camera pairs for a batch of {b}", poses.len()),
        ));
    }
    if h < 2 || w < 2 {
        return Err(MvsError::invalid(
            "hypotheses",
            format!("the align_corners normalisation needs h, w >= 2, got {h}×{w}"),
        ));
    }
    let half_w = T::of((w as f64 - 1.0) / 2.0);
    let half_h = T::of((h as f64 - 1.0) / 2.0);
    let guard = T::of(1e-5);
    let plane = h * w;
    let mut grid = vec![T::zero(); b * d * plane * 2];
    grid.par_chunks_mut(plane * 2)
        .zip(hyp.data().par_chunks(plane))
        .enumerate()
        .for_each(|(bd, (out, depth))| {
            let pose = &poses[bd / d];
            let rot = pose.rot.map(|row| row.map(|v| T::of(v).as_f64()));
            let trans = pose.trans.map(T::of);
            for y in 0..h {
                for x in 0..w {
                    let (xf, yf) = (x as f64, y as f64);
                    let ray = |r: usize| T::of(rot[r][0] * xf + rot[r][1] * yf + rot[r][2]);
                    let dep = depth[y * w + x];
                    let qx = ray(0) * dep + trans[0];
                    let qy = ray(1) * dep + trans[1];
                    let mut qz = ray(2) * dep + trans[2];
                    if qz == T::zero() {
                        qz += guard;
                    }
                    let (u, v) = (qx / qz, qy / qz);
                    let i = (y * w + x) * 2;
                    out[i] = u / half_w - T::one();
                    out[i + 1] = v / half_h - T::one();
                }
            }
        });
    Ok(Tensor::from_vec(&[b, d * h, w, 2], grid)?)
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
