//! The three convolution cores on one 3-D geometry, on raw row-major slices:
//! forward (`y = W ⋆ x`), adjoint (`dx = Wᵀ ⋆ dy`, also the transposed conv's
//! forward) and weight gradient (`dW = Σ dy ⊗ x`). Shapes and bounds are
//! checked by the callers in `mod.rs`; a mismatch here is an internal bug.

use super::epilogue::Epilogue;
use crate::element::Element;
use crate::ops::parallel::SharedMut;
use crate::ops::simd::simd_dispatch;
use crate::ops::strided::{fold_groups, sum_partials};
use rayon::prelude::*;

/// Output channels up to which the direct row-AXPY kernels beat im2col + GEMM
/// (a GEMM with `M ≤ 2` is bandwidth-bound on the column buffer).
const DIRECT_MAX_C_OUT: usize = 2;

/// Independent planes the direct kernel needs to be worth running: with fewer
/// (a 2-D conv at batch 1) the tiled GEMM path parallelises better. A fixed
/// count, not a multiple of the thread count, so that the choice — and with it
/// the rounding of the result — is the same on every pool (eight is two per
/// thread on up to four threads; the model's direct convs have ≥ 8 planes).
const DIRECT_MIN_UNITS: usize = 8;

/// Whether the direct kernel runs, given how many independent planes it can
/// spread over the threads (`units`).
fn use_direct(g: &Geometry, units: usize) -> bool {
    g.c_out <= DIRECT_MAX_C_OUT && units >= DIRECT_MIN_UNITS
}

/// Target size, in elements, of one column tile: small enough to stay in L2
/// next to GEMM's packing buffers.
const TILE_ELEMENTS: usize = 1 << 16;

/// A convolution's geometry: `x [B, c_in, input]`, `w [c_out, c_in, kernel]`,
/// `y [B, c_out, output]`, all spatial triples (D, H, W).
#[derive(Clone, Copy, Debug)]
pub(super) struct Geometry {
    pub batch: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub input: [usize; 3],
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub padding: [usize; 3],
    pub output: [usize; 3],
}

/// One tile of work: output rows `oh0 .. oh0 + rows` of plane `od` of image `b`.
#[derive(Clone, Copy)]
struct Tile {
    b: usize,
    od: usize,
    oh0: usize,
    rows: usize,
}

impl Geometry {
    pub fn in_plane(&self) -> usize {
        self.input.iter().product()
    }

    pub fn out_plane(&self) -> usize {
        self.output.iter().product()
    }

    fn kernel_volume(&self) -> usize {
        self.kernel.iter().product()
    }

    /// Output rows per tile for a column buffer of `col_rows` rows.
    fn rows_per_tile(&self, col_rows: usize) -> usize {
        let cols = (TILE_ELEMENTS / col_rows.max(1)).max(1);
        (cols / self.output[2]).clamp(1, self.output[1])
    }

    fn tiles_per_image(&self, rows: usize) -> usize {
        self.output[0] * self.output[1].div_ceil(rows)
    }

    /// The `index`-th tile when images are cut into `rows`-row tiles.
    fn tile(&self, index: usize, rows: usize) -> Tile {
        let per_plane = self.output[1].div_ceil(rows);
        let per_image = self.output[0] * per_plane;
        let b = index / per_image;
        let od = (index % per_image) / per_plane;
        let oh0 = (index % per_plane) * rows;
        Tile {
            b,
            od,
            oh0,
            rows: rows.min(self.output[1] - oh0),
        }
    }

    /// Offset of the tile's first element inside one output channel plane.
    fn tile_offset(&self, t: Tile) -> usize {
        (t.od * self.output[1] + t.oh0) * self.output[2]
    }

    /// The input index along `axis` touched by output `o` and kernel tap `k`, if inside.
    pub(super) fn input_index(&self, axis: usize, o: usize, k: usize) -> Option<usize> {
        let i = (o * self.stride[axis] + k).checked_sub(self.padding[axis])?;
        (i < self.input[axis]).then_some(i)
    }

    /// The output columns `lo..hi` whose tap `kw` lands inside the input row.
    pub(super) fn valid_columns(&self, kw: usize) -> (usize, usize) {
        let (s, p, n_in, n_out) = (
            self.stride[2],
            self.padding[2],
            self.input[2],
            self.output[2],
        );
        let lo = if kw >= p { 0 } else { (p - kw).div_ceil(s) }.min(n_out);
        let hi = if n_in + p > kw {
            (n_in + p - kw).div_ceil(s).min(n_out)
        } else {
            0
        };
        (lo, hi.max(lo))
    }
}

