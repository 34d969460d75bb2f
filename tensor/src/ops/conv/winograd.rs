//! Winograd minimal-filtering convolution for 3×3, stride-1 2-D convolutions
//! (f32): F(2×2, 3×3) on 4×4 input tiles and F(4×4, 3×3) on 6×6 input tiles.
//!
//! # Math (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016)
//!
//! One output tile `Y [m, m]` (`m` = 2 or 4) of one output channel is, with
//! the `α × α` input tile `d_ci` (`α = m + 2`) that it reads in channel `ci`
//! and the 3×3 filter `g_{co,ci}`,
//!
//! ```text
//! U_{co,ci} = G g_{co,ci} Gᵀ                 (α × α, once per call, in f64)
//! V_ci      = Bᵀ d_ci B                      (α × α, per tile and input channel)
//! M_co[e]   = Σ_ci U_{co,ci}[e] · V_ci[e]    (for each of the α² elements e: a GEMM over channels)
//! Y_co      = Aᵀ M_co A  (+ bias, ReLU)      (m × m)
//! ```
//!
//! F(2,3): `Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0; 0 1 0 −1]`,
//! `G = [1 0 0; ½ ½ ½; ½ −½ ½; 0 0 1]`, `Aᵀ = [1 1 1 0; 0 1 −1 −1]`
//! (16 multiplies per 4 outputs instead of 36, 2.25× fewer).
//!
//! F(4,3) (points 0, ±1, ±2, ∞):
//!
//! ```text
//!      ⎡4  0 −5  0 1 0⎤       ⎡ ¼     0     0  ⎤       ⎡1 1  1 1  1 0⎤
//!      ⎢0 −4 −4  1 1 0⎥       ⎢−⅙    −⅙    −⅙  ⎥  Aᵀ = ⎢0 1 −1 2 −2 0⎥
//! Bᵀ = ⎢0  4 −4 −1 1 0⎥   G = ⎢−⅙     ⅙    −⅙  ⎥       ⎢0 1  1 4  4 0⎥
//!      ⎢0 −2 −1  2 1 0⎥       ⎢1/24  1/12  1/6 ⎥       ⎣0 1 −1 8 −8 1⎦
//!      ⎢0  2 −1 −2 1 0⎥       ⎢1/24 −1/12  1/6 ⎥
//!      ⎣0  4  0 −5 0 1⎦       ⎣ 0     0     1  ⎦
//! ```
//!
//! (36 multiplies per 16 outputs instead of 144, 4× fewer, at the price of
//! larger float32 error: the transforms' entries reach 8 and 5.)
//!
//! Both 2-D transforms are applied columns first (`Bᵀ d`, then `· B`), the
//! channel sums run over `ci = 0, 1, …` in order and every output tile is
//! computed by one task, so the result does not depend on the thread count.
//!
//! # Kernels
//!
//! The AVX-512 kernel ([`forward`] with `simd`) vectorises over tiles: one
//! `zmm` *slot* holds 16 horizontally adjacent tiles of one tile row, a task
//! takes `NV = 3` slots, transforms their input into `V [α², c_in, 48]`,
//! runs the α² channel GEMMs in register blocks of 8 output channels × 3
//! slots (24 accumulators, the weights broadcast) into `M [c_out, α², 48]`,
//! and inverse-transforms and stores that. The stride-`m` gathers of the
//! tiles' columns are lane permutes (`vpermt2ps`) of contiguous row loads,
//! the padding is load masks. The portable twin runs the same transforms (one
//! copy of the formulas, generic over [`Lane`]) one tile at a time with plain
//! multiplies and adds; it and the SIMD kernel differ by FMA rounding only.

use super::kernels::{as_f32, as_f32_mut, ep_f32, Geometry};
use super::ConvImpl;
use super::Epilogue;
use crate::element::Element;
use crate::ops::parallel::SharedMut;
use rayon::prelude::*;

/// Which Winograd algorithm: the output tile size `m`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// F(2×2, 3×3), 4×4 input tiles.
    F2,
    /// F(4×4, 3×3), 6×6 input tiles.
    F4,
}

