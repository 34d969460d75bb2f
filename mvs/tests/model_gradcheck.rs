//! Finite-difference checks (f64, `autograd::gradcheck`) of the layer modules
//! and model pieces w.r.t. their input and parameters.

use autograd::gradcheck::{gradcheck, GradcheckConfig};
use autograd::Var;
use layers::modules::{BatchNorm, Conv, ConvBnRelu, ConvConfig, Mode, ParamVars};
use layers::{Init, Params};
use mvs::model::camera::RelativeProjection;
use mvs::model::cost::{pairwise_cost, CostPath};
use mvs::model::regnet::CostRegNet;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

fn random(shape: &[usize], seed: u64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(-1.0..1.0))
}

fn config() -> GradcheckConfig {
    GradcheckConfig {
        eps: 1e-6,
        atol: 1e-7,
        rtol: 1e-5,
        full_jacobian_max_numel: 64,
        directions: 6,
        seed: 7,
    }
}

/// Checks `forward(vars, x)` w.r.t. `x` and every trainable entry of `params`.
fn check_module(
    params: &Params<f64>,
    x: Tensor<f64>,
    forward: impl Fn(&mut ParamVars<f64>, &Var<f64>) -> layers::Result<Var<f64>>,
) {
    let ids: Vec<_> = params.trainable_ids().map(|(id, _, _)| id).collect();
    let mut inputs = vec![x];
    inputs.extend(params.trainable_ids().map(|(_, _, t)| t.clone()));
    let report = gradcheck(
        |v| {
            let mut vars = ParamVars::constants(params);
            for (&id, var) in ids.iter().zip(&v[1..]) {
                vars.replace(id, var.clone()).unwrap();
            }
            forward(&mut vars, &v[0]).map_err(|e| autograd::AutogradError::Gradcheck {
                message: e.to_string(),
            })
        },
        &inputs,
        &config(),
    )
    .unwrap();
    assert!(report.passed(), "{report}");
}

#[test]
fn conv_modules_gradcheck() {
    let mut init = Init::new(1);
    let mut p = Params::<f64>::new();
    let mut conv = |prefix: &str, config: ConvConfig| {
        Conv::new(&mut p, &mut init, prefix, config.stride(2).padding(1)).unwrap()
    };
    let c2 = conv("a", ConvConfig::conv2d(2, 3, 3));
    let c3 = conv("b", ConvConfig::conv3d(2, 2, 3).bias(false));
    let t3 = conv(
        "c",
        ConvConfig::conv_transpose3d(2, 2, 3)
            .output_padding(1)
            .bias(false),
    );
    let t2 = conv("d", ConvConfig::conv_transpose2d(2, 3, 3).output_padding(1));
    // nn.ConvTranspose2d keeps (C_in, C_out, k, k) and its init's fan_in is C_out·k².
    assert_eq!(p.tensor("d.weight").unwrap().shape(), &[2, 3, 3, 3]);
    let bound = 1.0 / (3.0f64 * 9.0).sqrt();
    assert!(p
        .tensor("d.weight")
        .unwrap()
        .data()
        .iter()
        .all(|w| w.abs() <= bound));
    check_module(&p, random(&[1, 2, 5, 6], 2), |v, x| c2.forward(v, x));
    check_module(&p, random(&[1, 2, 4, 5, 3], 3), |v, x| c3.forward(v, x));
    check_module(&p, random(&[1, 2, 2, 3, 2], 4), |v, x| t3.forward(v, x));
    // (n − 1)·2 − 2 + 3 + 1 = 2n: [3, 4] → [6, 8].
    let y = t2
        .forward(
            &ParamVars::constants(&p),
            &Var::constant(random(&[2, 2, 3, 4], 5)),
        )
        .unwrap();
    assert_eq!(y.shape(), &[2, 3, 6, 8]);
    check_module(&p, random(&[2, 2, 3, 4], 5), |v, x| t2.forward(v, x));
}

