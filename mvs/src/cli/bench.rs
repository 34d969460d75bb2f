//! `lamvs bench CASE`: wall-clock benchmarks of the network and of its
//! kernels, with the protocol and the JSON field names of the PyTorch
//! reference script `ref/bench_torch.py`, so the two can be compared line by
//! line (`scripts/bench_vs_torch.sh`).
//!
//! Cases:
//! * `train --size HxW --views N`: `Mode::Train` forward (BN batch
//!   statistics) + [`lamvs_loss`] + `backward`; no optimiser step.
//! * `infer --size HxW --views N`: `Mode::Eval` forward, no graph.
//!   `--parts` adds a wall-time split (FeatureNet, cost construction per
//!   stage, CostRegNet per stage, rest) from one extra eval run;
//!   The model builds its pairwise costs with the fused kernel
//!   (`Var::cost_volume`); `--parts` replays the cascade with the composed
//!   warp + product + conv3d twin unless `--fused-cost` is given.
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

use crate::check;
use crate::cli::parse_size;
use std::fs::OpenOptions;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use autograd::{NoGradGuard, Var};
use clap::{Args, ValueEnum};
use layers::modules::ParamVars;
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};
use tensor::ops::batch_norm::{batch_norm_eval, BN_EPS};
use tensor::ops::conv::{
    conv2d, conv3d, conv3d_backward, conv_transpose3d, Conv2dParams, Conv3dParams,
};
use tensor::ops::cost_volume::{cost_volume, cost_volume_backward, Homography};
use tensor::ops::elementwise::{unary, UnaryOp};
use tensor::ops::grid_sample::{grid_sample, grid_sample_backward_input};
use tensor::ops::matmul::matmul;
use tensor::Tensor;

use crate::data::{GroundTruth, Sample};
use crate::error::{MvsError, Result};
use crate::model::camera::{relative_projections, RelativeProjection};
use crate::model::cascade::{
    base_interval, fit_views, initial_hypotheses, refined_hypotheses, winner_take_all,
};
use crate::model::cost::{pairwise_cost, CostAggregation, CostPath};
use crate::model::feature::FeatureNet;
use crate::model::regnet::CostRegNet;
use crate::model::{lamvs_loss, Inputs, LamvsConfig, LamvsNet, Mode, Targets, STAGE_SCALE};
use crate::synth::{lights, SynthConfig, SynthScene, TEST_LIGHT};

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
    /// infer: add a per-part time split from one extra eval run.
    #[arg(long)]
    pub parts: bool,
    /// infer: time the `--parts` replica of the cascade with the fused kernel
    /// (`Var::cost_volume`, what the model uses) instead of the model itself;
    /// without this flag the replica uses the composed warp + product +
    /// conv3d twin, and with --parts the depth check shows the difference
    /// between the replica and the model.
    #[arg(long)]
    pub fused_cost: bool,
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
        BenchCase::Micro => micro(args)?,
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

// ---------------------------------------------------------------------------
// Machine state: memory, load, contention
// ---------------------------------------------------------------------------

