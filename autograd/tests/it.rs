//! The autograd crate's integration tests, gathered into one binary (one
//! link instead of one per file; `memory.rs`'s counting allocator is the
//! binary's, and each of its tests runs alone in a child process). Run one
//! file's tests with
//! `cargo test --release -p autograd --test it gradcheck_ops::`.

mod common;

mod audit_hook;
mod check_finite;
mod dump;
mod errors;
mod gradcheck_nn;
mod gradcheck_ops;
mod gradcheck_self;
mod memory;
mod tags;
mod tape;
