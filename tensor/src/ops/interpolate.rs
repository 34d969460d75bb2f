//! Spatial resizing of `[B, C, H, W]` maps: nearest ×2 upsampling and
//! bilinear resize to a given size, forward and backward.
//!
//! # Math
//!
//! Nearest ×2 (the FPN's `up2`, SPEC §3.2): `out[2y + a, 2x + b] = in[y, x]`,
//! `a, b ∈ {0, 1}`; its backward sums each 2×2 block of `d_out`.
//! PyTorch: `F.interpolate(x, scale_factor=2, mode="nearest")`.
//!
//! Bilinear, separable, per axis with input length `n`, output length `m`,
//! output index `o`:
//!
//! ```text
//! align_corners = true : src = o·(n − 1)/(m − 1)                 (src = 0 if m = 1)
//! align_corners = false: src = max(0, (o + 0.5)·n/m − 0.5)        (SPEC §5.6)
//! i0 = ⌊src⌋,  i1 = min(i0 + 1, n − 1),  λ = src − i0
//! out = (1 − λ_y)·((1 − λ_x)·v[i0y, i0x] + λ_x·v[i0y, i1x])
//!     +      λ_y ·((1 − λ_x)·v[i1y, i0x] + λ_x·v[i1y, i1x])
//! ```
//!
//! The backward scatters `d_out` with the same four weights.
//! PyTorch: `F.interpolate(x, size=(m_h, m_w), mode="bilinear",
//! align_corners=...)` (a given size, so the scale is `n/m`; for an exact ×2
//! this equals `scale_factor=2`).
//!
//! Every kernel is parallel over `(b, c)` planes, so backward scatters never race.

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::Tensor;
use rayon::prelude::*;

fn check_rank4(op: &'static str, shape: &[usize]) -> Result<[usize; 4]> {
    if shape.len() != 4 {
        return Err(TensorError::BadRank {
            op,
            shape: shape.to_vec(),
            expected: "rank 4 [B, C, H, W]".into(),
        });
    }
    Ok([shape[0], shape[1], shape[2], shape[3]])
}

/// Nearest-neighbour ×2 upsampling: `[B, C, H, W] → [B, C, 2H, 2W]`,
/// `out[2y + a, 2x + b] = in[y, x]`. Errors unless `x` has rank 4.
pub fn upsample_nearest2x<T: Element>(x: &Tensor<T>) -> Result<Tensor<T>> {
    let [b, c, h, w] = check_rank4("upsample_nearest2x", x.shape())?;
    let mut out = crate::pool::take(x.numel() * 4); // every element written below
    if x.numel() > 0 {
        out.par_chunks_mut(4 * h * w)
            .zip(x.data().par_chunks(h * w))
            .for_each(|(dst, src)| {
                for (y, row) in src.chunks_exact(w).enumerate() {
                    let (top, bottom) = dst[2 * y * 2 * w..][..4 * w].split_at_mut(2 * w);
                    for (pair, &v) in top.chunks_exact_mut(2).zip(row) {
                        pair[0] = v;
                        pair[1] = v;
                    }
                    bottom.copy_from_slice(top);
                }
            });
    }
    Tensor::from_vec(&[b, c, 2 * h, 2 * w], out)
}

/// Backward of [`upsample_nearest2x`]: `d_in[y, x] = Σ_{a,b} d_out[2y + a, 2x + b]`.
/// Errors unless `d_out` has rank 4 with even H and W.
pub fn upsample_nearest2x_backward<T: Element>(d_out: &Tensor<T>) -> Result<Tensor<T>> {
    let op = "upsample_nearest2x_backward";
    let [b, c, h2, w2] = check_rank4(op, d_out.shape())?;
    if h2 % 2 != 0 || w2 % 2 != 0 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("d_out {:?} must have even H and W", d_out.shape()),
        });
    }
    let (h, w) = (h2 / 2, w2 / 2);
    let mut d_in = vec![T::zero(); d_out.numel() / 4];
    if !d_in.is_empty() {
        d_in.par_chunks_mut(h * w)
            .zip(d_out.data().par_chunks(h2 * w2))
            .for_each(|(dst, src)| {
                for (y, row) in dst.chunks_exact_mut(w).enumerate() {
                    let top = &src[2 * y * w2..][..w2];
                    let bottom = &src[(2 * y + 1) * w2..][..w2];
                    for (x, v) in row.iter_mut().enumerate() {
                        *v = top[2 * x] + top[2 * x + 1] + bottom[2 * x] + bottom[2 * x + 1];
                    }
                }
            });
    }
    Tensor::from_vec(&[b, c, h, w], d_in)
}

/// One output position of one axis: the two source indices and their weights.
#[derive(Clone, Copy, Debug)]
struct Tap<T> {
    i0: usize,
    i1: usize,
    l0: T,
    l1: T,
}

