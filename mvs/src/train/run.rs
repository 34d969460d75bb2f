//! The training loop: preflight checks, validation, steps, logs, curves,
//! checkpoints and resume.

use crate::io::lock::{lock_output, LockMode};
use std::path::{Path, PathBuf};
use std::time::Instant;

use layers::{Adam, LrSchedule};
use serde_json::{json, Map, Value};

use super::config::{InitWeights, ScheduleUnit, TrainConfig};
use super::data::{open_dataset, validation_indices, validation_sample, Loader, SharedDataset};
use super::log::{Table, TextLog};
use super::state::{
    fork_checkpoint, load_checkpoint, read_best, save_checkpoint, BestRecord, TrainState,
    TRAIN_STATE_VERSION,
};
use super::step::{eval_figures, train_step, Figures, StepOutcome};
use crate::error::{MvsError, Result};
use crate::model::{Inputs, LamvsNet, Targets};

/// Keys of every `train.jsonl` row.
pub const TRAIN_COLUMNS: &[&str] = &[
    "epoch",
    "step",
    "lr",
    "loss",
    "loss1",
    "loss2",
    "loss3",
    "abs",
    "thres2",
    "thres4",
    "thres8",
    "abs_iv1",
    "abs_iv2",
    "abs_iv3",
    "thres2_iv",
    "thres4_iv",
    "thres8_iv",
    "seconds",
    "samples_per_s",
    "load_wait_s",
    "load_s",
    "compute_s",
    "update_s",
];

/// Keys of every `val.jsonl` row.
pub const VAL_COLUMNS: &[&str] = &[
    "epoch",
    "step",
    "when",
    "samples",
    "loss",
    "loss1",
    "loss2",
    "loss3",
    "abs1",
    "abs2",
    "abs3",
    "abs_iv1",
    "abs_iv2",
    "abs_iv3",
    "coverage1",
    "coverage2",
    "coverage3",
    "thres2",
    "thres4",
    "thres8",
    "thres2_iv",
    "thres4_iv",
    "thres8_iv",
    "seconds",
];

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub steps: u64,
    pub epoch: u64,
    /// Validation before the first step of this invocation and at its end.
    pub first_val: Option<Figures>,
    pub last_val: Option<Figures>,
    pub last_checkpoint: Option<PathBuf>,
    /// Seconds in forward + backward passes, and in everything else of the
    /// steps (figures, Adam, logging, waiting for data; not validation or
    /// checkpoints, which happen between steps).
    pub compute_seconds: f64,
    pub other_seconds: f64,
}

/// The step bar of a training run: indicatif's (with ETA) when the `cli`
/// feature is on; without it the run reports only through its logs.
struct StepBar {
    #[cfg(feature = "cli")]
    bar: indicatif::ProgressBar,
}

impl StepBar {
    #[cfg(feature = "cli")]
    fn new(end: u64, position: u64, quiet: bool) -> Self {
        let bar = crate::cli::progress_bar(
            end,
            quiet,
            "train [{bar:30}] {pos}/{len} steps, {msg}, {elapsed} elapsed, eta {eta}",
        );
        bar.set_position(position);
        Self { bar }
    }

    #[cfg(not(feature = "cli"))]
    fn new(_end: u64, _position: u64, _quiet: bool) -> Self {
        Self {}
    }

    /// Moves the bar to `position` with the message `message()` (built only when shown).
    fn update(&self, position: u64, message: impl FnOnce() -> String) {
        #[cfg(feature = "cli")]
        {
            self.bar.set_message(message());
            self.bar.set_position(position);
        }
        #[cfg(not(feature = "cli"))]
        let _ = (position, message);
    }

    fn finish(&self) {
        #[cfg(feature = "cli")]
        self.bar.finish_and_clear();
    }
}

/// The run folder's checkpoint names.
pub fn checkpoint_path(out: &Path, step: u64) -> PathBuf {
    out.join("checkpoints").join(format!("step-{step:06}.ckpt"))
}

/// `checkpoints/last.ckpt`: the newest checkpoint of the run.
pub fn last_checkpoint(out: &Path) -> PathBuf {
    out.join("checkpoints").join("last.ckpt")
}

