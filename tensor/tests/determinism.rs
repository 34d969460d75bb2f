//! Every parallel kernel gives bit-identical results run after run and on
//! rayon pools of 1, 2 and 3 threads: reductions are split into chunks whose
//! count depends on the problem size only and combined in index order (see
//! `ops::strided::fold_groups`), and no kernel picks its algorithm from the
//! thread count.
//!
//! The shapes are big enough that every kernel takes its parallel path with
//! many tasks (more tiles than reduction groups), small enough to run in
//! well under a second each.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::ops::batch_norm::{batch_norm_train, batch_norm_train_backward, BN_EPS};
use tensor::ops::conv::{
    conv2d, conv2d_backward, conv2d_fused, conv3d, conv3d_backward, conv3d_fused, conv_transpose3d,
    conv_transpose3d_backward, conv_transpose3d_fused, Conv2dParams, Conv3dParams, Epilogue,
};
use tensor::ops::cost_volume::{cost_volume, cost_volume_backward, Homography};
use tensor::ops::grid_sample::{grid_sample, grid_sample_backward};
use tensor::ops::interpolate::{resize_bilinear, resize_bilinear_backward};
use tensor::ops::matmul::{bmm, bmm_backward, matmul, matmul_backward};
use tensor::ops::reduce::{mean, sum};
use tensor::ops::softmax::{softmax, softmax_backward};
use tensor::{Element, Tensor};

fn random<T: Element>(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<T> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| T::of(rng.gen_range(lo..hi)))
}

/// The bit patterns of every output (f64 bits hold f32 values exactly).
type Bits = Vec<Vec<u64>>;

fn bits<T: Element>(outputs: &[&Tensor<T>]) -> Bits {
    outputs
        .iter()
        .map(|t| t.data().iter().map(|v| v.as_f64().to_bits()).collect())
        .collect()
}

/// Runs `kernel` three times on a 2-thread pool and once each on 1- and
/// 3-thread pools; every run must give the same bits.
fn assert_deterministic(name: &str, kernel: impl Fn() -> Bits + Sync + Send) {
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool")
            .install(&kernel)
    };
    let reference = on(2);
    assert!(
        reference
            .iter()
            .any(|t| t.iter().any(|&b| f64::from_bits(b) != 0.0)),
        "{name}: all-zero output tests nothing"
    );
    for (run, threads) in [2, 2, 1, 3].into_iter().enumerate() {
        let again = on(threads);
        for (i, (a, b)) in reference.iter().zip(&again).enumerate() {
            let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
            assert_eq!(
                differ, 0,
                "{name}: output {i} differs in {differ} of {} elements on run {run} ({threads} threads) vs 2 threads",
                a.len()
            );
        }
    }
}

/// A small rotation about y and a baseline along x, as a DTU-like source
/// view: `R' = K·R·K⁻¹`, `t' = K·t` with `t = (−60, 0, 5)`.
fn homography(h: usize, w: usize) -> Homography {
    let (f, cx, cy) = (0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0);
    let (s, c) = (0.08f64.sin(), 0.08f64.cos());
    let k = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]];
    let k_inv = [
        [1.0 / f, 0.0, -cx / f],
        [0.0, 1.0 / f, -cy / f],
        [0.0, 0.0, 1.0],
    ];
    let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    let mul = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| {
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|t| a[i][t] * b[t][j]).sum();
            }
        }
        m
    };
    let t = [-60.0, 0.0, 5.0];
    Homography {
        rot: mul(&mul(&k, &r), &k_inv),
        trans: [0, 1, 2].map(|i| (0..3).map(|j| k[i][j] * t[j]).sum()),
    }
}

fn conv3d_case<T: Element>(c_in: usize, c_out: usize, stride: usize, seed: u64) -> Bits {
    // [2, c_in, 8, 24, 32]: 2 images × 8 planes, many GEMM tiles.
    let x = random::<T>(&[2, c_in, 8, 24, 32], seed, -1.0, 1.0);
    let w = random::<T>(&[c_out, c_in, 3, 3, 3], seed + 1, -0.2, 0.2);
    let p = Conv3dParams::uniform(stride, 1);
    let y = conv3d(&x, &w, None, &p).unwrap();
    let gy = random::<T>(y.shape(), seed + 2, -1.0, 1.0);
    let (dx, dw, db) = conv3d_backward(&x, &w, &p, &gy).unwrap();
    bits(&[&y, &dx, &dw, &db])
}