/// Where, inside a *phase-split* input row, output column `lo` of tap `kw`
/// reads. A phase-split row stores the samples `iw ≡ 0 (mod s)` first, then
/// `iw ≡ 1`, …, so the taps of a strided conv read contiguous runs (a plain
/// copy instead of a strided gather). For stride 1 it is the row itself.
pub(super) fn phase_start(g: &Geometry, kw: usize, lo: usize) -> usize {
    let (s, w_in) = (g.stride[2], g.input[2]);
    let iw = lo * s + kw - g.padding[2];
    let phase = iw % s;
    // phases before `phase` hold ⌈(w_in − q)/s⌉ samples each
    let before: usize = (0..phase).map(|q| (w_in - q.min(w_in)).div_ceil(s)).sum();
    before + iw / s
}

/// Rewrites every row of length `w` of `x` in phase-split order (see
/// [`phase_start`]).
pub(super) fn split_rows<T: Element>(x: &[T], w: usize, s: usize) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(w)
        .zip(x.par_chunks(w))
        .for_each(|(dst, src)| split_row(src, s, dst));
    out
}

/// One row of [`split_rows`]; stride 2 (the common case) is a plain deinterleave.
fn split_row<T: Element>(row: &[T], s: usize, split: &mut [T]) {
    if s == 2 {
        let (even, odd) = split.split_at_mut(row.len().div_ceil(2));
        let pairs = row.chunks_exact(2);
        if let [last] = pairs.remainder() {
            even[even.len() - 1] = *last;
        }
        for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
            *e = pair[0];
            *o = pair[1];
        }
        return;
    }
    let mut k = 0;
    for phase in 0..s.min(row.len()) {
        for &v in row[phase..].iter().step_by(s) {
            split[k] = v;
            k += 1;
        }
    }
}

/// The inverse of [`split_row`].
fn merge_row<T: Element>(split: &[T], s: usize, row: &mut [T]) {
    if s == 2 {
        let (even, odd) = split.split_at(row.len().div_ceil(2));
        let len = row.len();
        if len % 2 == 1 {
            row[len - 1] = even[even.len() - 1];
        }
        for ((&e, &o), pair) in even.iter().zip(odd).zip(row.chunks_exact_mut(2)) {
            pair[0] = e;
            pair[1] = o;
        }
        return;
    }
    let mut k = 0;
    for phase in 0..s.min(row.len()) {
        for v in row[phase..].iter_mut().step_by(s) {
            *v = split[k];
            k += 1;
        }
    }
}

/// Gathers the kernel-volume rows of one (phase-split) input channel plane
/// `x [D, H, W]` for a tile into `col [k_vol, rows·W_out]` (zeros where the
/// tap falls in the padding).
fn im2col_plane<T: Element>(g: &Geometry, x: &[T], t: Tile, col: &mut [T]) {
    let [_, h_in, w_in] = g.input;
    let w_out = g.output[2];
    let n = t.rows * w_out;
    let mut col_rows = col.chunks_exact_mut(n);
    for kd in 0..g.kernel[0] {
        let id = g.input_index(0, t.od, kd);
        for kh in 0..g.kernel[1] {
            for kw in 0..g.kernel[2] {
                let dst = col_rows.next().expect("column buffer holds k_vol rows");
                let Some(id) = id else {
                    dst.fill(T::zero());
                    continue;
                };
                let (lo, hi) = g.valid_columns(kw);
                let start = if lo < hi { phase_start(g, kw, lo) } else { 0 };
                for (j, row) in dst.chunks_exact_mut(w_out).enumerate() {
                    let Some(ih) = g.input_index(1, t.oh0 + j, kh) else {
                        row.fill(T::zero());
                        continue;
                    };
                    let src = &x[(id * h_in + ih) * w_in..][..w_in];
                    row[..lo].fill(T::zero());
                    row[hi..].fill(T::zero());
                    row[lo..hi].copy_from_slice(&src[start..start + hi - lo]);
                }
            }
        }
    }
}

