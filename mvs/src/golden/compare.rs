//! Comparing a run of the Rust network with a case's reference outputs:
//! one [`Row`] per compared tensor, collected in a [`Report`] that prints as
//! a table.
//!
//! Winner-take-all depth must pick the reference's hypothesis: equal up to
//! the rounding of the hypotheses themselves (|Δ| ≤
//! [`Tolerances::hypotheses_abs`], 1e-3 by default, far below the ≥ 1.5 mm
//! hypothesis spacing; the cascade formulas evaluated in another order move
//! a hypothesis by an ulp, 6e-5 near 1000), except at pixels where the
//! reference's two largest probabilities differ by less than
//! [`Tolerances::tie_gap`]: there float32 rounding may legitimately pick the
//! other hypothesis. A depth that differs at such a near-tie moves the next
//! stage's hypotheses around that pixel (bilinear ×2 upsampling: outputs
//! `2i − 1 … 2i + 2` read input `i`), and the regulariser spreads that change
//! over its receptive field ([`COST_RECEPTIVE_RADIUS`] pixels), so those
//! downstream pixels are excluded from every later stage's comparison and
//! counted in the row's note. Train-mode BN couples all pixels through the
//! batch statistics; that effect of a few moved hypotheses is far below the
//! tolerances and is not excluded.

use std::fmt;

use layers::{Array, ArrayData};
use tensor::Tensor;

use super::case::{f32_values, Pass, Reference, ReferenceStage, STAGES};
use super::stats::{mismatch_note, rel_of, stats};
use super::ties::{downstream, near_ties, COST_RECEPTIVE_RADIUS};
use super::{PassOutputs, StageTensors, TrainOutputs};
use crate::error::{MvsError, Result};
use layers::safetensors::SafeTensors;

/// Comparison limits. Defaults are the project's acceptance criteria.
#[derive(Debug, Clone, PartialEq)]
pub struct Tolerances {
    /// Near-tie threshold: depth may differ where the reference's two largest
    /// probabilities (of the winning pass) differ by less than this, or where
    /// the two most confident passes (`N' > N_t`) do. Default 1e-5.
    pub tie_gap: f32,
    /// Max |Δ| of probability volumes. Default 1e-4.
    pub prob_abs: f32,
    /// Max |Δ| of confidences. Default 1e-4.
    pub confidence_abs: f32,
    /// Max |Δ| of hypotheses, in depth units (f32 spacing near 1000 mm is
    /// 6e-5, so 1e-3 means "the same up to rounding"). Default 1e-3.
    pub hypotheses_abs: f32,
    /// Max relative |Δ| of the per-stage loss bin widths. Default 1e-5.
    pub interval_rel: f32,
    /// Max |Δ| / |loss| of the total loss. Default 1e-5.
    pub loss_rel: f32,
    /// Max ‖g − g_ref‖ / ‖g_ref‖ of every parameter gradient. Default 1e-3.
    pub grad_rel: f32,
    /// Max |Δ| of BN running means and variances after the train pass
    /// (`num_batches_tracked` must be equal). Default 1e-5.
    pub bn_abs: f32,
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            tie_gap: 1e-5,
            prob_abs: 1e-4,
            confidence_abs: 1e-4,
            hypotheses_abs: 1e-3,
            interval_rel: 1e-5,
            loss_rel: 1e-5,
            grad_rel: 1e-3,
            bn_abs: 1e-5,
        }
    }
}

/// What a row's numbers must satisfy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Criterion {
    /// max |a − b| ≤ limit.
    Abs(f64),
    /// ‖a − b‖ / ‖b‖ ≤ limit.
    RelNorm(f64),
    /// max |a − b| / |b| ≤ limit (scalars and short vectors).
    Rel(f64),
    /// The same hypothesis: |a − b| ≤ `abs` (hypothesis rounding), except
    /// at reference near-ties (top-2 probability gap below `tie_gap`).
    SameHypothesis { abs: f64, tie_gap: f64 },
    /// Bit-for-bit equal.
    Equal,
    /// Printed for information, not judged.
    Info,
}

impl fmt::Display for Criterion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Criterion::Abs(l) => write!(f, "abs <= {l:.0e}"),
            Criterion::RelNorm(l) => write!(f, "rel(norm) <= {l:.0e}"),
            Criterion::Rel(l) => write!(f, "rel <= {l:.0e}"),
            Criterion::SameHypothesis { abs, tie_gap } => {
                write!(f, "abs <= {abs:.0e} ex.ties<{tie_gap:.0e}")
            }
            Criterion::Equal => write!(f, "="),
            Criterion::Info => write!(f, "(info)"),
        }
    }
}

