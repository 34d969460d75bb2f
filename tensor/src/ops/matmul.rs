//! Matrix products: `matmul` (2-D) and `bmm` (batched), with backward.
//!
//! Every product goes through `T::gemm` (matrixmultiply's packed, blocked
//! sgemm/dgemm). The backward reads the transposed operands through swapped
//! strides, so no transposed copy is ever made.

use crate::error::{Result, TensorError};
use crate::ops::strided::PARALLEL_MIN_WORK;
use crate::{Element, Tensor};
use rayon::prelude::*;

/// A matrix operand: a row-major buffer read as `rows × cols` through
/// `(row_stride, col_stride)`; swapping the strides reads its transpose.
#[derive(Clone, Copy)]
struct MatrixRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T> MatrixRef<'a, T> {
    /// A row-major `rows × cols` matrix.
    fn new(data: &'a [T], rows: usize, cols: usize) -> Self {
        MatrixRef {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The same buffer read as the transpose (`cols × rows`).
    fn t(self) -> Self {
        MatrixRef {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }

    /// `true` if every element the strides reach lies inside `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
                < self.data.len()
    }
}

/// `c = a · b` with `c` row-major `a.rows × b.cols`, overwritten.
fn gemm_into<T: Element>(a: MatrixRef<T>, b: MatrixRef<T>, c: &mut [T]) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    // Internal invariants: the callers derive every extent from checked shapes.
    assert!(b.rows == k && c.len() == m * n && a.in_bounds() && b.in_bounds());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        c.fill(T::zero());
        return;
    }
    // SAFETY: `in_bounds` and `c.len() == m·n` guarantee that every element
    // the strides address lies inside its slice; `c` is a unique borrow, so it
    // aliases neither `a` nor `b`. β = 0 means `c`'s old contents are not read.
    unsafe {
        T::gemm(
            m,
            k,
            n,
            T::one(),
            a.data.as_ptr(),
            a.row_stride as isize,
            a.col_stride as isize,
            b.data.as_ptr(),
            b.row_stride as isize,
            b.col_stride as isize,
            T::zero(),
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// Checks rank 2 (or 3 for `bmm`) and returns the shape.
fn check_rank<'t>(op: &'static str, t: &'t [usize], rank: usize) -> Result<&'t [usize]> {
    if t.len() != rank {
        return Err(TensorError::BadRank {
            op,
            shape: t.to_vec(),
            expected: format!("a rank-{rank} tensor"),
        });
    }
    Ok(t)
}

/// `(M, K, N)` of `a [M, K] · b [K, N]`, checked.
fn matmul_dims(op: &'static str, a: &[usize], b: &[usize]) -> Result<(usize, usize, usize)> {
    check_rank(op, a, 2)?;
    check_rank(op, b, 2)?;
    if a[1] != b[0] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: a.to_vec(),
            rhs: b.to_vec(),
            expected: "lhs[1] == rhs[0]".into(),
        });
    }
    Ok((a[0], a[1], b[1]))
}

/// Errors unless `d_out` has the forward output's shape.
fn check_d_out(op: &'static str, d_out: &[usize], expected: &[usize]) -> Result<()> {
    if d_out != expected {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: expected.to_vec(),
            expected: "d_out in the product's shape".into(),
        });
    }
    Ok(())
}

/// Matrix product `c[m, n] = Σ_k a[m, k] · b[k, n]`.
///
/// Shapes: `a [M, K]`, `b [K, N]` → `c [M, N]`. PyTorch: `torch.mm(a, b)`
/// (`torch.matmul` restricted to 2-D operands; no broadcasting).
pub fn matmul<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let (m, k, n) = matmul_dims("matmul", a.shape(), b.shape())?;
    let mut c = vec![T::zero(); m * n];
    gemm_into(
        MatrixRef::new(a.data(), m, k),
        MatrixRef::new(b.data(), k, n),
        &mut c,
    );
    Tensor::from_vec(&[m, n], c)
}

/// Backward of [`matmul`]: `d_a = d_out · bᵀ [M, K]`, `d_b = aᵀ · d_out [K, N]`
/// (transposes read through strides). Returns `(d_a, d_b)`.
pub fn matmul_backward<T: Element>(
    a: &Tensor<T>,
    b: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let (m, k, n) = matmul_dims("matmul_backward", a.shape(), b.shape())?;
    check_d_out("matmul_backward", d_out.shape(), &[m, n])?;
    let g = MatrixRef::new(d_out.data(), m, n);
    let mut d_a = vec![T::zero(); m * k];
    gemm_into(g, MatrixRef::new(b.data(), k, n).t(), &mut d_a);
    let mut d_b = vec![T::zero(); k * n];
    gemm_into(MatrixRef::new(a.data(), m, k).t(), g, &mut d_b);
    Ok((
        Tensor::from_vec(&[m, k], d_a)?,
        Tensor::from_vec(&[k, n], d_b)?,
    ))
}

