//! The shipped model, embedded in every binary that uses it, so the demo and
//! `lamvs reconstruct` run with no download and no path to find.

/// The shipped model: LAMVSNet (`N_t = 5`, `D = 48, 32, 8`, ratios
/// `4, 1, 0.5`) trained by `lamvs train --layout synth` on synthetic scenes
/// of seeds within 1000–1999 (provenance: `models/lamvsnet_synth.json`).
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../../models/lamvsnet_synth.safetensors");

/// Where [`SHIPPED_MODEL`] comes from in the repository.
pub const SHIPPED_MODEL_PATH: &str = "models/lamvsnet_synth.safetensors";