/// One compared tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The golden file name without extension, or `grad <param>` / `bn <buffer>`.
    pub name: String,
    /// Rows of one group (all gradients, all BN buffers) print as one summary line.
    pub group: Option<&'static str>,
    /// max |rust − reference| over the compared elements (∞ if a NaN differs).
    pub max_abs: f64,
    /// ‖rust − reference‖ / ‖reference‖ over the compared elements
    /// (for scalars |Δ| / |reference|).
    pub rel: f64,
    pub criterion: Criterion,
    pub ok: bool,
    /// Differing-pixel counts, exclusions, first mismatches, shape problems.
    pub note: String,
}

impl Row {
    /// A comparison that could not run (missing or mis-shaped tensor): fails,
    /// with infinite differences.
    fn failed(
        name: String,
        group: Option<&'static str>,
        criterion: Criterion,
        note: String,
    ) -> Self {
        Row {
            name,
            group,
            max_abs: f64::INFINITY,
            rel: f64::INFINITY,
            criterion,
            ok: false,
            note,
        }
    }
}

/// All comparisons of one case.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub rows: Vec<Row>,
}

impl Report {
    /// `true` if every row is within its tolerance.
    pub fn passed(&self) -> bool {
        self.rows.iter().all(|r| r.ok)
    }

    /// The rows that exceed their tolerance.
    pub fn failures(&self) -> impl Iterator<Item = &Row> {
        self.rows.iter().filter(|r| !r.ok)
    }

    /// The row called `name`.
    pub fn row(&self, name: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.name == name)
    }

    /// The table; with `detail` every gradient and BN buffer gets its own
    /// line, otherwise each group is one summary line (failing members are
    /// always listed).
    pub fn table(&self, detail: bool) -> String {
        let mut out = format!(
            "{:<48} {:>10} {:>10}  {:<24} {:<4}  note\n",
            "tensor", "max|diff|", "rel", "tolerance", "ok"
        );
        let line = |out: &mut String,
                    name: &str,
                    abs: f64,
                    rel: f64,
                    crit: String,
                    ok: bool,
                    note: &str| {
            out.push_str(&format!(
                "{name:<48} {abs:>10.3e} {rel:>10.3e}  {crit:<24} {:<4}  {note}\n",
                if ok { "ok" } else { "FAIL" }
            ));
        };
        let mut done_groups: Vec<&'static str> = Vec::new();
        for row in &self.rows {
            match row.group {
                Some(group) if !detail => {
                    if !done_groups.contains(&group) {
                        done_groups.push(group);
                        let members: Vec<&Row> = self
                            .rows
                            .iter()
                            .filter(|r| r.group == Some(group))
                            .collect();
                        let worst = members
                            .iter()
                            .max_by(|a, b| a.rel.total_cmp(&b.rel))
                            .expect("a group has a member");
                        let max_abs = members.iter().map(|r| r.max_abs).fold(0.0, f64::max);
                        let ok = members.iter().all(|r| r.ok);
                        let note = format!("{} tensors; worst rel: {}", members.len(), worst.name);
                        line(
                            &mut out,
                            group,
                            max_abs,
                            worst.rel,
                            worst.criterion.to_string(),
                            ok,
                            &note,
                        );
                    }
                    if !row.ok {
                        line(
                            &mut out,
                            &format!("  {}", row.name),
                            row.max_abs,
                            row.rel,
                            row.criterion.to_string(),
                            false,
                            &row.note,
                        );
                    }
                }
                _ => line(
                    &mut out,
                    &row.name,
                    row.max_abs,
                    row.rel,
                    row.criterion.to_string(),
                    row.ok,
                    &row.note,
                ),
            }
        }
        let failed = self.failures().count();
        if failed == 0 {
            out.push_str(&format!(
                "PASS: all {} comparisons within tolerance\n",
                self.rows.len()
            ));
        } else {
            out.push_str(&format!(
                "FAIL: {failed} of {} comparisons exceed their tolerance\n",
                self.rows.len()
            ));
        }
        out
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.table(false))
    }
}

