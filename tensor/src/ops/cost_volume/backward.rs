//! The backward kernel of the fused cost (see the parent module's docs).

use super::coords::{channels_last, gather_channels, scatter_channels, Projector};
use super::{
    check_d_out, check_inputs, padded_stride, register_block, rows_per_tile, Dims, Homography,
    BLOCK,
};
use crate::element::Element;
use crate::error::Result;
use crate::ops::bilinear::Corners;
use crate::ops::parallel::SharedMut;
use crate::ops::simd::simd_dispatch;
use crate::ops::transpose::transpose;
use crate::Tensor;
use rayon::prelude::*;

/// Private `d_src` accumulators per image: a fixed count (not the thread
/// count), so the summation order — and the result — never depends on it.
const BACKWARD_GROUPS: usize = 4;

/// Channels handled together in the backward convolution kernels (one load of
/// `G` feeds this many multiply-adds).
const CHANNEL_BLOCK: usize = 4;

/// The gradients of [`cost_volume`]: `(d_ref_feat [B, C, H, W], d_src_feat
/// [B, C, H, W], d_weight [1, C, 3, 3, 3])` for `d_out [B, 1, D, H, W]`
/// (returned fresh, not accumulated). The warp gets no gradient (SPEC §4.2).
/// The sampled and product planes are recomputed, never saved.
pub fn cost_volume_backward<T: Element>(
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
    weight: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "cost_volume_backward";
    let d = check_inputs(op, ref_feat, src_feat, homographies, hypotheses, weight)?;
    check_d_out(op, &d, d_out.shape())?;
    let (channels, plane) = (d.channels, d.plane());
    let image = channels * plane;
    let mut d_ref = vec![T::zero(); d.batch * image];
    let mut d_src = vec![T::zero(); d.batch * image];
    let mut d_weight = vec![0.0f64; channels * 27];
    if channels > 0 && d.depth > 0 {
        let rows = rows_per_tile(d.height);
        let tiles = d.height.div_ceil(rows);
        let groups = BACKWARD_GROUPS.min(tiles);
        // SAFETY: the task of a tile owns rows y0..y1 of every channel of
        // image `b` in `d_ref` and takes only those (backward_tile_body).
        let d_ref_ptr = unsafe { SharedMut::new(&mut d_ref) };
        let src_last = channels_last(src_feat.data(), &d);
        let inputs = (
            ref_feat.data(),
            &src_last[..],
            hypotheses.data(),
            d_out.data(),
        );
        let block = register_block();
        for b in 0..d.batch {
            let proj = Projector::new(&homographies[b], d.height, d.width);
            // Per group: d_src channels-last [H·W, C] and d_w [C, 27].
            let partials: Vec<(Vec<T>, Vec<f64>)> = (0..groups)
                .into_par_iter()
                .map(|g| {
                    let mut d_src_acc = vec![T::zero(); image];
                    let mut d_w_acc = vec![0.0f64; channels * 27];
                    for tile in g * tiles / groups..(g + 1) * tiles / groups {
                        let y0 = tile * rows;
                        let y1 = (y0 + rows).min(d.height);
                        backward_tile(
                            &d,
                            &proj,
                            inputs,
                            weight.data(),
                            b,
                            (y0, y1),
                            rows,
                            block,
                            d_ref_ptr,
                            &mut d_src_acc,
                            &mut d_w_acc,
                        );
                    }
                    (d_src_acc, d_w_acc)
                })
                .collect();
            // Reduce the private accumulators in group order, back to [C, H, W].
            d_src[b * image..][..image]
                .par_chunks_mut(plane)
                .enumerate()
                .for_each(|(c, dst)| {
                    for (acc, _) in &partials {
                        for (p, o) in dst.iter_mut().enumerate() {
                            *o += acc[p * channels + c];
                        }
                    }
                });
            for (_, d_w) in &partials {
                for (o, &v) in d_weight.iter_mut().zip(d_w) {
                    *o += v;
                }
            }
        }
    }
    let shape = [d.batch, channels, d.height, d.width];
    Ok((
        Tensor::from_vec(&shape, d_ref)?,
        Tensor::from_vec(&shape, d_src)?,
        Tensor::from_vec(
            &[1, channels, 3, 3, 3],
            d_weight.into_iter().map(T::of).collect(),
        )?,
    ))
}

simd_dispatch!(fma: backward_tile => backward_tile_body(
    d: &Dims,
    proj: &Projector<T>,
    inputs: (&[T], &[T], &[T], &[T]),
    weight: &[T],
    b: usize,
    y_range: (usize, usize),
    rows: usize,
    block: usize,
    d_ref: SharedMut<'_, T>,
    d_src_acc: &mut [T],
    d_w_acc: &mut [f64],
));

