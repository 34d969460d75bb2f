//! Layout ops: `reshape`, `permute`, `concat`, `narrow`, `repeat`. None saves a
//! tensor: each backward needs only shapes and arguments.

use crate::error::Result;
use crate::op::{Backward, Grads, Input};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::layout as kernel;
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// The same elements under `shape` (same count). Copies the buffer,
    /// because the value may be shared with the tape. PyTorch: `x.reshape(shape)`.
    pub fn reshape(&self, shape: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("reshape", &[self])?;
        let out = Rc::new(ctx.check(self.value().clone().reshape(shape))?);
        Ok(ctx.finish(out, || Reshape {
            x_shape: self.shape().to_vec(),
        }))
    }

    /// [`reshape`](Var::reshape) that moves the buffer instead of copying it
    /// when this `Var` holds the only reference to its value (always under
    /// `no_grad` unless cloned; when recording, unless a node saved it).
    pub fn into_reshape(self, shape: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("reshape", &[&self])?;
        let x_shape = self.shape().to_vec();
        let (value, _) = self.into_parts();
        let value = Rc::try_unwrap(value).unwrap_or_else(|shared| (*shared).clone());
        let out = Rc::new(ctx.check(value.reshape(shape))?);
        Ok(ctx.finish(out, || Reshape { x_shape }))
    }
}

/// `reshape(x, shape)` saves the input shape: `d_x = reshape(d_out,
/// x_shape)` (moves the buffer, no copy).
pub(crate) struct Reshape {
    x_shape: Vec<usize>,
}

impl<T: Element> Backward<T> for Reshape {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        Ok(vec![Some(d_out.reshape(&self.x_shape)?)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
    /// Reorders axes: output axis `i` is input axis `perm[i]`.
    /// PyTorch: `x.permute(perm)`.
    pub fn permute(&self, perm: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("permute", &[self])?;
        let out = Rc::new(ctx.check(kernel::permute(self.value(), perm))?);
        Ok(ctx.finish(out, || Permute {
            perm: perm.to_vec(),
        }))
    }
}

/// `permute(x, perm)` saves the permutation: `d_x = permute(d_out, perm⁻¹)`.
pub(crate) struct Permute {
    perm: Vec<usize>,
}

impl<T: Element> Backward<T> for Permute {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        Ok(vec![Some(kernel::permute_backward(&self.perm, &d_out)?)])
    }

    fn attributes(&self) -> String {
        format!("perm={:?}", self.perm)
    }
}

impl<T: Element> Var<T> {
    /// Joins `xs` along `axis` (all other sizes equal). PyTorch: `torch.cat(xs, dim=axis)`.
    pub fn concat(xs: &[&Var<T>], axis: isize) -> Result<Var<T>> {
        let ctx = OpCtx::new("concat", xs)?;
        let values: Vec<&Tensor<T>> = xs.iter().map(|x| x.value()).collect();
        let out = Rc::new(ctx.check(kernel::concat(&values, axis))?);
        Ok(ctx.finish(out, || Concat {
            shapes: xs.iter().map(|x| x.shape().to_vec()).collect(),
            axis,
        }))
    }
}

/// `concat(xs, axis)` saves every input's shape: `d_xs[i]` = the slice of
/// `d_out` that `xs[i]` filled.
pub(crate) struct Concat {
    shapes: Vec<Vec<usize>>,
    axis: isize,
}

impl<T: Element> Backward<T> for Concat {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let pieces = kernel::concat_backward(&self.shapes, self.axis, &d_out)?;
        Ok(pieces.into_iter().map(Some).collect())
    }

    fn attributes(&self) -> String {
        format!("axis={}", self.axis)
    }
}

impl<T: Element> Var<T> {
    /// The window `start..start + len` of `axis`. PyTorch: `torch.narrow(x, axis, start, len)`.
    pub fn narrow(&self, axis: isize, start: usize, len: usize) -> Result<Var<T>> {
        let ctx = OpCtx::new("narrow", &[self])?;
        let out = Rc::new(ctx.check(kernel::narrow(self.value(), axis, start, len))?);
        Ok(ctx.finish(out, || Narrow {
            x_shape: self.shape().to_vec(),
            axis,
            start,
            len,
        }))
    }
}

/// `narrow(x, axis, start, len)` saves the input shape and the window:
/// `d_x` = zeros with `d_out` written into the window.
pub(crate) struct Narrow {
    x_shape: Vec<usize>,
    axis: isize,
    start: usize,
    /// For the dump only (`d_out` has the window's length).
    len: usize,
}

impl<T: Element> Backward<T> for Narrow {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = kernel::narrow_backward(&self.x_shape, self.axis, self.start, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        let Narrow {
            axis, start, len, ..
        } = self;
        format!("axis={axis} start={start} len={len}")
    }
}

impl<T: Element> Var<T> {
    /// Tiles the tensor `reps[i]` times along axis `i` (`reps` may be longer
    /// than the rank, adding leading axes). PyTorch: `x.repeat(reps)`.
    pub fn repeat(&self, reps: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("repeat", &[self])?;
        let out = Rc::new(ctx.check(kernel::repeat(self.value(), reps))?);
        Ok(ctx.finish(out, || Repeat {
            x_shape: self.shape().to_vec(),
            reps: reps.to_vec(),
        }))
    }
}

/// `repeat(x, reps)` saves the input shape and the repetitions: `d_x` = the
/// sum of `d_out` over all tiles.
pub(crate) struct Repeat {
    x_shape: Vec<usize>,
    reps: Vec<usize>,
}

impl<T: Element> Backward<T> for Repeat {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = kernel::repeat_backward(&self.x_shape, &self.reps, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("reps={:?}", self.reps)
    }
}