fn shape_row(name: String, got: &[usize], want: &[usize], criterion: Criterion) -> Row {
    Row::failed(
        name,
        None,
        criterion,
        format!("shape {got:?}, reference {want:?}"),
    )
}

/// A tensor within `tol` abs, skipping elements `skip(i)`.
fn abs_row(
    name: String,
    got: &Tensor,
    want: &Tensor,
    tol: f32,
    skip: impl Fn(usize) -> bool,
    skipped_note: &str,
) -> Row {
    let criterion = Criterion::Abs(tol as f64);
    if got.shape() != want.shape() {
        return shape_row(name, got.shape(), want.shape(), criterion);
    }
    let s = stats(got.data(), want.data(), tol as f64, skip);
    let mut note = mismatch_note(&s.first_bad, s.bad, want.shape());
    if !skipped_note.is_empty() {
        note = if note.is_empty() {
            skipped_note.to_string()
        } else {
            format!("{skipped_note}; {note}")
        };
    }
    Row {
        name,
        group: None,
        max_abs: s.max_abs,
        rel: rel_of(s.diff_sq, s.ref_sq),
        criterion,
        ok: s.max_abs <= tol as f64,
        note,
    }
}

/// Compares one pass's outputs with the reference; returns the number of
/// depth pixels (over all stages) that differ at near-ties.
///
/// Per stage, coarse → fine: the depth row ([`depth_row`]), the value rows
/// ([`value_rows`]), then the pixels the next stage must skip
/// ([`next_excluded`]); after the stages the intervals and the loss.
pub(crate) fn compare_pass(
    rows: &mut Vec<Row>,
    pass: Pass,
    got: &PassOutputs,
    want: &Reference,
    tol: &Tolerances,
) -> usize {
    let tag = pass.tag();
    let mut tie_flips = 0;
    // Pixels of the current stage excluded because an earlier stage's depth
    // differed at a near-tie (batch 1: one flag per pixel).
    let mut excluded: Option<Vec<bool>> = None;
    for (s, key) in STAGES.iter().enumerate() {
        let (o, r) = (&got.stages[s], &want.stages[s]);
        let name = |what: &str| format!("{tag}_{key}_{what}");
        let skip = Skipped::new(excluded.as_deref(), o.depth.numel());
        let mut flipped = vec![false; skip.plane];
        if let Some(ref_depth) = &r.depth {
            let (row, at_ties) =
                depth_row(name("depth"), o, r, ref_depth, tol, &skip, &mut flipped);
            rows.push(row);
            tie_flips += at_ties;
        }
        value_rows(rows, &name, o, r, tol, &skip);
        if s + 1 < STAGES.len() {
            if let Some(next) = next_excluded(o, &flipped, &skip) {
                excluded = next;
            }
        }
    }
    if let Some(ref_iv) = &want.intervals {
        rows.push(interval_row(tag, got, ref_iv, tol));
    }
    if let Some(ref_loss) = want.loss {
        rows.push(loss_row(tag, got.loss, ref_loss, tie_flips, tol));
    }
    tie_flips
}

/// The pixels of one stage skipped because they lie downstream of an earlier
/// stage's near-tie, and the note that says how many.
struct Skipped<'a> {
    excluded: Option<&'a [bool]>,
    plane: usize,
    note: String,
}

impl<'a> Skipped<'a> {
    fn new(excluded: Option<&'a [bool]>, plane: usize) -> Self {
        let mut skip = Skipped {
            excluded,
            plane,
            note: String::new(),
        };
        let n = (0..plane).filter(|&px| skip.pixel(px)).count();
        if n > 0 {
            skip.note = format!("{n} px skipped (downstream of a near-tie)");
        }
        skip
    }

    fn pixel(&self, px: usize) -> bool {
        self.excluded
            .is_some_and(|e| e.get(px).copied().unwrap_or(false))
    }
}

