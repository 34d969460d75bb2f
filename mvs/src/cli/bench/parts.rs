//! `lamvs bench train|infer --parts`: the model's own cascade timed per part
//! ([`crate::model::parts`]), each part's GFLOP/s, and the machine's measured
//! multiply-add peak beside them.
//!
//! # FLOPs
//!
//! Counted from the layer shapes as the reference's `flop_count` does: a
//! convolution costs `2 · numel(out) · C_in · k^d` (a transposed one
//! `2 · numel(in) · C_out · k^d`); bias adds, BN, ReLU, skip additions and the
//! softmax are not counted. Per view at `H × W` (`P = H·W`), FeatureNet's layers
//! (SPEC §3.2) add up to `17,200 · P`:
//!
//! ```text
//! conv0.0 3→8 k3 @P: 432   conv0.1 8→8 k3 @P: 1152   conv1.0 8→16 k5 s2 @P/4: 1600
//! conv1.1–2 16→16 k3 @P/4: 2·1152   conv2.0 16→32 k5 s2 @P/16: 1600
//! conv2.1–2 32→32 k3 @P/16: 2·1152   out1 32→32 k1 @P/16: 128   inner1 16→32 k1 @P/4: 256
//! inner2 8→32 k1 @P: 512   out2 32→16 k3 @P/4: 2304   out3 32→8 k3 @P: 4608     (FLOPs per pixel)
//! ```
//!
//! A stage's CostRegNet (SPEC §3.4) on `[C_in, D, h, w]` (`V = D·h·w`, each
//! stride-2 level `V/8`) costs `54 · V · (8·C_in + 120)`: conv0 `8·C_in`, then
//! conv1 16, conv2 32, conv3 8, conv4 16, conv5 4, conv6 8, conv7ᵀ 4, conv9ᵀ 8,
//! conv11ᵀ 16 and prob 8, times `2 · 27 · V`; once per regulariser pass. The
//! cost construction of a stage with `C` channels costs, per source view,
//! `2 · 27 · C · V` for `g_s` plus `8 · C · V` for the bilinear sample (4 taps,
//! 7 FLOPs) and the product (1), the reference's
//! `approx_flops_warp_plus_product`.
//!
//! Backward (train step), counted per convolution: `d_w` costs as much as
//! the forward, and so does `d_x` where the input needs a gradient — every
//! convolution but FeatureNet's first (its input is the image), so
//! FeatureNet's backward is `(2 · 17,200 − 432) · P` per view and
//! CostRegNet's twice its forward. The cost construction's backward is
//! twice its forward as well: `d_x` and `d_w` of `g_s`, and for the sample +
//! product the scatter of the 4 bilinear taps plus the product's two
//! gradients, taken as twice their 8 forward FLOPs.
//!
//! # Peak
//!
//! [`tensor::ops::simd::fma_peak_gflops`]: independent `f32` multiply-add
//! chains on 1 thread and on all of rayon's threads at once, for 0.3 s each.

use std::time::Instant;

use serde_json::{json, Map, Value};
use tensor::ops::simd::fma_peak_gflops;

use super::machine::round;
use crate::error::Result;
use crate::model::parts::{self, Part, PartTimes};
use crate::model::{
    lamvs_loss, Inputs, LamvsConfig, LamvsNet, Mode, Targets, FEATURE_CHANNELS, STAGE_SCALE,
};

/// FeatureNet FLOPs per pixel of one view (see the module docs).
const FEATURENET_FLOPS_PER_PIXEL: f64 = 17_200.0;

/// FLOPs per pixel of FeatureNet's first convolution (3→8, k3), whose input
/// gradient a train step does not compute.
const FEATURENET_CONV0_FLOPS_PER_PIXEL: f64 = 432.0;

/// FLOPs of one forward pass, per part (see the module docs).
#[derive(Debug, Clone, Copy, Default)]
struct PartFlops {
    featurenet: f64,
    cost_construction: [f64; 3],
    costregnet: [f64; 3],
}

impl PartFlops {
    /// For `views` views at `height × width`, `passes[s]` regulariser passes
    /// of stage `s` (from the model's outputs).
    fn new(
        config: &LamvsConfig,
        views: usize,
        (height, width): (usize, usize),
        passes: [usize; 3],
    ) -> Self {
        let pixels = (height * width) as f64;
        let reg_in = config.regularizer_in_channels();
        let mut f = PartFlops {
            featurenet: FEATURENET_FLOPS_PER_PIXEL * pixels * views as f64,
            ..Default::default()
        };
        for s in 0..3 {
            let (h, w) = (height / STAGE_SCALE[s], width / STAGE_SCALE[s]);
            let v = (config.ndepths[s] * h * w) as f64;
            let c = FEATURE_CHANNELS[s] as f64;
            f.cost_construction[s] = (views - 1) as f64 * (2.0 * 27.0 + 8.0) * c * v;
            f.costregnet[s] = passes[s] as f64 * 54.0 * v * (8.0 * reg_in[s] as f64 + 120.0);
        }
        f
    }

