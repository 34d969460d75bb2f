use super::*;
use crate::ops::elementwise::mul;
use crate::ops::grid_sample::grid_sample;
use crate::ops::nn_test_util::{assert_close, check_gradient, random};
use crate::Tensor;

/// Batch element 0: a mild general warp (some points leave the image).
/// Batch element 1: `q = ((0.3·y − x)·d, −y·d, d − 2)`: points with depth
/// below 2 lie behind the source camera (many of them land inside the
/// image), and pixel (0, 0) at depth 2 is the exact `q = 0` case the
/// `1e-5` guard turns into grid point (−1, −1).
fn homographies() -> Vec<Homography> {
    vec![
        Homography {
            rot: [[0.98, 0.05, 0.8], [-0.04, 1.02, -0.6], [0.002, -0.003, 1.0]],
            trans: [0.7, -0.4, 0.05],
        },
        Homography {
            rot: [[-1.0, 0.3, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
            trans: [0.0, 0.0, -2.0],
        },
    ]
}

/// Depths in `[1, 3)`, with the exact-zero point at `[1, 2, 0, 0]`.
fn hypotheses(b: usize, d: usize, h: usize, w: usize, seed: u64) -> Tensor<f64> {
    let mut hyp = random(&[b, d, h, w], seed, 1.0, 3.0);
    if b > 1 && d > 2 {
        hyp.data_mut()[(d + 2) * h * w] = 2.0;
    }
    hyp
}

struct Case {
    ref_feat: Tensor<f64>,
    src_feat: Tensor<f64>,
    hyp: Tensor<f64>,
    weight: Tensor<f64>,
    homs: Vec<Homography>,
}

fn case(c: usize, d: usize, h: usize, w: usize, seed: u64) -> Case {
    let homs = homographies();
    let b = homs.len();
    Case {
        ref_feat: random(&[b, c, h, w], seed, -1.0, 1.0),
        src_feat: random(&[b, c, h, w], seed + 1, -1.0, 1.0),
        hyp: hypotheses(b, d, h, w, seed + 2),
        weight: random(&[1, c, 3, 3, 3], seed + 3, -1.0, 1.0),
        homs,
    }
}

#[test]
fn exact_zero_depth_is_guarded_and_points_behind_are_sampled() {
    let k = case(3, 5, 7, 9, 1);
    let grid = homography_grid(&k.homs, &k.hyp).unwrap();
    // [1, 2·7 + 0, 0, :]: q = (0, 0, 0) → (0, 0, 1e-5) → u = v = 0 → (−1, −1).
    let at = |b: usize, row: usize, x: usize| {
        let i = ((b * 5 * 7 + row) * 9 + x) * 2;
        (grid.data()[i], grid.data()[i + 1])
    };
    assert_eq!(at(1, 2 * 7, 0), (-1.0, -1.0));
    // Somewhere in batch 1 a point behind the camera (d < 2) still lands
    // inside the image and is sampled.
    let behind = (0..5 * 7 * 9).any(|p| {
        let depth = k.hyp.data()[5 * 7 * 9 + p];
        let (gx, gy) = at(1, p / 9, p % 9);
        depth < 2.0 && gx.abs() < 1.0 && gy.abs() < 1.0
    });
    assert!(
        behind,
        "the test warp should map some points from behind the camera inside"
    );
}

#[test]
fn identity_warp_with_a_centre_tap_is_the_channel_dot_product() {
    let (c, d, h, w) = (2, 3, 4, 5);
    let ref_feat = random(&[1, c, h, w], 3, -1.0, 1.0);
    let src_feat = random(&[1, c, h, w], 4, -1.0, 1.0);
    let hyp = Tensor::full(&[1, d, h, w], 2.5);
    let mut weight = Tensor::zeros(&[1, c, 3, 3, 3]);
    for ch in 0..c {
        weight.data_mut()[ch * 27 + 13] = 1.0; // dk = dy = dx = 1
    }
    let out = cost_volume(
        &ref_feat,
        &src_feat,
        &[Homography::identity()],
        &hyp,
        &weight,
    )
    .unwrap();
    assert_eq!(out.shape(), &[1, 1, d, h, w]);
    for k in 0..d {
        for p in 0..h * w {
            let want: f64 = (0..c)
                .map(|ch| ref_feat.data()[ch * h * w + p] * src_feat.data()[ch * h * w + p])
                .sum();
            let got = out.data()[k * h * w + p];
            assert!((got - want).abs() < 1e-12, "[{k}, {p}]: {got} vs {want}");
        }
    }
}

fn compare_with_naive(c: usize, d: usize, h: usize, w: usize, seed: u64) {
    let k = case(c, d, h, w, seed);
    let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
    let want = naive_cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
    assert!(want.data().iter().any(|&v| v != 0.0));
    assert_close("forward f64", &out, &want, 1e-12);
    let d_out = random(out.shape(), seed + 9, -1.0, 1.0);
    let got =
        cost_volume_backward(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight, &d_out).unwrap();
    let want =
        naive_cost_volume_backward(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight, &d_out)
            .unwrap();
    assert_close("d_ref f64", &got.0, &want.0, 1e-12);
    assert_close("d_src f64", &got.1, &want.1, 1e-12);
    assert_close("d_weight f64", &got.2, &want.2, 1e-12);

    // f32: the same sample points as the f32 composition; only the
    // convolution sums in another order.
    let f = |t: &Tensor<f64>| t.cast::<f32>();
    let (r, s, hy, wt, g) = (
        f(&k.ref_feat),
        f(&k.src_feat),
        f(&k.hyp),
        f(&k.weight),
        f(&d_out),
    );
    let out = cost_volume(&r, &s, &k.homs, &hy, &wt).unwrap();
    let want = naive_cost_volume(&r, &s, &k.homs, &hy, &wt).unwrap();
    assert_close("forward f32", &out, &want, 1e-5);
    let got = cost_volume_backward(&r, &s, &k.homs, &hy, &wt, &g).unwrap();
    let want = naive_cost_volume_backward(&r, &s, &k.homs, &hy, &wt, &g).unwrap();
    assert_close("d_ref f32", &got.0, &want.0, 1e-5);
    assert_close("d_src f32", &got.1, &want.1, 1e-5);
    assert_close("d_weight f32", &got.2, &want.2, 1e-4);
}

#[test]
fn matches_naive_on_odd_sizes() {
    compare_with_naive(3, 5, 7, 9, 10);
}

#[test]
fn matches_naive_across_tiles_blocks_and_channel_groups() {
    // 37 rows → 8 row tiles in 4 backward groups; 70 columns → two full
    // blocks and a tail; 6 channels → a channel block of 4 and 2 singles.
    compare_with_naive(6, 3, 37, 70, 20);
    // D = 1 and 2 (every plane touches the depth padding), H = W = 2.
    compare_with_naive(2, 1, 2, 2, 30);
    compare_with_naive(5, 2, 3, 33, 40);
}

#[test]
fn f32_samples_are_grid_sample_bit_for_bit() {
    // One channel and only the centre tap = 1: out = 1·V + 0 exactly, so
    // the fused kernel must reproduce ref · grid_sample(src, grid) exactly
    // (up to the sign of zero: 0 + (−0) = +0).
    let k = case(1, 5, 7, 9, 80);
    let f = |t: &Tensor<f64>| t.cast::<f32>();
    let (r, s, hy) = (f(&k.ref_feat), f(&k.src_feat), f(&k.hyp));
    let mut weight = Tensor::<f32>::zeros(&[1, 1, 3, 3, 3]);
    weight.data_mut()[13] = 1.0;
    let out = cost_volume(&r, &s, &k.homs, &hy, &weight).unwrap();
    let grid = homography_grid(&k.homs, &hy).unwrap();
    let warped = grid_sample(&s, &grid, true).unwrap();
    let ref_vol = r.clone().reshape(&[2, 1, 1, 7, 9]).unwrap();
    let want = mul(&ref_vol, &warped.reshape(&[2, 1, 5, 7, 9]).unwrap()).unwrap();
    assert_eq!(out.shape(), want.shape());
    for (i, (a, b)) in out.data().iter().zip(want.data()).enumerate() {
        assert!(a == b, "element {i}: {a} vs {b}");
    }
}

#[test]
fn backward_matches_finite_differences() {
    let k = case(3, 5, 7, 9, 50);
    let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap();
    let r = random(out.shape(), 51, -1.0, 1.0);
    let (d_ref, d_src, d_w) =
        cost_volume_backward(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, &k.weight, &r).unwrap();
    check_gradient("cost_volume d_ref", &k.ref_feat, &d_ref, &r, |x| {
        cost_volume(x, &k.src_feat, &k.homs, &k.hyp, &k.weight).unwrap()
    });
    check_gradient("cost_volume d_src", &k.src_feat, &d_src, &r, |x| {
        cost_volume(&k.ref_feat, x, &k.homs, &k.hyp, &k.weight).unwrap()
    });
    check_gradient("cost_volume d_weight", &k.weight, &d_w, &r, |x| {
        cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &k.hyp, x).unwrap()
    });
}

#[test]
fn non_finite_depths_sample_zero() {
    let k = case(2, 3, 4, 5, 60);
    let mut hyp = k.hyp.clone();
    for v in hyp.data_mut().iter_mut().step_by(3) {
        *v = f64::NAN;
    }
    hyp.data_mut()[1] = f64::INFINITY;
    let out = cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &hyp, &k.weight).unwrap();
    assert!(out.all_finite());
    let want = naive_cost_volume(&k.ref_feat, &k.src_feat, &k.homs, &hyp, &k.weight).unwrap();
    assert_close("forward", &out, &want, 1e-12);
}

