//! `softmax` and `log_softmax` along one axis.
//!
//! Backward needs only the output: with `y = softmax(x)`,
//! `d_x = y ⊙ (d_y − Σ_axis d_y ⊙ y)`; with `z = log_softmax(x)`,
//! `d_x = d_z − e^z ⊙ Σ_axis d_z`.

use crate::error::Result;
use crate::op::{Backward, Grads, Input, Saved};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::softmax as kernel;
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// `e^x / Σ_axis e^x` (max-subtracted, stable). PyTorch: `torch.softmax(x, dim=axis)`.
    pub fn softmax(&self, axis: isize) -> Result<Var<T>> {
        self.softmax_or_log("softmax", false, axis)
    }

    /// `x − log Σ_axis e^x` (stable). PyTorch: `torch.log_softmax(x, dim=axis)`.
    pub fn log_softmax(&self, axis: isize) -> Result<Var<T>> {
        self.softmax_or_log("log_softmax", true, axis)
    }

    fn softmax_or_log(&self, name: &'static str, log: bool, axis: isize) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self])?;
        let forward = if log {
            kernel::log_softmax
        } else {
            kernel::softmax
        };
        let out = Rc::new(ctx.check(forward(self.value(), axis))?);
        let saved = out.clone();
        Ok(ctx.finish(out, || Softmax {
            log,
            out: saved,
            axis,
        }))
    }
}

/// `softmax(x, axis)`, or `log_softmax` when `log`: saves the output.
pub(crate) struct Softmax<T: Element> {
    log: bool,
    out: Saved<T>,
    axis: isize,
}

impl<T: Element> Backward<T> for Softmax<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let backward = if self.log {
            kernel::log_softmax_backward
        } else {
            kernel::softmax_backward
        };
        Ok(vec![Some(backward(&self.out, self.axis, &d_out)?)])
    }

    fn attributes(&self) -> String {
        format!("axis={}", self.axis)
    }
}
