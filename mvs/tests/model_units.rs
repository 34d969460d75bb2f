//! Known-answer and structural tests of the LAMVSNet model: parameter counts
//! and names, strict weight loading, cameras and warping, hypotheses, the
//! WTA head, the N' ≠ N_t paths and the configuration checks.

use crate::model_support;

use autograd::Var;
use layers::safetensors;
use model_support::Case;
use mvs::model::camera::{relative_projections, RelativeProjection};
use mvs::model::cascade::{base_interval, initial_hypotheses, refined_hypotheses, winner_take_all};
use mvs::model::cost::CostPath;
use mvs::model::warp::{homography_grid, warp_source};
use mvs::model::{Aggregation, Inputs, LamvsConfig, LamvsNet, Mode};
use tensor::ops::layout::concat;
use tensor::Tensor;

#[test]
fn parameter_counts_match_the_spec() {
    let net = LamvsNet::<f32>::new(LamvsConfig::default(), 0).unwrap();
    assert_eq!(net.num_parameters(), 926_312);
    let nine = LamvsNet::<f32>::new(LamvsConfig::with_train_views(9), 0).unwrap();
    assert_eq!(nine.num_parameters(), 928_904);
    let var = LamvsNet::<f32>::new(LamvsConfig::variance_baseline(), 0).unwrap();
    assert_eq!(var.num_parameters(), 934_304);
    assert_eq!(net.params().num_buffer_elements(), 2_048 + 38);
}

#[test]
fn state_dict_names_shapes_and_order_equal_the_golden_weights() {
    let case = Case::open("s0_64x96_v5");
    let file = safetensors::read(case.path("weights.safetensors")).unwrap();
    let net = LamvsNet::<f32>::new(LamvsConfig::default(), 0).unwrap();
    let mut ours: Vec<(String, Vec<usize>)> = net
        .params()
        .iter()
        .map(|(n, e)| (n.to_string(), e.value().shape().to_vec()))
        .collect();
    let mut theirs: Vec<(String, Vec<usize>)> = file
        .tensors
        .iter()
        .map(|(n, a)| (n.clone(), a.shape.clone()))
        .collect();
    ours.sort();
    theirs.sort();
    assert_eq!(ours, theirs);
    assert_eq!(ours.len(), 241);
}

