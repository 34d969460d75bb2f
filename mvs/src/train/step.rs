//! One optimiser step and the per-stage figures of a forward pass.
//!
//! Training step (SPEC §6.1, §7.1): forward in train mode (BN batch
//! statistics over the B samples), `L = Σ_s w_s L_s`, backward, one Adam
//! update at the scheduled rate. Figures are in scene units and in depth
//! intervals `Δ = (dv_{L−1} − dv_0)/L` of each sample's hypothesis list
//! (the base interval of SPEC §5.6; 2.64 mm on DTU), which compare across
//! scenes of any scale.

use autograd::Var;
use layers::{Adam, ParamId};
use tensor::Tensor;

use crate::error::{MvsError, Result};
use crate::model::cascade::base_interval;
use crate::model::{
    coverage, depth_metrics, depth_metrics_in_units, stage_losses, weighted_loss, Inputs, LamvsNet,
    Mode, Outputs, Targets,
};
use tensor::ops::layout::narrow;

/// Figures of one forward pass (a training batch or a validation sample).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Figures {
    /// `Σ_s w_s L_s`.
    pub loss: f64,
    /// `L_s`, coarse → fine.
    pub stage_loss: [f64; 3],
    /// Mean |depth − GT| of each stage, scene units.
    pub stage_abs: [f64; 3],
    /// … in intervals Δ.
    pub stage_abs_iv: [f64; 3],
    /// Share of valid pixels whose GT lies inside each stage's hypothesis range.
    pub stage_coverage: [f64; 3],
    /// Final stage: fraction of valid pixels with error > 2, 4, 8 scene units.
    pub thres: [f64; 3],
    /// … > 2, 4, 8 intervals Δ.
    pub thres_iv: [f64; 3],
}

impl Figures {
    /// Element-wise mean of `all` (NaN-free inputs give NaN-free output).
    pub fn mean(all: &[Figures]) -> Figures {
        let n = all.len().max(1) as f64;
        let mut m = Figures::default();
        for f in all {
            m.loss += f.loss / n;
            for s in 0..3 {
                m.stage_loss[s] += f.stage_loss[s] / n;
                m.stage_abs[s] += f.stage_abs[s] / n;
                m.stage_abs_iv[s] += f.stage_abs_iv[s] / n;
                m.stage_coverage[s] += f.stage_coverage[s] / n;
                m.thres[s] += f.thres[s] / n;
                m.thres_iv[s] += f.thres_iv[s] / n;
            }
        }
        m
    }
}

/// `Δ` of every batch element (`depth_values [B, L]`).
pub fn intervals(inputs: &Inputs) -> Result<Vec<f64>> {
    let &[b, _] = inputs.depth_values.shape() else {
        return Err(MvsError::invalid("depth_values", "expected [B, L]"));
    };
    (0..b)
        .map(|i| Ok(base_interval(&narrow(&inputs.depth_values, 0, i, 1)?)? as f64))
        .collect()
}

/// The figures of `out` against `targets`, given the stage losses.
pub fn figures(
    out: &Outputs,
    targets: &Targets,
    stage_loss: [f64; 3],
    weights: [f32; 3],
    delta: &[f64],
) -> Result<Figures> {
    let mut f = Figures {
        stage_loss,
        loss: (0..3).map(|s| weights[s] as f64 * stage_loss[s]).sum(),
        ..Figures::default()
    };
    for (s, stage) in out.stages.iter().enumerate() {
        let (depth, gt, mask) = (&stage.depth, &targets.depth[s], &targets.mask[s]);
        f.stage_abs[s] = depth_metrics(depth, gt, mask)?.abs_error;
        f.stage_abs_iv[s] = depth_metrics_in_units(depth, gt, mask, delta)?.abs_error;
        f.stage_coverage[s] = coverage(&stage.hypotheses, stage.interval, gt, mask)?;
    }
    let last = out.last();
    let m = depth_metrics(&last.depth, &targets.depth[2], &targets.mask[2])?;
    let iv = depth_metrics_in_units(&last.depth, &targets.depth[2], &targets.mask[2], delta)?;
    f.thres = [m.thres2, m.thres4, m.thres8];
    f.thres_iv = [iv.thres2, iv.thres4, iv.thres8];
    Ok(f)
}

fn values(stages: &[Var]) -> Result<[f64; 3]> {
    let mut v = [0.0; 3];
    for (s, l) in stages.iter().enumerate().take(3) {
        v[s] = l.value().item()? as f64;
    }
    Ok(v)
}

/// A non-finite value met during a step: what, and where it appeared first.
#[derive(Debug, Clone, PartialEq)]
pub struct NonFinite {
    /// What the step saw: the loss (and its stage) or the first parameter
    /// whose gradient is not finite.
    pub what: String,
    /// The op and tape node that first produced a NaN or an infinity, from
    /// re-running the step under [`autograd::check_finite`]; `None` if the
    /// re-run saw none (it should see the same values as the step).
    pub origin: Option<autograd::NonFinite>,
}

/// The BN running statistics of `net` by id, taken before a step so that a
/// failed step can be re-run from the same state. No data is copied (the
/// tensors share the store's buffers; the forward replaces them rather than
/// writing them).
fn float_buffers(net: &LamvsNet) -> Vec<(ParamId, Tensor<f32>)> {
    net.params()
        .iter()
        .enumerate()
        .filter(|(_, (_, e))| e.kind() == layers::Kind::Buffer)
        .filter_map(|(i, (_, e))| match e.value() {
            layers::Value::Float(t) => Some((ParamId(i), t.clone())),
            layers::Value::Int(_) => None,
        })
        .collect()
}

