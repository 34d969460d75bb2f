//! Integer indexing: `index_select` and `gather`. Backward scatter-adds
//! `d_out` into zeros of the input shape (repeated indices accumulate); the
//! index is saved, the input values are not.

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::index::{self as kernel, Indices};
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Slices `index[j]` of `axis`, in order: `y[.., j, ..] = x[.., index[j], ..]`
    /// (`index` 1-D, may repeat). PyTorch: `torch.index_select(x, axis, index)`.
    pub fn index_select(&self, axis: isize, index: &Indices) -> Result<Var<T>> {
        let ctx = OpCtx::new("index_select", &[self])?;
        let out = Rc::new(ctx.check(kernel::index_select(self.value(), axis, index))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::IndexSelect {
            x,
            x_shape: self.shape().to_vec(),
            axis,
            index: index.clone(),
        }))
    }

    /// `y[i..] = x[i with i_axis replaced by index[i..]]` (`index` of the same
    /// rank as `x`). PyTorch: `torch.gather(x, axis, index)`.
    pub fn gather(&self, axis: isize, index: &Indices) -> Result<Var<T>> {
        let ctx = OpCtx::new("gather", &[self])?;
        let out = Rc::new(ctx.check(kernel::gather(self.value(), axis, index))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Gather {
            x,
            x_shape: self.shape().to_vec(),
            axis,
            index: index.clone(),
        }))
    }
}

pub(crate) fn index_select_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::index_select_backward(x_shape, axis, index, &d_out)?,
    ))
}

pub(crate) fn gather_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axis: isize,
    index: &Indices,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::gather_backward(x_shape, axis, index, &d_out)?,
    ))
}
