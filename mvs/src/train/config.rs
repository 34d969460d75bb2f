//! [`TrainConfig`]: every setting of a training run, resolved (recipe
//! defaults filled in), with its unit and check.

use std::path::PathBuf;

use layers::{Decay, LrSchedule};
use serde_json::{json, Value};

use crate::error::{MvsError, Result};
use crate::model::{Aggregation, LamvsConfig};

/// Which dataset layout `data` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// DTU training layout (`Cameras/`, `Rectified/`, `Depths_raw/`; SPEC §10.6).
    Dtu,
    /// BlendedMVS low-res layout (`{scene}/blended_images/`, `cams/`, `rendered_depth_maps/`).
    Blended,
    /// No files: `lamvs synth` scenes rendered in memory by seed
    /// ([`crate::synth::SynthCorpus`], settings in [`SynthData`]).
    Synth,
}

impl Layout {
    pub fn name(self) -> &'static str {
        match self {
            Layout::Dtu => "dtu",
            Layout::Blended => "blended",
            Layout::Synth => "synth",
        }
    }
}

/// The in-memory synthetic corpus of [`Layout::Synth`]: training scenes
/// have seeds `first_seed … first_seed + scenes − 1`, validation scenes the
/// next `val_scenes` seeds (held out: never trained on).
#[derive(Debug, Clone, PartialEq)]
pub struct SynthData {
    /// Seed of training scene 0.
    pub first_seed: u64,
    /// Training scenes (each `cameras` samples per epoch). Count.
    pub scenes: usize,
    /// Held-out validation scenes. Count.
    pub val_scenes: usize,
    /// Rendered image size `H × W`, pixels (multiples of 32; `crop` cuts windows from it).
    pub size: (usize, usize),
    /// Cameras per scene (`lamvs synth --views`). Count, > N.
    pub cameras: usize,
    /// Share of scenes (by seed) that are studio scenes
    /// ([`crate::synth::studio`]), in 0..=1. Default 0.
    pub studio: f64,
}

impl Default for SynthData {
    fn default() -> Self {
        SynthData {
            first_seed: 1000,
            scenes: 1000,
            val_scenes: 2,
            size: (128, 160),
            cameras: 16,
            studio: 0.0,
        }
    }
}

impl SynthData {
    /// The corpus of the training (`training = true`) or validation scenes.
    pub fn corpus_config(
        &self,
        training: bool,
        views: usize,
        num_depth: usize,
        lights: &[usize],
        shuffle_views: bool,
        cache_mib: usize,
    ) -> crate::synth::CorpusConfig {
        let (first, scenes) = if training {
            (self.first_seed, self.scenes)
        } else {
            (
                self.first_seed.wrapping_add(self.scenes as u64),
                self.val_scenes,
            )
        };
        let mut c = crate::synth::CorpusConfig::new(first, scenes, self.size.0, self.size.1, views);
        c.cache_bytes = cache_mib.saturating_mul(1 << 20);
        c.synth.views = self.cameras;
        c.synth.studio = self.studio;
        c.num_depth = num_depth;
        c.lights = lights.to_vec();
        c.shuffle_views = shuffle_views;
        c
    }
}

/// The published recipes (SPEC §7.1, §7.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recipe {
    /// DTU: N = 5, L = 192, D = (48, 32, 8), ratios (4, 1, 0.5), lr 1e-3,
    /// ×0.5 at epochs 10, 12, 14, 16 epochs, batch 16 (4 GPUs × 4).
    Dtu,
    /// BlendedMVS fine-tuning: N = 9, L = 128, D = (96, 64, 16), ratios
    /// (2, 0.5, 0.25), lr 1e-4, ×0.5 at epochs 6, 8, 10 epochs, batch 4,
    /// colour-jitter + motion-blur augmentation.
    Blended,
}

