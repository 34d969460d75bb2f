//! The forward kernel of the fused cost (see the parent module's docs).

use super::coords::{channels_last, gather_channels, Projector};
use super::{check_inputs, padded_stride, register_block, rows_per_tile, Dims, Homography, BLOCK};
use crate::element::Element;
use crate::error::Result;
use crate::ops::bilinear::Corners;
use crate::ops::parallel::SharedMut;
use crate::ops::simd::simd_dispatch;
use crate::ops::transpose::transpose;
use crate::Tensor;
use rayon::prelude::*;

/// The fused cost of one source view (see the module docs):
/// `ref_feat [B, C, H, W]`, `src_feat [B, C, H, W]`, one [`Homography`] per
/// batch element, `hypotheses [B, D, H, W]` (depths), `weight [1, C, 3, 3, 3]`
/// → `[B, 1, D, H, W]`.
///
/// PyTorch: `F.conv3d(ref[:, :, None] * homography_warp(src, …), weight,
/// padding=1)` with `F.grid_sample(mode="bilinear", padding_mode="zeros",
/// align_corners=True)` inside the warp. Errors on wrong ranks or shapes, a
/// homography count other than `B`, or `H` or `W` below 2.
pub fn cost_volume<T: Element>(
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
    weight: &Tensor<T>,
) -> Result<Tensor<T>> {
    let d = check_inputs(
        "cost_volume",
        ref_feat,
        src_feat,
        homographies,
        hypotheses,
        weight,
    )?;
    let mut out = crate::pool::zeroed(d.batch * d.depth * d.plane());
    if d.channels > 0 && d.depth > 0 {
        let rows = rows_per_tile(d.height);
        let tiles = d.height.div_ceil(rows);
        let taps = taps_by_plane(weight.data(), d.channels);
        // SAFETY: a task owns rows y0..y1 of every plane of its image `b`
        // and takes only those (forward_tile_body).
        let out_ptr = unsafe { SharedMut::new(&mut out) };
        let src_last = channels_last(src_feat.data(), &d);
        let ref_last = channels_last(ref_feat.data(), &d);
        let inputs = (&ref_last[..], &src_last[..], hypotheses.data());
        let block = register_block();
        (0..d.batch * tiles).into_par_iter().for_each(|task| {
            let (b, tile) = (task / tiles, task % tiles);
            let y0 = tile * rows;
            let y1 = (y0 + rows).min(d.height);
            let proj = Projector::new(&homographies[b], d.height, d.width);
            forward_tile(&d, &proj, inputs, &taps, b, (y0, y1), rows, block, out_ptr);
        });
    }
    Tensor::from_vec(&[d.batch, 1, d.depth, d.height, d.width], out)
}

simd_dispatch!(fma: forward_tile => forward_tile_body(
    d: &Dims,
    proj: &Projector<T>,
    inputs: (&[T], &[T], &[T]),
    taps: &[[T; 3]],
    b: usize,
    y_range: (usize, usize),
    rows: usize,
    block: usize,
    out: SharedMut<'_, T>,
));

