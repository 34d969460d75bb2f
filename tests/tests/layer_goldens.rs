//! Golden tests of the layer kernels, Adam and the file formats against PyTorch.
//!
//! The fixtures in `tests/fixtures/layers/` are written by
//! `python3 tests/fixtures/gen_layer_goldens.py` (torch version, seed and every
//! flag of every case are in its `manifest.json`); nothing here runs Python.
//! Kernel inputs are float32 values and the references were computed by torch
//! in float64 from them, so each case runs twice: the `f32` kernels must agree
//! within 1e-5 relative (max |diff| / max |ref|), the `f64` kernels within
//! 1e-10. A failure prints the first mismatching pairs and the max abs diff.
//!
//! Also checked: 10 steps of `torch.optim.Adam` (within 1e-6), a
//! safetensors file written by `safetensors.torch.save_file` (names, f32/i64
//! dtypes, strict load), numpy-written `.npy` files, and an export that the
//! generator's `--check-export` mode verifies in torch (the file is written to
//! `$CARGO_TARGET_TMPDIR/lamvs_export_torch_state.safetensors`).

use std::path::{Path, PathBuf};

use layers::init::{add_batch_norm, Init};
use layers::safetensors::{self, SafeTensors};
use layers::{npy, Adam, AdamConfig, ArrayData, Grads, Params};
use serde_json::Value;
use tensor::ops::{batch_norm, conv, grid_sample, interpolate};
use tensor::{Element, Tensor};

const F32_TOLERANCE: f64 = 1e-5;
const F64_TOLERANCE: f64 = 1e-10;
const ADAM_TOLERANCE: f64 = 1e-6;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/layers")
}

fn manifest() -> Value {
    let path = fixture_dir().join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run tests/fixtures/gen_layer_goldens.py)",
            path.display()
        )
    });
    serde_json::from_str(&text).expect("manifest.json is valid JSON")
}

/// The cases of one kernel family (`op` names from the manifest), with their files.
fn cases(manifest: &Value, ops: &[&str]) -> Vec<(String, Value, SafeTensors)> {
    let mut out = Vec::new();
    for (name, case) in manifest["cases"].as_object().expect("cases object") {
        if ops.contains(&case["op"].as_str().unwrap_or("")) {
            let file = fixture_dir().join(case["file"].as_str().expect("file"));
            let tensors = safetensors::read(&file).unwrap_or_else(|e| panic!("{e}"));
            out.push((name.clone(), case.clone(), tensors));
        }
    }
    assert!(!out.is_empty(), "no fixture cases for {ops:?}");
    out
}

fn tensor<T: Element>(file: &SafeTensors, key: &str) -> Tensor<T> {
    file.get(key)
        .unwrap_or_else(|| panic!("fixture tensor {key:?} missing"))
        .to_tensor::<T>()
        .unwrap_or_else(|e| panic!("fixture tensor {key:?}: {e}"))
}

fn flag_usizes<const N: usize>(case: &Value, key: &str) -> [usize; N] {
    let v: Vec<usize> = case[key]
        .as_array()
        .unwrap_or_else(|| panic!("flag {key} missing"))
        .iter()
        .map(|x| x.as_u64().expect("integer flag") as usize)
        .collect();
    v.try_into()
        .expect("flag length matches the dimensionality")
}

/// Compares `got` with the float64 reference; returns a report on failure.
fn compare<T: Element>(
    label: &str,
    got: &Tensor<T>,
    want: &Tensor<f64>,
    tolerance: f64,
) -> Option<String> {
    if got.shape() != want.shape() {
        return Some(format!(
            "{label}: shape {:?}, reference {:?}",
            got.shape(),
            want.shape()
        ));
    }
    let scale = want
        .data()
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-30);
    let mut max_abs = 0.0f64;
    let mut first = Vec::new();
    for (i, (&g, &w)) in got.data().iter().zip(want.data()).enumerate() {
        let diff = (g.as_f64() - w).abs();
        let diff = if diff.is_nan() { f64::INFINITY } else { diff };
        max_abs = max_abs.max(diff);
        if diff > tolerance * scale && first.len() < 5 {
            first.push(format!("[{i}] {} vs {w}", g.as_f64()));
        }
    }
    (max_abs > tolerance * scale).then(|| {
        format!(
            "{label} ({}): max abs diff {max_abs:.3e} > {tolerance:e} x max |ref| {scale:.3e}; first mismatches (got vs ref): {}",
            T::NAME,
            first.join(", ")
        )
    })
}

