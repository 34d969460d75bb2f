//! `lamvs infer SCENE... --model WEIGHTS --out OUT`: the test recipe of
//! SPEC §8 over whole scenes (library: [`crate::infer`]).
//!
//! Every scene is validated before the first forward pass; then each
//! reference view's official files (SPEC §8.4) are written under
//! `OUT/<scene>/`, atomically, with a completion marker last, so a rerun
//! skips finished views and an interrupted run never leaves a truncated
//! file under a final name. `--shard i/n` lets a job array split the views.

use std::path::PathBuf;
use std::time::Instant;

use clap::{Args, ValueEnum};

use crate::check::{outputs_apart, places_in, Place, SCENE_READS};
use crate::cli::{parse_size, DepthLineArgs};
use crate::error::{MvsError, Result};
use crate::infer::outputs::WRITTEN;
use crate::infer::plan::scene_name;
use crate::infer::settings::{validate_max_size, validate_views};
use crate::infer::{
    load_model, plan_scene, read_scene_settings, resolve_scene, run_scene, write_manifest,
    InferSettings, Preset, SceneOverrides, Shard,
};
use crate::io::lock::{lock_output, LockMode};

/// The network and scene defaults (SPEC §8.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// DTU: N' = 5, N_t = 5, D = 48,32,8, ratios 4,1,0.5, at most 864x1152.
    Dtu,
    /// Tanks and Temples: N' = 11, N_t = 9, D = 96,64,16, ratios
    /// 2,0.5,0.25, per-scene size limits and confidence thresholds of SPEC
    /// 9.6 (keyed by scene folder name; 864x1152 for other scenes).
    Tanks,
}

/// The network and per-scene options of `lamvs infer`, shared with `lamvs
/// reconstruct` (flattened into both, so the flags are the same everywhere).
#[derive(Args, Debug, Clone)]
pub struct InferOptions {
    /// Network and scene defaults; the flags below override single values.
    #[arg(long, value_enum, default_value = "dtu")]
    pub preset: PresetArg,
    /// Test views N' per sample, reference included (any N' >= 2; the model
    /// adapts it to its N_t) [default: 5 (dtu), 11 (tanks)].
    #[arg(long)]
    pub views: Option<usize>,
    /// N_t, the views the model was trained with; must match the weights
    /// [default: 5 (dtu), 9 (tanks)].
    #[arg(long)]
    pub train_views: Option<usize>,
    /// The weights are the variance (early-aggregation) baseline of `lamvs train
    /// --variance-baseline` (SPEC §1.3) instead of LAMVSNet.
    #[arg(long)]
    pub variance_baseline: bool,
    /// Depth hypotheses per stage D1,D2,D3 (multiples of 8) [default:
    /// 48,32,8 (dtu), 96,64,16 (tanks)].
    #[arg(long, value_delimiter = ',')]
    pub ndepths: Option<Vec<usize>>,
    /// Hypothesis spacing ratios r1,r2,r3 in units of the base interval
    /// (r1 is unused, SPEC 5.6) [default: 4,1,0.5 (dtu), 2,0.5,0.25 (tanks)].
    #[arg(long, value_delimiter = ',')]
    pub ratios: Option<Vec<f32>>,
    #[command(flatten)]
    pub depth_line: DepthLineArgs,
    /// Largest network input HxW in pixels; images are shrunk into it and
    /// floored to multiples of 32 (SPEC 8.1) [default: 864x1152; tanks:
    /// the per-scene table].
    #[arg(long, value_parser = parse_size)]
    pub max_size: Option<(usize, usize)>,
    /// Reference views per forward pass; only views of equal size and
    /// depth step share one (results do not depend on it).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Let a reference view whose pair.txt entry lists fewer than the N' - 1
    /// sources the run takes repeat its first source (the reference test
    /// loader's rule); without it such a view is an error naming it.
    #[arg(long)]
    pub pad_sources: bool,
}