/// Whether a convolution is a 3×3 (depth 1) stride-1 2-D one with padding ≤ 2
/// on H and W and none on depth: the shapes the Winograd kernels compute.
pub(super) fn applies(g: &Geometry) -> bool {
    g.kernel == [1, 3, 3]
        && g.stride == [1; 3]
        && g.padding[0] == 0
        && g.padding[1] <= 2
        && g.padding[2] <= 2
}

/// The measured rule of [`ConvImpl::Auto`]: which variant (if any) beats the
/// direct AVX-512 kernel on this shape (`examples/winograd_bench.rs`, docs/PERFORMANCE.md).
///
/// F(2,3) on every shape with at least 16 input and 8 output channels (one
/// full register block of output channels, and enough input channels that the
/// channel GEMM outweighs the transforms). Both variants ran 1.1–2.5× faster
/// than the direct kernel on the network's 16- and 32-channel layers, F(2,3)
/// about as fast as F(4,3) (739 vs 784 ms over FeatureNet's 3×3 convs in one
/// run; they swapped places between runs). F(4,3)'s float32 error (≤ 1.8e-5
/// of 1 + |y| per layer, about 8× the direct kernel's) put the float32
/// gradients of the training goldens (`lamvs-tests` `golden_network`,
/// `train_golden`) just past PyTorch's own float32 error, while F(2,3)'s is
/// below the direct kernel's, so `Auto` takes F(2,3); F(4,3) stays for
/// callers that force it. With 8 input channels (FeatureNet conv0.1, 8 → 8)
/// Winograd measured 0.88–1.25× across runs, with 3 (the RGB conv) 0.85×, so
/// those stay direct.
fn choose(g: &Geometry) -> Option<Variant> {
    (g.c_in >= MIN_C_IN && g.c_out >= MIN_C_OUT).then_some(Variant::F2)
}

/// Input channels from which [`ConvImpl::Auto`] uses Winograd.
const MIN_C_IN: usize = 16;
/// Output channels from which [`ConvImpl::Auto`] uses Winograd.
const MIN_C_OUT: usize = 8;

/// Whether the AVX-512 Winograd kernel runs here (it has no AVX2 twin; on an
/// AVX2-only CPU the direct kernel's AVX2 path is used instead).
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return super::simd::Isa::best() == Some(super::simd::Isa::Avx512);
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Runs `y = conv(x, w) (+ bias)` on a Winograd kernel if `imp` asks for one
/// (or, for [`ConvImpl::Auto`], if the measured rule picks one) and the
/// convolution is an f32 one that [`applies`]; returns whether it did. `y` is
/// then fully overwritten.
pub(super) fn dispatch<T: Element>(
    g: &Geometry,
    x: &[T],
    w: &[T],
    y: &mut [T],
    ep: &Epilogue<'_, T>,
    imp: ConvImpl,
) -> bool {
    if !applies(g) {
        return false;
    }
    let variant = match imp {
        ConvImpl::WinogradF2 => Variant::F2,
        ConvImpl::WinogradF4 => Variant::F4,
        ConvImpl::Auto if simd_available() => match choose(g) {
            Some(v) => v,
            None => return false,
        },
        _ => return false,
    };
    let (Some(x), Some(w), Some(y), Some(ep)) = (as_f32(x), as_f32(w), as_f32_mut(y), ep_f32(ep))
    else {
        return false;
    };
    forward(g, x, w, y, ep.bias, ep.relu, variant, true);
    true
}

/// One value the transforms run on: an `f32` (portable) or 16 lanes (AVX-512).
trait Lane: Copy {
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    /// `self · c + o`.
    fn mul_add(self, c: f32, o: Self) -> Self;
}

impl Lane for f32 {
    #[inline(always)]
    fn add(self, o: f32) -> f32 {
        self + o
    }
    #[inline(always)]
    fn sub(self, o: f32) -> f32 {
        self - o
    }
    #[inline(always)]
    fn mul_add(self, c: f32, o: f32) -> f32 {
        self * c + o
    }
}

/// The transforms of one variant; `A = m + 2` is the input tile size.
trait Transform<const A: usize, const M: usize> {
    /// `G` (A × 3), exact in f64.
    const G: [[f64; 3]; A];
    /// `Bᵀ d` for one column (or row) `d` of an input tile.
    fn bt<L: Lane>(d: [L; A]) -> [L; A];
    /// `Aᵀ m` for one column (or row) of a transformed output tile.
    fn at<L: Lane>(m: [L; A]) -> [L; M];
}

