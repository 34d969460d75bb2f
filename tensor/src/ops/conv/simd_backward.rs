//! Direct AVX-512F kernels for the backward passes of f32 convolutions
//! (runtime-detected; the portable GEMM kernels in `kernels.rs` are their
//! twins).
//!
//! # Strided adjoint by phases (sub-pixel decomposition)
//!
//! The adjoint of a stride-`s` convolution (its input gradient, and the
//! transposed convolution's forward) is, along one axis,
//!
//! ```text
//! dx[z] = Σ_{j, κ : j·s − p + κ = z} dy[j] · w[κ]
//! ```
//!
//! Split the outputs by phase, `z = q + s·m` (`q < s`): only the taps
//! `κ = κ₀ + s·t` with `κ₀ = (q + p) mod s` reach phase `q`, and they read
//! `j = c + m − t` with `c = ⌊(q + p)/s⌋`. With the taps flipped
//! (`u = T − 1 − t`, `T = ⌈(k − κ₀)/s⌉` taps) that is a stride-1 correlation
//!
//! ```text
//! dx_q[m] = Σ_u dy[m − pad + u] · w[κ₀ + s·(T − 1 − u)],     pad = T − 1 − c
//! ```
//!
//! so each phase (one per axis combination, `s³` in 3-D) runs on the direct
//! forward kernel of `simd.rs` with its own small flipped, channel-swapped
//! weight; no zero is inserted and no multiply is wasted. The phases of the
//! last axis are computed into buffers and interleaved row by row into `dx`
//! (for stride 2, `dx row = p₀[0], p₁[0], p₀[1], …`). A phase with `pad < 0`
//! (padding larger than the kernel reaches) is not supported here and the
//! caller falls back to the portable path.
//!
//! # Weight gradient
//!
//! ```text
//! dW[o, i, kd, kh, kw] = Σ_{b, od, oh, ow} dy[b, o, od, oh, ow] · x[b, i, od·s_d + kd − p_d, oh·s_h + kh − p_h, ow·s_w + kw − p_w]
//! ```
//!
//! A register block holds 8 output channels × up to 3 taps `kw` (24 `zmm`
//! accumulators of 16 column lanes). Per 16 output columns of one output row
//! it loads the 8 `dy` vectors and the 3 shifted input vectors (masked to the
//! columns whose tap lies inside the input; strided convs read phase-split
//! rows as the forward does) and does 24 FMAs. The rows of `(b, od, oh)` are
//! cut into fixed chunks (a size from the geometry only); a chunk sums its
//! rows in order, reduces the lanes (a fixed tree) and adds into its group's
//! partial `dW`; the fixed groups of `fold_groups` are summed in group order.
//! So the result is the same on any thread count.

use super::avx2::{self, COB2, LANES2};
use super::kernels::{phase_start, split_rows, Geometry};
use super::simd::{self, Isa};
use super::Epilogue;
use crate::ops::strided::{fold_groups, sum_partials};
use rayon::prelude::*;
use std::arch::x86_64::*;

const LANES: usize = 16;
/// Output channels per weight-gradient register block.
const COB: usize = 8;
/// Taps `kw` per weight-gradient register block.
const KWB: usize = 3;
/// `dy` elements (all output channels) per weight-gradient chunk: the chunk's
/// `dy` rows stay in L2 while every (input channel, tap) pass re-reads them.
const CHUNK_ELEMENTS: usize = 1 << 17;

/// One phase `q` of one axis of a strided adjoint (see the module docs).
#[derive(Clone, Copy, Debug)]
struct AxisPhase {
    q: usize,
    /// `κ₀`: the first tap reaching this phase.
    first_tap: usize,
    /// `T`: taps reaching this phase (0: the phase is all zeros).
    taps: usize,
    /// Padding of the phase's stride-1 correlation.
    pad: usize,
    /// Outputs of this phase, `⌈(n − q)/s⌉`.
    len: usize,
}