#[test]
fn bad_shapes_are_errors() {
    let k = case(3, 2, 4, 5, 70);
    let homs = &k.homs;
    let ok =
        |r: &Tensor<f64>, s: &Tensor<f64>, h: &[Homography], y: &Tensor<f64>, w: &Tensor<f64>| {
            cost_volume(r, s, h, y, w).is_ok()
        };
    assert!(ok(&k.ref_feat, &k.src_feat, homs, &k.hyp, &k.weight));
    assert!(!ok(&k.ref_feat, &k.src_feat, &homs[..1], &k.hyp, &k.weight));
    assert!(!ok(
        &k.ref_feat,
        &Tensor::zeros(&[2, 3, 4, 6]),
        homs,
        &k.hyp,
        &k.weight
    ));
    assert!(!ok(
        &Tensor::zeros(&[2, 3, 4]),
        &k.src_feat,
        homs,
        &k.hyp,
        &k.weight
    ));
    assert!(!ok(
        &k.ref_feat,
        &k.src_feat,
        homs,
        &Tensor::zeros(&[2, 2, 4, 6]),
        &k.weight
    ));
    assert!(!ok(
        &k.ref_feat,
        &k.src_feat,
        homs,
        &k.hyp,
        &Tensor::zeros(&[1, 2, 3, 3, 3])
    ));
    assert!(!ok(
        &k.ref_feat,
        &k.src_feat,
        homs,
        &k.hyp,
        &Tensor::zeros(&[2, 3, 3, 3, 3])
    ));
    let thin = Tensor::zeros(&[2, 3, 1, 5]);
    assert!(!ok(
        &thin,
        &thin,
        homs,
        &Tensor::zeros(&[2, 2, 1, 5]),
        &k.weight
    ));
    let d_out = Tensor::zeros(&[2, 1, 2, 4, 4]);
    assert!(
        cost_volume_backward(&k.ref_feat, &k.src_feat, homs, &k.hyp, &k.weight, &d_out).is_err()
    );
}