/// The adjoint of [`im2col_plane`]: scatter-adds `col [k_vol, rows·W_out]` into
/// one (phase-split) input channel plane `x [D, H, W]`.
fn col2im_plane<T: Element>(g: &Geometry, col: &[T], t: Tile, x: &mut [T]) {
    let [_, h_in, w_in] = g.input;
    let w_out = g.output[2];
    let n = t.rows * w_out;
    let mut col_rows = col.chunks_exact(n);
    for kd in 0..g.kernel[0] {
        let id = g.input_index(0, t.od, kd);
        for kh in 0..g.kernel[1] {
            for kw in 0..g.kernel[2] {
                let src = col_rows.next().expect("column buffer holds k_vol rows");
                let Some(id) = id else { continue };
                let (lo, hi) = g.valid_columns(kw);
                if lo == hi {
                    continue;
                }
                let start = phase_start(g, kw, lo);
                for (j, row) in src.chunks_exact(w_out).enumerate() {
                    let Some(ih) = g.input_index(1, t.oh0 + j, kh) else {
                        continue;
                    };
                    let dst = &mut x[(id * h_in + ih) * w_in + start..][..hi - lo];
                    add_assign(dst, &row[lo..hi]);
                }
            }
        }
    }
}

/// `dst += src`, element-wise.
#[inline]
fn add_assign<T: Element>(dst: &mut [T], src: &[T]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d += v;
    }
}

/// `y [B, c_out, output] = ep(conv(x [B, c_in, input], w [c_out, c_in, kernel]))`,
/// the epilogue's bias and ReLU applied as each piece is stored. `y` is fully
/// overwritten (its incoming contents do not matter).
/// `simd` allows the AVX-512 direct kernel (`simd.rs`) for f32 when the CPU
/// has it; `false` forces the portable kernels (its twin, for tests and benches).
pub(super) fn conv_forward<T: Element>(
    g: &Geometry,
    x: &[T],
    w: &[T],
    y: &mut [T],
    simd: bool,
    ep: &Epilogue<'_, T>,
) {
    if use_direct(g, g.batch * g.c_out * g.output[0]) {
        return direct_forward(g, x, w, y, ep);
    }
    #[cfg(target_arch = "x86_64")]
    // A 1×1 conv is a plain GEMM (no im2col) that matrixmultiply packs once;
    // the direct kernel reuses nothing across taps there and measured slower.
    if simd
        && g.c_out >= super::simd::MIN_C_OUT
        && g.kernel_volume() > 1
        && super::simd::available()
    {
        if let (Some(x), Some(w), Some(y), Some(ep)) =
            (as_f32(x), as_f32(w), as_f32_mut(y), ep_f32(ep))
        {
            return super::simd::forward_f32(g, x, w, y, &ep);
        }
    }
    let _ = simd;
    let k_vol = g.kernel_volume();
    let col_rows = g.c_in * k_vol;
    let rows = g.rows_per_tile(col_rows);
    let tiles = g.batch * g.tiles_per_image(rows);
    let (in_plane, out_plane, w_out) = (g.in_plane(), g.out_plane(), g.output[2]);
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, g.input[2], g.stride[2]);
        &split[..]
    } else {
        x
    };
    // SAFETY: each tile writes its own rows of every output channel (below);
    // no two tiles' elements overlap.
    let y_ptr = unsafe { SharedMut::new(y) };
    (0..tiles).into_par_iter().for_each_init(
        || vec![T::zero(); col_rows * rows * w_out],
        |col, index| {
            let t = g.tile(index, rows);
            let n = t.rows * w_out;
            let col = &mut col[..col_rows * n];
            for ci in 0..g.c_in {
                let plane = &x[(t.b * g.c_in + ci) * in_plane..][..in_plane];
                im2col_plane(g, plane, t, &mut col[ci * k_vol * n..][..k_vol * n]);
            }
            // SAFETY: `y` holds B·c_out·out_plane elements; this task writes the
            // rows of tile `t` in every output channel, which no other tile covers.
            unsafe {
                let c = y_ptr.ptr_at(t.b * g.c_out * out_plane + g.tile_offset(t));
                T::gemm(
                    g.c_out,
                    col_rows,
                    n,
                    T::one(),
                    w.as_ptr(),
                    col_rows as isize,
                    1,
                    col.as_ptr(),
                    n as isize,
                    1,
                    T::zero(),
                    c,
                    out_plane as isize,
                    1,
                );
            }
            // The epilogue on the tile while it is in cache.
            if !ep.is_identity() {
                for o in 0..g.c_out {
                    let off = (t.b * g.c_out + o) * out_plane + g.tile_offset(t);
                    ep.apply(o, y_ptr.slice(off, n));
                }
            }
        },
    );
}

