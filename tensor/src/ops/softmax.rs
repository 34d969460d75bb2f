//! `softmax` and `log_softmax` along any axis, numerically stable, with backward.
//!
//! `softmax(x)_a = exp(x_a − m) / Σ_b exp(x_b − m)` with `m = max_b x_b`
//! (subtracting the maximum changes nothing mathematically and keeps `exp`
//! from overflowing); `log_softmax(x)_a = (x_a − m) − ln Σ_b exp(x_b − m)`
//! (in that order: `x_a − m` is exact at the maximum, where rounding
//! `m + ln Σ` first would lose the small term).
//!
//! The tensor is viewed as `[outer, len, inner]` around the axis. For the last
//! axis (`inner = 1`) each row is done in one go; otherwise the per-position
//! statistics (`m`, the exp-sum) are first reduced into `[outer, inner]`
//! buffers with whole-row vector loops, then the output is written in row pieces.

use crate::error::{Result, TensorError};
use crate::ops::strided::{fill_row_pieces, fill_rows, for_each_reduced_segment, AxisBlocks};
use crate::shape::normalize_axis;
use crate::{Element, Tensor};

/// Folds the rows `x[o, a, i0..i0 + n]`, `a = 0..len`, into `[outer, inner]`
/// accumulators: `row_op(acc, x_offset, stat_offset)` updates `acc` (`n` long)
/// with the row starting at flat `x_offset`; `stat_offset` is `o·inner + i0`,
/// the position of `acc` in `[outer, inner]` buffers computed earlier.
fn fold_axis<T, F>(blocks: AxisBlocks, init: T, row_op: F) -> Vec<T>
where
    T: Element,
    F: Fn(&mut [T], usize, usize) + Sync + Send,
{
    let AxisBlocks { outer, len, inner } = blocks;
    let mut stats = vec![init; outer * inner];
    for_each_reduced_segment(&mut stats, blocks, |o, i0, acc| {
        for a in 0..len {
            row_op(acc, (o * len + a) * inner + i0, o * inner + i0);
        }
    });
    stats
}

/// Per position of `[outer, inner]`: the maximum `m` along the axis and
/// `Σ exp(x − m)`.
fn max_and_exp_sum<T: Element>(x: &[T], blocks: AxisBlocks) -> (Vec<T>, Vec<T>) {
    let max = fold_axis(blocks, T::neg_infinity(), |acc, off, _| {
        for (m, &v) in acc.iter_mut().zip(&x[off..]) {
            if v > *m {
                *m = v;
            }
        }
    });
    let exp_sum = fold_axis(blocks, T::zero(), |acc, off, stat| {
        for ((s, &v), &m) in acc.iter_mut().zip(&x[off..]).zip(&max[stat..]) {
            *s += (v - m).exp();
        }
    });
    (max, exp_sum)
}

/// The maximum of a row (`−∞` for an all-`−∞` row; NaN entries are skipped
/// here and then propagate through `exp`).
fn row_max<T: Element>(row: &[T]) -> T {
    row.iter()
        .fold(T::neg_infinity(), |m, &v| if v > m { v } else { m })
}

/// Checks the axis and that `d_out` matches `out`; returns the blocks.
fn blocks_for(op: &'static str, shape: &[usize], axis: isize) -> Result<AxisBlocks> {
    let axis = normalize_axis(op, axis, shape)?;
    Ok(AxisBlocks::around(shape, axis, axis))
}

fn check_same(op: &'static str, d_out: &[usize], out: &[usize]) -> Result<()> {
    if d_out != out {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: out.to_vec(),
            expected: "d_out in the forward output's shape".into(),
        });
    }
    Ok(())
}

/// Softmax along `axis`: `y_a = exp(x_a − m) / Σ_b exp(x_b − m)`; same shape as `x`.
///
/// PyTorch: `torch.softmax(x, dim=axis)` (`dtype=None`). A row containing NaN
/// gives NaN; an all-`−∞` row gives NaN, as in PyTorch.
pub fn softmax<T: Element>(x: &Tensor<T>, axis: isize) -> Result<Tensor<T>> {
    let blocks = blocks_for("softmax", x.shape(), axis)?;
    let AxisBlocks { len, inner, .. } = blocks;
    let src = x.data();
    let mut out = crate::pool::zeroed(x.numel());
    if inner == 1 {
        fill_rows(&mut out, len, |row, dst| {
            let xs = &src[row * len..(row + 1) * len];
            let m = row_max(xs);
            let mut total = T::zero();
            for (d, &v) in dst.iter_mut().zip(xs) {
                *d = (v - m).exp();
                total += *d;
            }
            let scale = T::one() / total;
            dst.iter_mut().for_each(|d| *d *= scale);
        });
    } else {
        let (max, exp_sum) = max_and_exp_sum(src, blocks);
        let scale: Vec<T> = exp_sum.iter().map(|&s| T::one() / s).collect();
        // Row `r` of `[outer·len, inner]` belongs to outer block `r / len`.
        fill_row_pieces(&mut out, inner, |row, col, dst| {
            let stat = (row / len) * inner + col;
            let first = row * inner + col;
            let xs = &src[first..first + dst.len()];
            let stats = max[stat..].iter().zip(&scale[stat..]);
            for ((d, &v), (&m, &k)) in dst.iter_mut().zip(xs).zip(stats) {
                *d = (v - m).exp() * k;
            }
        });
    }
    Tensor::from_vec(x.shape(), out)
}

