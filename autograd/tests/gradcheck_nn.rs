//! Gradient checks of the network ops (convolutions, batch norm,
//! grid_sample, resizes), small sizes, f64.

use crate::common;

use autograd::Var;
use common::{check, uniform};
use tensor::ops::conv::{Conv2dParams, Conv3dParams};
use tensor::Tensor;

#[test]
fn conv2d_with_and_without_bias() {
    let x = uniform(&[2, 3, 5, 4], 1, -1.0, 1.0);
    let w = uniform(&[4, 3, 3, 3], 2, -1.0, 1.0);
    let b = uniform(&[4], 3, -1.0, 1.0);
    for params in [
        Conv2dParams::uniform(1, 1),
        Conv2dParams::new([2, 1], [1, 0]),
    ] {
        check(
            |v| v[0].conv2d(&v[1], Some(&v[2]), &params),
            [x.clone(), w.clone(), b.clone()],
        );
        check(
            |v| v[0].conv2d(&v[1], None, &params),
            [x.clone(), w.clone()],
        );
    }
}

#[test]
fn conv3d_with_bias() {
    let x = uniform(&[1, 2, 4, 3, 5], 4, -1.0, 1.0);
    let w = uniform(&[3, 2, 3, 3, 3], 5, -1.0, 1.0);
    let b = uniform(&[3], 6, -1.0, 1.0);
    let params = Conv3dParams::new([2, 1, 2], [1, 1, 1]);
    check(
        |v| v[0].conv3d(&v[1], Some(&v[2]), &params),
        [x.clone(), w.clone(), b.clone()],
    );
    // Only the bias and x need gradients: the weight is a constant.
    let wc = Var::constant(w);
    check(
        |v| v[0].conv3d(&wc, Some(&v[1]), &params),
        [x.clone(), b.clone()],
    );
    // Only the weight and bias: x is a constant (x is then saved, the weight not).
    let xc = Var::constant(x);
    check(
        |v| xc.conv3d(&v[0], Some(&v[1]), &params),
        [uniform(&[3, 2, 3, 3, 3], 7, -1.0, 1.0), b],
    );
}

#[test]
fn conv_transpose2d_and_3d_with_output_padding() {
    let x = uniform(&[2, 3, 3, 4], 8, -1.0, 1.0);
    let w = uniform(&[3, 2, 3, 3], 9, -1.0, 1.0); // [C_in, C_out, k, k]
    let b = uniform(&[2], 10, -1.0, 1.0);
    let p2 = Conv2dParams::uniform(2, 1).with_output_padding([1, 0]);
    check(
        |v| v[0].conv_transpose2d(&v[1], Some(&v[2]), &p2),
        [x, w, b.clone()],
    );
    let x3 = uniform(&[1, 3, 2, 3, 2], 11, -1.0, 1.0);
    let w3 = uniform(&[3, 2, 3, 3, 3], 12, -1.0, 1.0);
    let p3 = Conv3dParams::uniform(2, 1).with_output_padding([1, 1, 1]);
    check(
        |v| v[0].conv_transpose3d(&v[1], Some(&v[2]), &p3),
        [x3.clone(), w3.clone(), b],
    );
    check(|v| v[0].conv_transpose3d(&v[1], None, &p3), [x3, w3]);
}

#[test]
fn batch_norm_train_rank_4_and_5() {
    for shape in [vec![3, 2, 2, 3], vec![2, 3, 2, 2, 2]] {
        let c = shape[1];
        let x = uniform(&shape, 13, -1.0, 2.0);
        let gamma = uniform(&[c], 14, 0.5, 1.5);
        let beta = uniform(&[c], 15, -0.5, 0.5);
        check(
            |v| Ok(v[0].batch_norm_train(&v[1], &v[2], 1e-5)?.0),
            [x, gamma, beta],
        );
    }
}

#[test]
fn batch_norm_train_returns_batch_statistics() {
    let x = uniform(&[4, 2, 3], 16, -1.0, 1.0);
    let xv = Var::leaf(x.clone());
    let gamma = Var::leaf(Tensor::ones(&[2]));
    let beta = Var::leaf(Tensor::zeros(&[2]));
    let (_, stats) = xv.batch_norm_train(&gamma, &beta, 1e-5).unwrap();
    for c in 0..2 {
        let values: Vec<f64> = (0..4)
            .flat_map(|b| (0..3).map(move |s| (b, s)))
            .map(|(b, s)| x.get(&[b, c, s]).unwrap())
            .collect();
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        assert!((stats.mean.data()[c] - mean).abs() < 1e-12);
        assert!((stats.var_unbiased.data()[c] - var).abs() < 1e-12);
    }
}

#[test]
fn batch_norm_eval() {
    let x = uniform(&[2, 3, 2, 2], 17, -1.0, 1.0);
    let gamma = uniform(&[3], 18, 0.5, 1.5);
    let beta = uniform(&[3], 19, -0.5, 0.5);
    let running_mean = uniform(&[3], 20, -0.2, 0.2);
    let running_var = uniform(&[3], 21, 0.5, 1.5);
    check(
        |v| v[0].batch_norm_eval(&running_mean, &running_var, &v[1], &v[2], 1e-5),
        [x, gamma, beta],
    );
}

