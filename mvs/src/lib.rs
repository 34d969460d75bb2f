//! `mvs`: the LAMVSNet multi-view stereo system.
//!
//! Data side: [`io`] (file formats), [`data`] (dataset loaders producing
//! network-ready [`data::Sample`]s), [`synth`] (synthetic scenes with exact
//! ground truth). The `lamvs` binary (`src/bin/lamvs.rs`) is the command line.
//!
//! Cargo features (both on by default): `cli` — the command line's argument
//! structs and runners ([`cli`], clap), progress bars (indicatif) and the
//! `lamvs` binary; `golden` — the golden-case harness ([`golden`]) that
//! `lamvs forward` and the golden tests use. An embedder that only calls the
//! library builds with `default-features = false` (README, "Embedding").

#![forbid(unsafe_code)]

#[cfg(feature = "cli")]
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod fusion;
#[cfg(feature = "golden")]
pub mod golden;
pub mod import;
pub mod infer;
pub mod io;
pub mod model;
pub mod render;
pub mod synth;
pub mod train;
pub mod viz;

pub use error::{MvsError, Result};