/// The taps of an axis resized from `n` to `m` (see the module docs).
fn taps<T: Element>(n: usize, m: usize, align_corners: bool) -> Vec<Tap<T>> {
    let scale = if align_corners {
        if m > 1 {
            T::of((n - 1) as f64) / T::of((m - 1) as f64)
        } else {
            T::zero()
        }
    } else {
        T::of(n as f64) / T::of(m as f64)
    };
    (0..m)
        .map(|o| {
            let src = if align_corners {
                scale * T::of(o as f64)
            } else {
                (scale * (T::of(o as f64) + T::of(0.5)) - T::of(0.5)).max(T::zero())
            };
            let i0 = (src.floor().as_f64() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            let l1 = (src - T::of(i0 as f64)).min(T::one()).max(T::zero());
            Tap {
                i0,
                i1,
                l0: T::one() - l1,
                l1,
            }
        })
        .collect()
}

fn check_resize(
    op: &'static str,
    shape: &[usize],
    out_h: usize,
    out_w: usize,
) -> Result<[usize; 4]> {
    let dims = check_rank4(op, shape)?;
    if out_h == 0 || out_w == 0 || dims[2] == 0 || dims[3] == 0 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "input {shape:?} and output size ({out_h}, {out_w}) must be non-empty"
            ),
        });
    }
    Ok(dims)
}

/// Bilinear resize of `x [B, C, H, W]` to `[B, C, out_h, out_w]` (see the
/// module docs for both `align_corners` conventions). PyTorch:
/// `F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=align_corners)`.
/// Errors unless `x` has rank 4, or if any size is 0.
pub fn resize_bilinear<T: Element>(
    x: &Tensor<T>,
    out_h: usize,
    out_w: usize,
    align_corners: bool,
) -> Result<Tensor<T>> {
    let [b, c, h, w] = check_resize("resize_bilinear", x.shape(), out_h, out_w)?;
    let (ty, tx) = (
        taps::<T>(h, out_h, align_corners),
        taps::<T>(w, out_w, align_corners),
    );
    let mut out = crate::pool::zeroed(b * c * out_h * out_w);
    if !out.is_empty() {
        out.par_chunks_mut(out_h * out_w)
            .zip(x.data().par_chunks(h * w))
            .for_each(|(dst, src)| {
                for (row, y) in dst.chunks_exact_mut(out_w).zip(&ty) {
                    let (r0, r1) = (&src[y.i0 * w..][..w], &src[y.i1 * w..][..w]);
                    for (v, t) in row.iter_mut().zip(&tx) {
                        let top = t.l0 * r0[t.i0] + t.l1 * r0[t.i1];
                        let bottom = t.l0 * r1[t.i0] + t.l1 * r1[t.i1];
                        *v = y.l0 * top + y.l1 * bottom;
                    }
                }
            });
    }
    Tensor::from_vec(&[b, c, out_h, out_w], out)
}

/// Backward of [`resize_bilinear`]: scatters `d_out [B, C, out_h, out_w]` into
/// `d_in` of shape `x_shape` with the forward's weights.
pub fn resize_bilinear_backward<T: Element>(
    x_shape: &[usize],
    align_corners: bool,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let op = "resize_bilinear_backward";
    let out_dims = check_rank4(op, d_out.shape())?;
    let [b, c, h, w] = check_resize(op, x_shape, out_dims[2], out_dims[3])?;
    if out_dims[..2] != [b, c] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.shape().to_vec(),
            rhs: x_shape.to_vec(),
            expected: "the same [B, C] in d_out and x".into(),
        });
    }
    let (out_h, out_w) = (out_dims[2], out_dims[3]);
    let (ty, tx) = (
        taps::<T>(h, out_h, align_corners),
        taps::<T>(w, out_w, align_corners),
    );
    let mut d_in = vec![T::zero(); b * c * h * w];
    if !d_in.is_empty() {
        d_in.par_chunks_mut(h * w)
            .zip(d_out.data().par_chunks(out_h * out_w))
            .for_each(|(dst, src)| {
                for (row, y) in src.chunks_exact(out_w).zip(&ty) {
                    for (&g, t) in row.iter().zip(&tx) {
                        let (top, bottom) = (y.l0 * g, y.l1 * g);
                        dst[y.i0 * w + t.i0] += t.l0 * top;
                        dst[y.i0 * w + t.i1] += t.l1 * top;
                        dst[y.i1 * w + t.i0] += t.l0 * bottom;
                        dst[y.i1 * w + t.i1] += t.l1 * bottom;
                    }
                }
            });
    }
    Tensor::from_vec(x_shape, d_in)
}

