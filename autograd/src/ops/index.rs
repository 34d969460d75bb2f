//! Integer indexing: `index_select` and `gather`. Backward scatter-adds
//! `d_out` into zeros of the input shape (repeated indices accumulate); the
//! index is saved, the input values are not.

use crate::error::Result;
use crate::op::{Backward, Grads, Input};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::index::{self as kernel, Indices};
use tensor::{Element, Tensor};

impl<T: Element> Var<T> {
    /// Slices `index[j]` of `axis`, in order: `y[.., j, ..] = x[.., index[j], ..]`
    /// (`index` 1-D, may repeat). PyTorch: `torch.index_select(x, axis, index)`.
    pub fn index_select(&self, axis: isize, index: &Indices) -> Result<Var<T>> {
        self.indexed("index_select", false, axis, index)
    }

    /// `y[i..] = x[i with i_axis replaced by index[i..]]` (`index` of the same
    /// rank as `x`). PyTorch: `torch.gather(x, axis, index)`.
    pub fn gather(&self, axis: isize, index: &Indices) -> Result<Var<T>> {
        self.indexed("gather", true, axis, index)
    }

    fn indexed(
        &self,
        name: &'static str,
        gather: bool,
        axis: isize,
        index: &Indices,
    ) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self])?;
        let forward = if gather {
            kernel::gather
        } else {
            kernel::index_select
        };
        let out = Rc::new(ctx.check(forward(self.value(), axis, index))?);
        Ok(ctx.finish(out, || Index {
            gather,
            x_shape: self.shape().to_vec(),
            axis,
            index: index.clone(),
        }))
    }
}

/// `index_select(x, axis, index)`, or `gather` when `gather`: saves the
/// input shape and the index; `d_x` scatter-adds `d_out` back.
pub(crate) struct Index {
    gather: bool,
    x_shape: Vec<usize>,
    axis: isize,
    index: Indices,
}

impl<T: Element> Backward<T> for Index {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (x_shape, axis, index) = (&self.x_shape, self.axis, &self.index);
        let d_x = if self.gather {
            kernel::gather_backward(x_shape, axis, index, &d_out)?
        } else {
            kernel::index_select_backward(x_shape, axis, index, &d_out)?
        };
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("axis={}", self.axis)
    }
}
