//! Layout ops: `permute`, `concat`, `narrow` and `repeat`, with backward.
//! Every op returns a contiguous copy (tensors have no views); `reshape` is
//! [`Tensor::reshape`] and its backward is a reshape back.

use crate::error::{Result, TensorError};
use crate::ops::reduce;
use crate::ops::strided::{fill_row_pieces, strided_copy, AxisBlocks};
use crate::shape::{normalize_axis, numel, strides};
use crate::{Element, Tensor};

/// Errors unless `perm` is a permutation of `0..shape.len()`.
fn check_perm(op: &'static str, perm: &[usize], shape: &[usize]) -> Result<()> {
    let mut seen = vec![false; shape.len()];
    let valid = perm.len() == shape.len()
        && perm
            .iter()
            .all(|&p| p < shape.len() && !std::mem::replace(&mut seen[p], true));
    if !valid {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "{perm:?} is not a permutation of the {} axes of shape {shape:?}",
                shape.len()
            ),
        });
    }
    Ok(())
}

/// Reorders the axes: output axis `d` is input axis `perm[d]`, so
/// `y[i_0, …] = x[j]` with `j[perm[d]] = i_d`.
///
/// PyTorch: `x.permute(*perm).contiguous()`.
pub fn permute<T: Element>(x: &Tensor<T>, perm: &[usize]) -> Result<Tensor<T>> {
    check_perm("permute", perm, x.shape())?;
    let in_strides = x.strides();
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let read_strides: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
    Tensor::from_vec(
        &out_shape,
        strided_copy(x.data(), &out_shape, &read_strides),
    )
}

/// Backward of [`permute`]: permutes `d_out` by the inverse permutation.
/// Returns `d_x`.
pub fn permute_backward<T: Element>(perm: &[usize], d_out: &Tensor<T>) -> Result<Tensor<T>> {
    check_perm("permute_backward", perm, d_out.shape())?;
    let mut inverse = vec![0; perm.len()];
    for (d, &p) in perm.iter().enumerate() {
        inverse[p] = d;
    }
    permute(d_out, &inverse)
}

/// Checks that `shapes` agree except along `axis`; returns the resolved axis
/// and the concatenated shape.
fn concat_shape(op: &'static str, shapes: &[&[usize]], axis: isize) -> Result<(usize, Vec<usize>)> {
    let Some(first) = shapes.first() else {
        return Err(TensorError::InvalidArgument {
            op,
            message: "needs at least one tensor".into(),
        });
    };
    let axis = normalize_axis(op, axis, first)?;
    let mut out = first.to_vec();
    out[axis] = 0;
    for shape in shapes {
        let agrees = shape.len() == first.len()
            && (0..first.len()).all(|d| d == axis || shape[d] == first[d]);
        if !agrees {
            return Err(TensorError::ShapeMismatch {
                op,
                lhs: first.to_vec(),
                rhs: shape.to_vec(),
                expected: format!("equal shapes except along axis {axis}"),
            });
        }
        out[axis] += shape[axis];
    }
    Ok((axis, out))
}

/// Joins tensors along `axis`; all shapes agree except along `axis`.
///
/// Shapes: `[.., n_i, ..]` → `[.., Σ n_i, ..]`. PyTorch: `torch.cat(xs, dim=axis)`.
pub fn concat<T: Element>(xs: &[&Tensor<T>], axis: isize) -> Result<Tensor<T>> {
    let shapes: Vec<&[usize]> = xs.iter().map(|x| x.shape()).collect();
    let (axis, out_shape) = concat_shape("concat", &shapes, axis)?;
    let inner: usize = out_shape[axis + 1..].iter().product();
    let mut out = crate::pool::zeroed(numel(&out_shape));
    // One output row per outer index: the pieces side by side.
    fill_row_pieces(&mut out, out_shape[axis] * inner, |o, col, dst| {
        // This piece covers columns col..end of the row; copy the overlap of
        // each input's span at..at + width.
        let end = col + dst.len();
        let mut at = 0;
        for x in xs {
            let width = x.shape()[axis] * inner;
            let (lo, hi) = (at.max(col), (at + width).min(end));
            if lo < hi {
                let src = &x.data()[o * width + lo - at..o * width + hi - at];
                dst[lo - col..hi - col].copy_from_slice(src);
            }
            at += width;
        }
    });
    Tensor::from_vec(&out_shape, out)
}

