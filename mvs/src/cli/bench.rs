//! `lamvs bench CASE`: wall-clock benchmarks of the network and of its
//! kernels, with the protocol and the JSON field names of the PyTorch
//! reference script `reference/bench_torch.py`, so the two can be compared line by
//! line (`scripts/bench_vs_torch.sh`).
//!
//! Cases:
//! * `train --size HxW --views N`: `Mode::Train` forward (BN batch
//!   statistics) + [`lamvs_loss`] + `backward`; no optimiser step.
//! * `infer --size HxW --views N`: `Mode::Eval` forward, no graph.
//! * `--parts` (train and infer) adds, from one extra pass of the model, the
//!   wall time of each part (FeatureNet, cost construction per stage,
//!   CostRegNet per stage, rest; for train the loss, and each part's forward,
//!   backward and step time, the backward from the autograd node tags), each
//!   part's GFLOP/s and the machine's measured FMA peak ([`parts`]).
//!   `--composed-cost` runs the model with its composed warp + product +
//!   conv3d twin instead of the fused cost kernel.
//! * `micro`: single kernels of `tensor` (sgemm, Conv3d / ConvTranspose3d /
//!   Conv2d forward and backward, grid_sample, BN + ReLU, the fused cost
//!   kernel) on the shapes of bench_torch.py's micro case, with GFLOP/s.
//!
//! Inputs: a synthetic scene from [`crate::synth`] (ray cast, one ray per
//! pixel, lighting [`TEST_LIGHT`]), 192 hypotheses over its valid depth
//! range. Weights: the seeded default initialisation; BN running statistics
//! are calibrated by one `Mode::Train` pass at `--calib-size` (momentum 0.1,
//! as the model implements it — the reference uses a cumulative average and
//! random BN affine parameters; timing does not depend on the values as long
//! as activations stay well scaled). Micro-kernel inputs are uniform in
//! `[-√3, √3]` (unit variance; the reference draws normals).
//!
//! Timing: after `--warmup` untimed runs, `--repeats` timed runs (median,
//! min, max). Peak RSS: the kernel's VmHWM, reset through
//! `/proc/self/clear_refs` right before the warm-up. Threads: rayon's pool
//! (`RAYON_NUM_THREADS`); matrixmultiply's own threads follow
//! `MATMUL_NUM_THREADS`. Each timed run also records this process's CPU use
//! in cores and the CPU share of other processes, as the reference does.

mod machine;
mod micro;
mod parts;

pub use machine::process_cpu_s;

use crate::check;
use crate::cli::parse_size;
use std::fs::OpenOptions;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, ValueEnum};
use nalgebra::Matrix3;
use serde_json::{json, Map, Value};
use tensor::Tensor;

use crate::data::{GroundTruth, Sample};
use crate::error::{MvsError, Result};
use crate::model::cost::CostPath;
use crate::model::{lamvs_loss, Inputs, LamvsConfig, LamvsNet, Mode, Targets, STAGE_SCALE};
use crate::synth::{lights, SynthConfig, SynthScene, TEST_LIGHT};
use machine::{
    loadavg, median, reset_peak_rss, round, status_mib, unix_time_s, wait_until_idle, Contention,
};

/// Which benchmark to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BenchCase {
    /// Forward + loss + backward in train mode (no optimiser step).
    Train,
    /// Eval-mode forward without a graph.
    Infer,
    /// Single kernels on the reference's micro-benchmark shapes.
    Micro,
}

impl BenchCase {
    fn name(self) -> &'static str {
        match self {
            BenchCase::Train => "train",
            BenchCase::Infer => "infer",
            BenchCase::Micro => "micro",
        }
    }
}