#[test]
fn batch_norm_train_gradcheck_and_running_update() {
    let mut p = Params::<f64>::new();
    let bn = BatchNorm::new(&mut p, "bn", 3).unwrap();
    p.set_tensor("bn.weight", random(&[3], 5)).unwrap();
    p.set_tensor("bn.bias", random(&[3], 6)).unwrap();
    let x = random(&[2, 3, 2, 3, 2], 7);
    check_module(&p, x.clone(), |v, x| bn.forward(v, x, Mode::Train));
    // Running update: (1 − 0.1)·old + 0.1·batch, unbiased variance, counter + 1.
    let mut vars = ParamVars::constants(&p);
    bn.forward(&mut vars, &Var::constant(x.clone()), Mode::Train)
        .unwrap();
    vars.store_buffers(&mut p).unwrap();
    let per_channel = |c: usize| -> Vec<f64> {
        (0..x.numel())
            .filter(|i| (i / 12) % 3 == c)
            .map(|i| x.data()[i])
            .collect()
    };
    for c in 0..3 {
        let v = per_channel(c);
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1.0);
        assert!((p.tensor("bn.running_mean").unwrap().data()[c] - 0.1 * mean).abs() < 1e-12);
        assert!((p.tensor("bn.running_var").unwrap().data()[c] - (0.9 + 0.1 * var)).abs() < 1e-12);
    }
    assert_eq!(p.counter("bn.num_batches_tracked").unwrap(), 1);
}

#[test]
fn dbr_block_gradcheck() {
    let mut p = Params::<f64>::new();
    let dbr3d = ConvConfig::conv_transpose3d(3, 2, 3)
        .stride(2)
        .padding(1)
        .output_padding(1)
        .bias(false);
    let block = ConvBnRelu::new(&mut p, &mut Init::new(3), "up", dbr3d).unwrap();
    p.set_tensor(
        "up.bn.bias",
        Tensor::from_vec(&[2], vec![0.3, -0.2]).unwrap(),
    )
    .unwrap();
    check_module(&p, random(&[2, 3, 2, 2, 3], 8), |v, x| {
        block.forward(v, x, Mode::Train)
    });
}

#[test]
fn cost_regnet_gradcheck_at_the_deepest_size() {
    // D = h = w = 8: the bottleneck is 1×1×1, as at stage 3 (D = 8).
    let mut p = Params::<f64>::new();
    let reg = CostRegNet::new(&mut p, &mut Init::new(4), 0, 2).unwrap();
    let x = random(&[2, 2, 8, 8, 16], 9);
    // Input and a few parameters (a full check of all would be slow).
    let picked: Vec<_> = p
        .trainable_ids()
        .filter(|(_, n, _)| {
            n.contains("conv0.conv")
                || n.contains("conv5.conv")
                || n.contains("conv7.bn.bias")
                || n.contains("conv4.bn.weight")
        })
        .map(|(id, _, t)| (id, t.clone()))
        .collect();
    let mut inputs = vec![x];
    inputs.extend(picked.iter().map(|(_, t)| t.clone()));
    let report = gradcheck(
        |v| {
            let mut vars = ParamVars::constants(&p);
            for ((id, _), var) in picked.iter().zip(&v[1..]) {
                vars.replace(*id, var.clone()).unwrap();
            }
            reg.forward(&mut vars, &v[0], Mode::Train).map_err(|e| {
                autograd::AutogradError::Gradcheck {
                    message: e.to_string(),
                }
            })
        },
        &inputs,
        // Train-mode BN over few values per channel makes the loss strongly
        // curved: a smaller step keeps the central difference's O(ε²) term
        // below the tolerance (at ε = 1e-5 it is 4 %, at 1e-7 below 1e-7).
        &GradcheckConfig {
            eps: 1e-7,
            ..config()
        },
    )
    .unwrap();
    assert!(report.passed(), "{report}");
}

#[test]
fn pairwise_cost_gradcheck_wrt_features() {
    let mut p = Params::<f64>::new();
    let g = ConvConfig::conv3d(2, 1, 3).padding(1).bias(false);
    let g = Conv::new(&mut p, &mut Init::new(5), "g", g).unwrap();
    // A small sub-pixel shift keeps sample points off pixel borders.
    let pose = RelativeProjection {
        rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        trans: [0.37, -0.21, 0.0],
    };
    let hyp = Tensor::from_fn(&[1, 2, 4, 5], |i| 1.0 + 0.5 * (i / 20) as f64);
    for path in [CostPath::Fused, CostPath::Composed] {
        let report = gradcheck(
            |v| {
                let vars = ParamVars::constants(&p);
                pairwise_cost(&g, &vars, &v[0], &v[1], &[pose], &hyp, path).map_err(|e| {
                    autograd::AutogradError::Gradcheck {
                        message: e.to_string(),
                    }
                })
            },
            &[random(&[1, 2, 4, 5], 10), random(&[1, 2, 4, 5], 11)],
            &config(),
        )
        .unwrap();
        assert!(report.passed(), "{path:?}: {report}");
    }
}
