//! Subcommands of the `lamvs` binary that live in the library (so tests and
//! other tools can call them): argument structs (clap) and their runners.

pub mod analyze;
pub mod audit;
pub mod bench;
pub mod demo;
pub mod eval;
pub mod export;
pub mod forward;
pub mod fuse;
pub mod import;
pub mod infer;
pub mod reconstruct;
pub mod render;
pub mod train;

pub use crate::io::parse_size;
