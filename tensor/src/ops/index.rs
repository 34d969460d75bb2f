//! Integer indexing: the [`Indices`] tensor, `index_select` and `gather`, with
//! their scatter-add backward functions.

use crate::error::{Result, TensorError};
use crate::ops::strided::{fill_chunks, fill_row_pieces, fill_rows, AxisBlocks, StridedWalk};
use crate::shape::{normalize_axis, numel, strides};
use crate::{Element, Tensor};

/// A row-major tensor of indices (argmax results, `index_select` and `gather`
/// arguments). PyTorch: an `int64` tensor; here indices are never negative.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Indices {
    shape: Vec<usize>,
    data: Vec<usize>,
}

impl Indices {
    /// Indices from a shape and a row-major buffer; the length must match.
    pub fn from_vec(shape: &[usize], data: Vec<usize>) -> Result<Self> {
        if numel(shape) != data.len() {
            return Err(TensorError::BadLength {
                op: "Indices::from_vec",
                shape: shape.to_vec(),
                len: data.len(),
            });
        }
        Ok(Indices {
            shape: shape.to_vec(),
            data,
        })
    }

    /// The shape, outermost axis first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The indices in row-major order.
    pub fn data(&self) -> &[usize] {
        &self.data
    }
}

/// Errors unless every index is below `axis_len`.
fn check_in_range(op: &'static str, index: &Indices, axis_len: usize) -> Result<()> {
    match index.data().iter().find(|&&i| i >= axis_len) {
        Some(&bad) => Err(TensorError::IndexOutOfRange {
            op,
            index: bad as i64,
            axis_len,
        }),
        None => Ok(()),
    }
}

/// Checks an `index_select` index and returns the resolved axis.
fn check_select(
    op: &'static str,
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
) -> Result<usize> {
    let axis = normalize_axis(op, axis, x_shape)?;
    if index.shape().len() != 1 {
        return Err(TensorError::BadRank {
            op,
            shape: index.shape().to_vec(),
            expected: "a 1-D index".into(),
        });
    }
    check_in_range(op, index, x_shape[axis])?;
    Ok(axis)
}

/// Picks slices along `axis`: `y[o, j, i] = x[o, index[j], i]` (`o` the axes
/// before `axis`, `i` those after).
///
/// Shapes: `x [.., N, ..]`, `index [K]` → `y [.., K, ..]`. PyTorch:
/// `torch.index_select(x, dim=axis, index=index)`. Indices may repeat.
pub fn index_select<T: Element>(x: &Tensor<T>, axis: isize, index: &Indices) -> Result<Tensor<T>> {
    let axis = check_select("index_select", x.shape(), axis, index)?;
    let AxisBlocks { len, inner, .. } = AxisBlocks::around(x.shape(), axis, axis);
    let k = index.data().len();
    let mut out_shape = x.shape().to_vec();
    out_shape[axis] = k;
    let mut out = vec![T::zero(); numel(&out_shape)];
    let src = x.data();
    fill_row_pieces(&mut out, inner, |row, col, dst| {
        let (o, j) = (row / k, row % k);
        let start = (o * len + index.data()[j]) * inner + col;
        dst.copy_from_slice(&src[start..start + dst.len()]);
    });
    Tensor::from_vec(&out_shape, out)
}

/// Backward of [`index_select`]: scatter-add, `d_x[o, index[j], i] += d_out[o, j, i]`
/// (repeated indices accumulate). Returns `d_x`.
pub fn index_select_backward<T: Element>(
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    const OP: &str = "index_select_backward";
    let axis = check_select(OP, x_shape, axis, index)?;
    let AxisBlocks { len, inner, .. } = AxisBlocks::around(x_shape, axis, axis);
    let k = index.data().len();
    let mut expected = x_shape.to_vec();
    expected[axis] = k;
    if d_out.shape() != expected.as_slice() {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            lhs: d_out.shape().to_vec(),
            rhs: expected,
            expected: format!("d_out in the index_select output shape for x {x_shape:?}"),
        });
    }
    let mut d_x = vec![T::zero(); numel(x_shape)];
    let grad = d_out.data();
    // One outer block of d_x per task: the scatter never crosses blocks.
    fill_rows(&mut d_x, len * inner, |o, block| {
        for (j, &target) in index.data().iter().enumerate() {
            let src = &grad[(o * k + j) * inner..(o * k + j + 1) * inner];
            let dst = &mut block[target * inner..(target + 1) * inner];
            for (d, &g) in dst.iter_mut().zip(src) {
                *d += g;
            }
        }
    });
    Tensor::from_vec(x_shape, d_x)
}