/// `(B, M, K, N)` of `a [B, M, K] · b [B, K, N]`, checked.
fn bmm_dims(op: &'static str, a: &[usize], b: &[usize]) -> Result<[usize; 4]> {
    check_rank(op, a, 3)?;
    check_rank(op, b, 3)?;
    if a[0] != b[0] || a[2] != b[1] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: a.to_vec(),
            rhs: b.to_vec(),
            expected: "lhs[0] == rhs[0] and lhs[2] == rhs[1]".into(),
        });
    }
    Ok([a[0], a[1], a[2], b[2]])
}

/// Runs `product(batch, c_batch)` for every batch slice of `c` (`c_len`
/// elements each), in parallel over the batch when the work is large.
///
/// Each task calls gemm on its own slice; matrixmultiply may still thread
/// inside a large product (its `MATMUL_NUM_THREADS`).
fn for_each_batch<T: Element>(
    c: &mut [T],
    c_len: usize,
    flops_per_batch: usize,
    product: impl Fn(usize, &mut [T]) + Sync + Send,
) {
    if c_len == 0 {
        return;
    }
    let batches = c.len() / c_len;
    if batches > 1 && batches.saturating_mul(flops_per_batch) >= PARALLEL_MIN_WORK {
        c.par_chunks_mut(c_len)
            .enumerate()
            .for_each(|(i, slice)| product(i, slice));
    } else {
        c.chunks_mut(c_len)
            .enumerate()
            .for_each(|(i, slice)| product(i, slice));
    }
}

/// Batched matrix product `c[β, m, n] = Σ_k a[β, m, k] · b[β, k, n]`.
///
/// Shapes: `a [B, M, K]`, `b [B, K, N]` → `c [B, M, N]`. PyTorch:
/// `torch.bmm(a, b)` (no broadcasting of the batch axis).
pub fn bmm<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let [batch, m, k, n] = bmm_dims("bmm", a.shape(), b.shape())?;
    let mut c = vec![T::zero(); batch * m * n];
    for_each_batch(&mut c, m * n, m * k * n, |i, c_i| {
        let a_i = MatrixRef::new(&a.data()[i * m * k..(i + 1) * m * k], m, k);
        let b_i = MatrixRef::new(&b.data()[i * k * n..(i + 1) * k * n], k, n);
        gemm_into(a_i, b_i, c_i);
    });
    Tensor::from_vec(&[batch, m, n], c)
}

/// Backward of [`bmm`], per batch: `d_a = d_out · bᵀ [B, M, K]`,
/// `d_b = aᵀ · d_out [B, K, N]`. Returns `(d_a, d_b)`.
pub fn bmm_backward<T: Element>(
    a: &Tensor<T>,
    b: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let [batch, m, k, n] = bmm_dims("bmm_backward", a.shape(), b.shape())?;
    check_d_out("bmm_backward", d_out.shape(), &[batch, m, n])?;
    let g = |i: usize| MatrixRef::new(&d_out.data()[i * m * n..(i + 1) * m * n], m, n);
    let mut d_a = vec![T::zero(); batch * m * k];
    for_each_batch(&mut d_a, m * k, m * k * n, |i, d_a_i| {
        let b_i = MatrixRef::new(&b.data()[i * k * n..(i + 1) * k * n], k, n);
        gemm_into(g(i), b_i.t(), d_a_i);
    });
    let mut d_b = vec![T::zero(); batch * k * n];
    for_each_batch(&mut d_b, k * n, m * k * n, |i, d_b_i| {
        let a_i = MatrixRef::new(&a.data()[i * m * k..(i + 1) * m * k], m, k);
        gemm_into(a_i.t(), g(i), d_b_i);
    });
    Ok((
        Tensor::from_vec(&[batch, m, k], d_a)?,
        Tensor::from_vec(&[batch, k, n], d_b)?,
    ))
}