/// One task of the forward: output rows `y0..y1` of every plane of image `b`
/// (both features channels-last, `[B, H·W, C]`), in register blocks of
/// `block` columns ([`register_block`]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_tile_body<T: Element>(
    d: &Dims,
    proj: &Projector<T>,
    (ref_last, src_last, hyp): (&[T], &[T], &[T]),
    taps: &[[T; 3]],
    b: usize,
    (y0, y1): (usize, usize),
    rows: usize,
    block: usize,
    out: SharedMut<'_, T>,
) {
    let (w, plane) = (d.width, d.plane());
    let stride = padded_stride(w);
    // Product rows y0 − 1 .. y1 + 1 (scratch row r ↔ image row y0 − 1 + r);
    // rows outside the image stay zero.
    let p_rows = rows + 2;
    let mut products = vec![T::zero(); d.channels * p_rows * stride];
    let lo = y0.saturating_sub(1);
    let hi = (y1 + 1).min(d.height);
    let rays = proj.rays(lo..hi);
    let mut corners = vec![Corners::default(); w];
    let (mut ix, mut iy) = (vec![T::zero(); w], vec![T::zero(); w]);
    // The samples S of one row, channels last: [W, C].
    let mut samples = vec![T::zero(); w * d.channels];
    let ref_b = &ref_last[b * d.channels * plane..][..d.channels * plane];
    let src_b = &src_last[b * d.channels * plane..][..d.channels * plane];
    let out_b = b * d.depth * plane;
    for j in 0..d.depth {
        // 1. The product plane V[:, j] on the tile's rows and halo.
        let hyp_j = &hyp[(b * d.depth + j) * plane..][..plane];
        for y in lo..hi {
            let depth_row = &hyp_j[y * w..][..w];
            proj.row_corners(&rays, y, depth_row, (&mut ix, &mut iy), &mut corners);
            // V = ref · S, channels last, then transposed into the scratch.
            let ref_row = &ref_b[y * w * d.channels..][..w * d.channels];
            for (v_x, corner) in samples.chunks_exact_mut(d.channels).zip(&corners) {
                gather_channels(src_b, corner, v_x);
            }
            for (v, &f) in samples.iter_mut().zip(ref_row) {
                *v = f * *v;
            }
            let r = y + 1 - y0;
            let channel_len = p_rows * stride;
            transpose(
                &samples,
                d.channels,
                w,
                d.channels,
                &mut products[r * stride + 1..],
                channel_len,
            );
        }
        // 2. Its contribution to output planes j + 1 − dk, dk = 0, 1, 2.
        for y in y0..y1 {
            let r = y - y0;
            // Row y of plane k of image b: this task's rows y0..y1 only, and
            // the three planes differ.
            let row_of = |dk: usize| {
                let k = (j + 1).checked_sub(dk).filter(|&k| k < d.depth)?;
                Some(out.slice(out_b + k * plane + y * w, w))
            };
            let mut dst = [row_of(0), row_of(1), row_of(2)];
            let channel_len = p_rows * stride;
            let mut x0 = 0;
            while x0 < w {
                if block == BLOCK {
                    forward_block::<T, BLOCK>(
                        &products,
                        channel_len,
                        stride,
                        taps,
                        r,
                        x0,
                        &mut dst,
                    );
                } else {
                    forward_block::<T, { BLOCK / 2 }>(
                        &products,
                        channel_len,
                        stride,
                        taps,
                        r,
                        x0,
                        &mut dst,
                    );
                }
                x0 += block;
            }
        }
    }
}

/// `out[dk][x0 + i] += Σ_{c, dy, dx} w[c, dk, dy, dx] · P[c, r + dy, x0 + i + dx]`
/// for `B` consecutive outputs (clipped to the row) of the three output
/// rows that exist (scratch coordinates: output row `y` reads scratch rows
/// `r..r + 3` and columns `x0 + i .. x0 + i + 3`). The accumulators are
/// locals so they stay in registers.
#[inline(always)]
fn forward_block<T: Element, const B: usize>(
    products: &[T],
    channel_len: usize,
    stride: usize,
    taps: &[[T; 3]],
    r: usize,
    x0: usize,
    out: &mut [Option<&mut [T]>; 3],
) {
    let mut acc0 = [T::zero(); B];
    let mut acc1 = [T::zero(); B];
    let mut acc2 = [T::zero(); B];
    for (c, taps_c) in taps.chunks_exact(9).enumerate() {
        for dy in 0..3 {
            let row = &products[c * channel_len + (r + dy) * stride + x0..][..B + 2];
            for dx in 0..3 {
                let seg: &[T; B] = row[dx..dx + B].try_into().expect("B long");
                let [w0, w1, w2] = taps_c[dy * 3 + dx];
                for i in 0..B {
                    acc0[i] = seg[i].mul_add(w0, acc0[i]);
                    acc1[i] = seg[i].mul_add(w1, acc1[i]);
                    acc2[i] = seg[i].mul_add(w2, acc2[i]);
                }
            }
        }
    }
    for (dst, acc) in out.iter_mut().zip([&acc0, &acc1, &acc2]) {
        if let Some(row) = dst {
            for (o, &a) in row[x0..].iter_mut().zip(acc) {
                *o += a;
            }
        }
    }
}

/// The weights regrouped as `[C][dy·3 + dx][dk]`, so one product row feeds
/// the three output planes with three adjacent weights.
fn taps_by_plane<T: Element>(weight: &[T], channels: usize) -> Vec<[T; 3]> {
    let mut taps = vec![[T::zero(); 3]; channels * 9];
    for c in 0..channels {
        for dk in 0..3 {
            for s in 0..9 {
                taps[c * 9 + s][dk] = weight[c * 27 + dk * 9 + s];
            }
        }
    }
    taps
}
