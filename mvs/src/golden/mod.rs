//! Golden cases: running the network on a case written by the PyTorch
//! reference (`reference/export_case.py`, committed cases in
//! `tests/fixtures/golden/`) and comparing every output with the reference's.
//! Used by `lamvs forward` and by the golden tests, so both apply the same
//! criteria.
//!
//! ```no_run
//! use mvs::golden::{compare_case, run_case, GoldenCase, Tolerances};
//! let case = GoldenCase::open("tests/fixtures/golden/s0_64x96_v5")?;
//! let run = run_case(&case, true)?; // eval, then train + backward
//! let report = compare_case(&case, &run, &Tolerances::default())?;
//! print!("{report}");
//! assert!(report.passed());
//! # Ok::<(), mvs::MvsError>(())
//! ```
//!
//! The two passes follow the reference: **eval** = BN running statistics, no
//! graph; **train** = BN batch statistics, forward + loss + backward, run
//! after eval from the same weights (so its BN running-statistic update is
//! the only one). The case format is described in [`CASE_FORMAT`].

mod case;
mod compare;
mod stats;
mod ties;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use layers::{Array, Kind};
use tensor::{Element, Tensor};

pub use case::{GoldenCase, Manifest, Pass, Reference, ReferenceStage, GOLDEN_FORMAT, STAGES};
pub use compare::{reference_f32_error, Criterion, Report, Row, Tolerances};

use crate::error::{MvsError, Result};
use crate::model::{lamvs_loss, LamvsNet, Mode, Outputs};

/// The case layout, as `lamvs forward --help` prints it.
pub const CASE_FORMAT: &str = "\
CASE FORMAT (lamvsnet-golden-v1, written by reference/export_case.py)
  All .npy files are NumPy arrays, little-endian float32, C order. N = views
  (reference first), H x W = input size, (h_k, w_k) = (H, W) / (4, 2, 1) for
  stage k = 1, 2, 3, D_k = hypotheses of stage k, L = list length (192),
  Q = N - N_t + 1 regulariser passes if N > N_t, else 1.

  manifest.json                 required: format \"lamvsnet-golden-v1\", image_hw [H, W],
                                views N, train_view N_t, ndepths [D_1, D_2, D_3],
                                depth_interval_ratio [3 numbers], dlossw [3 numbers], batch 1
  weights.safetensors           required: every parameter and buffer under its official
                                state_dict name (float32; num_batches_tracked int64)
  imgs.npy                      required: (N, 3, H, W) RGB in [0, 1]
  proj_stage{1,2,3}.npy         required: (N, 2, 4, 4) [extrinsic, stage intrinsic]
  depth_values.npy              required: (L,) initial hypotheses (only the ends are used)
  depth_gt_stage{k}.npy         for the loss: (1, h_k, w_k) ground-truth depth
  mask_stage{k}.npy             for the loss: (1, h_k, w_k), > 0.5 = supervised
  Reference outputs (each optional; what is present is compared):
  {eval,train}_stage{k}_depth.npy        (1, h_k, w_k) winner-take-all depth
  {eval,train}_stage{k}_confidence.npy   (1, h_k, w_k) max probability
  {eval,train}_stage{k}_prob_volume.npy  (Q, D_k, h_k, w_k) softmax over hypotheses (train: Q = 1)
  {eval,train}_stage{k}_hypotheses.npy   (1, D_k, h_k, w_k) per-pixel hypotheses
  {eval,train}_intervals.npy             (3,) per-stage loss bin widths
  {eval,train}_loss.npy                  () or (1,) total loss
  grads.safetensors             d train_loss / d parameter, float32, official names
  grads_f64.safetensors         the same computed in float64 (stored as float32); PyTorch's
                                float32 gradients are ~1 % off these (tests/fixtures/golden)
  bn_after_train.safetensors    BN running_mean / running_var (float32) and
                                num_batches_tracked (int64) after the train pass
  --out writes the same names (and grads.safetensors, bn_after_train.safetensors).
";

/// One stage of a Rust pass, batch 1, in the golden layout.
#[derive(Debug, Clone)]
pub struct StageTensors {
    /// `[1, h, w]`.
    pub depth: Tensor,
    /// `[1, h, w]`.
    pub confidence: Tensor,
    /// `[Q, D, h, w]`.
    pub prob_volume: Tensor,
    /// `[1, D, h, w]`.
    pub hypotheses: Tensor,
    pub interval: f32,
}

/// The outputs of one pass.
#[derive(Debug, Clone)]
pub struct PassOutputs {
    pub stages: Vec<StageTensors>,
    /// The total loss (only with ground truth and `Q = 1`).
    pub loss: Option<f32>,
    /// Wall time of the forward pass (and the loss), seconds.
    pub seconds: f64,
}

