//! Fuzz-style robustness of the file readers: random bytes, every truncation
//! and random byte flips of valid safetensors, npy and checkpoint files must
//! return an error (or, for flips that keep the file valid, a value) and never
//! panic.

use std::collections::BTreeMap;

use layers::init::{add_batch_norm, Init};
use layers::{npy, safetensors, Adam, AdamConfig, Array, ArrayData, Checkpoint, Grads, Params};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn valid_safetensors() -> Vec<u8> {
    let tensors = vec![
        (
            "w".to_string(),
            Array::new(&[2, 3], ArrayData::F32(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0])).unwrap(),
        ),
        (
            "n".to_string(),
            Array::new(&[], ArrayData::I64(vec![3])).unwrap(),
        ),
        (
            "d".to_string(),
            Array::new(&[2], ArrayData::F64(vec![0.5, -0.25])).unwrap(),
        ),
    ];
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    safetensors::serialize(&tensors, &meta).unwrap()
}

fn valid_npy() -> Vec<u8> {
    npy::to_bytes(&Array::new(&[3, 2], ArrayData::F64((0..6).map(f64::from).collect())).unwrap())
}

fn valid_checkpoint() -> Vec<u8> {
    let mut params = Params::<f32>::new();
    let mut init = Init::new(1);
    init.add_conv(&mut params, "c", &[2, 1, 3, 3], false, true)
        .unwrap();
    add_batch_norm(&mut params, "bn", 2).unwrap();
    let mut adam = Adam::new(AdamConfig::default()).unwrap();
    let grads: Grads<f32> = params
        .trainable_ids()
        .map(|(id, _, t)| (id, t.map(|v| v + 0.1)))
        .collect();
    adam.step(&mut params, &grads).unwrap();
    Checkpoint {
        model_config: "fuzz".into(),
        epoch: 1,
        step: 2,
        params,
        optimizer: Some(adam),
        trainer_state: None,
    }
    .to_bytes()
    .unwrap()
}

fn every_reader(bytes: &[u8]) {
    let _ = safetensors::parse(bytes);
    let _ = npy::parse(bytes);
    let _ = Checkpoint::<f32>::from_bytes(bytes);
    let _ = Checkpoint::<f64>::from_bytes(bytes);
}

#[test]
fn valid_files_parse() {
    assert_eq!(
        safetensors::parse(&valid_safetensors())
            .unwrap()
            .tensors
            .len(),
        3
    );
    assert_eq!(npy::parse(&valid_npy()).unwrap().shape, vec![3, 2]);
    assert_eq!(
        Checkpoint::<f32>::from_bytes(&valid_checkpoint())
            .unwrap()
            .step,
        2
    );
}

#[test]
fn every_truncation_is_an_error() {
    for (label, bytes) in [
        ("safetensors", valid_safetensors()),
        ("npy", valid_npy()),
        ("checkpoint", valid_checkpoint()),
    ] {
        for cut in 0..bytes.len() {
            let prefix = &bytes[..cut];
            let ok = match label {
                "safetensors" => safetensors::parse(prefix).is_ok(),
                "npy" => npy::parse(prefix).is_ok(),
                _ => Checkpoint::<f32>::from_bytes(prefix).is_ok(),
            };
            assert!(
                !ok,
                "{label}: a file cut at {cut} of {} bytes parsed",
                bytes.len()
            );
            every_reader(prefix);
        }
    }
}

#[test]
fn random_bytes_and_flips_never_panic() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    for _ in 0..3000 {
        let len = rng.gen_range(0..200);
        let bytes: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
        every_reader(&bytes);
    }
    // Random garbage behind valid magics/prefixes reaches the deeper parsers.
    for prefix in [&b"\x93NUMPY\x01\x00"[..], b"LAMVSCKP\x01\x00\x00\x00"] {
        for _ in 0..2000 {
            let len = rng.gen_range(0..120);
            let mut bytes = prefix.to_vec();
            bytes.extend((0..len).map(|_| rng.gen::<u8>()));
            every_reader(&bytes);
        }
    }
    for valid in [valid_safetensors(), valid_npy(), valid_checkpoint()] {
        for _ in 0..3000 {
            let mut bytes = valid.clone();
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..bytes.len());
                bytes[i] = rng.gen();
            }
            every_reader(&bytes);
        }
    }
}