/// Backward of [`concat`]: cuts `d_out` back into pieces of `shapes`.
/// Returns one gradient per input.
pub fn concat_backward<T: Element>(
    shapes: &[Vec<usize>],
    axis: isize,
    d_out: &Tensor<T>,
) -> Result<Vec<Tensor<T>>> {
    const OP: &str = "concat_backward";
    let views: Vec<&[usize]> = shapes.iter().map(|s| s.as_slice()).collect();
    let (resolved, out_shape) = concat_shape(OP, &views, axis)?;
    if d_out.shape() != out_shape.as_slice() {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            lhs: d_out.shape().to_vec(),
            rhs: out_shape,
            expected: "d_out in the concatenated shape".into(),
        });
    }
    let mut start = 0;
    let mut grads = Vec::with_capacity(shapes.len());
    for shape in shapes {
        grads.push(narrow(d_out, axis, start, shape[resolved])?);
        start += shape[resolved];
    }
    Ok(grads)
}

/// Checks `start..start + len` against axis `axis` of `shape`.
fn check_range(
    op: &'static str,
    shape: &[usize],
    axis: isize,
    start: usize,
    len: usize,
) -> Result<usize> {
    let axis = normalize_axis(op, axis, shape)?;
    let fits = matches!(start.checked_add(len), Some(end) if end <= shape[axis]);
    if !fits {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "range {start}..{start}+{len} exceeds axis {axis} of size {} in shape {shape:?}",
                shape[axis]
            ),
        });
    }
    Ok(axis)
}

/// The slice `start..start + len` along `axis`.
///
/// Shapes: `[.., N, ..]` → `[.., len, ..]`. PyTorch:
/// `torch.narrow(x, dim=axis, start=start, length=len).contiguous()`
/// (non-negative `start` only).
pub fn narrow<T: Element>(
    x: &Tensor<T>,
    axis: isize,
    start: usize,
    len: usize,
) -> Result<Tensor<T>> {
    let axis = check_range("narrow", x.shape(), axis, start, len)?;
    let AxisBlocks { len: n, inner, .. } = AxisBlocks::around(x.shape(), axis, axis);
    let mut out_shape = x.shape().to_vec();
    out_shape[axis] = len;
    let mut out = crate::pool::zeroed(numel(&out_shape));
    let src = x.data();
    fill_row_pieces(&mut out, len * inner, |o, col, dst| {
        let first = (o * n + start) * inner + col;
        dst.copy_from_slice(&src[first..first + dst.len()]);
    });
    Tensor::from_vec(&out_shape, out)
}

/// Backward of [`narrow`]: `d_out` placed at `start` along `axis` of a zero
/// tensor of `x_shape`. Returns `d_x`.
pub fn narrow_backward<T: Element>(
    x_shape: &[usize],
    axis: isize,
    start: usize,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    const OP: &str = "narrow_backward";
    let resolved = normalize_axis(OP, axis, x_shape)?;
    let len = d_out.shape().get(resolved).copied().unwrap_or(0);
    check_range(OP, x_shape, axis, start, len)?;
    let mut expected = x_shape.to_vec();
    expected[resolved] = len;
    if d_out.shape() != expected.as_slice() {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            lhs: d_out.shape().to_vec(),
            rhs: x_shape.to_vec(),
            expected: format!("d_out equal to x except along axis {resolved}"),
        });
    }
    let AxisBlocks { len: n, inner, .. } = AxisBlocks::around(x_shape, resolved, resolved);
    let mut d_x = vec![T::zero(); numel(x_shape)];
    let grad = d_out.data();
    fill_row_pieces(&mut d_x, n * inner, |o, col, dst| {
        // Overlap of this piece (col..end) with the narrowed span of the row.
        let (span_lo, span_hi) = (start * inner, (start + len) * inner);
        let (lo, hi) = (span_lo.max(col), span_hi.min(col + dst.len()));
        if lo < hi {
            let src = &grad[o * len * inner + lo - span_lo..o * len * inner + hi - span_lo];
            dst[lo - col..hi - col].copy_from_slice(src);
        }
    });
    Tensor::from_vec(x_shape, d_x)
}

/// The interleaved view of a repeat, `[r_0, n_0, r_1, n_1, …]`, with `x`
/// left-padded to `reps.len()` axes; checks `reps`.
fn repeat_layout(op: &'static str, x_shape: &[usize], reps: &[usize]) -> Result<Vec<usize>> {
    if reps.len() < x_shape.len() {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "{} repeats given for shape {x_shape:?}; need at least one per axis",
                reps.len()
            ),
        });
    }
    let pad = reps.len() - x_shape.len();
    Ok((0..reps.len())
        .flat_map(|d| [reps[d], if d < pad { 1 } else { x_shape[d - pad] }])
        .collect())
}