fn unix_time_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// The 1, 5 and 15 minute load averages (empty if /proc is unreadable).
fn loadavg() -> Vec<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| {
            s.split_whitespace()
                .take(3)
                .filter_map(|x| x.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// A `/proc/self/status` field in MiB (`VmRSS`, `VmHWM`), or -1.
fn status_mib(field: &str) -> f64 {
    let text = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|rest| rest.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(-1.0, |kib| kib / 1024.0)
}

/// Resets VmHWM to the current RSS (Linux ≥ 4.0); false if not possible.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Clock ticks per second of /proc/stat and /proc/self/stat (`USER_HZ`,
/// 100 on every Linux architecture this runs on).
const USER_HZ: f64 = 100.0;

/// (busy, steal, total) ticks over all CPUs.
fn proc_stat() -> (f64, f64, f64) {
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let v: Vec<f64> = text
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .chain(std::iter::repeat(0.0))
        .take(8)
        .collect();
    let (user, nice, system, idle, iowait, irq, softirq, steal) =
        (v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]);
    let busy = user + nice + system + irq + softirq;
    (busy, steal, busy + idle + iowait + steal)
}

/// This process's CPU time (user + system, all threads) in seconds.
pub fn process_cpu_s() -> f64 {
    let text = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name start at field 3 (state);
    // utime and stime are fields 14 and 15.
    let after = text.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = after
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    // `state` is not numeric, so utime is the 11th number after it.
    match (f.get(10), f.get(11)) {
        (Some(u), Some(s)) => (u + s) / USER_HZ,
        _ => 0.0,
    }
}

/// CPU use over an interval: own cores, other processes' share, steal.
struct Contention {
    stat: (f64, f64, f64),
    cpu: f64,
    start: Instant,
}

struct ContentionReport {
    own_cores: f64,
    others_frac: f64,
    steal_frac: f64,
}

impl Contention {
    fn start() -> Self {
        Contention {
            stat: proc_stat(),
            cpu: process_cpu_s(),
            start: Instant::now(),
        }
    }

    fn stop(&self) -> ContentionReport {
        let (s1, p1) = (proc_stat(), process_cpu_s());
        let wall = self.start.elapsed().as_secs_f64().max(1e-9);
        let ncpu = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        let busy = (s1.0 - self.stat.0) / USER_HZ;
        let own = p1 - self.cpu;
        ContentionReport {
            own_cores: own / wall,
            others_frac: ((busy - own).max(0.0) / (ncpu * wall)).min(1.0),
            steal_frac: (s1.1 - self.stat.1) / USER_HZ / (ncpu * wall),
        }
    }
}

/// Blocks until other processes use < 10 % of the machine for a 2 s window
/// or `max_wait_s` passed; returns (waited seconds, last busy share).
fn wait_until_idle(max_wait_s: f64) -> (f64, f64) {
    let t0 = Instant::now();
    loop {
        let c = Contention::start();
        std::thread::sleep(Duration::from_secs(2));
        let frac = c.stop().others_frac;
        let waited = t0.elapsed().as_secs_f64();
        if frac < 0.10 || waited > max_wait_s {
            return (round(waited, 1), round(frac, 3));
        }
    }
}

fn round(x: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (x * s).round() / s
}

fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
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
        let e = cam.extrinsic();
        for (s, stage) in proj.iter_mut().enumerate() {
            let scale = 1.0 / STAGE_SCALE[s] as f64;
            let mut k: Matrix3<f64> = cam.k;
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
    let depth = scene.render_depth(0, &scene.camera(0)?.k, height, width)?;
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
    let (ch, cw) = args.calib_size;
    let calib = Inputs::from_sample(&synthetic_sample(args.seed, config.train_views, ch, cw)?)?;
    drop(net.forward(&calib, Mode::Train)?);
    drop(calib);
    let (h, w) = args.size;
    let sample = synthetic_sample(args.seed, args.views, h, w)?;
    let inputs = Inputs::from_sample(&sample)?;
    let targets = Targets::from_sample(&sample)?;
    drop(sample);
    let weights = config.stage_loss_weights;
    let rss0 = status_mib("VmRSS");
    let waited = (args.wait_idle > 0.0).then(|| wait_until_idle(args.wait_idle));
    let peak_ok = reset_peak_rss();
    let mut res = match args.case {
        BenchCase::Train => time_runs(
            || {
                let out = net.forward(&inputs, Mode::Train)?;
                lamvs_loss(&out, &targets, weights)?.backward()?;
                Ok(())
            },
            args.warmup,
            args.repeats,
        )?,
        // --fused-cost: time the split path with the fused cost kernel (as
        // the model does) instead of the model itself.
        _ if args.fused_cost => time_runs(
            || {
                drop(eval_by_parts(&net, &config, &inputs, true)?);
                Ok(())
            },
            args.warmup,
            args.repeats,
        )?,
        _ => time_runs(
            || {
                drop(net.forward(&inputs, Mode::Eval)?);
                Ok(())
            },
            args.warmup,
            args.repeats,
        )?,
    };
    let obj = res.as_object_mut().expect("time_runs returns an object");
    obj.insert("waited_for_idle_s_and_busy_frac".into(), json!(waited));
    let timed_path = if args.fused_cost && args.case == BenchCase::Infer {
        "bench replica of the eval cascade with the fused cost kernel"
    } else {
        "LamvsNet::forward"
    };
    obj.insert("timed_path".into(), json!(timed_path));
    obj.insert("rss_before_mib".into(), json!(round(rss0, 1)));
    obj.insert("peak_rss_mib".into(), json!(round(status_mib("VmHWM"), 1)));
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
    if args.parts && args.case == BenchCase::Infer {
        let (parts, depth_diff) = part_times(&net, &config, &inputs, args.fused_cost)?;
        obj.insert(
            "parts_cost_path".into(),
            json!(if args.fused_cost {
                "fused Var::cost_volume"
            } else {
                "model pairwise_cost (warp + mul + conv3d)"
            }),
        );
        obj.insert("parts_s".into(), parts);
        obj.insert("parts_check_max_abs_depth_diff".into(), json!(depth_diff));
    }
    Ok(res)
}

/// Wall-time split of one eval forward ([`eval_by_parts`]), and the max
/// |diff| of its final depth from [`LamvsNet::forward`]'s.
fn part_times(
    net: &LamvsNet<f32>,
    config: &LamvsConfig,
    inputs: &Inputs<f32>,
    fused_cost: bool,
) -> Result<(Value, f64)> {
    let (parts, ours) = eval_by_parts(net, config, inputs, fused_cost)?;
    // The same forward through the model, for the consistency check.
    let mut net = net.clone();
    let out = net.forward(inputs, Mode::Eval)?;
    let diff = ours
        .data()
        .iter()
        .zip(out.last().depth.data())
        .map(|(a, b)| (a - b).abs() as f64)
        .fold(0.0, f64::max);
    Ok((parts, diff))
}

/// One eval forward, timed per part. The model's cascade is private, so this
/// runs the same steps from the model's public parts with the net's
/// parameters (late aggregation, `N = N_t`); returns the split and the final
/// depth `[B, H, W]`.
fn eval_by_parts(
    net: &LamvsNet<f32>,
    config: &LamvsConfig,
    inputs: &Inputs<f32>,
    fused_cost: bool,
) -> Result<(Value, Tensor<f32>)> {
    let (b, n, height, width) = inputs.dims()?;
    if n != config.train_views {
        return Err(MvsError::invalid(
            "views",
            format!("--parts needs N = N_t = {}, got {n}", config.train_views),
        ));
    }
    let mut vars = ParamVars::constants(net.params());
    let feature = FeatureNet::new();
    let aggregation = CostAggregation::new();
    let reg_in = config.regularizer_in_channels();
    let regnets: [CostRegNet; 3] = std::array::from_fn(|s| CostRegNet::new(s, reg_in[s]));
    let mut parts = Map::new();
    let mut add = |name: String, t: Instant| {
        let e = t.elapsed().as_secs_f64();
        let v = parts.get(&name).and_then(Value::as_f64).unwrap_or(0.0) + e;
        parts.insert(name, json!(v));
    };
    let _no_grad = NoGradGuard::new();
    let total = Instant::now();
    let t = Instant::now();
    let mut features: Vec<[Var<f32>; 3]> = Vec::with_capacity(n);
    for v in 0..n {
        let image = narrow_view(&inputs.images, v)?; // [B, 3, H, W]
        features.push(feature.forward(&mut vars, &Var::constant(image), Mode::Eval)?);
    }
    add("featurenet".into(), t);
    let delta = base_interval(&inputs.depth_values)?;
    let mut prev_depth: Option<Tensor<f32>> = None;
    for s in 0..3 {
        let t = Instant::now();
        let (h, w) = (height / STAGE_SCALE[s], width / STAGE_SCALE[s]);
        let ndepth = config.ndepths[s];
        let (hyp, _) = match &prev_depth {
            None => initial_hypotheses(&inputs.depth_values, ndepth, h, w)?, // [B, D, h, w]
            Some(prev) => {
                let iv = config.interval_ratios[s] * delta;
                refined_hypotheses(prev, ndepth, iv, h, w)? // [B, D, h, w]
            }
        };
        add("rest".into(), t);
        let t = Instant::now();
        let rel = relative_projections(&inputs.proj[s])?;
        let mut costs = Vec::with_capacity(n - 1);
        for v in 1..n {
            let poses: Vec<RelativeProjection> = (0..b).map(|bi| rel[bi][v - 1]).collect();
            let cost = if fused_cost {
                let homographies: Vec<Homography> = poses
                    .iter()
                    .map(|p| Homography {
                        rot: p.rot,
                        trans: p.trans,
                    })
                    .collect();
                let weight = vars.get(&aggregation.conv(s).weight_name())?;
                features[0][s].cost_volume(&features[v][s], &homographies, &hyp, weight)?
            } else {
                pairwise_cost(
                    aggregation.conv(s),
                    &vars,
                    &features[0][s],
                    &features[v][s],
                    &poses,
                    &hyp,
                    CostPath::Composed,
                )?
            };
            costs.push(cost); // [B, 1, D, h, w]
        }
        let volume = fit_views(&costs, config.train_views - 1)?.remove(0); // [B, N−1, D, h, w]
        drop(costs);
        add(format!("cost_construction_stage{}", s + 1), t);
        let t = Instant::now();
        let logits = regnets[s].forward(&mut vars, &volume, Mode::Eval)?; // [B, 1, D, h, w]
        drop(volume);
        add(format!("costregnet_stage{}", s + 1), t);
        let t = Instant::now();
        let prob = logits.reshape(&[b, ndepth, h, w])?.log_softmax(1)?.exp()?; // [B, D, h, w]
        let (depth, _) = winner_take_all(prob.value(), &hyp)?; // [B, h, w]
        prev_depth = Some(depth);
        add("rest".into(), t);
    }
    drop(features);
    let total = total.elapsed().as_secs_f64();
    let mut parts: Map<String, Value> = parts
        .into_iter()
        .map(|(k, v)| (k, json!(round(v.as_f64().unwrap_or(0.0), 4))))
        .collect();
    parts.insert("total".into(), json!(round(total, 4)));
    Ok((Value::Object(parts), prev_depth.expect("three stages ran")))
}

/// View `v` of `images [B, N, 3, H, W]` → `[B, 3, H, W]`.
fn narrow_view(images: &Tensor<f32>, v: usize) -> Result<Tensor<f32>> {
    let &[b, _, c, h, w] = images.shape() else {
        return Err(MvsError::invalid("images", "expected [B, N, 3, H, W]"));
    };
    Ok(tensor::ops::layout::narrow(images, 1, v, 1)?.reshape(&[b, c, h, w])?)
}

// ---------------------------------------------------------------------------
// Micro-benchmarks
// ---------------------------------------------------------------------------

/// Uniform in `[-√3, √3]` (zero mean, unit variance), seeded.
fn random(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor<f32> {
    let a = 3f32.sqrt();
    Tensor::from_fn(shape, |_| rng.gen_range(-a..a))
}

/// The reference's `run`: 3 warm-ups, then at least 5 runs and 1 s (at most 200).
fn micro_case(
    out: &mut Map<String, Value>,
    name: &str,
    kernel: &str,
    flops: Option<f64>,
    mut f: impl FnMut() -> Result<()>,
) -> Result<()> {
    for _ in 0..3 {
        f()?;
    }
    let mut ts = Vec::new();
    let all = Instant::now();
    let c = Contention::start();
    while ts.len() < 5 || all.elapsed().as_secs_f64() < 1.0 {
        let t0 = Instant::now();
        f()?;
        ts.push(t0.elapsed().as_secs_f64());
        if ts.len() >= 200 {
            break;
        }
    }
    let r = c.stop();
    let mut sorted = ts.clone();
    sorted.sort_by(f64::total_cmp);
    let med = median(&sorted);
    let mut rec = json!({
        "median_ms": med * 1e3,
        "min_ms": sorted[0] * 1e3,
        "reps": ts.len(),
        "own_cores": round(r.own_cores, 2),
        "others_cpu_frac": round(r.others_frac, 3),
        "kernels": [kernel],
    });
    if let Some(fl) = flops {
        rec["gflop"] = json!(fl / 1e9);
        rec["gflops_per_s"] = json!(fl / med / 1e9);
    }
    eprintln!(
        "  {name:<58} {:9.3} ms{}  (others {:.0}%) {kernel}",
        med * 1e3,
        flops.map_or(String::new(), |fl| format!(
            "  {:7.1} GFLOP/s",
            fl / med / 1e9
        )),
        100.0 * r.others_frac
    );
    out.insert(name.into(), rec);
    Ok(())
}

fn micro(args: &BenchArgs) -> Result<Value> {
    let mut out = Map::new();
    if args.wait_idle > 0.0 {
        out.insert(
            "waited_for_idle_s_and_busy_frac".into(),
            json!(wait_until_idle(args.wait_idle)),
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let rng = &mut rng;
    let o = &mut out;

    for n in [1024usize, 2048] {
        let (a, b) = (random(&[n, n], rng), random(&[n, n], rng));
        let fl = 2.0 * (n as f64).powi(3);
        micro_case(
            o,
            &format!("mm {n}x{n} fp32"),
            "tensor::ops::matmul::matmul (matrixmultiply sgemm)",
            Some(fl),
            || {
                drop(matmul(&a, &b)?);
                Ok(())
            },
        )?;
    }

    // Conv3d(8→16, k3, s2, p1): forward, and forward + backward (d_x, d_w).
    let x = random(&[1, 8, 48, 128, 160], rng);
    let wt = random(&[16, 8, 3, 3, 3], rng);
    let s2 = Conv3dParams::uniform(2, 1);
    let y = conv3d(&x, &wt, None, &s2)?;
    let gy = random(y.shape(), rng);
    let fwd = 2.0 * y.numel() as f64 * 8.0 * 27.0;
    drop(y);
    micro_case(
        o,
        "Conv3d 8->16 k3 s2 fwd+bwd (1,8,48,128,160)",
        "tensor::ops::conv::conv3d + conv3d_backward",
        Some(3.0 * fwd),
        || {
            drop(conv3d(&x, &wt, None, &s2)?);
            drop(conv3d_backward(&x, &wt, &s2, &gy)?);
            Ok(())
        },
    )?;
    micro_case(
        o,
        "Conv3d 8->16 k3 s2 fwd (1,8,48,128,160)",
        "tensor::ops::conv::conv3d",
        Some(fwd),
        || {
            drop(conv3d(&x, &wt, None, &s2)?);
            Ok(())
        },
    )?;
    drop((x, wt, gy));

    let p1 = Conv3dParams::uniform(1, 1);
    let conv3d_case = |o: &mut Map<String, Value>,
                       rng: &mut ChaCha8Rng,
                       name: &str,
                       x_shape: [usize; 5],
                       cout: usize|
     -> Result<()> {
        let x = random(&x_shape, rng);
        let wt = random(&[cout, x_shape[1], 3, 3, 3], rng);
        let fl =
            2.0 * (x_shape[2] * x_shape[3] * x_shape[4]) as f64 * (cout * x_shape[1] * 27) as f64;
        micro_case(o, name, "tensor::ops::conv::conv3d", Some(fl), || {
            drop(conv3d(&x, &wt, None, &p1)?);
            Ok(())
        })
    };
    conv3d_case(
        o,
        rng,
        "Conv3d 32->1 k3 p1 fwd (1,32,48,128,160)",
        [1, 32, 48, 128, 160],
        1,
    )?;
    conv3d_case(
        o,
        rng,
        "Conv3d 8->1 k3 p1 fwd (1,8,8,512,640)",
        [1, 8, 8, 512, 640],
        1,
    )?;
    conv3d_case(
        o,
        rng,
        "Conv3d 4->8 k3 p1 fwd (1,4,8,512,640)",
        [1, 4, 8, 512, 640],
        8,
    )?;

    let up = Conv3dParams::uniform(2, 1).with_output_padding([1, 1, 1]);
    for (name, shape, cout) in [
        (
            "ConvTranspose3d 64->32 k3 s2 fwd (1,64,6,16,20)",
            [1usize, 64, 6, 16, 20],
            32usize,
        ),
        (
            "ConvTranspose3d 16->8 k3 s2 fwd (1,16,16,128,160)",
            [1, 16, 16, 128, 160],
            8,
        ),
    ] {
        let x = random(&shape, rng);
        let wt = random(&[shape[1], cout, 3, 3, 3], rng);
        let fl = 2.0 * x.numel() as f64 * cout as f64 * 27.0;
        micro_case(
            o,
            name,
            "tensor::ops::conv::conv_transpose3d",
            Some(fl),
            || {
                drop(conv_transpose3d(&x, &wt, None, &up)?);
                Ok(())
            },
        )?;
    }

    // grid_sample: the stage-1 warp of one source view, 48 planes.
    let fea = random(&[1, 32, 128, 160], rng);
    let grid = Tensor::from_fn(&[1, 48 * 128, 160, 2], |_| rng.gen_range(-1.1f32..1.1));
    let gs_name = "grid_sample bilinear (1,32,128,160) x 48 planes fwd";
    micro_case(
        o,
        gs_name,
        "tensor::ops::grid_sample::grid_sample",
        None,
        || {
            drop(grid_sample(&fea, &grid, true)?);
            Ok(())
        },
    )?;
    let ms = o[gs_name]["median_ms"].as_f64().unwrap_or(f64::NAN);
    o.get_mut(gs_name).and_then(Value::as_object_mut).map(|r| {
        r.insert(
            "gsamples_per_s".into(),
            json!(32.0 * 48.0 * 128.0 * 160.0 / ms / 1e6),
        )
    });
    let g_out = random(&[1, 32, 48 * 128, 160], rng);
    micro_case(
        o,
        "grid_sample bilinear (1,32,128,160) x 48 planes fwd+bwd",
        "tensor::ops::grid_sample::grid_sample + grid_sample_backward_input",
        None,
        || {
            drop(grid_sample(&fea, &grid, true)?);
            drop(grid_sample_backward_input(
                fea.shape(),
                &grid,
                true,
                &g_out,
            )?);
            Ok(())
        },
    )?;
    drop((grid, g_out));

    let c2 = Conv2dParams::uniform(1, 1);
    for (name, cin) in [
        ("Conv2d 3->8 k3 p1 fwd (1,3,512,640)", 3usize),
        ("Conv2d 32->8 k3 p1 fwd (1,32,512,640)", 32),
    ] {
        let x = random(&[1, cin, 512, 640], rng);
        let wt = random(&[8, cin, 3, 3], rng);
        let fl = 2.0 * 512.0 * 640.0 * 8.0 * cin as f64 * 9.0;
        micro_case(o, name, "tensor::ops::conv::conv2d", Some(fl), || {
            drop(conv2d(&x, &wt, None, &c2)?);
            Ok(())
        })?;
    }

    // BN (eval) + ReLU on a stage-3 U-Net activation: two passes, like F.relu(bn(x)).
    let x = random(&[1, 8, 8, 512, 640], rng);
    let (mean, var) = (Tensor::zeros(&[8]), Tensor::full(&[8], 1.0));
    let (gamma, beta) = (Tensor::full(&[8], 1.0), Tensor::zeros(&[8]));
    micro_case(
        o,
        "BatchNorm3d(eval)+ReLU (1,8,8,512,640)",
        "tensor::ops::batch_norm::batch_norm_eval + unary(Relu)",
        None,
        || {
            let y = batch_norm_eval(&x, &mean, &var, &gamma, &beta, BN_EPS)?;
            drop(unary(UnaryOp::Relu, &y));
            Ok(())
        },
    )?;
    drop(x);

    // The fused per-source cost kernel at stage 1 of 512x640 (warp + bilinear
    // + Hadamard + Conv3d 32→1); reference equivalent: grid_sample + mul + conv3d.
    let (d, h, w) = (48usize, 128usize, 160usize);
    let ref_feat = random(&[1, 32, h, w], rng);
    let src_feat = random(&[1, 32, h, w], rng);
    let hyp = Tensor::from_fn(&[1, d, h, w], |i| {
        425.0 + (931.0 - 425.0) * (i / (h * w)) as f32 / (d - 1) as f32
    });
    // A sideways camera shift: 5–12 px of disparity over the depth range.
    let homography = [Homography {
        rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        trans: [5000.0, 300.0, 0.0],
    }];
    let wt = random(&[1, 32, 3, 3, 3], rng);
    let fl = 2.0 * (d * h * w) as f64 * 32.0 * 27.0;
    micro_case(
        o,
        "cost_volume fused stage-1 fwd (1,32,128,160) x 48 planes",
        "tensor::ops::cost_volume::cost_volume",
        Some(fl),
        || {
            drop(cost_volume(&ref_feat, &src_feat, &homography, &hyp, &wt)?);
            Ok(())
        },
    )?;
    let d_out = random(&[1, 1, d, h, w], rng);
    micro_case(
        o,
        "cost_volume fused stage-1 fwd+bwd (1,32,128,160) x 48 planes",
        "tensor::ops::cost_volume::cost_volume + cost_volume_backward",
        Some(3.0 * fl),
        || {
            drop(cost_volume(&ref_feat, &src_feat, &homography, &hyp, &wt)?);
            drop(cost_volume_backward(
                &ref_feat,
                &src_feat,
                &homography,
                &hyp,
                &wt,
                &d_out,
            )?);
            Ok(())
        },
    )?;
    Ok(Value::Object(out))
}
