use super::*;
use crate::ops::nn_test_util::{assert_close, check_gradient, random};

fn t(shape: &[usize], data: &[f64]) -> Tensor<f64> {
    Tensor::from_vec(shape, data.to_vec()).unwrap()
}

#[test]
fn conv2d_hand_computed() {
    // x = 1..9 as 3×3, w = [[1, 0], [0, 1]] (diagonal sum), bias 0.5.
    let x = t(&[1, 1, 3, 3], &[1., 2., 3., 4., 5., 6., 7., 8., 9.]);
    let w = t(&[1, 1, 2, 2], &[1., 0., 0., 1.]);
    let b = t(&[1], &[0.5]);
    let y = conv2d(&x, &w, Some(&b), &Conv2dParams::uniform(1, 0)).unwrap();
    assert_eq!(y.shape(), &[1, 1, 2, 2]);
    assert_eq!(y.data(), &[6.5, 8.5, 12.5, 14.5]);
    // stride 2, padding 1: output 2×2 taps x[-1..0]×[-1..0] etc.
    let y = conv2d(&x, &w, None, &Conv2dParams::uniform(2, 1)).unwrap();
    assert_eq!(y.shape(), &[1, 1, 2, 2]);
    // (0,0): w00·x[-1,-1] + w11·x[0,0] = 1; (0,1): x[0,2] = 3; (1,0): 7; (1,1): x[1,1] + x[2,2] = 14
    assert_eq!(y.data(), &[1., 3., 7., 14.]);
}

#[test]
fn conv_transpose2d_hand_computed() {
    // y[z] = Σ_j x[j]·w[z − 2j] with x = [1, 2], w = [1, 10, 100].
    let x = t(&[1, 1, 1, 2], &[1., 2.]);
    let w = t(&[1, 1, 1, 3], &[1., 10., 100.]);
    let y = conv_transpose2d(&x, &w, None, &Conv2dParams::new([1, 2], [0, 0])).unwrap();
    assert_eq!(y.shape(), &[1, 1, 1, 5]);
    assert_eq!(y.data(), &[1., 10., 102., 20., 200.]);
    // padding 1 crops one on each side, output_padding 1 adds one at the end.
    let p = Conv2dParams::new([1, 2], [0, 1]).with_output_padding([0, 1]);
    let y = conv_transpose2d(&x, &w, Some(&t(&[1], &[1.0])), &p).unwrap();
    assert_eq!(y.data(), &[11., 103., 21., 201.]);
}

#[test]
fn conv3d_transpose_doubles_with_k3_s2_p1_op1() {
    let x = random(&[1, 2, 3, 4, 5], 1, -1.0, 1.0);
    let w = random(&[2, 3, 3, 3, 3], 2, -1.0, 1.0);
    let p = Conv3dParams::uniform(2, 1).with_output_padding([1; 3]);
    let y = conv_transpose3d(&x, &w, None, &p).unwrap();
    assert_eq!(y.shape(), &[1, 3, 6, 8, 10]);
}

/// One sweep case: (x shape, kernel, stride, padding, output_padding).
type Case = ([usize; 5], [usize; 3], [usize; 3], [usize; 3], [usize; 3]);

fn sweep_cases() -> Vec<(Case, usize)> {
    let mut cases = Vec::new();
    let shapes = [[2, 3, 5, 7, 6], [2, 1, 3, 5, 11], [1, 2, 4, 3, 7]];
    let kernels = [[3, 3, 3], [1, 2, 3], [2, 1, 1]];
    for (si, &shape) in shapes.iter().enumerate() {
        for (ki, &kernel) in kernels.iter().enumerate() {
            for stride in [1, 2] {
                for pad in [0, 1, 2] {
                    let padding = [pad.min(kernel[0]), pad, pad.min(kernel[2])];
                    let op = if stride == 2 { [1, 0, 1] } else { [0; 3] };
                    let c_out = [1, 2, 5][(si + ki + pad) % 3];
                    cases.push(((shape, kernel, [stride; 3], padding, op), c_out));
                }
            }
        }
    }
    cases
}

#[test]
fn conv3d_matches_naive_forward_and_backward() {
    let mut checked = 0;
    for (i, ((shape, kernel, stride, padding, _), c_out)) in sweep_cases().into_iter().enumerate() {
        let p = Conv3dParams::new(stride, padding);
        let x = random(&shape, 10 + i as u64, -1.0, 1.0);
        let w_shape = [c_out, shape[1], kernel[0], kernel[1], kernel[2]];
        let w = random(&w_shape, 20 + i as u64, -1.0, 1.0);
        let b = random(&[c_out], 30 + i as u64, -1.0, 1.0);
        let Ok(expected) = naive_conv3d(&x, &w, Some(&b), &p) else {
            assert!(conv3d(&x, &w, Some(&b), &p).is_err());
            continue;
        };
        let y = conv3d(&x, &w, Some(&b), &p).unwrap();
        assert_close(&format!("conv3d case {i}"), &y, &expected, 1e-12);
        let d_out = random(y.shape(), 40 + i as u64, -1.0, 1.0);
        let (dx, dw, db) = conv3d_backward(&x, &w, &p, &d_out).unwrap();
        let (ex, ew, eb) = naive_conv3d_backward(&x, &w, &p, &d_out).unwrap();
        assert_close(&format!("conv3d d_x case {i}"), &dx, &ex, 1e-12);
        assert_close(&format!("conv3d d_w case {i}"), &dw, &ew, 1e-12);
        assert_close(&format!("conv3d d_b case {i}"), &db, &eb, 1e-12);
        checked += 1;
    }
    assert!(checked > 30, "only {checked} cases ran");
}

