//! Kernels, one module per family. Every module holds the forward, the
//! backward next to it, and (for optimised kernels) the naive twin used as the
//! test oracle.

pub mod conv;
#[cfg(test)]
pub(crate) mod nn_test_util;
