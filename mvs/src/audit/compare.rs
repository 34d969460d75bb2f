//! `lamvs audit --compare A.jsonl B.jsonl`: the first op whose output differs.
//!
//! Two lamvs traces (same network code) are compared op by op: the same op
//! names and shapes in the same order, then the statistics. A trace of
//! module granularity (the PyTorch hook script's) sees only module outputs,
//! so against it both sides are reduced to the records that end a module
//! (`module_outputs`), matched by module name and call count, in order.
//!
//! Statistics `s ∈ {min, max, mean, std, rms}` agree when
//! `|s_A − s_B| ≤ tol · scale`, `scale = max(|min_B|, |max_B|)` (B is the
//! reference side), and the NaN / infinity counts are equal. The default
//! `tol = 1e-4` is the golden tolerance of probabilities and confidences
//! (values in `[0, 1]`) applied relative to each tensor's range. `tol = 0`
//! demands equal content hashes (bit-identical runs).

use std::fmt;

use super::trace::{Record, Stats, Trace};

/// How two traces were lined up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Granularity {
    Op,
    Module,
}

/// One compared point: the records of both traces and, if they differ, why.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// Position in the compared sequence.
    pub index: usize,
    /// The module name (module granularity) or the op.
    pub name: String,
    pub a: Option<Record>,
    pub b: Option<Record>,
    pub reason: String,
}

/// The result of [`compare_traces`].
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub granularity: Granularity,
    /// Points compared before the first difference (all of them if none).
    pub agreed: usize,
    /// Points in each sequence.
    pub len_a: usize,
    pub len_b: usize,
    pub first: Option<Divergence>,
    pub tol: f64,
}

impl Comparison {
    pub fn agrees(&self) -> bool {
        self.first.is_none()
    }
}

/// Named points of a trace, in order.
type Points = Vec<(String, Record)>;

/// The forward records that end a module, each named `name#k` (k-th call).
fn module_points(trace: &Trace) -> Points {
    let mut calls: std::collections::HashMap<String, usize> = Default::default();
    let mut out = Vec::new();
    for r in trace.records.iter().filter(|r| r.pass == "forward") {
        for m in &r.module_outputs {
            let k = calls.entry(m.clone()).or_insert(0);
            out.push((format!("{m}#{k}"), r.clone()));
            *k += 1;
        }
    }
    out
}

/// `None` if the statistics agree, otherwise what differs.
pub fn stats_differ(a: &Stats, b: &Stats, tol: f64) -> Option<String> {
    if a.numel != b.numel {
        return Some(format!("{} vs {} elements", a.numel, b.numel));
    }
    if (a.nan, a.inf) != (b.nan, b.inf) {
        return Some(format!(
            "non-finite counts differ: NaN {} vs {}, inf {} vs {}",
            a.nan, b.nan, a.inf, b.inf
        ));
    }
    let scale = b.min.unwrap_or(0.0).abs().max(b.max.unwrap_or(0.0).abs());
    let rms = |s: &Stats| s.l2.map(|l| l / (s.numel.max(1) as f64).sqrt());
    let pairs = [
        ("min", a.min, b.min),
        ("max", a.max, b.max),
        ("mean", a.mean, b.mean),
        ("std", a.std, b.std),
        ("rms", rms(a), rms(b)),
    ];
    for (name, x, y) in pairs {
        match (x, y) {
            (Some(x), Some(y)) => {
                let d = (x - y).abs();
                if d > tol * scale || !d.is_finite() {
                    return Some(format!(
                        "{name} {x:.6e} vs {y:.6e}: |Δ| = {d:.3e} > tol · scale = {tol:e} · {scale:.3e}"
                    ));
                }
            }
            (None, None) => {}
            _ => return Some(format!("{name}: one side has no finite element")),
        }
    }
    None
}

fn point_differs(a: &Record, b: &Record, tol: f64, same_op: bool) -> Option<String> {
    if same_op && a.op != b.op {
        return Some(format!("op {} vs {}", a.op, b.op));
    }
    if a.shape != b.shape {
        return Some(format!("shape {:?} vs {:?}", a.shape, b.shape));
    }
    if tol == 0.0 {
        return (a.hash != b.hash).then(|| format!("content hash {} vs {}", a.hash, b.hash));
    }
    stats_differ(&a.stats, &b.stats, tol)
}

/// Lines up `a` and `b` (module granularity if either trace is) and
/// returns the first point that differs beyond `tol`.
pub fn compare_traces(a: &Trace, b: &Trace, tol: f64) -> Comparison {
    let module = a.header.granularity == "module" || b.header.granularity == "module";
    let (pa, pb): (Points, Points) = if module {
        (module_points(a), module_points(b))
    } else {
        let named = |t: &Trace| {
            t.records
                .iter()
                .map(|r| (format!("{} {}", r.pass, r.op), r.clone()))
                .collect()
        };
        (named(a), named(b))
    };
    let mut first = None;
    let mut agreed = 0;
    for i in 0..pa.len().max(pb.len()) {
        let (x, y) = (pa.get(i), pb.get(i));
        let reason = match (x, y) {
            (Some((na, ra)), Some((nb, rb))) => {
                if na != nb {
                    Some(format!("the traces differ in structure: {na} vs {nb}"))
                } else {
                    point_differs(ra, rb, tol, !module)
                }
            }
            (Some(_), None) => Some("B ends here".to_string()),
            (None, Some(_)) => Some("A ends here".to_string()),
            (None, None) => None,
        };
        if let Some(reason) = reason {
            first = Some(Divergence {
                index: i,
                name: x.or(y).map(|p| p.0.clone()).unwrap_or_default(),
                a: x.map(|p| p.1.clone()),
                b: y.map(|p| p.1.clone()),
                reason,
            });
            break;
        }
        agreed += 1;
    }
    Comparison {
        granularity: if module {
            Granularity::Module
        } else {
            Granularity::Op
        },
        agreed,
        len_a: pa.len(),
        len_b: pb.len(),
        first,
        tol,
    }
}

fn describe(side: &str, r: &Option<Record>) -> String {
    let Some(r) = r else {
        return format!("  {side}: (none)\n");
    };
    let n = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{v:.6e}"));
    let s = &r.stats;
    format!(
        "  {side}: #{} {} {} {:?} {}  min {} max {} mean {} std {} l2 {} nan {} inf {} hash {}\n      step: {}\n",
        r.id,
        r.pass,
        r.op,
        r.shape,
        r.dtype,
        n(s.min),
        n(s.max),
        n(s.mean),
        n(s.std),
        n(s.l2),
        s.nan,
        s.inf,
        r.hash,
        r.step
    )
}

impl fmt::Display for Comparison {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match self.granularity {
            Granularity::Op => "ops",
            Granularity::Module => "module outputs",
        };
        match &self.first {
            None => writeln!(
                f,
                "the traces agree: {} {what} within tol {:e} ({} in A, {} in B)",
                self.agreed, self.tol, self.len_a, self.len_b
            ),
            Some(d) => {
                writeln!(
                    f,
                    "first difference at {what} #{} ({}) after {} agreeing: {}",
                    d.index, d.name, self.agreed, d.reason
                )?;
                write!(f, "{}{}", describe("A", &d.a), describe("B", &d.b))
            }
        }
    }
}
