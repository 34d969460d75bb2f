//! Ten optimiser steps against PyTorch (issue 10 acceptance), and bitwise
//! reproducible training.
//!
//! `tests/fixtures/train_golden/` (generator `gen_train_golden.py` beside it,
//! command line in its README) holds the PyTorch reference's per-step losses
//! and final `state_dict` after 10 Adam steps with the DTU schedule
//! (`L_e = 25`: six warm-up steps from lr/3, then 1e-3), cycling over the
//! golden cases `s0_64x96_v5` and `s2_96x128_v5` from `s0`'s weights, in
//! float32 and float64. lamvs runs the same steps with `LamvsNet`,
//! `layers::Adam` and `layers::LrSchedule` (as `lamvs demo` does):
//!
//! * float64: every step's loss and every final tensor (parameters and BN
//!   running statistics, relative by norm) within 1e-8 of PyTorch's float64
//!   run; `num_batches_tracked` equal.
//! * float32: within PyTorch's own float32 error, measured by the generator
//!   as its float32 run against its float64 run (per tensor and per step,
//!   in the manifest): lamvs float32 against PyTorch float64 within
//!   `max(1e-3, F32_FACTOR × that error)` — per tensor, and per step with
//!   the largest of PyTorch's loss errors up to that step (the error
//!   compounds; one step's value is one draw of it). PyTorch's error is large here
//!   (median 3.6 % per tensor after 10 steps, up to 46 % for a BN running
//!   mean; losses up to 2 %): Adam's first step moves every weight by
//!   `lr · sign(g)`, so gradient entries whose sign float32 rounding decides
//!   move the full step either way, and later steps build on that.

use std::path::{Path, PathBuf};

use layers::params::{Array, ArrayData};
use layers::{Adam, AdamConfig, Decay, LrSchedule};
use mvs::golden::GoldenCase;
use mvs::model::{lamvs_loss, Inputs, LamvsNet, Mode, Targets};
use serde_json::Value as Json;
use tensor::Element;

/// How far past PyTorch's own float32 error lamvs float32 may be.
const F32_FACTOR: f64 = 4.0;
/// The float64 acceptance bound (relative).
const F64_TOL: f64 = 1e-8;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/train_golden")
}

fn manifest() -> Json {
    let path = fixture_dir().join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (generate it with gen_train_golden.py)",
            path.display()
        )
    });
    let m: Json = serde_json::from_str(&text).expect("manifest.json parses");
    assert_eq!(m["format"], "lamvs-train-golden-v1");
    m
}

fn floats(v: &Json) -> Vec<f64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

/// One training sample: the network inputs and ground truth of a golden case.
struct Sample<T: Element> {
    inputs: Inputs<T>,
    targets: Targets<T>,
}

fn samples<T: Element>(m: &Json) -> (Vec<Sample<T>>, GoldenCase) {
    let cases: Vec<GoldenCase> = m["samples"]
        .as_array()
        .expect("samples")
        .iter()
        .map(|p| GoldenCase::open(fixture_dir().join(p.as_str().expect("a path"))).expect("case"))
        .collect();
    let samples = cases
        .iter()
        .map(|c| Sample {
            inputs: c.inputs().expect("inputs").cast::<T>(),
            targets: c
                .targets()
                .expect("targets")
                .expect("ground truth")
                .cast::<T>(),
        })
        .collect();
    let first = cases.into_iter().next().expect("one sample");
    (samples, first)
}

/// One optimiser step, as `lamvs demo` (and the trainer) takes it: forward
/// in train mode, loss with the config's stage weights, backward, Adam.
/// Returns the loss before the step.
fn train_step<T: Element>(net: &mut LamvsNet<T>, adam: &mut Adam<T>, sample: &Sample<T>) -> f64 {
    let out = net.forward(&sample.inputs, Mode::Train).expect("forward");
    let loss = lamvs_loss(&out, &sample.targets, net.config().stage_loss_weights).expect("loss");
    let value = loss.value().item().expect("scalar loss").as_f64();
    loss.backward().expect("backward");
    let grads = out.grads();
    drop(out);
    // The step's graph is gone, so the store's buffers are unique again and
    // the update writes them in place: no parameter is copied.
    let buffers = |net: &LamvsNet<T>| -> Vec<*const T> {
        let trainable = net.params().trainable_ids();
        trainable.map(|(_, _, t)| t.data().as_ptr()).collect()
    };
    let before = buffers(net);
    adam.step(net.params_mut(), &grads).expect("adam step");
    assert_eq!(buffers(net), before, "Adam copied a parameter");
    value
}