/// The epilogue viewed as `f32` when `T` is `f32`.
pub(super) fn ep_f32<'a, T: Element>(ep: &Epilogue<'a, T>) -> Option<Epilogue<'a, f32>> {
    let bias = match ep.bias {
        Some(b) => Some(as_f32(b)?),
        None => None,
    };
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()).then_some(Epilogue {
        bias,
        relu: ep.relu,
    })
}

/// `x` viewed as `f32` when `T` is `f32`.
pub(super) fn as_f32<T: Element>(x: &[T]) -> Option<&[f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        // SAFETY: T is f32 (same type), so the layout and length are the same.
        .then(|| unsafe { std::slice::from_raw_parts(x.as_ptr() as *const f32, x.len()) })
}

/// `y` viewed as `f32` when `T` is `f32`.
pub(super) fn as_f32_mut<T: Element>(y: &mut [T]) -> Option<&mut [f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        // SAFETY: T is f32 (same type), so the layout and length are the same.
        .then(|| unsafe { std::slice::from_raw_parts_mut(y.as_mut_ptr() as *mut f32, y.len()) })
}

/// Whether the direct kernel runs an adjoint (an input gradient or a
/// transposed conv) faster than im2col + GEMM + col2im on this CPU.
///
/// With AVX-512 always. With AVX2 the register block spans 3 × 8 columns of
/// one output row (of one phase, for a strided adjoint, whose phase rows are
/// half as wide), so narrow rows leave most lanes masked: measured on the
/// network's convs at 128 × 160 (`examples/conv_backward_bench.rs --net`,
/// 2 threads, docs/PERFORMANCE.md), the strided adjoint ran at 0.34–0.77× of
/// the GEMM path's speed on rows of 80 columns or fewer and 1.1–2.0× on rows
/// of 128 and more; the stride-1 one at 0.6–0.7× on rows of 10 or fewer and
/// 1.0–9× from 20 on.
#[cfg(target_arch = "x86_64")]
pub(super) fn direct_adjoint_pays(g: &Geometry) -> bool {
    use super::simd::Isa;
    let width = g.input[2];
    match Isa::best() {
        Some(Isa::Avx512) => true,
        Some(Isa::Avx2) if g.stride == [1; 3] => width > 10,
        Some(Isa::Avx2) => width >= 128,
        None => false,
    }
}

