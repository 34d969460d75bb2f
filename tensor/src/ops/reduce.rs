//! Reductions: `sum`, `mean`, `max` (values and argmax) and `argmax`, with
//! their backward functions.
//!
//! Every kernel views the tensor as `[outer, len, inner]` blocks around the
//! reduced axis (adjacent reduced axes merge into one `len`) and loops over
//! whole rows, so reducing an inner axis (`inner = 1`: contiguous row sums) and
//! an outer one (`inner > 1`: vectorised row additions) are both streaming
//! passes with no per-element index arithmetic. Non-adjacent reduced axes take
//! one pass each, the largest first.

use crate::error::{Result, TensorError};
use crate::ops::index::Indices;
use crate::ops::strided::{
    broadcast_strides, fill_chunks, for_each_reduced_segment, strided_copy, AxisBlocks,
    PARALLEL_MIN_WORK,
};
use crate::shape::{normalize_axis, numel};
use crate::{Element, Tensor};
use rayon::prelude::*;

/// Resolves `axes` (empty = every axis) to sorted, distinct axes in `0..rank`.
fn resolve_axes(op: &'static str, axes: &[isize], shape: &[usize]) -> Result<Vec<usize>> {
    if axes.is_empty() {
        return Ok((0..shape.len()).collect());
    }
    let mut resolved = axes
        .iter()
        .map(|&a| normalize_axis(op, a, shape))
        .collect::<Result<Vec<_>>>()?;
    resolved.sort_unstable();
    if let Some(pair) = resolved.windows(2).find(|w| w[0] == w[1]) {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("axis {} appears twice in {axes:?}", pair[0]),
        });
    }
    Ok(resolved)
}

/// The output shape of a reduction over the sorted `axes`.
fn reduced_shape(shape: &[usize], axes: &[usize], keepdim: bool) -> Vec<usize> {
    let mut out = Vec::with_capacity(shape.len());
    for (d, &n) in shape.iter().enumerate() {
        if !axes.contains(&d) {
            out.push(n);
        } else if keepdim {
            out.push(1);
        }
    }
    out
}

/// Sum of a contiguous slice with eight independent accumulators: it
/// vectorises, and its rounding error grows more slowly than one running sum.
fn sum_slice<T: Element>(values: &[T]) -> T {
    const LANES: usize = 8;
    let mut acc = [T::zero(); LANES];
    let mut chunks = values.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += v;
        }
    }
    let mut total = T::zero();
    for a in acc {
        total += a;
    }
    for &v in chunks.remainder() {
        total += v;
    }
    total
}

/// Sums `x` over the middle block of `[outer, len, inner]` into `[outer, inner]`.
fn sum_blocks<T: Element>(x: &[T], blocks: AxisBlocks) -> Vec<T> {
    let AxisBlocks { outer, len, inner } = blocks;
    let mut out = vec![T::zero(); outer * inner];
    if len == 0 || out.is_empty() {
        return out;
    }
    if inner == 1 {
        if outer < 4 && len >= PARALLEL_MIN_WORK {
            // Few long rows (a full sum): fixed-size partial sums in parallel.
            for (o, total) in out.iter_mut().enumerate() {
                let row = &x[o * len..(o + 1) * len];
                let partials: Vec<T> = row
                    .par_chunks(PARALLEL_MIN_WORK / 2)
                    .map(sum_slice)
                    .collect();
                *total = sum_slice(&partials);
            }
        } else {
            fill_chunks(&mut out, len, |start, chunk| {
                let rows = x[start * len..(start + chunk.len()) * len].chunks_exact(len);
                for (total, row) in chunk.iter_mut().zip(rows) {
                    *total = sum_slice(row);
                }
            });
        }
        return out;
    }
    for_each_reduced_segment(&mut out, blocks, |o, i0, segment| {
        let n = segment.len();
        for a in 0..len {
            let start = (o * len + a) * inner + i0;
            for (s, &v) in segment.iter_mut().zip(&x[start..start + n]) {
                *s += v;
            }
        }
    });
    out
}