/// Tiles `x`: output axis `d` is `x`'s axis `d` repeated `reps[d]` times,
/// `y[r·n + i] = x[i]` per axis. `reps` may be longer than `x`'s rank (`x` is
/// then padded with leading size-1 axes).
///
/// Shapes: `[n_0, …]` → `[r_0·n_0, …]`. PyTorch: `x.repeat(*reps)` (not
/// `repeat_interleave`).
pub fn repeat<T: Element>(x: &Tensor<T>, reps: &[usize]) -> Result<Tensor<T>> {
    let view = repeat_layout("repeat", x.shape(), reps)?;
    let sizes: Vec<usize> = view.iter().skip(1).step_by(2).copied().collect();
    let own = strides(&sizes);
    // Repeat axes read with stride 0; size axes with x's strides.
    let read: Vec<usize> = own.iter().flat_map(|&s| [0, s]).collect();
    let out_shape: Vec<usize> = view.chunks(2).map(|p| p[0] * p[1]).collect();
    Tensor::from_vec(&out_shape, strided_copy(x.data(), &view, &read))
}

/// Backward of [`repeat`]: sums `d_out` over the repeats back to `x_shape`.
/// Returns `d_x`.
pub fn repeat_backward<T: Element>(
    x_shape: &[usize],
    reps: &[usize],
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    const OP: &str = "repeat_backward";
    let view = repeat_layout(OP, x_shape, reps)?;
    let out_shape: Vec<usize> = view.chunks(2).map(|p| p[0] * p[1]).collect();
    if d_out.shape() != out_shape.as_slice() {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            lhs: d_out.shape().to_vec(),
            rhs: out_shape,
            expected: format!("d_out in the repeated shape of {x_shape:?} by {reps:?}"),
        });
    }
    let repeat_axes: Vec<isize> = (0..reps.len()).map(|d| 2 * d as isize).collect();
    let interleaved = Tensor::from_vec(&view, d_out.data().to_vec())?;
    reduce::sum(&interleaved, &repeat_axes, false)?.reshape(x_shape)
}

