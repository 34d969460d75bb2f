//! Recording wrappers (methods on [`Var`](crate::Var)) next to their
//! vector-Jacobian products, one module per kernel family of `tensor::ops`.
//! Each wrapper checks its inputs through the kernel and, only if a gradient
//! must flow, records its saved state: a named struct defined right after the
//! wrapper, whose `op::Backward` impl maps `d_out` to the
//! gradients of the inputs that need one and prints the op's attributes.
//!
//! Adding an op: its forward, its state struct and its `Backward` impl here,
//! and one line in the list at the end of `op.rs`.

pub mod cost_volume;
pub mod elementwise;
pub mod index;
pub mod layout;
pub mod matmul;
pub mod nn;
pub mod reduce;
pub mod softmax;
