//! Direct, register-blocked f32 convolution forward for x86-64 with AVX-512F
//! (runtime-detected; the portable im2col + GEMM path in `kernels.rs` is its twin).
//!
//! # Scheme
//!
//! The output is cut into *slots*: 16 consecutive columns (one `zmm` vector;
//! 8, one `ymm`, on the AVX2 twin) of one output row `(b, od, oh)`, the last
//! slot of a row masked to the row's end. `NV = 3` consecutive slots (usually 48 columns of one row; for narrow
//! rows, pieces of several rows) form a tile, and a tile is computed for
//! `COB = 8` output channels at a time, its 8 × 3 = 24 accumulators held in
//! registers through the whole reduction
//!
//! ```text
//! acc[c][v] = Σ_{ci} Σ_{kd, kh, kw} w[o0 + c, ci, kd, kh, kw] · x[b, ci, od·s_d + kd − p_d, oh·s_h + kh − p_h, ow_v·s_w + kw − p_w]
//! ```
//!
//! Per tap and input channel it loads the 3 input vectors once and broadcasts
//! the 8 weights, 24 FMAs per 11 loads, so the loop is FMA-bound. Padding is
//! never materialised: each tap's load carries a lane mask (zero where the tap
//! falls outside the input), and taps outside in every slot of a tile are
//! dropped from its tap table. A strided conv reads phase-split input rows
//! (`kernels::split_rows`) so every tap's columns are contiguous.
//!
//! The reduction order (ci, then taps in (kd, kh, kw) order) is fixed and each
//! output is computed by one thread, so the result does not depend on the
//! thread count. FMA rounds once per multiply-add, so results differ from the
//! portable path (separate multiply and add, GEMM's own order) by float32
//! rounding only; `tests.rs` bounds the difference against the f64 oracle.

use super::epilogue::Epilogue;
use super::kernels::{phase_start, split_rows, Geometry};
use crate::ops::parallel::SharedMut;
use rayon::prelude::*;
use std::arch::x86_64::*;

/// Output channels per register block.
pub(super) const COB: usize = 8;
/// Slots (vectors of 16 output columns) per register block.
pub(super) const NV: usize = 3;
const LANES: usize = 16;

/// Output channels from which this kernel is used (below it a block of 8
/// would be mostly padding; 1–2 channels have their own direct kernel).
pub(super) const MIN_C_OUT: usize = 8;

/// Whether the CPU runs this kernel, on AVX-512F or on its AVX2 + FMA twin
/// (`avx2.rs`) (cached by `is_x86_feature_detected!`).
pub(super) fn available() -> bool {
    Isa::best().is_some()
}

/// The instruction set a direct kernel runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Isa {
    /// 16-lane `zmm` kernels.
    Avx512,
    /// 8-lane `ymm` kernels (`avx2.rs`), the same schemes.
    Avx2,
}

impl Isa {
    /// The widest the CPU has, if any.
    pub(super) fn best() -> Option<Isa> {
        if std::is_x86_feature_detected!("avx512f") {
            Some(Isa::Avx512)
        } else if super::avx2::available() {
            Some(Isa::Avx2)
        } else {
            None
        }
    }
}

/// One slot: where its output goes and which columns it covers.
#[derive(Clone, Copy, Default)]
struct Slot {
    /// `b · c_out · out_plane + (od · H_out + oh) · W_out + ow0` (channel 0).
    y_off: usize,
    /// Offset of input plane `b`, channel 0, in `x`: `b · c_in · in_plane`.
    x_b: usize,
    od: usize,
    oh: usize,
    ow0: usize,
    /// Valid lanes (`0` for a padding slot of the last tile).
    lanes: usize,
}

/// One tap of one tile: its weight index and, per slot, the input offset
/// (relative to channel 0 of the slot's image) and the lane mask.
#[derive(Clone, Copy)]
pub(super) struct Tap {
    pub(super) tap: usize,
    pub(super) off: [isize; NV],
    pub(super) mask: [u16; NV],
}

/// `y [B, c_out, output] = ep(conv(x, w))` (bias and ReLU of the epilogue
/// applied in registers before the store), fully overwritten.
/// Requires `available()` and `g.c_out >= MIN_C_OUT` (checked by the caller).
pub(super) fn forward_f32(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    ep: &Epilogue<'_, f32>,
) {
    let isa = Isa::best().expect("caller checked available()");
    forward_f32_on(g, x, w, y, ep, isa);
}