/// The phases of axis `a`, or `None` if one needs a negative padding.
fn axis_phases(g: &Geometry, a: usize) -> Option<Vec<AxisPhase>> {
    let (s, p, k, n) = (g.stride[a], g.padding[a], g.kernel[a], g.input[a]);
    let mut out = Vec::with_capacity(s);
    for q in 0..s.min(n) {
        let first_tap = (q + p) % s;
        let taps = if first_tap < k {
            (k - first_tap).div_ceil(s)
        } else {
            0
        };
        let c = (q + p) / s;
        if taps > 0 && c > taps - 1 {
            return None;
        }
        out.push(AxisPhase {
            q,
            first_tap,
            taps,
            pad: if taps > 0 { taps - 1 - c } else { 0 },
            len: (n - q).div_ceil(s),
        });
    }
    Some(out)
}

/// Whether [`adjoint_strided_f32`] handles this geometry (every phase has a
/// non-negative padding).
pub(super) fn strided_adjoint_supported(g: &Geometry) -> bool {
    (0..3).all(|a| axis_phases(g, a).is_some())
}

/// `dx [B, c_in, input] = convᵀ(dy [B, c_out, output], w [c_out, c_in, kernel])`
/// for any stride, by phases on the direct forward kernel. `dx` must come in
/// zeroed (phases no tap reaches are left as they are). Requires
/// `simd::available()`, `g.c_in >= simd::MIN_C_OUT` and
/// [`strided_adjoint_supported`].
pub(super) fn adjoint_strided_f32(g: &Geometry, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    let isa = Isa::best().expect("caller checked simd::available()");
    adjoint_strided_f32_on(g, dy, w, dx, isa);
}

/// [`adjoint_strided_f32`] on the given instruction set (which the CPU must have).
pub(super) fn adjoint_strided_f32_on(
    g: &Geometry,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    isa: Isa,
) {
    let phases: Vec<Vec<AxisPhase>> = (0..3)
        .map(|a| axis_phases(g, a).expect("caller checked strided_adjoint_supported"))
        .collect();
    let k_vol: usize = g.kernel.iter().product();
    let [_, h_in, w_in] = g.input;
    let s_w = g.stride[2];
    // One buffer per phase of the last axis [B, c_in, len_d, len_h, len_w],
    // sized for the longest phases (q = 0) and reused by every (qd, qh).
    let mut bufs: Vec<Vec<f32>> = phases[2]
        .iter()
        .map(|pw| vec![0.0f32; g.batch * g.c_in * phases[0][0].len * phases[1][0].len * pw.len])
        .collect();
    for pd in &phases[0] {
        for ph in &phases[1] {
            if pd.taps == 0 || ph.taps == 0 {
                continue;
            }
            for (pw, buf) in phases[2].iter().zip(bufs.iter_mut()) {
                if pw.taps == 0 {
                    continue;
                }
                let ax = [pd, ph, pw];
                let pg = Geometry {
                    batch: g.batch,
                    c_in: g.c_out,
                    c_out: g.c_in,
                    input: g.output,
                    kernel: [pd.taps, ph.taps, pw.taps],
                    stride: [1; 3],
                    padding: [pd.pad, ph.pad, pw.pad],
                    output: [pd.len, ph.len, pw.len],
                };
                // w̃[i, o, u] = w[o, i, κ₀ + s·(T − 1 − u)] per axis
                let sub_vol = pd.taps * ph.taps * pw.taps;
                let mut sub = vec![0.0f32; g.c_in * g.c_out * sub_vol];
                let tap_of =
                    |a: usize, u: usize| ax[a].first_tap + g.stride[a] * (ax[a].taps - 1 - u);
                for o in 0..g.c_out {
                    for i in 0..g.c_in {
                        let src = &w[(o * g.c_in + i) * k_vol..][..k_vol];
                        let dst = &mut sub[(i * g.c_out + o) * sub_vol..][..sub_vol];
                        let mut t = 0;
                        for ud in 0..pd.taps {
                            for uh in 0..ph.taps {
                                for uw in 0..pw.taps {
                                    let kappa = (tap_of(0, ud) * g.kernel[1] + tap_of(1, uh))
                                        * g.kernel[2]
                                        + tap_of(2, uw);
                                    dst[t] = src[kappa];
                                    t += 1;
                                }
                            }
                        }
                    }
                }
                let n = g.batch * g.c_in * pg.out_plane();
                simd::forward_f32_on(&pg, dy, &sub, &mut buf[..n], &Epilogue::none(), isa);
            }
            // interleave: dx row (b, i, pd.q + s_d·md, ph.q + s_h·mh) from the phase rows
            let srcs: Vec<(usize, Option<&[f32]>)> = phases[2]
                .iter()
                .zip(&bufs)
                .map(|(pw, b)| (pw.len, (pw.taps > 0).then_some(&b[..])))
                .collect();
            let (s_d, s_h) = (g.stride[0], g.stride[1]);
            dx.par_chunks_mut(h_in * w_in)
                .enumerate()
                .for_each(|(index, dx_plane)| {
                    // index runs over (b, i, z_d)
                    let z_d = index % g.input[0];
                    if z_d % s_d != pd.q {
                        return;
                    }
                    let (bi, md) = (index / g.input[0], z_d / s_d);
                    for (mh, dx_row) in dx_plane
                        .chunks_exact_mut(w_in)
                        .skip(ph.q)
                        .step_by(s_h)
                        .enumerate()
                    {
                        let row = (bi * pd.len + md) * ph.len + mh;
                        interleave_row(dx_row, &srcs, row, s_w);
                    }
                });
        }
    }
}