/// Arguments of `lamvs infer`.
#[derive(Args, Debug, Clone)]
pub struct InferArgs {
    /// Scene folders in the MVSNet test layout (pair.txt, cams/, images/).
    /// Each writes OUT/<folder name>/.
    #[arg(required = true)]
    pub scenes: Vec<PathBuf>,
    /// Weights: safetensors with the official parameter names (e.g. from
    /// `lamvs demo` or exported from PyTorch).
    #[arg(long)]
    pub model: PathBuf,
    /// Output root (created).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub options: InferOptions,
    /// JSON file of per-scene settings, e.g. {"Family": {"max_size":
    /// "1080x2048", "views": 11, "conf": [0.0, 0.6, 0.0]}}; overrides the
    /// preset and the flags for the scenes it names.
    #[arg(long)]
    pub scene_settings: Option<PathBuf>,
    /// Take only the reference views at positions k (0-based, pair.txt
    /// order) with k % n == i, in every scene; run i = 0..n-1 on n machines,
    /// then `lamvs fuse` once.
    #[arg(long, value_parser = Shard::parse, default_value = "0/1")]
    pub shard: Shard,
    /// Take only these reference view ids (comma-separated; each must be a
    /// reference view with sources in every scene given) [default: all].
    #[arg(long, value_delimiter = ',')]
    pub ref_ids: Option<Vec<usize>>,
    /// Redo views whose outputs are already complete.
    #[arg(long)]
    pub force: bool,
    /// Do not write the colour PNGs (pictures/).
    #[arg(long)]
    pub no_pictures: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl InferOptions {
    /// The run-wide settings of these options with weights `model` and
    /// output root `out` (all views, one shard, complete views kept,
    /// pictures written), validated.
    pub fn settings(&self, model: PathBuf, out: PathBuf) -> Result<InferSettings> {
        let mut settings = InferSettings {
            model,
            preset: Preset::Dtu,
            network: Preset::Dtu.network(),
            num_depth: 192,
            interval_scale: 1.06,
            out,
            batch: 1,
            shard: Shard::default(),
            ref_ids: None,
            force: false,
            pictures: true,
            pad_sources: false,
        };
        self.apply(&mut settings)?;
        Ok(settings)
    }

    /// Sets the preset, the network, `L`, the interval scale and the batch
    /// of `settings` from these options (the weights, the output folder and
    /// the run's view selection stay), and validates the result.
    pub fn apply(&self, settings: &mut InferSettings) -> Result<()> {
        let preset = match self.preset {
            PresetArg::Dtu => Preset::Dtu,
            PresetArg::Tanks => Preset::Tanks,
        };
        let mut network = preset.network();
        if let Some(n) = self.train_views {
            network.train_views = n;
        }
        if self.variance_baseline {
            network.aggregation = crate::model::Aggregation::Variance;
        }
        if let Some(d) = &self.ndepths {
            network.ndepths = d.as_slice().try_into().map_err(|_| {
                MvsError::invalid(
                    "ndepths",
                    format!("expected three values D1,D2,D3, got {}", d.len()),
                )
            })?;
        }
        if let Some(r) = &self.ratios {
            network.interval_ratios = r.as_slice().try_into().map_err(|_| {
                MvsError::invalid(
                    "ratios",
                    format!("expected three values r1,r2,r3, got {}", r.len()),
                )
            })?;
        }
        settings.preset = preset;
        settings.network = network;
        settings.num_depth = self.depth_line.num_depth;
        settings.interval_scale = self.depth_line.interval_scale;
        settings.batch = self.batch;
        // a command whose own default pads (reconstruct, demo) keeps padding
        settings.pad_sources |= self.pad_sources;
        settings.validate()
    }

    /// `--views` and `--max-size`, checked.
    pub fn overrides(&self) -> Result<SceneOverrides> {
        Ok(SceneOverrides {
            n_views: self.views.map(validate_views).transpose()?,
            max_size: self.max_size.map(validate_max_size).transpose()?,
        })
    }
}

/// The run-wide settings from the arguments.
pub fn settings_from_args(args: &InferArgs) -> Result<InferSettings> {
    let mut settings = args
        .options
        .settings(args.model.clone(), args.out.clone())?;
    settings.shard = args.shard;
    settings.ref_ids = args.ref_ids.clone();
    settings.force = args.force;
    settings.pictures = !args.no_pictures;
    settings.validate()?;
    Ok(settings)
}

/// `1 view`, `2 views`.
fn count(n: usize, what: &str) -> String {
    let plural = if what.ends_with('s') { "es" } else { "s" };
    format!("{n} {what}{}", if n == 1 { "" } else { plural })
}

/// Runs `lamvs infer`.
pub fn run(args: &InferArgs) -> Result<()> {
    let start = Instant::now();
    let settings = settings_from_args(args)?;
    let overrides = args.options.overrides()?;
    let file = args
        .scene_settings
        .as_deref()
        .map(read_scene_settings)
        .transpose()?;

    // 1. Model and every scene checked before any work.
    let mut model = load_model(&settings.model, &settings.network)?;
    let mut plans = Vec::with_capacity(args.scenes.len());
    for dir in &args.scenes {
        let name = scene_name(dir)?;
        let scene = resolve_scene(settings.preset, &overrides, file.as_ref(), &name);
        let plan = plan_scene(dir, &scene, &settings, &model.digest)?;
        if let Some(other) = plans
            .iter()
            .find(|p: &&crate::infer::ScenePlan| p.name == plan.name)
        {
            return Err(MvsError::dataset(
                dir,
                format!(
                    "has the same folder name as {}; both would write {}",
                    other.dir.display(),
                    plan.out_dir.display()
                ),
            ));
        }
        plans.push(plan);
    }
    // No scene's outputs may overwrite an input: `--out` set to a scene's
    // parent folder would write SCENE/cams itself.
    let mut inputs = vec![Place::new("--model", &settings.model)];
    inputs.extend(
        args.scene_settings
            .as_ref()
            .map(|p| Place::new("--scene-settings", p)),
    );
    let mut outputs = Vec::new();
    for plan in &plans {
        inputs.extend(places_in("SCENE", &plan.dir, SCENE_READS));
        outputs.extend(places_in("--out", &plan.out_dir, WRITTEN));
    }
    outputs_apart(&inputs, &outputs)?;
    // The largest network input of each scene must fit in memory.
    for plan in &plans {
        if let Some(&(h, w)) = plan.selected().map(|v| &v.size).max_by_key(|(h, w)| h * w) {
            crate::check::fits_in_memory(
                "max_size",
                &format!(
                    "inference of {} at {h}x{w}, {} views, batch {}",
                    plan.name, plan.settings.n_views, settings.batch
                ),
                crate::check::network_bytes(
                    &settings.network,
                    settings.batch,
                    plan.settings.n_views,
                    h,
                    w,
                    false,
                ),
            )?;
        }
    }
    // One run at a time writes --out; shards of one job array share it
    // (disjoint view files, identical manifests).
    let mode = if settings.shard.count > 1 {
        LockMode::Shared
    } else {
        LockMode::Exclusive
    };
    let _lock = lock_output("out", &settings.out, "lamvs infer", mode)?;
    for plan in &plans {
        write_manifest(plan, &settings, &model)?;
    }
    let n = &settings.network;
    println!(
        "model {}: N_t = {}, D = {:?}, ratios {:?}; batch {}, shard {}/{}",
        settings.model.display(),
        n.train_views,
        n.ndepths,
        n.interval_ratios,
        settings.batch,
        settings.shard.index,
        settings.shard.count
    );
    for plan in &plans {
        let selected = plan.selected().count();
        let complete = plan.selected().filter(|v| v.complete).count();
        let mut sizes: Vec<(usize, usize)> = plan.views.iter().map(|v| v.size).collect();
        sizes.sort();
        sizes.dedup();
        let sizes: Vec<String> = sizes.iter().map(|(h, w)| format!("{h}x{w}")).collect();
        println!(
            "scene {}: {} reference views, {selected} in this run ({complete} complete{}), N' = {}, input {}",
            plan.name,
            plan.views.len(),
            if settings.force && complete > 0 { ", redone by --force" } else { "" },
            plan.settings.n_views,
            sizes.join(", ")
        );
    }

    // 2. The views.
    let total: usize = plans.iter().map(|p| p.todo(settings.force).len()).sum();
    let bar = super::progress_bar(
        total as u64,
        args.quiet,
        "{msg} [{bar:30}] {pos}/{len} views, {elapsed} elapsed, eta {eta}",
    );
    let (mut inferred, mut skipped) = (0, 0);
    for plan in &plans {
        let summary = run_scene(&mut model.net, plan, &settings, &mut |r| {
            bar.set_message(format!(
                "{} {:08} {:.2} s/view",
                r.scene, r.ref_id, r.seconds
            ));
            bar.inc(1);
        })?;
        bar.suspend(|| {
            println!(
                "{}: {} inferred in {:.1} s ({:.2} s per view, {}), {} skipped (complete) -> {}",
                summary.scene,
                count(summary.inferred, "view"),
                summary.seconds,
                summary.seconds / summary.inferred.max(1) as f64,
                count(summary.passes, "forward pass"),
                summary.skipped,
                summary.out_dir.display()
            )
        });
        inferred += summary.inferred;
        skipped += summary.skipped;
    }
    bar.finish_and_clear();
    println!(
        "done: {} inferred, {skipped} skipped, {}, {:.1} s",
        count(inferred, "view"),
        count(plans.len(), "scene"),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
