//! The trace: one [`Record`] per op in execution order, built by a
//! [`TraceRecorder`] installed with [`autograd::record_ops`], and its two
//! renderings (JSONL for machines, an aligned table for people).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender};

use autograd::{OpEvent, Phase, Recorder, Scope, Values};
use serde::{Deserialize, Serialize};
use tensor::{Element, Tensor};

use crate::error::{MvsError, Result};

/// The first line of every trace file names the format.
pub const TRACE_FORMAT: &str = "lamvs-audit-v1";

/// The header line of a trace file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// [`TRACE_FORMAT`].
    pub format: String,
    /// Who wrote it: `lamvs` or `pytorch`.
    pub source: String,
    /// `op`: every op (lamvs); `module`: one record per module output (the
    /// PyTorch hook script sees only module boundaries).
    pub granularity: String,
    /// What ran (case or scene, view, mode, precision).
    pub what: String,
}

/// Summary statistics of one tensor. The float statistics are over the
/// finite elements (`None` when there is none); NaN and infinities are counted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Stats {
    pub numel: usize,
    pub min: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
    /// Population standard deviation.
    pub std: Option<f64>,
    /// `‖x‖₂`.
    pub l2: Option<f64>,
    pub nan: usize,
    pub inf: usize,
}

/// One op of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Position in the trace (execution order; backward records follow the forward ones).
    pub id: usize,
    /// `forward` or `backward` (a backward record holds the gradient of a
    /// forward node's output).
    pub pass: String,
    /// The op (`conv2d`, `batch_norm_eval`, …) or a probe (`hypotheses`, `wta_depth`).
    pub op: String,
    /// The paper step: the scope path, outermost first, joined by ` / `
    /// (`stage 2 / pairwise cost source 3 / cost_aggregation.prob.1`).
    pub step: String,
    /// The modules whose output this op's result is (their last op),
    /// innermost first: the points both traces of a lamvs-vs-PyTorch
    /// comparison can see.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub module_outputs: Vec<String>,
    /// Forward: the record ids that produced the inputs (`None`: a network
    /// input, a parameter or a value computed outside the ops). Backward:
    /// the forward record whose output gradient this is.
    pub inputs: Vec<Option<usize>>,
    pub input_shapes: Vec<Vec<usize>>,
    pub shape: Vec<usize>,
    pub dtype: String,
    pub stats: Stats,
    /// FNV-1a 64 of the elements' exact bits (little-endian, native width), hex.
    pub hash: String,
    /// With `--f64`: `‖x₃₂ − x₆₄‖₂ / ‖x₆₄‖₂` against the float64 twin run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f64_rel: Option<f64>,
    /// With `--f64`: `max |x₃₂ − x₆₄|`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f64_max_abs: Option<f64>,
}

/// A whole trace.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    pub header: Header,
    pub records: Vec<Record>,
}

/// Incremental FNV-1a 64 (the same function as [`crate::infer::plan::fnv1a64`],
/// fed element by element instead of from one byte buffer).
#[derive(Debug, Clone, Copy)]
pub struct Fnv1a(u64);