/// `dst[z] = src[z mod s][row, z div s]` where the phase exists; phases no
/// tap reaches keep `dst`'s zeros.
fn interleave_row(dst: &mut [f32], srcs: &[(usize, Option<&[f32]>)], row: usize, s: usize) {
    if s == 1 {
        if let Some(src) = srcs[0].1 {
            dst.copy_from_slice(&src[row * dst.len()..][..dst.len()]);
        }
        return;
    }
    if let (2, [(l0, Some(p0)), (l1, Some(p1))]) = (s, srcs) {
        let (p0, p1) = (&p0[row * l0..][..*l0], &p1[row * l1..][..*l1]);
        let mut pairs = dst.chunks_exact_mut(2);
        for ((pair, &a), &b) in (&mut pairs).zip(p0).zip(p1) {
            pair[0] = a;
            pair[1] = b;
        }
        if let [last] = pairs.into_remainder() {
            *last = p0[l0 - 1];
        }
        return;
    }
    for (q, &(len, src)) in srcs.iter().enumerate() {
        let Some(src) = src else { continue };
        for (d, &v) in dst[q..].iter_mut().step_by(s).zip(&src[row * len..][..len]) {
            *d = v;
        }
    }
}

/// `dW [c_out, c_in, kernel] = Σ dy ⊗ x` (see the module docs). Requires
/// `simd::available()`.
pub(super) fn weight_grad_f32(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let isa = Isa::best().expect("caller checked simd::available()");
    weight_grad_f32_on(g, x, dy, isa)
}

