//! The training loop's own state, stored in every checkpoint next to the
//! weights and the Adam moments (`layers::Checkpoint::trainer_state`, JSON).
//!
//! Every random choice of the trainer is a pure function of the master
//! seed and a position (epoch, sample slot): the epoch's sample order, each
//! sample's view shuffle and crop offset. So the RNG and data-order state is
//! exactly `(seed, epoch, batch)`; with the weights, BN statistics, Adam
//! moments and the step (which fixes the learning rate) a resumed run
//! continues bit-identically.

use std::path::Path;

use layers::{Adam, Checkpoint};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::config::{ScheduleUnit, TrainConfig};
use crate::error::{MvsError, Result};
use crate::model::LamvsNet;

/// Bumped when [`TrainState`]'s meaning changes incompatibly.
pub const TRAIN_STATE_VERSION: u32 = 1;

/// Where the run stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub version: u32,
    /// The run's settings ([`TrainConfig::settings`]).
    pub settings: Value,
    /// Master seed of every random choice.
    pub seed: u64,
    /// Epoch in progress (0-based); `batch == 0` means not started yet.
    pub epoch: u64,
    /// Batches of `epoch` already trained on.
    pub batch: u64,
    /// Optimiser steps taken in total.
    pub step: u64,
    /// Batches per epoch (fixed by the data and B).
    pub batches_per_epoch: u64,
    /// Samples trained on in total.
    pub samples: u64,
}

/// Settings that may differ on resume: the thread count (results agree
/// across thread counts only if the kernels do; the log says so), and
/// `max_steps` while the schedule is in epochs (it only ends the run).
fn may_change(key: &str, config: &TrainConfig) -> bool {
    key == "threads" || (key == "max_steps" && config.schedule_unit == ScheduleUnit::Epochs)
}

/// The settings that differ between a checkpoint and this run and may not,
/// as `key: checkpoint -> now` lines.
pub fn settings_conflicts(stored: &Value, config: &TrainConfig) -> Vec<String> {
    let now = config.settings();
    let (Some(a), Some(b)) = (stored.as_object(), now.as_object()) else {
        return vec!["settings: not a JSON object in the checkpoint".into()];
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| !may_change(k, config) && a.get(*k) != b.get(*k))
        .map(|k| {
            let show = |v: Option<&Value>| v.map_or("(absent)".to_string(), |v| v.to_string());
            format!("{k}: {} -> {}", show(a.get(k)), show(b.get(k)))
        })
        .collect()
}

/// Writes weights, Adam state and `state` to `path` atomically.
pub fn save_checkpoint(
    path: &Path,
    net: &LamvsNet,
    adam: &Adam,
    state: &TrainState,
    tag: &str,
) -> Result<()> {
    let text = serde_json::to_string(state)
        .map_err(|e| MvsError::invalid("trainer_state", format!("cannot encode: {e}")))?;
    let ckpt = Checkpoint {
        model_config: tag.to_string(),
        epoch: state.epoch,
        step: state.step,
        params: net.params().clone(),
        optimizer: Some(adam.clone()),
        trainer_state: Some(text),
    };
    // Through mvs::io::write_atomic: the first write into the folder also removes
    // the temporary files a killed run left there.
    crate::io::write_atomic(path, &ckpt.to_bytes()?)?;
    Ok(())
}

/// Loads a checkpoint of this run into `net`: checks the model tag, the
/// trainer state and the settings (every conflicting one is listed), then
/// restores weights, buffers and Adam. On error `net` is unchanged.
pub fn load_checkpoint(
    path: &Path,
    config: &TrainConfig,
    net: &mut LamvsNet,
) -> Result<(Adam, TrainState)> {
    let (ckpt, state) = read_trainer_checkpoint(path)?;
    let conflicts = settings_conflicts(&state.settings, config);
    if !conflicts.is_empty() {
        return Err(MvsError::dataset(
            path,
            format!(
                "a checkpoint of another configuration; these settings differ (checkpoint -> now):\n  {}",
                conflicts.join("\n  ")
            ),
        ));
    }
    let adam = restore_into(ckpt, path, config, net)?;
    Ok((adam, state))
}

/// A checkpoint written by `lamvs train` and its trainer state (present,
/// readable, of this version).
fn read_trainer_checkpoint(path: &Path) -> Result<(Checkpoint<f32>, TrainState)> {
    let ckpt = Checkpoint::<f32>::load(path)?;
    let text = ckpt.trainer_state.clone().ok_or_else(|| {
        MvsError::dataset(
            path,
            "holds no trainer state (not written by `lamvs train`); use it as --init weights instead",
        )
    })?;
    let state: TrainState = serde_json::from_str(&text)
        .map_err(|e| MvsError::dataset(path, format!("unreadable trainer state: {e}")))?;
    if state.version != TRAIN_STATE_VERSION {
        return Err(MvsError::dataset(
            path,
            format!(
                "trainer state version {} (this lamvs reads {TRAIN_STATE_VERSION})",
                state.version
            ),
        ));
    }
    Ok((ckpt, state))
}

