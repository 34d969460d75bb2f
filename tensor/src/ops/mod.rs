//! Kernels, one module per family. Every module holds the forward, the
//! backward next to it, and (for optimised kernels) the naive twin used as the
//! test oracle.

pub mod elementwise;
pub mod index;
pub mod reduce;
pub(crate) mod strided;
#[cfg(test)]
pub(crate) mod testing;
pub mod conv;
#[cfg(test)]
pub(crate) mod nn_test_util;
pub mod grid_sample;
pub mod layout;
pub mod matmul;
pub mod softmax;
pub mod batch_norm;
pub mod interpolate;
pub mod cost_volume;