impl PassOutputs {
    /// The outputs of a run in precision `T`, as float32.
    fn from_outputs<T: Element>(out: &Outputs<T>, loss: Option<f32>, seconds: f64) -> Self {
        PassOutputs {
            stages: out
                .stages
                .iter()
                .map(|s| StageTensors {
                    depth: s.depth.cast(),
                    confidence: s.confidence.cast(),
                    prob_volume: s.prob_volume.value().cast(),
                    hypotheses: s.hypotheses.cast(),
                    interval: s.interval.as_f64() as f32,
                })
                .collect(),
            loss,
            seconds,
        }
    }
}

/// The train pass: outputs, gradients and BN buffers afterwards.
#[derive(Debug, Clone)]
pub struct TrainOutputs {
    pub pass: PassOutputs,
    /// d loss / d parameter, by official name (a file-format edge: names).
    pub grads: HashMap<String, Tensor<f32>>,
    /// Every BN buffer after the pass, by official name, state_dict order.
    pub bn: Vec<(String, Array)>,
    /// Parameter names in state_dict order (the order `grads.safetensors` is written in).
    pub param_order: Vec<String>,
    /// Wall time of `backward`, seconds.
    pub backward_seconds: f64,
}

/// Both passes of a case.
#[derive(Debug, Clone)]
pub struct CaseRun {
    pub eval: PassOutputs,
    pub train: Option<TrainOutputs>,
    /// The arithmetic the run used.
    pub precision: Precision,
}

/// Arithmetic precision of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// float32, as the reference (the acceptance setting).
    #[default]
    F32,
    /// float64 from the same float32 weights and inputs: separates real
    /// errors from float32 rounding; outputs are rounded to float32 for the
    /// comparison and the written files.
    F64,
}

/// Runs the network on `case` in float32: eval, then (with `train`) train
/// mode with the loss and backward. Errors name the bad file (missing, wrong
/// shape or dtype, weights that do not fit).
pub fn run_case(case: &GoldenCase, train: bool) -> Result<CaseRun> {
    run_case_in(case, train, Precision::F32)
}

/// [`run_case`] in the given precision.
pub fn run_case_in(case: &GoldenCase, train: bool, precision: Precision) -> Result<CaseRun> {
    let mut run = match precision {
        Precision::F32 => run_generic::<f32>(case, train),
        Precision::F64 => run_generic::<f64>(case, train),
    }?;
    run.precision = precision;
    Ok(run)
}

fn run_generic<T: Element>(case: &GoldenCase, train: bool) -> Result<CaseRun> {
    let manifest = case.manifest();
    let inputs = case.inputs()?.cast::<T>();
    let targets = case.targets()?.map(|t| t.cast::<T>());
    let weights_path = case.path("weights.safetensors");
    if !weights_path.is_file() {
        // The same message as GoldenCase::load_net.
        case.load_net()?;
    }
    let mut net = LamvsNet::<T>::from_safetensors(&weights_path, manifest.config())?;
    let weights = net.config().stage_loss_weights;
    if train && manifest.passes() > 1 {
        return Err(MvsError::invalid(
            "train",
            format!(
                "the case has N' = {} > N_t = {} views: {} regulariser passes per stage have no \
                 loss, so there is no train pass (the reference skips it too)",
                manifest.views,
                manifest.train_view,
                manifest.passes()
            ),
        ));
    }
    if train && targets.is_none() {
        return Err(MvsError::dataset(
            case.dir(),
            "train mode needs the ground truth: depth_gt_stage{1,2,3}.npy and mask_stage{1,2,3}.npy",
        ));
    }

    let start = Instant::now();
    let out = net.forward(&inputs, Mode::Eval)?;
    let eval_loss = match &targets {
        Some(t) if manifest.passes() == 1 => {
            Some(lamvs_loss(&out, t, weights)?.value().item()?.as_f64() as f32)
        }
        _ => None,
    };
    let eval = PassOutputs::from_outputs(&out, eval_loss, start.elapsed().as_secs_f64());
    drop(out);

    let train = match (train, &targets) {
        (true, Some(targets)) => {
            let start = Instant::now();
            let out = net.forward(&inputs, Mode::Train)?;
            let loss = lamvs_loss(&out, targets, weights)?;
            let loss_value = loss.value().item()?.as_f64() as f32;
            let pass =
                PassOutputs::from_outputs(&out, Some(loss_value), start.elapsed().as_secs_f64());
            let start = Instant::now();
            loss.backward()?;
            let backward_seconds = start.elapsed().as_secs_f64();
            let named = net.params();
            let grads: HashMap<String, Tensor<f32>> = out
                .grads()
                .iter()
                .filter_map(|(id, g)| named.name_of(id).map(|n| (n.to_string(), g.cast())))
                .collect();
            let params = net.params().cast::<f32>();
            Some(TrainOutputs {
                pass,
                grads,
                bn: params
                    .iter()
                    .filter(|(_, e)| e.kind() == Kind::Buffer)
                    .map(|(n, e)| (n.to_string(), e.value().to_array()))
                    .collect(),
                param_order: params.trainable().map(|(n, _)| n.to_string()).collect(),
                backward_seconds,
            })
        }
        _ => None,
    };
    Ok(CaseRun {
        eval,
        train,
        precision: Precision::F32,
    })
}