/// `steps` steps from the manifest's initial weights over its samples
/// (`samples[k % len]`) with its schedule; returns the losses and the net.
fn train<T: Element>(m: &Json, steps: usize) -> (Vec<f64>, LamvsNet<T>) {
    let (samples, first) = samples::<T>(m);
    let initial = fixture_dir().join(m["initial_weights"].as_str().expect("initial_weights"));
    let mut net =
        LamvsNet::<T>::from_safetensors(&initial, first.manifest().config()).expect("weights");
    let a = &m["adam"];
    let betas = floats(&a["betas"]);
    let config = AdamConfig {
        lr: a["lr"].as_f64().expect("lr"),
        beta1: betas[0],
        beta2: betas[1],
        eps: a["eps"].as_f64().expect("eps"),
        weight_decay: a["weight_decay"].as_f64().expect("weight_decay"),
    };
    assert_eq!(
        config,
        AdamConfig::default(),
        "the recipe is the default Adam"
    );
    let mut adam = Adam::<T>::new(config).expect("adam");
    let s = &m["schedule"];
    let schedule = LrSchedule {
        base_lr: s["base_lr"].as_f64().expect("base_lr"),
        warmup_epochs: s["warmup_epochs"].as_f64().expect("warmup_epochs"),
        warmup_start: s["warmup_start"].as_f64().expect("warmup_start"),
        decay: Decay::Steps {
            milestones: floats(&s["milestones"]),
            gamma: s["gamma"].as_f64().expect("gamma"),
        },
    };
    assert_eq!(
        schedule,
        LrSchedule::dtu(),
        "the recipe is SPEC §7.1's schedule"
    );
    let per_epoch = m["batches_per_epoch"].as_u64().expect("batches_per_epoch");
    let lrs = floats(&m["lr"]);
    let mut losses = Vec::with_capacity(steps);
    for step in 0..steps {
        let lr = schedule.lr_for_step(step as u64, per_epoch).expect("lr");
        assert!(
            (lr - lrs[step]).abs() <= 1e-15 * lrs[step],
            "step {step}: lr {lr} vs the generator's {}",
            lrs[step]
        );
        adam.set_lr(lr).expect("set_lr");
        losses.push(train_step(
            &mut net,
            &mut adam,
            &samples[step % samples.len()],
        ));
    }
    (losses, net)
}

fn values(a: &Array) -> Vec<f64> {
    match &a.data {
        ArrayData::F32(v) => v.iter().map(|&x| x as f64).collect(),
        ArrayData::F64(v) => v.clone(),
        ArrayData::I64(v) => v.iter().map(|&x| x as f64).collect(),
        ArrayData::I32(v) => v.iter().map(|&x| x as f64).collect(),
        ArrayData::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
    }
}

/// `rel <= tol`, false for NaN.
fn within(rel: f64, tol: f64) -> bool {
    rel <= tol
}

/// `|a − b| / |b|` by Euclidean norm (`|a − b|` where `b = 0`).
fn rel_by_norm(a: &[f64], b: &[f64]) -> f64 {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt();
    let norm = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    if norm > 0.0 {
        diff / norm
    } else {
        diff
    }
}

/// Every tensor of `net`'s state against `reference_file`: the relative
/// error (by norm) of each float tensor, in state order; integer tensors
/// (`num_batches_tracked`) must be equal.
fn compare_state<T: Element>(net: &LamvsNet<T>, reference_file: &str) -> Vec<(String, f64)> {
    let reference =
        layers::safetensors::read(fixture_dir().join(reference_file)).expect("reference");
    let mut rels = Vec::new();
    let mut seen = 0;
    for (name, entry) in net.params().iter() {
        let want = reference
            .get(name)
            .unwrap_or_else(|| panic!("{name}: not in {reference_file}"));
        seen += 1;
        let got = entry.value().to_array();
        assert_eq!(got.shape, want.shape, "{name}: shape");
        let (g, w) = (values(&got), values(want));
        if want.is_int() {
            assert_eq!(g, w, "{name}");
        } else {
            rels.push((name.to_string(), rel_by_norm(&g, &w)));
        }
    }
    assert_eq!(
        seen,
        reference.tensors.len(),
        "every reference tensor compared"
    );
    rels
}

/// The tensors whose error exceeds `bound(name)`, and the worst one.
fn over_bound(rels: &[(String, f64)], bound: impl Fn(&str) -> f64) -> (Vec<String>, (f64, &str)) {
    let failures = rels
        .iter()
        .filter(|(name, rel)| !within(*rel, bound(name)))
        .map(|(name, rel)| format!("{name}: rel {rel:.3e} > {:.3e}", bound(name)))
        .collect();
    let worst = rels.iter().fold(
        (0.0, ""),
        |w, (n, r)| if *r > w.0 { (*r, n.as_str()) } else { w },
    );
    (failures, worst)
}

