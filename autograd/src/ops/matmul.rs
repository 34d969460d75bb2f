//! Matrix products: `matmul` (`[M,K]·[K,N]`) and `bmm` (`[B,M,K]·[B,K,N]`).
//!
//! Backward: `d_a = d_out · bᵀ`, `d_b = aᵀ · d_out` (per batch for `bmm`).
//! Each operand is saved only if the *other* one needs a gradient.

use crate::backward::InputGrads;
use crate::error::Result;
use crate::op::{Input, Op};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::{layout, matmul as kernel};
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Matrix product `self · other`, `[M,K]·[K,N] → [M,N]`.
    /// PyTorch: `torch.mm(a, b)` (`a @ b` for 2-D operands).
    pub fn matmul(&self, other: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("matmul", &[self, other])?;
        let out = Rc::new(ctx.check(kernel::matmul(self.value(), other.value()))?);
        let (a, b) = (ctx.id(0), ctx.id(1));
        Ok(ctx.finish(out, || Op::Matmul {
            a,
            b,
            a_value: b.map(|_| self.shared_value().clone()),
            b_value: a.map(|_| other.shared_value().clone()),
        }))
    }

    /// Batched matrix product, `[B,M,K]·[B,K,N] → [B,M,N]`. PyTorch: `torch.bmm(a, b)`.
    pub fn bmm(&self, other: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("bmm", &[self, other])?;
        let out = Rc::new(ctx.check(kernel::bmm(self.value(), other.value()))?);
        let (a, b) = (ctx.id(0), ctx.id(1));
        Ok(ctx.finish(out, || Op::Bmm {
            a,
            b,
            a_value: b.map(|_| self.shared_value().clone()),
            b_value: a.map(|_| other.shared_value().clone()),
        }))
    }
}

/// The last two axes swapped (`[.., M, K] → [.., K, M]`).
fn transpose_last<T: Element>(x: &Tensor<T>) -> tensor::Result<Tensor<T>> {
    let rank = x.rank();
    let mut perm: Vec<usize> = (0..rank).collect();
    perm.swap(rank - 2, rank - 1);
    layout::permute(x, &perm)
}

/// A fused backward kernel: `(a, b, d_out) → (d_a, d_b)`.
type ProductBackward<T> =
    fn(&Tensor<T>, &Tensor<T>, &Tensor<T>) -> tensor::Result<(Tensor<T>, Tensor<T>)>;

/// Shared by `matmul` and `bmm`: both gradients through the fused backward
/// kernel when both are needed, otherwise only the one that is.
fn product_vjp<T: Element>(
    a: Input,
    b: Input,
    a_value: Option<Rc<Tensor<T>>>,
    b_value: Option<Rc<Tensor<T>>>,
    d_out: Tensor<T>,
    product: fn(&Tensor<T>, &Tensor<T>) -> tensor::Result<Tensor<T>>,
    backward: ProductBackward<T>,
) -> tensor::Result<InputGrads<T>> {
    match (a, b, a_value, b_value) {
        (Some(a), Some(b), Some(a_value), Some(b_value)) => {
            let (d_a, d_b) = backward(&a_value, &b_value, &d_out)?;
            Ok(vec![(a, d_a), (b, d_b)])
        }
        (Some(a), _, _, Some(b_value)) => {
            Ok(vec![(a, product(&d_out, &transpose_last(&b_value)?)?)])
        }
        (_, Some(b), Some(a_value), _) => {
            Ok(vec![(b, product(&transpose_last(&a_value)?, &d_out)?)])
        }
        _ => Ok(Vec::new()),
    }
}

pub(crate) fn matmul_vjp<T: Element>(
    a: Input,
    b: Input,
    a_value: Option<Rc<Tensor<T>>>,
    b_value: Option<Rc<Tensor<T>>>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    product_vjp(
        a,
        b,
        a_value,
        b_value,
        d_out,
        kernel::matmul,
        kernel::matmul_backward,
    )
}

pub(crate) fn bmm_vjp<T: Element>(
    a: Input,
    b: Input,
    a_value: Option<Rc<Tensor<T>>>,
    b_value: Option<Rc<Tensor<T>>>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    product_vjp(
        a,
        b,
        a_value,
        b_value,
        d_out,
        kernel::bmm,
        kernel::bmm_backward,
    )
}