/// One task of the backward: the gradient contributions of the product
/// volume's rows `y0..y1` (every plane) of image `b`. `src_last` and
/// `d_src_acc` are channels-last (`[H·W, C]` per image). The convolution
/// loops run in register blocks of `block` columns ([`register_block`]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_tile_body<T: Element>(
    d: &Dims,
    proj: &Projector<T>,
    (ref_feat, src_last, hyp, d_out): (&[T], &[T], &[T], &[T]),
    weight: &[T],
    b: usize,
    (y0, y1): (usize, usize),
    rows: usize,
    block: usize,
    d_ref: SharedMut<'_, T>,
    d_src_acc: &mut [T],
    d_w_acc: &mut [f64],
) {
    let (w, plane, channels) = (d.width, d.plane(), d.channels);
    let stride = padded_stride(w);
    let row_len = stride - 2; // a whole number of blocks
                              // G planes j − 1, j, j + 1 with a one-row halo, ring slot (plane + 1) % 3;
                              // slot row r ↔ image row y0 − 1 + r, column x + 1 ↔ image column x.
    let g_rows = rows + 2;
    let slot_len = g_rows * stride;
    let mut ring = vec![T::zero(); 3 * slot_len];
    let stage = |ring: &mut [T], p: usize| {
        // `p` is the plane index + 1 (0 = the zero plane before plane 0).
        let slot = &mut ring[(p % 3) * slot_len..][..slot_len];
        slot.fill(T::zero());
        let Some(k) = p.checked_sub(1).filter(|&k| k < d.depth) else {
            return;
        };
        let g_k = &d_out[(b * d.depth + k) * plane..][..plane];
        for (r, dst) in slot.chunks_exact_mut(stride).enumerate() {
            let Some(y) = (y0 + r).checked_sub(1).filter(|&y| y < d.height) else {
                continue;
            };
            dst[1..=w].copy_from_slice(&g_k[y * w..][..w]);
        }
    };
    stage(&mut ring, 0);
    stage(&mut ring, 1);
    let rays = proj.rays(y0..y1);
    let mut corners = vec![Corners::default(); w];
    let (mut ix, mut iy) = (vec![T::zero(); w], vec![T::zero(); w]);
    // dV and V of one row, per channel, padded to whole blocks with zeros.
    let mut d_v = vec![T::zero(); channels * row_len];
    let mut v = vec![T::zero(); channels * row_len];
    // S and ref·dV of one row, channels last [W, C] (for the gathers and
    // scatters) and channels first [C, row_len] (for the per-channel loop).
    let mut samples = vec![T::zero(); w * channels];
    let mut d_samples = vec![T::zero(); w * channels];
    let mut s_rows = vec![T::zero(); channels * row_len];
    let mut g_rows = vec![T::zero(); channels * row_len];
    // d_w lane partial sums [C · 27][BLOCK], flushed to `d_w_acc` per plane.
    let mut d_w_lanes = vec![[T::zero(); BLOCK]; channels * 27];
    let ref_b = &ref_feat[b * channels * plane..][..channels * plane];
    let src_b = &src_last[b * channels * plane..][..channels * plane];
    for j in 0..d.depth {
        stage(&mut ring, j + 2);
        // Taps whose G plane j − dk + 1 exists: (tap, offset of its shifted
        // row start relative to the slot row of image row y − 1).
        let taps: Vec<(usize, usize)> = (0..27)
            .filter_map(|tap| {
                let (dk, dy, dx) = (tap / 9, tap / 3 % 3, tap % 3);
                let p = (j + 2)
                    .checked_sub(dk)
                    .filter(|&p| p >= 1 && p <= d.depth)?;
                Some((tap, (p % 3) * slot_len + (2 - dy) * stride + 2 - dx))
            })
            .collect();
        let hyp_j = &hyp[(b * d.depth + j) * plane..][..plane];
        for y in y0..y1 {
            let r = y - y0;
            // 1. dV of row y for every channel (the adjoint convolution).
            let mut c = 0;
            while c < channels {
                if c + CHANNEL_BLOCK <= channels {
                    let d_v_block = &mut d_v[c * row_len..][..CHANNEL_BLOCK * row_len];
                    if block == BLOCK {
                        adjoint_rows4::<T, BLOCK>(&ring, r * stride, &taps, weight, c, d_v_block);
                    } else {
                        adjoint_rows4::<T, { BLOCK / 2 }>(
                            &ring,
                            r * stride,
                            &taps,
                            weight,
                            c,
                            d_v_block,
                        );
                    }
                    c += CHANNEL_BLOCK;
                } else {
                    let d_v_row = &mut d_v[c * row_len..][..row_len];
                    adjoint_rows1::<T, { BLOCK / 2 }>(&ring, r * stride, &taps, weight, c, d_v_row);
                    c += 1;
                }
            }
            // 2. Resample S, form V, and send dV to d_ref and d_src.
            let depth_row = &hyp_j[y * w..][..w];
            proj.row_corners(&rays, y, depth_row, (&mut ix, &mut iy), &mut corners);
            for (s_x, corner) in samples.chunks_exact_mut(channels).zip(&corners) {
                gather_channels(src_b, corner, s_x);
            }
            // Per channel (channels first, so the loop vectorises along x).
            transpose(&samples, channels, w, channels, &mut s_rows, row_len);
            for c in 0..channels {
                let ref_row = &ref_b[c * plane + y * w..][..w];
                // Row y of channel c of image b: owned by this tile's task.
                let d_ref_row = d_ref.slice((b * channels + c) * plane + y * w, w);
                let d_v_row = &d_v[c * row_len..][..w];
                let s_row = &s_rows[c * row_len..][..w];
                let v_row = &mut v[c * row_len..][..w];
                let g_row = &mut g_rows[c * row_len..][..w];
                for x in 0..w {
                    let s = s_row[x];
                    v_row[x] = ref_row[x] * s;
                    d_ref_row[x] += d_v_row[x] * s;
                    g_row[x] = d_v_row[x] * ref_row[x];
                }
            }
            transpose(&g_rows, row_len, channels, w, &mut d_samples, channels);
            for (g_x, corner) in d_samples.chunks_exact(channels).zip(&corners) {
                scatter_channels(d_src_acc, corner, g_x);
            }
            // 3. d_w += V row · shifted G rows.
            let mut c = 0;
            while c < channels {
                if c + CHANNEL_BLOCK <= channels {
                    let v_block = &v[c * row_len..][..CHANNEL_BLOCK * row_len];
                    let d_w_block = &mut d_w_lanes[c * 27..][..CHANNEL_BLOCK * 27];
                    if block == BLOCK {
                        weight_rows4::<T, BLOCK>(&ring, r * stride, &taps, v_block, d_w_block);
                    } else {
                        weight_rows4::<T, { BLOCK / 2 }>(
                            &ring,
                            r * stride,
                            &taps,
                            v_block,
                            d_w_block,
                        );
                    }
                    c += CHANNEL_BLOCK;
                } else {
                    let v_row = &v[c * row_len..][..row_len];
                    weight_rows1(
                        &ring,
                        r * stride,
                        &taps,
                        v_row,
                        &mut d_w_lanes[c * 27..][..27],
                    );
                    c += 1;
                }
            }
        }
        flush_weight_lanes(&mut d_w_lanes, d_w_acc);
    }
}

