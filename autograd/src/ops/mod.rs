//! Recording wrappers (methods on [`Var`](crate::Var)) next to their
//! vector-Jacobian products, one module per kernel family of `tensor::ops`.
//! Each wrapper checks its inputs through the kernel, records an
//! [`Op`](crate::op::Op) only if a gradient must flow, and each `*_vjp` maps
//! `d_out` to the gradients of the inputs that need one.

pub mod cost_volume;
pub mod elementwise;
pub mod index;
pub mod layout;
pub mod matmul;
pub mod nn;
pub mod reduce;
pub mod softmax;
