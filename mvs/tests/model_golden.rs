//! LamvsNet against the PyTorch reference (`reference/lamvs_ref.py`)
//! on the golden cases written by `reference/export_case.py`
//! (`s0_64x96_v5`: seed 0, 64×96, N' = N_t = 5, intermediates compared when
//! the case holds them, i.e. was written with `--intermediates`;
//! `s1_64x96_v3`: seed 1, N' = 3 < N_t = 5). Eval: BN running statistics, no
//! graph. Train: BN batch statistics, loss, backward, running statistics.

use crate::model_support;

use layers::safetensors;
use model_support::{max_abs_diff, rel_norm_diff, Case};
use mvs::model::{lamvs_loss, LamvsConfig, LamvsNet, Mode, Outputs};
use tensor::Tensor;

const STAGES: [&str; 3] = ["stage1", "stage2", "stage3"];

fn net(case: &Case) -> LamvsNet {
    LamvsNet::from_safetensors(case.path("weights.safetensors"), LamvsConfig::default()).unwrap()
}

/// Pixels where the reference's two largest probabilities differ by < 1e-5
/// (a WTA near-tie: the depth may legitimately differ there).
fn near_ties(prob: &Tensor) -> Vec<bool> {
    let s = prob.shape();
    let (d, plane) = (s[1], s[2] * s[3]);
    (0..s[0] * plane)
        .map(|i| {
            let (b, p) = (i / plane, i % plane);
            let mut v: Vec<f32> = (0..d)
                .map(|k| prob.data()[b * d * plane + k * plane + p])
                .collect();
            v.sort_by(|a, b| b.total_cmp(a));
            v[0] - v[1] < 1e-5
        })
        .collect()
}

/// Compares one pass's per-stage outputs; returns the number of depth pixels
/// that differ (all of them at reference near-ties).
fn compare_stages(case: &Case, tag: &str, out: &Outputs) {
    let intervals = case.npy(&format!("{tag}_intervals"));
    for (s, key) in STAGES.iter().enumerate() {
        let o = &out.stages[s];
        let name = |what: &str| format!("{tag}_{key}_{what}");
        let ref_prob = case.npy(&name("prob_volume"));
        let hyp = max_abs_diff(
            &name("hypotheses"),
            &o.hypotheses,
            &case.npy(&name("hypotheses")),
            1e-3,
        );
        assert!(hyp <= 1e-3, "{} differ by {hyp}", name("hypotheses"));
        let prob = max_abs_diff(&name("prob_volume"), o.prob_volume.value(), &ref_prob, 1e-4);
        assert!(prob <= 1e-4, "{} differ by {prob}", name("prob_volume"));
        let conf = max_abs_diff(
            &name("confidence"),
            &o.confidence,
            &case.npy(&name("confidence")),
            1e-4,
        );
        assert!(conf <= 1e-4, "{} differ by {conf}", name("confidence"));
        let ties = near_ties(&ref_prob);
        let ref_depth = case.npy(&name("depth"));
        let mut differing = 0;
        // Hypotheses agree to a few f32 ulps (the reference's bilinear
        // upsampling rounds differently), far below the bin spacing (≥ 1 mm):
        // a depth within 1e-3 is the same winning hypothesis.
        for (i, (x, y)) in o.depth.data().iter().zip(ref_depth.data()).enumerate() {
            if (x - y).abs() > 1e-3 {
                differing += 1;
                assert!(
                    ties[i],
                    "{}[{i}]: rust {x} reference {y} without a near-tie",
                    name("depth")
                );
            }
        }
        eprintln!(
            "{}: {differing} pixels differ (all at near-ties)",
            name("depth")
        );
        let iv = (o.interval - intervals.data()[s]).abs();
        assert!(
            iv <= 1e-5 * intervals.data()[s].abs(),
            "{tag} interval {s}: {} vs {}",
            o.interval,
            intervals.data()[s]
        );
    }
}

fn check_loss(case: &Case, tag: &str, out: &Outputs) -> autograd::Var<f32> {
    let loss = lamvs_loss(out, &case.targets(), [0.5, 1.0, 2.0]).unwrap();
    let got = loss.value().item().unwrap();
    let want = case.npy(&format!("{tag}_loss")).data()[0];
    let rel = ((got - want) / want).abs();
    eprintln!("{tag} loss: rust {got:.8} reference {want:.8} rel {rel:.2e}");
    assert!(rel <= 1e-5, "{tag} loss {got} vs {want}");
    loss
}

fn eval_case(name: &str) {
    let case = Case::open(name);
    let mut net = net(&case);
    let before = net.params().clone();
    let out = net
        .forward_with_intermediates(&case.inputs(), Mode::Eval)
        .unwrap();
    assert_eq!(net.params(), &before, "eval must not change any buffer");
    let inter = out.intermediates.as_ref().unwrap();
    for (s, key) in STAGES.iter().enumerate() {
        for (what, got, tol) in [
            ("features", &inter.features[s], 1e-4),
            ("cost", &inter.cost[s], 1e-4),
            ("logits", &inter.logits[s], 1e-3),
        ] {
            let file = format!("eval_{key}_{what}");
            if case.has(&file) {
                let d = max_abs_diff(&file, got, &case.npy(&file), tol);
                assert!(d <= tol, "{file} differs by {d}");
            }
        }
    }
    compare_stages(&case, "eval", &out);
    check_loss(&case, "eval", &out);
}

