//! Layout ops: `reshape`, `permute`, `concat`, `narrow`, `repeat`. None saves a
//! tensor: each backward needs only shapes and arguments.

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op};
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
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Reshape {
            x,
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
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Reshape { x, x_shape }))
    }

    /// Reorders axes: output axis `i` is input axis `perm[i]`.
    /// PyTorch: `x.permute(perm)`.
    pub fn permute(&self, perm: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("permute", &[self])?;
        let out = Rc::new(ctx.check(kernel::permute(self.value(), perm))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Permute {
            x,
            perm: perm.to_vec(),
        }))
    }

    /// Joins `xs` along `axis` (all other sizes equal). PyTorch: `torch.cat(xs, dim=axis)`.
    pub fn concat(xs: &[&Var<T>], axis: isize) -> Result<Var<T>> {
        let ctx = OpCtx::new("concat", xs)?;
        let values: Vec<&Tensor<T>> = xs.iter().map(|x| x.value()).collect();
        let out = Rc::new(ctx.check(kernel::concat(&values, axis))?);
        let ids = ctx.ids().to_vec();
        Ok(ctx.finish(out, || Op::Concat {
            xs: ids,
            shapes: xs.iter().map(|x| x.shape().to_vec()).collect(),
            axis,
        }))
    }

    /// The window `start..start + len` of `axis`. PyTorch: `torch.narrow(x, axis, start, len)`.
    pub fn narrow(&self, axis: isize, start: usize, len: usize) -> Result<Var<T>> {
        let ctx = OpCtx::new("narrow", &[self])?;
        let out = Rc::new(ctx.check(kernel::narrow(self.value(), axis, start, len))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Narrow {
            x,
            x_shape: self.shape().to_vec(),
            axis,
            start,
            len,
        }))
    }

    /// Tiles the tensor `reps[i]` times along axis `i` (`reps` may be longer
    /// than the rank, adding leading axes). PyTorch: `x.repeat(reps)`.
    pub fn repeat(&self, reps: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("repeat", &[self])?;
        let out = Rc::new(ctx.check(kernel::repeat(self.value(), reps))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Repeat {
            x,
            x_shape: self.shape().to_vec(),
            reps: reps.to_vec(),
        }))
    }
}

/// `d_x = reshape(d_out, x_shape)` (moves the buffer, no copy).
pub(crate) fn reshape_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, d_out.reshape(x_shape)?))
}

/// `d_x = permute(d_out, perm⁻¹)`.
pub(crate) fn permute_vjp<T: Element>(
    x: Input,
    perm: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::permute_backward(perm, &d_out)?))
}

/// `d_xs[i]` = the slice of `d_out` that `xs[i]` filled.
pub(crate) fn concat_vjp<T: Element>(
    xs: &[Input],
    shapes: &[Vec<usize>],
    axis: isize,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let pieces = kernel::concat_backward(shapes, axis, &d_out)?;
    Ok(xs
        .iter()
        .zip(pieces)
        .filter_map(|(x, d_x)| x.map(|id| (id, d_x)))
        .collect())
}

/// `d_x` = zeros with `d_out` written into the window.
pub(crate) fn narrow_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    axis: isize,
    start: usize,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::narrow_backward(x_shape, axis, start, &d_out)?,
    ))
}

/// `d_x` = the sum of `d_out` over all tiles.
pub(crate) fn repeat_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    reps: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::repeat_backward(x_shape, reps, &d_out)?))
}