/// Checks a `gather` index; returns the axis and the walk over the index shape
/// that yields, per position, `x`'s offset without the gathered axis.
fn check_gather(
    op: &'static str,
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
) -> Result<(usize, StridedWalk<1>)> {
    let axis = normalize_axis(op, axis, x_shape)?;
    let fits = index.shape().len() == x_shape.len()
        && (0..x_shape.len()).all(|d| d == axis || index.shape()[d] <= x_shape[d]);
    if !fits {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: x_shape.to_vec(),
            rhs: index.shape().to_vec(),
            expected: format!("an index of the same rank, no larger than x except on axis {axis}"),
        });
    }
    check_in_range(op, index, x_shape[axis])?;
    let mut x_strides = strides(x_shape);
    x_strides[axis] = 0;
    Ok((axis, StridedWalk::new(index.shape(), [&x_strides])))
}

/// Gathers along `axis`: `y[p] = x[p with its axis coordinate replaced by index[p]]`,
/// e.g. for `axis = 1` of a 3-D tensor `y[a, b, c] = x[a, index[a, b, c], c]`.
///
/// Shapes: `index` has `x`'s rank and is no larger than `x` on every other
/// axis; `y` has `index`'s shape. PyTorch: `torch.gather(x, dim=axis,
/// index=index)` (`sparse_grad=False`).
pub fn gather<T: Element>(x: &Tensor<T>, axis: isize, index: &Indices) -> Result<Tensor<T>> {
    let (axis, walk) = check_gather("gather", x.shape(), axis, index)?;
    let axis_stride = strides(x.shape())[axis];
    let [step] = walk.inner_strides();
    let src = x.data();
    let mut out = vec![T::zero(); index.data().len()];
    fill_chunks(&mut out, 1, |start, chunk| {
        walk.for_each_run(start, start + chunk.len(), |pos, len, [base]| {
            let picks = &index.data()[pos..pos + len];
            let dst = &mut chunk[pos - start..pos - start + len];
            for (j, (d, &pick)) in dst.iter_mut().zip(picks).enumerate() {
                *d = src[base + j * step + pick * axis_stride];
            }
        });
    });
    Tensor::from_vec(index.shape(), out)
}

/// Backward of [`gather`]: scatter-add, `d_x[p with axis coordinate index[p]] +=
/// d_out[p]` (several positions may hit one element). Serial: the targets of
/// a scatter can collide. Returns `d_x`.
pub fn gather_backward<T: Element>(
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    const OP: &str = "gather_backward";
    let (axis, walk) = check_gather(OP, x_shape, axis, index)?;
    if d_out.shape() != index.shape() {
        return Err(TensorError::ShapeMismatch {
            op: OP,
            lhs: d_out.shape().to_vec(),
            rhs: index.shape().to_vec(),
            expected: "d_out in the index's shape".into(),
        });
    }
    let axis_stride = strides(x_shape)[axis];
    let [step] = walk.inner_strides();
    let mut d_x = vec![T::zero(); numel(x_shape)];
    walk.for_each_run(0, index.data().len(), |pos, len, [base]| {
        let picks = &index.data()[pos..pos + len];
        let grads = &d_out.data()[pos..pos + len];
        for (j, (&pick, &g)) in picks.iter().zip(grads).enumerate() {
            d_x[base + j * step + pick * axis_stride] += g;
        }
    });
    Tensor::from_vec(x_shape, d_x)
}

