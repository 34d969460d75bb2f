//! `lamvs train`: train LAMVSNet on a DTU or BlendedMVS layout (SPEC §7).

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use crate::cli::parse_size;
use crate::data::lists::{blended_val, dtu_test, dtu_train, read_list};
use crate::error::{MvsError, Result};
use crate::model::Aggregation;
use crate::train::{
    train, InitWeights, Layout, Recipe, ScheduleKind, ScheduleUnit, SynthData, TrainConfig,
};
use layers::Decay;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LayoutArg {
    /// DTU training layout (Cameras/, Rectified/, Depths_raw/).
    Dtu,
    /// BlendedMVS layout ({scene}/blended_images/, cams/, rendered_depth_maps/).
    Blended,
    /// No files: `lamvs synth` scenes rendered in memory by seed (--synth-* options);
    /// validation on held-out scenes (the seeds after the training ones).
    Synth,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RecipeArg {
    /// SPEC §7.1: N 5, L 192, D 48/32/8, lr 1e-3, x0.5 at epochs 10/12/14, 16 epochs, batch 16.
    Dtu,
    /// SPEC §7.3: N 9, L 128, D 96/64/16, lr 1e-4, x0.5 at epochs 6/8, 10 epochs, batch 4, augmentation.
    Blended,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScheduleArg {
    /// Warm-up, then x0.5 at each milestone.
    Step,
    /// Warm-up, then cosine down to lr * 0.5^3 at the end of the run.
    Cosine,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum UnitArg {
    /// Milestones in epochs if --max-steps is absent, else in fractions of --max-steps.
    Auto,
    /// Milestones and warm-up in epochs (the recipe).
    Epochs,
    /// Milestones and warm-up as fractions of --max-steps (recipe epoch / recipe epochs).
    MaxSteps,
}

/// Arguments of `lamvs train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Dataset root folder (required for dtu and blended; not used by synth).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Layout of --data.
    #[arg(long, value_enum, default_value = "dtu")]
    pub layout: LayoutArg,
    /// Training list file, one scan / scene per line [default: the built-in DTU
    /// training list (79 scans) for dtu; required for blended].
    #[arg(long)]
    pub list: Option<PathBuf>,
    /// Validation list file [default: the DTU test list (SPEC §7.4) for dtu, the
    /// BlendedMVS validation list for blended].
    #[arg(long)]
    pub val_list: Option<PathBuf>,
    /// No validation at all.
    #[arg(long, conflicts_with = "val_list")]
    pub no_val: bool,
    /// synth: training scenes (seeds --synth-seed ..), each --synth-cameras samples per epoch.
    #[arg(long, default_value_t = 1000)]
    pub synth_scenes: usize,
    /// synth: held-out validation scenes (the seeds right after the training scenes).
    #[arg(long, default_value_t = 2)]
    pub synth_val_scenes: usize,
    /// synth: seed of the first training scene.
    #[arg(long, default_value_t = 1000)]
    pub synth_seed: u64,
    /// synth: rendered image size HxW in pixels (multiples of 32; --crop cuts windows from it).
    #[arg(long, default_value = "128x160", value_parser = parse_size)]
    pub synth_size: (usize, usize),
    /// synth: cameras per scene (each is a reference view once per epoch).
    #[arg(long, default_value_t = 16)]
    pub synth_cameras: usize,
    /// synth: share (0..1) of scenes that are studio scenes (`lamvs synth --preset
    /// studio`: a ring of cameras around one weakly textured, shaded object on a dark
    /// or uniform ground); the validation scenes follow the same share.
    #[arg(long, default_value_t = 0.0)]
    pub synth_studio: f64,
    /// Validation samples, evenly spread over the validation list (0 = all of them).
    #[arg(long, default_value_t = 50)]
    pub val_samples: usize,
    /// Recipe whose defaults apply (SPEC §7.1 DTU, §7.3 BlendedMVS fine-tuning).
    #[arg(long, value_enum, default_value = "dtu")]
    pub recipe: RecipeArg,
    /// Epochs [default: recipe, 16 / 10].
    #[arg(long)]
    pub epochs: Option<u64>,
    /// Batch size B >= 1, samples per optimiser step (BN over the batch) [default: recipe, 16 / 4].
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Views per sample N = the model's N_t [default: recipe, 5 / 9].
    #[arg(long)]
    pub views: Option<usize>,
    /// Depth hypotheses per stage, coarse to fine [default: recipe, 48,32,8 / 96,64,16].
    #[arg(long, value_delimiter = ',')]
    pub ndepths: Option<Vec<usize>>,
    /// Hypothesis list length L [default: recipe, 192 / 128].
    #[arg(long)]
    pub num_depth: Option<usize>,
    /// Variance (early) aggregation baseline instead of LAMVSNet's late aggregation.
    #[arg(long)]
    pub variance_baseline: bool,
    /// View shuffle of the selected sources per sample (SPEC §5.3): on or off.
    // `Set`: a `bool` field is otherwise a value-less flag, and `off` is refused.
    #[arg(long, default_value = "on", value_parser = parse_on_off, action = clap::ArgAction::Set)]
    pub shuffle_views: bool,
    /// DTU lighting indices per reference view (comma-separated, 0..=6).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3,4,5,6")]
    pub lights: Vec<usize>,
    /// BlendedMVS colour jitter + motion blur on training samples [default: on for the blended recipe].
    #[arg(long, value_parser = parse_on_off)]
    pub augment: Option<bool>,
    /// Stage loss weights w1,w2,w3 (unitless).
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,2")]
    pub loss_weights: Vec<f32>,
    /// Base learning rate after warm-up [default: recipe, 1e-3 / 1e-4].
    #[arg(long)]
    pub lr: Option<f64>,
    /// Learning-rate decay after the warm-up.
    #[arg(long, value_enum, default_value = "step")]
    pub schedule: ScheduleArg,
    /// Time axis of the schedule (milestones, warm-up, cosine end).
    #[arg(long, value_enum, default_value = "auto")]
    pub schedule_unit: UnitArg,
    /// Milestones in the schedule's unit (comma-separated) [default: the recipe's
    /// 10,12,14 / 6,8 epochs, or those divided by the recipe's epochs as fractions].
    #[arg(long, value_delimiter = ',')]
    pub milestones: Option<Vec<f64>>,
    /// Warm-up length in the schedule's unit [default: 0.2 epochs, or 0.2 / recipe epochs].
    #[arg(long)]
    pub warmup: Option<f64>,
    /// Training crop HxW in pixels (multiples of 32): a random window per sample
    /// (offset a multiple of 4); validation takes the centred window [default: full images].
    #[arg(long, value_parser = parse_size)]
    pub crop: Option<(usize, usize)>,
    /// Compute threads, 1..=256 (RAYON_NUM_THREADS, bounded the same way, sets the
    /// other commands' pools).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Master seed: initial weights, sample order, view shuffles, crops.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop after N optimiser steps in total (all epochs) [default: epochs x batches per epoch].
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Also checkpoint every K optimiser steps (every epoch end always) [default: epochs only].
    #[arg(long)]
    pub save_every: Option<u64>,
    /// Also validate every K optimiser steps (every epoch end always) [default: epochs
    /// only]. The best validation so far (final-stage share > 2 intervals) is kept as
    /// checkpoints/best.ckpt with checkpoints/best.json. May change on --resume.
    #[arg(long)]
    pub val_every: Option<u64>,
    /// Memory in MiB for the rendered pixels of --layout synth, kept between epochs so
    /// later epochs skip rendering (about 8 bytes per pixel of every sample's views
    /// and depth; 0: render every time). Speed only: the samples are identical either
    /// way, so it may change on --resume.
    #[arg(long, default_value_t = 4096)]
    pub render_cache_mib: usize,
    /// End this invocation after global step N without changing the run's plan
    /// (continue later with --resume). To stop a running invocation instead,
    /// `touch OUT/STOP`: it writes a checkpoint after the current step and ends.
    #[arg(long)]
    pub stop_after: Option<u64>,
    /// Initial weights: a safetensors file with the official names (e.g. the DTU
    /// model for the BlendedMVS fine-tune; conv0 of another view count is tiled,
    /// see docs/training.md) [default: PyTorch default init from --seed].
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Continue a run from one of its checkpoints (e.g. RUN_DIR/checkpoints/last.ckpt);
    /// the other options must match the run's.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Start a new run (in a new --out) from a checkpoint of another run: its
    /// weights, optimiser state and step (so the learning-rate schedule continues),
    /// with this invocation's data settings (corpus, crop, lights, augmentation);
    /// every other setting must match the parent's. The parent's logs up to that
    /// step are copied. For pilots that compare data from one checkpoint.
    #[arg(long, conflicts_with_all = ["resume", "init"])]
    pub fork: Option<PathBuf>,
    /// Run folder: log.txt, settings.json, train.jsonl, val.jsonl, curves.png, checkpoints/.
    /// A folder that already holds a run is refused unless --resume, --fork or --force
    /// is given.
    #[arg(long)]
    pub out: PathBuf,
    /// --out holds an earlier run: remove that run's files first (checkpoints/,
    /// log.txt, settings.json, train/val .jsonl, curves.png; nothing else in
    /// the folder is touched). Done only after every setting and input has been
    /// checked, so a refused run deletes nothing.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

fn parse_on_off(text: &str) -> std::result::Result<bool, String> {
    match text {
        "on" | "true" | "yes" => Ok(true),
        "off" | "false" | "no" => Ok(false),
        _ => Err(format!("expected on or off, got `{text}`")),
    }
}

/// The resolved configuration of `args`.
pub fn config_from_args(args: &TrainArgs) -> Result<TrainConfig> {
    let layout = match args.layout {
        LayoutArg::Dtu => Layout::Dtu,
        LayoutArg::Blended => Layout::Blended,
        LayoutArg::Synth => Layout::Synth,
    };
    let data = match (&args.data, layout) {
        (Some(d), _) => d.clone(),
        (None, Layout::Synth) => PathBuf::new(),
        (None, _) => {
            return Err(MvsError::invalid(
                "data",
                "--data is required for the dtu and blended layouts",
            ))
        }
    };
    let recipe = match args.recipe {
        RecipeArg::Dtu => Recipe::Dtu,
        RecipeArg::Blended => Recipe::Blended,
    };
    let train_list = match (&args.list, layout) {
        (Some(p), _) => read_list(p)?,
        (None, Layout::Dtu) => dtu_train(),
        (None, Layout::Blended) => {
            return Err(MvsError::invalid(
                "list",
                "the blended layout needs --list (its training scenes)",
            ))
        }
        (None, Layout::Synth) => Vec::new(),
    };
    let val_list = match (&args.val_list, args.no_val, layout) {
        (_, true, _) => Vec::new(),
        (Some(p), _, _) => read_list(p)?,
        (None, _, Layout::Dtu) => dtu_test(),
        (None, _, Layout::Blended) => blended_val(),
        (None, _, Layout::Synth) => Vec::new(),
    };
    let mut c = TrainConfig::new(&data, layout, recipe, train_list, val_list, &args.out);
    c.synth = SynthData {
        first_seed: args.synth_seed,
        scenes: args.synth_scenes,
        val_scenes: if args.no_val {
            0
        } else {
            args.synth_val_scenes
        },
        size: args.synth_size,
        cameras: args.synth_cameras,
        studio: args.synth_studio,
    };
    c.val_samples = args.val_samples;
    if let Some(e) = args.epochs {
        c.epochs = e;
    }
    if let Some(b) = args.batch_size {
        c.batch_size = b;
    }
    if let Some(v) = args.views {
        c.model.train_views = v;
    }
    if let Some(d) = &args.ndepths {
        let &[d1, d2, d3] = d.as_slice() else {
            return Err(MvsError::invalid(
                "ndepths",
                format!("need 3 counts, got {d:?}"),
            ));
        };
        c.model.ndepths = [d1, d2, d3];
    }
    if let Some(l) = args.num_depth {
        c.num_depth = l;
    }
    if args.variance_baseline {
        c.model.aggregation = Aggregation::Variance;
    }
    c.shuffle_views = args.shuffle_views;
    c.lights = args.lights.clone();
    if let Some(a) = args.augment {
        c.augment = a;
    }
    c.model.stage_loss_weights = [
        args.loss_weights[0],
        args.loss_weights[1],
        args.loss_weights[2],
    ];
    c.schedule_kind = match args.schedule {
        ScheduleArg::Step => ScheduleKind::Step,
        ScheduleArg::Cosine => ScheduleKind::Cosine,
    };
    c.schedule_unit = match (args.schedule_unit, args.max_steps) {
        (UnitArg::Epochs, _) | (UnitArg::Auto, None) => ScheduleUnit::Epochs,
        (UnitArg::MaxSteps, _) | (UnitArg::Auto, Some(_)) => ScheduleUnit::MaxSteps,
    };
    let mut schedule = TrainConfig::recipe_schedule(recipe, c.schedule_kind, c.schedule_unit);
    // The cosine ends with the run: --epochs, or 1.0 of --max-steps.
    if let Decay::Cosine { end, .. } = &mut schedule.decay {
        *end = match c.schedule_unit {
            ScheduleUnit::Epochs => c.epochs as f64,
            ScheduleUnit::MaxSteps => 1.0,
        };
    }
    if let Some(lr) = args.lr {
        schedule.base_lr = lr;
    }
    if let Some(w) = args.warmup {
        schedule.warmup_epochs = w;
    }
    if let Some(m) = &args.milestones {
        match &mut schedule.decay {
            Decay::Steps { milestones, .. } => *milestones = m.clone(),
            Decay::Cosine { .. } => {
                return Err(MvsError::invalid(
                    "milestones",
                    "--milestones applies to --schedule step only",
                ))
            }
        }
    }
    c.adam.lr = schedule.base_lr;
    c.schedule = schedule;
    c.crop = args.crop;
    c.threads = args.threads;
    c.seed = args.seed;
    c.max_steps = args.max_steps;
    c.save_every = args.save_every;
    c.val_every = args.val_every;
    c.render_cache_mib = args.render_cache_mib;
    c.stop_after = args.stop_after;
    c.init = match &args.init {
        Some(p) => InitWeights::Safetensors(p.clone()),
        None => InitWeights::Random,
    };
    c.resume = args.resume.clone();
    c.fork = args.fork.clone();
    c.force = args.force;
    c.quiet = args.quiet;
    c.validate()?;
    Ok(c)
}

/// Runs `lamvs train`.
pub fn run(args: &TrainArgs) -> Result<()> {
    let config = config_from_args(args)?;
    // The training window: the crop, else the layout's image size (DTU's
    // 512 x 640 crop, BlendedMVS's 576 x 768 images, the synthetic size).
    let (h, w) = config.crop.unwrap_or(match config.layout {
        crate::train::Layout::Dtu => (512, 640),
        crate::train::Layout::Blended => (576, 768),
        crate::train::Layout::Synth => config.synth.size,
    });
    // The flag that sets the window names the need (with the batch in the text).
    let window_flag = match (config.crop, config.layout) {
        (Some(_), _) => "crop",
        (None, crate::train::Layout::Synth) => "synth_size",
        (None, _) => "layout",
    };
    crate::check::fits_in_memory(
        window_flag,
        &format!(
            "training at {h}x{w}, batch {}, {} views",
            config.batch_size, config.model.train_views
        ),
        crate::check::network_bytes(
            &config.model,
            config.batch_size,
            config.model.train_views,
            h,
            w,
            true,
        ),
    )?;
    let summary = train(&config)?;
    let show = |f: &Option<crate::train::Figures>| match f {
        Some(f) => format!(
            "loss {:.4}, abs {:.3} ({:.2} intervals), >2 intervals {:.1} %, >8 intervals {:.1} %",
            f.loss,
            f.stage_abs[2],
            f.stage_abs_iv[2],
            100.0 * f.thres_iv[0],
            100.0 * f.thres_iv[2]
        ),
        None => "-".into(),
    };
    println!(
        "trained to step {} (epoch {}); validation before: {}; after: {}",
        summary.steps,
        summary.epoch,
        show(&summary.first_val),
        show(&summary.last_val)
    );
    if let Some(p) = &summary.last_checkpoint {
        println!(
            "checkpoint {}; logs and curves.png in {}",
            p.display(),
            config.out.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: super::TrainArgs,
    }

    #[test]
    fn shuffle_views_takes_on_and_off() {
        let parse = |extra: &[&str]| {
            let argv = [&["lamvs", "--layout", "synth", "--out", "run"][..], extra].concat();
            Cli::try_parse_from(argv).map(|c| c.args.shuffle_views)
        };
        assert_eq!(parse(&[]).ok(), Some(true));
        assert_eq!(parse(&["--shuffle-views", "off"]).ok(), Some(false));
        assert_eq!(parse(&["--shuffle-views", "on"]).ok(), Some(true));
        assert!(parse(&["--shuffle-views", "maybe"]).is_err());
    }
}