/// `checkpoints/best.ckpt`: the checkpoint of the best validation so far
/// (lowest final-stage share off by more than 2 intervals), described by
/// `checkpoints/best.json` ([`BestRecord`]).
pub fn best_checkpoint(out: &Path) -> PathBuf {
    out.join("checkpoints").join("best.ckpt")
}

/// Saves `best.ckpt` and `best.json` if `figures` beat `best` (or there is
/// none yet); returns whether it did.
fn keep_if_best(
    out: &Path,
    tag: &str,
    (net, adam, state): (&LamvsNet, &Adam, &TrainState),
    figures: &Figures,
    best: &mut Option<BestRecord>,
) -> Result<bool> {
    let score = figures.thres_iv[0];
    if !score.is_finite() || best.as_ref().is_some_and(|b| b.thres2_iv <= score) {
        return Ok(false);
    }
    let record = BestRecord {
        step: state.step,
        epoch: state.epoch,
        thres2_iv: score,
        thres8_iv: figures.thres_iv[2],
        loss: figures.loss,
    };
    save_checkpoint(&best_checkpoint(out), net, adam, state, tag)?;
    let text = serde_json::to_string_pretty(&record).unwrap_or_default();
    crate::io::write_atomic(&out.join("checkpoints").join("best.json"), text.as_bytes())?;
    *best = Some(record);
    Ok(true)
}

/// Everything a run writes into its folder (`--force` removes exactly these;
/// the STOP file is the user's and handled at the start of the loop).
/// `train.csv` / `val.csv` are what runs wrote before the logs became JSON
/// lines only.
pub const RUN_FILES: &[&str] = &[
    "checkpoints",
    "log.txt",
    "settings.json",
    "train.jsonl",
    "val.jsonl",
    "curves.png",
    "train.csv",
    "val.csv",
];

/// The files of an earlier run in `out` (an empty `checkpoints/`, left by a
/// start that failed, does not count).
pub fn previous_run_files(out: &Path) -> Vec<PathBuf> {
    RUN_FILES
        .iter()
        .map(|name| out.join(name))
        .filter(|p| match std::fs::read_dir(p) {
            Ok(mut entries) => entries.next().is_some(),
            Err(_) => p.exists(),
        })
        .collect()
}

/// Refuses a run folder that already holds a run, unless this run resumes
/// it, forks into it (the fork makes its own check) or `--force` was given.
fn refuse_previous_run(config: &TrainConfig) -> Result<()> {
    let found = previous_run_files(&config.out);
    if found.is_empty() || config.force || config.resume.is_some() || config.fork.is_some() {
        return Ok(());
    }
    let names: Vec<String> = found
        .iter()
        .filter_map(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .collect();
    Err(MvsError::invalid(
        "out",
        format!(
            "{} already holds a run ({}): --resume {} continues it, --fork starts a new run \
             from a checkpoint, --force clears that run's files ({}) first",
            config.out.display(),
            names.join(", "),
            last_checkpoint(&config.out).display(),
            RUN_FILES.join(", ")
        ),
    ))
}

/// `--force`: removes the previous run's files ([`RUN_FILES`]) from `out`.
fn clear_previous_run(out: &Path) -> Result<()> {
    for path in RUN_FILES.iter().map(|name| out.join(name)) {
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match removed {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(MvsError::io(&path, "removing the previous run's file", e));
            }
            _ => {}
        }
    }
    Ok(())
}

/// No file of the run may be one it reads: the data, `--init`, `--fork`.
/// (`--resume` is the run's own checkpoint: read whole before the first
/// write, it is meant to be overwritten as the run goes on.)
fn check_outputs_apart(config: &TrainConfig) -> Result<()> {
    use crate::check::{outputs_apart, places_in, Place};
    let mut inputs = match config.layout {
        super::Layout::Dtu => places_in(
            "--data",
            &config.data,
            &["Cameras", "Rectified", "Depths_raw"],
        ),
        super::Layout::Blended => config
            .train_list
            .iter()
            .chain(&config.val_list)
            .map(|scene| Place::new("--data", config.data.join(scene)))
            .collect(),
        super::Layout::Synth => Vec::new(),
    };
    if let InitWeights::Safetensors(p) = &config.init {
        inputs.push(Place::new("--init", p));
    }
    inputs.extend(config.fork.as_ref().map(|p| Place::new("--fork", p)));
    outputs_apart(&inputs, &places_in("--out", &config.out, RUN_FILES))
}