/// Runs `outputs` in f32 and f64 for every case and compares each named
/// output with the fixture's reference of that name.
fn check_family(
    ops: &[&str],
    f32_run: impl Fn(&str, &Value, &SafeTensors) -> Vec<(&'static str, Tensor<f32>)>,
    f64_run: impl Fn(&str, &Value, &SafeTensors) -> Vec<(&'static str, Tensor<f64>)>,
) {
    let manifest = manifest();
    let mut failures = Vec::new();
    let mut checked = 0;
    for (name, case, file) in cases(&manifest, ops) {
        for (key, got) in f32_run(&name, &case, &file) {
            checked += 1;
            failures.extend(compare(
                &format!("{name}.{key}"),
                &got,
                &tensor(&file, key),
                F32_TOLERANCE,
            ));
        }
        for (key, got) in f64_run(&name, &case, &file) {
            checked += 1;
            failures.extend(compare(
                &format!("{name}.{key}"),
                &got,
                &tensor(&file, key),
                F64_TOLERANCE,
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {checked} comparisons failed (fixtures by tests/fixtures/gen_layer_goldens.py):\n{}",
        failures.len(),
        failures.join("\n")
    );
}

// ---------------------------------------------------------------- conv

fn run_conv<T: Element>(
    _name: &str,
    case: &Value,
    file: &SafeTensors,
) -> Vec<(&'static str, Tensor<T>)> {
    let x = tensor::<T>(file, "x");
    let w = tensor::<T>(file, "weight");
    let has_bias = case["bias"].as_bool().expect("bias flag");
    let b = has_bias.then(|| tensor::<T>(file, "bias"));
    let d_out = tensor::<T>(file, "d_out");
    let op = case["op"].as_str().unwrap();
    let result = match op {
        "conv2d" | "conv_transpose2d" => {
            let p =
                conv::Conv2dParams::new(flag_usizes(case, "stride"), flag_usizes(case, "padding"))
                    .with_output_padding(flag_usizes(case, "output_padding"));
            if op == "conv2d" {
                conv::conv2d(&x, &w, b.as_ref(), &p)
                    .and_then(|out| Ok((out, conv::conv2d_backward(&x, &w, &p, &d_out)?)))
            } else {
                conv::conv_transpose2d(&x, &w, b.as_ref(), &p)
                    .and_then(|out| Ok((out, conv::conv_transpose2d_backward(&x, &w, &p, &d_out)?)))
            }
        }
        _ => {
            let p =
                conv::Conv3dParams::new(flag_usizes(case, "stride"), flag_usizes(case, "padding"))
                    .with_output_padding(flag_usizes(case, "output_padding"));
            if op == "conv3d" {
                conv::conv3d(&x, &w, b.as_ref(), &p)
                    .and_then(|out| Ok((out, conv::conv3d_backward(&x, &w, &p, &d_out)?)))
            } else {
                conv::conv_transpose3d(&x, &w, b.as_ref(), &p)
                    .and_then(|out| Ok((out, conv::conv_transpose3d_backward(&x, &w, &p, &d_out)?)))
            }
        }
    };
    let (out, (d_x, d_w, d_b)) = result.unwrap_or_else(|e| panic!("{op}: {e}"));
    let mut outputs = vec![("out", out), ("d_x", d_x), ("d_weight", d_w)];
    if has_bias {
        outputs.push(("d_bias", d_b));
    }
    outputs
}

#[test]
fn conv_matches_pytorch() {
    check_family(
        &["conv2d", "conv3d", "conv_transpose2d", "conv_transpose3d"],
        run_conv::<f32>,
        run_conv::<f64>,
    );
}

// ---------------------------------------------------------------- batch norm

fn run_batch_norm<T: Element>(
    name: &str,
    case: &Value,
    file: &SafeTensors,
) -> Vec<(&'static str, Tensor<T>)> {
    let x = tensor::<T>(file, "x");
    let weight = tensor::<T>(file, "weight");
    let bias = tensor::<T>(file, "bias");
    let running_mean = tensor::<T>(file, "running_mean");
    let running_var = tensor::<T>(file, "running_var");
    let d_out = tensor::<T>(file, "d_out");
    let eps = case["eps"].as_f64().expect("eps");
    let momentum = T::of(case["momentum"].as_f64().expect("momentum"));
    let train = case["train"].as_bool().expect("train flag");

    // The counter is the layer's business; check that the fixture's int64
    // round-trips through Params and advances once per train-mode call.
    let mut counter = Params::<T>::new();
    let before = file.get("num_batches_tracked").unwrap().to_int().unwrap();
    counter
        .add_int_buffer("bn.num_batches_tracked", before)
        .unwrap();
    if train {
        counter.increment_counter("bn.num_batches_tracked").unwrap();
    }
    let after = file
        .get("num_batches_tracked_after")
        .unwrap()
        .to_int()
        .unwrap();
    assert_eq!(
        counter.int("bn.num_batches_tracked").unwrap(),
        &after,
        "{name}: num_batches_tracked"
    );

    if train {
        let fwd = batch_norm::batch_norm_train(&x, &weight, &bias, eps)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let (d_x, d_w, d_b) =
            batch_norm::batch_norm_train_backward(&x, &weight, &fwd.mean, &fwd.inv_std, &d_out)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        // running ← (1 − momentum)·running + momentum·batch statistic (unbiased variance)
        let update = |running: &Tensor<T>, batch: &Tensor<T>| {
            Tensor::from_fn(running.shape(), |i| {
                (T::one() - momentum) * running.data()[i] + momentum * batch.data()[i]
            })
        };
        vec![
            ("running_mean_after", update(&running_mean, &fwd.mean)),
            ("running_var_after", update(&running_var, &fwd.var_unbiased)),
            ("batch_mean", fwd.mean),
            ("batch_var_unbiased", fwd.var_unbiased),
            ("out", fwd.out),
            ("d_x", d_x),
            ("d_weight", d_w),
            ("d_bias", d_b),
        ]
    } else {
        let out = batch_norm::batch_norm_eval(&x, &running_mean, &running_var, &weight, &bias, eps)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let (d_x, d_w, d_b) = batch_norm::batch_norm_eval_backward(
            &x,
            &running_mean,
            &running_var,
            &weight,
            eps,
            &d_out,
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        vec![
            ("out", out),
            ("d_x", d_x),
            ("d_weight", d_w),
            ("d_bias", d_b),
            // eval mode leaves the running statistics alone
            ("running_mean_after", running_mean),
            ("running_var_after", running_var),
        ]
    }
}

#[test]
fn batch_norm_matches_pytorch() {
    check_family(
        &["batch_norm2d", "batch_norm3d"],
        run_batch_norm::<f32>,
        run_batch_norm::<f64>,
    );
}

// ---------------------------------------------------------------- grid_sample

fn run_grid_sample<T: Element>(
    name: &str,
    case: &Value,
    file: &SafeTensors,
) -> Vec<(&'static str, Tensor<T>)> {
    assert_eq!(case["mode"], "bilinear");
    assert_eq!(case["padding_mode"], "zeros");
    let align_corners = case["align_corners"].as_bool().expect("align_corners");
    let x = tensor::<T>(file, "x");
    let grid = tensor::<T>(file, "grid");
    let d_out = tensor::<T>(file, "d_out");
    let out = grid_sample::grid_sample(&x, &grid, align_corners)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    let (d_x, d_grid) = grid_sample::grid_sample_backward(&x, &grid, align_corners, &d_out)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    let d_x_only = grid_sample::grid_sample_backward_input(x.shape(), &grid, align_corners, &d_out)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(
        d_x_only, d_x,
        "{name}: input-only backward differs from the full backward"
    );
    vec![("out", out), ("d_x", d_x), ("d_grid", d_grid)]
}

#[test]
fn grid_sample_matches_pytorch() {
    check_family(
        &["grid_sample"],
        run_grid_sample::<f32>,
        run_grid_sample::<f64>,
    );
}

// ---------------------------------------------------------------- interpolate

fn run_interpolate<T: Element>(
    name: &str,
    case: &Value,
    file: &SafeTensors,
) -> Vec<(&'static str, Tensor<T>)> {
    let x = tensor::<T>(file, "x");
    let d_out = tensor::<T>(file, "d_out");
    let (out, d_x) = if case["op"] == "upsample_nearest2x" {
        (
            interpolate::upsample_nearest2x(&x),
            interpolate::upsample_nearest2x_backward(&d_out),
        )
    } else {
        let size: [usize; 2] = flag_usizes(case, "size");
        let ac = case["align_corners"].as_bool().expect("align_corners");
        (
            interpolate::resize_bilinear(&x, size[0], size[1], ac),
            interpolate::resize_bilinear_backward(x.shape(), ac, &d_out),
        )
    };
    let out = out.unwrap_or_else(|e| panic!("{name}: {e}"));
    let d_x = d_x.unwrap_or_else(|e| panic!("{name}: {e}"));
    vec![("out", out), ("d_x", d_x)]
}

#[test]
fn interpolate_matches_pytorch() {
    check_family(
        &["upsample_nearest2x", "resize_bilinear"],
        run_interpolate::<f32>,
        run_interpolate::<f64>,
    );
}

// ---------------------------------------------------------------- Adam

#[test]
fn adam_matches_pytorch_for_ten_steps() {
    let manifest = manifest();
    let runs = manifest["adam"].as_object().expect("adam runs");
    assert!(!runs.is_empty());
    let mut failures = Vec::new();
    for (run, spec) in runs {
        let file = safetensors::read(fixture_dir().join(spec["file"].as_str().unwrap())).unwrap();
        let names: Vec<String> = spec["params"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect();
        let mut params = Params::<f32>::new();
        for n in &names {
            params
                .add_parameter(n, tensor(&file, &format!("init.{n}")))
                .unwrap();
        }
        let betas = spec["betas"].as_array().unwrap();
        let mut adam = Adam::new(AdamConfig {
            lr: spec["lr"].as_f64().unwrap(),
            beta1: betas[0].as_f64().unwrap(),
            beta2: betas[1].as_f64().unwrap(),
            eps: spec["eps"].as_f64().unwrap(),
            weight_decay: spec["weight_decay"].as_f64().unwrap(),
        })
        .unwrap();
        let steps = spec["steps"].as_u64().unwrap();
        assert_eq!(steps, 10);
        for step in 1..=steps {
            let lr = tensor::<f64>(&file, &format!("lr.{step}")).item().unwrap();
            adam.set_lr(lr).unwrap();
            let mut grads = Grads::new();
            for n in &names {
                grads
                    .insert_by_name(&params, n, tensor(&file, &format!("grad.{step}.{n}")))
                    .unwrap();
            }
            adam.step(&mut params, &grads).unwrap();
            for n in &names {
                let want = tensor::<f64>(&file, &format!("param.{step}.{n}"));
                let got = params.tensor(n).unwrap();
                let max_abs = got
                    .data()
                    .iter()
                    .zip(want.data())
                    .map(|(&g, &w)| (g as f64 - w).abs())
                    .fold(0.0, f64::max);
                if max_abs > ADAM_TOLERANCE {
                    failures.push(format!("{run} step {step} {n}: max abs diff {max_abs:.3e}"));
                }
            }
        }
        for n in &names {
            let slot = adam.slot(params.id(n).unwrap()).unwrap();
            assert_eq!(slot.step, 10);
            for (key, got) in [("exp_avg", &slot.exp_avg), ("exp_avg_sq", &slot.exp_avg_sq)] {
                let want = tensor::<f64>(&file, &format!("{key}.{n}"));
                failures.extend(compare(
                    &format!("{run} {key}.{n}"),
                    got,
                    &want,
                    ADAM_TOLERANCE,
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "Adam differs from torch.optim.Adam (fixtures by tests/fixtures/gen_layer_goldens.py):\n{}",
        failures.join("\n")
    );
}

// ---------------------------------------------------------------- safetensors interop

/// The Rust twin of the generator's `TinyNet`, registered in state_dict order.
fn tiny_net() -> Params<f32> {
    let mut p = Params::new();
    let mut init = Init::new(0);
    init.add_conv(&mut p, "conv0.0.conv", &[4, 3, 3, 3], false, false)
        .unwrap();
    add_batch_norm(&mut p, "conv0.0.bn", 4).unwrap();
    init.add_conv(&mut p, "up", &[4, 2, 3, 3, 3], true, false)
        .unwrap();
    init.add_conv(&mut p, "inner", &[2, 4, 1, 1], false, true)
        .unwrap();
    p
}

#[test]
fn reads_a_pytorch_safetensors_file_and_exports_one_torch_accepts() {
    let manifest = manifest();
    let spec = &manifest["torch_state"];
    let path = fixture_dir().join(spec["file"].as_str().unwrap());
    let file = safetensors::read(&path).unwrap();
    assert_eq!(file.metadata.get("format").map(String::as_str), Some("pt"));
    let keys = spec["keys"].as_array().unwrap();
    assert_eq!(file.tensors.len(), keys.len());
    for key in keys {
        let name = key["name"].as_str().unwrap();
        let array = file.get(name).unwrap_or_else(|| panic!("{name} missing"));
        let shape: Vec<usize> = key["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(array.shape, shape, "{name}");
        let dtype = match key["dtype"].as_str().unwrap() {
            "float32" => "f32",
            "int64" => "i64",
            other => panic!("unexpected dtype {other}"),
        };
        assert_eq!(array.dtype(), dtype, "{name}");
        let sum: f64 = match &array.data {
            ArrayData::F32(v) => v.iter().map(|&x| x as f64).sum(),
            ArrayData::I64(v) => v.iter().map(|&x| x as f64).sum(),
            _ => unreachable!(),
        };
        let want = key["sum"].as_f64().unwrap();
        assert!(
            (sum - want).abs() <= 1e-9 * want.abs().max(1.0),
            "{name}: sum {sum} vs {want}"
        );
    }

    // Strict load into a model built in Rust with the same names.
    let mut params = tiny_net();
    safetensors::load_params(&mut params, &path).unwrap();
    assert_eq!(
        params.names().collect::<Vec<_>>(),
        keys.iter()
            .map(|k| k["name"].as_str().unwrap())
            .collect::<Vec<_>>()
    );
    assert_eq!(params.counter("conv0.0.bn.num_batches_tracked").unwrap(), 1);
    assert_eq!(params.num_trainable(), 108 + 8 + 216 + 10);

    // Export with the two edits `--check-export` expects.
    let doubled = params
        .tensor("conv0.0.conv.weight")
        .unwrap()
        .map(|v| v * 2.0);
    params.set_tensor("conv0.0.conv.weight", doubled).unwrap();
    params
        .increment_counter("conv0.0.bn.num_batches_tracked")
        .unwrap();
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("lamvs_export_torch_state.safetensors");
    safetensors::save_params(&params, &out, &file.metadata).unwrap();
    let mut back = tiny_net();
    safetensors::load_params(&mut back, &out).unwrap();
    assert_eq!(back, params);
    println!(
        "exported {}; verify in torch with: python3 tests/fixtures/gen_layer_goldens.py --check-export {}",
        out.display(),
        out.display()
    );
}

// ---------------------------------------------------------------- npy interop

#[test]
fn reads_numpy_written_npy_files() {
    let manifest = manifest();
    let entries = manifest["npy"].as_object().unwrap();
    assert!(entries.len() >= 8);
    let export_dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("lamvs_npy");
    std::fs::create_dir_all(&export_dir).unwrap();
    for (name, spec) in entries {
        let path = fixture_dir().join("npy").join(format!("{name}.npy"));
        let result = npy::read(&path);
        if spec["must_fail"].as_bool().unwrap_or(false) {
            let e = result.expect_err(name).to_string();
            let expected = if spec["fortran_order"].as_bool().unwrap() {
                "fortran_order"
            } else {
                "unsupported dtype"
            };
            assert!(
                e.contains(expected) && e.contains(name.as_str()),
                "{name}: {e}"
            );
            continue;
        }
        let array = result.unwrap_or_else(|e| panic!("{e}"));
        let shape: Vec<usize> = spec["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(array.shape, shape, "{name}");
        let values = spec["values"].as_array().unwrap();
        let ok = match (&array.data, spec["descr"].as_str().unwrap()) {
            (ArrayData::F32(v), "<f4") => v
                .iter()
                .zip(values)
                .all(|(&a, b)| a == b.as_f64().unwrap() as f32),
            (ArrayData::F64(v), "<f8") => {
                v.iter().zip(values).all(|(&a, b)| a == b.as_f64().unwrap())
            }
            (ArrayData::I64(v), "<i8") => {
                v.iter().zip(values).all(|(&a, b)| a == b.as_i64().unwrap())
            }
            (ArrayData::I32(v), "<i4") => v
                .iter()
                .zip(values)
                .all(|(&a, b)| a as i64 == b.as_i64().unwrap()),
            (ArrayData::Bool(v), "|b1") => v
                .iter()
                .zip(values)
                .all(|(&a, b)| a == b.as_bool().unwrap()),
            (data, descr) => panic!("{name}: {descr} read as {data:?}"),
        };
        assert!(ok && array.len() == values.len(), "{name}: values differ");
        // And back: our writer's bytes parse to the same array. The files are
        // kept so numpy can read them (`np.load`) for a manual cross-check.
        assert_eq!(npy::parse(&npy::to_bytes(&array)).unwrap(), array, "{name}");
        npy::write(export_dir.join(format!("{name}.npy")), &array).unwrap();
    }
    let as_tensor: Tensor<f64> = npy::read_tensor(fixture_dir().join("npy/f4_3x4.npy")).unwrap();
    assert_eq!(as_tensor.shape(), &[3, 4]);
    let e = npy::read_tensor::<f32>(fixture_dir().join("npy/i8_5.npy"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("float data"), "{e}");
}