/// `dx [B, c_in, input] = ep(convᵀ(dy [B, c_out, output], w))`: the input
/// gradient of [`conv_forward`] (with [`Epilogue::none`]), and the transposed
/// convolution's forward (its bias and ReLU applied per finished plane, indexed
/// by `c_in`, the transposed conv's output channel). `dx` must come in zeroed
/// (e.g. `pool::zeroed`): the scatter accumulates into it.
/// Parallel over `(b, input channel)` planes, so the col2im scatter never races.
///
/// With `simd`, a stride-1 adjoint with at least 8 input channels runs on the
/// AVX-512 forward kernel as the convolution it equals: `dx = conv(dy, w̃)`
/// with `w̃[ci, o, κ] = w[o, ci, k − 1 − κ]` (flipped, channels swapped) and
/// padding `k − 1 − p`.
pub(super) fn conv_adjoint<T: Element>(
    g: &Geometry,
    dy: &[T],
    w: &[T],
    dx: &mut [T],
    simd: bool,
    ep: &Epilogue<'_, T>,
) {
    debug_assert!(dx.iter().all(|v| *v == T::zero()), "dx must be zeroed");
    #[cfg(target_arch = "x86_64")]
    if simd
        && g.stride == [1; 3]
        && g.kernel_volume() > 1
        && (0..3).all(|a| g.padding[a] < g.kernel[a])
        && g.c_in >= super::simd::MIN_C_OUT
        && direct_adjoint_pays(g)
    {
        if let (Some(dy), Some(w), Some(dx), Some(ep)) =
            (as_f32(dy), as_f32(w), as_f32_mut(dx), ep_f32(ep))
        {
            let k_vol = g.kernel_volume();
            let mut flipped = vec![0.0f32; w.len()];
            for o in 0..g.c_out {
                for ci in 0..g.c_in {
                    let src = &w[(o * g.c_in + ci) * k_vol..][..k_vol];
                    let dst = &mut flipped[(ci * g.c_out + o) * k_vol..][..k_vol];
                    for (d, s) in dst.iter_mut().zip(src.iter().rev()) {
                        *d = *s;
                    }
                }
            }
            let adjoint = Geometry {
                batch: g.batch,
                c_in: g.c_out,
                c_out: g.c_in,
                input: g.output,
                kernel: g.kernel,
                stride: [1; 3],
                padding: std::array::from_fn(|a| g.kernel[a] - 1 - g.padding[a]),
                output: g.input,
            };
            if !super::winograd::dispatch(&adjoint, dy, &flipped, dx, &ep, super::ConvImpl::Auto) {
                super::simd::forward_f32(&adjoint, dy, &flipped, dx, &ep);
            }
            return;
        }
    }
    #[cfg(target_arch = "x86_64")]
    if simd
        && g.stride != [1; 3]
        && g.c_in >= super::simd::MIN_C_OUT
        && direct_adjoint_pays(g)
        && super::simd_backward::strided_adjoint_supported(g)
    {
        if let (Some(dy), Some(w), Some(dx)) = (as_f32(dy), as_f32(w), as_f32_mut(dx)) {
            super::simd_backward::adjoint_strided_f32(g, dy, w, dx);
            // the phases are interleaved plane by plane; the epilogue follows
            // per finished plane (the strided kernel has no store hook)
            let in_plane = g.in_plane();
            let ep32 = ep_f32(ep).expect("T is f32 here");
            dx.par_chunks_mut(in_plane)
                .enumerate()
                .for_each(|(i, plane)| ep32.apply(i % g.c_in, plane));
            return;
        }
    }
    let _ = simd;
    if g.c_out <= DIRECT_MAX_C_OUT {
        // same (b, c_in) parallelism as the GEMM path, so always direct
        return direct_adjoint(g, dy, w, dx, ep);
    }
    let k_vol = g.kernel_volume();
    let rows = g.rows_per_tile(k_vol.max(g.c_out));
    let tiles = g.tiles_per_image(rows);
    let (in_plane, out_plane, w_out) = (g.in_plane(), g.out_plane(), g.output[2]);
    let (s, w_in) = (g.stride[2], g.input[2]);
    dx.par_chunks_mut(in_plane).enumerate().for_each_init(
        || {
            let split_plane = if s > 1 { in_plane } else { 0 };
            (
                vec![T::zero(); k_vol * rows * w_out],
                vec![T::zero(); split_plane],
            )
        },
        |(dcol, split), (plane_index, dx_plane)| {
            let (b, ci) = (plane_index / g.c_in, plane_index % g.c_in);
            // Strided convs scatter into a phase-split plane (contiguous adds),
            // merged back into `dx_plane` at the end.
            let target: &mut [T] = if s > 1 {
                split.fill(T::zero());
                split
            } else {
                dx_plane
            };
            for index in 0..tiles {
                let t = g.tile(index, rows);
                let n = t.rows * w_out;
                let dcol = &mut dcol[..k_vol * n];
                // dcol[κ, j] = Σ_o w[o, ci, κ] · dy[b, o, tile j]
                // SAFETY: all pointers lie inside `w`, `dy` and `dcol` with the
                // strides given; `dcol` is this task's own buffer.
                unsafe {
                    T::gemm(
                        k_vol,
                        g.c_out,
                        n,
                        T::one(),
                        w.as_ptr().add(ci * k_vol),
                        1,
                        (g.c_in * k_vol) as isize,
                        dy.as_ptr().add(b * g.c_out * out_plane + g.tile_offset(t)),
                        out_plane as isize,
                        1,
                        T::zero(),
                        dcol.as_mut_ptr(),
                        n as isize,
                        1,
                    );
                }
                col2im_plane(g, dcol, Tile { b, ..t }, target);
            }
            if s > 1 {
                for (row, split_row) in dx_plane
                    .chunks_exact_mut(w_in)
                    .zip(split.chunks_exact(w_in))
                {
                    merge_row(split_row, s, row);
                }
            }
            ep.apply(ci, dx_plane);
        },
    );
}