/// Sums `x` over `axes` (sorted, distinct), keeping them as size-1 axes.
fn sum_keepdim<T: Element>(x: &Tensor<T>, axes: &[usize]) -> (Vec<usize>, Vec<T>) {
    // Adjacent axes form one run, reduced in one pass.
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &a in axes {
        match runs.last_mut() {
            Some((_, last)) if *last + 1 == a => *last = a,
            _ => runs.push((a, a)),
        }
    }
    let mut shape = x.shape().to_vec();
    let mut data: Option<Vec<T>> = None;
    // Largest reduction first: later passes then read less.
    let factor = |r: &(usize, usize)| x.shape()[r.0..=r.1].iter().product::<usize>();
    runs.sort_by_key(|r| std::cmp::Reverse(factor(r)));
    for (first, last) in runs {
        let blocks = AxisBlocks::around(&shape, first, last);
        let input = data.as_deref().unwrap_or(x.data());
        data = Some(sum_blocks(input, blocks));
        shape[first..=last].fill(1);
    }
    (shape, data.unwrap_or_else(|| x.data().to_vec()))
}

/// Sum over `axes` (empty = all axes): `y = Σ_{axes} x`.
///
/// Shapes: `x` of any rank; `y` drops the reduced axes, or keeps them with size
/// 1 when `keepdim`. PyTorch: `torch.sum(x, dim=axes, keepdim=keepdim)`
/// (`dim=()` there also means all axes). Duplicate or out-of-range axes are
/// errors. Summation order is fixed, so results do not depend on the thread count.
pub fn sum<T: Element>(x: &Tensor<T>, axes: &[isize], keepdim: bool) -> Result<Tensor<T>> {
    let axes = resolve_axes("sum", axes, x.shape())?;
    let (_, data) = sum_keepdim(x, &axes);
    Tensor::from_vec(&reduced_shape(x.shape(), &axes, keepdim), data)
}

/// Backward of [`sum`]: `d_x = broadcast(d_out)` back to `x_shape` (every
/// summed element receives the gradient of its sum). Returns `d_x`.
pub fn sum_backward<T: Element>(
    x_shape: &[usize],
    axes: &[isize],
    keepdim: bool,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    spread_back("sum_backward", x_shape, axes, keepdim, d_out, T::one())
}

/// Broadcasts `d_out` (a reduction's output gradient) over the reduced axes of
/// `x_shape`, times `scale`.
fn spread_back<T: Element>(
    op: &'static str,
    x_shape: &[usize],
    axes: &[isize],
    keepdim: bool,
    d_out: &Tensor<T>,
    scale: T,
) -> Result<Tensor<T>> {
    let axes = resolve_axes(op, axes, x_shape)?;
    let expected = reduced_shape(x_shape, &axes, keepdim);
    if d_out.shape() != expected.as_slice() {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.shape().to_vec(),
            rhs: expected,
            expected: format!("d_out in the reduced shape of x {x_shape:?}"),
        });
    }
    let kept = reduced_shape(x_shape, &axes, true);
    let mut data = strided_copy(d_out.data(), x_shape, &broadcast_strides(&kept, x_shape));
    if scale != T::one() {
        fill_chunks(&mut data, 1, |_, chunk| {
            chunk.iter_mut().for_each(|v| *v *= scale)
        });
    }
    Tensor::from_vec(x_shape, data)
}

/// Number of elements folded into each output of a reduction over `axes`.
fn reduced_count(shape: &[usize], axes: &[usize]) -> usize {
    axes.iter().map(|&a| shape[a]).product()
}

/// Mean over `axes` (empty = all axes): `y = (1/n) Σ_{axes} x`, `n` the number
/// of elements reduced into each output.
///
/// PyTorch: `torch.mean(x, dim=axes, keepdim=keepdim)`. An empty reduction
/// gives NaN, as in PyTorch.
pub fn mean<T: Element>(x: &Tensor<T>, axes: &[isize], keepdim: bool) -> Result<Tensor<T>> {
    let axes = resolve_axes("mean", axes, x.shape())?;
    let scale = T::one() / T::of(reduced_count(x.shape(), &axes) as f64);
    let (_, mut data) = sum_keepdim(x, &axes);
    data.iter_mut().for_each(|v| *v *= scale);
    Tensor::from_vec(&reduced_shape(x.shape(), &axes, keepdim), data)
}

/// Backward of [`mean`]: `d_x = broadcast(d_out) / n`. Returns `d_x`.
pub fn mean_backward<T: Element>(
    x_shape: &[usize],
    axes: &[isize],
    keepdim: bool,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let resolved = resolve_axes("mean_backward", axes, x_shape)?;
    let scale = T::one() / T::of(reduced_count(x_shape, &resolved) as f64);
    spread_back("mean_backward", x_shape, axes, keepdim, d_out, scale)
}

