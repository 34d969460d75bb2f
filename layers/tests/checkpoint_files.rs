//! Checkpoint and safetensors files on disk: bit-exact round trips, atomic
//! replacement, and strict loading that names every offending tensor.

use std::collections::BTreeMap;
use std::path::PathBuf;

use layers::init::{add_batch_norm, Init};
use layers::{safetensors, Adam, AdamConfig, Checkpoint, Grads, LayersError, Params};
use tensor::Tensor;

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lamvs-layers-{test}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A small model shaped like a CBR block plus a biased head.
fn model(in_channels: usize, seed: u64) -> Params<f32> {
    let mut p = Params::new();
    let mut init = Init::new(seed);
    init.add_conv(
        &mut p,
        "block.conv",
        &[4, in_channels, 3, 3, 3],
        false,
        false,
    )
    .unwrap();
    add_batch_norm(&mut p, "block.bn", 4).unwrap();
    init.add_conv(&mut p, "up.conv", &[4, 2, 3, 3, 3], true, false)
        .unwrap();
    init.add_conv(&mut p, "head", &[1, 2, 1, 1], false, true)
        .unwrap();
    p
}

fn trained_checkpoint(steps: usize) -> Checkpoint<f32> {
    let mut params = model(3, 5);
    let mut adam = Adam::new(AdamConfig::default()).unwrap();
    for s in 0..steps {
        let grads: Grads<f32> = params
            .trainable_ids()
            .map(|(id, _, t)| (id, t.map(|v| v * 0.3 - 0.01 * s as f32)))
            .collect();
        adam.step(&mut params, &grads).unwrap();
        params
            .increment_counter("block.bn.num_batches_tracked")
            .unwrap();
    }
    Checkpoint {
        model_config: "cbr-test".into(),
        epoch: 2,
        step: steps as u64,
        params,
        optimizer: Some(adam),
        trainer_state: None,
    }
}

#[test]
fn file_round_trip_is_bit_exact_and_resumes_identically() {
    let dir = scratch_dir("roundtrip");
    let path = dir.join("ckpt.bin");
    let ckpt = trained_checkpoint(3);
    ckpt.save(&path).unwrap();
    let back = Checkpoint::<f32>::load(&path).unwrap();
    assert_eq!(back, ckpt);
    assert_eq!(std::fs::read(&path).unwrap(), back.to_bytes().unwrap());

    // Resuming and taking one more step equals the uninterrupted run.
    let uninterrupted = trained_checkpoint(4);
    let mut params = model(3, 99);
    let resume = Checkpoint::<f32>::load_into(&path, "cbr-test", &mut params).unwrap();
    let mut adam = resume.optimizer.unwrap();
    let grads: Grads<f32> = params
        .trainable_ids()
        .map(|(id, _, t)| (id, t.map(|v| v * 0.3 - 0.01 * 3.0)))
        .collect();
    adam.step(&mut params, &grads).unwrap();
    params
        .increment_counter("block.bn.num_batches_tracked")
        .unwrap();
    assert_eq!(params, uninterrupted.params);
    assert_eq!(Some(adam), uninterrupted.optimizer);

    // Saving over an existing file replaces it and leaves no temporary file.
    trained_checkpoint(1).save(&path).unwrap();
    assert_eq!(Checkpoint::<f32>::load(&path).unwrap().step, 1);
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("ckpt.bin")]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn loading_into_another_model_names_every_bad_tensor() {
    let dir = scratch_dir("mismatch");
    let path = dir.join("ckpt.bin");
    trained_checkpoint(1).save(&path).unwrap();

    // Another input width (conv mis-shaped), a missing head bias, an extra tensor.
    let mut other = Params::<f32>::new();
    let mut init = Init::new(0);
    init.add_conv(&mut other, "block.conv", &[4, 8, 3, 3, 3], false, false)
        .unwrap();
    add_batch_norm(&mut other, "block.bn", 4).unwrap();
    init.add_conv(&mut other, "up.conv", &[4, 2, 3, 3, 3], true, false)
        .unwrap();
    init.add_conv(&mut other, "head", &[1, 2, 1, 1], false, false)
        .unwrap();
    other
        .add_parameter("extra.weight", Tensor::zeros(&[2]))
        .unwrap();
    let before = other.clone();
    let err = Checkpoint::<f32>::load_into(&path, "cbr-test", &mut other).unwrap_err();
    let text = err.to_string();
    let LayersError::StateMismatch { source, mismatch } = &err else {
        panic!("unexpected error: {text}");
    };
    assert_eq!(source, &path);
    let names =
        |list: &[layers::TensorMismatch]| list.iter().map(|m| m.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(&mismatch.missing), ["extra.weight"]);
    assert_eq!(names(&mismatch.unexpected), ["head.bias"]);
    assert_eq!(names(&mismatch.mismatched), ["block.conv.weight"]);
    assert!(
        text.contains("expected f32[4, 8, 3, 3, 3], found f32[4, 3, 3, 3, 3]"),
        "{text}"
    );
    assert!(text.contains(&path.display().to_string()), "{text}");
    assert_eq!(other, before, "a failed load must not change the model");

    let e = Checkpoint::<f32>::load_into(&path, "other-model", &mut model(3, 0)).unwrap_err();
    assert!(e.to_string().contains("other-model"), "{e}");
    let e = Checkpoint::<f32>::load(dir.join("absent.bin")).unwrap_err();
    assert!(matches!(e, LayersError::Io { .. }), "{e}");
    assert!(e.to_string().contains("absent.bin"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn safetensors_export_import_keeps_names_dtypes_and_bits() {
    let dir = scratch_dir("safetensors");
    let path = dir.join("weights.safetensors");
    let ckpt = trained_checkpoint(2);
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    safetensors::save_params(&ckpt.params, &path, &meta).unwrap();
    let file = safetensors::read(&path).unwrap();
    assert_eq!(file.metadata, meta);
    assert_eq!(
        file.get("block.bn.num_batches_tracked").unwrap().dtype(),
        "i64"
    );
    let mut fresh = model(3, 123);
    safetensors::load_params(&mut fresh, &path).unwrap();
    assert_eq!(fresh, ckpt.params);

    // Into an f64 model: exact widening.
    let mut wide = model(3, 7).cast::<f64>();
    safetensors::load_params(&mut wide, &path).unwrap();
    assert_eq!(wide, ckpt.params.cast::<f64>());

    let mut narrow = model(2, 0);
    let e = safetensors::load_params(&mut narrow, &path).unwrap_err();
    assert!(
        e.to_string().contains("mismatched block.conv.weight"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
