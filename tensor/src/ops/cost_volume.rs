//! The fused per-source pairwise cost of LAMVSNet (SPEC §4.3–4.5, §5.1–5.2):
//! homography warp + bilinear sampling + Hadamard product + Conv3d C→1, in one
//! pass that never holds the `[B, C, D, H, W]` warped or product volume.
//!
//! # Math
//!
//! Per batch element `b` with relative projection `R'`, `t'` (one
//! [`Homography`]), hypothesis `k` and reference pixel `(y, x)` with depth
//! `d = hyp[b, k, y, x]`:
//!
//! ```text
//! q      = R'·[x, y, 1]ᵀ·d + t'            (q_z == 0 exactly → q_z + 1e-5; nothing masked)
//! u, v   = q_x / q_z,  q_y / q_z
//! u_n    = u / ((W − 1)/2) − 1,   v_n = v / ((H − 1)/2) − 1          (grid, SPEC §4.4)
//! ū, v̄  = (u_n + 1)·(W − 1)/2,   (v_n + 1)·(H − 1)/2                 (grid_sample, align_corners)
//! S[c, k, y, x] = bilinear_zeros(src[b, c], ū, v̄)                       (SPEC §4.5)
//! V[c, k, y, x] = ref[b, c, y, x] · S[c, k, y, x]
//! out[b, 0, k, y, x] = Σ_{c, dk, dy, dx} w[0, c, dk, dy, dx] · V[c, k+dk−1, y+dy−1, x+dx−1]
//! ```
//!
//! with `V = 0` outside the volume (padding 1 in D, H, W) and no bias.
//! Backward (the warp coordinates are constants, SPEC §4.2), with `G = d_out`:
//!
//! ```text
//! dV[c, j, y, x]      = Σ_{dk, dy, dx} w[c, dk, dy, dx] · G[j−dk+1, y−dy+1, x−dx+1]
//! d_w[c, dk, dy, dx]  = Σ_{j, y, x} V[c, j, y, x] · G[j−dk+1, y−dy+1, x−dx+1]
//! d_ref[c, y, x]      = Σ_j dV[c, j, y, x] · S[c, j, y, x]
//! d_src[c, corner]   += bilinear weight · ref[c, y, x] · dV[c, j, y, x]   (scatter)
//! ```
//!
//! PyTorch (reference `homography_warp` + `cost_aggregation.prob.{s}`):
//! `F.conv3d(ref[:, :, None] * F.grid_sample(src, grid.view(B, D·H, W, 2),
//! mode="bilinear", padding_mode="zeros", align_corners=True).view(B, C, D, H, W),
//! weight, bias=None, stride=1, padding=1)`, the grid built under `no_grad`.
//! The coordinate arithmetic (ray rounded to `T`, then `ray·d + t'`, the
//! divisions, the normalisation and the un-normalisation) is done in `T` in the
//! reference's order, so the sample points are those of [`homography_grid`]
//! followed by `grid_sample`, bit for bit; only the convolution sums in a
//! different order.
//!
//! # Kernels
//!
//! The features are first copied channels-last (`[B, H·W, C]`), so each
//! bilinear corner is one contiguous channel vector (gathers and scatters
//! vectorise over `C`). Work is split into `(batch, tile of output rows)`
//! tasks that stream over the hypotheses. Forward: for each product plane `j` a task samples its rows
//! plus a one-row halo once into a `[C, rows + 2, W + pad]` scratch, then adds
//! that plane's contribution to output planes `j − 1, j, j + 1` (one pass over
//! the plane feeds all three, register-blocked along `x`). Backward: per plane a
//! task stages `G` (with halo) for planes `j − 1..=j + 1` in a ring of three,
//! computes `dV` for its own rows only (no halo: `G` is an input), and from
//! `dV`, the recomputed `S` and `V` forms `d_ref` (rows it owns), `d_w` (a
//! private `f64` partial) and the `d_src` scatter into one of a fixed number of
//! private accumulators, reduced at the end in a fixed order, so results do not
//! depend on the thread count. The multiply-adds of the convolution use fused
//! multiply-add (exactly rounded, so every code path gives the same bits); the
//! hot loops are compiled for AVX-512 or AVX2 when the CPU has them.
//!
//! [`naive_cost_volume`] and [`naive_cost_volume_backward`] compose the
//! existing kernels (`grid_sample`, `mul`, `conv3d`) and are the test oracle.

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::ops::conv::{conv3d, conv3d_backward, Conv3dParams};
use crate::ops::elementwise::{binary_backward, mul, BinaryOp};
use crate::ops::grid_sample::{grid_sample, grid_sample_backward_input};
use crate::Tensor;
use rayon::prelude::*;

/// The relative projection `T = M_src · M_ref⁻¹` of one batch element, split
/// as `R' = T[0:3, 0:3]` and `t' = T[0:3, 3]` (SPEC §4.2), in `f64`; it is
/// rounded to the element type before use, as the reference does in float32.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography {
    /// `R'`, row-major.
    pub rot: [[f64; 3]; 3],
    /// `t'`.
    pub trans: [f64; 3],
}

impl Homography {
    /// The identity warp (source camera = reference camera).
    pub fn identity() -> Self {
        Homography {
            rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            trans: [0.0; 3],
        }
    }
}

/// Sizes of one call, checked by [`check_inputs`].
#[derive(Clone, Copy, Debug)]
struct Dims {
    batch: usize,
    channels: usize,
    depth: usize,
    height: usize,
    width: usize,
}

impl Dims {
    fn plane(&self) -> usize {
        self.height * self.width
    }
}