/// `v > best`, where NaN counts as larger than everything (PyTorch's `max`
/// propagates NaN) and the first NaN stays.
fn beats<T: Element>(v: T, best: T) -> bool {
    v > best || (v.is_nan() && !best.is_nan())
}

/// Checks the axis of `max`/`argmax` and returns its blocks.
fn max_blocks(op: &'static str, shape: &[usize], axis: isize) -> Result<(usize, AxisBlocks)> {
    let axis = normalize_axis(op, axis, shape)?;
    if shape[axis] == 0 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("cannot take the maximum over empty axis {axis} of shape {shape:?}"),
        });
    }
    Ok((axis, AxisBlocks::around(shape, axis, axis)))
}

/// Index of the first maximum along the middle block, `[outer, inner]`.
fn argmax_blocks<T: Element>(x: &[T], blocks: AxisBlocks) -> Vec<usize> {
    let AxisBlocks { outer, len, inner } = blocks;
    let mut out = vec![0usize; outer * inner];
    if inner == 1 {
        fill_chunks(&mut out, len, |start, chunk| {
            let rows = x[start * len..(start + chunk.len()) * len].chunks_exact(len);
            for (index, row) in chunk.iter_mut().zip(rows) {
                let mut best = row[0];
                for (a, &v) in row.iter().enumerate().skip(1) {
                    if beats(v, best) {
                        best = v;
                        *index = a;
                    }
                }
            }
        });
        return out;
    }
    for_each_reduced_segment(&mut out, blocks, |o, i0, segment| {
        let n = segment.len();
        let first = o * len * inner + i0;
        let mut best = x[first..first + n].to_vec();
        for a in 1..len {
            let start = (o * len + a) * inner + i0;
            for ((index, b), &v) in segment.iter_mut().zip(&mut best).zip(&x[start..start + n]) {
                if beats(v, *b) {
                    *b = v;
                    *index = a;
                }
            }
        }
    });
    out
}

/// Maximum along `axis` with its position: `(values, argmax)`, where
/// `values[o, i] = x[o, argmax[o, i], i]` and `argmax` is the *first* maximum
/// on ties (NaN counts as the maximum).
///
/// PyTorch: `torch.max(x, dim=axis, keepdim=keepdim)` → `(values, indices)`.
/// An empty axis is an error.
pub fn max<T: Element>(x: &Tensor<T>, axis: isize, keepdim: bool) -> Result<(Tensor<T>, Indices)> {
    let argmax = argmax(x, axis, keepdim)?;
    let (_, AxisBlocks { len, inner, .. }) = max_blocks("max", x.shape(), axis)?;
    let src = x.data();
    let mut values = vec![T::zero(); argmax.data().len()];
    fill_chunks(&mut values, 1, |start, chunk| {
        for (j, v) in chunk.iter_mut().enumerate() {
            let flat = start + j;
            let (o, i) = (flat / inner, flat % inner);
            *v = src[(o * len + argmax.data()[flat]) * inner + i];
        }
    });
    Ok((Tensor::from_vec(argmax.shape(), values)?, argmax))
}

/// Backward of [`max`]: the gradient flows only to the selected element,
/// `d_x[o, argmax[o, i], i] = d_out[o, i]`, zero elsewhere. Returns `d_x`.
pub fn max_backward<T: Element>(
    x_shape: &[usize],
    axis: isize,
    keepdim: bool,
    argmax: &Indices,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    const OP: &str = "max_backward";
    let (axis_index, AxisBlocks { len, inner, .. }) = max_blocks(OP, x_shape, axis)?;
    let expected = reduced_shape(x_shape, &[axis_index], keepdim);
    for shape in [d_out.shape(), argmax.shape()] {
        if shape != expected.as_slice() {
            return Err(TensorError::ShapeMismatch {
                op: OP,
                lhs: shape.to_vec(),
                rhs: expected,
                expected: format!("d_out and argmax in the reduced shape of x {x_shape:?}"),
            });
        }
    }
    if let Some(&bad) = argmax.data().iter().find(|&&a| a >= len) {
        return Err(TensorError::IndexOutOfRange {
            op: OP,
            index: bad as i64,
            axis_len: len,
        });
    }
    let mut d_x = vec![T::zero(); numel(x_shape)];
    for (flat, (&a, &g)) in argmax.data().iter().zip(d_out.data()).enumerate() {
        let (o, i) = (flat / inner, flat % inner);
        d_x[(o * len + a) * inner + i] = g;
    }
    Tensor::from_vec(x_shape, d_x)
}