impl Recipe {
    pub fn name(self) -> &'static str {
        match self {
            Recipe::Dtu => "dtu",
            Recipe::Blended => "blended",
        }
    }

    /// The recipe's network: `N = N_t`, `D_s`, `r_s` (the DTU network, or
    /// [`LamvsConfig::blended`]).
    pub fn network(self) -> LamvsConfig {
        match self {
            Recipe::Dtu => LamvsConfig::default(),
            Recipe::Blended => LamvsConfig::blended(),
        }
    }

    pub fn num_depth(self) -> usize {
        match self {
            Recipe::Dtu => 192,
            Recipe::Blended => 128,
        }
    }

    pub fn epochs(self) -> u64 {
        match self {
            Recipe::Dtu => 16,
            Recipe::Blended => 10,
        }
    }

    /// The recipe's step schedule in epochs.
    pub fn schedule(self) -> LrSchedule {
        match self {
            Recipe::Dtu => LrSchedule::dtu(),
            Recipe::Blended => LrSchedule::blended_mvs(),
        }
    }
}

/// `step` (multi-step ×0.5, the recipes) or `cosine` (SPEC §7.1's unused
/// alternative, down to `lr · 0.5³`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScheduleKind {
    Step,
    Cosine,
}

/// The time axis of the schedule: recipe epochs, or the fraction of
/// `max_steps` (the recipe's epochs mapped onto the run: a milestone at
/// epoch `m` of `E` falls at step `m/E · max_steps`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScheduleUnit {
    Epochs,
    MaxSteps,
}

/// Where the initial weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum InitWeights {
    /// PyTorch's default initialisation from the seed (SPEC §3.6).
    Random,
    /// A safetensors file with the official names, loaded strictly, except
    /// that a `cost_regularization.{s}.conv0.conv.weight` of another view
    /// count (the 5-view → 9-view conflict of SPEC §7.3) is adapted by the
    /// documented policy of [`super::adapt_conv0`].
    Safetensors(PathBuf),
}

/// A training run, every default resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Dataset root.
    pub data: PathBuf,
    pub layout: Layout,
    pub recipe: Recipe,
    /// Training scans / scenes.
    pub train_list: Vec<String>,
    /// Validation scans / scenes (empty: no validation; ignored by `Synth`).
    pub val_list: Vec<String>,
    /// The synthetic corpus (used by [`Layout::Synth`] only).
    pub synth: SynthData,
    /// At most this many validation samples, evenly spread over the list
    /// (0 = all). Count.
    pub val_samples: usize,
    /// The network (N_t, D_s, ratios, aggregation, loss weights).
    pub model: LamvsConfig,
    /// Hypothesis list length L. Count.
    pub num_depth: usize,
    /// Factor on the cameras' depth interval. Default 1.06.
    pub interval_scale: f64,
    /// DTU lighting indices enumerated per reference view.
    pub lights: Vec<usize>,
    /// Permute the selected sources per sample (SPEC §5.3).
    pub shuffle_views: bool,
    /// BlendedMVS colour jitter + motion blur on training samples.
    pub augment: bool,
    /// Epochs (passes over the training samples). Count.
    pub epochs: u64,
    /// Samples per optimiser step B (BN statistics over the batch). Count.
    pub batch_size: usize,
    /// Training window `H × W` (random offset per sample; centred for
    /// validation); `None` = the full images. Pixels, multiples of 32.
    pub crop: Option<(usize, usize)>,
    /// Learning-rate schedule in `schedule_unit` time.
    pub schedule: LrSchedule,
    pub schedule_kind: ScheduleKind,
    pub schedule_unit: ScheduleUnit,
    /// Adam β1, β2, ε, weight decay (SPEC §7.1: 0.9, 0.999, 1e-8, 0).
    pub adam: layers::AdamConfig,
    /// Master seed: initial weights, data order, view shuffles, crops.
    pub seed: u64,
    /// Worker threads of the compute pool. Count.
    pub threads: usize,
    /// Stop after this many optimiser steps in total.
    pub max_steps: Option<u64>,
    /// Checkpoint every K optimiser steps (besides every epoch).
    pub save_every: Option<u64>,
    /// Validate every K optimiser steps (besides every epoch end). Not a
    /// setting of the run's numbers: validation runs in eval mode under
    /// no-grad and draws no training randomness, so it may change on resume.
    pub val_every: Option<u64>,
    /// Memory for the synthetic corpus's rendered pixels kept between
    /// epochs ([`crate::synth::CorpusConfig::cache_bytes`]), MiB. Not a
    /// setting of the run's numbers (samples are identical either way), so
    /// it may change on resume. Default 4096.
    pub render_cache_mib: usize,
    /// End this invocation after this global step (the run's schedule is
    /// unaffected; `resume` continues it).
    pub stop_after: Option<u64>,
    pub init: InitWeights,
    /// Run folder: logs, curves, checkpoints.
    pub out: PathBuf,
    /// A checkpoint of this run to continue from.
    pub resume: Option<PathBuf>,
    /// A checkpoint of another run to branch from: its weights, Adam state
    /// and step, with this run's data settings ([`super::state::fork_checkpoint`]).
    pub fork: Option<PathBuf>,
    /// Clear the previous run's files from `out` (those of
    /// [`super::run::RUN_FILES`], nothing else) before starting; without it
    /// a folder holding a run is refused unless `resume` or `fork` is set.
    pub force: bool,
    /// No progress bar.
    pub quiet: bool,
}