fn check_hypotheses(
    op: &'static str,
    homographies: &[Homography],
    hyp: &[usize],
) -> Result<(usize, usize, usize, usize)> {
    let &[b, d, h, w] = hyp else {
        return Err(TensorError::BadRank {
            op,
            shape: hyp.to_vec(),
            expected: "hypotheses of rank 4 [B, D, H, W]".into(),
        });
    };
    if homographies.len() != b {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "{} homographies for a batch of {b} (hypotheses {hyp:?})",
                homographies.len()
            ),
        });
    }
    if h < 2 || w < 2 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("the align_corners normalisation needs H, W >= 2, got {h}x{w}"),
        });
    }
    Ok((b, d, h, w))
}

fn check_inputs(
    op: &'static str,
    ref_feat: &[usize],
    src_feat: &[usize],
    homographies: &[Homography],
    hyp: &[usize],
    weight: &[usize],
) -> Result<Dims> {
    let (b, d, h, w) = check_hypotheses(op, homographies, hyp)?;
    if ref_feat.len() != 4 {
        return Err(TensorError::BadRank {
            op,
            shape: ref_feat.to_vec(),
            expected: "ref_feat of rank 4 [B, C, H, W]".into(),
        });
    }
    let c = ref_feat[1];
    if ref_feat != [b, c, h, w] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: ref_feat.to_vec(),
            rhs: hyp.to_vec(),
            expected: "ref_feat [B, C, H, W] with B, H, W of hypotheses [B, D, H, W]".into(),
        });
    }
    if src_feat != ref_feat {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: src_feat.to_vec(),
            rhs: ref_feat.to_vec(),
            expected: "src_feat of the same shape as ref_feat".into(),
        });
    }
    if weight != [1, c, 3, 3, 3] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: weight.to_vec(),
            rhs: ref_feat.to_vec(),
            expected: format!("weight [1, C, 3, 3, 3] with C = {c}"),
        });
    }
    Ok(Dims {
        batch: b,
        channels: c,
        depth: d,
        height: h,
        width: w,
    })
}

fn check_d_out(op: &'static str, d: &Dims, d_out: &[usize]) -> Result<()> {
    let expected = [d.batch, 1, d.depth, d.height, d.width];
    if d_out != expected {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: expected.to_vec(),
            expected: "d_out of the output shape [B, 1, D, H, W]".into(),
        });
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Coordinates and bilinear corners
// ---------------------------------------------------------------------------

/// The warp of one batch element in the element type, with the constants of
/// the grid normalisation and of `grid_sample`'s un-normalisation.
#[derive(Clone, Copy)]
struct Projector<T> {
    /// `R'` rounded to `T`, widened back to `f64` for the exact ray.
    rot: [[f64; 3]; 3],
    trans: [T; 3],
    /// `(W − 1)/2`, `(H − 1)/2` as the reference's Python floats, rounded to `T`.
    half_w: T,
    half_h: T,
    /// `grid_sample`'s `T(size − 1) / 2` (align_corners).
    scale_w: T,
    scale_h: T,
    width: usize,
    height: usize,
}

impl<T: Element> Projector<T> {
    fn new(hom: &Homography, height: usize, width: usize) -> Self {
        let two = T::of(2.0);
        Projector {
            rot: hom.rot.map(|row| row.map(|v| T::of(v).as_f64())),
            trans: hom.trans.map(T::of),
            half_w: T::of((width as f64 - 1.0) / 2.0),
            half_h: T::of((height as f64 - 1.0) / 2.0),
            scale_w: T::of((width - 1) as f64) / two,
            scale_h: T::of((height - 1) as f64) / two,
            width,
            height,
        }
    }

    /// `R'·[x, y, 1]ᵀ` computed exactly and rounded once to `T` (the
    /// reference's float32 matmul with K = 3).
    #[inline(always)]
    fn ray(&self, x: usize, y: usize) -> [T; 3] {
        let (xf, yf) = (x as f64, y as f64);
        let r = &self.rot;
        [0, 1, 2].map(|i| T::of(r[i][0] * xf + r[i][1] * yf + r[i][2]))
    }

    /// The normalised grid point `(u_n, v_n)` of a ray at depth `depth`.
    #[inline(always)]
    fn grid_point(&self, ray: [T; 3], depth: T) -> (T, T) {
        let qx = ray[0] * depth + self.trans[0];
        let qy = ray[1] * depth + self.trans[1];
        let mut qz = ray[2] * depth + self.trans[2];
        if qz == T::zero() {
            qz += T::of(1e-5);
        }
        let (u, v) = (qx / qz, qy / qz);
        (u / self.half_w - T::one(), v / self.half_h - T::one())
    }

    /// The rays of image rows `rows`, one array per component.
    fn rays(&self, rows: std::ops::Range<usize>) -> Rays<T> {
        let first_row = rows.start;
        let mut rays = Rays {
            x: Vec::new(),
            y: Vec::new(),
            z: Vec::new(),
            first_row,
        };
        for y in rows {
            for x in 0..self.width {
                let [rx, ry, rz] = self.ray(x, y);
                rays.x.push(rx);
                rays.y.push(ry);
                rays.z.push(rz);
            }
        }
        rays
    }