/// Position of the first maximum along `axis` (NaN counts as the maximum).
///
/// PyTorch: `torch.argmax(x, dim=axis, keepdim=keepdim)` (PyTorch also
/// returns the first maximum on ties).
pub fn argmax<T: Element>(x: &Tensor<T>, axis: isize, keepdim: bool) -> Result<Indices> {
    let (axis, blocks) = max_blocks("argmax", x.shape(), axis)?;
    let shape = reduced_shape(x.shape(), &[axis], keepdim);
    Indices::from_vec(&shape, argmax_blocks(x.data(), blocks))
}

/// Sum of every element (a rank-0 tensor's value): `sum(x, &[], false)`.
pub fn sum_all<T: Element>(x: &Tensor<T>) -> T {
    let (_, data) = sum_keepdim(x, &(0..x.rank()).collect::<Vec<_>>());
    data[0]
}

/// Naive twin of [`sum`] (keepdim shape): one multi-index per element.
pub fn naive_sum<T: Element>(x: &Tensor<T>, axes: &[usize]) -> Tensor<T> {
    let shape = x.shape();
    let out_shape: Vec<usize> = (0..shape.len())
        .map(|d| if axes.contains(&d) { 1 } else { shape[d] })
        .collect();
    let out_strides = crate::shape::strides(&out_shape);
    let mut out = Tensor::zeros(&out_shape);
    for (flat, &v) in x.data().iter().enumerate() {
        let mut rest = flat;
        let mut target = 0;
        for d in (0..shape.len()).rev() {
            let coord = rest % shape[d];
            rest /= shape[d];
            if !axes.contains(&d) {
                target += coord * out_strides[d];
            }
        }
        out.data_mut()[target] += v;
    }
    out
}

