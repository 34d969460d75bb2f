//! The warp's coordinates in the element type (one formula,
//! [`Projector::grid_point`], used by [`homography_grid`] and by the kernels'
//! per-row corners), and the gathers / scatters of channel vectors.

use super::{check_hypotheses, Dims, Homography};
use crate::element::Element;
use crate::error::Result;
use crate::ops::bilinear::{pixel_corners, Axis, Corners, ALL_CORNERS};
use crate::ops::transpose::transpose;
use crate::Tensor;
use rayon::prelude::*;

/// The warp of one batch element in the element type, with the constants of
/// the grid normalisation and of `grid_sample`'s un-normalisation.
#[derive(Clone, Copy)]
pub(super) struct Projector<T> {
    /// `R'` rounded to `T`, widened back to `f64` for the exact ray.
    rot: [[f64; 3]; 3],
    trans: [T; 3],
    /// `(W − 1)/2`, `(H − 1)/2` as the reference's Python floats, rounded to `T`.
    half_w: T,
    half_h: T,
    /// `grid_sample`'s un-normalisation (align_corners) of each axis.
    ax: Axis<T>,
    ay: Axis<T>,
    width: usize,
}

impl<T: Element> Projector<T> {
    pub(super) fn new(hom: &Homography, height: usize, width: usize) -> Self {
        Projector {
            rot: hom.rot.map(|row| row.map(|v| T::of(v).as_f64())),
            trans: hom.trans.map(T::of),
            half_w: T::of((width as f64 - 1.0) / 2.0),
            half_h: T::of((height as f64 - 1.0) / 2.0),
            ax: Axis::new(width, true),
            ay: Axis::new(height, true),
            width,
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
    pub(super) fn rays(&self, rows: std::ops::Range<usize>) -> Rays<T> {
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
    pub(super) fn row_corners(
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
        for x in 0..w {
            let (gx, gy) = self.grid_point([rx[x], ry[x], rz[x]], depth_row[x]);
            ix[x] = self.ax.pixel(gx);
            iy[x] = self.ay.pixel(gy);
        }
        for ((corner, &px), &py) in out.iter_mut().zip(ix.iter()).zip(iy.iter()) {
            *corner = pixel_corners(px, py, &self.ax, &self.ay);
        }
    }
}

/// `R'·[x, y, 1]ᵀ` for a block of image rows from `first_row`, one array per
/// component (row-major over `(y, x)`).
pub(super) struct Rays<T> {
    x: Vec<T>,
    y: Vec<T>,
    z: Vec<T>,
    first_row: usize,
}

/// Lanes of the channel-vector loops below (one AVX register of `f32`).
const CHANNEL_LANES: usize = 8;

/// `out[c] = Σ_k weight_k · src[offset_k · C + c]` over the corners inside,
/// for all `C = out.len()` channels of a channels-last image: per channel the
/// same operations in the same order as `grid_sample`'s gather, so the same
/// bits.
#[inline(always)]
pub(super) fn gather_channels<T: Element>(src: &[T], corner: &Corners<T>, out: &mut [T]) {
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
pub(super) fn scatter_channels<T: Element>(acc: &mut [T], corner: &Corners<T>, values: &[T]) {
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
pub(super) fn channels_last<T: Element>(x: &[T], d: &Dims) -> Vec<T> {
    let (c, plane) = (d.channels, d.plane());
    let mut out = vec![T::zero(); x.len()];
    if c == 0 {
        return out;
    }
    out.par_chunks_mut(d.width * c)
        .enumerate()
        .for_each(|(row, dst)| {
            let (b, y) = (row / d.height, row % d.height);
            let src = &x[b * c * plane + y * d.width..];
            transpose(src, plane, c, d.width, dst, c);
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