#[test]
fn grid_sample_gradients_for_input_and_grid() {
    let input = uniform(&[2, 2, 4, 5], 22, -1.0, 1.0);
    // Sample points strictly inside, a random distance from pixel centres.
    let grid = uniform(&[2, 3, 2, 2], 23, -0.85, 0.85);
    for align_corners in [false, true] {
        check(
            |v| v[0].grid_sample(&v[1], align_corners),
            [input.clone(), grid.clone()],
        );
    }
    // The MVS warp: the grid is a constant, only the input needs a gradient.
    let constant_grid = Var::constant(grid);
    check(|v| v[0].grid_sample(&constant_grid, false), [input]);
}

#[test]
fn upsample_and_bilinear_resize() {
    let x = uniform(&[1, 2, 3, 2], 24, -1.0, 1.0);
    check(|v| v[0].upsample_nearest2x(), [x.clone()]);
    for align_corners in [false, true] {
        check(|v| v[0].resize_bilinear(6, 4, align_corners), [x.clone()]);
        check(|v| v[0].resize_bilinear(2, 5, align_corners), [x.clone()]);
    }
}

#[test]
fn fpn_merge_with_and_without_bias() {
    let coarse = uniform(&[2, 3, 2, 3], 30, -1.0, 1.0);
    let lateral = uniform(&[2, 2, 4, 6], 31, -1.0, 1.0);
    let weight = uniform(&[3, 2, 1, 1], 32, -0.5, 0.5);
    let bias = uniform(&[3], 33, -0.5, 0.5);
    check(
        |v| v[0].fpn_merge(&v[1], &v[2], Some(&v[3])),
        [coarse.clone(), lateral.clone(), weight.clone(), bias],
    );
    check(
        |v| v[0].fpn_merge(&v[1], &v[2], None),
        [coarse, lateral, weight],
    );
}

#[test]
fn a_small_network_block() {
    // conv3d → batch norm (train) → relu → conv_transpose3d → resize of a
    // slice: the shape of a cost-regularisation step, end to end.
    let x = uniform(&[2, 2, 2, 3, 3], 25, -1.0, 1.0);
    let w1 = uniform(&[2, 2, 3, 3, 3], 26, -0.5, 0.5);
    let gamma = uniform(&[2], 27, 0.5, 1.5);
    let beta = uniform(&[2], 28, -0.5, 0.5);
    let w2 = uniform(&[2, 1, 3, 3, 3], 29, -0.5, 0.5);
    let p = Conv3dParams::uniform(1, 1);
    let pt = Conv3dParams::uniform(2, 1).with_output_padding([1, 1, 1]);
    check(
        |v| {
            let h = v[0].conv3d(&v[1], None, &p)?; // [2, 2, 2, 3, 3]
            let (h, _) = h.batch_norm_train(&v[2], &v[3], 1e-5)?;
            let h = h.relu()?.conv_transpose3d(&v[4], None, &pt)?; // [2, 1, 4, 6, 6]
            h.reshape(&[2, 4, 6, 6])?.resize_bilinear(3, 3, false) // [2, 4, 3, 3]
        },
        [x, w1, gamma, beta, w2],
    );
}

#[test]
fn conv_errors_name_the_op_and_nodes() {
    let x = Var::leaf(Tensor::<f32>::ones(&[1, 3, 4, 4]));
    let w = Var::leaf(Tensor::<f32>::ones(&[2, 4, 3, 3]));
    let err = x
        .conv2d(&w, None, &Conv2dParams::uniform(1, 1))
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("conv2d(#0 [1, 3, 4, 4], #1 [2, 4, 3, 3]) failed"),
        "{err}"
    );
}

#[test]
fn conv_dump_shows_parameters() {
    let x = Var::leaf(Tensor::<f32>::ones(&[1, 1, 2, 4, 4]));
    let w = Var::leaf(Tensor::<f32>::ones(&[2, 1, 3, 3, 3]));
    let y = x.conv3d(&w, None, &Conv3dParams::uniform(1, 1)).unwrap();
    assert!(
        y.dump_graph()
            .contains("#2 conv3d(#0,#1) [1,2,2,4,4] stride=[1, 1, 1] padding=[1, 1, 1]"),
        "{}",
        y.dump_graph()
    );
}

#[test]
fn fused_cost_volume_gradients_for_ref_src_and_weight() {
    use tensor::ops::cost_volume::Homography;
    // A slight rotation and a translation: samples land between pixels, a
    // few outside the source image (zero padding).
    let warp = Homography {
        rot: [[1.0, 0.02, 0.0], [-0.01, 1.0, 0.0], [0.0, 0.0, 1.0]],
        trans: [0.3, -0.25, 0.05],
    };
    let ref_feat = uniform(&[1, 2, 4, 5], 30, -1.0, 1.0);
    let src_feat = uniform(&[1, 2, 4, 5], 31, -1.0, 1.0);
    let weight = uniform(&[1, 2, 3, 3, 3], 32, -1.0, 1.0);
    let hypotheses = uniform(&[1, 3, 4, 5], 33, 2.0, 3.0);
    check(
        |v| v[0].cost_volume(&v[1], &[warp], &hypotheses, &v[2]),
        [ref_feat, src_feat, weight],
    );
}
