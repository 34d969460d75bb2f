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
//! `approx_flops_warp_plus_product`. A training step's backward costs twice
//! its forward (`d_x` and `d_w` of every convolution).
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
use crate::model::parts::{self, PartTimes};
use crate::model::{
    lamvs_loss, Inputs, LamvsConfig, LamvsNet, Mode, Targets, FEATURE_CHANNELS, STAGE_SCALE,
};

/// FeatureNet FLOPs per pixel of one view (see the module docs).
const FEATURENET_FLOPS_PER_PIXEL: f64 = 17_200.0;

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

    fn total(&self) -> f64 {
        self.featurenet
            + self.cost_construction.iter().sum::<f64>()
            + self.costregnet.iter().sum::<f64>()
    }
}

/// The per-part rows of the table: (name, seconds, FLOPs).
fn rows(times: &PartTimes, flops: &PartFlops) -> Vec<(String, f64, f64)> {
    let mut rows = vec![("featurenet".to_string(), times.featurenet, flops.featurenet)];
    for s in 0..3 {
        rows.push((
            format!("cost_construction_stage{}", s + 1),
            times.cost_construction[s],
            flops.cost_construction[s],
        ));
    }
    for s in 0..3 {
        rows.push((
            format!("costregnet_stage{}", s + 1),
            times.costregnet[s],
            flops.costregnet[s],
        ));
    }
    rows
}

/// The `--parts` record of one extra pass of `case` (`Mode::Eval` forward,
/// or a train step: `Mode::Train` forward + loss + backward), with the FMA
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
    let (mut loss_s, mut backward_s) = (0.0, 0.0);
    if train {
        let t = Instant::now();
        let loss = lamvs_loss(&out, targets, config.stage_loss_weights)?;
        loss_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        loss.backward()?;
        backward_s = t.elapsed().as_secs_f64();
    }
    let total_s = total.elapsed().as_secs_f64();
    let (_, views, h, w) = inputs.dims()?;
    let passes = std::array::from_fn(|s| out.stages[s].passes);
    drop(out);
    let flops = PartFlops::new(&config, views, (h, w), passes);

    let threads = rayon::current_num_threads();
    let peak_1 = fma_peak_gflops(1, 0.3);
    let peak_n = fma_peak_gflops(threads, 0.3);
    let mut parts = Map::new();
    let mut gflop = Map::new();
    let mut rate = Map::new();
    eprintln!(
        "parts of one {} pass ({threads} threads; FMA peak {peak_n:.1} GFLOP/s, {peak_1:.1} on 1 thread):",
        if train { "train" } else { "eval" }
    );
    eprintln!(
        "  {:<26} {:>9} {:>9} {:>9} {:>7}",
        "part", "s", "GFLOP", "GFLOP/s", "% peak"
    );
    let mut table = rows(&times, &flops);
    table.push(("rest".into(), forward_s - times.sum(), 0.0));
    if train {
        table.push(("loss".into(), loss_s, 0.0));
        table.push(("backward".into(), backward_s, 2.0 * flops.total()));
    }
    table.push((
        "total".into(),
        total_s,
        if train { 3.0 } else { 1.0 } * flops.total(),
    ));
    for (name, s, fl) in &table {
        parts.insert(name.clone(), json!(round(*s, 4)));
        if *fl > 0.0 {
            let g = fl / s.max(1e-9) / 1e9;
            gflop.insert(name.clone(), json!(round(fl / 1e9, 3)));
            rate.insert(name.clone(), json!(round(g, 2)));
            eprintln!(
                "  {name:<26} {s:>9.4} {:>9.3} {g:>9.1} {:>6.1}%",
                fl / 1e9,
                100.0 * g / peak_n
            );
        } else {
            eprintln!("  {name:<26} {s:>9.4}");
        }
    }
    Ok(json!({
        "parts_s": parts,
        "parts_gflop": gflop,
        "parts_gflops_per_s": rate,
        "fma_peak_gflops": {"1": round(peak_1, 1), threads.to_string(): round(peak_n, 1)},
        "parts_note": "the model's own cascade (crate::model::parts); FLOPs from the layer shapes (cli/bench/parts.rs)",
    }))
}