impl Default for Fnv1a {
    fn default() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv1a {
    pub fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    pub fn finish(self) -> u64 {
        self.0
    }
}

/// Statistics and hash of `data`; `bits` gives an element's little-endian bytes.
fn summarize<T: Element, const N: usize>(data: &[T], bits: impl Fn(T) -> [u8; N]) -> (Stats, u64) {
    let mut hash = Fnv1a::default();
    let (mut nan, mut inf, mut finite) = (0usize, 0usize, 0usize);
    let (mut lo, mut hi, mut sum, mut sq) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
    for &v in data {
        hash.bytes(&bits(v));
        let x = v.as_f64();
        if x.is_nan() {
            nan += 1;
        } else if x.is_infinite() {
            inf += 1;
        } else {
            finite += 1;
            lo = lo.min(x);
            hi = hi.max(x);
            sum += x;
            sq += x * x;
        }
    }
    let stats = if finite == 0 {
        Stats {
            numel: data.len(),
            nan,
            inf,
            ..Stats::default()
        }
    } else {
        let mean = sum / finite as f64;
        // Second pass: the variance about the mean (no cancellation).
        let var = data
            .iter()
            .map(|v| v.as_f64())
            .filter(|x| x.is_finite())
            .map(|x| (x - mean) * (x - mean))
            .sum::<f64>()
            / finite as f64;
        Stats {
            numel: data.len(),
            min: Some(lo),
            max: Some(hi),
            mean: Some(mean),
            std: Some(var.sqrt()),
            l2: Some(sq.sqrt()),
            nan,
            inf,
        }
    };
    (stats, hash.finish())
}

/// Statistics and hash of a tensor of either precision.
pub fn tensor_stats(values: Values<'_>) -> (Stats, u64, &'static str) {
    match values {
        Values::F32(t) => {
            let (s, h) = summarize(t.data(), |v: f32| v.to_bits().to_le_bytes());
            (s, h, "f32")
        }
        Values::F64(t) => {
            let (s, h) = summarize(t.data(), |v: f64| v.to_bits().to_le_bytes());
            (s, h, "f64")
        }
        Values::Other(shape) => (
            Stats {
                numel: shape.iter().product(),
                ..Stats::default()
            },
            0,
            "other",
        ),
    }
}

/// A simple glob: `*` matches any run of characters, everything else itself.
pub fn glob_match(pattern: &str, text: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == text;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !text.starts_with(first) || text.len() < first.len() + last.len() || !text.ends_with(last) {
        return false;
    }
    let mut rest = &text[first.len()..text.len() - last.len()];
    for part in &parts[1..parts.len() - 1] {
        match rest.find(part) {
            Some(at) => rest = &rest[at + part.len()..],
            None => return false,
        }
    }
    true
}

/// Which tensors `--dump` writes: records whose `step / op` matches `pattern`.
#[derive(Debug, Clone)]
pub struct DumpSpec {
    pub pattern: String,
    pub dir: PathBuf,
}

/// The float64 twin of a run, linked op by op (see [`super::precision`]).
pub(crate) enum Link {
    None,
    /// The float64 run: sends each value, widened, to the float32 side.
    Send(SyncSender<(String, Vec<usize>, Vec<f64>)>),
    /// The float32 run: receives the twin's value of each op.
    Receive(Receiver<(String, Vec<usize>, Vec<f64>)>),
}

/// Builds a [`Trace`] from the events of [`autograd::record_ops`].
pub struct TraceRecorder {
    records: Vec<Record>,
    /// Output address → record id (the latest value at that address).
    by_addr: HashMap<usize, usize>,
    /// Tape node → forward record id.
    by_node: HashMap<usize, usize>,
    /// The scope stack of the previous forward event.
    prev_scopes: Vec<Scope>,
    dump: Option<DumpSpec>,
    dumped: Vec<PathBuf>,
    pub(crate) link: Link,
    /// The first error (a dump that failed, a twin run that diverged in structure).
    error: Option<MvsError>,
}

impl TraceRecorder {
    pub fn new(dump: Option<DumpSpec>) -> Self {
        TraceRecorder {
            records: Vec::new(),
            by_addr: HashMap::new(),
            by_node: HashMap::new(),
            prev_scopes: Vec::new(),
            dump,
            dumped: Vec::new(),
            link: Link::None,
            error: None,
        }
    }

    /// Ends the still-open module scopes and returns the records and the
    /// dumped files, or the first error.
    pub fn finish(mut self) -> Result<(Vec<Record>, Vec<PathBuf>)> {
        self.end_scopes(&[]);
        match self.error {
            Some(e) => Err(e),
            None => Ok((self.records, self.dumped)),
        }
    }

    /// Marks the last forward record as the output of every module scope
    /// of the previous event that is not open any more.
    fn end_scopes(&mut self, now: &[Scope]) {
        let ended: Vec<String> = self
            .prev_scopes
            .iter()
            .rev()
            .filter(|s| s.module && !now.iter().any(|n| n.serial == s.serial))
            .map(|s| s.label.clone())
            .collect();
        if let Some(last) = self.records.iter_mut().rev().find(|r| r.pass == "forward") {
            last.module_outputs.extend(ended);
        }
        self.prev_scopes = now.to_vec();
    }

    fn fail(&mut self, e: MvsError) {
        if self.error.is_none() {
            self.error = Some(e);
        }
    }

    fn dump_value(&mut self, id: usize, name: &str, values: Values<'_>) {
        let Some(spec) = &self.dump else { return };
        if !glob_match(&spec.pattern, name) {
            return;
        }
        let safe: String = name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '.' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let path = spec.dir.join(format!("{id:05}_{safe}.npy"));
        let written = match values {
            Values::F32(t) => layers::npy::write_tensor(&path, t),
            Values::F64(t) => layers::npy::write_tensor(&path, t),
            Values::Other(_) => return,
        };
        match written {
            Ok(()) => self.dumped.push(path),
            Err(e) => self.fail(e.into()),
        }
    }