/// [`forward_f32`] on the given instruction set (which the CPU must have).
pub(super) fn forward_f32_on(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    ep: &Epilogue<'_, f32>,
    isa: Isa,
) {
    let [kd_n, kh_n, kw_n] = g.kernel;
    let k_vol = kd_n * kh_n * kw_n;
    let (in_plane, out_plane) = (g.in_plane(), g.out_plane());
    let [_, h_out, w_out] = g.output;
    let [_, h_in, w_in] = g.input;
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, w_in, g.stride[2]);
        &split[..]
    } else {
        x
    };

    // Weights repacked [block][ci][tap][COB], zero-padded past c_out, so the
    // 8 broadcasts of one tap are contiguous.
    let blocks = g.c_out.div_ceil(COB);
    let mut wp = vec![0.0f32; blocks * g.c_in * k_vol * COB];
    for o in 0..g.c_out {
        let (blk, c) = (o / COB, o % COB);
        for ci in 0..g.c_in {
            for t in 0..k_vol {
                wp[((blk * g.c_in + ci) * k_vol + t) * COB + c] = w[(o * g.c_in + ci) * k_vol + t];
            }
        }
    }

    // The bias per channel, zero-padded to whole blocks.
    let bias: Option<Vec<f32>> = ep.bias.map(|b| {
        let mut padded = vec![0.0f32; blocks * COB];
        padded[..g.c_out].copy_from_slice(b);
        padded
    });
    let relu = ep.relu;

    // Per tap `kw`: valid output columns lo..hi and the (phase-split) input
    // column read by output column 0, `col0 + ow` for ow in lo..hi.
    let cols: Vec<(usize, usize, isize)> = (0..kw_n)
        .map(|kw| {
            let (lo, hi) = g.valid_columns(kw);
            let col0 = if lo < hi {
                phase_start(g, kw, lo) as isize - lo as isize
            } else {
                0
            };
            (lo, hi, col0)
        })
        .collect();

    // Columns per slot: a whole vector of the ISA. An AVX2 slot is 8 columns
    // (one `ymm`), so narrow rows waste fewer lanes than a 16-column slot
    // computed as two halves would; every output still sums in the same
    // (ci, tap) order, so the result is the same.
    let slot_lanes = match isa {
        Isa::Avx512 => LANES,
        Isa::Avx2 => super::avx2::LANES2,
    };
    let per_row = w_out.div_ceil(slot_lanes);
    let slots = g.batch * g.output[0] * h_out * per_row;
    let tiles = slots.div_ceil(NV);
    let slot = |index: usize| -> Slot {
        if index >= slots {
            return Slot::default();
        }
        let j = index % per_row;
        let row = index / per_row; // (b, od, oh)
        let oh = row % h_out;
        let od = (row / h_out) % g.output[0];
        let b = row / (h_out * g.output[0]);
        let ow0 = j * slot_lanes;
        Slot {
            y_off: b * g.c_out * out_plane + (od * h_out + oh) * w_out + ow0,
            x_b: b * g.c_in * in_plane,
            od,
            oh,
            ow0,
            lanes: (w_out - ow0).min(slot_lanes),
        }
    };

    // SAFETY: each tile stores only its own slots (below); no two tiles'
    // elements overlap.
    let y_ptr = unsafe { SharedMut::new(y) };
    let (x_ptr, w_ptr) = (x.as_ptr() as usize, wp.as_ptr() as usize);
    let bias = bias.as_deref();
    (0..tiles).into_par_iter().for_each_init(
        || Vec::with_capacity(k_vol),
        |taps: &mut Vec<Tap>, tile| {
            let s: [Slot; NV] = std::array::from_fn(|v| slot(tile * NV + v));
            // The slots' images may differ, so offsets are relative to the
            // first slot's image and the others carry the difference.
            let base = s[0].x_b;
            taps.clear();
            for kd in 0..kd_n {
                for kh in 0..kh_n {
                    // input row of each slot, if inside
                    let rows: [Option<usize>; NV] = std::array::from_fn(|v| {
                        if s[v].lanes == 0 {
                            return None;
                        }
                        let id = g.input_index(0, s[v].od, kd)?;
                        let ih = g.input_index(1, s[v].oh, kh)?;
                        Some(s[v].x_b - base + (id * h_in + ih) * w_in)
                    });
                    for (kw, &(lo, hi, col0)) in cols.iter().enumerate() {
                        let mut any = false;
                        let mut tap = Tap {
                            tap: (kd * kh_n + kh) * kw_n + kw,
                            off: [0; NV],
                            mask: [0; NV],
                        };
                        for v in 0..NV {
                            let Some(row) = rows[v] else { continue };
                            let ow0 = s[v].ow0;
                            // lanes l with lo <= ow0 + l < min(hi, ow0 + lanes)
                            let first = lo.saturating_sub(ow0).min(slot_lanes);
                            let end = hi.saturating_sub(ow0).min(s[v].lanes);
                            if first < end {
                                let m = ((1u32 << end) - 1) & !((1u32 << first) - 1);
                                tap.mask[v] = m as u16;
                                tap.off[v] = row as isize + col0 + ow0 as isize;
                                any = true;
                            }
                        }
                        if any {
                            taps.push(tap);
                        }
                    }
                }
            }
            let store: [(usize, usize); NV] = std::array::from_fn(|v| (s[v].y_off, s[v].lanes));
            for blk in 0..blocks {
                let co = (g.c_out - blk * COB).min(COB);
                // SAFETY: the CPU has `isa` (the caller checked `available()`);
                // every unmasked load lies inside `x` (the masks keep exactly the
                // lanes whose tap is inside the input), the weight reads inside
                // `wp`, and the stores cover only this tile's slots in channels
                // blk·8 .. blk·8 + co, which no other task writes.
                unsafe {
                    let kernel = match isa {
                        Isa::Avx512 => tile_kernel,
                        Isa::Avx2 => super::avx2::tile_kernel,
                    };
                    kernel(
                        (x_ptr as *const f32).add(base),
                        in_plane,
                        g.c_in,
                        taps,
                        (w_ptr as *const f32).add(blk * g.c_in * k_vol * COB),
                        k_vol,
                        y_ptr.ptr_at(blk * COB * out_plane),
                        out_plane,
                        co,
                        &store,
                        bias.map(|b| &b[blk * COB..][..COB]),
                        relu,
                    );
                }
            }
        },
    );
}

