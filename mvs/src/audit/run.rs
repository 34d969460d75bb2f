//! Recording one run of the network: forward (eval mode), or with
//! `backward` train mode + loss + backward; and the float64 twin run that
//! gives every op's float32 rounding error.

use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::mpsc::sync_channel;

use tensor::Element;

use super::trace::{DumpSpec, Header, Link, Trace, TraceRecorder, TRACE_FORMAT};
use crate::error::{MvsError, Result};
use crate::model::{lamvs_loss, Inputs, LamvsNet, Mode, Outputs, Targets};

/// What to record.
#[derive(Debug, Clone, Default)]
pub struct AuditSpec {
    /// Train mode (BN batch statistics) with the loss and `backward`; needs targets.
    pub backward: bool,
    /// `--dump`: tensors to write as `.npy`.
    pub dump: Option<DumpSpec>,
    /// A description for the trace header (case or scene, view).
    pub what: String,
}

/// A recorded run.
pub struct AuditRun<T: Element> {
    pub trace: Trace,
    pub outputs: Outputs<T>,
    /// The `.npy` files `--dump` wrote.
    pub dumped: Vec<PathBuf>,
}

fn header<T: Element>(spec: &AuditSpec) -> Header {
    Header {
        format: TRACE_FORMAT.to_string(),
        source: "lamvs".to_string(),
        granularity: "op".to_string(),
        what: format!(
            "{}, {} mode{}, {}",
            spec.what,
            if spec.backward { "train" } else { "eval" },
            if spec.backward {
                " + loss + backward"
            } else {
                ""
            },
            T::NAME
        ),
    }
}

/// Runs `net` on `inputs` with a recorder on: every op, module output and
/// probe of the forward pass (and of the loss and backward with
/// `spec.backward`) in execution order.
pub fn record_run<T: Element>(
    net: &mut LamvsNet<T>,
    inputs: &Inputs<T>,
    targets: Option<&Targets<T>>,
    spec: &AuditSpec,
) -> Result<AuditRun<T>> {
    record_linked(net, inputs, targets, spec, Link::None)
}

pub(crate) fn record_linked<T: Element>(
    net: &mut LamvsNet<T>,
    inputs: &Inputs<T>,
    targets: Option<&Targets<T>>,
    spec: &AuditSpec,
    link: Link,
) -> Result<AuditRun<T>> {
    if spec.backward && targets.is_none() {
        return Err(MvsError::invalid(
            "backward",
            "--backward needs ground truth (a case with depth_gt/mask files, a scene with depth)",
        ));
    }
    if let Some(d) = &spec.dump {
        std::fs::create_dir_all(&d.dir)
            .map_err(|e| MvsError::io(&d.dir, "creating the dump folder", e))?;
    }
    let mut recorder = TraceRecorder::new(spec.dump.clone());
    recorder.link = link;
    let recorder = Rc::new(RefCell::new(recorder));
    let weights = net.config().stage_loss_weights;
    let outputs = autograd::record_ops(recorder.clone(), || -> Result<Outputs<T>> {
        match (spec.backward, targets) {
            (true, Some(t)) => {
                let out = net.forward(inputs, Mode::Train)?;
                let loss = {
                    let _step = autograd::scope("loss");
                    lamvs_loss(&out, t, weights)?
                };
                loss.backward()?;
                Ok(out)
            }
            _ => net.forward(inputs, Mode::Eval),
        }
    });
    let recorder = Rc::try_unwrap(recorder)
        .map_err(|_| MvsError::invalid("audit", "the recorder is still shared"))?
        .into_inner();
    let (records, dumped) = recorder.finish()?;
    let outputs = outputs?;
    Ok(AuditRun {
        trace: Trace {
            header: header::<T>(spec),
            records,
        },
        outputs,
        dumped,
    })
}

/// The float32 run of `net` with, in a second thread, its float64 twin (the
/// same weights and inputs widened exactly): both record every op; the twin
/// hands each value to the float32 side, which stores per op
/// `f64_rel = ‖x₃₂ − x₆₄‖₂ / ‖x₆₄‖₂` and `f64_max_abs`. One op's values are
/// in flight at a time (a rendezvous channel), so memory stays that of one
/// run plus one tensor. Returns the float32 run and the float64 trace.
pub fn record_with_f64(
    net: &mut LamvsNet<f32>,
    inputs: &Inputs<f32>,
    targets: Option<&Targets<f32>>,
    spec: &AuditSpec,
) -> Result<(AuditRun<f32>, Trace)> {
    let mut net64 = LamvsNet::<f64>::new(net.config().clone(), 0)?;
    *net64.params_mut() = net.params().cast::<f64>();
    let inputs64 = inputs.cast::<f64>();
    let targets64 = targets.map(|t| t.cast::<f64>());
    let spec64 = AuditSpec {
        dump: None,
        ..spec.clone()
    };
    let (tx, rx) = sync_channel(0);
    std::thread::scope(|scope| {
        let twin = scope.spawn(move || -> Result<Trace> {
            let run = record_linked(
                &mut net64,
                &inputs64,
                targets64.as_ref(),
                &spec64,
                Link::Send(tx),
            )?;
            Ok(run.trace)
        });
        let run32 = record_linked(net, inputs, targets, spec, Link::Receive(rx));
        let trace64 = twin
            .join()
            .map_err(|_| MvsError::invalid("f64", "the float64 run panicked"))?;
        let (run32, trace64) = (run32?, trace64?);
        if run32.trace.records.len() != trace64.records.len() {
            return Err(MvsError::invalid(
                "f64",
                format!(
                    "the float64 run recorded {} ops, the float32 run {}",
                    trace64.records.len(),
                    run32.trace.records.len()
                ),
            ));
        }
        Ok((run32, trace64))
    })
}