/// [`weight_grad_f32`] on the given instruction set (which the CPU must
/// have): 8 channels × 16 lanes per block on AVX-512, 4 × 8 on AVX2.
pub(super) fn weight_grad_f32_on(g: &Geometry, x: &[f32], dy: &[f32], isa: Isa) -> Vec<f32> {
    let (lanes_n, cob) = match isa {
        Isa::Avx512 => (LANES, COB),
        Isa::Avx2 => (LANES2, COB2),
    };
    let [kd_n, kh_n, kw_n] = g.kernel;
    let k_vol = kd_n * kh_n * kw_n;
    let (in_plane, out_plane) = (g.in_plane(), g.out_plane());
    let [d_out, h_out, w_out] = g.output;
    let [_, h_in, w_in] = g.input;
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, w_in, g.stride[2]);
        &split[..]
    } else {
        x
    };
    // Per 16-column vector j of an output row and tap kw: the offset of its
    // first lane in the (phase-split) input row and the mask of the lanes
    // whose tap lies inside the input.
    let per_row = w_out.div_ceil(lanes_n);
    let mut cols = vec![(0isize, 0u16); per_row * kw_n];
    for kw in 0..kw_n {
        let (lo, hi) = g.valid_columns(kw);
        let col0 = if lo < hi {
            phase_start(g, kw, lo) as isize - lo as isize
        } else {
            0
        };
        for j in 0..per_row {
            let ow0 = j * lanes_n;
            let lanes = (w_out - ow0).min(lanes_n);
            let first = lo.saturating_sub(ow0).min(lanes_n);
            let end = hi.saturating_sub(ow0).min(lanes);
            if first < end {
                let m = ((1u32 << end) - 1) & !((1u32 << first) - 1);
                cols[j * kw_n + kw] = (col0 + ow0 as isize, m as u16);
            }
        }
    }
    let row_masks: Vec<u16> = (0..per_row)
        .map(|j| ((1u32 << (w_out - j * lanes_n).min(lanes_n)) - 1) as u16)
        .collect();
    // the same tables as `vmaskmovps` masks for the AVX2 block
    let cols2: Vec<(isize, [i32; 8])> = match isa {
        Isa::Avx2 => cols.iter().map(|&(o, m)| (o, avx2::mask_of(m))).collect(),
        Isa::Avx512 => Vec::new(),
    };
    let row_masks2: Vec<[i32; 8]> = match isa {
        Isa::Avx2 => row_masks.iter().map(|&m| avx2::mask_of(m)).collect(),
        Isa::Avx512 => Vec::new(),
    };

    let rows = g.batch * d_out * h_out;
    let chunk_rows = (CHUNK_ELEMENTS / g.c_out / w_out).max(1);
    let chunks = rows.div_ceil(chunk_rows);
    let blocks = g.c_out.div_ceil(cob);
    let w_len = g.c_out * g.c_in * k_vol;
    let partials = fold_groups(
        chunks,
        || vec![Vec::new(); kd_n * kh_n],
        || vec![0.0f32; w_len],
        |row_lists: &mut Vec<Vec<(usize, usize)>>, acc: &mut Vec<f32>, chunk| {
            // Per (kd, kh): the chunk's rows whose tap row lies inside the
            // input, as (x offset at channel 0, dy offset at channel 0).
            for (kdh, list) in row_lists.iter_mut().enumerate() {
                let (kd, kh) = (kdh / kh_n, kdh % kh_n);
                list.clear();
                for r in chunk * chunk_rows..((chunk + 1) * chunk_rows).min(rows) {
                    let oh = r % h_out;
                    let od = (r / h_out) % d_out;
                    let b = r / (h_out * d_out);
                    let (Some(id), Some(ih)) = (g.input_index(0, od, kd), g.input_index(1, oh, kh))
                    else {
                        continue;
                    };
                    list.push((
                        b * g.c_in * in_plane + (id * h_in + ih) * w_in,
                        b * g.c_out * out_plane + (od * h_out + oh) * w_out,
                    ));
                }
            }
            // input channel outer: its rows stay in L2 while every block of
            // output channels (whose dy rows the chunk keeps in L2) reads them
            for ci in 0..g.c_in {
                for blk in 0..blocks {
                    let co = (g.c_out - blk * cob).min(cob);
                    for (kdh, list) in row_lists.iter().enumerate() {
                        if list.is_empty() {
                            continue;
                        }
                        for kw0 in (0..kw_n).step_by(KWB) {
                            let nk = (kw_n - kw0).min(KWB);
                            // SAFETY: the CPU has `isa` (caller checked);
                            // every row offset plus an unmasked lane lies
                            // inside `x` / `dy` (the masks keep exactly the
                            // in-row, in-input lanes), and channel reads stop
                            // at `co`.
                            let sums: [[f32; KWB]; COB] = unsafe {
                                let xp = x.as_ptr().add(ci * in_plane);
                                let yp = dy.as_ptr().add(blk * cob * out_plane);
                                let rm = &row_masks;
                                match isa {
                                    Isa::Avx512 => {
                                        let cols = &cols[kw0..];
                                        match nk {
                                            3 => block_kernel::<3>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                            2 => block_kernel::<2>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                            _ => block_kernel::<1>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                        }
                                    }
                                    Isa::Avx2 => {
                                        let (cols, rm) = (&cols2[kw0..], &row_masks2);
                                        let b = match nk {
                                            3 => avx2::weight_block::<3>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                            2 => avx2::weight_block::<2>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                            _ => avx2::weight_block::<1>(
                                                xp, yp, out_plane, co, list, cols, kw_n, rm,
                                            ),
                                        };
                                        std::array::from_fn(|c| {
                                            if c < COB2 {
                                                b[c]
                                            } else {
                                                [0.0; KWB]
                                            }
                                        })
                                    }
                                }
                            };
                            for (c, s) in sums.iter().enumerate().take(co) {
                                let o = blk * cob + c;
                                let base = (o * g.c_in + ci) * k_vol + kdh * kw_n + kw0;
                                for (k, &v) in s.iter().enumerate().take(nk) {
                                    acc[base + k] += v;
                                }
                            }
                        }
                    }
                }
            }
        },
    );
    sum_partials(partials)
}

