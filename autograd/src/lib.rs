//! `autograd`: reverse-mode automatic differentiation on an arena tape.
//!
//! ```
//! use autograd::Var;
//! use tensor::Tensor;
//! # fn main() -> Result<(), autograd::AutogradError> {
//! let x = Var::leaf(Tensor::<f64>::from_vec(&[3], vec![1.0, 2.0, 3.0]).unwrap());
//! let y = x.mul(&x)?.sum_all()?; // y = Σ x²
//! y.backward()?;
//! assert_eq!(x.grad().unwrap().data(), &[2.0, 4.0, 6.0]); // dy/dx = 2x
//! # Ok(()) }
//! ```
//!
//! # Design
//!
//! - **Tape** ([`tape`]): an arena `Vec<Node>` indexed by [`NodeId`]. Creation
//!   order is a topological order, so [`Var::backward`] is one reverse loop —
//!   no recursion, no hashing, deterministic.
//! - **[`Var`]** owns its value (`Rc<Tensor>`, shared — not copied — with the
//!   tensors a node saves). A node is recorded only if an input requires
//!   grad; otherwise the result is a constant with no node, freed when dropped.
//! - **[`no_grad`]** records nothing (inference); [`Var::detach`] cuts the
//!   graph (between cascade stages).
//! - **Ops** ([`ops`]): methods on `Var` returning `Result<Var, AutogradError>`.
//!   Each records its name, its inputs' ids and its saved state — a named
//!   struct beside the forward holding exactly what the op's vector-Jacobian
//!   product needs, with that VJP and the op's dump attributes (trait
//!   `op::Backward`). `op.rs` lists the closed set of ops, one line each, and
//!   the dispatch over it is generated from that list.
//! - **`backward`** consumes the tape and frees each node's saved tensors right
//!   after its VJP; leaves accumulate their gradient across calls
//!   ([`Var::grad`], [`Var::zero_grad`]).
//! - **Audit**: [`dump`] / [`Var::dump_graph`] print `#12 conv3d(#9,#11)
//!   [1,8,8,32,40]`; [`AutogradError`] names the op, the shapes and the same ids;
//!   [`record_ops`] hands every op's output (and, in `backward`, every node's
//!   output gradient) to a [`Recorder`], labelled by the [`scope`] /
//!   [`module_scope`] stack (`lamvs audit`); off, each op reads one flag.
//! - **Tags**: [`tag`] marks the nodes recorded under a guard with a number
//!   (a part of the model); [`time_backward`] returns `backward`'s time per
//!   tag (`lamvs bench train --parts`). Off, a node stores the current tag
//!   and `backward` reads one flag.
//! - **Threads**: tapes are per thread (see [`tape`]); `Var` is `!Send`.
//! - **Checking**: [`gradcheck`] compares `backward` with finite differences;
//!   [`check_finite`] finds the op and node that first produced a NaN or an
//!   infinity, forward or backward (off by default, for re-running a bad step).

#![forbid(unsafe_code)]

mod backward;
pub mod check;
pub mod error;
pub mod gradcheck;
mod op;
pub mod ops;
pub mod tape;
mod var;

pub use check::{check_finite, is_checking_finite, FiniteReport, NonFinite, Phase};
pub use error::{AutogradError, OpFailure, Operand, Result};
pub use tape::{
    current_tag, dump, is_auditing, is_recording, module_scope, no_grad, probe, record_ops, scope,
    scope_with, tag, time_backward, NoGradGuard, NodeId, OpEvent, Recorder, Scope, ScopeGuard,
    TagGuard, TagTimes, Values,
};
pub use var::Var;