/// Compares `run` with every reference output `case` holds.
pub fn compare_case(case: &GoldenCase, run: &CaseRun, tol: &Tolerances) -> Result<Report> {
    let mut report = Report::default();
    compare::compare_pass(
        &mut report.rows,
        Pass::Eval,
        &run.eval,
        &case.reference(Pass::Eval)?,
        tol,
    );
    if let Some(train) = &run.train {
        compare::compare_pass(
            &mut report.rows,
            Pass::Train,
            &train.pass,
            &case.reference(Pass::Train)?,
            tol,
        );
        // PyTorch's float32 gradients are themselves 1–4 % away from its
        // float64 ones on these small, BN-heavy cases, so no float32 code can
        // match them to 1e-3. When the float64 reference exists, gradients are
        // judged against it: within `grad_rel`, or — for a float32 run, where
        // rounding alone is larger — within the reference's own float32 error
        // ("no worse than PyTorch in float32"); the float32-vs-float32 rows are
        // printed for information.
        let grads32 = case.reference_grads()?;
        let grads64 = case.reference_grads_f64()?;
        let label32 = ("grad", "train grads vs torch f32", "grads.safetensors");
        let label64 = (
            "grad_f64",
            "train grads vs torch f64",
            "grads_f64.safetensors",
        );
        match (&grads32, &grads64) {
            (_, Some(g64)) => {
                let mut bound = tol.grad_rel as f64;
                if let Some(g32) = &grads32 {
                    compare::compare_grads(&mut report.rows, train, g32, None, label32);
                    if run.precision == Precision::F32 {
                        bound = bound.max(compare::reference_f32_error(g32, g64)?);
                    }
                }
                compare::compare_grads(&mut report.rows, train, g64, Some(bound), label64);
            }
            (Some(g32), None) => {
                let bound = Some(tol.grad_rel as f64);
                compare::compare_grads(&mut report.rows, train, g32, bound, label32);
            }
            (None, None) => {}
        }
        if let Some(bn) = case.reference_bn()? {
            compare::compare_bn(&mut report.rows, train, &bn, tol);
        }
    }
    Ok(report)
}

/// Writes every output of `run` into `dir` (created) under the golden names;
/// each file is written atomically. Returns the written paths.
pub fn write_outputs(run: &CaseRun, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| MvsError::io(dir, "creating the output folder", e))?;
    let mut written = Vec::new();
    let mut npy = |name: String, t: &Tensor| -> Result<()> {
        let path = dir.join(format!("{name}.npy"));
        layers::npy::write_tensor(&path, t)?;
        written.push(path);
        Ok(())
    };
    let mut passes = vec![(Pass::Eval, &run.eval)];
    if let Some(t) = &run.train {
        passes.push((Pass::Train, &t.pass));
    }
    for (pass, out) in passes {
        let tag = pass.tag();
        for (s, key) in STAGES.iter().enumerate() {
            let o = &out.stages[s];
            npy(format!("{tag}_{key}_depth"), &o.depth)?;
            npy(format!("{tag}_{key}_confidence"), &o.confidence)?;
            npy(format!("{tag}_{key}_prob_volume"), &o.prob_volume)?;
            npy(format!("{tag}_{key}_hypotheses"), &o.hypotheses)?;
        }
        let intervals = Tensor::from_vec(
            &[out.stages.len()],
            out.stages.iter().map(|o| o.interval).collect(),
        )?;
        npy(format!("{tag}_intervals"), &intervals)?;
        if let Some(loss) = out.loss {
            npy(format!("{tag}_loss"), &Tensor::from_vec(&[1], vec![loss])?)?;
        }
    }
    if let Some(t) = &run.train {
        let metadata = Default::default();
        let grads: Vec<(String, Array)> = t
            .param_order
            .iter()
            .filter_map(|n| t.grads.get(n).map(|g| (n.clone(), Array::from_tensor(g))))
            .collect();
        let path = dir.join("grads.safetensors");
        layers::safetensors::write(&path, &grads, &metadata)?;
        written.push(path);
        let path = dir.join("bn_after_train.safetensors");
        layers::safetensors::write(&path, &t.bn, &metadata)?;
        written.push(path);
    }
    Ok(written)
}