    /// The bilinear corners of image row `y` at per-pixel depths `depth_row`,
    /// as `grid_sample` (align_corners = true, zero padding) computes them
    /// from the grid points of [`grid_point`](Self::grid_point). The
    /// arithmetic runs first over the whole row (it vectorises; same
    /// operations, same bits), then the corner logic per pixel.
    /// `ix`, `iy` are scratch rows.
    #[inline(always)]
    fn row_corners(
        &self,
        rays: &Rays<T>,
        y: usize,
        depth_row: &[T],
        (ix, iy): (&mut [T], &mut [T]),
        out: &mut [Corners<T>],
    ) {
        let w = self.width;
        let at = (y - rays.first_row) * w;
        let (rx, ry, rz) = (&rays.x[at..][..w], &rays.y[at..][..w], &rays.z[at..][..w]);
        let (ix, iy, depth_row) = (&mut ix[..w], &mut iy[..w], &depth_row[..w]);
        let guard = T::of(1e-5);
        for x in 0..w {
            let depth = depth_row[x];
            let qx = rx[x] * depth + self.trans[0];
            let qy = ry[x] * depth + self.trans[1];
            let qz = rz[x] * depth + self.trans[2];
            let qz = if qz == T::zero() { qz + guard } else { qz };
            let (gx, gy) = (
                qx / qz / self.half_w - T::one(),
                qy / qz / self.half_h - T::one(),
            );
            ix[x] = (gx + T::one()) * self.scale_w;
            iy[x] = (gy + T::one()) * self.scale_h;
        }
        for ((corner, &px), &py) in out.iter_mut().zip(ix.iter()).zip(iy.iter()) {
            *corner = self.pixel_corners(px, py);
        }
    }

    /// The bilinear corners of source pixel coordinate `(ix, iy)`.
    #[inline(always)]
    fn pixel_corners(&self, ix: T, iy: T) -> Corners<T> {
        let (Some(x0), Some(y0)) = (floor_near(ix, self.width), floor_near(iy, self.height)) else {
            return Corners::default();
        };
        let w = ix - T::of(x0 as f64);
        let n = iy - T::of(y0 as f64);
        let (e, s) = (T::one() - w, T::one() - n);
        let mut c = Corners {
            offset: [0; 4],
            weight: [s * e, s * w, n * e, n * w],
            mask: 0,
        };
        for (k, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
            let (cx, cy) = (x0 + dx, y0 + dy);
            if cx >= 0 && cy >= 0 && (cx as usize) < self.width && (cy as usize) < self.height {
                c.offset[k] = cy as usize * self.width + cx as usize;
                c.mask |= 1 << k;
            }
        }
        c
    }
}

/// `R'·[x, y, 1]ᵀ` for a block of image rows from `first_row`, one array per
/// component (row-major over `(y, x)`).
struct Rays<T> {
    x: Vec<T>,
    y: Vec<T>,
    z: Vec<T>,
    first_row: usize,
}

/// `⌊pixel⌋` if the pixel is close enough to touch an image of `size` pixels;
/// `None` for NaN, ±∞ and anything a pixel or more outside.
#[inline(always)]
fn floor_near<T: Element>(pixel: T, size: usize) -> Option<isize> {
    let inside = pixel > T::of(-1.0) && pixel < T::of(size as f64);
    inside.then(|| pixel.floor().as_f64() as isize)
}

/// The four corners of one sample (order nw, ne, sw, se): offsets into a
/// channel plane, bilinear weights, and which corners are inside.
#[derive(Clone, Copy, Default)]
struct Corners<T> {
    offset: [usize; 4],
    weight: [T; 4],
    /// Bit k set = corner k inside. 0 = the point samples nothing.
    mask: u8,
}

const ALL_CORNERS: u8 = 0b1111;

/// Lanes of the channel-vector loops below (one AVX register of `f32`).
const CHANNEL_LANES: usize = 8;

/// `out[c] = Σ_k weight_k · src[offset_k · C + c]` over the corners inside,
/// for all `C = out.len()` channels of a channels-last image: per channel the
/// same operations in the same order as `grid_sample`'s gather, so the same
/// bits.
#[inline(always)]
fn gather_channels<T: Element>(src: &[T], corner: &Corners<T>, out: &mut [T]) {
    let n = out.len();
    if corner.mask == ALL_CORNERS {
        let [a, b, c, e] = corner.offset.map(|o| &src[o * n..][..n]);
        let [w0, w1, w2, w3] = corner.weight;
        let lanes = |v: &[T], i: usize| -> [T; CHANNEL_LANES] {
            v[i..i + CHANNEL_LANES]
                .try_into()
                .expect("CHANNEL_LANES long")
        };
        let mut i = 0;
        while i + CHANNEL_LANES <= n {
            let (a8, b8, c8, e8) = (lanes(a, i), lanes(b, i), lanes(c, i), lanes(e, i));
            let o8: &mut [T; CHANNEL_LANES] = (&mut out[i..i + CHANNEL_LANES])
                .try_into()
                .expect("CHANNEL_LANES long");
            for l in 0..CHANNEL_LANES {
                o8[l] = a8[l] * w0 + b8[l] * w1 + c8[l] * w2 + e8[l] * w3;
            }
            i += CHANNEL_LANES;
        }
        for l in i..n {
            out[l] = a[l] * w0 + b[l] * w1 + c[l] * w2 + e[l] * w3;
        }
    } else {
        out.fill(T::zero());
        for k in 0..4 {
            if corner.mask & (1 << k) != 0 {
                let (v, wt) = (&src[corner.offset[k] * n..][..n], corner.weight[k]);
                for (o, &x) in out.iter_mut().zip(v) {
                    *o += x * wt;
                }
            }
        }
    }
}

/// `acc[offset_k · C + c] += weight_k · values[c]` over the corners inside
/// (the adjoint of [`gather_channels`]).
#[inline(always)]
fn scatter_channels<T: Element>(acc: &mut [T], corner: &Corners<T>, values: &[T]) {
    let n = values.len();
    for k in 0..4 {
        if corner.mask & (1 << k) != 0 {
            let (dst, wt) = (&mut acc[corner.offset[k] * n..][..n], corner.weight[k]);
            for (o, &v) in dst.iter_mut().zip(values) {
                *o += wt * v;
            }
        }
    }
}