/// `dW [c_out, c_in, kernel] = Σ_b Σ_tiles dy_tile · col(x)_tileᵀ`.
///
/// With `simd`, f32 gradients with at least 8 output channels and more than
/// one tap run on the direct AVX-512 kernel (`simd_backward.rs`).
pub(super) fn conv_weight_grad<T: Element>(g: &Geometry, x: &[T], dy: &[T], simd: bool) -> Vec<T> {
    if use_direct(g, g.batch * g.output[0]) {
        return direct_weight_grad(g, x, dy);
    }
    #[cfg(target_arch = "x86_64")]
    if simd
        && g.c_out >= super::simd::MIN_C_OUT
        && g.kernel_volume() > 1
        && super::simd::available()
    {
        if let (Some(x), Some(dy)) = (as_f32(x), as_f32(dy)) {
            let d_w = super::simd_backward::weight_grad_f32(g, x, dy);
            return d_w.into_iter().map(|v| T::of(v as f64)).collect();
        }
    }
    let _ = simd;
    let k_vol = g.kernel_volume();
    let col_rows = g.c_in * k_vol;
    let rows = g.rows_per_tile(col_rows);
    let tiles = g.batch * g.tiles_per_image(rows);
    let (in_plane, out_plane, w_out) = (g.in_plane(), g.out_plane(), g.output[2]);
    let w_len = g.c_out * col_rows;
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, g.input[2], g.stride[2]);
        &split[..]
    } else {
        x
    };
    // Fixed groups of tiles, each with its own accumulator, summed in group
    // order: the same additions in the same order on any pool.
    let partials = fold_groups(
        tiles,
        || vec![T::zero(); col_rows * rows * w_out],
        || vec![T::zero(); w_len],
        |col, acc, index| {
            let t = g.tile(index, rows);
            let n = t.rows * w_out;
            let tile_col = &mut col[..col_rows * n];
            for ci in 0..g.c_in {
                let plane = &x[(t.b * g.c_in + ci) * in_plane..][..in_plane];
                im2col_plane(g, plane, t, &mut tile_col[ci * k_vol * n..][..k_vol * n]);
            }
            // acc[o, r] += Σ_j dy[b, o, tile j] · col[r, j]
            // SAFETY: pointers and strides stay inside `dy`, `col` and `acc`.
            unsafe {
                T::gemm(
                    g.c_out,
                    n,
                    col_rows,
                    T::one(),
                    dy.as_ptr()
                        .add(t.b * g.c_out * out_plane + g.tile_offset(t)),
                    out_plane as isize,
                    1,
                    tile_col.as_ptr(),
                    1,
                    n as isize,
                    T::one(),
                    acc.as_mut_ptr(),
                    col_rows as isize,
                    1,
                );
            }
        },
    );
    sum_partials(partials)
}

/// `d_bias[c] = Σ_{b, spatial} dy[b, c, ·]`, accumulated in f64.
pub(super) fn bias_grad<T: Element>(
    dy: &[T],
    batch: usize,
    channels: usize,
    plane: usize,
) -> Vec<T> {
    (0..channels)
        .into_par_iter()
        .map(|c| {
            let total: f64 = (0..batch)
                .map(|b| {
                    dy[(b * channels + c) * plane..][..plane]
                        .iter()
                        .map(|v| v.as_f64())
                        .sum::<f64>()
                })
                .sum();
            T::of(total)
        })
        .collect()
}

/// `out += a · x`, element-wise.
#[inline(always)]
fn axpy<T: Element>(out: &mut [T], a: T, x: &[T]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// `Σ a·b` with eight partial sums, so the loop vectorises.
#[inline(always)]
fn dot<T: Element>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: T = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().copied().sum::<T>() + tail
}

/// Per tap `kw`: the valid output columns `lo..hi` and where they start in a
/// phase-split input row.
fn column_runs(g: &Geometry) -> Vec<(usize, usize, usize)> {
    (0..g.kernel[2])
        .map(|kw| {
            let (lo, hi) = g.valid_columns(kw);
            let start = if lo < hi { phase_start(g, kw, lo) } else { 0 };
            (lo, hi, start)
        })
        .collect()
}

type Runs = [(usize, usize, usize)];

/// The output row `oh` that input row `ih` feeds through kernel row `kh`
/// (`oh·s + kh − p = ih`), if any.
#[inline(always)]
fn output_row(g: &Geometry, ih: usize, kh: usize) -> Option<usize> {
    let t = (ih + g.padding[1]).checked_sub(kh)?;
    (t % g.stride[1] == 0 && t / g.stride[1] < g.output[1]).then_some(t / g.stride[1])
}

