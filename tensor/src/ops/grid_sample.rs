//! Bilinear `grid_sample` with zero padding, forward and backward (input and grid).
//!
//! # Math
//!
//! `input [B, C, H, W]`, `grid [B, H_out, W_out, 2]` holding `(x, y)` in
//! normalised coordinates (`-1` = left/top, `+1` = right/bottom), output
//! `[B, C, H_out, W_out]`. Per grid point, un-normalise
//!
//! ```text
//! align_corners = true :  ix = (x + 1) · (W − 1)/2          (−1, +1 ↦ centres of pixels 0, W−1)
//! align_corners = false:  ix = (x + 1) · W/2 − 1/2          (−1, +1 ↦ outer edges of the image)
//! ```
//!
//! (same for `iy` with `H`), then with `x0 = ⌊ix⌋`, `y0 = ⌊iy⌋`, `w = ix − x0`,
//! `e = 1 − w`, `n = iy − y0`, `s = 1 − n`:
//!
//! ```text
//! out[b, c, p] = s·e·F[y0, x0] + s·w·F[y0, x0+1] + n·e·F[y0+1, x0] + n·w·F[y0+1, x0+1]
//! ```
//!
//! where a corner outside the image contributes 0 (weights are not
//! renormalised). Non-finite or huge coordinates are outside: they sample 0
//! and get gradient 0 (SPEC §4.5). Gradients: `d_input` scatters `weight ·
//! d_out` to the four corners; `d_grid[p] = Σ_c d_out[c, p] · ∂out/∂(x, y)` with
//! `∂ix/∂x = (W − 1)/2` or `W/2`.
//!
//! PyTorch: `F.grid_sample(input, grid, mode="bilinear", padding_mode="zeros",
//! align_corners=...)`. The evaluation order (scale factor, weight products,
//! sum order) follows ATen's CPU kernel.
//!
//! # Kernels
//!
//! The forward is parallel over grid rows: the corner offsets and weights of
//! one row are computed once, then every channel gathers with them. The input
//! gradient is parallel over `(batch, channel group)`, so the scatter-add into
//! a channel plane never races; the grid gradient is parallel over grid rows.

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::ops::bilinear::{corners, Axis, Corners, ALL_CORNERS};
use crate::ops::parallel::SharedMut;
use crate::Tensor;
use rayon::prelude::*;

/// Geometry of one call, checked by [`check_shapes`].
#[derive(Clone, Copy)]
struct Dims {
    batch: usize,
    channels: usize,
    h_in: usize,
    w_in: usize,
    h_out: usize,
    w_out: usize,
}

impl Dims {
    fn in_plane(&self) -> usize {
        self.h_in * self.w_in
    }
    fn out_plane(&self) -> usize {
        self.h_out * self.w_out
    }
}

fn check_shapes(op: &'static str, input: &[usize], grid: &[usize]) -> Result<Dims> {
    if input.len() != 4 {
        return Err(TensorError::BadRank {
            op,
            shape: input.to_vec(),
            expected: "input of rank 4 [B, C, H_in, W_in]".into(),
        });
    }
    if grid.len() != 4 || grid[3] != 2 {
        return Err(TensorError::BadRank {
            op,
            shape: grid.to_vec(),
            expected: "grid of shape [B, H_out, W_out, 2]".into(),
        });
    }
    if grid[0] != input[0] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: input.to_vec(),
            rhs: grid.to_vec(),
            expected: "the same batch size input[0] == grid[0]".into(),
        });
    }
    if input[2] == 0 || input[3] == 0 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("input {input:?} has an empty spatial axis"),
        });
    }
    Ok(Dims {
        batch: input[0],
        channels: input[1],
        h_in: input[2],
        w_in: input[3],
        h_out: grid[1],
        w_out: grid[2],
    })
}

fn check_d_out(op: &'static str, d: &Dims, d_out: &[usize]) -> Result<()> {
    let expected = [d.batch, d.channels, d.h_out, d.w_out];
    if d_out != expected {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: expected.to_vec(),
            expected: "d_out of the output shape [B, C, H_out, W_out]".into(),
        });
    }
    Ok(())
}

