//! `lamvs forward` end to end: on a committed golden case
//! (`tests/fixtures/golden/s0_64x96_v5`, see its README.md) it writes the
//! outputs and exits 0; a tolerance it cannot meet gives exit 1 and a FAIL
//! table; corrupted copies of the case (missing file, wrong shape, wrong
//! dtype, a renamed weight, a manifest without a field) give exit 2 and a
//! message naming the problem.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use layers::safetensors;
use layers::{Array, ArrayData};

fn case_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden/s0_64x96_v5")
}

fn lamvs(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(args)
        .output()
        .expect("the lamvs binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A fresh copy of the case's input files (no reference outputs) in a
/// temporary folder named `name`.
fn input_copy(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("cli_forward")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(case_dir()).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        let is_output = file.starts_with("eval_")
            || file.starts_with("train_")
            || file.starts_with("grads")
            || file.starts_with("bn_");
        if !is_output {
            std::fs::copy(&path, dir.join(&file)).unwrap();
        }
    }
    dir
}

/// Runs `lamvs forward DIR`; asserts exit status 2 and that stderr names
/// every `needle`.
fn assert_rejected(dir: &Path, needles: &[&str]) {
    let out = lamvs(&["forward", dir.to_str().unwrap()]);
    let stderr = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "stderr: {stderr}\nstdout: {}",
        text(&out.stdout)
    );
    for needle in needles {
        assert!(stderr.contains(needle), "stderr lacks {needle:?}: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn forward_on_a_committed_case_passes_and_writes_every_output() {
    let out_dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("cli_forward")
        .join("outputs");
    let _ = std::fs::remove_dir_all(&out_dir);
    let out = lamvs(&[
        "forward",
        case_dir().to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    let stdout = text(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "stdout: {stdout}\nstderr: {}",
        text(&out.stderr)
    );
    assert!(stdout.contains("PASS"), "{stdout}");
    assert!(stdout.contains("eval_stage3_prob_volume"), "{stdout}");
    for stage in ["stage1", "stage2", "stage3"] {
        for what in ["depth", "confidence", "prob_volume", "hypotheses"] {
            let path = out_dir.join(format!("eval_{stage}_{what}.npy"));
            assert!(path.is_file(), "{} not written", path.display());
        }
    }
    let depth = layers::npy::read_tensor::<f32>(out_dir.join("eval_stage3_depth.npy")).unwrap();
    assert_eq!(depth.shape(), [1, 64, 96]);
    let reference =
        layers::npy::read_tensor::<f32>(case_dir().join("eval_stage3_depth.npy")).unwrap();
    let same = depth
        .data()
        .iter()
        .zip(reference.data())
        .filter(|(a, b)| (**a - **b).abs() <= 1e-3)
        .count();
    assert!(
        same >= depth.numel() - 64,
        "only {same} of {} depths agree",
        depth.numel()
    );
    let loss = layers::npy::read_tensor::<f32>(out_dir.join("eval_loss.npy")).unwrap();
    assert!(
        (loss.data()[0] - 2.634_006_5).abs() < 1e-4,
        "eval loss {:?}",
        loss.data()
    );
    // No stray temporary files from the atomic writes.
    for entry in std::fs::read_dir(&out_dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        assert!(name.ends_with(".npy"), "unexpected file {name}");
    }
}

#[test]
fn train_writes_gradients_and_bn_and_an_impossible_tolerance_fails() {
    let out_dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("cli_forward")
        .join("train_outputs");
    let _ = std::fs::remove_dir_all(&out_dir);
    let out = lamvs(&[
        "forward",
        case_dir().to_str().unwrap(),
        "--train",
        "--prob-tol",
        "0",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    let stdout = text(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(1),
        "stdout: {stdout}\nstderr: {}",
        text(&out.stderr)
    );
    let prob_row = stdout
        .lines()
        .find(|l| l.starts_with("eval_stage1_prob_volume"))
        .unwrap_or_else(|| panic!("no prob row: {stdout}"));
    assert!(
        prob_row.contains("abs <= 0e0") && prob_row.contains("FAIL"),
        "{prob_row}"
    );
    assert!(stdout.contains("train grads"), "{stdout}");
    assert!(stdout.contains("train BN buffers"), "{stdout}");
    let grads = safetensors::read(out_dir.join("grads.safetensors")).unwrap();
    assert_eq!(grads.tensors.len(), 127);
    let bn = safetensors::read(out_dir.join("bn_after_train.safetensors")).unwrap();
    assert_eq!(bn.tensors.len(), 114);
    let counter = bn.get("feature.conv0.0.bn.num_batches_tracked").unwrap();
    // Calibrated weights carry 5 (one per view); the train pass adds 5 more.
    assert_eq!(counter.data, ArrayData::I64(vec![10]));
    assert!(out_dir.join("train_loss.npy").is_file());
}

#[test]
fn help_explains_the_case_format() {
    let out = lamvs(&["forward", "--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for needle in [
        "manifest.json",
        "weights.safetensors",
        "imgs.npy",
        "(N, 3, H, W)",
        "proj_stage{1,2,3}.npy",
        "(N, 2, 4, 4)",
        "depth_values.npy",
        "prob_volume",
        "grads.safetensors",
        "float32",
        "--train",
        "--grad-rel-tol",
    ] {
        assert!(help.contains(needle), "--help lacks {needle:?}:\n{help}");
    }
}

#[test]
fn a_case_without_references_runs_and_compares_nothing() {
    let dir = input_copy("no_references");
    let out = lamvs(&["forward", dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("nothing compared"));
}

#[test]
fn a_missing_input_file_is_named() {
    let dir = input_copy("missing_file");
    std::fs::remove_file(dir.join("proj_stage2.npy")).unwrap();
    assert_rejected(&dir, &["proj_stage2.npy", "missing file", "[5, 2, 4, 4]"]);
}

#[test]
fn a_wrong_shape_npy_is_named_with_both_shapes() {
    let dir = input_copy("wrong_shape");
    let imgs = layers::npy::read(dir.join("imgs.npy")).unwrap();
    let ArrayData::F32(values) = imgs.data else {
        panic!("imgs are float32")
    };
    let fewer = Array::new(
        &[4, 3, 64, 96],
        ArrayData::F32(values[..4 * 3 * 64 * 96].to_vec()),
    )
    .unwrap();
    layers::npy::write(dir.join("imgs.npy"), &fewer).unwrap();
    assert_rejected(
        &dir,
        &["imgs.npy", "expected", "[5, 3, 64, 96]", "[4, 3, 64, 96]"],
    );
}

#[test]
fn a_wrong_dtype_npy_is_named() {
    let dir = input_copy("wrong_dtype");
    let dv = layers::npy::read_tensor::<f64>(dir.join("depth_values.npy")).unwrap();
    layers::npy::write_tensor(dir.join("depth_values.npy"), &dv).unwrap();
    assert_rejected(&dir, &["depth_values.npy", "float32", "f64"]);
}

#[test]
fn a_renamed_weight_is_named() {
    let dir = input_copy("renamed_key");
    let path = dir.join("weights.safetensors");
    let mut weights = safetensors::read(&path).unwrap();
    let entry = weights
        .tensors
        .iter_mut()
        .find(|(n, _)| n == "cost_regularization.1.conv7.conv.weight")
        .unwrap();
    entry.0 = "cost_regularization.1.conv8.conv.weight".into();
    safetensors::write(&path, &weights.tensors, &weights.metadata).unwrap();
    assert_rejected(
        &dir,
        &[
            "weights.safetensors",
            "cost_regularization.1.conv7.conv.weight",
            "cost_regularization.1.conv8.conv.weight",
        ],
    );
}

#[test]
fn a_manifest_without_a_field_is_named() {
    let dir = input_copy("manifest_field");
    let path = dir.join("manifest.json");
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    manifest.as_object_mut().unwrap().remove("train_view");
    std::fs::write(&path, serde_json::to_string(&manifest).unwrap()).unwrap();
    assert_rejected(&dir, &["manifest.json", "train_view", "missing"]);
}

#[test]
fn a_wrong_shape_reference_output_is_named() {
    let dir = input_copy("bad_reference");
    let bad = Array::new(&[1, 16, 23], ArrayData::F32(vec![0.0; 16 * 23])).unwrap();
    layers::npy::write(dir.join("eval_stage1_depth.npy"), &bad).unwrap();
    assert_rejected(
        &dir,
        &["eval_stage1_depth.npy", "[1, 16, 24]", "[1, 16, 23]"],
    );
}

#[test]
fn a_folder_that_is_not_a_case_is_named() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("cli_forward")
        .join("empty");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    assert_rejected(&dir, &["manifest.json", "missing file"]);
}
