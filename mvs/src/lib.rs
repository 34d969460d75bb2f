//! `mvs`: the LAMVSNet multi-view stereo system. "SPEC §x.y" in this crate
//! is the heading of `docs/SPEC.md`, the project's description of the method.
//!
//! Data side: [`io`] (file formats, SPEC §10), [`data`] (dataset loaders
//! producing network-ready [`data::Sample`]s), [`synth`] (synthetic scenes
//! with exact ground truth), [`import`] (COLMAP, Middlebury, PyTorch
//! checkpoints). The network: [`model`]. Around it: [`train`] (SPEC §7),
//! [`infer`] (the test recipe, SPEC §8), [`fusion`] (SPEC §9), [`eval`]
//! (SPEC §11), [`render`] and [`viz`] (pictures), and [`reconstruct`]
//! (photographs to a cloud, with COLMAP for the cameras). The `lamvs`
//! binary (`src/bin/lamvs.rs`) is the command line.
//!
//! Cargo features (both on by default): `cli` — the command line's argument
//! structs and runners (`mvs::cli`, clap), progress bars (indicatif) and the
//! `lamvs` binary; `golden` — the golden-case harness (`mvs::golden`) that
//! `lamvs forward` and the golden tests use. An embedder that only calls the
//! library builds with `default-features = false` (docs/embedding.md).

#![forbid(unsafe_code)]

pub mod analyze;
pub mod audit;
pub mod check;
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
pub mod reconstruct;
pub mod render;
pub mod synth;
pub mod train;
pub mod viz;

pub use error::{MvsError, Result};