/// Fills `row` with the corners of grid row `grid_row [W_out, 2]`.
fn row_corners<T: Element>(grid_row: &[T], ax: &Axis<T>, ay: &Axis<T>, row: &mut [Corners<T>]) {
    for (c, xy) in row.iter_mut().zip(grid_row.chunks_exact(2)) {
        *c = corners(xy[0], xy[1], ax, ay);
    }
}

/// `Σ_k weight_k · plane[offset_k]` over the corners inside the image.
#[inline]
fn gather<T: Element>(plane: &[T], c: &Corners<T>) -> T {
    if c.mask == ALL_CORNERS {
        plane[c.offset[0]] * c.weight[0]
            + plane[c.offset[1]] * c.weight[1]
            + plane[c.offset[2]] * c.weight[2]
            + plane[c.offset[3]] * c.weight[3]
    } else {
        let mut sum = T::zero();
        for k in 0..4 {
            if c.mask & (1 << k) != 0 {
                sum += plane[c.offset[k]] * c.weight[k];
            }
        }
        sum
    }
}

/// `plane[offset_k] += weight_k · value` over the corners inside the image.
#[inline]
fn scatter<T: Element>(plane: &mut [T], c: &Corners<T>, value: T) {
    if c.mask == ALL_CORNERS {
        for k in 0..4 {
            plane[c.offset[k]] += c.weight[k] * value;
        }
    } else {
        for k in 0..4 {
            if c.mask & (1 << k) != 0 {
                plane[c.offset[k]] += c.weight[k] * value;
            }
        }
    }
}

/// Bilinear grid sampling with zero padding (see the module docs).
///
/// `input [B, C, H_in, W_in]`, `grid [B, H_out, W_out, 2]` (x first) →
/// `[B, C, H_out, W_out]`. PyTorch: `F.grid_sample(input, grid,
/// mode="bilinear", padding_mode="zeros", align_corners=align_corners)`.
/// Errors on wrong ranks, a grid whose last axis is not 2, a batch mismatch
/// or an empty input plane.
pub fn grid_sample<T: Element>(
    input: &Tensor<T>,
    grid: &Tensor<T>,
    align_corners: bool,
) -> Result<Tensor<T>> {
    let d = check_shapes("grid_sample", input.shape(), grid.shape())?;
    let (ax, ay) = (
        Axis::new(d.w_in, align_corners),
        Axis::new(d.h_in, align_corners),
    );
    let mut out = crate::pool::zeroed(d.batch * d.channels * d.out_plane());
    // SAFETY: a task (one `(b, r)`) takes only row `r` of every channel of
    // image `b`, which no other task asks for.
    let out_ptr = unsafe { SharedMut::new(&mut out) };
    let (x, g) = (input.data(), grid.data());
    (0..d.batch * d.h_out).into_par_iter().for_each_init(
        || vec![Corners::default(); d.w_out],
        |row, index| {
            let (b, r) = (index / d.h_out, index % d.h_out);
            row_corners(&g[index * d.w_out * 2..][..d.w_out * 2], &ax, &ay, row);
            for c in 0..d.channels {
                let plane = &x[(b * d.channels + c) * d.in_plane()..][..d.in_plane()];
                // Row `r` of channel `c` of image `b`: this task's alone.
                let dst =
                    out_ptr.slice((b * d.channels + c) * d.out_plane() + r * d.w_out, d.w_out);
                for (v, corner) in dst.iter_mut().zip(row.iter()) {
                    *v = gather(plane, corner);
                }
            }
        },
    );
    Tensor::from_vec(&[d.batch, d.channels, d.h_out, d.w_out], out)
}

/// Both gradients of [`grid_sample`]: `(d_input, d_grid)`.
pub fn grid_sample_backward<T: Element>(
    input: &Tensor<T>,
    grid: &Tensor<T>,
    align_corners: bool,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let d_input = grid_sample_backward_input(input.shape(), grid, align_corners, d_out)?;
    let d_grid = grid_sample_backward_grid(input, grid, align_corners, d_out)?;
    Ok((d_input, d_grid))
}