/// `[B, C, H, W]` → `[B, H·W, C]` (channels last), so the four corners of a
/// sample are four contiguous channel vectors.
fn channels_last<T: Element>(x: &[T], d: &Dims) -> Vec<T> {
    let (c, plane) = (d.channels, d.plane());
    let mut out = vec![T::zero(); x.len()];
    if c == 0 {
        return out;
    }
    out.par_chunks_mut(d.width * c)
        .enumerate()
        .for_each(|(row, dst)| {
            let (b, y) = (row / d.height, row % d.height);
            for ch in 0..c {
                let src = &x[(b * c + ch) * plane + y * d.width..][..d.width];
                for (xx, &v) in src.iter().enumerate() {
                    dst[xx * c + ch] = v;
                }
            }
        });
    out
}

/// The normalised sampling grid `[B, D·H, W, 2]` (x then y) of the warp:
/// what the reference's `homography_warp` passes to `F.grid_sample`
/// (see the module docs for the arithmetic). `hypotheses [B, D, H, W]`,
/// one [`Homography`] per batch element.
pub fn homography_grid<T: Element>(
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
) -> Result<Tensor<T>> {
    let (b, d, h, w) = check_hypotheses("homography_grid", homographies, hypotheses.shape())?;
    let plane = h * w;
    let mut grid = vec![T::zero(); b * d * plane * 2];
    if plane > 0 {
        grid.par_chunks_mut(plane * 2)
            .zip(hypotheses.data().par_chunks(plane))
            .enumerate()
            .for_each(|(bk, (out, depth))| {
                let proj = Projector::<T>::new(&homographies[bk / d.max(1)], h, w);
                for y in 0..h {
                    for x in 0..w {
                        let (gx, gy) = proj.grid_point(proj.ray(x, y), depth[y * w + x]);
                        out[(y * w + x) * 2] = gx;
                        out[(y * w + x) * 2 + 1] = gy;
                    }
                }
            });
    }
    Tensor::from_vec(&[b, d * h, w, 2], grid)
}

// ---------------------------------------------------------------------------
// Tiling, scratch layout and CPU dispatch
// ---------------------------------------------------------------------------

/// Output positions per register block along `x`.
const BLOCK: usize = 32;

/// Rows per task: enough tasks to balance two threads (≥ 8 per image) while
/// keeping the one-row halo that the forward samples twice small.
fn rows_per_tile(height: usize) -> usize {
    height.div_ceil(8).clamp(4, 32).min(height)
}

/// A padded scratch row: column 0 is `x = −1`, columns `1..=W` the image,
/// the rest zeros, so every `BLOCK` plus its ±1 neighbours is in bounds.
fn padded_stride(width: usize) -> usize {
    width.div_ceil(BLOCK) * BLOCK + 2
}

/// A raw pointer shared by rayon tasks; each task writes elements no other
/// task touches.
#[derive(Clone, Copy)]
struct SharedMut<T>(*mut T);
unsafe impl<T: Send> Send for SharedMut<T> {}
unsafe impl<T: Send> Sync for SharedMut<T> {}
impl<T> SharedMut<T> {
    /// # Safety
    /// `offset..offset + len` must lie in the allocation and be written by
    /// this task only while the slice lives.
    unsafe fn slice<'a>(self, offset: usize, len: usize) -> &'a mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(offset), len)
    }
}

/// Defines `$name`, which runs the `#[inline(always)]` function `$body` with
/// the same arguments compiled for AVX-512 or AVX2 (+FMA) when the CPU has
/// them; the crate builds for the x86-64 baseline. The results are identical
/// on every path: the only fused operations are explicit `mul_add`s.
macro_rules! simd_dispatch {
    ($name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name<T: Element>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512<T: Element>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2<T: Element>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512vl")
                    && std::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has these features (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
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

// ---------------------------------------------------------------------------
// Forward
// ---------------------------------------------------------------------------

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
        ref_feat.shape(),
        src_feat.shape(),
        homographies,
        hypotheses.shape(),
        weight.shape(),
    )?;
    let mut out = vec![T::zero(); d.batch * d.depth * d.plane()];
    if d.channels > 0 && d.depth > 0 {
        let rows = rows_per_tile(d.height);
        let tiles = d.height.div_ceil(rows);
        let taps = taps_by_plane(weight.data(), d.channels);
        let out_ptr = SharedMut(out.as_mut_ptr());
        let src_last = channels_last(src_feat.data(), &d);
        let ref_last = channels_last(ref_feat.data(), &d);
        let inputs = (&ref_last[..], &src_last[..], hypotheses.data());
        (0..d.batch * tiles).into_par_iter().for_each(|task| {
            let (b, tile) = (task / tiles, task % tiles);
            let y0 = tile * rows;
            let y1 = (y0 + rows).min(d.height);
            let proj = Projector::new(&homographies[b], d.height, d.width);
            forward_tile(&d, &proj, inputs, &taps, b, (y0, y1), rows, out_ptr);
        });
    }
    Tensor::from_vec(&[d.batch, 1, d.depth, d.height, d.width], out)
}

simd_dispatch!(forward_tile => forward_tile_body(
    d: &Dims,
    proj: &Projector<T>,
    inputs: (&[T], &[T], &[T]),
    taps: &[[T; 3]],
    b: usize,
    y_range: (usize, usize),
    rows: usize,
    out: SharedMut<T>,
));

/// One task of the forward: output rows `y0..y1` of every plane of image `b`
/// (both features channels-last, `[B, H·W, C]`).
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
    out: SharedMut<T>,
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
            for ((v_x, corner), f_x) in samples
                .chunks_exact_mut(d.channels)
                .zip(&corners)
                .zip(ref_row.chunks_exact(d.channels))
            {
                gather_channels(src_b, corner, v_x);
                for (v, &f) in v_x.iter_mut().zip(f_x) {
                    *v = f * *v;
                }
            }
            let r = y + 1 - y0;
            for c in 0..d.channels {
                let dst = &mut products[(c * p_rows + r) * stride + 1..][..w];
                for (v, v_x) in dst.iter_mut().zip(samples.chunks_exact(d.channels)) {
                    *v = v_x[c];
                }
            }
        }
        // 2. Its contribution to output planes j + 1 − dk, dk = 0, 1, 2.
        for y in y0..y1 {
            let r = y - y0;
            // SAFETY: row y of plane k of image b lies in `out` and belongs
            // to this task's rows y0..y1 only; the three planes differ.
            let row_of = |dk: usize| {
                let k = (j + 1).checked_sub(dk).filter(|&k| k < d.depth)?;
                Some(unsafe { out.slice(out_b + k * plane + y * w, w) })
            };
            let mut dst = [row_of(0), row_of(1), row_of(2)];
            let mut x0 = 0;
            while x0 < w {
                forward_block(&products, p_rows * stride, stride, taps, r, x0, &mut dst);
                x0 += BLOCK;
            }
        }
    }
}

