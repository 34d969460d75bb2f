//! Reductions: `sum`, `mean` (over any set of axes) and `max` (along one axis).
//!
//! Backward: `sum` and `mean` spread `d_out` back over the reduced axes (mean
//! divides by the count) and save only the input shape; `max` routes `d_out`
//! to the first maximum of each slice and saves the argmax.

use crate::error::Result;
use crate::op::{Backward, Grads, Input};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::index::Indices;
use tensor::ops::reduce as kernel;
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Sum over `axes` (empty = every axis), dropping them unless `keepdim`.
    /// PyTorch: `torch.sum(x, dim=axes, keepdim=keepdim)`.
    pub fn sum(&self, axes: &[isize], keepdim: bool) -> Result<Var<T>> {
        self.sum_or_mean("sum", false, axes, keepdim)
    }

    /// Sum of every element, a rank-0 value. PyTorch: `x.sum()`.
    pub fn sum_all(&self) -> Result<Var<T>> {
        self.sum(&[], false)
    }

    /// Mean over `axes` (empty = every axis), dropping them unless `keepdim`.
    /// PyTorch: `torch.mean(x, dim=axes, keepdim=keepdim)`.
    pub fn mean(&self, axes: &[isize], keepdim: bool) -> Result<Var<T>> {
        self.sum_or_mean("mean", true, axes, keepdim)
    }

    /// Mean of every element, a rank-0 value. PyTorch: `x.mean()`.
    pub fn mean_all(&self) -> Result<Var<T>> {
        self.mean(&[], false)
    }

    fn sum_or_mean(
        &self,
        name: &'static str,
        mean: bool,
        axes: &[isize],
        keepdim: bool,
    ) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self])?;
        let forward = if mean { kernel::mean } else { kernel::sum };
        let out = Rc::new(ctx.check(forward(self.value(), axes, keepdim))?);
        Ok(ctx.finish(out, || Sum {
            mean,
            x_shape: self.shape().to_vec(),
            axes: axes.to_vec(),
            keepdim,
        }))
    }
}

/// `sum(x, axes, keepdim)`, or `mean` when `mean`, saves only the input
/// shape: `d_x = broadcast(d_out)` over the reduced axes, divided by the `n`
/// elements per mean for `mean`.
pub(crate) struct Sum {
    mean: bool,
    x_shape: Vec<usize>,
    axes: Vec<isize>,
    keepdim: bool,
}

impl<T: Element> Backward<T> for Sum {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let backward = if self.mean {
            kernel::mean_backward
        } else {
            kernel::sum_backward
        };
        let d_x = backward(&self.x_shape, &self.axes, self.keepdim, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("axes={:?} keepdim={}", self.axes, self.keepdim)
    }
}

impl<T: Element> Var<T> {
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
        let saved_argmax = ctx.recording().then(|| argmax.clone());
        let var = ctx.finish(Rc::new(values), || Max {
            x_shape: self.shape().to_vec(),
            axis,
            keepdim,
            argmax: saved_argmax.expect("argmax is saved when recording"),
        });
        Ok((var, argmax))
    }
}

/// `max(x, axis, keepdim)` values save the argmax: `d_x[argmax] = d_out`,
/// zero elsewhere.
pub(crate) struct Max {
    x_shape: Vec<usize>,
    axis: isize,
    keepdim: bool,
    argmax: Indices,
}

impl<T: Element> Backward<T> for Max {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x =
            kernel::max_backward(&self.x_shape, self.axis, self.keepdim, &self.argmax, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("axis={} keepdim={}", self.axis, self.keepdim)
    }
}