/// Output plane `od` of output channel `o` of one image:
/// `out = Σ_{ci, kd, kh, kw} w[o, ci, kd, kh, kw] · shifted(x[ci] row)`.
/// Input rows are streamed in memory order, each added into the (up to
/// `kh`) output rows it feeds, which stay in cache.
#[inline(always)]
fn forward_plane<T: Element>(
    g: &Geometry,
    x_b: &[T],
    w_o: &[T],
    od: usize,
    runs: &Runs,
    out: &mut [T],
) {
    let [_, kh_n, kw_n] = g.kernel;
    let (in_plane, k_vol, w_in, w_out) = (g.in_plane(), g.kernel_volume(), g.input[2], g.output[2]);
    out.fill(T::zero());
    for ci in 0..g.c_in {
        let plane = &x_b[ci * in_plane..][..in_plane];
        let taps = &w_o[ci * k_vol..][..k_vol];
        for kd in 0..g.kernel[0] {
            let Some(id) = g.input_index(0, od, kd) else {
                continue;
            };
            for ih in 0..g.input[1] {
                let src = &plane[(id * g.input[1] + ih) * w_in..][..w_in];
                for kh in 0..kh_n {
                    let Some(oh) = output_row(g, ih, kh) else {
                        continue;
                    };
                    let dst = &mut out[oh * w_out..][..w_out];
                    for (kw, &(lo, hi, start)) in runs.iter().enumerate() {
                        let weight = taps[(kd * kh_n + kh) * kw_n + kw];
                        axpy(&mut dst[lo..hi], weight, &src[start..start + hi - lo]);
                    }
                }
            }
        }
    }
}
simd_dispatch!(avx2: forward_plane_simd => forward_plane(
    g: &Geometry, x_b: &[T], w_o: &[T], od: usize, runs: &Runs, out: &mut [T],
));

/// Scatters every `dy[o]` row of one image into the (phase-split) plane
/// `dx_ci` of input channel `ci`: `dx_ci row += w[o, ci, κ] · dy row`.
#[inline(always)]
fn adjoint_plane<T: Element>(
    g: &Geometry,
    dy_b: &[T],
    w: &[T],
    ci: usize,
    runs: &Runs,
    dx_ci: &mut [T],
) {
    let [_, kh_n, kw_n] = g.kernel;
    let (out_plane, k_vol, w_in, w_out) =
        (g.out_plane(), g.kernel_volume(), g.input[2], g.output[2]);
    for o in 0..g.c_out {
        let taps = &w[(o * g.c_in + ci) * k_vol..][..k_vol];
        let dy_plane = &dy_b[o * out_plane..][..out_plane];
        for od in 0..g.output[0] {
            for kd in 0..g.kernel[0] {
                let Some(id) = g.input_index(0, od, kd) else {
                    continue;
                };
                for oh in 0..g.output[1] {
                    let row = &dy_plane[(od * g.output[1] + oh) * w_out..][..w_out];
                    for kh in 0..kh_n {
                        let Some(ih) = g.input_index(1, oh, kh) else {
                            continue;
                        };
                        let dst = &mut dx_ci[(id * g.input[1] + ih) * w_in..][..w_in];
                        for (kw, &(lo, hi, start)) in runs.iter().enumerate() {
                            let weight = taps[(kd * kh_n + kh) * kw_n + kw];
                            axpy(&mut dst[start..start + hi - lo], weight, &row[lo..hi]);
                        }
                    }
                }
            }
        }
    }
}
simd_dispatch!(avx2: adjoint_plane_simd => adjoint_plane(
    g: &Geometry, dy_b: &[T], w: &[T], ci: usize, runs: &Runs, dx_ci: &mut [T],
));

/// Adds the weight-gradient contributions of output plane `od` of one
/// image to `acc [c_out, c_in, k_vol]`: `acc[o, ci, κ] += dot(dy row, shifted x row)`,
/// streaming the input rows in memory order.
#[inline(always)]
fn weight_grad_plane<T: Element>(
    g: &Geometry,
    x_b: &[T],
    dy_b: &[T],
    od: usize,
    runs: &Runs,
    acc: &mut [T],
) {
    let [_, kh_n, kw_n] = g.kernel;
    let (in_plane, out_plane, k_vol, w_in, w_out) = (
        g.in_plane(),
        g.out_plane(),
        g.kernel_volume(),
        g.input[2],
        g.output[2],
    );
    let dy_rows = g.output[1] * w_out;
    for o in 0..g.c_out {
        let dy_od = &dy_b[o * out_plane + od * dy_rows..][..dy_rows];
        for ci in 0..g.c_in {
            let plane = &x_b[ci * in_plane..][..in_plane];
            let taps = &mut acc[(o * g.c_in + ci) * k_vol..][..k_vol];
            for kd in 0..g.kernel[0] {
                let Some(id) = g.input_index(0, od, kd) else {
                    continue;
                };
                for ih in 0..g.input[1] {
                    let src = &plane[(id * g.input[1] + ih) * w_in..][..w_in];
                    for kh in 0..kh_n {
                        let Some(oh) = output_row(g, ih, kh) else {
                            continue;
                        };
                        let row = &dy_od[oh * w_out..][..w_out];
                        for (kw, &(lo, hi, start)) in runs.iter().enumerate() {
                            taps[(kd * kh_n + kh) * kw_n + kw] +=
                                dot(&row[lo..hi], &src[start..start + hi - lo]);
                        }
                    }
                }
            }
        }
    }
}
simd_dispatch!(avx2: weight_grad_plane_simd => weight_grad_plane(
    g: &Geometry, x_b: &[T], dy_b: &[T], od: usize, runs: &Runs, acc: &mut [T],
));