impl TrainConfig {
    /// The recipe's defaults on `data` / `layout` with the given lists.
    pub fn new(
        data: impl Into<PathBuf>,
        layout: Layout,
        recipe: Recipe,
        train_list: Vec<String>,
        val_list: Vec<String>,
        out: impl Into<PathBuf>,
    ) -> Self {
        let model = recipe.network();
        TrainConfig {
            data: data.into(),
            layout,
            recipe,
            train_list,
            val_list,
            synth: SynthData::default(),
            val_samples: 0,
            model,
            num_depth: recipe.num_depth(),
            interval_scale: 1.06,
            lights: (0..7).collect(),
            shuffle_views: true,
            augment: recipe == Recipe::Blended,
            epochs: recipe.epochs(),
            batch_size: match recipe {
                Recipe::Dtu => 16,
                Recipe::Blended => 4,
            },
            crop: None,
            schedule: recipe.schedule(),
            schedule_kind: ScheduleKind::Step,
            schedule_unit: ScheduleUnit::Epochs,
            adam: layers::AdamConfig {
                lr: recipe.schedule().base_lr,
                ..layers::AdamConfig::default()
            },
            seed: 0,
            threads: 2,
            max_steps: None,
            save_every: None,
            val_every: None,
            render_cache_mib: 4096,
            stop_after: None,
            init: InitWeights::Random,
            out: out.into(),
            resume: None,
            fork: None,
            force: false,
            quiet: true,
        }
    }

