//! Subcommands of the `lamvs` binary that live in the library (so tests and
//! other tools can call them): argument structs (clap) and their runners.

pub mod bench;
pub mod demo;
pub mod forward;