fn restore_buffers(net: &mut LamvsNet, saved: &[(ParamId, Tensor<f32>)]) -> Result<()> {
    for (id, t) in saved {
        net.params_mut().set_tensor_at(*id, t.clone())?;
    }
    Ok(())
}

/// Re-runs the failed step (forward, loss, backward; no update) from the
/// pre-step state under [`autograd::check_finite`] and returns the first
/// non-finite op: the forward hit if any (a non-finite value poisons every
/// gradient downstream), otherwise the backward hit. The state is left as it
/// was before the step (the re-run's BN statistics are undone too), so it can
/// be saved for inspection. Counters (`num_batches_tracked`) are restored as
/// well.
fn diagnose(
    net: &mut LamvsNet,
    before: &[(ParamId, Tensor<f32>)],
    counters: &[(ParamId, i64)],
    inputs: &Inputs,
    targets: &Targets,
) -> Result<Option<autograd::NonFinite>> {
    let restore = |net: &mut LamvsNet| -> Result<()> {
        restore_buffers(net, before)?;
        for (id, c) in counters {
            net.params_mut().set_counter_at(*id, *c)?;
        }
        Ok(())
    };
    restore(net)?;
    let weights = net.config().stage_loss_weights;
    let (run, report) = autograd::check_finite(|| -> Result<()> {
        let out = net.forward(inputs, Mode::Train)?;
        let stages = stage_losses(&out, targets)?;
        weighted_loss(&stages, weights)?.backward()?;
        Ok(())
    });
    restore(net)?;
    run?;
    Ok(report.first().cloned())
}

fn int_counters(net: &LamvsNet) -> Vec<(ParamId, i64)> {
    net.params()
        .iter()
        .enumerate()
        .filter_map(|(i, (_, e))| match e.value() {
            layers::Value::Int(t) => Some((ParamId(i), t.data().first().copied().unwrap_or(0))),
            layers::Value::Float(_) => None,
        })
        .collect()
}

/// Wall-clock seconds of a step's parts.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimes {
    /// Forward pass, loss and backward pass.
    pub forward_backward: f64,
    /// Everything else in the step: figures, gradient check, Adam update.
    pub other: f64,
}

/// What [`train_step`] hands back.
pub enum StepOutcome {
    Done(Figures, StepTimes),
    /// The loss or a gradient is NaN/Inf; nothing was updated.
    NonFinite(Figures, NonFinite),
}

/// One optimiser step at learning rate `lr`: forward (train mode), loss,
/// backward, Adam update in place. BN running statistics are updated by
/// the forward pass. If the loss or any gradient is not finite the step is
/// re-run from the same state under [`autograd::check_finite`] to find the op
/// and tape node that produced it first; the weights, BN statistics and Adam
/// state are left as they were before the step.
pub fn train_step(
    net: &mut LamvsNet,
    adam: &mut Adam,
    lr: f64,
    inputs: &Inputs,
    targets: &Targets,
) -> Result<StepOutcome> {
    let t0 = std::time::Instant::now();
    let delta = intervals(inputs)?;
    adam.set_lr(lr)?;
    let weights = net.config().stage_loss_weights;
    let (buffers, counters) = (float_buffers(net), int_counters(net));
    let out = net.forward(inputs, Mode::Train)?;
    let stages = stage_losses(&out, targets)?;
    let loss = weighted_loss(&stages, weights)?;
    let stage_values = values(&stages)?;
    let mut forward_backward = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let figs = autograd::no_grad(|| figures(&out, targets, stage_values, weights, &delta))?;
    if !figs.loss.is_finite() {
        let stage = stage_values
            .iter()
            .position(|v| !v.is_finite())
            .unwrap_or(0);
        drop((loss, stages, out));
        let origin = diagnose(net, &buffers, &counters, inputs, targets)?;
        return Ok(StepOutcome::NonFinite(
            figs,
            NonFinite {
                what: format!(
                    "loss {} (stage {} loss {})",
                    figs.loss,
                    stage + 1,
                    stage_values[stage]
                ),
                origin,
            },
        ));
    }
    let mut other = t1.elapsed().as_secs_f64();
    let t2 = std::time::Instant::now();
    loss.backward()?;
    drop((loss, stages));
    forward_backward += t2.elapsed().as_secs_f64();
    let t3 = std::time::Instant::now();
    let grads = out.take_grads();
    drop(out);
    let bad = net
        .params()
        .trainable_ids()
        .find_map(|(id, name, _)| match grads.get(id) {
            Some(g) if !g.all_finite() => Some(format!("gradient of {name} {:?}", g.shape())),
            _ => None,
        });
    if let Some(what) = bad {
        drop(grads);
        let origin = diagnose(net, &buffers, &counters, inputs, targets)?;
        return Ok(StepOutcome::NonFinite(figs, NonFinite { what, origin }));
    }
    adam.step(net.params_mut(), &grads)?;
    drop(grads);
    other += t3.elapsed().as_secs_f64();
    Ok(StepOutcome::Done(
        figs,
        StepTimes {
            forward_backward,
            other,
        },
    ))
}

/// Eval-mode figures of one validation batch (BN running statistics, no graph).
pub fn eval_figures(net: &mut LamvsNet, inputs: &Inputs, targets: &Targets) -> Result<Figures> {
    let delta = intervals(inputs)?;
    let weights = net.config().stage_loss_weights;
    let out = net.forward(inputs, Mode::Eval)?;
    autograd::no_grad(|| {
        let stages = stage_losses(&out, targets)?;
        figures(&out, targets, values(&stages)?, weights, &delta)
    })
}