/// Input gradient of [`grid_sample`]: `d_input[b, c, corner] += weight · d_out[b, c, p]`.
/// Use this alone when the grid needs no gradient (the MVS warp).
pub fn grid_sample_backward_input<T: Element>(
    input_shape: &[usize],
    grid: &Tensor<T>,
    align_corners: bool,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let op = "grid_sample_backward_input";
    let d = check_shapes(op, input_shape, grid.shape())?;
    check_d_out(op, &d, d_out.shape())?;
    let (ax, ay) = (
        Axis::new(d.w_in, align_corners),
        Axis::new(d.h_in, align_corners),
    );
    let mut d_input = vec![T::zero(); d.batch * d.channels * d.in_plane()];
    if d.channels == 0 || d.in_plane() == 0 {
        return Tensor::from_vec(input_shape, d_input);
    }
    // Channel groups: enough tasks to balance the threads, few enough that the
    // per-row corner computation is not repeated for every channel.
    let groups = d.channels.min(2 * rayon::current_num_threads()).max(1);
    let per_group = d.channels.div_ceil(groups);
    let (g, dy) = (grid.data(), d_out.data());
    d_input
        .par_chunks_mut(d.channels * d.in_plane())
        .enumerate()
        .for_each(|(b, image)| {
            image
                .par_chunks_mut(per_group * d.in_plane())
                .enumerate()
                .for_each(|(group, planes)| {
                    let mut row = vec![Corners::default(); d.w_out];
                    for r in 0..d.h_out {
                        let grid_row = &g[(b * d.h_out + r) * d.w_out * 2..][..d.w_out * 2];
                        row_corners(grid_row, &ax, &ay, &mut row);
                        for (k, plane) in planes.chunks_exact_mut(d.in_plane()).enumerate() {
                            let c = group * per_group + k;
                            let src = &dy[(b * d.channels + c) * d.out_plane() + r * d.w_out..]
                                [..d.w_out];
                            for (corner, &gy) in row.iter().zip(src) {
                                scatter(plane, corner, gy);
                            }
                        }
                    }
                });
        });
    Tensor::from_vec(input_shape, d_input)
}

/// Grid gradient of [`grid_sample`]:
/// `d_grid[p] = Σ_c d_out[c, p] · (∂out/∂ix · ∂ix/∂x, ∂out/∂iy · ∂iy/∂y)`.
pub fn grid_sample_backward_grid<T: Element>(
    input: &Tensor<T>,
    grid: &Tensor<T>,
    align_corners: bool,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let op = "grid_sample_backward_grid";
    let d = check_shapes(op, input.shape(), grid.shape())?;
    check_d_out(op, &d, d_out.shape())?;
    let (ax, ay) = (
        Axis::new(d.w_in, align_corners),
        Axis::new(d.h_in, align_corners),
    );
    let mut d_grid = vec![T::zero(); grid.numel()];
    let (x, g, dy) = (input.data(), grid.data(), d_out.data());
    let row_len = (d.w_out * 2).max(1);
    d_grid.par_chunks_mut(row_len).enumerate().for_each_init(
        || {
            (
                vec![Corners::default(); d.w_out],
                vec![(T::zero(), T::zero()); d.w_out],
            )
        },
        |(row, acc), (index, out)| {
            let (b, r) = (index / d.h_out, index % d.h_out);
            row_corners(&g[index * row_len..][..row_len], &ax, &ay, row);
            acc.fill((T::zero(), T::zero()));
            for c in 0..d.channels {
                let plane = &x[(b * d.channels + c) * d.in_plane()..][..d.in_plane()];
                let src = &dy[(b * d.channels + c) * d.out_plane() + r * d.w_out..][..d.w_out];
                for ((corner, a), &gy) in row.iter().zip(acc.iter_mut()).zip(src) {
                    if corner.mask == 0 {
                        continue;
                    }
                    let v = |k: usize| {
                        if corner.mask & (1 << k) != 0 {
                            plane[corner.offset[k]]
                        } else {
                            T::zero()
                        }
                    };
                    let (nw, ne, sw, se) = (v(0), v(1), v(2), v(3));
                    let (w, n) = (corner.w, corner.n);
                    let (e, s) = (T::one() - w, T::one() - n);
                    a.0 += ((ne - nw) * s + (se - sw) * n) * gy;
                    a.1 += ((sw - nw) * e + (se - ne) * w) * gy;
                }
            }
            for (xy, &(gx, gy)) in out.chunks_exact_mut(2).zip(acc.iter()) {
                xy[0] = gx * ax.scale;
                xy[1] = gy * ay.scale;
            }
        },
    );
    Tensor::from_vec(grid.shape(), d_grid)
}