/// Naive twin of [`argmax`] (keepdim shape): a multi-index per element.
pub fn naive_argmax<T: Element>(x: &Tensor<T>, axis: usize) -> Vec<usize> {
    let shape = x.shape();
    let strides = crate::shape::strides(shape);
    let out_count = numel(shape) / shape[axis];
    let mut out = Vec::with_capacity(out_count);
    for flat in 0..numel(shape) {
        let coord = (flat / strides[axis]) % shape[axis];
        if coord > 0 {
            continue;
        }
        let mut best = (0, x.data()[flat]);
        for a in 1..shape[axis] {
            let v = x.data()[flat + a * strides[axis]];
            if beats(v, best.1) {
                best = (a, v);
            }
        }
        out.push(best.0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    #[test]
    fn sum_and_mean_forward_by_hand() {
        // [[1, 2, 3], [4, 5, 6]]
        let x = t64(&[2, 3], &[1., 2., 3., 4., 5., 6.]);
        assert_eq!(sum(&x, &[0], false).unwrap(), t64(&[3], &[5., 7., 9.]));
        assert_eq!(sum(&x, &[1], true).unwrap(), t64(&[2, 1], &[6., 15.]));
        assert_eq!(sum(&x, &[-1], false).unwrap(), t64(&[2], &[6., 15.]));
        assert_eq!(sum(&x, &[], false).unwrap(), Tensor::scalar(21.));
        assert_eq!(sum(&x, &[0, 1], true).unwrap(), t64(&[1, 1], &[21.]));
        assert_eq!(mean(&x, &[0], false).unwrap(), t64(&[3], &[2.5, 3.5, 4.5]));
        assert_eq!(mean(&x, &[], true).unwrap(), t64(&[1, 1], &[3.5]));
        assert_eq!(sum_all(&x), 21.0);
    }

    #[test]
    fn sum_matches_naive_over_inner_outer_and_split_axes() {
        let x = random(&[3, 4, 5, 6], 1, -1.0, 1.0);
        for axes in [
            vec![0],
            vec![1],
            vec![3],
            vec![0, 1],
            vec![1, 2],
            vec![0, 2],
            vec![1, 3],
            vec![0, 1, 2, 3],
        ] {
            let signed: Vec<isize> = axes.iter().map(|&a| a as isize).collect();
            let want = naive_sum(&x, &axes);
            assert_close(&sum(&x, &signed, true).unwrap(), &want, 1e-12);
            let dropped = sum(&x, &signed, false).unwrap();
            let expected_shape = reduced_shape(x.shape(), &axes, false);
            assert_eq!(dropped.shape(), expected_shape.as_slice());
            assert_eq!(dropped.data(), sum(&x, &signed, true).unwrap().data());
        }
    }

    #[test]
    fn large_reductions_take_the_parallel_path_and_agree() {
        // 2·40000 elements: parallel for inner, outer and full reductions.
        let x = random(&[2, 200, 200], 2, -1.0, 1.0).cast::<f32>();
        for axes in [vec![0], vec![1], vec![2], vec![0, 1, 2]] {
            let signed: Vec<isize> = axes.iter().map(|&a| a as isize).collect();
            let want = naive_sum(&x.cast::<f64>(), &axes).cast::<f32>();
            assert_close(&sum(&x, &signed, true).unwrap(), &want, 1e-3);
        }
        let big = random(&[1, 300, 150], 3, -1.0, 1.0);
        for axis in 0..3 {
            let got = argmax(&big, axis as isize, true).unwrap();
            assert_eq!(got.data(), naive_argmax(&big, axis).as_slice());
        }
    }

    #[test]
    fn sum_and_mean_backward_match_finite_differences() {
        let x = random(&[2, 3, 4], 4, -1.0, 1.0);
        for (axes, keepdim) in [
            (vec![0], false),
            (vec![1], true),
            (vec![2], false),
            (vec![0, 2], true),
            (vec![], false),
        ] {
            check_gradient(
                "sum",
                &x,
                |x| sum(x, &axes, keepdim).unwrap(),
                |d| sum_backward(x.shape(), &axes, keepdim, d).unwrap(),
            );
            check_gradient(
                "mean",
                &x,
                |x| mean(x, &axes, keepdim).unwrap(),
                |d| mean_backward(x.shape(), &axes, keepdim, d).unwrap(),
            );
        }
    }

    #[test]
    fn max_and_argmax_take_the_first_maximum_on_ties() {
        // [[1, 3, 3], [7, 2, 7]]
        let x = t64(&[2, 3], &[1., 3., 3., 7., 2., 7.]);
        let (values, index) = max(&x, 1, false).unwrap();
        assert_eq!(values, t64(&[2], &[3., 7.]));
        assert_eq!(index.data(), &[1, 0]);
        let (values, index) = max(&x, 0, true).unwrap();
        assert_eq!(values, t64(&[1, 3], &[7., 3., 7.]));
        assert_eq!(index.data(), &[1, 0, 1]);
        assert_eq!(index.shape(), &[1, 3]);
        assert_eq!(argmax(&x, -1, false).unwrap().data(), &[1, 0]);
        let nan = t64(&[3], &[1., f64::NAN, 2.]);
        assert_eq!(argmax(&nan, 0, false).unwrap().data(), &[1]);
    }

    #[test]
    fn max_backward_matches_finite_differences() {
        // Distinct values, well apart, so a small step never changes the argmax.
        let x = Tensor::from_fn(&[3, 4, 2], |i| ((i * 7) % 24) as f64 * 0.1);
        for axis in [0isize, 1, 2] {
            for keepdim in [false, true] {
                let (_, index) = max(&x, axis, keepdim).unwrap();
                check_gradient(
                    "max",
                    &x,
                    |x| max(x, axis, keepdim).unwrap().0,
                    |d| max_backward(x.shape(), axis, keepdim, &index, d).unwrap(),
                );
            }
        }
    }

    #[test]
    fn bad_axes_and_shapes_are_errors() {
        let x = random(&[2, 3], 5, -1.0, 1.0);
        assert!(matches!(
            sum(&x, &[2], false),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(matches!(
            sum(&x, &[-3], false),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(matches!(
            sum(&x, &[1, -1], false),
            Err(TensorError::InvalidArgument { .. })
        ));
        assert!(matches!(
            max(&x, 2, false),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(argmax(&Tensor::<f64>::zeros(&[2, 0]), 1, false).is_err());
        let wrong = Tensor::<f64>::zeros(&[3]);
        assert!(matches!(
            sum_backward(&[2, 3], &[1], false, &wrong),
            Err(TensorError::ShapeMismatch { .. })
        ));
        let index = Indices::from_vec(&[2], vec![0, 3]).unwrap();
        assert!(matches!(
            max_backward(&[2, 3], 1, false, &index, &Tensor::<f64>::zeros(&[2])),
            Err(TensorError::IndexOutOfRange { .. })
        ));
    }
}
