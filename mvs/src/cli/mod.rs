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

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

/// How a camera file's depth line becomes the hypothesis interval (SPEC
/// §8.2): the flags of every command that reads depth lines (`infer`,
/// `fuse`, `eval depth`, `analyze preservation`, `reconstruct`), flattened
/// into each so they mean the same everywhere.
#[derive(Args, Debug, Clone, Copy, PartialEq)]
pub struct DepthLineArgs {
    /// Hypothesis list length L of the depth line (SPEC 8.2).
    #[arg(long, default_value_t = 192)]
    pub num_depth: usize,
    /// Factor on the depth interval (SPEC 8.2).
    #[arg(long, default_value_t = 1.06)]
    pub interval_scale: f64,
}

/// The progress bar of every long command: indicatif's with `template`
/// (its `{bar}`, `{pos}/{len}`, `{elapsed}`, `{eta}` fields), drawn with
/// `=> `, hidden when `quiet`.
pub fn progress_bar(len: u64, quiet: bool, template: &str) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(len)
    };
    bar.set_style(
        ProgressStyle::with_template(template)
            .expect("the template is valid")
            .progress_chars("=> "),
    );
    bar
}