struct F23;
struct F43;

impl Transform<4, 2> for F23 {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    #[inline(always)]
    fn bt<L: Lane>(d: [L; 4]) -> [L; 4] {
        [
            d[0].sub(d[2]),
            d[1].add(d[2]),
            d[2].sub(d[1]),
            d[1].sub(d[3]),
        ]
    }
    #[inline(always)]
    fn at<L: Lane>(m: [L; 4]) -> [L; 2] {
        [m[0].add(m[1]).add(m[2]), m[1].sub(m[2]).sub(m[3])]
    }
}

impl Transform<6, 4> for F43 {
    const G: [[f64; 3]; 6] = [
        [0.25, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];
    #[inline(always)]
    fn bt<L: Lane>(d: [L; 6]) -> [L; 6] {
        let (s12, s34) = (d[1].add(d[2]), d[3].add(d[4]));
        let (d12, d43) = (d[1].sub(d[2]), d[4].sub(d[3]));
        let (d42, d31) = (d[4].sub(d[2]), d[3].sub(d[1]));
        [
            d[0].mul_add(4.0, d[2].mul_add(-5.0, d[4])),
            s12.mul_add(-4.0, s34),
            d12.mul_add(4.0, d43),
            d31.mul_add(2.0, d42),
            d31.mul_add(-2.0, d42),
            d[1].mul_add(4.0, d[3].mul_add(-5.0, d[5])),
        ]
    }
    #[inline(always)]
    fn at<L: Lane>(m: [L; 6]) -> [L; 4] {
        let (a, b) = (m[1].add(m[2]), m[1].sub(m[2]));
        let (c, d) = (m[3].add(m[4]), m[3].sub(m[4]));
        [
            m[0].add(a).add(c),
            d.mul_add(2.0, b),
            c.mul_add(4.0, a),
            d.mul_add(8.0, b.add(m[5])),
        ]
    }
}

/// `U = G g Gᵀ` for every `(co, ci)`, in f64 then rounded, as `[α², c_out, c_in]`
/// (element-major, so each element's channel matrix is contiguous).
fn transform_weights<const A: usize, const M: usize, T: Transform<A, M>>(
    g: &Geometry,
    w: &[f32],
) -> Vec<f32> {
    let (c_out, c_in) = (g.c_out, g.c_in);
    let mut u = vec![0.0f32; A * A * c_out * c_in];
    for co in 0..c_out {
        for ci in 0..c_in {
            let k = &w[(co * c_in + ci) * 9..][..9];
            // t = G g  (A × 3)
            let mut t = [[0.0f64; 3]; A];
            for (i, row) in t.iter_mut().enumerate() {
                for (l, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|q| T::G[i][q] * k[q * 3 + l] as f64).sum();
                }
            }
            for i in 0..A {
                for j in 0..A {
                    let v: f64 = (0..3).map(|l| t[i][l] * T::G[j][l]).sum();
                    u[((i * A + j) * c_out + co) * c_in + ci] = v as f32;
                }
            }
        }
    }
    u
}

/// `y [B, c_out, D, H_out, W_out] = conv(x, w) (+ bias) (then ReLU)`, fully
/// overwritten, on the AVX-512 kernel when `simd` (and the CPU has it), else
/// the portable twin. Requires [`applies`]`(g)`.
#[allow(clippy::too_many_arguments)]
pub(super) fn forward(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    bias: Option<&[f32]>,
    relu: bool,
    variant: Variant,
    simd: bool,
) {
    debug_assert!(applies(g));
    #[cfg(target_arch = "x86_64")]
    if simd && simd_available() {
        return match variant {
            Variant::F2 => simd_forward::<4, 2, F23>(g, x, w, y, bias, relu),
            Variant::F4 => simd_forward::<6, 4, F43>(g, x, w, y, bias, relu),
        };
    }
    let _ = simd;
    match variant {
        Variant::F2 => portable_forward::<4, 2, F23>(g, x, w, y, bias, relu),
        Variant::F4 => portable_forward::<6, 4, F43>(g, x, w, y, bias, relu),
    }
}