/// One register block of the weight gradient: for `co ≤ 8` output channels
/// and `NK` taps `kw0 .. kw0 + NK` (`cols` starts at `kw0`, row stride
/// `kw_n`), `Σ_rows Σ_columns dy[c, row, col] · x[row + tap shift]`, lanes
/// reduced at the end. Returns `[channel][tap]` (channels ≥ `co`: unused).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn block_kernel<const NK: usize>(
    x: *const f32,
    dy: *const f32,
    out_plane: usize,
    co: usize,
    rows: &[(usize, usize)],
    cols: &[(isize, u16)],
    kw_n: usize,
    row_masks: &[u16],
) -> [[f32; KWB]; COB] {
    // acc[c·NK + k]: channel c, tap k (a flat array keeps LLVM from spilling)
    let mut acc = [_mm512_setzero_ps(); COB * KWB];
    // channels past `co` re-read channel co − 1 (their sums are dropped), so
    // the block has no branches
    let ch: [usize; COB] = std::array::from_fn(|c| c.min(co - 1) * out_plane);
    for &(x_off, y_off) in rows {
        let xr = x.add(x_off);
        let yr = dy.add(y_off);
        for j in 0..row_masks.len() {
            let m = *row_masks.get_unchecked(j);
            let cj = cols.as_ptr().add(j * kw_n);
            let x0 = _mm512_maskz_loadu_ps((*cj).1, xr.wrapping_offset((*cj).0));
            let x1 = if NK > 1 {
                let t = *cj.add(1);
                _mm512_maskz_loadu_ps(t.1, xr.wrapping_offset(t.0))
            } else {
                x0
            };
            let x2 = if NK > 2 {
                let t = *cj.add(2);
                _mm512_maskz_loadu_ps(t.1, xr.wrapping_offset(t.0))
            } else {
                x0
            };
            let yj = yr.add(j * LANES);
            for c in 0..COB {
                let d = _mm512_maskz_loadu_ps(m, yj.add(ch[c]));
                acc[c * NK] = _mm512_fmadd_ps(d, x0, acc[c * NK]);
                if NK > 1 {
                    acc[c * NK + 1] = _mm512_fmadd_ps(d, x1, acc[c * NK + 1]);
                }
                if NK > 2 {
                    acc[c * NK + 2] = _mm512_fmadd_ps(d, x2, acc[c * NK + 2]);
                }
            }
        }
    }
    // Lanes summed from memory in a fixed pairwise order: reducing in
    // registers would use 128/256-bit instructions, which without AVX-512VL
    // reach only zmm0–15 and make LLVM spill the accumulators.
    let mut out = [[0.0f32; KWB]; COB];
    let mut lanes = [0.0f32; LANES];
    for (c, o) in out.iter_mut().enumerate() {
        for k in 0..NK {
            _mm512_storeu_ps(lanes.as_mut_ptr(), acc[c * NK + k]);
            let mut n = LANES;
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
