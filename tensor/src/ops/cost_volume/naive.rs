//! The naive twins (the test oracle): the composition of the existing kernels.

use super::{check_d_out, check_inputs, homography_grid, Dims, Homography};
use crate::element::Element;
use crate::error::Result;
use crate::ops::conv::{conv3d, conv3d_backward, Conv3dParams};
use crate::ops::elementwise::{binary_backward, mul, BinaryOp};
use crate::ops::grid_sample::{grid_sample, grid_sample_backward_input};
use crate::Tensor;

/// The intermediate volumes of the unfused computation.
struct Unfused<T: Element> {
    grid: Tensor<T>,
    /// `ref_feat` as `[B, C, 1, H, W]`.
    ref_vol: Tensor<T>,
    /// `[B, C, D, H, W]`.
    warped: Tensor<T>,
    /// `[B, C, D, H, W]`.
    product: Tensor<T>,
}

fn unfused<T: Element>(
    d: &Dims,
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
) -> Result<Unfused<T>> {
    let (b, c, k, h, w) = (d.batch, d.channels, d.depth, d.height, d.width);
    let grid = homography_grid(homographies, hypotheses)?; // [B, D·H, W, 2]
    let warped = grid_sample(src_feat, &grid, true)?.reshape(&[b, c, k, h, w])?; // [B, C, D, H, W]
    let ref_vol = ref_feat.clone().reshape(&[b, c, 1, h, w])?; // [B, C, 1, H, W]
    let product = mul(&ref_vol, &warped)?; // [B, C, D, H, W]
    Ok(Unfused {
        grid,
        ref_vol,
        warped,
        product,
    })
}

/// Unfused twin of [`cost_volume`]: [`homography_grid`], `grid_sample`
/// (align_corners = true), the broadcast product and `conv3d` (padding 1),
/// exactly as the reference composes them. The test oracle.
pub fn naive_cost_volume<T: Element>(
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
    weight: &Tensor<T>,
) -> Result<Tensor<T>> {
    let d = check_inputs(
        "naive_cost_volume",
        ref_feat,
        src_feat,
        homographies,
        hypotheses,
        weight,
    )?;
    let parts = unfused(&d, ref_feat, src_feat, homographies, hypotheses)?;
    conv3d(&parts.product, weight, None, &Conv3dParams::uniform(1, 1))
}

/// Unfused twin of [`cost_volume_backward`]: the backward of each composed
/// kernel in turn. Returns `(d_ref_feat, d_src_feat, d_weight)`.
pub fn naive_cost_volume_backward<T: Element>(
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
    weight: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "naive_cost_volume_backward";
    let d = check_inputs(op, ref_feat, src_feat, homographies, hypotheses, weight)?;
    check_d_out(op, &d, d_out.shape())?;
    let parts = unfused(&d, ref_feat, src_feat, homographies, hypotheses)?;
    let params = Conv3dParams::uniform(1, 1);
    let (d_product, d_weight, _) = conv3d_backward(&parts.product, weight, &params, d_out)?;
    let (d_ref_vol, d_warped) =
        binary_backward(BinaryOp::Mul, &parts.ref_vol, &parts.warped, &d_product)?;
    let (b, c, k, h, w) = (d.batch, d.channels, d.depth, d.height, d.width);
    let d_warped = d_warped.reshape(&[b, c, k * h, w])?; // [B, C, D·H, W]
    let d_src = grid_sample_backward_input(src_feat.shape(), &parts.grid, true, &d_warped)?;
    Ok((d_ref_vol.reshape(&[b, c, h, w])?, d_src, d_weight))
}
