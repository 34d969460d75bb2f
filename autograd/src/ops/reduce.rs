//! Reductions: `sum`, `mean` (over any set of axes) and `max` (along one axis).
//!
//! Backward: `sum` and `mean` spread `d_out` back over the reduced axes (mean
//! divides by the count) and save only the input shape; `max` routes `d_out`
//! to the first maximum of each slice and saves the argmax.

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::index::Indices;
use tensor::ops::reduce as kernel;
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Sum over `axes` (empty = every axis), dropping them unless `keepdim`.
    /// PyTorch: `torch.sum(x, dim=axes, keepdim=keepdim)`.
    pub fn sum(&self, axes: &[isize], keepdim: bool) -> Result<Var<T>> {
        let ctx = OpCtx::new("sum", &[self])?;
        let out = Rc::new(ctx.check(kernel::sum(self.value(), axes, keepdim))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Sum {
            x,
            x_shape: self.shape().to_vec(),
            axes: axes.to_vec(),
            keepdim,
        }))
    }

    /// Sum of every element, a rank-0 value. PyTorch: `x.sum()`.
    pub fn sum_all(&self) -> Result<Var<T>> {
        self.sum(&[], false)
    }

    /// Mean over `axes` (empty = every axis), dropping them unless `keepdim`.
    /// PyTorch: `torch.mean(x, dim=axes, keepdim=keepdim)`.
    pub fn mean(&self, axes: &[isize], keepdim: bool) -> Result<Var<T>> {
        let ctx = OpCtx::new("mean", &[self])?;
        let out = Rc::new(ctx.check(kernel::mean(self.value(), axes, keepdim))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Mean {
            x,
            x_shape: self.shape().to_vec(),
            axes: axes.to_vec(),
            keepdim,
        }))
    }

    /// Mean of every element, a rank-0 value. PyTorch: `x.mean()`.
    pub fn mean_all(&self) -> Result<Var<T>> {
        self.mean(&[], false)
    }

    /// Maximum along `axis`; the gradient goes to the first maximum of each
    /// slice. PyTorch: `torch.max(x, dim=axis, keepdim=keepdim).values`.
    pub fn max(&self, axis: isize, keepdim: bool) -> Result<Var<T>> {
        Ok(self.max_with_argmax(axis, keepdim)?.0)
    }

    /// Maximum along `axis` and its position (first maximum on ties).
    /// PyTorch: `torch.max(x, dim=axis, keepdim=keepdim)` → `(values, indices)`.
    pub fn max_with_argmax(&self, axis: isize, keepdim: bool) -> Result<(Var<T>, Indices)> {
        let ctx = OpCtx::new("max", &[self])?;
        let (values, argmax) = ctx.check(kernel::max(self.value(), axis, keepdim))?;
        let x = ctx.id(0);
        let saved_argmax = ctx.recording().then(|| argmax.clone());
        let var = ctx.finish(Rc::new(values), || Op::Max {
            x,
            x_shape: self.shape().to_vec(),
            axis,
            keepdim,
            argmax: saved_argmax.expect("argmax is saved when recording"),
        });
        Ok((var, argmax))
    }
}

/// `d_x = broadcast(d_out)` over the summed axes.
pub(crate) fn sum_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axes: &[isize],
    keepdim: bool,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::sum_backward(x_shape, axes, keepdim, &d_out)?,
    ))
}

/// `d_x = broadcast(d_out) / n`, `n` elements per mean.
pub(crate) fn mean_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axes: &[isize],
    keepdim: bool,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::mean_backward(x_shape, axes, keepdim, &d_out)?,
    ))
}

/// `d_x[argmax] = d_out`, zero elsewhere.
pub(crate) fn max_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axis: isize,
    keepdim: bool,
    argmax: &Indices,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::max_backward(x_shape, axis, keepdim, argmax, &d_out)?,
    ))
}