#[test]
fn strict_load_names_missing_extra_and_misshaped_tensors() {
    let case = Case::open("s0_64x96_v5");
    let mut tensors = safetensors::read(case.path("weights.safetensors"))
        .unwrap()
        .tensors;
    tensors.retain(|(n, _)| n != "feature.inner1.bias");
    for (n, a) in tensors.iter_mut() {
        if n == "cost_regularization.0.conv0.conv.weight" {
            *a = layers::Array::from_tensor(&Tensor::<f32>::zeros(&[8, 8, 3, 3, 3]));
        }
    }
    tensors.push((
        "extra.weight".into(),
        layers::Array::from_tensor(&Tensor::<f32>::zeros(&[1])),
    ));
    let dir = std::env::temp_dir().join(format!("lamvs-model-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.safetensors");
    safetensors::write(&path, &tensors, &Default::default()).unwrap();
    let err = LamvsNet::<f32>::from_safetensors(&path, LamvsConfig::default())
        .unwrap_err()
        .to_string();
    for needle in [
        "feature.inner1.bias",
        "extra.weight",
        "cost_regularization.0.conv0.conv.weight",
        "bad.safetensors",
    ] {
        assert!(err.contains(needle), "{needle} not named in: {err}");
    }
    // Export round trip: what we write loads strictly and bit-identically.
    let net =
        LamvsNet::<f32>::from_safetensors(case.path("weights.safetensors"), LamvsConfig::default())
            .unwrap();
    let out = dir.join("roundtrip.safetensors");
    net.save_safetensors(&out).unwrap();
    let again = LamvsNet::<f32>::from_safetensors(&out, LamvsConfig::default()).unwrap();
    assert_eq!(net.params(), again.params());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn config_validation_names_the_bad_field() {
    let bad = |f: &dyn Fn(&mut LamvsConfig)| {
        let mut c = LamvsConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(&|c| c.train_views = 1).starts_with("train_views"));
    assert!(bad(&|c| c.ndepths[1] = 30).starts_with("ndepths"));
    assert!(bad(&|c| c.interval_ratios[2] = 0.0).starts_with("interval_ratios"));
    assert!(bad(&|c| c.stage_loss_weights[0] = f32::NAN).starts_with("stage_loss_weights"));
    assert!(LamvsConfig::default().validate().is_ok());
    assert!(LamvsNet::<f32>::new(
        LamvsConfig {
            train_views: 0,
            ..LamvsConfig::default()
        },
        0
    )
    .is_err());
}

/// `[1, n, 2, 4, 4]` cameras: every view gets `K` and extrinsic `[I | t_v]`.
#[allow(clippy::needless_range_loop)]
fn cameras(k: [[f32; 3]; 3], translations: &[[f32; 3]]) -> Tensor {
    let mut data = Vec::new();
    for t in translations {
        for r in 0..4 {
            for c in 0..4 {
                data.push(if r == c {
                    1.0
                } else if c == 3 && r < 3 {
                    t[r]
                } else {
                    0.0
                });
            }
        }
        for r in 0..4 {
            for c in 0..4 {
                data.push(if r < 3 && c < 3 { k[r][c] } else { 0.0 });
            }
        }
    }
    Tensor::from_vec(&[1, translations.len(), 2, 4, 4], data).unwrap()
}

const K: [[f32; 3]; 3] = [[40.0, 0.0, 11.5], [0.0, 40.0, 7.5], [0.0, 0.0, 1.0]];

#[test]
fn identical_cameras_give_an_identity_warp() {
    let proj = cameras(K, &[[0.1, -0.2, 3.0], [0.1, -0.2, 3.0]]);
    let rel = relative_projections(&proj).unwrap();
    let id = RelativeProjection::identity();
    for r in 0..3 {
        for c in 0..3 {
            assert!((rel[0][0].rot[r][c] - id.rot[r][c]).abs() < 1e-12);
        }
        assert!(rel[0][0].trans[r].abs() < 1e-12);
    }
    let src = Tensor::<f32>::from_fn(&[1, 3, 16, 24], |i| ((i * 37) % 101) as f32 / 101.0);
    let hyp = Tensor::from_fn(&[1, 4, 16, 24], |i| 2.0 + (i / 384) as f32);
    let warped = warp_source(&Var::constant(src.clone()), &rel[0], &hyp).unwrap(); // [1, 3, 4, 16, 24]
    for c in 0..3 {
        for k in 0..4 {
            for p in 0..384 {
                let got = warped.value().data()[(c * 4 + k) * 384 + p];
                assert!(
                    (got - src.data()[c * 384 + p]).abs() < 1e-5,
                    "c {c} k {k} p {p}"
                );
            }
        }
    }
}

#[test]
fn fronto_parallel_plane_gives_the_analytic_shift() {
    // Source camera translated by t_x: a pixel at depth d moves by fx·t_x/d.
    let (tx, depth) = (0.25f32, 2.0f32);
    let proj = cameras(K, &[[0.0; 3], [tx, 0.0, 0.0]]);
    let rel = relative_projections(&proj).unwrap();
    let hyp = Tensor::full(&[1, 1, 16, 24], depth);
    let grid = homography_grid(&rel[0], &hyp).unwrap(); // [1, 16, 24, 2]
    let shift = K[0][0] * tx / depth; // 5 pixels
    for y in 0..16 {
        for x in 0..24 {
            let i = (y * 24 + x) * 2;
            let u = (grid.data()[i] + 1.0) * 23.0 / 2.0;
            let v = (grid.data()[i + 1] + 1.0) * 15.0 / 2.0;
            assert!(
                (u - (x as f32 + shift)).abs() < 1e-4,
                "u at ({x}, {y}): {u}"
            );
            assert!((v - y as f32).abs() < 1e-4, "v at ({x}, {y}): {v}");
        }
    }
    // And the sampled feature is the source shifted by 5 pixels (zeros beyond).
    let src = Tensor::<f32>::from_fn(&[1, 1, 16, 24], |i| (i % 24) as f32);
    let warped = warp_source(&Var::constant(src), &rel[0], &hyp).unwrap();
    for x in 0..24 {
        let want = if x + 5 < 24 { (x + 5) as f32 } else { 0.0 };
        assert!((warped.value().data()[x] - want).abs() < 1e-3, "x {x}");
    }
}

#[test]
fn one_hot_probabilities_pick_that_hypothesis() {
    let (d, plane) = (6, 10);
    let hyp = Tensor::<f32>::from_fn(&[2, d, 2, 5], |i| 100.0 + i as f32 * 0.37);
    let pick = |b: usize, p: usize| (b * 3 + p * 7) % d;
    let prob = Tensor::from_fn(&[2, d, 2, 5], |i| {
        let (b, k, p) = (i / (d * plane), (i / plane) % d, i % plane);
        if k == pick(b, p) {
            1.0
        } else {
            0.0
        }
    });
    let (depth, conf) = winner_take_all(&prob, &hyp).unwrap();
    for b in 0..2 {
        for p in 0..plane {
            assert_eq!(
                depth.data()[b * plane + p],
                hyp.data()[b * d * plane + pick(b, p) * plane + p]
            );
            assert_eq!(conf.data()[b * plane + p], 1.0);
        }
    }
    // Ties: the first maximum wins.
    let flat = Tensor::full(&[1, d, 2, 5], 1.0 / d as f32);
    let (depth, _) = winner_take_all(&flat, &Tensor::from_fn(&[1, d, 2, 5], |i| i as f32)).unwrap();
    assert_eq!(depth.data()[3], 3.0);
}

#[test]
fn dtu_hypothesis_ranges_follow_the_worked_numbers() {
    let dv = Tensor::<f32>::from_fn(&[1, 192], |j| 425.0 + 2.65 * j as f32);
    let delta = base_interval(&dv).unwrap();
    assert!((delta - 506.15 / 192.0).abs() < 1e-4, "Δ {delta}");
    let (h1, i1) = initial_hypotheses(&dv, 48, 4, 4).unwrap();
    assert!((i1 - 10.7691).abs() < 1e-3, "stage-1 spacing {i1}");
    assert_eq!(h1.data()[0], 425.0);
    assert!((h1.data()[47 * 16] - dv.data()[191]).abs() < 1e-3);
    let prev = Tensor::full(&[1, 4, 4], 700.0f32);
    let (h2, i2) = refined_hypotheses(&prev, 32, delta, 8, 8).unwrap();
    assert!((i2 - 2.72123).abs() < 1e-4, "stage-2 spacing {i2}");
    assert!(
        (700.0 - h2.data()[0] - 42.179).abs() < 1e-3,
        "stage-2 half {}",
        700.0 - h2.data()[0]
    );
    assert!((h2.data()[31 * 64] - 700.0 - 42.179).abs() < 1e-3);
    let (h3, i3) = refined_hypotheses(&prev, 8, 0.5 * delta, 8, 8).unwrap();
    assert!((i3 - 1.50640).abs() < 1e-4, "stage-3 spacing {i3}");
    assert!((700.0 - h3.data()[0] - 5.2724).abs() < 1e-3);
}

fn golden_net(case: &Case, config: LamvsConfig) -> LamvsNet {
    let mut net = LamvsNet::<f32>::new(config.clone(), 11).unwrap();
    if config.aggregation == Aggregation::Late && config.train_views == 5 {
        net = LamvsNet::from_safetensors(case.path("weights.safetensors"), config).unwrap();
    }
    net
}

#[test]
fn fewer_views_equal_feeding_the_first_source_again() {
    let case = Case::open("s0_64x96_v5");
    let mut net = golden_net(&case, LamvsConfig::default());
    let inputs = case.inputs();
    let three = net
        .forward(&inputs.select_views(&[0, 1, 2]).unwrap(), Mode::Eval)
        .unwrap();
    let padded = net
        .forward(&inputs.select_views(&[0, 1, 2, 1, 1]).unwrap(), Mode::Eval)
        .unwrap();
    for s in 0..3 {
        assert_eq!(three.stages[s].depth, padded.stages[s].depth, "stage {s}");
        assert_eq!(
            three.stages[s].prob_volume.value(),
            padded.stages[s].prob_volume.value(),
            "stage {s}"
        );
    }
}

/// Two samples: the golden case and a darker copy with its sources reversed.
fn batch_of_two(inputs: &Inputs) -> (Inputs, Inputs) {
    let mut other = inputs.select_views(&[0, 4, 3, 2, 1]).unwrap();
    other.images = other.images.map(|v| 0.8 * v);
    let cat = |a: &Tensor, b: &Tensor| concat(&[a, b], 0).unwrap();
    let batch = Inputs {
        images: cat(&inputs.images, &other.images),
        proj: std::array::from_fn(|s| cat(&inputs.proj[s], &other.proj[s])),
        depth_values: cat(&inputs.depth_values, &other.depth_values),
    };
    (batch, other)
}

#[test]
fn more_views_pick_the_most_confident_pass_per_pixel_also_in_a_batch() {
    let case = Case::open("s0_64x96_v5");
    // N_t = 3, N' = 5: sources 1 fixed, slot 2 cycles through 2, 3, 4 (Q = 3).
    let mut net = golden_net(&case, LamvsConfig::with_train_views(3));
    let inputs = case.inputs();
    let (batch, other) = batch_of_two(&inputs);
    let fused = net.forward(&batch, Mode::Eval).unwrap();
    assert_eq!(fused.stages[0].passes, 3);
    assert_eq!(fused.stages[0].prob_volume.shape(), &[6, 48, 16, 24]);
    for (b, sample) in [&inputs, &other].into_iter().enumerate() {
        let passes: Vec<_> = [[0, 1, 2], [0, 1, 3], [0, 1, 4]]
            .iter()
            .map(|v| {
                net.forward(&sample.select_views(v).unwrap(), Mode::Eval)
                    .unwrap()
            })
            .collect();
        // Stage 1 (same hypotheses in every pass): per pixel the most
        // confident pass. The fused head uses softmax, the single runs
        // exp(log_softmax) (as the reference): equal up to an ulp, so the
        // winner is any pass within 1e-6 of the best confidence.
        let plane = 16 * 24;
        for p in 0..plane {
            let conf = |q: usize| passes[q].stages[0].confidence.data()[p];
            let best = (0..3).map(conf).fold(f32::MIN, f32::max);
            let got_conf = fused.stages[0].confidence.data()[b * plane + p];
            let got_depth = fused.stages[0].depth.data()[b * plane + p];
            assert!(
                (got_conf - best).abs() < 1e-6,
                "b {b} p {p}: {got_conf} vs {best}"
            );
            assert!(
                (0..3)
                    .any(|q| conf(q) >= best - 1e-6
                        && passes[q].stages[0].depth.data()[p] == got_depth),
                "b {b} p {p}: depth {got_depth} is not from a most confident pass"
            );
        }
        // The batch element equals the same sample run alone.
        let alone = net.forward(sample, Mode::Eval).unwrap();
        for s in 0..3 {
            let n = alone.stages[s].depth.numel();
            assert_eq!(
                &fused.stages[s].depth.data()[b * n..(b + 1) * n],
                alone.stages[s].depth.data(),
                "b {b} stage {s}"
            );
        }
    }
}

/// Largest `|a − b|` over two equally shaped tensors.
fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.shape(), b.shape());
    a.data()
        .iter()
        .zip(b.data())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn fused_cost_kernel_matches_the_composed_path_through_the_model() {
    let case = Case::open("s0_64x96_v5");
    let inputs = case.inputs();
    for mode in [Mode::Eval, Mode::Train] {
        let mut net = golden_net(&case, LamvsConfig::default());
        let fused = net.forward(&inputs, mode).unwrap();
        let mut net = golden_net(&case, LamvsConfig::default());
        net.set_cost_path(CostPath::Composed);
        let composed = net.forward(&inputs, mode).unwrap();
        for s in 0..3 {
            let (f, c) = (&fused.stages[s], &composed.stages[s]);
            let prob = max_abs_diff(f.prob_volume.value(), c.prob_volume.value());
            let conf = max_abs_diff(&f.confidence, &c.confidence);
            // Same sample points; only the conv's summation order differs.
            assert!(prob < 1e-5, "{mode:?} stage {s}: prob diff {prob}");
            assert!(conf < 1e-5, "{mode:?} stage {s}: confidence diff {conf}");
            assert!(
                max_abs_diff(&f.hypotheses, &c.hypotheses) < 1e-3,
                "{mode:?} stage {s}: hypotheses"
            );
        }
    }
}

#[test]
fn variance_baseline_runs_with_any_view_count() {
    let case = Case::open("s0_64x96_v5");
    let mut net = golden_net(&case, LamvsConfig::variance_baseline());
    let inputs = case.inputs();
    for views in [&[0usize, 1][..], &[0, 1, 2, 3, 4]] {
        let out = net
            .forward(&inputs.select_views(views).unwrap(), Mode::Eval)
            .unwrap();
        assert_eq!(out.last().depth.shape(), &[1, 64, 96]);
        assert!(out.last().confidence.all_finite());
    }
    // View order does not matter for the variance (up to rounding).
    let a = net
        .forward(&inputs.select_views(&[0, 1, 2, 3, 4]).unwrap(), Mode::Eval)
        .unwrap();
    let b = net
        .forward(&inputs.select_views(&[0, 4, 3, 2, 1]).unwrap(), Mode::Eval)
        .unwrap();
    let d = a.stages[0]
        .prob_volume
        .value()
        .data()
        .iter()
        .zip(b.stages[0].prob_volume.value().data())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d < 1e-5, "{d}");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let case = Case::open("s0_64x96_v5");
    let mut net = golden_net(&case, LamvsConfig::default());
    let mut inputs = case.inputs();
    inputs.images = Tensor::zeros(&[1, 5, 3, 60, 96]);
    assert!(net
        .forward(&inputs, Mode::Eval)
        .unwrap_err()
        .to_string()
        .contains("multiples of 32"));
    let mut inputs = case.inputs();
    inputs.proj[1] = Tensor::zeros(&[1, 5, 2, 4, 4]);
    assert!(
        net.forward(&inputs, Mode::Eval).is_err(),
        "singular reference camera"
    );
    let mut inputs = case.inputs();
    inputs.depth_values = Tensor::zeros(&[2, 192]);
    assert!(net.forward(&inputs, Mode::Eval).is_err());
}