/// The depth row of one stage: exact (up to the hypotheses' rounding) except
/// at the reference's near-ties. Marks the differing pixels in `flipped` and
/// returns the row with the number that differ at near-ties.
fn depth_row(
    name: String,
    o: &StageTensors,
    r: &ReferenceStage,
    ref_depth: &Tensor,
    tol: &Tolerances,
    skip: &Skipped,
    flipped: &mut [bool],
) -> (Row, usize) {
    let criterion = Criterion::SameHypothesis {
        abs: tol.hypotheses_abs as f64,
        tie_gap: tol.tie_gap as f64,
    };
    if o.depth.shape() != ref_depth.shape() {
        return (
            shape_row(name, o.depth.shape(), ref_depth.shape(), criterion),
            0,
        );
    }
    let ties = r.prob_volume.as_ref().map(|p| near_ties(p, tol.tie_gap));
    let is_excluded = |px: usize| skip.pixel(px);
    let st = stats(
        o.depth.data(),
        ref_depth.data(),
        tol.hypotheses_abs as f64,
        is_excluded,
    );
    let (mut at_ties, mut not_ties) = (Vec::new(), Vec::new());
    for (px, (&a, &b)) in o.depth.data().iter().zip(ref_depth.data()).enumerate() {
        let same = (a as f64 - b as f64).abs() <= tol.hypotheses_abs as f64;
        if is_excluded(px) || same || (a.is_nan() && b.is_nan()) {
            continue;
        }
        flipped[px] = true;
        if ties.as_ref().is_some_and(|t| t[px]) {
            at_ties.push(px);
        } else {
            not_ties.push((px, a, b));
        }
    }
    let n_ties = ties
        .as_ref()
        .map_or(0, |t| t.iter().filter(|&&t| t).count());
    let (h, w) = (ref_depth.shape()[1], ref_depth.shape()[2]);
    let tie_places: Vec<String> = at_ties
        .iter()
        .take(3)
        .map(|&px| format!("(y {}, x {})", (px / w) % h, px % w))
        .collect();
    let mut note = format!(
        "{} of {} px pick another hypothesis ({} at near-ties{}; {n_ties} near-ties)",
        at_ties.len() + not_ties.len(),
        st.compared,
        at_ties.len(),
        if tie_places.is_empty() {
            String::new()
        } else {
            format!(": {}", tie_places.join(", "))
        }
    );
    if !not_ties.is_empty() {
        let bad = not_ties.len();
        not_ties.truncate(3);
        note = format!(
            "{note}; not at a tie: {}",
            mismatch_note(&not_ties, bad, ref_depth.shape())
        );
    }
    if !skip.note.is_empty() {
        note = format!("{}; {note}", skip.note);
    }
    let row = Row {
        name,
        group: None,
        max_abs: st.max_abs,
        rel: rel_of(st.diff_sq, st.ref_sq),
        criterion,
        ok: not_ties.is_empty(),
        note,
    };
    (row, at_ties.len())
}

/// Confidence, probability volume and hypotheses of one stage, each within
/// its absolute tolerance, skipping the excluded pixels.
fn value_rows(
    rows: &mut Vec<Row>,
    name: &dyn Fn(&str) -> String,
    o: &StageTensors,
    r: &ReferenceStage,
    tol: &Tolerances,
    skip: &Skipped,
) {
    let plane = skip.plane;
    if let Some(ref_conf) = &r.confidence {
        rows.push(abs_row(
            name("confidence"),
            &o.confidence,
            ref_conf,
            tol.confidence_abs,
            |px| skip.pixel(px),
            &skip.note,
        ));
    }
    if let Some(ref_prob) = &r.prob_volume {
        rows.push(abs_row(
            name("prob_volume"),
            &o.prob_volume,
            ref_prob,
            tol.prob_abs,
            |i| skip.pixel(i % plane),
            &skip.note,
        ));
    }
    if let Some(ref_hyp) = &r.hypotheses {
        rows.push(abs_row(
            name("hypotheses"),
            &o.hypotheses,
            ref_hyp,
            tol.hypotheses_abs,
            |i| skip.pixel(i % plane),
            &skip.note,
        ));
    }
}

/// What the next stage skips: the pixels this stage's differing or skipped
/// pixels feed (`Some(None)`: nothing), or `None` if this stage's depth is
/// not `[1, h, w]` (the exclusion is then left as it was).
fn next_excluded(o: &StageTensors, flipped: &[bool], skip: &Skipped) -> Option<Option<Vec<bool>>> {
    let &[_, h, w] = o.depth.shape() else {
        return None;
    };
    let marked: Vec<bool> = (0..skip.plane)
        .map(|px| flipped[px] || skip.pixel(px))
        .collect();
    Some(
        marked
            .iter()
            .any(|&m| m)
            .then(|| downstream(&marked, h, w, COST_RECEPTIVE_RADIUS)),
    )
}

