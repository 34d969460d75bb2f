//! The whole LAMVSNet network against the PyTorch reference on every
//! committed golden case (`tests/fixtures/golden/`, generator command lines
//! in its README.md: `reference/export_case.py`, torch 2.15.0, seeds
//! 0–5, 64×96 … 128×160, N' = 3, 5, 7 with N_t = 5).
//!
//! Each case runs in eval mode and, where the reference has a train pass, in
//! train mode with loss, backward and BN running statistics, through
//! `mvs::golden` — the comparison `lamvs forward CASE --train` prints — with
//! the acceptance tolerances ([`Tolerances::default`]): depth the same
//! hypothesis except at reference near-ties (top-2 gap < 1e-5), probability
//! volumes and confidences within 1e-4, loss within 1e-5 relative, BN
//! running statistics within 1e-5, parameter gradients by relative norm
//! (see [`check_case`] for why the gradients are checked against the
//! reference's float64 gradients, `grads_f64.safetensors`). The full tables
//! are printed (`--nocapture`).

use std::path::{Path, PathBuf};

use mvs::golden::{
    compare_case, reference_f32_error, run_case, run_case_in, CaseRun, Criterion, GoldenCase,
    Precision, Report, Row, Tolerances,
};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden")
}

/// Every committed case, each with its own test below.
const CASES: [&str; 6] = [
    "s0_64x96_v5",
    "s1_64x96_v3",
    "s2_96x128_v5",
    "s3_128x160_v5",
    "s4_64x96_v7",
    "s5_64x96_v3",
];

/// Gradient groups of the report (see `mvs::golden::compare_case`).
const VS_F32: &str = "train grads vs torch f32";
const VS_F64: &str = "train grads vs torch f64";

fn describe_failures<'a>(rows: impl Iterator<Item = &'a Row>) -> Vec<String> {
    rows.map(|r| {
        format!(
            "{} ({}: max|diff| {:.3e}, rel {:.3e}) {}",
            r.name, r.criterion, r.max_abs, r.rel, r.note
        )
    })
    .collect()
}

fn timing(run: &CaseRun) -> String {
    let mut text = format!("eval {:.2} s", run.eval.seconds);
    if let Some(t) = &run.train {
        text.push_str(&format!(
            ", train forward {:.2} s + backward {:.2} s",
            t.pass.seconds, t.backward_seconds
        ));
    }
    text
}

/// Runs `name` in float32 (and, with a train pass, again in float64) and
/// checks coverage and tolerances:
/// * float32: every output, the loss and the BN statistics within the
///   acceptance tolerances; the gradients within 1e-3 of the float64
///   reference or, where float32 rounding alone is larger, within the
///   reference's own float32 error (its `grads.safetensors` against
///   `grads_f64.safetensors`, 0.9–3.5 % on these cases). The strict
///   float32-vs-float32 gradient rows are printed, not asserted: PyTorch's
///   float32 gradients are not accurate to 1e-3.
/// * float64: every gradient within 1e-5 of the float64 reference (stored
///   rounded to float32, 6e-8), which checks the backward pass exactly.
fn check_case(name: &str) {
    let case = GoldenCase::open(fixtures().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let train = case.has("train_loss.npy");
    let tol = Tolerances::default();
    let run = run_case(&case, train).unwrap_or_else(|e| panic!("{name}: {e}"));
    let report = compare_case(&case, &run, &tol).unwrap();
    eprintln!(
        "{name} float32 ({}):\n{}",
        timing(&run),
        report.table(false)
    );
    assert_covered(name, &case, &report, train);
    // compare_case judges float32 gradients against the float64 reference
    // (within 1e-3, or the reference's own float32 error where that is
    // larger) and prints the float32-vs-float32 rows for information.
    let mut failures = describe_failures(report.failures());
    if train {
        let g32 = case.reference_grads().unwrap().expect("grads.safetensors");
        let g64 = case
            .reference_grads_f64()
            .unwrap()
            .expect("grads_f64.safetensors");
        let floor = reference_f32_error(&g32, &g64).unwrap();
        eprintln!("{name}: PyTorch's own float32 gradient error {floor:.3e}");
        assert!(
            report
                .rows
                .iter()
                .any(|r| r.group == Some(VS_F32) && r.criterion == Criterion::Info),
            "{name}: the float32-vs-float32 rows are informational"
        );
        let run64 = run_case_in(&case, true, Precision::F64).unwrap();
        let exact = Tolerances {
            grad_rel: 1e-5,
            ..Tolerances::default()
        };
        let report64 = compare_case(&case, &run64, &exact).unwrap();
        eprintln!(
            "{name} float64 ({}):\n{}",
            timing(&run64),
            report64.table(false)
        );
        let f64_rows: Vec<&Row> = report64
            .rows
            .iter()
            .filter(|r| r.group == Some(VS_F64))
            .collect();
        assert_eq!(
            f64_rows.len(),
            127,
            "{name}: one float64 gradient row per parameter"
        );
        failures.extend(describe_failures(f64_rows.into_iter().filter(|r| !r.ok)));
    }
    if !failures.is_empty() {
        panic!(
            "{name}: {} comparisons exceed their tolerance:\n{}",
            failures.len(),
            failures.join("\n")
        );
    }
}

/// The report must hold a row for every reference output of the case.
fn assert_covered(name: &str, case: &GoldenCase, report: &Report, train: bool) {
    let mut passes = vec!["eval"];
    if train {
        passes.push("train");
    }
    for tag in passes {
        for stage in ["stage1", "stage2", "stage3"] {
            for what in ["depth", "confidence", "prob_volume", "hypotheses"] {
                let file = format!("{tag}_{stage}_{what}");
                if case.has(&format!("{file}.npy")) {
                    assert!(
                        report.row(&file).is_some(),
                        "{name}: {file} was not compared"
                    );
                }
            }
        }
        if case.has(&format!("{tag}_loss.npy")) {
            assert!(
                report.row(&format!("{tag}_loss")).is_some(),
                "{name}: {tag} loss not compared"
            );
        }
    }
    if train {
        let grads = report
            .rows
            .iter()
            .filter(|r| r.name.starts_with("grad "))
            .count();
        let bn = report
            .rows
            .iter()
            .filter(|r| r.name.starts_with("bn "))
            .count();
        assert_eq!(grads, 127, "{name}: one gradient row per parameter");
        assert_eq!(bn, 114, "{name}: one row per BN buffer");
    }
}

#[test]
fn every_committed_case_has_a_test() {
    let mut found: Vec<String> = std::fs::read_dir(fixtures())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("manifest.json").is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    found.sort();
    assert_eq!(found, CASES.to_vec());
}

#[test]
fn golden_s0_64x96_five_views() {
    check_case("s0_64x96_v5");
}

#[test]
fn golden_s1_64x96_three_views() {
    check_case("s1_64x96_v3");
}

#[test]
fn golden_s2_96x128_five_views() {
    check_case("s2_96x128_v5");
}

#[test]
fn golden_s3_128x160_five_views() {
    check_case("s3_128x160_v5");
}

#[test]
fn golden_s4_64x96_seven_views_more_than_trained() {
    check_case("s4_64x96_v7");
}

#[test]
fn golden_s5_64x96_three_views() {
    check_case("s5_64x96_v3");
}