#[test]
fn conv_transpose3d_matches_naive_forward_and_backward() {
    let mut checked = 0;
    for (i, ((shape, kernel, stride, padding, op), c_out)) in sweep_cases().into_iter().enumerate()
    {
        let p = Conv3dParams::new(stride, padding).with_output_padding(op);
        let x = random(&shape, 50 + i as u64, -1.0, 1.0);
        let w_shape = [shape[1], c_out, kernel[0], kernel[1], kernel[2]];
        let w = random(&w_shape, 60 + i as u64, -1.0, 1.0);
        let b = random(&[c_out], 70 + i as u64, -1.0, 1.0);
        let Ok(expected) = naive_conv_transpose3d(&x, &w, Some(&b), &p) else {
            assert!(conv_transpose3d(&x, &w, Some(&b), &p).is_err());
            continue;
        };
        let y = conv_transpose3d(&x, &w, Some(&b), &p).unwrap();
        assert_close(&format!("conv_transpose3d case {i}"), &y, &expected, 1e-12);
        let d_out = random(y.shape(), 80 + i as u64, -1.0, 1.0);
        let (dx, dw, db) = conv_transpose3d_backward(&x, &w, &p, &d_out).unwrap();
        let (ex, ew, eb) = naive_conv_transpose3d_backward(&x, &w, &p, &d_out).unwrap();
        assert_close(&format!("conv_transpose3d d_x case {i}"), &dx, &ex, 1e-12);
        assert_close(&format!("conv_transpose3d d_w case {i}"), &dw, &ew, 1e-12);
        assert_close(&format!("conv_transpose3d d_b case {i}"), &db, &eb, 1e-12);
        checked += 1;
    }
    assert!(checked > 30, "only {checked} cases ran");
}

#[test]
fn conv2d_and_transpose2d_match_naive() {
    for (i, (c_in, c_out, h, w, k, s, pad)) in [
        (3, 8, 9, 11, 3, 1, 1),
        (2, 1, 7, 5, 5, 2, 2),
        (1, 2, 6, 13, 3, 2, 0),
        (4, 3, 5, 5, 1, 1, 0),
    ]
    .into_iter()
    .enumerate()
    {
        let p = Conv2dParams::uniform(s, pad);
        let x = random(&[2, c_in, h, w], 90 + i as u64, -1.0, 1.0);
        let wt = random(&[c_out, c_in, k, k], 100 + i as u64, -1.0, 1.0);
        let y = conv2d(&x, &wt, None, &p).unwrap();
        assert_close(
            "conv2d",
            &y,
            &naive_conv2d(&x, &wt, None, &p).unwrap(),
            1e-12,
        );
        let pt = p.with_output_padding([s - 1; 2]);
        let wt_t = random(&[c_in, c_out, k, k], 110 + i as u64, -1.0, 1.0);
        let y = conv_transpose2d(&x, &wt_t, None, &pt).unwrap();
        let expected = naive_conv_transpose2d(&x, &wt_t, None, &pt).unwrap();
        assert_close("conv_transpose2d", &y, &expected, 1e-12);
    }
}

/// Several tiles per plane (rows_per_tile < H_out) and f32 against the f64 oracle.
#[test]
fn conv3d_f32_multi_tile_matches_naive_f64() {
    let x = random(&[1, 8, 3, 40, 70], 7, -1.0, 1.0);
    let w = random(&[16, 8, 3, 3, 3], 8, -0.2, 0.2);
    for p in [Conv3dParams::uniform(1, 1), Conv3dParams::uniform(2, 1)] {
        let expected = naive_conv3d(&x, &w, None, &p).unwrap();
        let y = conv3d(&x.cast::<f32>(), &w.cast::<f32>(), None, &p).unwrap();
        assert_close("conv3d f32", &y.cast::<f64>(), &expected, 1e-5);
        let d_out = random(expected.shape(), 9, -1.0, 1.0);
        let (ex, ew, _) = naive_conv3d_backward(&x, &w, &p, &d_out).unwrap();
        let (dx, dw, _) = conv3d_backward(&x, &w, &p, &d_out).unwrap();
        assert_close("conv3d d_x multi-tile", &dx, &ex, 1e-12);
        assert_close("conv3d d_w multi-tile", &dw, &ew, 1e-12);
    }
}

#[test]
fn conv3d_gradients_match_finite_differences() {
    // GEMM path (c_out 3) and direct path (c_out 1), stride 2, odd sizes, batch 2.
    for (c_out, stride) in [(3, 2), (1, 1), (2, 2)] {
        let p = Conv3dParams::new([stride, 1, stride], [1, 0, 1]);
        let x = random(&[2, 2, 3, 4, 5], 1, -1.0, 1.0);
        let w = random(&[c_out, 2, 3, 2, 3], 2, -1.0, 1.0);
        let b = random(&[c_out], 3, -1.0, 1.0);
        let y = conv3d(&x, &w, Some(&b), &p).unwrap();
        let r = random(y.shape(), 4, -1.0, 1.0);
        let (dx, dw, db) = conv3d_backward(&x, &w, &p, &r).unwrap();
        check_gradient("conv3d d_x", &x, &dx, &r, |x| {
            conv3d(x, &w, Some(&b), &p).unwrap()
        });
        check_gradient("conv3d d_w", &w, &dw, &r, |w| {
            conv3d(&x, w, Some(&b), &p).unwrap()
        });
        check_gradient("conv3d d_b", &b, &db, &r, |b| {
            conv3d(&x, &w, Some(b), &p).unwrap()
        });
    }
}