/// Direct twin of [`grid_sample`] (the test oracle): every output element
/// from the formula, with explicit bounds checks.
pub fn naive_grid_sample<T: Element>(
    input: &Tensor<T>,
    grid: &Tensor<T>,
    align_corners: bool,
) -> Result<Tensor<T>> {
    let d = check_shapes("naive_grid_sample", input.shape(), grid.shape())?;
    let mut out = Tensor::zeros(&[d.batch, d.channels, d.h_out, d.w_out]);
    for b in 0..d.batch {
        for p in 0..d.out_plane() {
            let x = grid.data()[(b * d.out_plane() + p) * 2];
            let y = grid.data()[(b * d.out_plane() + p) * 2 + 1];
            for c in 0..d.channels {
                let v = naive_point(input, b, c, x, y, align_corners).0;
                out.data_mut()[(b * d.channels + c) * d.out_plane() + p] = v;
            }
        }
    }
    Ok(out)
}

/// Value and `(∂/∂x, ∂/∂y)` of one sample, computed naively in f64.
fn naive_point<T: Element>(
    input: &Tensor<T>,
    b: usize,
    c: usize,
    x: T,
    y: T,
    align_corners: bool,
) -> (T, f64, f64) {
    let (h, w) = (input.shape()[2], input.shape()[3]);
    let unnorm = |v: f64, size: usize| {
        if align_corners {
            (v + 1.0) / 2.0 * (size as f64 - 1.0)
        } else {
            ((v + 1.0) * size as f64 - 1.0) / 2.0
        }
    };
    let (ix, iy) = (unnorm(x.as_f64(), w), unnorm(y.as_f64(), h));
    if !(ix.abs() < 1e9 && iy.abs() < 1e9) {
        return (T::zero(), 0.0, 0.0);
    }
    let (x0, y0) = (ix.floor(), iy.floor());
    let (fx, fy) = (ix - x0, iy - y0);
    let at = |yy: f64, xx: f64| -> f64 {
        if xx < 0.0 || yy < 0.0 || xx >= w as f64 || yy >= h as f64 {
            0.0
        } else {
            input
                .get(&[b, c, yy as usize, xx as usize])
                .unwrap()
                .as_f64()
        }
    };
    let (v00, v01, v10, v11) = (
        at(y0, x0),
        at(y0, x0 + 1.0),
        at(y0 + 1.0, x0),
        at(y0 + 1.0, x0 + 1.0),
    );
    let value = (1.0 - fx) * (1.0 - fy) * v00
        + fx * (1.0 - fy) * v01
        + (1.0 - fx) * fy * v10
        + fx * fy * v11;
    let (sx, sy) = if align_corners {
        ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0)
    } else {
        (w as f64 / 2.0, h as f64 / 2.0)
    };
    let dx = ((v01 - v00) * (1.0 - fy) + (v11 - v10) * fy) * sx;
    let dy = ((v10 - v00) * (1.0 - fx) + (v11 - v01) * fx) * sy;
    (T::of(value), dx, dy)
}