/// Backward of [`softmax`] from its output `y`: `d_x = y ⊙ (g − Σ_axis g ⊙ y)`.
/// Returns `d_x`.
pub fn softmax_backward<T: Element>(
    out: &Tensor<T>,
    axis: isize,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let blocks = blocks_for("softmax_backward", out.shape(), axis)?;
    check_same("softmax_backward", d_out.shape(), out.shape())?;
    let AxisBlocks { len, inner, .. } = blocks;
    let (y, g) = (out.data(), d_out.data());
    let mut d_x = vec![T::zero(); out.numel()];
    if inner == 1 {
        fill_rows(&mut d_x, len, |row, dst| {
            let span = row * len..(row + 1) * len;
            let (ys, gs) = (&y[span.clone()], &g[span]);
            let dot: T = ys.iter().zip(gs).map(|(&a, &b)| a * b).sum();
            for ((d, &yv), &gv) in dst.iter_mut().zip(ys).zip(gs) {
                *d = yv * (gv - dot);
            }
        });
    } else {
        let dot = fold_axis(blocks, T::zero(), |acc, off, _| {
            for ((s, &yv), &gv) in acc.iter_mut().zip(&y[off..]).zip(&g[off..]) {
                *s += yv * gv;
            }
        });
        fill_row_pieces(&mut d_x, inner, |row, col, dst| {
            let stat = (row / len) * inner + col;
            let first = row * inner + col;
            let span = first..first + dst.len();
            let pairs = y[span.clone()].iter().zip(&g[span]);
            for ((d, (&yv, &gv)), &s) in dst.iter_mut().zip(pairs).zip(&dot[stat..]) {
                *d = yv * (gv - s);
            }
        });
    }
    Tensor::from_vec(out.shape(), d_x)
}

/// Log-softmax along `axis`: `y_a = x_a − m − ln Σ_b exp(x_b − m)`; same shape.
///
/// PyTorch: `torch.log_softmax(x, dim=axis)` (`dtype=None`). More accurate
/// than `log(softmax(x))` for very negative log-probabilities.
pub fn log_softmax<T: Element>(x: &Tensor<T>, axis: isize) -> Result<Tensor<T>> {
    let blocks = blocks_for("log_softmax", x.shape(), axis)?;
    let AxisBlocks { len, inner, .. } = blocks;
    let src = x.data();
    let mut out = crate::pool::zeroed(x.numel());
    if inner == 1 {
        fill_rows(&mut out, len, |row, dst| {
            let xs = &src[row * len..(row + 1) * len];
            let m = row_max(xs);
            let total: T = xs.iter().map(|&v| (v - m).exp()).sum();
            let log_total = total.ln();
            for (d, &v) in dst.iter_mut().zip(xs) {
                *d = (v - m) - log_total;
            }
        });
    } else {
        let (max, exp_sum) = max_and_exp_sum(src, blocks);
        let log_sum: Vec<T> = exp_sum.iter().map(|&s| s.ln()).collect();
        fill_row_pieces(&mut out, inner, |row, col, dst| {
            let stat = (row / len) * inner + col;
            let first = row * inner + col;
            let xs = &src[first..first + dst.len()];
            let stats = max[stat..].iter().zip(&log_sum[stat..]);
            for ((d, &v), (&m, &l)) in dst.iter_mut().zip(xs).zip(stats) {
                *d = (v - m) - l;
            }
        });
    }
    Tensor::from_vec(x.shape(), out)
}

/// Backward of [`log_softmax`] from its output `y`:
/// `d_x = g − exp(y) ⊙ Σ_axis g`. Returns `d_x`.
pub fn log_softmax_backward<T: Element>(
    out: &Tensor<T>,
    axis: isize,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let blocks = blocks_for("log_softmax_backward", out.shape(), axis)?;
    check_same("log_softmax_backward", d_out.shape(), out.shape())?;
    let AxisBlocks { len, inner, .. } = blocks;
    let (y, g) = (out.data(), d_out.data());
    let mut d_x = vec![T::zero(); out.numel()];
    if inner == 1 {
        fill_rows(&mut d_x, len, |row, dst| {
            let span = row * len..(row + 1) * len;
            let (ys, gs) = (&y[span.clone()], &g[span]);
            let total: T = gs.iter().copied().sum();
            for ((d, &yv), &gv) in dst.iter_mut().zip(ys).zip(gs) {
                *d = gv - yv.exp() * total;
            }
        });
    } else {
        let total = fold_axis(blocks, T::zero(), |acc, off, _| {
            for (s, &gv) in acc.iter_mut().zip(&g[off..]) {
                *s += gv;
            }
        });
        fill_row_pieces(&mut d_x, inner, |row, col, dst| {
            let stat = (row / len) * inner + col;
            let first = row * inner + col;
            let span = first..first + dst.len();
            let pairs = y[span.clone()].iter().zip(&g[span]);
            for ((d, (&yv, &gv)), &s) in dst.iter_mut().zip(pairs).zip(&total[stat..]) {
                *d = gv - yv.exp() * s;
            }
        });
    }
    Tensor::from_vec(out.shape(), d_x)
}