/// `out[dk][x0 + i] += Σ_{c, dy, dx} w[c, dk, dy, dx] · P[c, r + dy, x0 + i + dx]`
/// for `BLOCK` consecutive outputs (clipped to the row) of the three output
/// rows that exist (scratch coordinates: output row `y` reads scratch rows
/// `r..r + 3` and columns `x0 + i .. x0 + i + 3`). The accumulators are
/// locals so they stay in registers.
#[inline(always)]
fn forward_block<T: Element>(
    products: &[T],
    channel_len: usize,
    stride: usize,
    taps: &[[T; 3]],
    r: usize,
    x0: usize,
    out: &mut [Option<&mut [T]>; 3],
) {
    let mut acc0 = [T::zero(); BLOCK];
    let mut acc1 = [T::zero(); BLOCK];
    let mut acc2 = [T::zero(); BLOCK];
    for (c, taps_c) in taps.chunks_exact(9).enumerate() {
        for dy in 0..3 {
            let row = &products[c * channel_len + (r + dy) * stride + x0..][..BLOCK + 2];
            for dx in 0..3 {
                let seg: &[T; BLOCK] = row[dx..dx + BLOCK].try_into().expect("BLOCK long");
                let [w0, w1, w2] = taps_c[dy * 3 + dx];
                for i in 0..BLOCK {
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

// ---------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------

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
    let d = check_inputs(
        op,
        ref_feat.shape(),
        src_feat.shape(),
        homographies,
        hypotheses.shape(),
        weight.shape(),
    )?;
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
        let d_ref_ptr = SharedMut(d_ref.as_mut_ptr());
        let src_last = channels_last(src_feat.data(), &d);
        let inputs = (
            ref_feat.data(),
            &src_last[..],
            hypotheses.data(),
            d_out.data(),
        );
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

simd_dispatch!(backward_tile => backward_tile_body(
    d: &Dims,
    proj: &Projector<T>,
    inputs: (&[T], &[T], &[T], &[T]),
    weight: &[T],
    b: usize,
    y_range: (usize, usize),
    rows: usize,
    d_ref: SharedMut<T>,
    d_src_acc: &mut [T],
    d_w_acc: &mut [f64],
));

/// One task of the backward: the gradient contributions of the product
/// volume's rows `y0..y1` (every plane) of image `b`. `src_last` and
/// `d_src_acc` are channels-last (`[H·W, C]` per image).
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
    d_ref: SharedMut<T>,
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
    // S and ref·dV of one row, channels last [W, C].
    let mut samples = vec![T::zero(); w * channels];
    let mut d_samples = vec![T::zero(); w * channels];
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
                    adjoint_rows4(&ring, r * stride, &taps, weight, c, d_v_block);
                    c += CHANNEL_BLOCK;
                } else {
                    let d_v_row = &mut d_v[c * row_len..][..row_len];
                    adjoint_rows1(&ring, r * stride, &taps, weight, c, d_v_row);
                    c += 1;
                }
            }
            // 2. Resample S, form V, and send dV to d_ref and d_src.
            let depth_row = &hyp_j[y * w..][..w];
            proj.row_corners(&rays, y, depth_row, (&mut ix, &mut iy), &mut corners);
            for (s_x, corner) in samples.chunks_exact_mut(channels).zip(&corners) {
                gather_channels(src_b, corner, s_x);
            }
            for c in 0..channels {
                let ref_row = &ref_b[c * plane + y * w..][..w];
                // SAFETY: row y of channel c of image b is written by the one
                // task that owns rows y0..y1 of image b.
                let d_ref_row = unsafe { d_ref.slice((b * channels + c) * plane + y * w, w) };
                let d_v_row = &d_v[c * row_len..][..w];
                let v_row = &mut v[c * row_len..][..w];
                for x in 0..w {
                    let s = samples[x * channels + c];
                    v_row[x] = ref_row[x] * s;
                    d_ref_row[x] += d_v_row[x] * s;
                    d_samples[x * channels + c] = d_v_row[x] * ref_row[x];
                }
            }
            for (g_x, corner) in d_samples.chunks_exact(channels).zip(&corners) {
                scatter_channels(d_src_acc, corner, g_x);
            }
            // 3. d_w += V row · shifted G rows.
            let mut c = 0;
            while c < channels {
                if c + CHANNEL_BLOCK <= channels {
                    let v_block = &v[c * row_len..][..CHANNEL_BLOCK * row_len];
                    let d_w_block = &mut d_w_lanes[c * 27..][..CHANNEL_BLOCK * 27];
                    weight_rows4(&ring, r * stride, &taps, v_block, d_w_block);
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

/// The shifted, zero-padded `d_out` row segment of one tap at block `x0`.
#[inline(always)]
fn tap_segment<T: Element>(
    ring: &[T],
    row_offset: usize,
    tap_offset: usize,
    x0: usize,
) -> &[T; BLOCK] {
    ring[row_offset + tap_offset + x0..][..BLOCK]
        .try_into()
        .expect("BLOCK long")
}

/// `d_v[n][x] = Σ_taps w[c0 + n, tap] · G_tap[x]` for 4 channels of one row
/// (`d_v` is 4 rows of whole blocks). Four named accumulators, so they stay
/// in registers.
#[inline(always)]
fn adjoint_rows4<T: Element>(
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
        let mut acc0 = [T::zero(); BLOCK];
        let mut acc1 = [T::zero(); BLOCK];
        let mut acc2 = [T::zero(); BLOCK];
        let mut acc3 = [T::zero(); BLOCK];
        for &(tap, offset) in taps {
            let seg = tap_segment(ring, row_offset, offset, x0);
            let (w0, w1, w2, w3) = (w_c(0, tap), w_c(1, tap), w_c(2, tap), w_c(3, tap));
            for i in 0..BLOCK {
                acc0[i] = seg[i].mul_add(w0, acc0[i]);
                acc1[i] = seg[i].mul_add(w1, acc1[i]);
                acc2[i] = seg[i].mul_add(w2, acc2[i]);
                acc3[i] = seg[i].mul_add(w3, acc3[i]);
            }
        }
        for (n, acc) in [&acc0, &acc1, &acc2, &acc3].into_iter().enumerate() {
            d_v[n * row_len + x0..][..BLOCK].copy_from_slice(acc);
        }
        x0 += BLOCK;
    }
}

/// [`adjoint_rows4`] for one channel.
#[inline(always)]
fn adjoint_rows1<T: Element>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    weight: &[T],
    c: usize,
    d_v: &mut [T],
) {
    let mut x0 = 0;
    while x0 < d_v.len() {
        let mut acc = [T::zero(); BLOCK];
        for &(tap, offset) in taps {
            let seg = tap_segment(ring, row_offset, offset, x0);
            let wt = weight[c * 27 + tap];
            for i in 0..BLOCK {
                acc[i] = seg[i].mul_add(wt, acc[i]);
            }
        }
        d_v[x0..][..BLOCK].copy_from_slice(&acc);
        x0 += BLOCK;
    }
}

/// `d_w[n · 27 + tap][i] += Σ_{x ≡ i} v[n][x] · G_tap[x]` for 4 channels of
/// one row, kept as `BLOCK` lane partial sums (`v` is 4 rows of whole blocks,
/// zero past `W`); [`flush_weight_lanes`] reduces them.
#[inline(always)]
fn weight_rows4<T: Element>(
    ring: &[T],
    row_offset: usize,
    taps: &[(usize, usize)],
    v: &[T],
    d_w: &mut [[T; BLOCK]],
) {
    let row_len = v.len() / 4;
    let v_seg = |n: usize, x0: usize| -> &[T; BLOCK] {
        v[n * row_len + x0..][..BLOCK]
            .try_into()
            .expect("BLOCK long")
    };
    for &(tap, offset) in taps {
        let [mut acc0, mut acc1, mut acc2, mut acc3] = [
            d_w[tap],
            d_w[27 + tap],
            d_w[2 * 27 + tap],
            d_w[3 * 27 + tap],
        ];
        let mut x0 = 0;
        while x0 < row_len {
            let seg = tap_segment(ring, row_offset, offset, x0);
            let (v0, v1, v2, v3) = (v_seg(0, x0), v_seg(1, x0), v_seg(2, x0), v_seg(3, x0));
            for i in 0..BLOCK {
                acc0[i] = v0[i].mul_add(seg[i], acc0[i]);
                acc1[i] = v1[i].mul_add(seg[i], acc1[i]);
                acc2[i] = v2[i].mul_add(seg[i], acc2[i]);
                acc3[i] = v3[i].mul_add(seg[i], acc3[i]);
            }
            x0 += BLOCK;
        }
        for (n, acc) in [acc0, acc1, acc2, acc3].into_iter().enumerate() {
            d_w[n * 27 + tap] = acc;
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
            let seg = tap_segment(ring, row_offset, offset, x0);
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

// ---------------------------------------------------------------------------
// Naive twin (the oracle): the composition of the existing kernels
// ---------------------------------------------------------------------------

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
        ref_feat.shape(),
        src_feat.shape(),
        homographies,
        hypotheses.shape(),
        weight.shape(),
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
    let d = check_inputs(
        op,
        ref_feat.shape(),
        src_feat.shape(),
        homographies,
        hypotheses.shape(),
        weight.shape(),
    )?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nn_test_util::{assert_close, check_gradient, random};

    /// Batch element 0: a mild general warp (some points leave the image).
    /// Batch element 1: `q = ((0.3·y − x)·d, −y·d, d − 2)`: points with depth
    /// below 2 lie behind the source camera (many of them land inside the
    /// image), and pixel (0, 0) at depth 2 is the exact `q = 0` case the
    /// `1e-5` guard turns into grid point (−1, −1).
    fn homographies() -> Vec<Homography> {
        vec![
            Homography {
                rot: [[0.98, 0.05, 0.8], [-0.04, 1.02, -0.6], [0.002, -0.003, 1.0]],
                trans: [0.7, -0.4, 0.05],
            },
            Homography {
                rot: [[-1.0, 0.3, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
                trans: [0.0, 0.0, -2.0],
            },
        ]
    }

    /// Depths in `[1, 3)`, with the exact-zero point at `[1, 2, 0, 0]`.
    fn hypotheses(b: usize, d: usize, h: usize, w: usize, seed: u64) -> Tensor<f64> {
        let mut hyp = random(&[b, d, h, w], seed, 1.0, 3.0);
        if b > 1 && d > 2 {
            hyp.data_mut()[(d + 2) * h * w] = 2.0;
        }
        hyp
    }

    struct Case {
        ref_feat: Tensor<f64>,
        src_feat: Tensor<f64>,
        hyp: Tensor<f64>,
        weight: Tensor<f64>,
        homs: Vec<Homography>,
    }

    fn case(c: usize, d: usize, h: usize, w: usize, seed: u64) -> Case {
        let homs = homographies();
        let b = homs.len();
        Case {
            ref_feat: random(&[b, c, h, w], seed, -1.0, 1.0),
            src_feat: random(&[b, c, h, w], seed + 1, -1.0, 1.0),
            hyp: hypotheses(b, d, h, w, seed + 2),
            weight: random(&[1, c, 3, 3, 3], seed + 3, -1.0, 1.0),
            homs,
        }
    }

    #[test]
    fn exact_zero_depth_is_guarded_and_points_behind_are_sampled() {
        let k = case(3, 5, 7, 9, 1);
        let grid = homography_grid(&k.homs, &k.hyp).unwrap();
        // [1, 2·7 + 0, 0, :]: q = (0, 0, 0) → (0, 0, 1e-5) → u = v = 0 → (−1, −1).
        let at = |b: usize, row: usize, x: usize| {
            let i = ((b * 5 * 7 + row) * 9 + x) * 2;
            (grid.data()[i], grid.data()[i + 1])
        };
        assert_eq!(at(1, 2 * 7, 0), (-1.0, -1.0));
        // Somewhere in batch 1 a point behind the camera (d < 2) still lands
        // inside the image and is sampled.
        let behind = (0..5 * 7 * 9).any(|p| {
            let depth = k.hyp.data()[5 * 7 * 9 + p];
            let (gx, gy) = at(1, p / 9, p % 9);
            depth < 2.0 && gx.abs() < 1.0 && gy.abs() < 1.0
        });
        assert!(
            behind,
            "the test warp should map some points from behind the camera inside"
        );
    }

    #[test]
    fn identity_warp_with_a_centre_tap_is_the_channel_dot_product() {
        let (c, d, h, w) = (2, 3, 4, 5);
        let ref_feat = random(&[1, c, h, w], 3, -1.0, 1.0);
        let src_feat = random(&[1, c, h, w], 4, -1.0, 1.0);
        let hyp = Tensor::full(&[1, d, h, w], 2.5);
        let mut weight = Tensor::zeros(&[1, c, 3, 3, 3]);
        for ch in 0..c {
            weight.data_mut()[ch * 27 + 13] = 1.0; // dk = dy = dx = 1
        }
        let out = cost_volume(
            &ref_feat,
            &src_feat,
            &[Homography::identity()],
            &hyp,
            &weight,
        )
        .unwrap();
        assert_eq!(out.shape(), &[1, 1, d, h, w]);
        for k in 0..d {
            for p in 0..h * w {
                let want: f64 = (0..c)
                    .map(|ch| ref_feat.data()[ch * h * w + p] * src_feat.data()[ch * h * w + p])
                    .sum();
                let got = out.data()[k * h * w + p];
                assert!((got - want).abs() < 1e-12, "[{k}, {p}]: {got} vs {want}");
            }
        }
    }

    fn compare_with_naive(c: usize, d: usize, h: usize, w: usize, seed: u64) {
        let k = case(c, d, h, w, seed);
        let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
        let want = naive_cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
        assert!(want.data().iter().any(|&v| v != 0.0));
        assert_close("forward f64", &out, &want, 1e-12);
        let d_out = random(out.shape(), seed + 9, -1.0, 1.0);
        let got =
            cost_volume_backward(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight, &d_out)
                .unwrap();
        let want = naive_cost_volume_backward(
            &k.ref_feat,
            &k.src_feat,
            &k.homs,
            &k.hyp,
            &k.weight,
            &d_out,
        )
        .unwrap();
        assert_close("d_ref f64", &got.0, &want.0, 1e-12);
        assert_close("d_src f64", &got.1, &want.1, 1e-12);
        assert_close("d_weight f64", &got.2, &want.2, 1e-12);

        // f32: the same sample points as the f32 composition; only the
        // convolution sums in another order.
        let f = |t: &Tensor<f64>| t.cast::<f32>();
        let (r, s, hy, wt, g) = (
            f(&k.ref_feat),
            f(&k.src_feat),
            f(&k.hyp),
            f(&k.weight),
            f(&d_out),
        );
        let out = cost_volume(&r, &s, &k.homs, &hy, &wt).unwrap();
        let want = naive_cost_volume(&r, &s, &k.homs, &hy, &wt).unwrap();
        assert_close("forward f32", &out, &want, 1e-5);
        let got = cost_volume_backward(&r, &s, &k.homs, &hy, &wt, &g).unwrap();
        let want = naive_cost_volume_backward(&r, &s, &k.homs, &hy, &wt, &g).unwrap();
        assert_close("d_ref f32", &got.0, &want.0, 1e-5);
        assert_close("d_src f32", &got.1, &want.1, 1e-5);
        assert_close("d_weight f32", &got.2, &want.2, 1e-4);
    }

    #[test]
    fn matches_naive_on_odd_sizes() {
        compare_with_naive(3, 5, 7, 9, 10);
    }

    #[test]
    fn matches_naive_across_tiles_blocks_and_channel_groups() {
        // 37 rows → 8 row tiles in 4 backward groups; 70 columns → two full
        // blocks and a tail; 6 channels → a channel block of 4 and 2 singles.
        compare_with_naive(6, 3, 37, 70, 20);
        // D = 1 and 2 (every plane touches the depth padding), H = W = 2.
        compare_with_naive(2, 1, 2, 2, 30);
        compare_with_naive(5, 2, 3, 33, 40);
    }

    #[test]
    fn f32_samples_are_grid_sample_bit_for_bit() {
        // One channel and only the centre tap = 1: out = 1·V + 0 exactly, so
        // the fused kernel must reproduce ref · grid_sample(src, grid) exactly
        // (up to the sign of zero: 0 + (−0) = +0).
        let k = case(1, 5, 7, 9, 80);
        let f = |t: &Tensor<f64>| t.cast::<f32>();
        let (r, s, hy) = (f(&k.ref_feat), f(&k.src_feat), f(&k.hyp));
        let mut weight = Tensor::<f32>::zeros(&[1, 1, 3, 3, 3]);
        weight.data_mut()[13] = 1.0;
        let out = cost_volume(&r, &s, &k.homs, &hy, &weight).unwrap();
        let grid = homography_grid(&k.homs, &hy).unwrap();
        let warped = grid_sample(&s, &grid, true).unwrap();
        let ref_vol = r.clone().reshape(&[2, 1, 1, 7, 9]).unwrap();
        let want = mul(&ref_vol, &warped.reshape(&[2, 1, 5, 7, 9]).unwrap()).unwrap();
        assert_eq!(out.shape(), want.shape());
        for (i, (a, b)) in out.data().iter().zip(want.data()).enumerate() {
            assert!(a == b, "element {i}: {a} vs {b}");
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let k = case(3, 5, 7, 9, 50);
        let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
        let r = random(out.shape(), 51, -1.0, 1.0);
        let (d_ref, d_src, d_w) =
            cost_volume_backward(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight, &r).unwrap();
        check_gradient("cost_volume d_ref", &k.ref_feat, &d_ref, &r, |x| {
            cost_volume(x, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap()
        });
        check_gradient("cost_volume d_src", &k.src_feat, &d_src, &r, |x| {
            cost_volume(&k.ref_feat, x, &k.homs, &k.hyp, &k.weight).unwrap()
        });
        check_gradient("cost_volume d_weight", &k.weight, &d_w, &r, |x| {
            cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, x).unwrap()
        });
    }

    #[test]
    fn non_finite_depths_sample_zero() {
        let k = case(2, 3, 4, 5, 60);
        let mut hyp = k.hyp.clone();
        for v in hyp.data_mut().iter_mut().step_by(3) {
            *v = f64::NAN;
        }
        hyp.data_mut()[1] = f64::INFINITY;
        let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &hyp, &k.weight).unwrap();
        assert!(out.all_finite());
        let want = naive_cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &hyp, &k.weight).unwrap();
        assert_close("forward", &out, &want, 1e-12);
    }

    #[test]
    fn bad_shapes_are_errors() {
        let k = case(3, 2, 4, 5, 70);
        let homs = &k.homs;
        let ok = |r: &Tensor<f64>,
                  s: &Tensor<f64>,
                  h: &[Homography],
                  y: &Tensor<f64>,
                  w: &Tensor<f64>| { cost_volume(r, s, h, y, w).is_ok() };
        assert!(ok(&k.ref_feat, &k.src_feat, homs, &k.hyp, &k.weight));
        assert!(!ok(&k.ref_feat, &k.src_feat, &homs[..1], &k.hyp, &k.weight));
        assert!(!ok(
            &k.ref_feat,
            &Tensor::zeros(&[2, 3, 4, 6]),
            homs,
            &k.hyp,
            &k.weight
        ));
        assert!(!ok(
            &Tensor::zeros(&[2, 3, 4]),
            &k.src_feat,
            homs,
            &k.hyp,
            &k.weight
        ));
        assert!(!ok(
            &k.ref_feat,
            &k.src_feat,
            homs,
            &Tensor::zeros(&[2, 2, 4, 6]),
            &k.weight
        ));
        assert!(!ok(
            &k.ref_feat,
            &k.src_feat,
            homs,
            &k.hyp,
            &Tensor::zeros(&[1, 2, 3, 3, 3])
        ));
        assert!(!ok(
            &k.ref_feat,
            &k.src_feat,
            homs,
            &k.hyp,
            &Tensor::zeros(&[2, 3, 3, 3, 3])
        ));
        let thin = Tensor::zeros(&[2, 3, 1, 5]);
        assert!(!ok(
            &thin,
            &thin,
            homs,
            &Tensor::zeros(&[2, 2, 1, 5]),
            &k.weight
        ));
        let d_out = Tensor::zeros(&[2, 1, 2, 4, 4]);
        assert!(
            cost_volume_backward(&k.ref_feat, &k.src_feat, homs, &k.hyp, &k.weight, &d_out)
                .is_err()
        );
    }
}
