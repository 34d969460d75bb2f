//! Kernels, one module per family. Every module holds the forward, the
//! backward next to it, and (for optimised kernels) the naive twin used as the
//! test oracle.

pub mod batch_norm;
pub(crate) mod bilinear;
pub mod conv;
pub mod cost_volume;
pub mod elementwise;
pub mod fpn;
pub mod grid_sample;
pub mod index;
pub mod interpolate;
pub mod layout;
pub mod matmul;
#[cfg(test)]
pub(crate) mod nn_test_util;
pub(crate) mod parallel;
pub mod reduce;
pub mod simd;
pub mod softmax;
pub(crate) mod strided;
#[cfg(test)]
pub(crate) mod testing;
pub(crate) mod transpose;