/// Spatial bookkeeping shared by both kernels: images are `(b, d)` planes.
struct Plan {
    h_in: usize,
    w_in: usize,
    h_out: usize,
    w_out: usize,
    pad_h: usize,
    pad_w: usize,
    depth: usize,
    /// Tiles per output row / column.
    tiles_h: usize,
    tiles_w: usize,
}

impl Plan {
    fn new(g: &Geometry, m: usize) -> Plan {
        Plan {
            h_in: g.input[1],
            w_in: g.input[2],
            h_out: g.output[1],
            w_out: g.output[2],
            pad_h: g.padding[1],
            pad_w: g.padding[2],
            depth: g.input[0],
            tiles_h: g.output[1].div_ceil(m),
            tiles_w: g.output[2].div_ceil(m),
        }
    }

    /// Offsets of image `n = b·D + d`, channel 0, in `x` and `y`.
    fn image_offsets(&self, g: &Geometry, n: usize) -> (usize, usize) {
        let (b, d) = (n / self.depth, n % self.depth);
        let (hw_in, hw_out) = (self.h_in * self.w_in, self.h_out * self.w_out);
        (
            (b * g.c_in * self.depth + d) * hw_in,
            (b * g.c_out * self.depth + d) * hw_out,
        )
    }
}

/// The portable twin: one tile at a time, parallel over tile rows.
fn portable_forward<const A: usize, const M: usize, T: Transform<A, M>>(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    bias: Option<&[f32]>,
    relu: bool,
) {
    let u = transform_weights::<A, M, T>(g, w);
    let p = Plan::new(g, M);
    let (c_in, c_out) = (g.c_in, g.c_out);
    let (in_plane, out_plane) = (g.in_plane(), g.out_plane());
    let rows = g.batch * p.depth * p.tiles_h;
    // SAFETY: each task writes only the output rows of its own tile row.
    let y_ptr = unsafe { SharedMut::new(y) };
    (0..rows).into_par_iter().for_each_init(
        || (vec![0.0f32; A * A * c_in], vec![0.0f32; A * A * c_out]),
        |(v, mm), row| {
            let (n, th) = (row / p.tiles_h, row % p.tiles_h);
            let (x_img, y_img) = p.image_offsets(g, n);
            for tw in 0..p.tiles_w {
                for ci in 0..c_in {
                    let plane = &x[x_img + ci * in_plane..];
                    // d[r][c] = x[th·m + r − p, tw·m + c − p] (0 outside)
                    let d: [[f32; A]; A] = std::array::from_fn(|r| {
                        std::array::from_fn(|c| {
                            let ih = (th * M + r).checked_sub(p.pad_h);
                            let iw = (tw * M + c).checked_sub(p.pad_w);
                            match (ih, iw) {
                                (Some(ih), Some(iw)) if ih < p.h_in && iw < p.w_in => {
                                    plane[ih * p.w_in + iw]
                                }
                                _ => 0.0,
                            }
                        })
                    });
                    // columns first: t[.][c] = Bᵀ d[.][c], then rows: V[i][.] = t[i][.] B
                    let cols: [[f32; A]; A] =
                        std::array::from_fn(|c| T::bt(std::array::from_fn(|r| d[r][c])));
                    for i in 0..A {
                        let row = T::bt(std::array::from_fn(|c| cols[c][i]));
                        for (j, val) in row.into_iter().enumerate() {
                            v[(i * A + j) * c_in + ci] = val;
                        }
                    }
                }
                for e in 0..A * A {
                    let ve = &v[e * c_in..][..c_in];
                    for co in 0..c_out {
                        let ue = &u[(e * c_out + co) * c_in..][..c_in];
                        let mut acc = 0.0f32;
                        for (a, b) in ue.iter().zip(ve) {
                            acc += a * b;
                        }
                        mm[co * A * A + e] = acc;
                    }
                }
                for co in 0..c_out {
                    let me = &mm[co * A * A..][..A * A];
                    // columns first: s[j] = Aᵀ M[.][j], then rows: Y[a][.] = s[.][a] A
                    let cols: [[f32; M]; A] =
                        std::array::from_fn(|j| T::at(std::array::from_fn(|i| me[i * A + j])));
                    let b = bias.map_or(0.0, |b| b[co]);
                    #[allow(clippy::needless_range_loop)]
                    // the index also addresses other arrays / memory
                    for a in 0..M {
                        let oh = th * M + a;
                        if oh >= p.h_out {
                            break;
                        }
                        let out = T::at(std::array::from_fn(|j| cols[j][a]));
                        for (bb, val) in out.into_iter().enumerate() {
                            let ow = tw * M + bb;
                            if ow >= p.w_out {
                                break;
                            }
                            let mut val = val + b;
                            if relu {
                                val = crate::ops::elementwise::relu(val);
                            }
                            // SAFETY: (n, co, oh, ow) lies in `y` and belongs to
                            // this task's tile row only.
                            unsafe {
                                *y_ptr.ptr_at(y_img + co * out_plane + oh * p.w_out + ow) = val;
                            }
                        }
                    }
                }
            }
        },
    );
}

