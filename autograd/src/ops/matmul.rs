//! Matrix products: `matmul` (`[M,K]·[K,N]`) and `bmm` (`[B,M,K]·[B,K,N]`).
//!
//! Backward: `d_a = d_out · bᵀ`, `d_b = aᵀ · d_out` (per batch for `bmm`).
//! Each operand is saved only if the *other* one needs a gradient.

use crate::error::Result;
use crate::op::{Backward, Grads, Input, Saved};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::{layout, matmul as kernel};
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Matrix product `self · other`, `[M,K]·[K,N] → [M,N]`.
    /// PyTorch: `torch.mm(a, b)` (`a @ b` for 2-D operands).
    pub fn matmul(&self, other: &Var<T>) -> Result<Var<T>> {
        self.product("matmul", false, other)
    }

    /// Batched matrix product, `[B,M,K]·[B,K,N] → [B,M,N]`. PyTorch: `torch.bmm(a, b)`.
    pub fn bmm(&self, other: &Var<T>) -> Result<Var<T>> {
        self.product("bmm", true, other)
    }

    fn product(&self, name: &'static str, batched: bool, other: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self, other])?;
        let product = if batched { kernel::bmm } else { kernel::matmul };
        let out = Rc::new(ctx.check(product(self.value(), other.value()))?);
        let (a, b) = (ctx.id(0), ctx.id(1));
        Ok(ctx.finish(out, || Matmul {
            batched,
            a_value: b.map(|_| self.shared_value().clone()),
            b_value: a.map(|_| other.shared_value().clone()),
        }))
    }
}

/// `a · b` (`bmm` when `batched`): `a_value` is saved iff `b` needs a
/// gradient, `b_value` iff `a` does. Both gradients come from the fused
/// backward kernel when both are needed, otherwise only the one that is.
pub(crate) struct Matmul<T: Element> {
    batched: bool,
    a_value: Option<Saved<T>>,
    b_value: Option<Saved<T>>,
}

impl<T: Element> Backward<T> for Matmul<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (product, backward): (Product<T>, ProductBackward<T>) = if self.batched {
            (kernel::bmm, kernel::bmm_backward)
        } else {
            (kernel::matmul, kernel::matmul_backward)
        };
        match (self.a_value, self.b_value) {
            (Some(a_value), Some(b_value)) => {
                let (d_a, d_b) = backward(&a_value, &b_value, &d_out)?;
                Ok(vec![Some(d_a), Some(d_b)])
            }
            (None, Some(b_value)) => {
                let d_a = product(&d_out, &transpose_last(&b_value)?)?;
                Ok(vec![Some(d_a), None])
            }
            (Some(a_value), None) => {
                let d_b = product(&transpose_last(&a_value)?, &d_out)?;
                Ok(vec![None, Some(d_b)])
            }
            (None, None) => Ok(Vec::new()),
        }
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

/// A product kernel: `(a, b) → a · b`.
type Product<T> = fn(&Tensor<T>, &Tensor<T>) -> tensor::Result<Tensor<T>>;

/// A fused backward kernel: `(a, b, d_out) → (d_a, d_b)`.
type ProductBackward<T> =
    fn(&Tensor<T>, &Tensor<T>, &Tensor<T>) -> tensor::Result<(Tensor<T>, Tensor<T>)>;

/// The last two axes swapped (`[.., M, K] → [.., K, M]`).
fn transpose_last<T: Element>(x: &Tensor<T>) -> tensor::Result<Tensor<T>> {
    let rank = x.rank();
    let mut perm: Vec<usize> = (0..rank).collect();
    perm.swap(rank - 2, rank - 1);
    layout::permute(x, &perm)
}