/// The shifted, zero-padded `d_out` row segment of one tap at column `x0`,
/// `B` long.
#[inline(always)]
fn tap_segment<T: Element, const B: usize>(
    ring: &[T],
    row_offset: usize,
    tap_offset: usize,
    x0: usize,
) -> &[T; B] {
    ring[row_offset + tap_offset + x0..][..B]
        .try_into()
        .expect("B long")
}

/// `d_v[n][x] = Σ_taps w[c0 + n, tap] · G_tap[x]` for 4 channels of one row
/// (`d_v` is 4 rows of whole blocks), `B` columns at a time. Four named
/// accumulators, so they stay in registers.
#[inline(always)]
fn adjoint_rows4<T: Element, const B: usize>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    weight: &[T],
    c0: usize,
    d_v: &mut [T],
) {
    let row_len = d_v.len() / 4;
    let w_c = |n: usize, tap: usize| weight[(c0 + n) * 27 + tap];
    let mut x0 = 0;
    while x0 < row_len {
        let mut acc0 = [T::zero(); B];
        let mut acc1 = [T::zero(); B];
        let mut acc2 = [T::zero(); B];
        let mut acc3 = [T::zero(); B];
        for &(tap, offset) in taps {
            let seg = tap_segment::<T, B>(ring, row_offset, offset, x0);
            let (w0, w1, w2, w3) = (w_c(0, tap), w_c(1, tap), w_c(2, tap), w_c(3, tap));
            for i in 0..B {
                acc0[i] = seg[i].mul_add(w0, acc0[i]);
                acc1[i] = seg[i].mul_add(w1, acc1[i]);
                acc2[i] = seg[i].mul_add(w2, acc2[i]);
                acc3[i] = seg[i].mul_add(w3, acc3[i]);
            }
        }
        for (n, acc) in [&acc0, &acc1, &acc2, &acc3].into_iter().enumerate() {
            d_v[n * row_len + x0..][..B].copy_from_slice(acc);
        }
        x0 += B;
    }
}