/// Arguments of `lamvs bench`.
#[derive(Args, Debug, Clone)]
pub struct BenchArgs {
    /// train, infer or micro.
    #[arg(value_enum)]
    pub case: BenchCase,
    /// Image size HxW (multiples of 32) for train / infer.
    #[arg(long, default_value = "128x160", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Number of views (reference first) for train / infer.
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    /// Untimed runs before the timed ones (train / infer).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Timed runs (train / infer).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Seed of the scene and of the weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// train / infer: add, from one extra pass, each part's wall time (s) and
    /// GFLOP/s beside the measured FMA peak (printed to stderr too); for train
    /// each part's forward, backward and step (default off).
    #[arg(long)]
    pub parts: bool,
    /// train / infer: build the pairwise costs with the model's composed
    /// warp + product + conv3d twin instead of the fused kernel (default off).
    #[arg(long)]
    pub composed_cost: bool,
    /// Size of the train-mode pass that calibrates the BN running statistics.
    #[arg(long, default_value = "128x160", value_parser = parse_size)]
    pub calib_size: (usize, usize),
    /// Before timing, wait up to this many seconds until other processes use
    /// < 10 % of the CPUs (0 = don't wait).
    #[arg(long, default_value_t = 0.0)]
    pub wait_idle: f64,
    /// Append the JSON record to this file (JSON lines).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl BenchArgs {
    /// Checks the numeric flags before anything is built: views
    /// `2..=`[`check::MAX_VIEWS`], sizes multiples of 32, repeats `1..=10000`,
    /// warm-up `..=10000`, `--wait-idle` `0..=86400` s, and the network's
    /// memory estimate ([`check::network_bytes`]) within the machine's memory.
    pub fn validate(&self) -> Result<()> {
        check::count_in("views", self.views, 2, check::MAX_VIEWS)?;
        check::count_in("repeats", self.repeats, 1, 10_000)?;
        check::count_in("warmup", self.warmup, 0, 10_000)?;
        check::number_in("wait_idle", self.wait_idle, 0.0, 86_400.0)?;
        for (field, (h, w)) in [("size", self.size), ("calib_size", self.calib_size)] {
            if h % 32 != 0 || w % 32 != 0 {
                return Err(MvsError::invalid(
                    field,
                    format!("need multiples of 32, got {h}x{w}"),
                ));
            }
        }
        if matches!(self.case, BenchCase::Train | BenchCase::Infer) {
            let config = LamvsConfig::default();
            let train = self.case == BenchCase::Train;
            let (h, w) = self.size;
            check::fits_in_memory(
                "size",
                &format!(
                    "bench {} at {h}x{w}, {} views",
                    self.case.name(),
                    self.views
                ),
                check::network_bytes(&config, 1, self.views, h, w, train),
            )?;
        }
        Ok(())
    }
}

