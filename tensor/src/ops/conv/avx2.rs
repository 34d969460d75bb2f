//! AVX2 + FMA twins of the direct AVX-512 convolution kernels, chosen at run
//! time when the CPU lacks AVX-512F (`simd::Isa`): the same schemes on
//! 8-lane `ymm` vectors, with `vmaskmovps` (masked lanes are not accessed,
//! as with AVX-512 masks) for the padding.
//!
//! * [`tile_kernel`]: the forward register block of `simd.rs` on its tile
//!   and tap tables (`u16` lane masks), computed as 8-lane halves × groups of
//!   4 output channels, each `4 × 3` accumulators held through the whole
//!   reduction. `simd.rs` cuts 8-column slots for it, so only the first half
//!   runs (a 16-column slot's two halves wasted up to 14 of 16 lanes on the
//!   narrow rows of the U-Nets' deep levels). Every output still sums its products in
//!   (input channel, tap) order with one FMA each, so it equals the AVX-512
//!   kernel bit for bit.
//! * [`weight_block`]: the weight-gradient register block of
//!   `simd_backward.rs` (4 output channels × up to 3 taps, 8 column lanes).

use super::simd::{Tap, COB, NV};
use std::arch::x86_64::*;

/// Output channels per AVX2 register block (16 `ymm` registers: 4 × 3
/// accumulators, 3 inputs, 1 broadcast).
pub(super) const COB2: usize = 4;
pub(super) const LANES2: usize = 8;

/// Whether the CPU has AVX2 and FMA.
pub(super) fn available() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// The `vmaskmovps` mask of lanes `bits` (bit `l` set: lane `l` active).
#[inline(always)]
unsafe fn lane_mask(bits: u32) -> __m256i {
    let sel = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(bits as i32), sel), sel)
}

/// `bits` (lane `l` active if bit `l` set) as a `vmaskmovps` lane mask.
pub(super) fn mask_of(bits: u16) -> [i32; 8] {
    std::array::from_fn(|l| if bits >> l & 1 == 1 { -1 } else { 0 })
}

/// The forward register block of `simd::tile_kernel`, on AVX2 + FMA (same
/// arguments, same result).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn tile_kernel(
    x: *const f32,
    in_plane: usize,
    c_in: usize,
    taps: &[Tap],
    w: *const f32,
    k_vol: usize,
    y: *mut f32,
    out_plane: usize,
    co: usize,
    store: &[(usize, usize); NV],
    bias: Option<&[f32]>,
    relu: bool,
) {
    // the 8-lane masks of every tap and slot half, built once per tile
    let mut masks = Vec::with_capacity(taps.len() * 2 * NV);
    for h in 0..2 {
        for t in taps {
            for v in 0..NV {
                masks.push(lane_mask((t.mask[v] as u32 >> (8 * h)) & 0xff));
            }
        }
    }
    for h in 0..2 {
        if store.iter().all(|&(_, lanes)| lanes <= 8 * h) {
            continue;
        }
        let masks = &masks[h * taps.len() * NV..][..taps.len() * NV];
        for c0 in (0..co).step_by(COB2) {
            let mut acc = [[_mm256_setzero_ps(); NV]; COB2];
            for ci in 0..c_in {
                let xc = x.wrapping_add(ci * in_plane + 8 * h);
                let wc = w.add(ci * k_vol * COB + c0);
                for (t, m) in taps.iter().zip(masks.chunks_exact(NV)) {
                    let wt = wc.add(t.tap * COB);
                    let mut xv = [_mm256_setzero_ps(); NV];
                    for v in 0..NV {
                        // masked-out lanes are not accessed (wrapping address)
                        xv[v] = _mm256_maskload_ps(xc.wrapping_offset(t.off[v]), m[v]);
                    }
                    for (c, acc_c) in acc.iter_mut().enumerate() {
                        let wv = _mm256_broadcast_ss(&*wt.add(c));
                        for v in 0..NV {
                            acc_c[v] = _mm256_fmadd_ps(wv, xv[v], acc_c[v]);
                        }
                    }
                }
            }
            for (c, acc_c) in acc.iter().enumerate().take(co - c0) {
                let bv = bias.map(|b| _mm256_set1_ps(b[c0 + c]));
                for v in 0..NV {
                    let (off, lanes) = store[v];
                    let half = lanes.saturating_sub(8 * h).min(8);
                    if half == 0 {
                        continue;
                    }
                    // the epilogue, as in the AVX-512 block: + bias, then max(·, 0)
                    let mut out = acc_c[v];
                    if let Some(bv) = bv {
                        out = _mm256_add_ps(out, bv);
                    }
                    if relu {
                        out = super::epilogue::relu_m256(out);
                    }
                    let mask = lane_mask((1u32 << half) - 1);
                    _mm256_maskstore_ps(y.add((c0 + c) * out_plane + off + 8 * h), mask, out);
                }
            }
        }
    }
}

/// The weight-gradient block of `simd_backward::block_kernel` on AVX2 + FMA:
/// `co ≤ 4` output channels × `NK` taps, 8 column lanes; `cols` holds
/// `(offset, lane mask)` per 8-column vector and tap (row stride `kw_n`),
/// `row_masks` the lane mask of each vector of an output row (masks as
/// `vmaskmovps` wants them, see [`mask_of`]). Returns `[channel][tap]`
/// (channels ≥ `co`: unused).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn weight_block<const NK: usize>(
    x: *const f32,
    dy: *const f32,
    out_plane: usize,
    co: usize,
    rows: &[(usize, usize)],
    cols: &[(isize, [i32; 8])],
    kw_n: usize,
    row_masks: &[[i32; 8]],
) -> [[f32; 3]; COB2] {
    let mut acc = [_mm256_setzero_ps(); COB2 * 3];
    let ch: [usize; COB2] = std::array::from_fn(|c| c.min(co - 1) * out_plane);
    for &(x_off, y_off) in rows {
        let xr = x.add(x_off);
        let yr = dy.add(y_off);
        for (j, row_mask) in row_masks.iter().enumerate() {
            let m = _mm256_loadu_si256(row_mask.as_ptr() as *const __m256i);
            let cj = cols.as_ptr().add(j * kw_n);
            let mut xv = [_mm256_setzero_ps(); 3];
            for (k, v) in xv.iter_mut().enumerate().take(NK) {
                let (off, mask) = &*cj.add(k);
                let mask = _mm256_loadu_si256(mask.as_ptr() as *const __m256i);
                // masked-out lanes are not accessed (address may lie outside)
                *v = _mm256_maskload_ps(xr.wrapping_offset(*off), mask);
            }
            let yj = yr.add(j * LANES2);
            for c in 0..COB2 {
                let d = _mm256_maskload_ps(yj.add(ch[c]), m);
                for k in 0..NK {
                    acc[c * NK + k] = _mm256_fmadd_ps(d, xv[k], acc[c * NK + k]);
                }
            }
        }
    }
    let mut out = [[0.0f32; 3]; COB2];
    let mut lanes = [0.0f32; LANES2];
    for (c, o) in out.iter_mut().enumerate() {
        for k in 0..NK {
            _mm256_storeu_ps(lanes.as_mut_ptr(), acc[c * NK + k]);
            let mut n = LANES2;
            while n > 1 {
                n /= 2;
                for l in 0..n {
                    lanes[l] += lanes[l + n];
                }
            }
            o[k] = lanes[0];
        }
    }
    out
}