#[test]
fn conv_transpose_gradients_match_finite_differences() {
    let p = Conv3dParams::uniform(2, 1).with_output_padding([1, 0, 1]);
    let x = random(&[2, 3, 2, 3, 3], 5, -1.0, 1.0);
    let w = random(&[3, 2, 3, 3, 3], 6, -1.0, 1.0);
    let b = random(&[2], 7, -1.0, 1.0);
    let y = conv_transpose3d(&x, &w, Some(&b), &p).unwrap();
    let r = random(y.shape(), 8, -1.0, 1.0);
    let (dx, dw, db) = conv_transpose3d_backward(&x, &w, &p, &r).unwrap();
    check_gradient("conv_transpose3d d_x", &x, &dx, &r, |x| {
        conv_transpose3d(x, &w, Some(&b), &p).unwrap()
    });
    check_gradient("conv_transpose3d d_w", &w, &dw, &r, |w| {
        conv_transpose3d(&x, w, Some(&b), &p).unwrap()
    });
    check_gradient("conv_transpose3d d_b", &b, &db, &r, |b| {
        conv_transpose3d(&x, &w, Some(b), &p).unwrap()
    });

    let p2 = Conv2dParams::uniform(2, 1).with_output_padding([1, 1]);
    let x = random(&[2, 2, 3, 4], 9, -1.0, 1.0);
    let w = random(&[2, 3, 3, 3], 10, -1.0, 1.0);
    let y = conv_transpose2d(&x, &w, None, &p2).unwrap();
    let r = random(y.shape(), 11, -1.0, 1.0);
    let (dx, dw, _) = conv_transpose2d_backward(&x, &w, &p2, &r).unwrap();
    check_gradient("conv_transpose2d d_x", &x, &dx, &r, |x| {
        conv_transpose2d(x, &w, None, &p2).unwrap()
    });
    check_gradient("conv_transpose2d d_w", &w, &dw, &r, |w| {
        conv_transpose2d(&x, w, None, &p2).unwrap()
    });

    let x = random(&[2, 3, 5, 4], 12, -1.0, 1.0);
    let w = random(&[4, 3, 3, 2], 13, -1.0, 1.0);
    let p = Conv2dParams::new([2, 1], [1, 1]);
    let y = conv2d(&x, &w, None, &p).unwrap();
    let r = random(y.shape(), 14, -1.0, 1.0);
    let (dx, dw, _) = conv2d_backward(&x, &w, &p, &r).unwrap();
    check_gradient("conv2d d_x", &x, &dx, &r, |x| {
        conv2d(x, &w, None, &p).unwrap()
    });
    check_gradient("conv2d d_w", &w, &dw, &r, |w| {
        conv2d(&x, w, None, &p).unwrap()
    });
}

#[test]
fn bad_arguments_are_errors() {
    let x = Tensor::<f32>::zeros(&[1, 2, 4, 4]);
    let w = Tensor::<f32>::zeros(&[3, 2, 3, 3]);
    let p = Conv2dParams::uniform(1, 0);
    // wrong ranks
    assert!(conv2d(&Tensor::<f32>::zeros(&[2, 4, 4]), &w, None, &p).is_err());
    assert!(conv2d(&x, &Tensor::<f32>::zeros(&[3, 2, 3]), None, &p).is_err());
    assert!(conv3d(&x, &w, None, &Conv3dParams::uniform(1, 0)).is_err());
    // channel mismatch
    assert!(conv2d(&x, &Tensor::zeros(&[3, 1, 3, 3]), None, &p).is_err());
    assert!(conv_transpose2d(&x, &w, None, &p).is_err());
    // zero stride
    assert!(conv2d(&x, &w, None, &Conv2dParams::uniform(0, 0)).is_err());
    // output < 1
    assert!(conv2d(&x, &Tensor::zeros(&[3, 2, 5, 5]), None, &p).is_err());
    let tw = Tensor::<f32>::zeros(&[2, 3, 1, 1]);
    assert!(conv_transpose2d(
        &Tensor::zeros(&[1, 2, 1, 1]),
        &tw,
        None,
        &Conv2dParams::uniform(1, 1)
    )
    .is_err());
    // output padding on a plain conv, or not smaller than the stride
    assert!(conv2d(&x, &w, None, &p.with_output_padding([1, 0])).is_err());
    assert!(conv_transpose2d(
        &x,
        &tw,
        None,
        &Conv2dParams::uniform(2, 0).with_output_padding([2, 0])
    )
    .is_err());
    // bias and d_out shapes
    assert!(conv2d(&x, &w, Some(&Tensor::zeros(&[2])), &p).is_err());
    assert!(conv2d_backward(&x, &w, &p, &Tensor::zeros(&[1, 3, 3, 3])).is_err());
    assert!(conv_transpose2d_backward(&x, &tw, &p, &Tensor::zeros(&[1, 3, 3, 3])).is_err());
    // empty axes
    assert!(conv2d(
        &Tensor::zeros(&[1, 2, 0, 4]),
        &w,
        None,
        &Conv2dParams::uniform(1, 2)
    )
    .is_err());
    assert!(conv2d(&x, &Tensor::zeros(&[0, 2, 3, 3]), None, &p).is_err());
}

/// (x [B, C, D, H, W], c_out, kernel, stride, padding)
type SimdCase = ([usize; 5], usize, [usize; 3], [usize; 3], [usize; 3]);
/// (x [B, C_in, D, H, W], c_out, kernel, padding), stride 1
type AdjointCase = ([usize; 5], usize, [usize; 3], [usize; 3]);

