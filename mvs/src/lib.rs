//! `mvs`: the LAMVSNet multi-view stereo system.
//!
//! Data side: [`io`] (file formats), [`data`] (dataset loaders producing
//! network-ready [`data::Sample`]s), [`synth`] (synthetic scenes with exact
//! ground truth). The `lamvs` binary (`src/bin/lamvs.rs`) is the command line.

pub mod check;
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod fusion;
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