/// Naive twin of [`gather`]: a full multi-index per element.
pub fn naive_gather<T: Element>(x: &Tensor<T>, axis: usize, index: &Indices) -> Tensor<T> {
    let x_strides = strides(x.shape());
    let shape = index.shape();
    Tensor::from_fn(shape, |flat| {
        let mut rest = flat;
        let mut offset = 0;
        for d in (0..shape.len()).rev() {
            let coord = rest % shape[d];
            rest /= shape[d];
            let coord = if d == axis { index.data()[flat] } else { coord };
            offset += coord * x_strides[d];
        }
        x.data()[offset]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    fn idx(shape: &[usize], data: &[usize]) -> Indices {
        Indices::from_vec(shape, data.to_vec()).unwrap()
    }

    #[test]
    fn index_select_forward_by_hand() {
        // [[0, 1, 2], [3, 4, 5]]
        let x = t64(&[2, 3], &[0., 1., 2., 3., 4., 5.]);
        let rows = index_select(&x, 0, &idx(&[3], &[1, 1, 0])).unwrap();
        assert_eq!(rows, t64(&[3, 3], &[3., 4., 5., 3., 4., 5., 0., 1., 2.]));
        let cols = index_select(&x, -1, &idx(&[2], &[2, 0])).unwrap();
        assert_eq!(cols, t64(&[2, 2], &[2., 0., 5., 3.]));
    }

    #[test]
    fn gather_forward_by_hand_and_against_naive() {
        // torch.gather([[1, 2], [3, 4]], 1, [[0, 0], [1, 0]]) = [[1, 1], [4, 3]]
        let x = t64(&[2, 2], &[1., 2., 3., 4.]);
        let y = gather(&x, 1, &idx(&[2, 2], &[0, 0, 1, 0])).unwrap();
        assert_eq!(y, t64(&[2, 2], &[1., 1., 4., 3.]));
        // An index smaller than x on the other axes.
        let x = random(&[3, 5, 4], 1, -1.0, 1.0);
        for axis in 0..3 {
            let mut shape = vec![2, 3, 3];
            shape[axis] = 6;
            let data = (0..numel(&shape))
                .map(|i| (i * 7 + 3) % x.shape()[axis])
                .collect();
            let index = Indices::from_vec(&shape, data).unwrap();
            let got = gather(&x, axis as isize, &index).unwrap();
            assert_close(&got, &naive_gather(&x, axis, &index), 0.0);
        }
    }

    #[test]
    fn index_backward_matches_finite_differences() {
        let x = random(&[3, 4, 2], 2, -1.0, 1.0);
        for axis in [0isize, 1, 2] {
            let n = x.shape()[axis as usize];
            let index = idx(&[5], &[n - 1, 0, n - 1, 1 % n, 0]);
            check_gradient(
                "index_select",
                &x,
                |x| index_select(x, axis, &index).unwrap(),
                |d| index_select_backward(x.shape(), axis, &index, d).unwrap(),
            );
            let mut shape = x.shape().to_vec();
            shape[axis as usize] = 3;
            let data = (0..numel(&shape)).map(|i| (i * 5 + 1) % n).collect();
            let gather_index = Indices::from_vec(&shape, data).unwrap();
            check_gradient(
                "gather",
                &x,
                |x| gather(x, axis, &gather_index).unwrap(),
                |d| gather_backward(x.shape(), axis, &gather_index, d).unwrap(),
            );
        }
    }

    #[test]
    fn large_selects_take_the_parallel_path_and_agree() {
        let x = random(&[2, 5, 8000], 4, -1.0, 1.0);
        let index = idx(&[4], &[4, 0, 4, 2]);
        let y = index_select(&x, 1, &index).unwrap();
        for o in 0..2 {
            for (j, &pick) in index.data().iter().enumerate() {
                let got = &y.data()[(o * 4 + j) * 8000..(o * 4 + j + 1) * 8000];
                assert_eq!(
                    got,
                    &x.data()[(o * 5 + pick) * 8000..(o * 5 + pick + 1) * 8000]
                );
            }
        }
        let d_x = index_select_backward(x.shape(), 1, &index, &y).unwrap();
        for o in 0..2 {
            for (a, factor) in [(0, 1.0), (1, 0.0), (2, 1.0), (3, 0.0), (4, 2.0)] {
                let row = (o * 5 + a) * 8000;
                let want: Vec<f64> = x.data()[row..row + 8000]
                    .iter()
                    .map(|v| v * factor)
                    .collect();
                assert_eq!(&d_x.data()[row..row + 8000], want.as_slice());
            }
        }
        let gather_index =
            Indices::from_vec(&[2, 3, 8000], (0..48000).map(|i| (i * 3) % 5).collect()).unwrap();
        let got = gather(&x, 1, &gather_index).unwrap();
        assert_close(&got, &naive_gather(&x, 1, &gather_index), 0.0);
    }

    #[test]
    fn bad_indices_are_errors() {
        let x = random(&[2, 3], 3, -1.0, 1.0);
        assert!(Indices::from_vec(&[2, 2], vec![0; 3]).is_err());
        assert!(matches!(
            index_select(&x, 1, &idx(&[2], &[0, 3])),
            Err(TensorError::IndexOutOfRange { index: 3, .. })
        ));
        assert!(matches!(
            index_select(&x, 2, &idx(&[1], &[0])),
            Err(TensorError::BadAxis { .. })
        ));
        assert!(matches!(
            index_select(&x, 0, &idx(&[1, 1], &[0])),
            Err(TensorError::BadRank { .. })
        ));
        assert!(matches!(
            gather(&x, 0, &idx(&[2, 4], &[0; 8])),
            Err(TensorError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            gather(&x, 0, &idx(&[2, 3], &[0, 0, 0, 0, 2, 0])),
            Err(TensorError::IndexOutOfRange { .. })
        ));
        assert!(gather_backward(
            &[2, 3],
            0,
            &idx(&[1, 3], &[0; 3]),
            &Tensor::<f64>::zeros(&[2, 3])
        )
        .is_err());
    }
}