/// [`adjoint_rows4`] for one channel.
#[inline(always)]
fn adjoint_rows1<T: Element, const B: usize>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    weight: &[T],
    c: usize,
    d_v: &mut [T],
) {
    let mut x0 = 0;
    while x0 < d_v.len() {
        let mut acc = [T::zero(); B];
        for &(tap, offset) in taps {
            let seg = tap_segment::<T, B>(ring, row_offset, offset, x0);
            let wt = weight[c * 27 + tap];
            for i in 0..B {
                acc[i] = seg[i].mul_add(wt, acc[i]);
            }
        }
        d_v[x0..][..B].copy_from_slice(&acc);
        x0 += B;
    }
}

/// `d_w[n · 27 + tap][i] += Σ_{x ≡ i} v[n][x] · G_tap[x]` for 4 channels of
/// one row, kept as `BLOCK` lane partial sums (`v` is 4 rows of whole blocks,
/// zero past `W`); [`flush_weight_lanes`] reduces them. The lanes are swept
/// `B` at a time (`B` divides `BLOCK`), each over the whole row, so every
/// lane adds its columns in the same order whatever `B` is.
#[inline(always)]
fn weight_rows4<T: Element, const B: usize>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    v: &[T],
    d_w: &mut [[T; BLOCK]],
) {
    let row_len = v.len() / 4;
    let v_seg =
        |n: usize, x: usize| -> &[T; B] { v[n * row_len + x..][..B].try_into().expect("B long") };
    let lanes = |d_w: &[[T; BLOCK]], k: usize, l0: usize| -> [T; B] {
        d_w[k][l0..l0 + B].try_into().expect("B long")
    };
    for &(tap, offset) in taps {
        for l0 in (0..BLOCK).step_by(B) {
            let [mut acc0, mut acc1, mut acc2, mut acc3] = [
                lanes(d_w, tap, l0),
                lanes(d_w, 27 + tap, l0),
                lanes(d_w, 2 * 27 + tap, l0),
                lanes(d_w, 3 * 27 + tap, l0),
            ];
            let mut x0 = 0;
            while x0 < row_len {
                let x = x0 + l0;
                let seg = tap_segment::<T, B>(ring, row_offset, offset, x);
                let (v0, v1, v2, v3) = (v_seg(0, x), v_seg(1, x), v_seg(2, x), v_seg(3, x));
                for i in 0..B {
                    acc0[i] = v0[i].mul_add(seg[i], acc0[i]);
                    acc1[i] = v1[i].mul_add(seg[i], acc1[i]);
                    acc2[i] = v2[i].mul_add(seg[i], acc2[i]);
                    acc3[i] = v3[i].mul_add(seg[i], acc3[i]);
                }
                x0 += BLOCK;
            }
            for (n, acc) in [acc0, acc1, acc2, acc3].into_iter().enumerate() {
                d_w[n * 27 + tap][l0..l0 + B].copy_from_slice(&acc);
            }
        }
    }
}

/// [`weight_rows4`] for one channel.
#[inline(always)]
fn weight_rows1<T: Element>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    v: &[T],
    d_w: &mut [[T; BLOCK]],
) {
    for &(tap, offset) in taps {
        let mut acc = d_w[tap];
        let mut x0 = 0;
        while x0 < v.len() {
            let seg = tap_segment::<T, BLOCK>(ring, row_offset, offset, x0);
            let v_x: &[T; BLOCK] = v[x0..][..BLOCK].try_into().expect("BLOCK long");
            for i in 0..BLOCK {
                acc[i] = v_x[i].mul_add(seg[i], acc[i]);
            }
            x0 += BLOCK;
        }
        d_w[tap] = acc;
    }
}

/// `d_w[k] += Σ_i lanes[k][i]` in `f64`, then zeroes the lanes. Called once
/// per plane, so the `T` lane sums run over one tile of rows only.
fn flush_weight_lanes<T: Element>(lanes: &mut [[T; BLOCK]], d_w: &mut [f64]) {
    for (acc, o) in lanes.iter_mut().zip(d_w) {
        *o += acc.iter().map(|a| a.as_f64()).sum::<f64>();
        *acc = [T::zero(); BLOCK];
    }
}