/// The three stages' hypothesis intervals, within a relative tolerance.
fn interval_row(tag: &str, got: &PassOutputs, ref_iv: &Tensor, tol: &Tolerances) -> Row {
    let got_iv = Tensor::from_fn(&[3], |s| got.stages.get(s).map_or(f32::NAN, |o| o.interval));
    let worst = got_iv
        .data()
        .iter()
        .zip(ref_iv.data())
        .map(|(&a, &b)| {
            (
                (a as f64 - b as f64).abs(),
                (a as f64 - b as f64).abs() / (b as f64).abs(),
            )
        })
        .fold((0.0f64, 0.0f64), |acc, (d, r)| {
            (
                acc.0.max(d),
                acc.1.max(if r.is_nan() { f64::INFINITY } else { r }),
            )
        });
    Row {
        name: format!("{tag}_intervals"),
        group: None,
        max_abs: worst.0,
        rel: worst.1,
        criterion: Criterion::Rel(tol.interval_rel as f64),
        ok: worst.1 <= tol.interval_rel as f64,
        note: format!("rust {:?}, ref {:?}", got_iv.data(), ref_iv.data()),
    }
}

/// The total loss, within a relative tolerance (a missing loss fails).
fn loss_row(tag: &str, got: Option<f32>, ref_loss: f32, tie_flips: usize, tol: &Tolerances) -> Row {
    let criterion = Criterion::Rel(tol.loss_rel as f64);
    let Some(l) = got else {
        let note = "no loss computed (the case lacks ground truth?)".into();
        return Row::failed(format!("{tag}_loss"), None, criterion, note);
    };
    let d = (l as f64 - ref_loss as f64).abs();
    let rel = if d == 0.0 {
        0.0
    } else {
        d / (ref_loss as f64).abs()
    };
    let mut note = format!("rust {l:.8}, ref {ref_loss:.8}");
    if tie_flips > 0 {
        note.push_str(&format!("; {tie_flips} near-tie depth px differ upstream"));
    }
    Row {
        name: format!("{tag}_loss"),
        group: None,
        max_abs: d,
        rel,
        criterion,
        ok: rel <= tol.loss_rel as f64,
        note,
    }
}