/// Naive twin of [`permute`]: a multi-index per element.
pub fn naive_permute<T: Element>(x: &Tensor<T>, perm: &[usize]) -> Tensor<T> {
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let in_strides = x.strides();
    Tensor::from_fn(&out_shape, |flat| {
        let mut rest = flat;
        let mut offset = 0;
        for d in (0..out_shape.len()).rev() {
            offset += (rest % out_shape[d]) * in_strides[perm[d]];
            rest /= out_shape[d];
        }
        x.data()[offset]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    #[test]
    fn permute_forward_by_hand_and_against_naive() {
        // [[0, 1, 2], [3, 4, 5]]ᵀ
        let x = t64(&[2, 3], &[0., 1., 2., 3., 4., 5.]);
        assert_eq!(
            permute(&x, &[1, 0]).unwrap(),
            t64(&[3, 2], &[0., 3., 1., 4., 2., 5.])
        );
        let x = random(&[2, 3, 4, 5], 1, -1.0, 1.0);
        for perm in [[0, 1, 2, 3], [3, 2, 1, 0], [0, 2, 3, 1], [1, 0, 3, 2]] {
            assert_close(&permute(&x, &perm).unwrap(), &naive_permute(&x, &perm), 0.0);
        }
        let big = random(&[40, 30, 50], 2, -1.0, 1.0);
        assert_close(
            &permute(&big, &[2, 0, 1]).unwrap(),
            &naive_permute(&big, &[2, 0, 1]),
            0.0,
        );
    }

    #[test]
    fn concat_and_narrow_forward_by_hand() {
        let a = t64(&[2, 1], &[1., 2.]);
        let b = t64(&[2, 2], &[3., 4., 5., 6.]);
        assert_eq!(
            concat(&[&a, &b], 1).unwrap(),
            t64(&[2, 3], &[1., 3., 4., 2., 5., 6.])
        );
        assert_eq!(
            concat(&[&b, &b], 0).unwrap(),
            t64(&[4, 2], &[3., 4., 5., 6., 3., 4., 5., 6.])
        );
        let x = t64(&[2, 3], &[0., 1., 2., 3., 4., 5.]);
        assert_eq!(
            narrow(&x, 1, 1, 2).unwrap(),
            t64(&[2, 2], &[1., 2., 4., 5.])
        );
        assert_eq!(narrow(&x, 0, 1, 1).unwrap(), t64(&[1, 3], &[3., 4., 5.]));
        assert_eq!(narrow(&x, -1, 3, 0).unwrap().shape(), &[2, 0]);
    }

    #[test]
    fn repeat_forward_by_hand() {
        // torch.tensor([1, 2]).repeat(2, 2) = [[1, 2, 1, 2], [1, 2, 1, 2]]
        let x = t64(&[2], &[1., 2.]);
        assert_eq!(
            repeat(&x, &[2, 2]).unwrap(),
            t64(&[2, 4], &[1., 2., 1., 2., 1., 2., 1., 2.])
        );
        let x = t64(&[2, 1], &[1., 2.]);
        assert_eq!(
            repeat(&x, &[2, 3]).unwrap(),
            t64(&[4, 3], &[1., 1., 1., 2., 2., 2., 1., 1., 1., 2., 2., 2.])
        );
    }

    #[test]
    fn backward_matches_finite_differences() {
        let x = random(&[2, 3, 4], 3, -1.0, 1.0);
        for perm in [[2, 0, 1], [1, 0, 2]] {
            check_gradient(
                "permute",
                &x,
                |x| permute(x, &perm).unwrap(),
                |d| permute_backward(&perm, d).unwrap(),
            );
        }
        for axis in [0isize, 1, -1] {
            let n = x.shape()[axis.rem_euclid(3) as usize];
            // A tail, a head and (for n > 2) an interior slice.
            for (start, len) in [(1, n - 1), (0, 1), (1, 1)] {
                check_gradient(
                    "narrow",
                    &x,
                    |x| narrow(x, axis, start, len).unwrap(),
                    |d| narrow_backward(x.shape(), axis, start, d).unwrap(),
                );
            }
            let mut other_shape = x.shape().to_vec();
            other_shape[axis.rem_euclid(3) as usize] = 2;
            let other = random(&other_shape, 4, -1.0, 1.0);
            let shapes = vec![other_shape.clone(), x.shape().to_vec(), other_shape.clone()];
            check_gradient(
                "concat",
                &x,
                |x| concat(&[&other, x, &other], axis).unwrap(),
                |d| concat_backward(&shapes, axis, d).unwrap().swap_remove(1),
            );
        }
        for reps in [vec![1, 2, 1], vec![2, 1, 3], vec![2, 1, 1, 2]] {
            check_gradient(
                "repeat",
                &x,
                |x| repeat(x, &reps).unwrap(),
                |d| repeat_backward(x.shape(), &reps, d).unwrap(),
            );
        }
    }

    #[test]
    fn long_rows_split_across_tasks_agree_with_small_pieces() {
        // B = 1: one output row of 2·3·9000 elements, cut into parallel pieces.
        let a = random(&[1, 2, 9000], 5, -1.0, 1.0);
        let b = random(&[1, 3, 9000], 6, -1.0, 1.0);
        let joined = concat(&[&a, &b], 1).unwrap();
        assert_eq!(&joined.data()[..18000], a.data());
        assert_eq!(&joined.data()[18000..], b.data());
        let back = concat_backward(&[a.shape().to_vec(), b.shape().to_vec()], 1, &joined).unwrap();
        assert_eq!(back, vec![a.clone(), b.clone()]);
        let middle = narrow(&joined, 1, 1, 3).unwrap();
        assert_eq!(&middle.data()[..9000], &a.data()[9000..]);
        assert_eq!(&middle.data()[9000..], &b.data()[..18000]);
        let placed = narrow_backward(joined.shape(), 1, 1, &middle).unwrap();
        assert!(placed.data()[..9000].iter().all(|&v| v == 0.0));
        assert_eq!(&placed.data()[9000..36000], middle.data());
        assert!(placed.data()[36000..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn bad_arguments_are_errors() {
        let x = Tensor::<f64>::zeros(&[2, 3]);
        for perm in [&[0, 0][..], &[0][..], &[0, 2][..], &[1, 0, 2][..]] {
            assert!(matches!(
                permute(&x, perm),
                Err(TensorError::InvalidArgument { .. })
            ));
        }
        assert!(concat::<f64>(&[], 0).is_err());
        assert!(matches!(
            concat(&[&x, &Tensor::zeros(&[3, 3])], 1),
            Err(TensorError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            concat(&[&x, &x], 2),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(narrow(&x, 1, 2, 2).is_err());
        assert!(narrow(&x, 1, usize::MAX, 2).is_err());
        assert!(narrow(&x, 2, 0, 1).is_err());
        assert!(narrow_backward(&[2, 3], 1, 2, &Tensor::<f64>::zeros(&[2, 2])).is_err());
        assert!(repeat(&x, &[2]).is_err());
        assert!(repeat_backward(&[2, 3], &[1, 2], &Tensor::<f64>::zeros(&[2, 3])).is_err());
        assert!(concat_backward(&[vec![2, 1], vec![2, 1]], 1, &x).is_err());
    }
}