/// Direct twin of [`grid_sample_backward`]: `(d_input, d_grid)` by looping
/// over every output element.
pub fn naive_grid_sample_backward<T: Element>(
    input: &Tensor<T>,
    grid: &Tensor<T>,
    align_corners: bool,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let op = "naive_grid_sample_backward";
    let d = check_shapes(op, input.shape(), grid.shape())?;
    check_d_out(op, &d, d_out.shape())?;
    let mut d_input = vec![0.0f64; input.numel()];
    let mut d_grid = vec![0.0f64; grid.numel()];
    let unnorm = |v: f64, size: usize| {
        if align_corners {
            (v + 1.0) / 2.0 * (size as f64 - 1.0)
        } else {
            ((v + 1.0) * size as f64 - 1.0) / 2.0
        }
    };
    for b in 0..d.batch {
        for p in 0..d.out_plane() {
            let gi = (b * d.out_plane() + p) * 2;
            let (x, y) = (grid.data()[gi], grid.data()[gi + 1]);
            let (ix, iy) = (unnorm(x.as_f64(), d.w_in), unnorm(y.as_f64(), d.h_in));
            if !(ix.abs() < 1e9 && iy.abs() < 1e9) {
                continue;
            }
            let (x0, y0) = (ix.floor(), iy.floor());
            let (fx, fy) = (ix - x0, iy - y0);
            for c in 0..d.channels {
                let g = d_out.data()[(b * d.channels + c) * d.out_plane() + p].as_f64();
                let (_, dx, dy) = naive_point(input, b, c, x, y, align_corners);
                d_grid[gi] += g * dx;
                d_grid[gi + 1] += g * dy;
                for (yy, xx, wt) in [
                    (y0, x0, (1.0 - fx) * (1.0 - fy)),
                    (y0, x0 + 1.0, fx * (1.0 - fy)),
                    (y0 + 1.0, x0, (1.0 - fx) * fy),
                    (y0 + 1.0, x0 + 1.0, fx * fy),
                ] {
                    if xx >= 0.0 && yy >= 0.0 && xx < d.w_in as f64 && yy < d.h_in as f64 {
                        let flat =
                            ((b * d.channels + c) * d.h_in + yy as usize) * d.w_in + xx as usize;
                        d_input[flat] += wt * g;
                    }
                }
            }
        }
    }
    Ok((
        Tensor::from_vec(input.shape(), d_input.into_iter().map(T::of).collect())?,
        Tensor::from_vec(grid.shape(), d_grid.into_iter().map(T::of).collect())?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nn_test_util::{assert_close, check_gradient, random};

    #[test]
    fn samples_pixel_centres_and_midpoints() {
        // 2×3 image 0..6; align_corners=true maps ±1 to the corner pixel centres.
        let input = Tensor::<f64>::from_vec(&[1, 1, 2, 3], vec![0., 1., 2., 3., 4., 5.]).unwrap();
        let grid =
            Tensor::from_vec(&[1, 1, 4, 2], vec![-1., -1., 1., 1., 0., 0., 0.5, -1.]).unwrap();
        let out = grid_sample(&input, &grid, true).unwrap();
        // (-1,-1) → F[0,0] = 0; (1,1) → F[1,2] = 5; (0,0) → (x=1, y=0.5) → 2.5;
        // (0.5,-1) → x = 1.5, y = 0 → 1.5
        assert_eq!(out.data(), &[0., 5., 2.5, 1.5]);
        // align_corners=false: (-1,-1) is the outer corner (-0.5,-0.5): only
        // F[0,0] contributes with weight 1/4.
        let input = Tensor::<f64>::from_vec(&[1, 1, 2, 2], vec![4., 8., 12., 16.]).unwrap();
        let grid = Tensor::from_vec(&[1, 1, 2, 2], vec![-1., -1., 0., 0.]).unwrap();
        let out = grid_sample(&input, &grid, false).unwrap();
        assert_eq!(out.data(), &[1., 10.]);
    }

    #[test]
    fn non_finite_and_huge_coordinates_sample_zero() {
        let input = Tensor::<f32>::ones(&[1, 2, 3, 3]);
        let grid = Tensor::from_vec(
            &[1, 1, 5, 2],
            vec![
                f32::NAN,
                0.,
                0.,
                f32::INFINITY,
                f32::NEG_INFINITY,
                0.,
                1e30,
                -1e30,
                3.0,
                0.0,
            ],
        )
        .unwrap();
        for align in [true, false] {
            let out = grid_sample(&input, &grid, align).unwrap();
            assert!(out.data().iter().all(|&v| v == 0.0), "{:?}", out);
            let d_out = Tensor::ones(out.shape());
            let (d_in, d_grid) = grid_sample_backward(&input, &grid, align, &d_out).unwrap();
            assert!(d_in.data().iter().all(|&v| v == 0.0));
            assert!(d_grid.data().iter().all(|&v| v == 0.0));
        }
    }

    /// A grid whose points stay away from pixel borders (where the bilinear
    /// interpolant has kinks), some of them outside the image.
    fn smooth_grid(shape: &[usize], seed: u64, h: usize, w: usize, align: bool) -> Tensor<f64> {
        let raw = random(shape, seed, -1.3, 1.3);
        let nudge = |v: f64, size: usize| {
            let axis = Axis::<f64>::new(size, align);
            let pix = axis.pixel(v);
            let frac = pix - pix.floor();
            let frac = frac.clamp(0.15, 0.85);
            ((pix.floor() + frac) + axis.shift) / axis.scale - 1.0
        };
        Tensor::from_fn(shape, |i| {
            if i % 2 == 0 {
                nudge(raw.data()[i], w)
            } else {
                nudge(raw.data()[i], h)
            }
        })
    }

    #[test]
    fn matches_naive_forward_and_backward() {
        for (i, align) in [true, false].into_iter().enumerate() {
            let input = random(&[2, 3, 5, 7], 1 + i as u64, -1.0, 1.0);
            let grid = random(&[2, 4, 6, 2], 3 + i as u64, -1.2, 1.2);
            let out = grid_sample(&input, &grid, align).unwrap();
            assert_close(
                "forward",
                &out,
                &naive_grid_sample(&input, &grid, align).unwrap(),
                1e-12,
            );
            let d_out = random(out.shape(), 5, -1.0, 1.0);
            let (di, dg) = grid_sample_backward(&input, &grid, align, &d_out).unwrap();
            let (ei, eg) = naive_grid_sample_backward(&input, &grid, align, &d_out).unwrap();
            assert_close("d_input", &di, &ei, 1e-12);
            assert_close("d_grid", &dg, &eg, 1e-12);
        }
        // Many channels (several channel groups) in f32 against the f64 oracle.
        let input = random(&[1, 9, 6, 5], 7, -1.0, 1.0);
        let grid = random(&[1, 3, 4, 2], 8, -1.1, 1.1);
        let d_out = random(&[1, 9, 3, 4], 9, -1.0, 1.0);
        let di =
            grid_sample_backward_input(input.shape(), &grid.cast::<f32>(), true, &d_out.cast())
                .unwrap();
        let (ei, _) = naive_grid_sample_backward(&input, &grid, true, &d_out).unwrap();
        assert_close("d_input f32", &di.cast::<f64>(), &ei, 1e-5);
    }

    #[test]
    fn gradients_match_finite_differences() {
        for align in [true, false] {
            let input = random(&[2, 2, 4, 5], 11, -1.0, 1.0);
            let grid = smooth_grid(&[2, 3, 2, 2], 12, 4, 5, align);
            let out = grid_sample(&input, &grid, align).unwrap();
            let r = random(out.shape(), 13, -1.0, 1.0);
            let (di, dg) = grid_sample_backward(&input, &grid, align, &r).unwrap();
            check_gradient("grid_sample d_input", &input, &di, &r, |x| {
                grid_sample(x, &grid, align).unwrap()
            });
            check_gradient("grid_sample d_grid", &grid, &dg, &r, |g| {
                grid_sample(&input, g, align).unwrap()
            });
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let input = Tensor::<f32>::zeros(&[2, 3, 4, 5]);
        assert!(grid_sample(&input, &Tensor::zeros(&[2, 4, 4, 3]), true).is_err());
        assert!(grid_sample(&input, &Tensor::zeros(&[1, 4, 4, 2]), true).is_err());
        assert!(grid_sample(&input, &Tensor::zeros(&[2, 4, 2]), true).is_err());
        assert!(grid_sample(
            &Tensor::<f32>::zeros(&[3, 4, 5]),
            &Tensor::zeros(&[2, 4, 4, 2]),
            true
        )
        .is_err());
        assert!(grid_sample(
            &Tensor::<f32>::zeros(&[2, 3, 0, 5]),
            &Tensor::zeros(&[2, 4, 4, 2]),
            true
        )
        .is_err());
        let grid = Tensor::zeros(&[2, 4, 4, 2]);
        assert!(grid_sample_backward(&input, &grid, true, &Tensor::zeros(&[2, 3, 4, 5])).is_err());
    }
}
