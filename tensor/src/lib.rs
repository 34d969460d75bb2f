//! `tensor`: lamvs's n-dimensional array and every numeric kernel, forward and
//! backward, as plain functions. It knows nothing about graphs: the `autograd`
//! crate records which kernel ran and calls the matching backward.
//!
//! Layout: [`Tensor`] is contiguous row-major; [`Element`] is `f32` or `f64`;
//! [`ops`] holds one module per kernel family, each with its math and its
//! PyTorch equivalent in the doc comment.

pub mod element;
pub mod error;
pub mod ops;
pub mod pool;
pub mod shape;
mod tensor;

pub use element::Element;
pub use error::{Result, TensorError};
pub use tensor::Tensor;