/// Restores the weights, buffers and Adam state of `ckpt` into `net`
/// (checking the model tag); on error `net` is unchanged.
fn restore_into(
    ckpt: Checkpoint<f32>,
    path: &Path,
    config: &TrainConfig,
    net: &mut LamvsNet,
) -> Result<Adam> {
    let mut params = net.params().clone();
    let restored = ckpt
        .restore(&config.model_tag(), &mut params)
        .map_err(|e| MvsError::dataset(path, e.to_string()))?;
    let adam = restored
        .optimizer
        .ok_or_else(|| MvsError::dataset(path, "holds no optimiser state"))?;
    *net.params_mut() = params;
    Ok(adam)
}

/// Settings a fork may change: what the data is and how it is drawn (and,
/// as on resume, the thread count). The model, loss, hypotheses, batch
/// size, optimiser, schedule, seed and step budget must match, so the fork
/// continues the parent's optimisation and learning-rate schedule exactly.
const FORK_MAY_CHANGE: &[&str] = &[
    "data",
    "layout",
    "train_list",
    "val_list",
    "synth",
    "val_samples",
    "lights",
    "shuffle_views",
    "augment",
    "crop",
    "epochs",
    "init",
    "threads",
];

/// Starts a new run from `path`, a checkpoint of another run: weights, BN
/// statistics, Adam moments and the step (so the learning rate continues)
/// are the parent's; the data settings are this run's. The new state's
/// epoch and batch are the step's position in this data's epochs
/// (`step / bpe`, `step % bpe`). Returns the state and the data settings
/// that changed (`key: parent -> now`), for the log.
pub fn fork_checkpoint(
    path: &Path,
    config: &TrainConfig,
    net: &mut LamvsNet,
    bpe: u64,
) -> Result<(Adam, TrainState, Vec<String>)> {
    let (ckpt, parent) = read_trainer_checkpoint(path)?;
    let all = settings_conflicts(&parent.settings, config);
    let key_of = |line: &String| line.split(':').next().unwrap_or_default().to_string();
    let (changed, fixed): (Vec<String>, Vec<String>) = all
        .into_iter()
        .partition(|line| FORK_MAY_CHANGE.contains(&key_of(line).as_str()));
    if !fixed.is_empty() {
        return Err(MvsError::dataset(
            path,
            format!(
                "a fork may change only the data settings ({}); these differ too (parent -> now):\n  {}",
                FORK_MAY_CHANGE.join(", "),
                fixed.join("\n  ")
            ),
        ));
    }
    let adam = restore_into(ckpt, path, config, net)?;
    let state = TrainState {
        version: TRAIN_STATE_VERSION,
        settings: config.settings(),
        seed: config.seed,
        epoch: parent.step / bpe,
        batch: parent.step % bpe,
        step: parent.step,
        batches_per_epoch: bpe,
        samples: parent.samples,
    };
    Ok((adam, state, changed))
}

/// `checkpoints/best.json`: which validation the `best.ckpt` beside it won.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestRecord {
    pub step: u64,
    pub epoch: u64,
    /// The criterion: final-stage share of valid pixels off by more than 2
    /// hypothesis intervals (lower is better).
    pub thres2_iv: f64,
    pub thres8_iv: f64,
    pub loss: f64,
}

/// The best record of the run folder `out`, if one was written at or before
/// `step` (a record from beyond the resumed step belongs to a cut-off future).
pub fn read_best(out: &Path, step: u64) -> Result<Option<BestRecord>> {
    let path = out.join("checkpoints").join("best.json");
    if !path.is_file() {
        return Ok(None);
    }
    let size = std::fs::metadata(&path)
        .map_err(|e| MvsError::io(&path, "reading", e))?
        .len();
    if size > 1 << 16 {
        return Err(MvsError::dataset(
            &path,
            format!("{size} bytes; a best-checkpoint record is a few hundred"),
        ));
    }
    let text = crate::io::read_text(&path)?;
    let record: BestRecord = serde_json::from_str(&text)
        .map_err(|e| MvsError::dataset(&path, format!("unreadable best-checkpoint record: {e}")))?;
    Ok((record.step <= step).then_some(record))
}