/// Runs the subcommand: prints one JSON line (and appends it to `--json`).
pub fn run(args: &BenchArgs) -> ExitCode {
    match bench(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn bench(args: &BenchArgs) -> Result<()> {
    args.validate()?;
    let mut rec = Map::new();
    rec.insert("case".into(), json!(args.case.name()));
    rec.insert("threads".into(), json!(rayon::current_num_threads()));
    rec.insert(
        "matmul_threads_env".into(),
        json!(std::env::var("MATMUL_NUM_THREADS").ok()),
    );
    rec.insert("impl".into(), json!("lamvs"));
    rec.insert("aggregation".into(), json!("late"));
    rec.insert("started".into(), json!(unix_time_s()));
    rec.insert("loadavg_start".into(), json!(loadavg()));
    let result = match args.case {
        BenchCase::Train | BenchCase::Infer => {
            let (h, w) = args.size;
            rec.insert("size".into(), json!(format!("{h}x{w}")));
            rec.insert("views".into(), json!(args.views));
            rec.insert("batch".into(), json!(1));
            rec.insert("warmup".into(), json!(args.warmup));
            rec.insert("reps".into(), json!(args.repeats));
            bench_network(args)?
        }
        BenchCase::Micro => micro::micro(args)?,
    };
    rec.insert("result".into(), result);
    rec.insert("loadavg_end".into(), json!(loadavg()));
    let line = Value::Object(rec).to_string();
    println!("{line}");
    if let Some(path) = &args.json {
        let mut f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| MvsError::invalid("json", format!("{}: {e}", path.display())))?;
        writeln!(f, "{line}")
            .map_err(|e| MvsError::invalid("json", format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

/// `reps` timed runs after `warmup` untimed ones, like the reference's `time_runs`.
fn time_runs(mut step: impl FnMut() -> Result<()>, warmup: usize, reps: usize) -> Result<Value> {
    for _ in 0..warmup {
        step()?;
    }
    let (mut ts, mut own, mut oth, mut st) = (vec![], vec![], vec![], vec![]);
    for _ in 0..reps.max(1) {
        let c = Contention::start();
        let t0 = Instant::now();
        step()?;
        ts.push(t0.elapsed().as_secs_f64());
        let r = c.stop();
        own.push(round(r.own_cores, 2));
        oth.push(round(r.others_frac, 3));
        st.push(round(r.steal_frac, 3));
    }
    let runs: Vec<f64> = ts.iter().map(|&t| round(t, 4)).collect();
    let mut sorted = ts.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(json!({
        "median_s": median(&sorted),
        "min_s": sorted[0],
        "max_s": sorted[sorted.len() - 1],
        "runs_s": runs,
        "own_cores": own,
        "others_cpu_frac": oth,
        "steal_frac": st,
    }))
}

// ---------------------------------------------------------------------------
// Network benchmarks
// ---------------------------------------------------------------------------

/// A synthetic `views`-view sample at `height × width` with ground truth:
/// views 0..N of a [`SynthConfig`] arc, ray cast once per pixel.
pub fn synthetic_sample(seed: u64, views: usize, height: usize, width: usize) -> Result<Sample> {
    let mut config = SynthConfig::new(seed, views, height, width);
    config.supersample = 1;
    let scene = SynthScene::build(&config, 0)?;
    let light = [lights()[TEST_LIGHT]];
    let mut images = Vec::with_capacity(views * 3 * height * width);
    let mut proj: [Vec<f32>; 3] = Default::default();
    for v in 0..views {
        let rgb = scene.render_colour(v, &light)?.remove(0); // [H, W, 3] interleaved
        for c in 0..3 {
            images.extend((0..height * width).map(|p| rgb[3 * p + c] as f32)); // [3, H, W]
        }
        let cam = scene.camera(v)?;
        let e = cam.extrinsic;
        for (s, stage) in proj.iter_mut().enumerate() {
            let scale = 1.0 / STAGE_SCALE[s] as f64;
            let mut k: Matrix3<f64> = cam.intrinsic;
            for c in 0..3 {
                k[(0, c)] *= scale;
                k[(1, c)] *= scale;
            }
            stage.extend((0..16).map(|i| e[(i / 4, i % 4)] as f32)); // [2, 4, 4] row 0
            stage.extend((0..16).map(|i| {
                let (r, c) = (i / 4, i % 4);
                if r < 3 && c < 3 {
                    k[(r, c)] as f32
                } else {
                    0.0
                }
            })); // row 1
        }
    }
    let depth = scene.render_depth(0, &scene.camera(0)?.intrinsic, height, width)?;
    let mask: Vec<f32> = depth
        .iter()
        .map(|&d| if scene.in_range(d) { 1.0 } else { 0.0 })
        .collect();
    let depth: Vec<f32> = depth.iter().map(|&d| d as f32).collect();
    let gt = GroundTruth::from_maps(
        &Tensor::from_vec(&[height, width], depth)?,
        &Tensor::from_vec(&[height, width], mask)?,
        height,
        width,
    )?;
    let step = (config.depth_max() - config.depth_min) / (config.num_depth as f64 - 1.0);
    let depth_values: Vec<f32> = (0..config.num_depth)
        .map(|i| (config.depth_min + step * i as f64) as f32)
        .collect();
    let p = |data: &Vec<f32>| Tensor::from_vec(&[views, 2, 4, 4], data.clone());
    Ok(Sample {
        images: Tensor::from_vec(&[views, 3, height, width], images)?,
        proj: [p(&proj[0])?, p(&proj[1])?, p(&proj[2])?],
        depth_values: Tensor::from_vec(&[config.num_depth], depth_values)?,
        gt: Some(gt),
        view_ids: (0..views).collect(),
        scene: "bench".into(),
        light: Some(TEST_LIGHT),
    })
}

fn bench_network(args: &BenchArgs) -> Result<Value> {
    let config = LamvsConfig::default();
    let mut net = LamvsNet::<f32>::new(config.clone(), args.seed)?;
    if args.composed_cost {
        net.set_cost_path(CostPath::Composed);
    }
    let (ch, cw) = args.calib_size;
    let calib = Inputs::from_sample(&synthetic_sample(args.seed, config.train_views, ch, cw)?)?;
    drop(net.forward(&calib, Mode::Train)?);
    drop(calib);
    // the calibration's buffers have other sizes than the benchmark's: release
    // them so the peak RSS is the benchmark's own
    tensor::pool::trim();
    let (h, w) = args.size;
    let sample = synthetic_sample(args.seed, args.views, h, w)?;
    let inputs = Inputs::from_sample(&sample)?;
    let targets = Targets::from_sample(&sample)?;
    drop(sample);
    let weights = config.stage_loss_weights;
    let train = args.case == BenchCase::Train;
    let rss0 = status_mib("VmRSS");
    let waited = (args.wait_idle > 0.0).then(|| wait_until_idle(args.wait_idle));
    let peak_ok = reset_peak_rss();
    let mut res = time_runs(
        || {
            if train {
                let out = net.forward(&inputs, Mode::Train)?;
                lamvs_loss(&out, &targets, weights)?.backward()?;
            } else {
                drop(net.forward(&inputs, Mode::Eval)?);
            }
            Ok(())
        },
        args.warmup,
        args.repeats,
    )?;
    let peak_rss = status_mib("VmHWM");
    let obj = res.as_object_mut().expect("time_runs returns an object");
    obj.insert("waited_for_idle_s_and_busy_frac".into(), json!(waited));
    obj.insert("timed_path".into(), json!("LamvsNet::forward"));
    obj.insert(
        "cost_path".into(),
        json!(if args.composed_cost {
            "composed warp + mul + conv3d"
        } else {
            "fused Var::cost_volume"
        }),
    );
    obj.insert("rss_before_mib".into(), json!(round(rss0, 1)));
    obj.insert("peak_rss_mib".into(), json!(round(peak_rss, 1)));
    obj.insert(
        "peak_rss_note".into(),
        json!(if peak_ok {
            "process VmHWM during warm-up + timed runs"
        } else {
            "clear_refs unavailable: VmHWM includes setup"
        }),
    );
    obj.insert(
        "bn_calibration".into(),
        json!(format!(
            "one Mode::Train pass at {ch}x{cw}, momentum 0.1; default BN affine"
        )),
    );
    if args.parts {
        let report = parts::part_report(&mut net, &inputs, &targets, train)?;
        if let Value::Object(fields) = report {
            obj.extend(fields);
        }
    }
    Ok(res)
}