    /// The backward's FLOPs per part, from the forward's (see the module docs).
    fn backward(&self, views: usize, (height, width): (usize, usize)) -> Self {
        let conv0_dx = FEATURENET_CONV0_FLOPS_PER_PIXEL * (height * width * views) as f64;
        PartFlops {
            featurenet: 2.0 * self.featurenet - conv0_dx,
            cost_construction: self.cost_construction.map(|f| 2.0 * f),
            costregnet: self.costregnet.map(|f| 2.0 * f),
        }
    }

    fn get(&self, part: Part) -> f64 {
        match part {
            Part::FeatureNet => self.featurenet,
            Part::CostConstruction(s) => self.cost_construction[s],
            Part::CostRegNet(s) => self.costregnet[s],
        }
    }

    fn total(&self) -> f64 {
        self.featurenet
            + self.cost_construction.iter().sum::<f64>()
            + self.costregnet.iter().sum::<f64>()
    }
}

/// The record's name of a part (`featurenet`, `cost_construction_stage2`,
/// `costregnet_stage3`), as in the reference's `parts_s`.
pub(super) fn part_name(part: Part) -> String {
    match part {
        Part::FeatureNet => "featurenet".into(),
        Part::CostConstruction(s) => format!("cost_construction_stage{}", s + 1),
        Part::CostRegNet(s) => format!("costregnet_stage{}", s + 1),
    }
}

/// The per-part rows of the table: (name, seconds, FLOPs).
fn rows(times: &PartTimes, flops: &PartFlops) -> Vec<(String, f64, f64)> {
    Part::all()
        .into_iter()
        .map(|p| (part_name(p), times.get(p), flops.get(p)))
        .collect()
}

/// A train step split per part: forward and backward seconds, FLOPs.
struct StepParts {
    forward: PartTimes,
    backward: PartTimes,
    /// Forward outside the parts (hypotheses, cameras, softmax, …).
    forward_rest_s: f64,
    loss_s: f64,
    /// Backward of the untagged nodes (loss, softmax, …).
    backward_rest_s: f64,
    backward_s: f64,
    flops_backward: PartFlops,
}

/// The `--parts` record of one extra pass of `case` (`Mode::Eval` forward,
/// or a train step: `Mode::Train` forward + loss + backward, the backward
/// split per part through the autograd tags of [`parts`]), with the FMA
/// peak; also printed as a table on stderr.
pub(super) fn part_report(
    net: &mut LamvsNet<f32>,
    inputs: &Inputs<f32>,
    targets: &Targets,
    train: bool,
) -> Result<Value> {
    let config = net.config().clone();
    let mode = if train { Mode::Train } else { Mode::Eval };
    let total = Instant::now();
    let (out, times) = parts::record(|| net.forward(inputs, mode));
    let out = out?;
    let forward_s = total.elapsed().as_secs_f64();
    let (_, views, h, w) = inputs.dims()?;
    let passes = std::array::from_fn(|s| out.stages[s].passes);
    let flops = PartFlops::new(&config, views, (h, w), passes);
    let step = if train {
        let t = Instant::now();
        let loss = lamvs_loss(&out, targets, config.stage_loss_weights)?;
        let loss_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (done, backward, backward_rest_s) = parts::record_backward(|| loss.backward());
        done?;
        Some(StepParts {
            forward: times,
            backward,
            forward_rest_s: forward_s - times.sum(),
            loss_s,
            backward_rest_s,
            backward_s: t.elapsed().as_secs_f64(),
            flops_backward: flops.backward(views, (h, w)),
        })
    } else {
        None
    };
    let total_s = total.elapsed().as_secs_f64();
    drop(out);

    let threads = rayon::current_num_threads();
    let peak_1 = fma_peak_gflops(1, 0.3);
    let peak_n = fma_peak_gflops(threads, 0.3);
    eprintln!(
        "parts of one {} pass ({threads} threads; FMA peak {peak_n:.1} GFLOP/s, {peak_1:.1} on 1 thread):",
        if train { "train" } else { "eval" }
    );
    let mut record = Map::new();
    match &step {
        None => {
            let mut table = rows(&times, &flops);
            table.push(("rest".into(), forward_s - times.sum(), 0.0));
            table.push(("total".into(), total_s, flops.total()));
            record.extend(forward_table(&table, peak_n, true));
        }
        Some(step) => {
            // `parts_s` keeps its forward-only meaning (plus loss, backward).
            let mut table = rows(&step.forward, &flops);
            table.push(("rest".into(), step.forward_rest_s, 0.0));
            table.push(("loss".into(), step.loss_s, 0.0));
            table.push((
                "backward".into(),
                step.backward_s,
                step.flops_backward.total(),
            ));
            table.push((
                "total".into(),
                total_s,
                flops.total() + step.flops_backward.total(),
            ));
            let fields = forward_table(&table, peak_n, false);
            record.insert("parts_s".into(), fields["parts_s"].clone());
            record.insert("parts_gflop".into(), fields["parts_gflop"].clone());
            record.insert(
                "parts_gflops_per_s".into(),
                fields["parts_gflops_per_s"].clone(),
            );
            record.extend(step_table(step, &flops, total_s, peak_n));
        }
    }
    record.insert(
        "fma_peak_gflops".into(),
        json!({"1": round(peak_1, 1), threads.to_string(): round(peak_n, 1)}),
    );
    record.insert(
        "parts_note".into(),
        json!(if train {
            "the model's own cascade (crate::model::parts); backward per part from the autograd node tags; FLOPs from the layer shapes (cli/bench/parts.rs)"
        } else {
            "the model's own cascade (crate::model::parts); FLOPs from the layer shapes (cli/bench/parts.rs)"
        }),
    );
    Ok(Value::Object(record))
}

