//! `lamvs train`: the trainer (SPEC §5.3, §6, §7).
//!
//! * [`config`]: every setting, the DTU and BlendedMVS recipes, schedules.
//! * [`data`]: datasets, per-epoch order, random crops, the loader thread.
//! * [`step`]: one optimiser step; per-stage figures (loss, abs error in
//!   scene units and intervals, coverage).
//! * [`state`]: the trainer state in checkpoints; resume checks.
//! * [`init`]: initial weights, including the 5 → 9 view `conv0` policy.
//! * [`log`], [`curves`]: JSONL/CSV/text logs and `curves.png`.
//! * [`run`]: the loop ([`train`]).
//!
//! A run folder holds `log.txt` (settings, validation summaries, events),
//! `settings.json`, `train.jsonl` (one row per step), `val.jsonl` (one
//! row per validation), `curves.png`, and
//! `checkpoints/step-{N:06}.ckpt` plus `checkpoints/last.ckpt`.

pub mod config;
pub mod curves;
pub mod data;
pub mod init;
pub mod log;
pub mod run;
pub mod state;
pub mod step;

pub use config::{InitWeights, Layout, Recipe, ScheduleKind, ScheduleUnit, SynthData, TrainConfig};
pub use init::adapt_conv0;
pub use run::{checkpoint_path, last_checkpoint, stop_file, train, TrainSummary};
pub use state::{load_checkpoint, save_checkpoint, TrainState};
pub use step::{eval_figures, train_step, Figures, StepOutcome, StepTimes};