#[cfg(target_arch = "x86_64")]
use avx512::simd_forward;

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{transform_weights, Lane, Plan, Transform};
    use crate::ops::conv::kernels::Geometry;
    use crate::ops::parallel::SharedMut;
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    /// Output channels per register block.
    const COB: usize = 8;
    /// Slots (16 tiles each) per task and register block.
    const NV: usize = 3;
    const LANES: usize = 16;

    /// 16 lanes of f32. Only created inside `#[target_feature(enable =
    /// "avx512f")]` functions, which run after `available()` was checked.
    #[derive(Clone, Copy)]
    struct V(__m512);

    impl Lane for V {
        #[inline(always)]
        fn add(self, o: V) -> V {
            // SAFETY: V exists only on CPUs with AVX-512F (see the type).
            V(unsafe { _mm512_add_ps(self.0, o.0) })
        }
        #[inline(always)]
        fn sub(self, o: V) -> V {
            // SAFETY: as above.
            V(unsafe { _mm512_sub_ps(self.0, o.0) })
        }
        #[inline(always)]
        fn mul_add(self, c: f32, o: V) -> V {
            // SAFETY: as above.
            V(unsafe { _mm512_fmadd_ps(self.0, _mm512_set1_ps(c), o.0) })
        }
    }

    /// One slot: 16 tiles `tw0 .. tw0 + 16` of tile row `th` of image `n`.
    #[derive(Clone, Copy, Default)]
    struct Slot {
        x_img: usize,
        y_img: usize,
        th: usize,
        tw0: usize,
        /// `false` for a padding slot of the last task.
        live: bool,
    }

    /// `[1, 2, …, 15, 16 + k]`: shift one lane down, lane 15 from lane `k` of the second operand.
    const SHIFT: [[i32; 16]; 2] = [
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16],
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 17],
    ];

    /// Lane permutes that gather the tiles' columns: `gather[c][t] =
    /// row[m·t + c]` from the `m + 1` vectors holding columns `0 .. 16(m+1)`.
    #[inline(always)]
    unsafe fn deinterleave<const A: usize, const M: usize>(u: &[__m512; 5]) -> [__m512; A] {
        let mut out = [_mm512_setzero_ps(); A];
        let shift0 = _mm512_loadu_si512(SHIFT[0].as_ptr() as *const _);
        let shift1 = _mm512_loadu_si512(SHIFT[1].as_ptr() as *const _);
        if M == 2 {
            let even = _mm512_loadu_si512(
                [0i32, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30].as_ptr() as *const _,
            );
            let odd = _mm512_loadu_si512(
                [1i32, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31].as_ptr() as *const _,
            );
            out[0] = _mm512_permutex2var_ps(u[0], even, u[1]);
            out[1] = _mm512_permutex2var_ps(u[0], odd, u[1]);
            out[2] = _mm512_permutex2var_ps(out[0], shift0, u[2]);
            out[3] = _mm512_permutex2var_ps(out[1], shift1, u[2]);
        } else {
            // b0 = [c0 of tiles 0..8, c1 of tiles 0..8], b1 = [c2…, c3…] (from u0, u1)
            let i01 = _mm512_loadu_si512(
                [0i32, 4, 8, 12, 16, 20, 24, 28, 1, 5, 9, 13, 17, 21, 25, 29].as_ptr() as *const _,
            );
            let i23 = _mm512_loadu_si512(
                [
                    2i32, 6, 10, 14, 18, 22, 26, 30, 3, 7, 11, 15, 19, 23, 27, 31,
                ]
                .as_ptr() as *const _,
            );
            let b0 = _mm512_permutex2var_ps(u[0], i01, u[1]);
            let b1 = _mm512_permutex2var_ps(u[0], i23, u[1]);
            let b2 = _mm512_permutex2var_ps(u[2], i01, u[3]);
            let b3 = _mm512_permutex2var_ps(u[2], i23, u[3]);
            out[0] = _mm512_shuffle_f32x4::<0x44>(b0, b2);
            out[1] = _mm512_shuffle_f32x4::<0xEE>(b0, b2);
            out[2] = _mm512_shuffle_f32x4::<0x44>(b1, b3);
            out[3] = _mm512_shuffle_f32x4::<0xEE>(b1, b3);
            out[4] = _mm512_permutex2var_ps(out[0], shift0, u[4]);
            out[5] = _mm512_permutex2var_ps(out[1], shift1, u[4]);
        }
        out
    }

    /// The inverse of the gather for the outputs: `row[m·t + b] = y[b][t]`,
    /// as `m` vectors of 16 consecutive columns.
    #[inline(always)]
    unsafe fn interleave<const M: usize>(y: &[__m512; M]) -> [__m512; 4] {
        let lo = _mm512_loadu_si512(
            [0i32, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23].as_ptr() as *const _,
        );
        let hi = _mm512_loadu_si512(
            [
                8i32, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31,
            ]
            .as_ptr() as *const _,
        );
        let mut out = [_mm512_setzero_ps(); 4];
        if M == 2 {
            out[0] = _mm512_permutex2var_ps(y[0], lo, y[1]);
            out[1] = _mm512_permutex2var_ps(y[0], hi, y[1]);
        } else {
            let z0 = _mm512_permutex2var_ps(y[0], lo, y[1]);
            let z1 = _mm512_permutex2var_ps(y[0], hi, y[1]);
            let w0 = _mm512_permutex2var_ps(y[2], lo, y[3]);
            let w1 = _mm512_permutex2var_ps(y[2], hi, y[3]);
            let q0 = _mm512_loadu_si512(
                [0i32, 1, 16, 17, 2, 3, 18, 19, 4, 5, 20, 21, 6, 7, 22, 23].as_ptr() as *const _,
            );
            let q1 = _mm512_loadu_si512(
                [
                    8i32, 9, 24, 25, 10, 11, 26, 27, 12, 13, 28, 29, 14, 15, 30, 31,
                ]
                .as_ptr() as *const _,
            );
            out[0] = _mm512_permutex2var_ps(z0, q0, w0);
            out[1] = _mm512_permutex2var_ps(z0, q1, w0);
            out[2] = _mm512_permutex2var_ps(z1, q0, w1);
            out[3] = _mm512_permutex2var_ps(z1, q1, w1);
        }
        out
    }

    /// Lanes `l` of a 16-column load starting at column `start` that fall in `0..n`.
    fn col_mask(start: isize, n: usize) -> u16 {
        let mut m = 0u16;
        for l in 0..16 {
            let c = start + l as isize;
            if c >= 0 && (c as usize) < n {
                m |= 1 << l;
            }
        }
        m
    }

    /// See [`super::forward`]; requires AVX-512F (checked by the caller).
    pub(super) fn simd_forward<const A: usize, const M: usize, T: Transform<A, M>>(
        g: &Geometry,
        x: &[f32],
        w: &[f32],
        y: &mut [f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) {
        let (c_in, c_out) = (g.c_in, g.c_out);
        let blocks = c_out.div_ceil(COB);
        // U repacked [e][block][ci][8], zero past c_out, for the broadcasts.
        let u = transform_weights::<A, M, T>(g, w);
        let mut up = vec![0.0f32; A * A * blocks * c_in * COB];
        for e in 0..A * A {
            for co in 0..c_out {
                for ci in 0..c_in {
                    up[((e * blocks + co / COB) * c_in + ci) * COB + co % COB] =
                        u[(e * c_out + co) * c_in + ci];
                }
            }
        }
        let p = Plan::new(g, M);
        let per_row = p.tiles_w.div_ceil(LANES);
        let slots = g.batch * p.depth * p.tiles_h * per_row;
        let tasks = slots.div_ceil(NV);
        let slot = |index: usize| -> Slot {
            if index >= slots {
                return Slot::default();
            }
            let row = index / per_row;
            let (n, th) = (row / p.tiles_h, row % p.tiles_h);
            let (x_img, y_img) = p.image_offsets(g, n);
            Slot {
                x_img,
                y_img,
                th,
                tw0: (index % per_row) * LANES,
                live: true,
            }
        };
        let (in_plane, out_plane) = (g.in_plane(), g.out_plane());
        let bias_v: Vec<f32> = (0..c_out).map(|c| bias.map_or(0.0, |b| b[c])).collect();
        // SAFETY: each task stores only its own slots' output tiles.
        let y_ptr = unsafe { SharedMut::new(y) };
        let (x_ptr, u_ptr) = (x.as_ptr() as usize, up.as_ptr() as usize);
        let (v_len, m_len) = (A * A * c_in * NV * LANES, c_out * A * A * NV * LANES);
        (0..tasks).into_par_iter().for_each(|task| {
            let s: [Slot; NV] = std::array::from_fn(|v| slot(task * NV + v));
            // One scratch per thread, reused across tasks and calls (every
            // element the kernel reads it wrote first in the same task).
            SCRATCH.with(|scratch| {
                let mut scratch = scratch.borrow_mut();
                if scratch.len() < v_len + m_len {
                    scratch.resize(v_len + m_len, 0.0);
                }
                let (vbuf, mbuf) = scratch.split_at_mut(v_len);
                // SAFETY: AVX-512F was checked by the caller; the kernel's
                // loads stay inside `x` (masks), its stores inside this task's
                // slots of `y`, and its scratch accesses inside the buffers.
                unsafe {
                    task_kernel::<A, M, T>(
                        &p,
                        &s,
                        x_ptr as *const f32,
                        in_plane,
                        c_in,
                        c_out,
                        u_ptr as *const f32,
                        vbuf,
                        &mut mbuf[..m_len],
                        y_ptr,
                        out_plane,
                        &bias_v,
                        relu,
                    );
                }
            });
        });
    }

    thread_local! {
        /// Per-thread transform buffers `V` and `M` of the running task.
        static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn task_kernel<const A: usize, const M: usize, T: Transform<A, M>>(
        p: &Plan,
        s: &[Slot; NV],
        x: *const f32,
        in_plane: usize,
        c_in: usize,
        c_out: usize,
        up: *const f32,
        vbuf: &mut [f32],
        mbuf: &mut [f32],
        y: SharedMut<'_, f32>,
        out_plane: usize,
        bias: &[f32],
        relu: bool,
    ) {
        let stride = NV * LANES; // floats per (element, channel) row of vbuf / mbuf
        let nvec = M + 1; // 16-column loads per input row
                          // 1. input transform: vbuf[(e·c_in + ci)·48 + 16v ..] = V_ci[e] of slot v
        for (v, sl) in s.iter().enumerate() {
            if !sl.live {
                for e in 0..A * A {
                    for ci in 0..c_in {
                        vbuf[(e * c_in + ci) * stride + v * LANES..][..LANES].fill(0.0);
                    }
                }
                continue;
            }
            let col0 = (sl.tw0 * M) as isize - p.pad_w as isize;
            let masks: [u16; 5] =
                std::array::from_fn(|q| col_mask(col0 + (q * LANES) as isize, p.w_in));
            let rows: [Option<usize>; A] = std::array::from_fn(|r| {
                let ih = (sl.th * M + r).checked_sub(p.pad_h)?;
                (ih < p.h_in).then_some(ih)
            });
            for ci in 0..c_in {
                let plane = x.add(sl.x_img + ci * in_plane);
                // d[r][q]: 16 columns col0 + 16q .. of input row r of the tile row
                let mut d = [[_mm512_setzero_ps(); 5]; A];
                for (r, row) in rows.iter().enumerate() {
                    if let Some(ih) = row {
                        let base = plane.add(ih * p.w_in);
                        for q in 0..nvec {
                            // masked-out lanes are not accessed (wrapping address)
                            d[r][q] = _mm512_maskz_loadu_ps(
                                masks[q],
                                base.wrapping_offset(col0 + (q * LANES) as isize),
                            );
                        }
                    }
                }
                // columns first: t[i][q] = (Bᵀ d)[i] per 16-column vector
                let mut t = [[_mm512_setzero_ps(); 5]; A];
                for q in 0..nvec {
                    let col = T::bt::<V>(std::array::from_fn(|r| V(d[r][q])));
                    for i in 0..A {
                        t[i][q] = col[i].0;
                    }
                }
                for (i, ti) in t.iter().enumerate() {
                    let gathered = deinterleave::<A, M>(ti);
                    let row = T::bt::<V>(std::array::from_fn(|c| V(gathered[c])));
                    for (j, val) in row.iter().enumerate() {
                        let dst = vbuf
                            .as_mut_ptr()
                            .add(((i * A + j) * c_in + ci) * stride + v * LANES);
                        _mm512_storeu_ps(dst, val.0);
                    }
                }
            }
        }
        // 2. per element, M[co][e] = Σ_ci U[e][co][ci] · V[e][ci] in blocks of 8 × 3 slots
        let blocks = c_out.div_ceil(COB);
        for e in 0..A * A {
            let ve = vbuf.as_ptr().add(e * c_in * stride);
            for blk in 0..blocks {
                let ue = up.add((e * blocks + blk) * c_in * COB);
                let mut acc = [[_mm512_setzero_ps(); NV]; COB];
                for ci in 0..c_in {
                    let vc = ve.add(ci * stride);
                    let xv: [__m512; NV] =
                        std::array::from_fn(|v| _mm512_loadu_ps(vc.add(v * LANES)));
                    let uc = ue.add(ci * COB);
                    for (c, acc_c) in acc.iter_mut().enumerate() {
                        let wv = _mm512_set1_ps(*uc.add(c));
                        for v in 0..NV {
                            acc_c[v] = _mm512_fmadd_ps(wv, xv[v], acc_c[v]);
                        }
                    }
                }
                let co_n = (c_out - blk * COB).min(COB);
                for (c, acc_c) in acc.iter().enumerate().take(co_n) {
                    let dst = mbuf
                        .as_mut_ptr()
                        .add(((blk * COB + c) * A * A + e) * stride);
                    #[allow(clippy::needless_range_loop)]
                    // the index also addresses other arrays / memory
                    for v in 0..NV {
                        _mm512_storeu_ps(dst.add(v * LANES), acc_c[v]);
                    }
                }
            }
        }
        // 3. output transform, bias, ReLU, interleaved masked stores
        for (v, sl) in s.iter().enumerate() {
            if !sl.live {
                continue;
            }
            let col0 = sl.tw0 * M;
            let out_masks: [u16; 4] =
                std::array::from_fn(|q| col_mask((col0 + q * LANES) as isize, p.w_out));
            #[allow(clippy::needless_range_loop)] // the index also addresses other arrays / memory
            for co in 0..c_out {
                let me = mbuf.as_ptr().add(co * A * A * stride + v * LANES);
                let cols: [[V; M]; A] = std::array::from_fn(|j| {
                    T::at::<V>(std::array::from_fn(|i| {
                        V(_mm512_loadu_ps(me.add((i * A + j) * stride)))
                    }))
                });
                let b = _mm512_set1_ps(bias[co]);
                #[allow(clippy::needless_range_loop)]
                // the index also addresses other arrays / memory
                for a in 0..M {
                    let oh = sl.th * M + a;
                    if oh >= p.h_out {
                        break;
                    }
                    let out = T::at::<V>(std::array::from_fn(|j| cols[j][a]));
                    let phases: [__m512; M] = std::array::from_fn(|bb| {
                        let val = _mm512_add_ps(out[bb].0, b);
                        if relu {
                            crate::ops::conv::epilogue::relu_m512(val)
                        } else {
                            val
                        }
                    });
                    let row = interleave::<M>(&phases);
                    let dst = y.ptr_at(sl.y_img + co * out_plane + oh * p.w_out);
                    for q in 0..M {
                        if out_masks[q] != 0 {
                            _mm512_mask_storeu_ps(dst.add(col0 + q * LANES), out_masks[q], row[q]);
                        }
                    }
                }
            }
        }
    }
}