/// GFLOP/s of `flop` FLOPs in `seconds`.
fn gflops(flop: f64, seconds: f64) -> f64 {
    flop / seconds.max(1e-9) / 1e9
}

/// The forward table (part, s, GFLOP, GFLOP/s, % of `peak`; printed if
/// `print`) as its `parts_s`, `parts_gflop` and `parts_gflops_per_s` fields.
fn forward_table(table: &[(String, f64, f64)], peak: f64, print: bool) -> Map<String, Value> {
    let (mut parts, mut gflop, mut rate) = (Map::new(), Map::new(), Map::new());
    let say = |line: String| {
        if print {
            eprintln!("{line}");
        }
    };
    say(format!(
        "  {:<26} {:>9} {:>9} {:>9} {:>7}",
        "part", "s", "GFLOP", "GFLOP/s", "% peak"
    ));
    for (name, s, fl) in table {
        parts.insert(name.clone(), json!(round(*s, 4)));
        if *fl > 0.0 {
            let g = gflops(*fl, *s);
            gflop.insert(name.clone(), json!(round(fl / 1e9, 3)));
            rate.insert(name.clone(), json!(round(g, 2)));
            say(format!(
                "  {name:<26} {s:>9.4} {:>9.3} {g:>9.1} {:>6.1}%",
                fl / 1e9,
                100.0 * g / peak
            ));
        } else {
            say(format!("  {name:<26} {s:>9.4}"));
        }
    }
    let mut out = Map::new();
    out.insert("parts_s".into(), Value::Object(parts));
    out.insert("parts_gflop".into(), Value::Object(gflop));
    out.insert("parts_gflops_per_s".into(), Value::Object(rate));
    out
}

/// Prints the train-step table (part: forward s, backward s, step s, step
/// GFLOP, GFLOP/s, % of `peak`) and returns its fields: `parts_backward_s`,
/// `parts_step_s`, `parts_step_gflop`, `parts_step_gflops_per_s`.
fn step_table(step: &StepParts, flops: &PartFlops, total_s: f64, peak: f64) -> Map<String, Value> {
    let (mut bwd, mut both, mut gflop, mut rate) = (Map::new(), Map::new(), Map::new(), Map::new());
    eprintln!(
        "  {:<26} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}",
        "part (train step)", "fwd s", "bwd s", "step s", "GFLOP", "GFLOP/s", "% peak"
    );
    let mut table: Vec<(String, f64, f64, f64)> = Part::all()
        .into_iter()
        .map(|p| {
            let fl = flops.get(p) + step.flops_backward.get(p);
            (part_name(p), step.forward.get(p), step.backward.get(p), fl)
        })
        .collect();
    table.push((
        "rest".into(),
        step.forward_rest_s + step.loss_s,
        step.backward_rest_s,
        0.0,
    ));
    let all_flops = flops.total() + step.flops_backward.total();
    let forward_s = step.forward.sum() + step.forward_rest_s + step.loss_s;
    table.push(("total".into(), forward_s, step.backward_s, all_flops));
    for (name, f, b, fl) in &table {
        // The total's step time is the measured one (it includes the gaps
        // between the timed pieces); every other row is its forward + backward.
        let s = if name == "total" { total_s } else { f + b };
        bwd.insert(name.clone(), json!(round(*b, 4)));
        both.insert(name.clone(), json!(round(s, 4)));
        if *fl > 0.0 {
            let g = gflops(*fl, s);
            gflop.insert(name.clone(), json!(round(fl / 1e9, 3)));
            rate.insert(name.clone(), json!(round(g, 2)));
            eprintln!(
                "  {name:<26} {f:>9.4} {b:>9.4} {s:>9.4} {:>9.3} {g:>9.1} {:>6.1}%",
                fl / 1e9,
                100.0 * g / peak
            );
        } else {
            eprintln!("  {name:<26} {f:>9.4} {b:>9.4} {s:>9.4}");
        }
    }
    let mut out = Map::new();
    out.insert("parts_backward_s".into(), Value::Object(bwd));
    out.insert("parts_step_s".into(), Value::Object(both));
    out.insert("parts_step_gflop".into(), Value::Object(gflop));
    out.insert("parts_step_gflops_per_s".into(), Value::Object(rate));
    out
}
