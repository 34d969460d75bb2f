//! `lamvs audit`: the lamvs trace against the PyTorch hook script's trace of
//! a golden case, a perturbed weight located by the comparison, the float64
//! twin run, thread-count reproducibility, the pictures and the CLI.

use std::path::{Path, PathBuf};

use mvs::audit::{
    compare_traces, pictures::is_blank, record_run, record_with_f64, AuditSpec, DumpSpec,
    Granularity, Trace,
};
use mvs::golden::GoldenCase;
use mvs::model::LamvsNet;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn case_dir() -> PathBuf {
    root().join("tests/fixtures/golden/s0_64x96_v5")
}

fn torch_trace() -> Trace {
    Trace::read_jsonl(&root().join("tests/fixtures/audit/s0_64x96_v5_torch.jsonl")).unwrap()
}

fn case_net(case: &GoldenCase) -> LamvsNet {
    LamvsNet::from_safetensors(case.path("weights.safetensors"), case.manifest().config()).unwrap()
}

fn eval_trace(net: &mut LamvsNet, case: &GoldenCase) -> Trace {
    let inputs = case.inputs().unwrap();
    let spec = AuditSpec {
        what: "s0".into(),
        ..AuditSpec::default()
    };
    record_run(net, &inputs, None, &spec).unwrap().trace
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lamvs_audit_{name}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Acceptance: the lamvs trace and the PyTorch trace agree module output by
/// module output (the granularity both sides see) within the golden
/// tolerance, and a perturbed weight is found at the first module using it.
#[test]
fn lamvs_matches_pytorch_module_by_module_and_finds_a_perturbed_weight() {
    let case = GoldenCase::open(case_dir()).unwrap();
    let torch = torch_trace();
    let mut net = case_net(&case);
    let ours = eval_trace(&mut net, &case);
    let cmp = compare_traces(&ours, &torch, 1e-4);
    assert_eq!(cmp.granularity, Granularity::Module);
    assert!(cmp.agrees(), "{cmp}");
    // 5 views × 29 FeatureNet modules, 3 stages × (4 pairwise convs + 31 U-Net modules).
    assert_eq!((cmp.agreed, cmp.len_a, cmp.len_b), (250, 250, 250));
    // The same run is bit-identical op by op (tol 0 compares hashes).
    let again = eval_trace(&mut net, &case);
    let same = compare_traces(&ours, &again, 0.0);
    assert!(same.agrees(), "{same}");
    assert_eq!(same.granularity, Granularity::Op);

    // Scale one stage-2 U-Net weight by 1 %: every module before its first
    // use agrees, that module's output is the first difference.
    let name = "cost_regularization.1.conv3.conv.weight";
    let mut w = net.params().tensor(name).unwrap().clone();
    w.data_mut().iter_mut().for_each(|v| *v *= 1.01);
    net.params_mut().set_tensor(name, w).unwrap();
    let perturbed = eval_trace(&mut net, &case);
    let cmp = compare_traces(&perturbed, &torch, 1e-4);
    let first = cmp.first.as_ref().expect("the perturbation is seen");
    assert_eq!(first.name, "cost_regularization.1.conv3.conv#0", "{cmp}");
    assert_eq!((first.index, cmp.agreed), (193, 193)); // 145 + 35 + 4 + 9 before it
    let record = first.a.as_ref().unwrap();
    assert_eq!(record.op, "conv3d");
    assert!(
        record.step.starts_with("stage 2 / CostRegNet / "),
        "{}",
        record.step
    );
    // Op by op against the unperturbed lamvs run: the same first op.
    let cmp = compare_traces(&perturbed, &ours, 1e-4);
    let first = cmp.first.expect("differs");
    assert_eq!(first.a.unwrap().step, record.step);
}

/// The trace carries steps, links inputs to their producers, and round-trips
/// through JSONL; --dump writes the matching tensors.
#[test]
fn trace_records_steps_inputs_and_dumps() {
    let case = GoldenCase::open(case_dir()).unwrap();
    let mut net = case_net(&case);
    let dir = tmp("dump");
    let spec = AuditSpec {
        dump: Some(DumpSpec {
            pattern: "fwd/stage 3 / softmax/*".into(),
            dir: dir.join("dump"),
        }),
        what: "s0".into(),
        ..AuditSpec::default()
    };
    let run = record_run(&mut net, &case.inputs().unwrap(), None, &spec).unwrap();
    let t = &run.trace;
    for step in [
        "features view 4",
        "stage 1 / pairwise cost source 4 / cost_aggregation.prob.0",
        "stage 2 / view-preserved volume",
        "stage 3 / CostRegNet / cost_regularization.2.prob",
        "stage 3 / softmax",
        "stage 3 / regression",
    ] {
        assert!(t.records.iter().any(|r| r.step == step), "no step {step}");
    }
    let probes: Vec<&str> = t
        .records
        .iter()
        .filter(|r| r.step == "stage 3 / regression")
        .map(|r| r.op.as_str())
        .collect();
    assert_eq!(probes, ["wta_depth", "confidence"]);
    // The softmax's exp consumes the log_softmax record.
    let exp = t.records.iter().rev().find(|r| r.op == "exp").unwrap();
    let producer = exp.inputs[0].expect("linked");
    assert_eq!(t.records[producer].op, "log_softmax");
    assert_eq!(run.dumped.len(), 3, "{:?}", run.dumped); // reshape, log_softmax, exp
    let back = layers::npy::read(&run.dumped[2]).unwrap();
    assert_eq!(back.shape, exp.shape);
    let path = dir.join("trace.jsonl");
    t.write_jsonl(&path).unwrap();
    // serde_json parses floats to within an ulp, the rest exactly.
    let back = Trace::read_jsonl(&path).unwrap();
    assert_eq!(back.header, t.header);
    assert!(compare_traces(&back, t, 1e-12).agrees());
    let key = |t: &Trace| -> Vec<(String, String, String, Vec<String>)> {
        t.records
            .iter()
            .map(|r| {
                (
                    r.op.clone(),
                    r.step.clone(),
                    r.hash.clone(),
                    r.module_outputs.clone(),
                )
            })
            .collect()
    };
    assert_eq!(key(&back), key(t));
    let table = t.to_table();
    assert_eq!(table.lines().count(), t.records.len() + 2);
}

/// The float64 twin: every forward op has its float32 error; features are
/// close, the error is never NaN, and the plot is drawn.
#[test]
fn f64_twin_gives_every_op_its_rounding_error() {
    let case = GoldenCase::open(case_dir()).unwrap();
    let mut net = case_net(&case);
    let spec = AuditSpec::default();
    let (run, t64) = record_with_f64(&mut net, &case.inputs().unwrap(), None, &spec).unwrap();
    assert_eq!(run.trace.records.len(), t64.records.len());
    assert!(t64.records.iter().all(|r| r.dtype == "f64"));
    for r in &run.trace.records {
        let e = r.f64_rel.expect("every op compared");
        assert!(e.is_finite(), "{} {}", r.op, r.step);
        if r.step.starts_with("features") {
            assert!(e < 1e-4, "{} {} {e}", r.op, r.step);
        }
    }
    let table = mvs::audit::precision_table(&run.trace);
    assert!(table.contains("| stage 3 / softmax |"), "{table}");
    assert!(!is_blank(&mvs::audit::precision_plot(&run.trace)));
}

/// Thread-count reproducibility: the eval forward and the train step
/// (forward, loss, backward: every op output and every node's output
/// gradient) hash equal op by op at 1, 2 and 4 threads.
#[test]
fn forward_and_train_step_are_bit_identical_at_1_2_and_4_threads() {
    let case = GoldenCase::open(case_dir()).unwrap();
    let inputs = case.inputs().unwrap();
    let targets = case.targets().unwrap().unwrap();
    let spec = AuditSpec {
        backward: true,
        ..AuditSpec::default()
    };
    let traces: Vec<(Trace, Trace)> = [1, 2, 4]
        .iter()
        .map(|&threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut net = case_net(&case);
                let eval = eval_trace(&mut net, &case);
                let train = record_run(&mut net, &inputs, Some(&targets), &spec)
                    .unwrap()
                    .trace;
                (eval, train)
            })
        })
        .collect();
    assert!(traces[0].1.records.iter().any(|r| r.pass == "backward"));
    for ((eval, train), threads) in traces[1..].iter().zip([2, 4]) {
        let cmp = compare_traces(eval, &traces[0].0, 0.0);
        assert!(cmp.agrees(), "eval forward, {threads} threads vs 1: {cmp}");
        let cmp = compare_traces(train, &traces[0].1, 0.0);
        assert!(cmp.agrees(), "train step, {threads} threads vs 1: {cmp}");
    }
}