/// The register block: `acc[c][v] = Σ_ci Σ_taps w[c, ci, tap] · x[ci, tap, slot v]`,
/// then the epilogue in registers (`acc + bias[c]`, `max(·, 0)` if `relu`)
/// and masked stores of the first `co` channels.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn tile_kernel(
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
    let mut acc = [[_mm512_setzero_ps(); NV]; COB];
    for ci in 0..c_in {
        let xc = x.add(ci * in_plane);
        let wc = w.add(ci * k_vol * COB);
        for t in taps {
            let wt = wc.add(t.tap * COB);
            let mut xv = [_mm512_setzero_ps(); NV];
            #[allow(clippy::needless_range_loop)] // v indexes three arrays
            for v in 0..NV {
                // masked-out lanes are not accessed, so the address may lie
                // outside `x` for them (wrapping arithmetic, never dereferenced)
                xv[v] = _mm512_maskz_loadu_ps(t.mask[v], xc.wrapping_offset(t.off[v]));
            }
            for (c, acc_c) in acc.iter_mut().enumerate() {
                let wv = _mm512_set1_ps(*wt.add(c));
                for v in 0..NV {
                    acc_c[v] = _mm512_fmadd_ps(wv, xv[v], acc_c[v]);
                }
            }
        }
    }
    for (c, acc_c) in acc.iter().enumerate().take(co) {
        let bv = bias.map(|b| _mm512_set1_ps(b[c]));
        for v in 0..NV {
            let (off, lanes) = store[v];
            if lanes == 0 {
                continue;
            }
            let mut out = acc_c[v];
            if let Some(bv) = bv {
                out = _mm512_add_ps(out, bv);
            }
            if relu {
                out = super::epilogue::relu_m512(out);
            }
            let mask = ((1u32 << lanes) - 1) as u16;
            _mm512_mask_storeu_ps(y.add(c * out_plane + off), mask, out);
        }
    }
}