    /// Sends (float64 twin) or receives and compares (float32) this value.
    fn link_value(&mut self, op: &str, values: Values<'_>) -> (Option<f64>, Option<f64>) {
        let widened = |v: Values<'_>| -> Vec<f64> {
            match v {
                Values::F32(t) => t.data().iter().map(|x| *x as f64).collect(),
                Values::F64(t) => t.data().to_vec(),
                Values::Other(_) => Vec::new(),
            }
        };
        let shape = |v: Values<'_>| -> Vec<usize> {
            match v {
                Values::F32(t) => t.shape().to_vec(),
                Values::F64(t) => t.shape().to_vec(),
                Values::Other(s) => s.to_vec(),
            }
        };
        match &self.link {
            Link::None => (None, None),
            Link::Send(tx) => {
                // A float32 side that stopped early drops its receiver: then
                // the twin just runs to its end unobserved.
                let _ = tx.send((op.to_string(), shape(values), widened(values)));
                (None, None)
            }
            Link::Receive(rx) => {
                let Ok((twin_op, twin_shape, twin)) = rx.recv() else {
                    self.fail(MvsError::invalid(
                        "f64",
                        format!("the float64 run ended before op {op}"),
                    ));
                    return (None, None);
                };
                if twin_op != op || twin_shape != shape(values) {
                    self.fail(MvsError::invalid(
                        "f64",
                        format!(
                            "the float64 run took another path: {twin_op} {twin_shape:?} vs {op} {:?}",
                            shape(values)
                        ),
                    ));
                    return (None, None);
                }
                let mine = widened(values);
                let (mut diff, mut norm, mut max_abs) = (0.0f64, 0.0f64, 0.0f64);
                for (a, b) in mine.iter().zip(&twin) {
                    let d = a - b;
                    diff += d * d;
                    norm += b * b;
                    max_abs = max_abs.max(d.abs());
                }
                let rel = if norm > 0.0 {
                    (diff / norm).sqrt()
                } else if diff == 0.0 {
                    0.0
                } else {
                    f64::INFINITY
                };
                (Some(rel), Some(max_abs))
            }
        }
    }
}

fn shape_of(values: Values<'_>) -> Vec<usize> {
    match values {
        Values::F32(t) => t.shape().to_vec(),
        Values::F64(t) => t.shape().to_vec(),
        Values::Other(s) => s.to_vec(),
    }
}

impl Recorder for TraceRecorder {
    fn record(&mut self, event: &OpEvent<'_>) {
        let id = self.records.len();
        let forward = event.phase == Phase::Forward;
        let (step, inputs) = if forward {
            self.end_scopes(event.scopes);
            let step: Vec<&str> = event.scopes.iter().map(|s| s.label.as_str()).collect();
            let inputs = event
                .input_addrs
                .iter()
                .map(|a| self.by_addr.get(a).copied())
                .collect();
            (step.join(" / "), inputs)
        } else {
            // Backward: the step of the forward op whose output gradient this is.
            let fwd = event.node.and_then(|n| self.by_node.get(&n.0).copied());
            let step = fwd.map_or_else(
                || "(leaf: a parameter's gradient)".to_string(),
                |f| self.records[f].step.clone(),
            );
            (step, vec![fwd])
        };
        let (stats, hash, dtype) = tensor_stats(event.value);
        let (f64_rel, f64_max_abs) = self.link_value(event.op, event.value);
        let name = format!(
            "{}/{step}/{}",
            if forward { "fwd" } else { "bwd" },
            event.op
        );
        self.dump_value(id, &name, event.value);
        if forward {
            if event.addr != 0 {
                self.by_addr.insert(event.addr, id);
            }
            if let Some(n) = event.node {
                self.by_node.insert(n.0, id);
            }
        }
        self.records.push(Record {
            id,
            pass: if forward { "forward" } else { "backward" }.to_string(),
            op: event.op.to_string(),
            step,
            module_outputs: Vec::new(),
            inputs,
            input_shapes: event.input_shapes.to_vec(),
            shape: shape_of(event.value),
            dtype: dtype.to_string(),
            stats,
            hash: format!("{hash:016x}"),
            f64_rel,
            f64_max_abs,
        });
    }
}

impl Trace {
    /// The JSONL text: the header line, then one record per line.
    pub fn to_jsonl(&self) -> Result<String> {
        let mut out = serde_json::to_string(&self.header)
            .map_err(|e| MvsError::invalid("trace", e.to_string()))?;
        out.push('\n');
        for r in &self.records {
            out.push_str(
                &serde_json::to_string(r).map_err(|e| MvsError::invalid("trace", e.to_string()))?,
            );
            out.push('\n');
        }
        Ok(out)
    }