#[test]
fn conv3d_gemm_path_is_deterministic() {
    assert_deterministic("conv3d 8->16 s1 f32", || conv3d_case::<f32>(8, 16, 1, 10));
    assert_deterministic("conv3d 8->16 s2 f32", || conv3d_case::<f32>(8, 16, 2, 20));
    assert_deterministic("conv3d 4->8 s1 f64", || conv3d_case::<f64>(4, 8, 1, 30));
}

#[test]
fn conv3d_direct_path_is_deterministic() {
    // c_out ≤ 2 with 16 planes: the direct row kernels.
    assert_deterministic("conv3d 16->1 s1 f32", || conv3d_case::<f32>(16, 1, 1, 40));
    assert_deterministic("conv3d 8->2 s2 f32", || conv3d_case::<f32>(8, 2, 2, 50));
}

#[test]
fn conv2d_is_deterministic() {
    let case = |c_in: usize, c_out: usize, batch: usize, stride: usize, seed: u64| {
        let x = random::<f32>(&[batch, c_in, 64, 96], seed, -1.0, 1.0);
        let w = random::<f32>(&[c_out, c_in, 3, 3], seed + 1, -0.2, 0.2);
        let b = random::<f32>(&[c_out], seed + 3, -0.2, 0.2);
        let p = Conv2dParams::uniform(stride, 1);
        let y = conv2d(&x, &w, Some(&b), &p).unwrap();
        let gy = random::<f32>(y.shape(), seed + 2, -1.0, 1.0);
        let (dx, dw, db) = conv2d_backward(&x, &w, &p, &gy).unwrap();
        bits(&[&y, &dx, &dw, &db])
    };
    assert_deterministic("conv2d 8->16 s1 B1", || case(8, 16, 1, 1, 60));
    assert_deterministic("conv2d 16->32 s2 B2", || case(16, 32, 2, 2, 70));
    // c_out 1 at batch 1: too few planes for the direct kernel on any pool.
    assert_deterministic("conv2d 8->1 s1 B1", || case(8, 1, 1, 1, 80));
}

#[test]
fn conv_transpose3d_is_deterministic() {
    assert_deterministic("conv_transpose3d 16->8 s2", || {
        let x = random::<f32>(&[1, 16, 4, 12, 16], 90, -1.0, 1.0);
        let w = random::<f32>(&[16, 8, 3, 3, 3], 91, -0.2, 0.2);
        let p = Conv3dParams::uniform(2, 1).with_output_padding([1; 3]);
        let y = conv_transpose3d(&x, &w, None, &p).unwrap();
        let gy = random::<f32>(y.shape(), 92, -1.0, 1.0);
        let (dx, dw, db) = conv_transpose3d_backward(&x, &w, &p, &gy).unwrap();
        bits(&[&y, &dx, &dw, &db])
    });
}

#[test]
fn fused_convs_are_deterministic() {
    // every kernel family with a bias + ReLU epilogue, and the recycled
    // buffers of the pool in between runs
    assert_deterministic("fused conv3d / conv_transpose3d / conv2d", || {
        let x = random::<f32>(&[1, 8, 8, 24, 32], 110, -1.0, 1.0);
        let w = random::<f32>(&[16, 8, 3, 3, 3], 111, -0.2, 0.2);
        let w1 = random::<f32>(&[2, 8, 3, 3, 3], 112, -0.2, 0.2);
        let wt = random::<f32>(&[8, 8, 3, 3, 3], 113, -0.2, 0.2);
        let b = random::<f32>(&[16], 114, -0.2, 0.2);
        let ep = |n: usize| Epilogue {
            bias: Some(&b.data()[..n]),
            relu: true,
        };
        let p = Conv3dParams::uniform(1, 1);
        let p2 = Conv3dParams::uniform(2, 1);
        let pt = Conv3dParams::uniform(2, 1).with_output_padding([1; 3]);
        let y = conv3d_fused(&x, &w, ep(16), &p).unwrap();
        let y2 = conv3d_fused(&x, &w, ep(16), &p2).unwrap();
        let y1 = conv3d_fused(&x, &w1, ep(2), &p).unwrap();
        let yt = conv_transpose3d_fused(&x, &wt, ep(8), &pt).unwrap();
        let yt1 = conv_transpose3d_fused(&x, &wt, ep(8), &p).unwrap();
        let x2 = random::<f32>(&[1, 8, 64, 96], 115, -1.0, 1.0);
        let w2 = random::<f32>(&[16, 8, 3, 3], 116, -0.2, 0.2);
        let z = conv2d_fused(&x2, &w2, ep(16), &Conv2dParams::uniform(1, 1)).unwrap();
        bits(&[&y, &y2, &y1, &yt, &yt1, &z])
    });
}