    /// The recipe's schedule (in epochs) for `kind` and `unit`:
    /// `Epochs` keeps it; `MaxSteps` divides every epoch figure by the
    /// recipe's epoch count, so it is a fraction of the run.
    pub fn recipe_schedule(recipe: Recipe, kind: ScheduleKind, unit: ScheduleUnit) -> LrSchedule {
        let mut s = recipe.schedule();
        let span = recipe.epochs() as f64;
        if kind == ScheduleKind::Cosine {
            s.decay = Decay::Cosine {
                end: span,
                min_factor: 0.125,
            };
        }
        if unit == ScheduleUnit::MaxSteps {
            s.warmup_epochs /= span;
            s.decay = match s.decay {
                Decay::Steps { milestones, gamma } => Decay::Steps {
                    milestones: milestones.iter().map(|m| m / span).collect(),
                    gamma,
                },
                Decay::Cosine { end, min_factor } => Decay::Cosine {
                    end: end / span,
                    min_factor,
                },
            };
        }
        s
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.schedule.validate()?;
        self.adam.validate()?;
        if self.train_list.is_empty() && self.layout != Layout::Synth {
            return Err(MvsError::invalid("list", "no training scans / scenes"));
        }
        if self.batch_size == 0 {
            return Err(MvsError::invalid("batch_size", "need B >= 1"));
        }
        if self.epochs == 0 {
            return Err(MvsError::invalid("epochs", "need at least 1 epoch"));
        }
        crate::check::threads("threads", self.threads)?;
        if self.max_steps == Some(0)
            || self.save_every == Some(0)
            || self.val_every == Some(0)
            || self.stop_after == Some(0)
        {
            return Err(MvsError::invalid(
                "max_steps",
                "--max-steps, --save-every, --val-every and --stop-after must be >= 1",
            ));
        }
        if self.resume.is_some() && self.fork.is_some() {
            return Err(MvsError::invalid(
                "fork",
                "--fork starts a new run from another run's checkpoint; --resume continues this one: give one",
            ));
        }
        if self.force && self.resume.is_some() {
            return Err(MvsError::invalid(
                "force",
                "--force clears the run folder that --resume continues: give one",
            ));
        }
        if self.schedule_unit == ScheduleUnit::MaxSteps && self.max_steps.is_none() {
            return Err(MvsError::invalid(
                "schedule_unit",
                "a schedule in fractions of --max-steps needs --max-steps",
            ));
        }
        if let Some((h, w)) = self.crop {
            if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
                return Err(MvsError::invalid(
                    "crop",
                    format!("need positive multiples of 32, got {h}x{w}"),
                ));
            }
        }
        if self.layout == Layout::Synth && self.crop.is_none() {
            let (h, w) = self.synth.size;
            if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
                return Err(MvsError::invalid(
                    "synth_size",
                    format!(
                        "the network needs positive multiples of 32, got {h}x{w} (or give --crop)"
                    ),
                ));
            }
        }
        if self.layout == Layout::Synth {
            for training in [true, false] {
                let c = self.synth.corpus_config(
                    training,
                    self.model.train_views,
                    self.num_depth,
                    &self.lights,
                    self.shuffle_views,
                    self.render_cache_mib,
                );
                if training || self.synth.val_scenes > 0 {
                    c.validate()?;
                }
            }
        }
        if self.layout != Layout::Blended && self.lights.iter().any(|&l| l > 6) {
            return Err(MvsError::invalid("lights", "DTU lights are 0..=6"));
        }
        if self.model.aggregation == Aggregation::Late && self.model.train_views < 3 {
            return Err(MvsError::invalid(
                "views",
                "the training loaders need N >= 3 views",
            ));
        }
        Ok(())
    }

    /// The checkpoint's model tag: architecture, N_t, D_s and ratios (a
    /// checkpoint of another network is refused on resume).
    pub fn model_tag(&self) -> String {
        model_tag(&self.model)
    }

    /// The settings that decide the run's numbers (everything but output,
    /// resume and display options), as JSON: written to the log and into
    /// every checkpoint, and compared on resume.
    pub fn settings(&self) -> Value {
        json!({
            "data": crate::io::path_text(&self.data),
            "layout": self.layout.name(),
            "recipe": self.recipe.name(),
            "train_list": self.train_list,
            "val_list": self.val_list,
            "synth": (self.layout == Layout::Synth).then(|| {
                let mut synth = json!({
                    "first_seed": self.synth.first_seed,
                    "scenes": self.synth.scenes,
                    "val_scenes": self.synth.val_scenes,
                    "size": format!("{}x{}", self.synth.size.0, self.synth.size.1),
                    "cameras": self.synth.cameras,
                });
                // Only when used, so runs from before the option resume unchanged.
                if self.synth.studio > 0.0 {
                    synth["studio"] = json!(self.synth.studio);
                }
                synth
            }),
            "val_samples": self.val_samples,
            "model": model_tag(&self.model),
            "loss_weights": self.model.stage_loss_weights,
            "num_depth": self.num_depth,
            "interval_scale": self.interval_scale,
            "lights": self.lights,
            "shuffle_views": self.shuffle_views,
            "augment": self.augment,
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "crop": self.crop.map(|(h, w)| format!("{h}x{w}")),
            "lr": self.schedule.base_lr,
            "schedule": format!("{:?}", self.schedule),
            "schedule_unit": match self.schedule_unit {
                ScheduleUnit::Epochs => "epochs",
                ScheduleUnit::MaxSteps => "fraction of max_steps",
            },
            "adam": format!("{:?}", self.adam),
            "seed": self.seed,
            "threads": self.threads,
            "max_steps": self.max_steps,
            "init": match &self.init {
                InitWeights::Random => "random".to_string(),
                InitWeights::Safetensors(p) => crate::io::path_text(p),
            },
        })
    }
}

/// `lamvsnet-{late|variance}-nt{N_t}-d{D1}.{D2}.{D3}-r{r1}.{r2}.{r3}`.
pub fn model_tag(model: &LamvsConfig) -> String {
    let agg = match model.aggregation {
        Aggregation::Late => "late",
        Aggregation::Variance => "variance",
    };
    let [d1, d2, d3] = model.ndepths;
    let [r1, r2, r3] = model.interval_ratios;
    format!(
        "lamvsnet-{agg}-nt{}-d{d1}.{d2}.{d3}-r{r1}_{r2}_{r3}",
        model.train_views
    )
}