/// The log files a fork takes from its parent run (cut back to the fork's step).
const LOG_FILES: &[&str] = &["train.jsonl", "val.jsonl"];

/// Prepares the run folder of a fork of `parent_ckpt`: refuses a folder that
/// already holds a run, and copies the parent run's step and validation
/// logs (when the checkpoint lies in `PARENT_RUN/checkpoints/`), so the new
/// run's curves show its history.
fn prepare_fork(out: &Path, parent_ckpt: &Path) -> Result<Option<PathBuf>> {
    if last_checkpoint(out).exists() {
        return Err(MvsError::invalid(
            "fork",
            format!(
                "{} already holds a run (checkpoints/last.ckpt): fork into a new folder",
                out.display()
            ),
        ));
    }
    let parent_run = parent_ckpt
        .parent()
        .filter(|d| d.file_name().is_some_and(|n| n == "checkpoints"))
        .and_then(Path::parent)
        .filter(|run| run.join("train.jsonl").is_file());
    let Some(run) = parent_run else {
        return Ok(None);
    };
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same(run, out) {
        return Err(MvsError::invalid(
            "fork",
            "the fork's --out is the parent run's folder: fork into a new folder",
        ));
    }
    for name in LOG_FILES {
        let from = run.join(name);
        if from.is_file() {
            let bytes = crate::io::read_bytes(&from)?;
            crate::io::write_atomic(&out.join(name), &bytes)?;
        }
    }
    Ok(Some(run.to_path_buf()))
}

fn figures_row(f: &Figures, row: &mut Map<String, Value>, val: bool) {
    row.insert("loss".into(), json!(f.loss));
    for s in 0..3 {
        row.insert(format!("loss{}", s + 1), json!(f.stage_loss[s]));
        row.insert(format!("abs_iv{}", s + 1), json!(f.stage_abs_iv[s]));
        if val {
            row.insert(format!("abs{}", s + 1), json!(f.stage_abs[s]));
            row.insert(format!("coverage{}", s + 1), json!(f.stage_coverage[s]));
        }
    }
    if !val {
        row.insert("abs".into(), json!(f.stage_abs[2]));
    }
    for (i, x) in [2, 4, 8].into_iter().enumerate() {
        row.insert(format!("thres{x}"), json!(f.thres[i]));
        row.insert(format!("thres{x}_iv"), json!(f.thres_iv[i]));
    }
}

/// Eval-mode figures averaged over the validation samples.
fn validate(
    net: &mut LamvsNet,
    dataset: &SharedDataset,
    indices: &[usize],
    config: &TrainConfig,
) -> Result<Figures> {
    let mut all = Vec::with_capacity(indices.len());
    for &i in indices {
        let s = validation_sample(dataset.as_ref(), config, i)?;
        let inputs = Inputs::from_sample(&s)?;
        let targets = Targets::from_sample(&s)?;
        all.push(eval_figures(net, &inputs, &targets)?);
    }
    Ok(Figures::mean(&all))
}

fn lr_for(config: &TrainConfig, schedule: &LrSchedule, step: u64, bpe: u64) -> Result<f64> {
    let unit = match config.schedule_unit {
        ScheduleUnit::Epochs => bpe,
        ScheduleUnit::MaxSteps => config.max_steps.unwrap_or(bpe),
    };
    Ok(schedule.lr_for_step(step, unit)?)
}

/// Creates the run folder and proves it is writable.
fn prepare_out(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out.join("checkpoints"))
        .map_err(|e| MvsError::io(out, "creating the run folder", e))?;
    let probe = out.join(".write-test");
    crate::io::write_atomic(&probe, b"ok")?;
    std::fs::remove_file(&probe).map_err(|e| MvsError::io(&probe, "removing", e))
}