/// Naive twin of [`matmul`]: the triple loop, accumulating in `f64`.
pub fn naive_matmul<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let (m, k, n) = matmul_dims("naive_matmul", a.shape(), b.shape())?;
    Ok(Tensor::from_fn(&[m, n], |flat| {
        let (row, col) = (flat / n, flat % n);
        let dot: f64 = (0..k)
            .map(|p| a.data()[row * k + p].as_f64() * b.data()[p * n + col].as_f64())
            .sum();
        T::of(dot)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    #[test]
    fn matmul_forward_by_hand() {
        // [[1, 2, 3], [4, 5, 6]] · [[7, 8], [9, 10], [11, 12]] = [[58, 64], [139, 154]]
        let a = t64(&[2, 3], &[1., 2., 3., 4., 5., 6.]);
        let b = t64(&[3, 2], &[7., 8., 9., 10., 11., 12.]);
        assert_eq!(
            matmul(&a, &b).unwrap(),
            t64(&[2, 2], &[58., 64., 139., 154.])
        );
        let f32_product = matmul(&a.cast::<f32>(), &b.cast::<f32>()).unwrap();
        assert_eq!(f32_product.data(), &[58., 64., 139., 154.]);
    }

    #[test]
    fn matmul_matches_naive_on_odd_sizes() {
        for (i, &(m, k, n)) in [
            (1, 1, 1),
            (1, 7, 1),
            (3, 1, 5),
            (17, 5, 33),
            (13, 29, 7),
            (0, 3, 2),
            (2, 0, 3),
        ]
        .iter()
        .enumerate()
        {
            let a = random(&[m, k], i as u64, -1.0, 1.0);
            let b = random(&[k, n], 50 + i as u64, -1.0, 1.0);
            assert_close(
                &matmul(&a, &b).unwrap(),
                &naive_matmul(&a, &b).unwrap(),
                1e-12,
            );
            let (a32, b32) = (a.cast::<f32>(), b.cast::<f32>());
            assert_close(
                &matmul(&a32, &b32).unwrap(),
                &naive_matmul(&a32, &b32).unwrap(),
                1e-5,
            );
        }
    }

    #[test]
    fn matmul_backward_matches_finite_differences() {
        let a = random(&[3, 4], 1, -1.0, 1.0);
        let b = random(&[4, 5], 2, -1.0, 1.0);
        check_gradient(
            "matmul d_a",
            &a,
            |a| matmul(a, &b).unwrap(),
            |d| matmul_backward(&a, &b, d).unwrap().0,
        );
        check_gradient(
            "matmul d_b",
            &b,
            |b| matmul(&a, b).unwrap(),
            |d| matmul_backward(&a, &b, d).unwrap().1,
        );
    }

    #[test]
    fn bmm_matches_per_batch_matmul_and_its_backward() {
        // 6 batches of 20×30·30×25: large enough for the parallel path.
        let a = random(&[6, 20, 30], 3, -1.0, 1.0);
        let b = random(&[6, 30, 25], 4, -1.0, 1.0);
        let c = bmm(&a, &b).unwrap();
        for i in 0..6 {
            let a_i =
                Tensor::from_vec(&[20, 30], a.data()[i * 600..(i + 1) * 600].to_vec()).unwrap();
            let b_i =
                Tensor::from_vec(&[30, 25], b.data()[i * 750..(i + 1) * 750].to_vec()).unwrap();
            let c_i =
                Tensor::from_vec(&[20, 25], c.data()[i * 500..(i + 1) * 500].to_vec()).unwrap();
            assert_close(&c_i, &naive_matmul(&a_i, &b_i).unwrap(), 1e-12);
        }
        let a = random(&[2, 3, 4], 5, -1.0, 1.0);
        let b = random(&[2, 4, 3], 6, -1.0, 1.0);
        check_gradient(
            "bmm d_a",
            &a,
            |a| bmm(a, &b).unwrap(),
            |d| bmm_backward(&a, &b, d).unwrap().0,
        );
        check_gradient(
            "bmm d_b",
            &b,
            |b| bmm(&a, b).unwrap(),
            |d| bmm_backward(&a, &b, d).unwrap().1,
        );
    }

    #[test]
    fn bad_shapes_are_errors() {
        let a = Tensor::<f64>::zeros(&[2, 3]);
        assert!(matches!(
            matmul(&a, &a),
            Err(TensorError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            matmul(&a, &Tensor::zeros(&[3])),
            Err(TensorError::BadRank { .. })
        ));
        let b = Tensor::<f64>::zeros(&[3, 4]);
        assert!(matmul_backward(&a, &b, &Tensor::zeros(&[4, 2])).is_err());
        let x = Tensor::<f64>::zeros(&[2, 3, 4]);
        assert!(bmm(&x, &Tensor::zeros(&[3, 4, 5])).is_err());
        assert!(bmm(&x, &Tensor::zeros(&[2, 3, 5])).is_err());
        assert!(bmm(&a, &a).is_err());
        assert!(bmm_backward(&x, &Tensor::zeros(&[2, 4, 5]), &Tensor::zeros(&[2, 3, 4])).is_err());
    }
}