/// Direct forward for few output channels: every output row is a sum of
/// shifted input rows scaled by one weight (`row += w · shifted(x row)`),
/// then the epilogue on the finished plane.
fn direct_forward<T: Element>(g: &Geometry, x: &[T], w: &[T], y: &mut [T], ep: &Epilogue<'_, T>) {
    let k_vol = g.kernel_volume();
    let (in_plane, w_in, w_out) = (g.in_plane(), g.input[2], g.output[2]);
    let runs = column_runs(g);
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, w_in, g.stride[2]);
        &split[..]
    } else {
        x
    };
    let plane_len = g.output[1] * w_out;
    y.par_chunks_mut(plane_len)
        .enumerate()
        .for_each(|(plane_index, out)| {
            // plane_index runs over (b, o, od)
            let od = plane_index % g.output[0];
            let o = (plane_index / g.output[0]) % g.c_out;
            let b = plane_index / (g.output[0] * g.c_out);
            let x_b = &x[b * g.c_in * in_plane..][..g.c_in * in_plane];
            let w_o = &w[o * g.c_in * k_vol..][..g.c_in * k_vol];
            forward_plane_simd(g, x_b, w_o, od, &runs, out);
            ep.apply(o, out);
        });
}

/// Direct adjoint for few output channels: scatters each `dy` row, scaled by
/// one weight, into the shifted input row, then the epilogue on the finished
/// plane. Parallel over input planes.
fn direct_adjoint<T: Element>(g: &Geometry, dy: &[T], w: &[T], dx: &mut [T], ep: &Epilogue<'_, T>) {
    let (in_plane, out_plane, w_in, s) = (g.in_plane(), g.out_plane(), g.input[2], g.stride[2]);
    let runs = column_runs(g);
    dx.par_chunks_mut(in_plane).enumerate().for_each_init(
        || vec![T::zero(); if s > 1 { in_plane } else { 0 }],
        |split, (plane_index, dx_plane)| {
            let (b, ci) = (plane_index / g.c_in, plane_index % g.c_in);
            let dy_b = &dy[b * g.c_out * out_plane..][..g.c_out * out_plane];
            if s == 1 {
                adjoint_plane_simd(g, dy_b, w, ci, &runs, dx_plane);
                return ep.apply(ci, dx_plane);
            }
            split.fill(T::zero());
            adjoint_plane_simd(g, dy_b, w, ci, &runs, split);
            for (row, split_row) in dx_plane
                .chunks_exact_mut(w_in)
                .zip(split.chunks_exact(w_in))
            {
                merge_row(split_row, s, row);
            }
            ep.apply(ci, dx_plane);
        },
    );
}

/// Direct weight gradient for few output channels: each tap's gradient is a
/// dot product of a `dy` row with a shifted input row.
fn direct_weight_grad<T: Element>(g: &Geometry, x: &[T], dy: &[T]) -> Vec<T> {
    let k_vol = g.kernel_volume();
    let (in_plane, out_plane, w_in) = (g.in_plane(), g.out_plane(), g.input[2]);
    let w_len = g.c_out * g.c_in * k_vol;
    let planes = g.batch * g.output[0];
    let runs = column_runs(g);
    let split;
    let x = if g.stride[2] > 1 {
        split = split_rows(x, w_in, g.stride[2]);
        &split[..]
    } else {
        x
    };
    let partials = fold_groups(
        planes,
        || (),
        || vec![T::zero(); w_len],
        |_, acc, plane_index| {
            let (b, od) = (plane_index / g.output[0], plane_index % g.output[0]);
            let x_b = &x[b * g.c_in * in_plane..][..g.c_in * in_plane];
            let dy_b = &dy[b * g.c_out * out_plane..][..g.c_out * out_plane];
            weight_grad_plane_simd(g, x_b, dy_b, od, &runs, acc);
        },
    );
    sum_partials(partials)
}