    /// Writes the JSONL file atomically.
    pub fn write_jsonl(&self, path: &Path) -> Result<()> {
        crate::io::write_atomic(path, self.to_jsonl()?.as_bytes())
    }

    /// Reads a trace; errors name the file and line.
    pub fn read_jsonl(path: &Path) -> Result<Trace> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MvsError::io(path, "reading the trace", e))?;
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let Some((_, first)) = lines.next() else {
            return Err(MvsError::parse(
                path,
                "line 1",
                "an empty file; expected a trace",
            ));
        };
        let header: Header = serde_json::from_str(first).map_err(|e| {
            MvsError::parse(path, "line 1", format!("expected the trace header: {e}"))
        })?;
        if header.format != TRACE_FORMAT {
            return Err(MvsError::parse(
                path,
                "line 1",
                format!("format {:?}, expected {TRACE_FORMAT:?}", header.format),
            ));
        }
        let mut records = Vec::new();
        for (i, line) in lines {
            let r: Record = serde_json::from_str(line)
                .map_err(|e| MvsError::parse(path, format!("line {}", i + 1), e.to_string()))?;
            records.push(r);
        }
        Ok(Trace { header, records })
    }

    /// The aligned text table: one line per record.
    pub fn to_table(&self) -> String {
        let with_f64 = self.records.iter().any(|r| r.f64_rel.is_some());
        let num = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4e}"));
        let mut rows: Vec<Vec<String>> = vec![{
            let mut h: Vec<String> = [
                "id", "pass", "step", "op", "shape", "min", "max", "mean", "std", "l2", "nan",
                "inf", "hash",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            if with_f64 {
                h.push("f32 vs f64 rel".into());
            }
            h
        }];
        for r in &self.records {
            let s = &r.stats;
            let mut row = vec![
                r.id.to_string(),
                r.pass.clone(),
                r.step.clone(),
                r.op.clone(),
                format!("{:?}", r.shape).replace(' ', ""),
                num(s.min),
                num(s.max),
                num(s.mean),
                num(s.std),
                num(s.l2),
                s.nan.to_string(),
                s.inf.to_string(),
                r.hash.clone(),
            ];
            if with_f64 {
                row.push(num(r.f64_rel));
            }
            rows.push(row);
        }
        let widths: Vec<usize> = (0..rows[0].len())
            .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
            .collect();
        let mut out = format!(
            "# {} trace ({}), {}\n",
            self.header.source, self.header.granularity, self.header.what
        );
        for row in rows {
            let cells: Vec<String> = row
                .iter()
                .zip(&widths)
                .enumerate()
                .map(|(c, (cell, w))| {
                    // Text columns left-aligned, numbers right-aligned.
                    if matches!(c, 1..=4 | 12) {
                        format!("{cell:<w$}")
                    } else {
                        format!("{cell:>w$}")
                    }
                })
                .collect();
            out.push_str(cells.join("  ").trim_end());
            out.push('\n');
        }
        out
    }
}

/// Statistics of a plain tensor (pictures, tests).
pub fn stats_of<T: Element>(t: &Tensor<T>) -> Stats {
    tensor_stats(Values::of(t)).0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glob_matches_stars_and_literals() {
        assert!(glob_match("*stage 2*softmax*", "fwd/stage 2 / softmax/exp"));
        assert!(!glob_match("*stage 3*", "fwd/stage 2 / softmax/exp"));
        assert!(glob_match("fwd/*", "fwd/x"));
        assert!(glob_match("exact", "exact"));
        assert!(!glob_match("a*b*c", "acb"));
    }

    #[test]
    fn incremental_fnv_is_the_infer_fingerprint() {
        let bytes: Vec<u8> = (0..=255u8).collect();
        let mut h = Fnv1a::default();
        h.bytes(&bytes[..100]);
        h.bytes(&bytes[100..]);
        assert_eq!(h.finish(), crate::infer::plan::fnv1a64(&bytes));
    }

    #[test]
    fn stats_count_non_finite_and_skip_them() {
        let t =
            Tensor::<f32>::from_vec(&[5], vec![1.0, 3.0, f32::NAN, f32::INFINITY, -1.0]).unwrap();
        let s = stats_of(&t);
        assert_eq!((s.numel, s.nan, s.inf), (5, 1, 1));
        assert_eq!((s.min, s.max, s.mean), (Some(-1.0), Some(3.0), Some(1.0)));
        assert!((s.std.unwrap() - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((s.l2.unwrap() - 11f64.sqrt()).abs() < 1e-12);
    }
}
