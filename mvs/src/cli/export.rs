//! `lamvs export CKPT --out W.safetensors`: a checkpoint's weights as
//! safetensors with the official state_dict names (loads in PyTorch with
//! `model.load_state_dict(safetensors.torch.load_file(W), strict=True)`).

use std::path::PathBuf;

use clap::Args;
use layers::Checkpoint;

use crate::check::{outputs_apart, Place};
use crate::error::Result;
use crate::model::weights::save_weights;

/// Arguments of `lamvs export`.
#[derive(Args, Debug, Clone)]
pub struct ExportArgs {
    /// A checkpoint written by `lamvs train` (e.g. RUN_DIR/checkpoints/last.ckpt).
    pub checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `lamvs export`.
pub fn run(args: &ExportArgs) -> Result<()> {
    outputs_apart(
        &[Place::new("CHECKPOINT", &args.checkpoint)],
        &[Place::new("--out", &args.out)],
    )?;
    let bytes = crate::io::read_bytes(&args.checkpoint)?;
    // The load verifies the trailer too; this names what was verified.
    let checksum = match layers::stored_checksum(&bytes).map_err(|e| e.at_path(&args.checkpoint))? {
        Some(sum) => format!("checksum FNV-1a-64 {sum:016x} verified"),
        None => "a format 1/2 file: no checksum to verify".to_string(),
    };
    let ckpt = Checkpoint::<f32>::from_bytes(&bytes).map_err(|e| e.at_path(&args.checkpoint))?;
    save_weights(&ckpt.params, &args.out)?;
    println!(
        "wrote {} tensors of {} ({}, step {}; {checksum}) to {}",
        ckpt.params.len(),
        args.checkpoint.display(),
        ckpt.model_config,
        ckpt.step,
        args.out.display()
    );
    Ok(())
}