/// Naive twin of [`softmax`] (`log = true`: of [`log_softmax`]): per element,
/// walks its axis through multi-index arithmetic, in `f64`.
pub fn naive_softmax<T: Element>(x: &Tensor<T>, axis: usize, log: bool) -> Tensor<T> {
    let shape = x.shape();
    let stride: usize = shape[axis + 1..].iter().product();
    let len = shape[axis];
    Tensor::from_fn(shape, |flat| {
        let a = (flat / stride) % len;
        let first = flat - a * stride;
        let values: Vec<f64> = (0..len)
            .map(|b| x.data()[first + b * stride].as_f64())
            .collect();
        let m = values.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let total: f64 = values.iter().map(|v| (v - m).exp()).sum();
        T::of(if log {
            values[a] - m - total.ln()
        } else {
            (values[a] - m).exp() / total
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    #[test]
    fn forward_by_hand() {
        // softmax([0, ln 2, ln 5]) = [1, 2, 5] / 8
        let x = t64(&[3], &[0., 2f64.ln(), 5f64.ln()]);
        assert_close(
            &softmax(&x, 0).unwrap(),
            &t64(&[3], &[0.125, 0.25, 0.625]),
            1e-15,
        );
        let want = t64(&[3], &[-(8f64.ln()), -(4f64.ln()), (5.0f64 / 8.0).ln()]);
        assert_close(&log_softmax(&x, -1).unwrap(), &want, 1e-15);
        // Column softmax of [[0, 0], [ln 3, 0]]: [[1/4, 1/2], [3/4, 1/2]].
        let x = t64(&[2, 2], &[0., 0., 3f64.ln(), 0.]);
        assert_close(
            &softmax(&x, 0).unwrap(),
            &t64(&[2, 2], &[0.25, 0.5, 0.75, 0.5]),
            1e-15,
        );
    }

    #[test]
    fn stable_for_huge_inputs() {
        let x = Tensor::<f32>::from_vec(&[2], vec![1000.0, 1000.0]).unwrap();
        assert_eq!(softmax(&x, 0).unwrap().data(), &[0.5, 0.5]);
        let y = log_softmax(&x, 0).unwrap();
        assert!((y.data()[0] + std::f32::consts::LN_2).abs() < 1e-6);
    }

    #[test]
    fn every_axis_of_a_3d_tensor_matches_naive_and_finite_differences() {
        let x = random(&[2, 3, 4], 1, -2.0, 2.0);
        for axis in 0..3 {
            for log in [false, true] {
                let forward = |x: &Tensor<f64>| {
                    if log {
                        log_softmax(x, axis as isize).unwrap()
                    } else {
                        softmax(x, axis as isize).unwrap()
                    }
                };
                let out = forward(&x);
                assert_close(&out, &naive_softmax(&x, axis, log), 1e-14);
                check_gradient("softmax", &x, forward, |d| {
                    if log {
                        log_softmax_backward(&out, axis as isize, d).unwrap()
                    } else {
                        softmax_backward(&out, axis as isize, d).unwrap()
                    }
                });
            }
        }
    }

    #[test]
    fn large_tensors_take_the_parallel_path_and_agree() {
        // [2, 48, 400]: 38400 elements, softmax over the depth-like middle axis.
        let x = random(&[2, 48, 400], 2, -3.0, 3.0).cast::<f32>();
        for axis in 0..3 {
            assert_close(
                &softmax(&x, axis as isize).unwrap(),
                &naive_softmax(&x, axis, false),
                1e-6,
            );
            assert_close(
                &log_softmax(&x, axis as isize).unwrap(),
                &naive_softmax(&x, axis, true),
                1e-5,
            );
        }
    }

    #[test]
    fn bad_axis_and_shapes_are_errors() {
        let x = Tensor::<f64>::zeros(&[2, 3]);
        assert!(matches!(softmax(&x, 2), Err(TensorError::BadAxis { .. })));
        assert!(matches!(
            log_softmax(&x, -3),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(matches!(
            softmax_backward(&x, 0, &Tensor::zeros(&[3, 2])),
            Err(TensorError::ShapeMismatch { .. })
        ));
        assert!(log_softmax_backward(&x, 1, &Tensor::zeros(&[2])).is_err());
    }
}