/// --pictures on the temple fixture: every picture exists and is not blank.
#[test]
fn pictures_on_the_temple_exist_and_are_not_blank() {
    let out = tmp("pictures");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args([
            "audit",
            "--view",
            "0",
            "--views",
            "3",
            "--max-size",
            "96x128",
        ])
        .arg(root().join("tests/fixtures/middlebury_temple"))
        .arg("--out")
        .arg(&out)
        .args(["--pictures", "--pixel", "40,60", "--quiet"])
        .status()
        .unwrap();
    assert!(status.success());
    let mut names = vec!["prob_all_stages.png".to_string()];
    for s in 1..=3 {
        for kind in ["features", "cost", "volume", "prob", "depth", "confidence"] {
            names.push(format!("{kind}_stage{s}.png"));
        }
    }
    for name in names {
        let path = out.join("pictures").join(&name);
        let img = image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgb8();
        let pic = mvs::viz::Picture {
            height: img.height() as usize,
            width: img.width() as usize,
            rgb: img.into_raw(),
        };
        assert!(!is_blank(&pic), "{name} is blank");
    }
    assert!(out.join("trace.jsonl").is_file());
}

/// The CLI: --compare exits 0 on agreement, 1 on a difference, 2 on a bad file.
#[test]
fn cli_compare_exit_codes() {
    let out = tmp("cli");
    let bin = env!("CARGO_BIN_EXE_lamvs");
    let status = std::process::Command::new(bin)
        .arg("audit")
        .arg(case_dir())
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .status()
        .unwrap();
    assert!(status.success());
    let torch = root().join("tests/fixtures/audit/s0_64x96_v5_torch.jsonl");
    let compare = |a: &Path, b: &Path, tol: &str| {
        std::process::Command::new(bin)
            .args(["audit", "--tol", tol, "--compare"])
            .arg(a)
            .arg(b)
            .output()
            .unwrap()
    };
    let ours = out.join("trace.jsonl");
    assert_eq!(compare(&ours, &torch, "1e-4").status.code(), Some(0));
    // PyTorch's statistics are not bit-equal to ours at 1e-9 somewhere.
    let strict = compare(&ours, &torch, "1e-9");
    assert_eq!(strict.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&strict.stdout).contains("first difference at module outputs"));
    let bad = out.join("bad.jsonl");
    std::fs::write(&bad, "{\"format\": \"other\"}\n").unwrap();
    let res = compare(&ours, &bad, "1e-4");
    assert_eq!(res.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&res.stderr).contains("bad.jsonl"));
}