#[test]
fn batch_norm_is_deterministic() {
    assert_deterministic("batch_norm_train", || {
        let x = random::<f32>(&[2, 8, 8, 24, 32], 100, -2.0, 3.0);
        let gamma = random::<f32>(&[8], 101, 0.5, 1.5);
        let beta = random::<f32>(&[8], 102, -0.5, 0.5);
        let r = batch_norm_train(&x, &gamma, &beta, BN_EPS).unwrap();
        let gy = random::<f32>(x.shape(), 103, -1.0, 1.0);
        let (dx, dg, db) = batch_norm_train_backward(&x, &gamma, &r.mean, &r.inv_std, &gy).unwrap();
        bits(&[&r.out, &r.mean, &r.var_unbiased, &dx, &dg, &db])
    });
}

#[test]
fn reductions_and_softmax_are_deterministic() {
    assert_deterministic("sum / mean", || {
        // One long row (the chunked full sum), an inner axis and an outer axis.
        let x = random::<f32>(&[4, 48, 64, 96], 110, -1.0, 1.0);
        let all = sum(&x, &[], false).unwrap();
        let inner = sum(&x, &[-1], false).unwrap();
        let outer = mean(&x, &[1], true).unwrap();
        bits(&[&all, &inner, &outer])
    });
    assert_deterministic("softmax", || {
        let x = random::<f32>(&[2, 48, 32, 48], 120, -4.0, 4.0);
        let y = softmax(&x, 1).unwrap();
        let gy = random::<f32>(x.shape(), 121, -1.0, 1.0);
        let dx = softmax_backward(&y, 1, &gy).unwrap();
        bits(&[&y, &dx])
    });
}

#[test]
fn matmul_is_deterministic() {
    assert_deterministic("matmul / bmm", || {
        let a = random::<f32>(&[96, 300], 130, -1.0, 1.0);
        let b = random::<f32>(&[300, 200], 131, -1.0, 1.0);
        let c = matmul(&a, &b).unwrap();
        let gc = random::<f32>(c.shape(), 132, -1.0, 1.0);
        let (da, db) = matmul_backward(&a, &b, &gc).unwrap();
        let a3 = random::<f32>(&[6, 40, 64], 133, -1.0, 1.0);
        let b3 = random::<f32>(&[6, 64, 50], 134, -1.0, 1.0);
        let c3 = bmm(&a3, &b3).unwrap();
        let (da3, db3) = bmm_backward(&a3, &b3, &c3).unwrap();
        bits(&[&c, &da, &db, &c3, &da3, &db3])
    });
}

#[test]
fn sampling_kernels_are_deterministic() {
    assert_deterministic("grid_sample", || {
        let x = random::<f32>(&[2, 16, 32, 48], 140, -1.0, 1.0);
        let grid = random::<f32>(&[2, 8 * 32, 48, 2], 141, -1.1, 1.1);
        let y = grid_sample(&x, &grid, true).unwrap();
        let gy = random::<f32>(y.shape(), 142, -1.0, 1.0);
        let (dx, dgrid) = grid_sample_backward(&x, &grid, true, &gy).unwrap();
        bits(&[&y, &dx, &dgrid])
    });
    assert_deterministic("resize_bilinear", || {
        let x = random::<f32>(&[2, 16, 32, 48], 150, -1.0, 1.0);
        let y = resize_bilinear(&x, 64, 96, false).unwrap();
        let gy = random::<f32>(y.shape(), 151, -1.0, 1.0);
        let dx = resize_bilinear_backward(x.shape(), false, &gy).unwrap();
        bits(&[&y, &dx])
    });
}

#[test]
fn cost_volume_is_deterministic() {
    assert_deterministic("cost_volume", || {
        let (c, d, h, w) = (8, 8, 32, 48);
        let ref_feat = random::<f32>(&[2, c, h, w], 160, -1.0, 1.0);
        let src_feat = random::<f32>(&[2, c, h, w], 161, -1.0, 1.0);
        let hyp = random::<f32>(&[2, d, h, w], 162, 425.0, 935.0);
        let weight = random::<f32>(&[1, c, 3, 3, 3], 163, -0.2, 0.2);
        let homs = [homography(h, w), Homography::identity()];
        let y = cost_volume(&ref_feat, &src_feat, &homs, &hyp, &weight).unwrap();
        let gy = random::<f32>(y.shape(), 164, -1.0, 1.0);
        let (d_ref, d_src, d_w) =
            cost_volume_backward(&ref_feat, &src_feat, &homs, &hyp, &weight, &gy).unwrap();
        bits(&[&y, &d_ref, &d_src, &d_w])
    });
}