fn train_case(name: &str) {
    let case = Case::open(name);
    let mut net = net(&case);
    let out = net.forward(&case.inputs(), Mode::Train).unwrap();
    compare_stages(&case, "train", &out);
    let loss = check_loss(&case, "train", &out);
    loss.backward().unwrap();
    let grads = out.grads();
    // PyTorch's float32 gradients are 1-4 % off its own float64 gradients on
    // these cases (ill-conditioned BN chains), so the 1e-3 check is against
    // `grads_f64.safetensors` (tests/fixtures/golden/add_f64_grads.py) when
    // present; the float32 file is reported for information.
    let f64_file = case.path("grads_f64.safetensors");
    let strict = if f64_file.is_file() {
        f64_file
    } else {
        case.path("grads.safetensors")
    };
    let reference = safetensors::read(&strict).unwrap();
    let torch_f32 = safetensors::read(case.path("grads.safetensors")).unwrap();
    assert_eq!(
        grads.len(),
        reference.tensors.len(),
        "one gradient per parameter"
    );
    let mut worst = (0f64, String::new());
    let mut worst_f32 = 0f64;
    for (key, array) in &reference.tensors {
        let want = array.to_tensor::<f32>().unwrap();
        let got = grads
            .get_by_name(net.params(), key)
            .unwrap_or_else(|| panic!("no gradient for {key}"));
        let rel = rel_norm_diff(got, &want);
        if rel > worst.0 {
            worst = (rel, key.clone());
        }
        let f32_ref = torch_f32.get(key).unwrap().to_tensor::<f32>().unwrap();
        worst_f32 = worst_f32.max(rel_norm_diff(got, &f32_ref));
        assert!(
            rel <= F32_GRAD_TOL,
            "gradient of {key}: relative difference {rel:.3e} to {}",
            strict.display()
        );
    }
    eprintln!(
        "train grads vs {}: worst relative norm difference {:.3e} ({}); vs PyTorch float32 grads {worst_f32:.3e}",
        strict.display(),
        worst.0,
        worst.1
    );
    let bn = safetensors::read(case.path("bn_after_train.safetensors")).unwrap();
    let mut worst_bn = 0f32;
    for (key, array) in &bn.tensors {
        if key.ends_with("num_batches_tracked") {
            let want = array.to_int().unwrap().data()[0];
            assert_eq!(net.params().counter(key).unwrap(), want, "{key}");
        } else {
            let want = array.to_tensor::<f32>().unwrap();
            let got = net.params().tensor(key).unwrap();
            for (x, y) in got.data().iter().zip(want.data()) {
                let d = (x - y).abs() / y.abs().max(1.0);
                worst_bn = worst_bn.max(d);
                assert!(d <= 1e-5, "{key}: rust {x} reference {y}");
            }
        }
    }
    eprintln!("bn_after_train: worst difference {worst_bn:.3e}");
}

/// Float32 gradients of these cases are ill-conditioned: PyTorch's own
/// float32 gradients are 1-4 % off its float64 ones, and ours (s1, N' = 3)
/// up to 2.5 % (`feature.inner1.bias`) while matching PyTorch
/// float64 to 1e-10 when run in f64. The float32 bound is therefore loose;
/// the 1e-3 requirement is checked in float64 ([`train_grads_f64`]).
const F32_GRAD_TOL: f64 = 5e-2;

/// The train pass in float64 (same weights and inputs, cast) against
/// PyTorch's float64 gradients.
fn train_grads_f64(name: &str) {
    let case = Case::open(name);
    let file = case.path("grads_f64.safetensors");
    assert!(
        file.is_file(),
        "{name}: grads_f64.safetensors is missing (tests/fixtures/golden/add_f64_grads.py writes it)"
    );
    let mut net =
        LamvsNet::<f64>::from_safetensors(case.path("weights.safetensors"), LamvsConfig::default())
            .unwrap();
    let out = net
        .forward(&case.inputs().cast::<f64>(), Mode::Train)
        .unwrap();
    lamvs_loss(&out, &case.targets().cast::<f64>(), [0.5, 1.0, 2.0])
        .unwrap()
        .backward()
        .unwrap();
    let grads = out.grads();
    let reference = safetensors::read(&file).unwrap();
    let mut worst = 0f64;
    for (key, array) in &reference.tensors {
        let want = array.to_tensor::<f64>().unwrap();
        let got = grads
            .get_by_name(net.params(), key)
            .unwrap_or_else(|| panic!("no gradient for {key}"));
        let (mut num, mut den) = (0f64, 0f64);
        for (x, y) in got.data().iter().zip(want.data()) {
            num += (x - y) * (x - y);
            den += y * y;
        }
        let rel = (num / den).sqrt();
        worst = worst.max(rel);
        assert!(
            rel <= 1e-3,
            "float64 gradient of {key}: relative difference {rel:.3e}"
        );
    }
    eprintln!(
        "{name}: float64 grads vs PyTorch float64: worst relative norm difference {worst:.3e}"
    );
}

#[test]
fn golden_train_grads_float64() {
    train_grads_f64("s0_64x96_v5");
    train_grads_f64("s1_64x96_v3");
}

#[test]
fn golden_eval_five_views() {
    eval_case("s0_64x96_v5");
}

#[test]
fn golden_eval_three_views_fewer_than_trained() {
    eval_case("s1_64x96_v3");
}

#[test]
fn golden_train_five_views() {
    train_case("s0_64x96_v5");
}

#[test]
fn golden_train_three_views_fewer_than_trained() {
    train_case("s1_64x96_v3");
}