/// Every parameter gradient against a reference gradient file; rows are
/// named `{prefix} <param>` and grouped under `group`.
pub(crate) fn compare_grads(
    rows: &mut Vec<Row>,
    got: &TrainOutputs,
    want: &SafeTensors,
    limit: Option<f64>,
    (prefix, group, file): (&str, &'static str, &str),
) {
    let criterion = limit.map_or(Criterion::Info, Criterion::RelNorm);
    let failed = |name: &str, note: String| {
        Row::failed(format!("{prefix} {name}"), Some(group), criterion, note)
    };
    for (key, array) in &want.tensors {
        let Some(g) = got.grads.get(key) else {
            rows.push(failed(key, "no gradient in the Rust run".into()));
            continue;
        };
        let Some(values) = f32_values(array) else {
            rows.push(failed(
                key,
                format!("reference dtype {}, expected float32", array.dtype()),
            ));
            continue;
        };
        if g.shape() != array.shape.as_slice() {
            rows.push(failed(
                key,
                format!("shape {:?}, reference {:?}", g.shape(), array.shape),
            ));
            continue;
        }
        let s = stats(g.data(), values, f64::INFINITY, |_| false);
        let rel = rel_of(s.diff_sq, s.ref_sq);
        rows.push(Row {
            name: format!("{prefix} {key}"),
            group: Some(group),
            max_abs: s.max_abs,
            rel,
            criterion,
            ok: limit.is_none_or(|l| rel <= l),
            note: String::new(),
        });
    }
    let mut extra: Vec<&str> = got
        .grads
        .keys()
        .map(|n| n.as_str())
        .filter(|n| want.get(n).is_none())
        .collect();
    extra.sort_unstable();
    for name in extra {
        rows.push(failed(name, format!("not in the reference's {file}")));
    }
}

/// Worst `‖g32 − g64‖ / ‖g64‖` over the parameters between a reference's
/// float32 and float64 gradients: the float32 noise floor of a case.
pub fn reference_f32_error(g32: &SafeTensors, g64: &SafeTensors) -> Result<f64> {
    let mut worst = 0.0f64;
    for (name, exact) in &g64.tensors {
        let rounded = g32.get(name).ok_or_else(|| {
            MvsError::invalid(
                "grads.safetensors",
                format!("no `{name}`, which grads_f64.safetensors has"),
            )
        })?;
        let (a, b) = (rounded.to_tensor::<f64>()?, exact.to_tensor::<f64>()?);
        if a.shape() != b.shape() {
            return Err(MvsError::invalid(
                "grads.safetensors",
                format!("`{name}` is {:?}, grads_f64 has {:?}", a.shape(), b.shape()),
            ));
        }
        let diff: f64 = a
            .data()
            .iter()
            .zip(b.data())
            .map(|(x, y)| (x - y) * (x - y))
            .sum();
        let norm: f64 = b.data().iter().map(|y| y * y).sum();
        worst = worst.max((diff / norm).sqrt());
    }
    Ok(worst)
}

/// Every BN buffer after the train pass against `bn_after_train.safetensors`.
pub(crate) fn compare_bn(
    rows: &mut Vec<Row>,
    got: &TrainOutputs,
    want: &SafeTensors,
    tol: &Tolerances,
) {
    let find = |name: &str| got.bn.iter().find(|(n, _)| n == name).map(|(_, a)| a);
    let failed = |name: &str, criterion: Criterion, note: String| {
        Row::failed(
            format!("bn {name}"),
            Some("train BN buffers"),
            criterion,
            note,
        )
    };
    for (key, array) in &want.tensors {
        let int = array.is_int();
        let criterion = if int {
            Criterion::Equal
        } else {
            Criterion::Abs(tol.bn_abs as f64)
        };
        let Some(mine) = find(key) else {
            rows.push(failed(
                key,
                criterion,
                "no such buffer in the Rust model".into(),
            ));
            continue;
        };
        if mine.shape != array.shape {
            rows.push(failed(
                key,
                criterion,
                format!("shape {:?}, reference {:?}", mine.shape, array.shape),
            ));
            continue;
        }
        let row = match (&mine.data, &array.data) {
            (ArrayData::F32(a), ArrayData::F32(b)) => {
                let s = stats(a, b, tol.bn_abs as f64, |_| false);
                Row {
                    name: format!("bn {key}"),
                    group: Some("train BN buffers"),
                    max_abs: s.max_abs,
                    rel: rel_of(s.diff_sq, s.ref_sq),
                    criterion,
                    ok: s.max_abs <= tol.bn_abs as f64,
                    note: mismatch_note(&s.first_bad, s.bad, &array.shape),
                }
            }
            _ if int && mine.is_int() => {
                let (a, b) = (int_values(mine), int_values(array));
                let max_abs = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).unsigned_abs() as f64)
                    .fold(0.0, f64::max);
                Row {
                    name: format!("bn {key}"),
                    group: Some("train BN buffers"),
                    max_abs,
                    rel: 0.0,
                    criterion,
                    ok: a == b,
                    note: if a == b {
                        String::new()
                    } else {
                        format!("rust {a:?}, ref {b:?}")
                    },
                }
            }
            _ => failed(
                key,
                criterion,
                format!("dtype {}, reference {}", mine.dtype(), array.dtype()),
            ),
        };
        rows.push(row);
    }
    for (name, _) in &got.bn {
        if want.get(name).is_none() {
            rows.push(failed(
                name,
                Criterion::Equal,
                "not in the reference's bn_after_train.safetensors".into(),
            ));
        }
    }
}

fn int_values(array: &Array) -> Vec<i64> {
    match &array.data {
        ArrayData::I64(v) => v.clone(),
        ArrayData::I32(v) => v.iter().map(|&x| x as i64).collect(),
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn abs_row_reports_the_first_mismatch_and_skips() {
        let a = Tensor::from_vec(&[2, 2], vec![1.0, 2.0, 3.0, 4.5]).unwrap();
        let b = Tensor::from_vec(&[2, 2], vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        let row = abs_row("x".into(), &a, &b, 1e-4, |_| false, "");
        assert!(!row.ok);
        assert_eq!(row.max_abs, 0.5);
        assert!(row.note.contains("[1, 1]"), "{}", row.note);
        let skipped = abs_row("x".into(), &a, &b, 1e-4, |i| i == 3, "1 px skipped");
        assert!(skipped.ok);
        let nan = Tensor::from_vec(&[2, 2], vec![1.0, f32::NAN, 3.0, 4.0]).unwrap();
        assert!(!abs_row("x".into(), &nan, &b, 1e-4, |_| false, "").ok);
    }
}
