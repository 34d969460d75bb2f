//! Winograd F(2,3) / F(4,3) against the f64 oracle, SIMD against the portable
//! twin, and thread-count determinism.

use super::winograd::{self, Variant};
use super::*;
use crate::ops::nn_test_util::random;

/// (x [B, C_in, H, W], c_out, padding)
type Case = ([usize; 4], usize, usize);

fn cases() -> Vec<Case> {
    vec![
        ([1, 8, 16, 64], 8, 1),   // whole slots
        ([2, 3, 9, 17], 5, 1),    // odd H/W, batch 2, partial channel block
        ([1, 4, 3, 5], 8, 1),     // H, W < one F(4,3) tile
        ([1, 2, 2, 2], 3, 2),     // padding 2 on a 2×2 input
        ([3, 5, 7, 33], 9, 0),    // padding 0, 3 images (slots span images)
        ([1, 16, 11, 70], 16, 2), // padding 2, width over one slot row
        ([2, 17, 6, 130], 11, 1), // > 2 slots per tile row, 17 input channels
        ([1, 1, 5, 3], 1, 1),     // one channel, W < tile
    ]
}

/// Max |a − b| / (1 + |b|).
fn rel_err(a: &[f32], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&a, &b)| (a as f64 - b).abs() / (1.0 + b.abs()))
        .fold(0.0, f64::max)
}

fn run(
    x: &Tensor<f32>,
    w: &Tensor<f32>,
    bias: Option<&[f32]>,
    relu: bool,
    pad: usize,
    variant: Variant,
    simd: bool,
) -> Vec<f32> {
    let p = Conv2dParams::uniform(1, pad);
    let g = conv_geometry("winograd", x.shape(), w.shape(), &p).unwrap();
    assert!(winograd::applies(&g));
    let mut y = vec![f32::NAN; g.batch * g.c_out * g.out_plane()];
    winograd::forward(&g, x.data(), w.data(), &mut y, bias, relu, variant, simd);
    assert!(y.iter().all(|v| v.is_finite()), "every output written");
    y
}

#[test]
fn winograd_matches_naive_with_bias_and_relu() {
    for (i, &(shape, c_out, pad)) in cases().iter().enumerate() {
        let x = random(&shape, 10 + i as u64, -1.0, 1.0);
        let w = random(&[c_out, shape[1], 3, 3], 20 + i as u64, -0.5, 0.5);
        let b = random(&[c_out], 30 + i as u64, -1.0, 1.0);
        let p = Conv2dParams::uniform(1, pad);
        let exact = naive_conv2d(&x, &w, Some(&b), &p).unwrap();
        let relu_exact: Vec<f64> = exact.data().iter().map(|v| v.max(0.0)).collect();
        let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
        for (variant, tol) in [(Variant::F2, 1e-5), (Variant::F4, 4e-5)] {
            for simd in [false, true] {
                let name =
                    format!("case {i} {shape:?} c_out {c_out} p {pad} {variant:?} simd {simd}");
                let y = run(&x32, &w32, Some(b32.data()), false, pad, variant, simd);
                let e = rel_err(&y, exact.data());
                assert!(e < tol, "{name}: error {e:.2e}");
                let y = run(&x32, &w32, Some(b32.data()), true, pad, variant, simd);
                let e = rel_err(&y, &relu_exact);
                assert!(e < tol, "{name} relu: error {e:.2e}");
                assert!(y.iter().all(|&v| v >= 0.0), "{name}: relu applied");
            }
        }
    }
}

#[test]
fn winograd_simd_matches_portable_twin() {
    for (i, &(shape, c_out, pad)) in cases().iter().enumerate() {
        let x = random(&shape, 40 + i as u64, 0.0, 2.0).cast::<f32>();
        let w = random(&[c_out, shape[1], 3, 3], 50 + i as u64, -0.5, 0.5).cast::<f32>();
        for variant in [Variant::F2, Variant::F4] {
            let fast = run(&x, &w, None, false, pad, variant, true);
            let twin = run(&x, &w, None, false, pad, variant, false);
            let scale = twin.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            for (k, (a, b)) in fast.iter().zip(&twin).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-5 * scale,
                    "case {i} {variant:?} element {k}: simd {a} vs portable {b}"
                );
            }
        }
    }
}

#[test]
fn winograd_is_independent_of_thread_count() {
    let x = random(&[2, 16, 21, 75], 60, -1.0, 1.0).cast::<f32>();
    let w = random(&[24, 16, 3, 3], 61, -0.5, 0.5).cast::<f32>();
    for variant in [Variant::F2, Variant::F4] {
        for simd in [false, true] {
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| run(&x, &w, None, false, 1, variant, simd))
            };
            let one = on(1);
            assert_eq!(one, on(3), "{variant:?} simd {simd}: 1 vs 3 threads");
            assert_eq!(one, on(2), "{variant:?} simd {simd}: 1 vs 2 threads");
        }
    }
}

/// The public entry points: forced variants and `Auto` stay within the f32
/// error bound of the oracle (whatever kernel `Auto` picks), including the
/// stride-1 input gradient that runs on the forward kernels.
#[test]
fn winograd_through_conv2d_and_backward_input() {
    let x = random(&[2, 8, 10, 37], 70, -1.0, 1.0);
    let w = random(&[16, 8, 3, 3], 71, -0.5, 0.5);
    let b = random(&[16], 72, -1.0, 1.0);
    let p = Conv2dParams::uniform(1, 1);
    let exact = naive_conv2d(&x, &w, Some(&b), &p).unwrap();
    let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
    for imp in [ConvImpl::Auto, ConvImpl::WinogradF2, ConvImpl::WinogradF4] {
        let y = conv2d_with(&x32, &w32, Some(&b32), &p, imp).unwrap();
        let e = rel_err(y.data(), exact.data());
        assert!(e < 4e-5, "{imp:?}: error {e:.2e}");
    }
    let d_out = random(exact.shape(), 73, -1.0, 1.0);
    let x3 = |t: &Tensor<f64>| {
        let s = t.shape().to_vec();
        t.clone().reshape(&[s[0], s[1], 1, s[2], s[3]]).unwrap()
    };
    let w3 = x3(&w);
    let (expected, _, _) = naive_conv3d_backward(
        &x3(&x),
        &w3,
        &Conv3dParams::new([1; 3], [0, 1, 1]),
        &x3(&d_out),
    )
    .unwrap();
    let d_x = conv2d_backward_input_with(x.shape(), &w32, &p, &d_out.cast::<f32>(), ConvImpl::Auto)
        .unwrap();
    let e = rel_err(d_x.data(), expected.data());
    assert!(e < 4e-5, "d_x error {e:.2e}");
}