/// The AVX-512 direct kernel (`simd.rs`, taken for f32 with c_out ≥ 8 on a CPU
/// with AVX-512F) against the f64 oracle and against its portable twin: 2-D and
/// 3-D, partial channel blocks (12, 19), widths below, at and across the
/// 16-lane vector and the 48-column tile (1, 5, 16, 17, 33, 50, 70), strides 1
/// and 2 (also only along one axis), padding 0–2, kernels 1, 3, 5 and
/// non-cubic, batch 2 (tiles that span rows and images).
#[test]
fn simd_forward_matches_naive_and_portable() {
    #[cfg(target_arch = "x86_64")]
    if !super::simd::available() {
        eprintln!("no AVX-512F: Auto runs the portable path; the comparison still runs");
    }
    // (x [B, C, D, H, W], c_out, kernel, stride, padding)
    let cases: Vec<SimdCase> = vec![
        ([1, 3, 1, 9, 17], 8, [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        ([2, 8, 1, 7, 50], 16, [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        ([1, 4, 1, 11, 33], 12, [1, 5, 5], [1, 2, 2], [0, 2, 2]),
        ([2, 5, 1, 6, 70], 19, [1, 3, 3], [1, 1, 2], [0, 0, 1]),
        ([1, 2, 1, 5, 1], 8, [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        ([2, 3, 1, 4, 5], 8, [1, 3, 3], [1, 2, 1], [0, 1, 0]),
        ([1, 6, 1, 8, 16], 32, [1, 1, 1], [1, 1, 1], [0, 0, 0]),
        ([1, 16, 1, 13, 48], 8, [1, 3, 3], [1, 1, 1], [0, 2, 2]),
        ([2, 4, 5, 6, 20], 8, [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        ([1, 8, 5, 7, 21], 16, [3, 3, 3], [2, 2, 2], [1, 1, 1]),
        ([1, 3, 4, 5, 10], 9, [3, 1, 3], [1, 1, 2], [1, 0, 1]),
        ([2, 2, 3, 3, 17], 24, [2, 3, 1], [1, 1, 1], [0, 1, 0]),
    ];
    for (i, &(shape, c_out, kernel, stride, padding)) in cases.iter().enumerate() {
        let x = random(&shape, 200 + i as u64, -1.0, 1.0);
        let w = random(
            &[c_out, shape[1], kernel[0], kernel[1], kernel[2]],
            300 + i as u64,
            -0.5,
            0.5,
        );
        let b = random(&[c_out], 400 + i as u64, -1.0, 1.0);
        let p = Conv3dParams::new(stride, padding);
        let expected = naive_conv3d(&x, &w, Some(&b), &p).unwrap();
        let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
        // Direct: the direct kernel (Auto may pick Winograd, tested in winograd_tests.rs)
        let fast = conv3d_with(&x32, &w32, Some(&b32), &p, ConvImpl::Direct).unwrap();
        let twin = conv3d_with(&x32, &w32, Some(&b32), &p, ConvImpl::Portable).unwrap();
        let name =
            format!("case {i} {shape:?} c_out {c_out} k {kernel:?} s {stride:?} p {padding:?}");
        assert_close(
            &format!("simd vs f64, {name}"),
            &fast.cast::<f64>(),
            &expected,
            1e-5,
        );
        assert_close(&format!("simd vs portable, {name}"), &fast, &twin, 1e-5);
        // the kernel itself (Auto may legitimately match the portable GEMM
        // bitwise: both are FMA chains in (ci, tap) order when k ≤ GEMM's k-block)
        #[cfg(target_arch = "x86_64")]
        if super::simd::available() {
            let g = conv_geometry("simd", x32.shape(), w32.shape(), &p).unwrap();
            let mut direct = vec![f32::NAN; fast.data().len()];
            super::simd::forward_f32(&g, x32.data(), w32.data(), &mut direct, &Epilogue::none());
            let direct = Tensor::from_vec(fast.shape(), direct).unwrap();
            let expected_nb = naive_conv3d(&x, &w, None, &p).unwrap();
            let name = format!("simd kernel vs f64, {name}");
            assert_close(&name, &direct.cast::<f64>(), &expected_nb, 1e-5);
        }
        if shape[2] == 1 && kernel[0] == 1 && stride[0] == 1 && padding[0] == 0 {
            // the same case through the 2-D entry point
            let sq = |t: &Tensor<f32>| {
                let s = t.shape();
                t.clone().reshape(&[s[0], s[1], s[3], s[4]]).unwrap()
            };
            let p2 = Conv2dParams::new([stride[1], stride[2]], [padding[1], padding[2]]);
            let y2 = conv2d_with(&sq(&x32), &sq(&w32), Some(&b32), &p2, ConvImpl::Direct).unwrap();
            assert_eq!(y2.data(), fast.data(), "conv2d vs conv3d, {name}");
        }
    }
}

/// Stride-1 input gradients and transposed convs with ≥ 8 input channels run
/// on the SIMD forward kernel with the flipped, channel-swapped weight: against
/// the f64 oracle and the portable twin (odd widths, padding 0–2, non-cubic
/// kernels, partial channel blocks).
#[test]
fn simd_adjoint_matches_naive_and_portable() {
    // (x [B, C_in, D, H, W], c_out, kernel, padding); stride 1
    let cases: Vec<AdjointCase> = vec![
        ([1, 8, 1, 9, 17], 8, [1, 3, 3], [0, 1, 1]),
        ([2, 12, 1, 7, 50], 16, [1, 3, 3], [0, 0, 1]),
        ([1, 19, 1, 11, 33], 4, [1, 5, 5], [0, 2, 2]),
        ([2, 8, 4, 6, 20], 8, [3, 3, 3], [1, 1, 1]),
        ([1, 16, 3, 5, 9], 32, [3, 1, 3], [1, 0, 2]),
        ([1, 9, 2, 4, 5], 3, [2, 3, 1], [0, 1, 0]),
    ];
    let mut differ = 0;
    for (i, &(shape, c_out, kernel, padding)) in cases.iter().enumerate() {
        let p = Conv3dParams::new([1; 3], padding);
        let x = random(&shape, 500 + i as u64, -1.0, 1.0);
        let w = random(
            &[c_out, shape[1], kernel[0], kernel[1], kernel[2]],
            600 + i as u64,
            -0.5,
            0.5,
        );
        let y_shape = naive_conv3d(&x, &w, None, &p).unwrap().shape().to_vec();
        let d_out = random(&y_shape, 700 + i as u64, -1.0, 1.0);
        let (expected, _, _) = naive_conv3d_backward(&x, &w, &p, &d_out).unwrap();
        let (w32, d32) = (w.cast::<f32>(), d_out.cast::<f32>());
        let fast = conv3d_backward_input_with(&shape, &w32, &p, &d32, ConvImpl::Auto).unwrap();
        let twin = conv3d_backward_input_with(&shape, &w32, &p, &d32, ConvImpl::Portable).unwrap();
        let name = format!("case {i} {shape:?} c_out {c_out} k {kernel:?} p {padding:?}");
        assert_close(
            &format!("simd d_x vs f64, {name}"),
            &fast.cast::<f64>(),
            &expected,
            1e-5,
        );
        assert_close(&format!("simd d_x vs portable, {name}"), &fast, &twin, 1e-5);
        differ += usize::from(fast.data() != twin.data());
        // the transposed conv with the same weight memory is the same adjoint
        let wt = w32.clone();
        let yt = conv_transpose3d(&d32, &wt, None, &p).unwrap();
        assert_eq!(yt.data(), fast.data(), "conv_transpose3d vs d_x, {name}");
        let expected_t = naive_conv_transpose3d(&d_out, &w, None, &p).unwrap();
        assert_close(
            &format!("simd transpose vs f64, {name}"),
            &yt.cast::<f64>(),
            &expected_t,
            1e-5,
        );
    }
    #[cfg(target_arch = "x86_64")]
    if super::simd::available() {
        assert!(
            differ > cases.len() / 2,
            "Auto matched Portable bitwise in {} of {} cases",
            cases.len() - differ,
            cases.len()
        );
    }
}

/// (x [B, C_in, D, H, W], c_out, kernel, stride, padding, output_padding)
type BackwardCase = (
    [usize; 5],
    usize,
    [usize; 3],
    [usize; 3],
    [usize; 3],
    [usize; 3],
);

/// Shapes for the direct backward kernels (`simd_backward.rs`): 2-D and 3-D,
/// strides 1 and 2 (also on one axis only), padding 0–2, kernels 1–5 and
/// non-cubic, odd sizes, batch 2, partial channel blocks (12, 19), widths
/// below, at and across the 16-lane vector.
fn backward_cases() -> Vec<BackwardCase> {
    vec![
        (
            [1, 8, 4, 7, 9],
            16,
            [3, 3, 3],
            [2, 2, 2],
            [1, 1, 1],
            [1, 0, 1],
        ),
        (
            [2, 8, 5, 6, 20],
            12,
            [3, 3, 3],
            [2, 2, 2],
            [1, 1, 1],
            [0, 1, 1],
        ),
        (
            [1, 16, 3, 5, 33],
            8,
            [3, 3, 3],
            [1, 2, 2],
            [1, 1, 1],
            [0, 1, 0],
        ),
        (
            [2, 3, 1, 11, 17],
            8,
            [1, 5, 5],
            [1, 2, 2],
            [0, 2, 2],
            [0, 1, 1],
        ),
        (
            [1, 19, 1, 9, 50],
            8,
            [1, 3, 3],
            [1, 2, 2],
            [0, 0, 0],
            [0, 1, 1],
        ),
        (
            [1, 8, 1, 6, 5],
            19,
            [1, 3, 3],
            [1, 1, 2],
            [0, 1, 1],
            [0, 0, 1],
        ),
        (
            [2, 9, 3, 4, 16],
            8,
            [2, 3, 1],
            [2, 1, 2],
            [0, 1, 0],
            [1, 0, 1],
        ),
        (
            [1, 8, 3, 4, 7],
            8,
            [3, 1, 3],
            [1, 1, 1],
            [1, 0, 2],
            [0, 0, 0],
        ),
        (
            [2, 4, 2, 5, 1],
            8,
            [1, 3, 3],
            [1, 1, 1],
            [0, 1, 1],
            [0, 0, 0],
        ),
        (
            [1, 12, 3, 6, 18],
            8,
            [3, 3, 3],
            [3, 2, 2],
            [1, 1, 1],
            [2, 1, 0],
        ),
    ]
}

/// Runs `f` on a fresh pool of `threads` threads.
fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// Strided input gradients and stride-2 transposed convs (the phase
/// decomposition on the direct kernel) and the direct weight gradient, plain
/// and transposed, against the f64 oracle and the portable twin; bit-identical
/// on 1, 2 and 3 threads.
#[test]
fn simd_backward_matches_naive_and_portable() {
    let (mut differ, mut compared) = (0, 0);
    let cases = backward_cases();
    for (i, &(shape, c_out, kernel, stride, padding, op)) in cases.iter().enumerate() {
        let p = Conv3dParams::new(stride, padding);
        let x = random(&shape, 800 + i as u64, -1.0, 1.0);
        let w = random(
            &[c_out, shape[1], kernel[0], kernel[1], kernel[2]],
            900 + i as u64,
            -0.5,
            0.5,
        );
        let y_shape = naive_conv3d(&x, &w, None, &p).unwrap().shape().to_vec();
        let d_out = random(&y_shape, 1000 + i as u64, -1.0, 1.0);
        let (ex, ew, eb) = naive_conv3d_backward(&x, &w, &p, &d_out).unwrap();
        let (x32, w32, d32) = (x.cast::<f32>(), w.cast::<f32>(), d_out.cast::<f32>());
        let name =
            format!("case {i} {shape:?} c_out {c_out} k {kernel:?} s {stride:?} p {padding:?}");
        let run = |threads, imp| {
            on_threads(threads, || {
                let dx = conv3d_backward_input_with(&shape, &w32, &p, &d32, imp).unwrap();
                let (dw, db) =
                    conv3d_backward_weight_with(&x32, w32.shape(), &p, &d32, imp).unwrap();
                (dx, dw, db)
            })
        };
        let (dx, dw, db) = run(2, ConvImpl::Auto);
        let (tx, tw, _) = run(2, ConvImpl::Portable);
        assert_close(&format!("d_x vs f64, {name}"), &dx.cast::<f64>(), &ex, 1e-5);
        assert_close(&format!("d_w vs f64, {name}"), &dw.cast::<f64>(), &ew, 1e-4);
        assert_close(&format!("d_b vs f64, {name}"), &db.cast::<f64>(), &eb, 1e-5);
        assert_close(&format!("d_x vs portable, {name}"), &dx, &tx, 1e-5);
        assert_close(&format!("d_w vs portable, {name}"), &dw, &tw, 1e-4);
        // d_x leaves the GEMM path only where the direct kernel pays on this CPU
        #[cfg(target_arch = "x86_64")]
        let g = conv_geometry("simd", &shape, w32.shape(), &p).unwrap();
        #[cfg(target_arch = "x86_64")]
        if super::kernels::direct_adjoint_pays(&g) {
            compared += 1;
            differ += usize::from(dx.data() != tx.data());
        }
        compared += 1;
        differ += usize::from(dw.data() != tw.data());
        // the kernels themselves, whatever the dispatch picks
        #[cfg(target_arch = "x86_64")]
        if super::simd::available() {
            let dw_k = super::simd_backward::weight_grad_f32(&g, x32.data(), d32.data());
            let dw_k = Tensor::from_vec(w32.shape(), dw_k).unwrap();
            assert_close(
                &format!("d_w kernel vs f64, {name}"),
                &dw_k.cast::<f64>(),
                &ew,
                1e-4,
            );
            if super::simd_backward::strided_adjoint_supported(&g) {
                let mut dx_k = vec![0.0f32; x32.data().len()];
                super::simd_backward::adjoint_strided_f32(&g, d32.data(), w32.data(), &mut dx_k);
                let dx_k = Tensor::from_vec(&shape, dx_k).unwrap();
                assert_close(
                    &format!("d_x kernel vs f64, {name}"),
                    &dx_k.cast::<f64>(),
                    &ex,
                    1e-5,
                );
            }
        }
        for threads in [1, 3] {
            let (dx_t, dw_t, _) = run(threads, ConvImpl::Auto);
            assert_eq!(dx_t.data(), dx.data(), "d_x on {threads} threads, {name}");
            assert_eq!(dw_t.data(), dw.data(), "d_w on {threads} threads, {name}");
        }

        // the transposed conv with x as its input: forward (= the adjoint
        // above, with output padding) and weight gradient
        let pt = p.with_output_padding(std::array::from_fn(|a| op[a].min(stride[a] - 1)));
        let wt = random(
            &[shape[1], c_out, kernel[0], kernel[1], kernel[2]],
            1100 + i as u64,
            -0.5,
            0.5,
        );
        let bt = random(&[c_out], 1200 + i as u64, -1.0, 1.0);
        let Ok(yt_expected) = naive_conv_transpose3d(&x, &wt, Some(&bt), &pt) else {
            continue;
        };
        let (wt32, bt32) = (wt.cast::<f32>(), bt.cast::<f32>());
        let yt = conv_transpose3d_with(&x32, &wt32, Some(&bt32), &pt, ConvImpl::Auto).unwrap();
        let yt_twin =
            conv_transpose3d_with(&x32, &wt32, Some(&bt32), &pt, ConvImpl::Portable).unwrap();
        assert_close(
            &format!("transpose vs f64, {name}"),
            &yt.cast::<f64>(),
            &yt_expected,
            1e-5,
        );
        assert_close(
            &format!("transpose vs portable, {name}"),
            &yt,
            &yt_twin,
            1e-5,
        );
        let dyt = random(yt.shape(), 1300 + i as u64, -1.0, 1.0);
        let (_, ewt, _) = naive_conv_transpose3d_backward(&x, &wt, &pt, &dyt).unwrap();
        let dyt32 = dyt.cast::<f32>();
        let (dwt, _) =
            conv_transpose3d_backward_weight_with(&x32, wt.shape(), &pt, &dyt32, ConvImpl::Auto)
                .unwrap();
        assert_close(
            &format!("transpose d_w vs f64, {name}"),
            &dwt.cast::<f64>(),
            &ewt,
            1e-4,
        );
        let dwt_1 = on_threads(1, || {
            conv_transpose3d_backward_weight_with(&x32, wt.shape(), &pt, &dyt32, ConvImpl::Auto)
                .unwrap()
        });
        assert_eq!(
            dwt_1.0.data(),
            dwt.data(),
            "transpose d_w on 1 thread, {name}"
        );
    }
    #[cfg(target_arch = "x86_64")]
    if super::simd::available() {
        assert!(
            2 * differ > compared,
            "Auto matched Portable bitwise in {} of {compared} results",
            compared - differ,
        );
    }
}

/// The AVX2 + FMA twins (`avx2.rs`), forced on this CPU: the forward block
/// equals the AVX-512 one bit for bit (same FMA chain per output); the
/// strided adjoint and the weight gradient on AVX2 match the f64 oracle.
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_kernels_match_naive_and_avx512() {
    use super::simd::Isa;
    if !super::avx2::available() {
        eprintln!("no AVX2 + FMA: nothing to compare");
        return;
    }
    let avx512 = std::is_x86_feature_detected!("avx512f");
    for (i, &(shape, c_out, kernel, stride, padding, _)) in backward_cases().iter().enumerate() {
        let p = Conv3dParams::new(stride, padding);
        let x = random(&shape, 1400 + i as u64, -1.0, 1.0);
        let w = random(
            &[c_out, shape[1], kernel[0], kernel[1], kernel[2]],
            1500 + i as u64,
            -0.5,
            0.5,
        );
        let y = naive_conv3d(&x, &w, None, &p).unwrap();
        let d_out = random(y.shape(), 1600 + i as u64, -1.0, 1.0);
        let (ex, ew, _) = naive_conv3d_backward(&x, &w, &p, &d_out).unwrap();
        let (x32, w32, d32) = (x.cast::<f32>(), w.cast::<f32>(), d_out.cast::<f32>());
        let name =
            format!("case {i} {shape:?} c_out {c_out} k {kernel:?} s {stride:?} p {padding:?}");
        let g = conv_geometry("avx2", &shape, w32.shape(), &p).unwrap();

        // the forward with the bias + ReLU epilogue, against relu(naive + bias)
        let bias = random(&[c_out], 1700 + i as u64, -0.5, 0.5);
        let b32 = bias.cast::<f32>();
        let ep = Epilogue {
            bias: Some(b32.data()),
            relu: true,
        };
        let y_ep = relu_of(naive_conv3d(&x, &w, Some(&bias), &p).unwrap());
        let mut fwd = vec![f32::NAN; y.data().len()];
        super::simd::forward_f32_on(&g, x32.data(), w32.data(), &mut fwd, &ep, Isa::Avx2);
        let fwd = Tensor::from_vec(y.shape(), fwd).unwrap();
        assert_close(
            &format!("avx2 forward + epilogue vs f64, {name}"),
            &fwd.cast::<f64>(),
            &y_ep,
            1e-5,
        );
        if avx512 {
            let mut wide = vec![f32::NAN; y.data().len()];
            super::simd::forward_f32_on(&g, x32.data(), w32.data(), &mut wide, &ep, Isa::Avx512);
            assert_eq!(fwd.data(), &wide[..], "avx2 vs avx512 forward, {name}");
        }

        let dw = super::simd_backward::weight_grad_f32_on(&g, x32.data(), d32.data(), Isa::Avx2);
        let dw = Tensor::from_vec(w32.shape(), dw).unwrap();
        assert_close(
            &format!("avx2 d_w vs f64, {name}"),
            &dw.cast::<f64>(),
            &ew,
            1e-4,
        );
        let dw_1 = on_threads(1, || {
            super::simd_backward::weight_grad_f32_on(&g, x32.data(), d32.data(), Isa::Avx2)
        });
        assert_eq!(&dw_1[..], dw.data(), "avx2 d_w on 1 thread, {name}");

        if g.c_in >= super::simd::MIN_C_OUT && super::simd_backward::strided_adjoint_supported(&g) {
            let mut dx = vec![0.0f32; x32.data().len()];
            super::simd_backward::adjoint_strided_f32_on(
                &g,
                d32.data(),
                w32.data(),
                &mut dx,
                Isa::Avx2,
            );
            let dx = Tensor::from_vec(&shape, dx).unwrap();
            assert_close(
                &format!("avx2 d_x vs f64, {name}"),
                &dx.cast::<f64>(),
                &ex,
                1e-5,
            );
        }
    }
}

/// `max(naive + bias, 0)`: the oracle of a fused convolution.
fn relu_of<T: Element>(y: Tensor<T>) -> Tensor<T> {
    y.map(|v| v.max(T::zero()))
}

/// Fused conv (bias + ReLU epilogue) on every kernel family against the naive
/// conv followed by ReLU: f64 on the portable path, f32 on the AVX-512 kernel
/// (8+ output channels), the GEMM path and the 1–2-channel direct kernel.
#[test]
fn fused_conv_matches_naive_plus_bias_plus_relu() {
    // (x shape, c_out, kernel, stride, padding)
    let cases: [([usize; 5], usize, usize, usize, usize); 6] = [
        ([1, 4, 4, 9, 13], 8, 3, 1, 1),   // AVX-512 direct (f32), GEMM
        ([1, 3, 3, 10, 17], 16, 3, 2, 1), // strided, two register blocks
        ([2, 5, 4, 6, 7], 2, 3, 1, 1),    // 1–2-channel direct kernel
        ([1, 6, 3, 5, 9], 1, 3, 2, 0),    // direct, strided
        ([1, 4, 3, 7, 6], 12, 1, 1, 0),   // 1×1: plain GEMM
        ([1, 2, 2, 4, 5], 5, 2, 1, 1),    // even kernel, c_out 5
    ];
    for (i, (shape, c_out, k, s, pad)) in cases.into_iter().enumerate() {
        let seed = 400 + 10 * i as u64;
        let p = Conv3dParams::uniform(s, pad);
        let x = random(&shape, seed, -1.0, 1.0);
        let w = random(&[c_out, shape[1], k, k, k], seed + 1, -1.0, 1.0);
        let b = random(&[c_out], seed + 2, -1.0, 1.0);
        let want = relu_of(naive_conv3d(&x, &w, Some(&b), &p).unwrap());
        assert!(want.data().contains(&0.0) && want.data().iter().any(|&v| v > 0.0));
        for relu in [false, true] {
            let ep = Epilogue {
                bias: Some(b.data()),
                relu,
            };
            let want = if relu {
                want.clone()
            } else {
                naive_conv3d(&x, &w, Some(&b), &p).unwrap()
            };
            for imp in [ConvImpl::Auto, ConvImpl::Portable] {
                let got = conv3d_fused_with(&x, &w, ep, &p, imp).unwrap();
                assert_close(
                    &format!("case {i} relu {relu} {imp:?} f64"),
                    &got,
                    &want,
                    1e-12,
                );
                let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
                let ep32 = Epilogue {
                    bias: Some(b32.data()),
                    relu,
                };
                let got = conv3d_fused_with(&x32, &w32, ep32, &p, imp).unwrap();
                assert_close(
                    &format!("case {i} relu {relu} {imp:?} f32"),
                    &got.cast(),
                    &want,
                    1e-5,
                );
            }
        }
        // relu without a bias
        let ep = Epilogue {
            bias: None,
            relu: true,
        };
        let got = conv3d_fused(&x, &w, ep, &p).unwrap();
        assert_close(
            "relu only",
            &got,
            &relu_of(naive_conv3d(&x, &w, None, &p).unwrap()),
            1e-12,
        );
    }
    // 2-D, both kernel families
    let x = random(&[1, 3, 11, 14], 500, -1.0, 1.0);
    let w = random(&[8, 3, 3, 3], 501, -1.0, 1.0);
    let b = random(&[8], 502, -1.0, 1.0);
    let p = Conv2dParams::uniform(2, 1);
    let want = relu_of(naive_conv2d(&x, &w, Some(&b), &p).unwrap());
    let ep = Epilogue {
        bias: Some(b.data()),
        relu: true,
    };
    assert_close(
        "conv2d fused",
        &conv2d_fused(&x, &w, ep, &p).unwrap(),
        &want,
        1e-12,
    );
    let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
    let ep32 = Epilogue {
        bias: Some(b32.data()),
        relu: true,
    };
    for imp in [ConvImpl::Auto, ConvImpl::Portable] {
        let got = conv2d_fused_with(&x32, &w32, ep32, &p, imp).unwrap();
        assert_close("conv2d fused f32", &got.cast(), &want, 1e-5);
    }
}

/// Fused transposed convs (stride 2 on the col2im path, stride 1 on the
/// AVX-512 adjoint kernel, 1–2 output channels on the direct scatter).
#[test]
fn fused_conv_transpose_matches_naive_plus_bias_plus_relu() {
    // (x shape, c_out, stride, padding, output_padding)
    let cases: [([usize; 5], usize, usize, usize, usize); 4] = [
        ([1, 16, 2, 3, 4], 8, 2, 1, 1),
        ([1, 4, 3, 4, 5], 8, 1, 1, 0),
        ([2, 8, 3, 4, 5], 2, 1, 1, 0),
        ([1, 3, 2, 3, 3], 1, 2, 1, 1),
    ];
    for (i, (shape, c_out, s, pad, op)) in cases.into_iter().enumerate() {
        let seed = 600 + 10 * i as u64;
        let p = Conv3dParams::uniform(s, pad).with_output_padding([op; 3]);
        let x = random(&shape, seed, -1.0, 1.0);
        let w = random(&[shape[1], c_out, 3, 3, 3], seed + 1, -1.0, 1.0);
        let b = random(&[c_out], seed + 2, -1.0, 1.0);
        let want = relu_of(naive_conv_transpose3d(&x, &w, Some(&b), &p).unwrap());
        assert!(want.data().contains(&0.0) && want.data().iter().any(|&v| v > 0.0));
        let ep = Epilogue {
            bias: Some(b.data()),
            relu: true,
        };
        for imp in [ConvImpl::Auto, ConvImpl::Portable] {
            let got = conv_transpose3d_fused_with(&x, &w, ep, &p, imp).unwrap();
            assert_close(
                &format!("transposed case {i} {imp:?} f64"),
                &got,
                &want,
                1e-12,
            );
            let (x32, w32, b32) = (x.cast::<f32>(), w.cast::<f32>(), b.cast::<f32>());
            let ep32 = Epilogue {
                bias: Some(b32.data()),
                relu: true,
            };
            let got = conv_transpose3d_fused_with(&x32, &w32, ep32, &p, imp).unwrap();
            assert_close(
                &format!("transposed case {i} {imp:?} f32"),
                &got.cast(),
                &want,
                1e-5,
            );
        }
    }
    let x = random(&[1, 4, 5, 6], 700, -1.0, 1.0);
    let w = random(&[4, 3, 3, 3], 701, -1.0, 1.0);
    let b = random(&[3], 702, -1.0, 1.0);
    let p = Conv2dParams::uniform(2, 1).with_output_padding([1; 2]);
    let want = relu_of(naive_conv_transpose2d(&x, &w, Some(&b), &p).unwrap());
    let ep = Epilogue {
        bias: Some(b.data()),
        relu: true,
    };
    assert_close(
        "transposed 2-D",
        &conv_transpose2d_fused(&x, &w, ep, &p).unwrap(),
        &want,
        1e-12,
    );
}

#[test]
fn fused_conv_rejects_a_bias_of_the_wrong_length() {
    let x = random(&[1, 2, 4, 4, 4], 800, -1.0, 1.0);
    let w = random(&[3, 2, 3, 3, 3], 801, -1.0, 1.0);
    let b = [0.5f64; 2];
    let ep = Epilogue {
        bias: Some(&b[..]),
        relu: true,
    };
    let err = conv3d_fused(&x, &w, ep, &Conv3dParams::uniform(1, 1))
        .unwrap_err()
        .to_string();
    assert!(err.contains("bias"), "{err}");
    let wt = random(&[2, 3, 3, 3, 3], 802, -1.0, 1.0);
    let b = [0.5f64; 2];
    let ep = Epilogue {
        bias: Some(&b[..]),
        relu: false,
    };
    assert!(conv_transpose3d_fused(&x, &wt, ep, &Conv3dParams::uniform(1, 1)).is_err());
}

/// Buffers from the pool hold stale values: a conv into a recycled buffer
/// must equal the same conv into a fresh one, bit for bit.
#[test]
fn conv_output_does_not_depend_on_a_recycled_buffer() {
    let x = random(&[1, 8, 8, 24, 32], 900, -1.0, 1.0).cast::<f32>();
    let w = random(&[8, 8, 3, 3, 3], 901, -0.3, 0.3).cast::<f32>();
    let wt = random(&[8, 8, 3, 3, 3], 902, -0.3, 0.3).cast::<f32>();
    let p = Conv3dParams::uniform(1, 1);
    let pt = Conv3dParams::uniform(2, 1).with_output_padding([1; 3]);
    let first = conv3d(&x, &w, None, &p).unwrap();
    let first_t = conv_transpose3d(&x, &wt, None, &pt).unwrap();
    // fill buffers of both sizes with garbage and return them to the pool
    drop(Tensor::<f32>::full(first.shape(), f32::NAN));
    drop(Tensor::<f32>::full(first_t.shape(), 7.0));
    for imp in [ConvImpl::Auto, ConvImpl::Portable] {
        let again = conv3d_with(&x, &w, None, &p, imp).unwrap();
        let again_ref = conv3d_with(&x, &w, None, &p, imp).unwrap();
        assert_eq!(again, again_ref);
        assert!(again.all_finite());
    }
    assert_eq!(conv3d(&x, &w, None, &p).unwrap(), first);
    assert_eq!(conv_transpose3d(&x, &wt, None, &pt).unwrap(), first_t);
}

/// A NaN survives the ReLU epilogue on every kernel family, as in
/// `torch.relu`: a NaN bias makes its whole output channel NaN, the other
/// channels stay finite (a `max(v, 0)` that drops NaN would hide it as 0).
#[test]
fn relu_epilogue_keeps_nan_on_every_kernel_family() {
    let x = random(&[1, 4, 12, 16], 610, -1.0, 1.0).cast::<f32>();
    let w = random(&[16, 4, 3, 3], 611, -1.0, 1.0).cast::<f32>();
    let mut b = vec![0.1f32; 16];
    b[5] = f32::NAN;
    let ep = Epilogue {
        bias: Some(&b),
        relu: true,
    };
    let plane = 12 * 16;
    for imp in [
        ConvImpl::Auto,
        ConvImpl::Portable,
        ConvImpl::Direct,
        ConvImpl::WinogradF2,
        ConvImpl::WinogradF4,
    ] {
        let y = conv2d_fused_with(&x, &w, ep, &Conv2dParams::uniform(1, 1), imp).unwrap();
        for (c, channel) in y.data().chunks(plane).enumerate() {
            if c == 5 {
                assert!(channel.iter().all(|v| v.is_nan()), "{imp:?}");
            } else {
                assert!(
                    channel.iter().all(|v| v.is_finite() && *v >= 0.0),
                    "{imp:?}"
                );
            }
        }
    }
}