/// The sidecar `nonfinite-step-N.json` next to the saved state: where the
/// run stopped and the op that first produced a NaN or an infinity.
fn nonfinite_json(state: &TrainState, bad: &super::step::NonFinite) -> Value {
    let origin = bad.origin.as_ref().map(|o| {
        json!({
            "phase": format!("{:?}", o.phase).to_lowercase(),
            "op": o.op,
            "node": o.node.map(|n| n.0),
            "inputs": o.inputs.iter().map(|i| i.to_string()).collect::<Vec<_>>(),
            "grad_of": o.grad_of.map(|n| n.0),
            "shape": o.shape,
            "nan": o.nan,
            "inf": o.inf,
            "first_index": o.first_index,
            "line": o.line,
        })
    });
    json!({
        "step": state.step,
        "epoch": state.epoch,
        "batch": state.batch,
        "what": bad.what,
        "origin": origin,
    })
}

/// Runs (or resumes) training as `config` says, inside a pool of
/// `config.threads` compute threads.
/// `RUN_DIR/STOP`: when this file exists after a step, the trainer writes a
/// checkpoint (as `--save-every` would), removes the file and stops, so a
/// long run ends without losing the steps since the last periodic checkpoint
/// (`touch RUN_DIR/STOP`; `--resume RUN_DIR/checkpoints/last.ckpt` continues
/// bit-identically).
pub fn stop_file(out: &Path) -> PathBuf {
    out.join("STOP")
}

pub fn train(config: &TrainConfig) -> Result<TrainSummary> {
    config.validate()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(config.threads)
        .build()
        .map_err(|e| MvsError::invalid("threads", format!("cannot start the pool: {e}")))?;
    pool.install(|| train_in_pool(config))
}