/// Direct twin of [`resize_bilinear`] (the test oracle): every output pixel
/// from the source-coordinate formula in f64.
pub fn naive_resize_bilinear<T: Element>(
    x: &Tensor<T>,
    out_h: usize,
    out_w: usize,
    align_corners: bool,
) -> Result<Tensor<T>> {
    let [b, c, h, w] = check_resize("naive_resize_bilinear", x.shape(), out_h, out_w)?;
    let source = |o: usize, n: usize, m: usize| -> (usize, usize, f64) {
        let src = if align_corners {
            if m > 1 {
                o as f64 * (n - 1) as f64 / (m - 1) as f64
            } else {
                0.0
            }
        } else {
            ((o as f64 + 0.5) * n as f64 / m as f64 - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(n - 1);
        (i0, (i0 + 1).min(n - 1), src - i0 as f64)
    };
    let mut out = Tensor::zeros(&[b, c, out_h, out_w]);
    for bc in 0..b * c {
        for oy in 0..out_h {
            let (y0, y1, ly) = source(oy, h, out_h);
            for ox in 0..out_w {
                let (x0, x1, lx) = source(ox, w, out_w);
                let v = |y: usize, xx: usize| x.data()[(bc * h + y) * w + xx].as_f64();
                let value = (1.0 - ly) * ((1.0 - lx) * v(y0, x0) + lx * v(y0, x1))
                    + ly * ((1.0 - lx) * v(y1, x0) + lx * v(y1, x1));
                out.data_mut()[(bc * out_h + oy) * out_w + ox] = T::of(value);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nn_test_util::{assert_close, check_gradient, random};

    #[test]
    fn nearest_duplicates_each_pixel_into_a_block() {
        let x = Tensor::<f64>::from_vec(&[1, 1, 2, 2], vec![1., 2., 3., 4.]).unwrap();
        let y = upsample_nearest2x(&x).unwrap();
        assert_eq!(y.shape(), &[1, 1, 4, 4]);
        assert_eq!(
            y.data(),
            &[1., 1., 2., 2., 1., 1., 2., 2., 3., 3., 4., 4., 3., 3., 4., 4.]
        );
        let d = upsample_nearest2x_backward(&y).unwrap();
        assert_eq!(d.data(), &[4., 8., 12., 16.]);
    }

    #[test]
    fn nearest_backward_matches_finite_differences() {
        let x = random(&[2, 3, 3, 5], 1, -1.0, 1.0);
        let r = random(&[2, 3, 6, 10], 2, -1.0, 1.0);
        let d = upsample_nearest2x_backward(&r).unwrap();
        check_gradient("up2 d_x", &x, &d, &r, |x| upsample_nearest2x(x).unwrap());
    }

    #[test]
    fn bilinear_hand_computed() {
        // 1×2 → 1×4, align_corners=false: src = 0.5·(o + 0.5) − 0.5 = −0.25 → 0,
        // 0.25, 0.75, 1.25 → i0 = 1 (clamped i1 = 1).
        let x = Tensor::<f64>::from_vec(&[1, 1, 1, 2], vec![0., 4.]).unwrap();
        let y = resize_bilinear(&x, 1, 4, false).unwrap();
        assert_eq!(y.data(), &[0., 1., 3., 4.]);
        // align_corners=true: src = o/3 → 0, 4/3, 8/3, 4
        let y = resize_bilinear(&x, 1, 4, true).unwrap();
        assert_close(
            "align true",
            &y,
            &Tensor::from_vec(&[1, 1, 1, 4], vec![0., 4. / 3., 8. / 3., 4.]).unwrap(),
            1e-15,
        );
    }

    #[test]
    fn bilinear_matches_naive_and_finite_differences() {
        for align in [true, false] {
            for (h, w, oh, ow) in [(3, 5, 6, 10), (4, 7, 3, 2), (5, 3, 5, 3), (2, 2, 1, 1)] {
                let x = random(&[2, 3, h, w], 3, -1.0, 1.0);
                let y = resize_bilinear(&x, oh, ow, align).unwrap();
                let expected = naive_resize_bilinear(&x, oh, ow, align).unwrap();
                assert_close("resize_bilinear", &y, &expected, 1e-13);
                let r = random(y.shape(), 4, -1.0, 1.0);
                let d = resize_bilinear_backward(x.shape(), align, &r).unwrap();
                check_gradient("resize_bilinear d_x", &x, &d, &r, |x| {
                    resize_bilinear(x, oh, ow, align).unwrap()
                });
            }
        }
    }

    #[test]
    fn bad_arguments_are_errors() {
        let x = Tensor::<f32>::zeros(&[1, 2, 3, 4]);
        assert!(upsample_nearest2x(&Tensor::<f32>::zeros(&[2, 3, 4])).is_err());
        assert!(upsample_nearest2x_backward(&Tensor::<f32>::zeros(&[1, 2, 3, 4])).is_err());
        assert!(resize_bilinear(&x, 0, 4, false).is_err());
        assert!(resize_bilinear(&Tensor::<f32>::zeros(&[1, 2, 0, 4]), 2, 4, true).is_err());
        assert!(resize_bilinear(&Tensor::<f32>::zeros(&[2, 3, 4]), 2, 4, true).is_err());
        assert!(resize_bilinear_backward(
            &[1, 3, 3, 4],
            false,
            &Tensor::<f32>::zeros(&[1, 2, 6, 8])
        )
        .is_err());
    }
}