#[test]
fn ten_steps_float64_match_pytorch_to_1e8() {
    let m = manifest();
    let steps = m["steps"].as_u64().expect("steps") as usize;
    let (losses, net) = train::<f64>(&m, steps);
    let want = floats(&m["losses_f64"]);
    let mut failures = Vec::new();
    for (k, (got, want)) in losses.iter().zip(&want).enumerate() {
        let rel = (got - want).abs() / want.abs();
        println!("step {k}: loss {got:.12} torch f64 {want:.12} rel {rel:.2e}");
        if !within(rel, F64_TOL) {
            failures.push(format!("step {k} loss: {got} vs {want} (rel {rel:.3e})"));
        }
    }
    let rels = compare_state(&net, "final_f64.safetensors");
    let (state_failures, worst) = over_bound(&rels, |_| F64_TOL);
    println!(
        "final state vs torch f64: worst rel {:.3e} ({})",
        worst.0, worst.1
    );
    failures.extend(state_failures);
    assert!(
        failures.is_empty(),
        "float64 run off PyTorch's:\n{}",
        failures.join("\n")
    );
}

#[test]
fn ten_steps_float32_within_pytorch_float32_error() {
    let m = manifest();
    let steps = m["steps"].as_u64().expect("steps") as usize;
    let (losses, net) = train::<f32>(&m, steps);
    let errors = &m["torch_f32_vs_f64"];
    let want = floats(&m["losses_f64"]);
    // Float32 rounding compounds over the steps, and one step's error is one
    // draw of it: the bound at step k is the largest PyTorch error up to k.
    let torch_loss_err: Vec<f64> = floats(&errors["loss_rel"])
        .iter()
        .scan(0.0f64, |worst, &e| {
            *worst = worst.max(e);
            Some(*worst)
        })
        .collect();
    let mut failures = Vec::new();
    for (k, (got, want)) in losses.iter().zip(&want).enumerate() {
        let rel = (got - want).abs() / want.abs();
        let tol = (F32_FACTOR * torch_loss_err[k]).max(1e-3);
        println!(
            "step {k}: loss {got:.7} torch f64 {want:.7} rel {rel:.2e} (torch f32 up to here {:.2e}, tol {tol:.2e})",
            torch_loss_err[k]
        );
        if !within(rel, tol) {
            failures.push(format!(
                "step {k} loss: {got} vs {want} (rel {rel:.3e} > {tol:.3e})"
            ));
        }
    }
    let tensor_err = &errors["tensor_rel"];
    let bound = |name: &str| {
        let torch = tensor_err[name]
            .as_f64()
            .expect("a bound for every float tensor");
        (F32_FACTOR * torch).max(1e-3)
    };
    let rels = compare_state(&net, "final_f64.safetensors");
    let (state_failures, worst) = over_bound(&rels, bound);
    let torch_of = |name: &str| tensor_err[name].as_f64().unwrap_or(f64::NAN);
    println!(
        "final state vs torch f64: worst rel {:.3e} ({}; torch f32's own error there {:.3e})",
        worst.0,
        worst.1,
        torch_of(worst.1)
    );
    let mut ratios: Vec<(f64, &str)> = rels
        .iter()
        .map(|(n, r)| (r / torch_of(n), n.as_str()))
        .collect();
    ratios.sort_by(|a, b| b.0.total_cmp(&a.0));
    let median = ratios[ratios.len() / 2].0;
    println!(
        "lamvs f32 error / torch f32 error: median {median:.2}, largest {:?}",
        &ratios[..5]
    );
    failures.extend(state_failures);
    assert!(
        failures.is_empty(),
        "float32 run beyond {F32_FACTOR} x PyTorch's own float32 error:\n{}",
        failures.join("\n")
    );
}

/// The bits of every tensor of the state (float values via their f64 bits).
fn state_bits<T: Element>(net: &LamvsNet<T>) -> Vec<(String, Vec<u64>)> {
    net.params()
        .iter()
        .map(|(name, e)| {
            let bits = values(&e.value().to_array())
                .iter()
                .map(|v| v.to_bits())
                .collect();
            (name.to_string(), bits)
        })
        .collect()
}

#[test]
fn training_is_bit_identical_across_runs_and_thread_counts() {
    // Three steps (both samples, warm-up rates) on 2 threads twice, then on
    // 1 and 3 threads: the same losses and weights, bit for bit.
    let m = manifest();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
            .install(|| {
                let (losses, net) = train::<f32>(&m, 3);
                (losses, state_bits(&net))
            })
    };
    let reference = run(2);
    for threads in [2, 1, 3] {
        let (losses, state) = run(threads);
        assert_eq!(losses, reference.0, "losses on {threads} threads");
        for ((name, a), (_, b)) in state.iter().zip(&reference.1) {
            let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
            assert_eq!(
                differ, 0,
                "{name}: {differ} elements differ on {threads} threads"
            );
        }
    }
}
