//! `lamvs audit`: every numeric step of a run, visible, comparable and
//! reproducible.
//!
//! * [`record_run`]: one forward (eval) or train forward + loss + backward
//!   with an [`autograd::Recorder`] installed; every op, in execution order,
//!   becomes a [`Record`]: the op, the paper step (the scope path the model
//!   code opens: `features view v`, `stage s`, `pairwise cost source k`,
//!   `view-preserved volume`, `CostRegNet`, `softmax`, `regression`, `loss`,
//!   and the modules by their official names), input and output shapes,
//!   dtype, min / max / mean / std / L2, NaN and infinity counts and an
//!   FNV-1a hash of the exact bits. [`Trace::write_jsonl`] / [`Trace::to_table`].
//! * [`record_with_f64`]: the same run in float64 beside it, op by op
//!   (`f64_rel`, `f64_max_abs` per record), [`precision_plot`].
//! * [`compare_traces`]: the first op (or module output, against the PyTorch
//!   hook script's trace) whose statistics differ beyond a tolerance.

//!
//! Off (no recorder), an op pays one thread-local flag read; scopes and
//! probes the same, with no allocation.

mod compare;
pub mod pictures;
mod run;
mod trace;

pub use compare::{compare_traces, stats_differ, Comparison, Divergence, Granularity};
pub use run::{record_run, record_with_f64, AuditRun, AuditSpec};
pub use trace::{
    glob_match, stats_of, tensor_stats, DumpSpec, Fnv1a, Header, Record, Stats, Trace,
    TraceRecorder, TRACE_FORMAT,
};

use crate::viz::plot::{plot, Series};
use crate::viz::Picture;

/// The float32-vs-float64 error along the network: per forward record with
/// `f64_rel`, `log10` of it (zero errors drawn at 1e-17); x = record id.
/// Blue: ops; red: module outputs.
pub fn precision_plot(trace: &Trace) -> Picture {
    let point = |r: &Record| r.f64_rel.map(|e| (r.id as f64, e.max(1e-17)));
    let ops: Vec<(f64, f64)> = trace
        .records
        .iter()
        .filter(|r| r.pass == "forward")
        .filter_map(point)
        .collect();
    let modules: Vec<(f64, f64)> = trace
        .records
        .iter()
        .filter(|r| r.pass == "forward" && !r.module_outputs.is_empty())
        .filter_map(point)
        .collect();
    plot(
        900,
        300,
        &[
            Series {
                colour: [31, 100, 200],
                points: ops,
            },
            Series {
                colour: [210, 40, 30],
                points: modules,
            },
        ],
        true,
    )
}

/// The float32-vs-float64 table: one row per paper step (the scope path
/// without module names), the worst and the last op's relative error in it,
/// in network order.
pub fn precision_table(trace: &Trace) -> String {
    let mut rows: Vec<(String, usize, f64, f64, String)> = Vec::new();
    for r in trace.records.iter().filter(|r| r.pass == "forward") {
        let Some(e) = r.f64_rel else { continue };
        let step = r
            .step
            .split(" / ")
            .filter(|p| !p.contains('.'))
            .collect::<Vec<_>>()
            .join(" / ");
        match rows.last_mut() {
            Some(row) if row.0 == step => {
                row.1 += 1;
                row.2 = row.2.max(e);
                row.3 = e;
                row.4 = r.op.clone();
            }
            _ => rows.push((step, 1, e, e, r.op.clone())),
        }
    }
    let mut out = String::from(
        "| step | ops | worst ‖x₃₂−x₆₄‖/‖x₆₄‖ | last op | its error |\n|---|---|---|---|---|\n",
    );
    for (step, n, worst, last, op) in rows {
        out.push_str(&format!(
            "| {} | {n} | {worst:.2e} | {op} | {last:.2e} |\n",
            if step.is_empty() { "(top)" } else { &step }
        ));
    }
    out
}
