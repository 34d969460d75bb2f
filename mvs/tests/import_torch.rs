//! `lamvs import torch`: PyTorch checkpoints written by `torch.save`, read
//! without Python (fixtures: `tests/fixtures/torch_ckpt/gen_torch_ckpt.py`,
//! torch 2.15.0).

use layers::safetensors;
use layers::ArrayData;
use mvs::golden::GoldenCase;
use mvs::import::torch::{load_into, read_checkpoint};
use mvs::model::{LamvsConfig, LamvsNet, Mode};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/torch_ckpt")
        .join(name);
    assert!(p.is_file(), "missing fixture {}", p.display());
    p
}

fn golden() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden/s0_64x96_v5")
}

/// The official-format checkpoint holds exactly the golden weights, and the
/// network loaded from it computes the same outputs as the one loaded from
/// the safetensors file PyTorch wrote for the same weights.
#[test]
fn official_checkpoint_matches_safetensors_forward() {
    let path = fixture("lamvsnet_official.ckpt");
    let ckpt = read_checkpoint(&path).unwrap();
    assert_eq!(ckpt.state_key.as_deref(), Some("model"));
    assert_eq!(ckpt.epoch, Some(15));
    assert_eq!(ckpt.prefix_stripped, 0);
    assert_eq!(
        ckpt.top_level_keys,
        ["epoch", "model", "optimizer", "lr_scheduler"]
    );
    let st = safetensors::read(golden().join("weights.safetensors")).unwrap();
    assert_eq!(ckpt.tensors.len(), st.tensors.len());
    for (name, array) in &ckpt.tensors {
        assert_eq!(st.get(name), Some(array), "tensor {name} differs");
    }

    let mut from_ckpt = LamvsNet::<f32>::new(LamvsConfig::default(), 1).unwrap();
    load_into(from_ckpt.params_mut(), &ckpt, &path).unwrap();
    let mut from_st = LamvsNet::<f32>::from_safetensors(
        golden().join("weights.safetensors"),
        LamvsConfig::default(),
    )
    .unwrap();
    let inputs = GoldenCase::open(golden()).unwrap().inputs().unwrap();
    let a = from_ckpt.forward(&inputs, Mode::Eval).unwrap();
    let b = from_st.forward(&inputs, Mode::Eval).unwrap();
    for s in 0..3 {
        assert_eq!(
            a.stages[s].depth.data(),
            b.stages[s].depth.data(),
            "stage {s} depth"
        );
        assert_eq!(
            a.stages[s].confidence.data(),
            b.stages[s].confidence.data(),
            "stage {s} confidence"
        );
    }
    // And not trivially: a differently initialised network disagrees.
    let mut fresh = LamvsNet::<f32>::new(LamvsConfig::default(), 1).unwrap();
    let c = fresh.forward(&inputs, Mode::Eval).unwrap();
    assert_ne!(c.last().confidence.data(), b.last().confidence.data());
}

/// `module.` prefixes are stripped; float64 / float16 / int64 storages,
/// non-contiguous views and shared storages come out as the safetensors twin.
#[test]
fn data_parallel_checkpoint_with_optimizer_state() {
    let ckpt = read_checkpoint(&fixture("small_ddp.ckpt")).unwrap();
    assert_eq!(ckpt.prefix_stripped, ckpt.tensors.len());
    let st = safetensors::read(fixture("small_ddp.safetensors")).unwrap();
    let names: Vec<&str> = ckpt.tensors.iter().map(|(n, _)| n.as_str()).collect();
    let mut expected: Vec<&str> = st.tensors.iter().map(|(n, _)| n.as_str()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    expected.sort();
    assert_eq!(sorted, expected);
    for (name, array) in &ckpt.tensors {
        let twin = st.get(name).unwrap();
        assert_eq!(array.shape, twin.shape, "{name}");
        assert_eq!(array.data, twin.data, "{name}");
    }
    let get = |n: &str| &ckpt.tensors.iter().find(|(k, _)| k == n).unwrap().1;
    assert_eq!(get("transposed").shape, vec![3, 2]);
    assert_eq!(
        get("transposed").data,
        ArrayData::F32(vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0])
    );
    assert_eq!(
        get("halves").data,
        ArrayData::F32(vec![1.5, -2.25, 65504.0])
    );
    assert!(matches!(get("bn.num_batches_tracked").data, ArrayData::I64(ref v) if v == &[1]));
}

#[test]
fn foreign_globals_are_refused_by_name() {
    let e = read_checkpoint(&fixture("malicious.ckpt"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("global `posix.system` is not allowed"), "{e}");
    assert!(e.contains("nothing in it was executed"), "{e}");
    assert!(!std::path::Path::new("LAMVS_PWNED").exists());
}

#[test]
fn legacy_format_and_wrong_models_are_clear_errors() {
    let e = read_checkpoint(&fixture("legacy.ckpt"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("legacy"), "{e}");
    // A checkpoint of another model fails the strict load, naming tensors.
    let path = fixture("small_ddp.ckpt");
    let ckpt = read_checkpoint(&path).unwrap();
    let mut net = LamvsNet::<f32>::new(LamvsConfig::default(), 0).unwrap();
    let e = load_into(net.params_mut(), &ckpt, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("small_ddp.ckpt"), "{e}");
    assert!(e.contains("feature.conv0.0.conv.weight"), "{e}");
}

/// Every truncation of a real checkpoint is an error, never a panic.
#[test]
fn truncated_and_corrupted_checkpoints_are_errors() {
    let bytes = std::fs::read(fixture("small_ddp.ckpt")).unwrap();
    let dir = std::env::temp_dir().join(format!("lamvs_torch_trunc_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("t.ckpt");
    for len in (0..bytes.len()).step_by(97).chain([bytes.len() - 1]) {
        std::fs::write(&p, &bytes[..len]).unwrap();
        assert!(read_checkpoint(&p).is_err(), "truncated to {len} bytes");
    }
    // Flip bytes one at a time in the pickle and storages: error or a valid read, never a panic.
    for at in (0..bytes.len()).step_by(13) {
        let mut b = bytes.clone();
        b[at] ^= 0x5a;
        std::fs::write(&p, &b).unwrap();
        let _ = read_checkpoint(&p);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `lamvs import torch` writes the same tensors as the golden safetensors.
#[test]
fn cli_converts_a_checkpoint_to_safetensors() {
    let dir = std::env::temp_dir().join(format!("lamvs_torch_cli_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("w.safetensors");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(["import", "torch"])
        .arg(fixture("lamvsnet_official.ckpt"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("loaded strictly: 241 tensors, 926312 trainable parameters"),
        "{stdout}"
    );
    let ours = safetensors::read(&out).unwrap();
    let theirs = safetensors::read(golden().join("weights.safetensors")).unwrap();
    assert_eq!(ours.tensors.len(), theirs.tensors.len());
    for (name, array) in &ours.tensors {
        assert_eq!(theirs.get(name), Some(array), "{name}");
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(["import", "torch"])
        .arg(fixture("malicious.ckpt"))
        .arg("--out")
        .arg(dir.join("evil.safetensors"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("posix.system"));
    assert!(!dir.join("evil.safetensors").exists());
    std::fs::remove_dir_all(&dir).ok();
}
