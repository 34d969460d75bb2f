//! `softmax` and `log_softmax` along one axis.
//!
//! Backward needs only the output: with `y = softmax(x)`,
//! `d_x = y ⊙ (d_y − Σ_axis d_y ⊙ y)`; with `z = log_softmax(x)`,
//! `d_x = d_z − e^z ⊙ Σ_axis d_z`.

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::softmax as kernel;
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// `e^x / Σ_axis e^x` (max-subtracted, stable). PyTorch: `torch.softmax(x, dim=axis)`.
    pub fn softmax(&self, axis: isize) -> Result<Var<T>> {
        let ctx = OpCtx::new("softmax", &[self])?;
        let out = Rc::new(ctx.check(kernel::softmax(self.value(), axis))?);
        let (x, saved) = (ctx.id(0), out.clone());
        Ok(ctx.finish(out, || Op::Softmax {
            x,
            out: saved,
            axis,
        }))
    }

    /// `x − log Σ_axis e^x` (stable). PyTorch: `torch.log_softmax(x, dim=axis)`.
    pub fn log_softmax(&self, axis: isize) -> Result<Var<T>> {
        let ctx = OpCtx::new("log_softmax", &[self])?;
        let out = Rc::new(ctx.check(kernel::log_softmax(self.value(), axis))?);
        let (x, saved) = (ctx.id(0), out.clone());
        Ok(ctx.finish(out, || Op::LogSoftmax {
            x,
            out: saved,
            axis,
        }))
    }
}

pub(crate) fn softmax_vjp<T: Element>(
    x: Input,
    out: &Tensor<T>,
    axis: isize,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::softmax_backward(out, axis, &d_out)?))
}

pub(crate) fn log_softmax_vjp<T: Element>(
    x: Input,
    out: &Tensor<T>,
    axis: isize,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::log_softmax_backward(out, axis, &d_out)?))
}