fn train_in_pool(config: &TrainConfig) -> Result<TrainSummary> {
    // --- Preflight: every check that can fail does so before the first step,
    // and before the run folder is created or cleared.
    check_outputs_apart(config)?;
    // One run at a time writes the run folder: locked now if it exists,
    // else as soon as it is created (the folder check is then repeated
    // under the lock, so two starts into one new folder cannot both pass).
    let lock = |out: &Path| lock_output("out", out, "lamvs train", LockMode::Exclusive);
    let mut held = match config.out.is_dir() {
        true => Some(lock(&config.out)?),
        false => None,
    };
    refuse_previous_run(config)?;
    let train_set = open_dataset(config, true)?;
    let val_set = if super::data::has_validation(config) {
        Some(open_dataset(config, false)?)
    } else {
        None
    };
    let n = train_set.len();
    let bpe = (n / config.batch_size) as u64;
    if bpe == 0 {
        return Err(MvsError::invalid(
            "batch_size",
            format!(
                "{n} training samples make no complete batch of {}",
                config.batch_size
            ),
        ));
    }
    // One sample of each set, fully read and cropped: formats and sizes.
    let probe = super::data::training_sample(
        train_set.as_ref(),
        config,
        0,
        &super::data::epoch_order(config.seed, 0, n),
        0,
    )?;
    let val_indices = match &val_set {
        Some(v) => {
            let idx = validation_indices(v.len(), config.val_samples);
            if idx.is_empty() {
                return Err(MvsError::invalid("val_list", "no validation samples"));
            }
            Inputs::from_sample(&validation_sample(v.as_ref(), config, idx[0])?)?.dims()?;
            idx
        }
        None => Vec::new(),
    };

    // The network's shape rules (sides multiples of 32, views) on the probes.
    Inputs::from_sample(&probe)?.dims()?;
    let mut net = LamvsNet::<f32>::new(config.model.clone(), config.seed)?;
    if let InitWeights::Safetensors(path) = &config.init {
        super::init::load_init(&mut net, path)?;
    }
    if config.force {
        clear_previous_run(&config.out)?;
    }
    prepare_out(&config.out)?;
    if held.is_none() {
        held = Some(lock(&config.out)?);
        refuse_previous_run(config)?;
    }
    let _held = held;
    let tag = config.model_tag();
    let mut fork_note = None;
    let (mut adam, mut state) = match (&config.resume, &config.fork) {
        (Some(path), _) => load_checkpoint(path, config, &mut net)?,
        (None, Some(path)) => {
            let parent_run = prepare_fork(&config.out, path)?;
            let (adam, state, changed) = fork_checkpoint(path, config, &mut net, bpe)?;
            fork_note = Some(format!(
                "fork of {} at step {}{}; data settings changed (parent -> now): {}",
                path.display(),
                state.step,
                parent_run.map_or(String::new(), |r| format!(
                    " (logs to that step copied from {})",
                    r.display()
                )),
                if changed.is_empty() {
                    "none".to_string()
                } else {
                    changed.join("; ")
                }
            ));
            (adam, state)
        }
        (None, None) => (
            Adam::new(config.adam)?,
            TrainState {
                version: TRAIN_STATE_VERSION,
                settings: config.settings(),
                seed: config.seed,
                epoch: 0,
                batch: 0,
                step: 0,
                batches_per_epoch: bpe,
                samples: 0,
            },
        ),
    };
    if state.batches_per_epoch != bpe {
        return Err(MvsError::invalid(
            "resume",
            format!(
                "the checkpoint's epochs have {} batches, this data gives {bpe}",
                state.batches_per_epoch
            ),
        ));
    }
    let total = (config.epochs * bpe).min(config.max_steps.unwrap_or(u64::MAX));
    let end = total.min(config.stop_after.unwrap_or(u64::MAX));
    let resumed = config.resume.is_some();
    let resume_step = (resumed || config.fork.is_some()).then_some(state.step);
    let mut best = if resumed {
        read_best(&config.out, state.step)?
    } else {
        None
    };
    let mut train_log = Table::open(&config.out, "train", TRAIN_COLUMNS, resume_step)?;
    let mut val_log = Table::open(&config.out, "val", VAL_COLUMNS, resume_step)?;
    let mut text = TextLog::open(&config.out, !resumed)?;
    let settings = serde_json::to_string_pretty(&config.settings()).unwrap_or_default();
    crate::io::write_atomic(&config.out.join("settings.json"), settings.as_bytes())?;
    let (h, w) = probe.size();
    text.line(&format!(
        "{} lamvs train: {n} training samples ({h}x{w} after crop, {} views), {bpe} batches of {} per epoch, {} validation samples",
        if resumed { "resume" } else { "start" },
        probe.images.shape()[0],
        config.batch_size,
        val_indices.len()
    ))?;
    text.line(&format!(
        "steps: {total} in total ({} epochs x {bpe}{}); this invocation: steps {} .. {end}",
        config.epochs,
        config
            .max_steps
            .map_or(String::new(), |m| format!(", capped by --max-steps {m}")),
        state.step
    ))?;
    text.line(&format!(
        "schedule (time unit: {}): {:?}",
        match config.schedule_unit {
            ScheduleUnit::Epochs => format!("epochs of {bpe} steps"),
            ScheduleUnit::MaxSteps => format!(
                "the fraction of --max-steps {} (t = step / max_steps)",
                config.max_steps.unwrap_or(0)
            ),
        },
        config.schedule
    ))?;
    text.line(&format!("settings: {settings}"))?;
    if let Some(note) = &fork_note {
        text.line(note)?;
    }
    text.line(&format!(
        "model {tag}: {} trainable parameters",
        net.num_parameters()
    ))?;

    // --- Training.
    let bar = StepBar::new(end, state.step, config.quiet);
    let mut summary = TrainSummary {
        steps: state.step,
        epoch: state.epoch,
        first_val: None,
        last_val: None,
        last_checkpoint: None,
        compute_seconds: 0.0,
        other_seconds: 0.0,
    };
    let run_validation = |net: &mut LamvsNet,
                          state: &TrainState,
                          when: &str,
                          val_log: &mut Table,
                          text: &mut TextLog|
     -> Result<Option<Figures>> {
        let Some(v) = &val_set else {
            return Ok(None);
        };
        let t0 = Instant::now();
        let f = validate(net, v, &val_indices, config)?;
        let mut row = Map::new();
        row.insert("epoch".into(), json!(state.epoch));
        row.insert("step".into(), json!(state.step));
        row.insert("when".into(), json!(when));
        row.insert("samples".into(), json!(val_indices.len()));
        figures_row(&f, &mut row, true);
        row.insert("seconds".into(), json!(t0.elapsed().as_secs_f64()));
        val_log.write(&row)?;
        text.line(&format!(
            "val {when} epoch {} (step {}): loss {:.4} [{:.3} {:.3} {:.3}], abs {:.3} ({:.2} iv), >2iv {:.1} %, >8iv {:.1} %, coverage [{:.2} {:.2} {:.2}]",
            state.epoch, state.step, f.loss, f.stage_loss[0], f.stage_loss[1], f.stage_loss[2],
            f.stage_abs[2], f.stage_abs_iv[2], 100.0 * f.thres_iv[0], 100.0 * f.thres_iv[2],
            f.stage_coverage[0], f.stage_coverage[1], f.stage_coverage[2]
        ))?;
        Ok(Some(f))
    };
    if state.step == 0 && state.step < end {
        summary.first_val = run_validation(&mut net, &state, "before", &mut val_log, &mut text)?;
        if let Some(f) = &summary.first_val {
            keep_if_best(&config.out, &tag, (&net, &adam, &state), f, &mut best)?;
        }
    }
    let checkpoint = |net: &LamvsNet, adam: &Adam, state: &TrainState| -> Result<PathBuf> {
        let path = checkpoint_path(&config.out, state.step);
        save_checkpoint(&path, net, adam, state, &tag)?;
        save_checkpoint(&last_checkpoint(&config.out), net, adam, state, &tag)?;
        Ok(path)
    };

    let count = end.saturating_sub(state.step);
    let mut loader = Loader::start(
        train_set.clone(),
        config,
        bpe,
        (state.epoch, state.batch),
        count,
        2,
    )?;
    let schedule = config.schedule.clone();
    let stale_stop = stop_file(&config.out);
    if stale_stop.is_file() {
        // Left by an earlier run (or touched before this one started): not a request to
        // stop this run after its first step.
        std::fs::remove_file(&stale_stop)
            .map_err(|e| MvsError::io(&stale_stop, "removing a stale stop file", e))?;
        text.line(&format!(
            "removed the stale stop file {}",
            stale_stop.display()
        ))?;
    }
    let run_start = Instant::now();
    let mut last_tick = Instant::now();
    while state.step < end {
        let wait0 = Instant::now();
        let batch = match loader.recv() {
            Some(b) => b?,
            None => {
                return Err(MvsError::invalid(
                    "loader",
                    "the loader thread stopped early",
                ))
            }
        };
        let load_wait = wait0.elapsed().as_secs_f64();
        debug_assert_eq!((batch.epoch, batch.batch), (state.epoch, state.batch));
        let lr = lr_for(config, &schedule, state.step, bpe)?;
        let outcome = train_step(&mut net, &mut adam, lr, &batch.inputs, &batch.targets)?;
        let (figs, times) = match outcome {
            StepOutcome::Done(f, t) => (f, t),
            StepOutcome::NonFinite(_, bad) => {
                let path = config
                    .out
                    .join("checkpoints")
                    .join(format!("nonfinite-step-{:06}.ckpt", state.step));
                save_checkpoint(&path, &net, &adam, &state, &tag)?;
                let sidecar = path.with_extension("json");
                let report = nonfinite_json(&state, &bad);
                let text_json = serde_json::to_string_pretty(&report).unwrap_or_default();
                crate::io::write_atomic(&sidecar, text_json.as_bytes())?;
                let origin = match &bad.origin {
                    Some(o) => format!(
                        "; first produced by op {} at node {} ({:?}): {o}",
                        o.op,
                        o.node.map_or("const".to_string(), |n| n.to_string()),
                        o.phase
                    ),
                    None => "; the re-run under check_finite saw no non-finite op".to_string(),
                };
                let message = format!(
                    "step {} (epoch {}, batch {}): non-finite {}{origin}; state before the step saved to {} (report {})",
                    state.step,
                    state.epoch,
                    state.batch,
                    bad.what,
                    path.display(),
                    sidecar.display()
                );
                text.line(&format!("stopped: {message}"))?;
                return Err(MvsError::invalid("training", message));
            }
        };
        let t1 = Instant::now();
        state.step += 1;
        state.batch += 1;
        state.samples += config.batch_size as u64;
        let seconds = last_tick.elapsed().as_secs_f64();
        let mut row = Map::new();
        row.insert("epoch".into(), json!(state.epoch));
        row.insert("step".into(), json!(state.step));
        row.insert("lr".into(), json!(lr));
        figures_row(&figs, &mut row, false);
        row.insert("seconds".into(), json!(seconds));
        row.insert(
            "samples_per_s".into(),
            json!(config.batch_size as f64 / seconds.max(1e-9)),
        );
        row.insert("load_wait_s".into(), json!(load_wait));
        row.insert("load_s".into(), json!(batch.load_seconds));
        row.insert("compute_s".into(), json!(times.forward_backward));
        row.insert("update_s".into(), json!(times.other));
        train_log.write(&row)?;
        bar.update(state.step, || {
            format!(
                "loss {:.3}, abs [{:.1} {:.1} {:.1}] iv",
                figs.loss, figs.stage_abs_iv[0], figs.stage_abs_iv[1], figs.stage_abs_iv[2]
            )
        });
        summary.compute_seconds += times.forward_backward;
        summary.other_seconds += times.other + load_wait + t1.elapsed().as_secs_f64();

        let epoch_done = state.batch == bpe;
        if epoch_done {
            let finished = state.epoch;
            state.epoch += 1;
            state.batch = 0;
            let mut shown = state.clone();
            shown.epoch = finished;
            summary.last_val = run_validation(&mut net, &shown, "after", &mut val_log, &mut text)?;
            text.line(&format!(
                "epoch {finished} done at step {} ({:.1} s since start)",
                state.step,
                run_start.elapsed().as_secs_f64()
            ))?;
        } else if config.val_every.is_some_and(|k| state.step % k == 0) {
            summary.last_val = run_validation(&mut net, &state, "every", &mut val_log, &mut text)?;
        }
        let validated = epoch_done || config.val_every.is_some_and(|k| state.step % k == 0);
        if validated {
            if let Some(f) = &summary.last_val {
                if keep_if_best(&config.out, &tag, (&net, &adam, &state), f, &mut best)? {
                    text.line(&format!(
                        "best validation so far at step {}: >2iv {:.2} %; saved {}",
                        state.step,
                        100.0 * f.thres_iv[0],
                        best_checkpoint(&config.out).display()
                    ))?;
                }
            }
        }
        let periodic = config.save_every.is_some_and(|k| state.step % k == 0);
        let stop = stop_file(&config.out);
        let stop_requested = stop.is_file();
        if epoch_done || periodic || state.step == end || stop_requested {
            summary.last_checkpoint = Some(checkpoint(&net, &adam, &state)?);
            super::curves::write_curves(&config.out)?;
        }
        if stop_requested {
            std::fs::remove_file(&stop)
                .map_err(|e| MvsError::io(&stop, "removing the stop file", e))?;
            text.line(&format!(
                "stop file {} seen after step {}: checkpoint written, stopping",
                stop.display(),
                state.step
            ))?;
            break;
        }
        // Validation and checkpoints are not part of the next step's time.
        last_tick = Instant::now();
    }
    drop(loader);
    bar.finish();
    if state.step == total && state.batch != 0 {
        summary.last_val = run_validation(&mut net, &state, "end", &mut val_log, &mut text)?;
        if let Some(f) = &summary.last_val {
            keep_if_best(&config.out, &tag, (&net, &adam, &state), f, &mut best)?;
        }
        super::curves::write_curves(&config.out)?;
    }
    text.line(&format!(
        "{} at step {} (epoch {}, batch {}); {:.1} s",
        if state.step == total {
            "finished"
        } else {
            "stopped"
        },
        state.step,
        state.epoch,
        state.batch,
        run_start.elapsed().as_secs_f64()
    ))?;
    summary.steps = state.step;
    summary.epoch = state.epoch;
    Ok(summary)
}
