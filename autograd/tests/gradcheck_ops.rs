//! A gradient check for every differentiable op, through the public
//! `autograd::gradcheck` (finite differences in f64 against `backward`).

use crate::common;

use autograd::Var;
use common::{check, signed_away_from_zero, uniform};
use tensor::ops::index::Indices;
use tensor::Tensor;

// ---- elementwise, binary, with broadcasting ----

#[test]
fn binary_ops_same_shape() {
    let a = uniform(&[2, 3], 1, -1.0, 1.0);
    let b = uniform(&[2, 3], 2, 0.5, 2.0); // away from 0 for div
    check(|v| v[0].add(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].sub(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].mul(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].div(&v[1]), [a, b]);
}

#[test]
fn binary_ops_broadcast_both_operands() {
    // [2,1,4] ∘ [3,1] → [2,3,4]: each operand is broadcast along some axis.
    let a = uniform(&[2, 1, 4], 3, -1.0, 1.0);
    let b = uniform(&[3, 1], 4, 0.5, 2.0);
    check(|v| v[0].add(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].sub(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].mul(&v[1]), [a.clone(), b.clone()]);
    check(|v| v[0].div(&v[1]), [a.clone(), b.clone()]);
    // Reversed operand order, and a rank-0 operand.
    check(|v| v[1].div(&v[0].add_scalar(3.0)?), [a.clone(), b]);
    let s = Tensor::scalar(1.7);
    check(|v| v[0].mul(&v[1]), [a.clone(), s.clone()]);
    check(|v| v[1].sub(&v[0]), [a, s]);
}

#[test]
fn binary_ops_with_a_constant_operand() {
    // Only one side needs a gradient: the other side's value is not saved.
    let a = uniform(&[2, 3], 5, -1.0, 1.0);
    let c = Var::constant(uniform(&[3], 6, 0.5, 2.0));
    check(|v| v[0].mul(&c), [a.clone()]);
    check(|v| c.mul(&v[0]), [a.clone()]);
    check(|v| v[0].div(&c), [a.clone()]);
    check(|v| c.div(&v[0].add_scalar(3.0)?), [a]);
}

// ---- elementwise, unary and scalar ----

#[test]
fn unary_ops() {
    let signed = signed_away_from_zero(&[3, 4], 7);
    let positive = uniform(&[3, 4], 8, 0.3, 2.0);
    check(|v| v[0].neg(), [signed.clone()]);
    check(|v| v[0].exp(), [signed.clone()]);
    check(|v| v[0].log(), [positive.clone()]);
    check(|v| v[0].sqrt(), [positive]);
    check(|v| v[0].relu(), [signed.clone()]);
    check(|v| v[0].abs(), [signed]);
}

#[test]
fn clamp_inside_and_outside_the_bounds() {
    // Values in ±[0.2, 1.5); bounds at ±0.7 sit between them (no ties).
    let x = Tensor::from_vec(&[2, 4], vec![-1.3, -0.9, -0.4, -0.2, 0.25, 0.5, 0.9, 1.4]).unwrap();
    check(|v| v[0].clamp(Some(-0.7), Some(0.7)), [x.clone()]);
    check(|v| v[0].clamp(None, Some(0.7)), [x.clone()]);
    check(|v| v[0].clamp(Some(-0.7), None), [x]);
}

#[test]
fn scalar_ops() {
    let x = uniform(&[2, 5], 9, 0.3, 2.0);
    check(|v| v[0].add_scalar(-0.75), [x.clone()]);
    check(|v| v[0].mul_scalar(-2.5), [x.clone()]);
    check(|v| v[0].pow_scalar(2.5), [x.clone()]);
    check(|v| v[0].pow_scalar(-1.0), [x.clone()]);
    check(
        |v| v[0].pow_scalar(3.0),
        [signed_away_from_zero(&[2, 5], 10)],
    );
}

#[test]
fn where_with_broadcast_mask_and_operands() {
    let mask = Var::constant(Tensor::from_vec(&[3, 1], vec![1.0, 0.0, 1.0]).unwrap());
    let a = uniform(&[3, 4], 11, -1.0, 1.0);
    let b = uniform(&[4], 12, -1.0, 1.0);
    check(|v| Var::where_(&mask, &v[0], &v[1]), [a, b]);
}

#[test]
fn broadcast_to_and_expand() {
    let x = uniform(&[3, 1], 13, -1.0, 1.0);
    check(|v| v[0].broadcast_to(&[2, 3, 4]), [x.clone()]);
    check(|v| v[0].expand(&[3, 5]), [x]);
}

// ---- matmul ----

#[test]
fn matmul_and_bmm() {
    let a = uniform(&[3, 4], 14, -1.0, 1.0);
    let b = uniform(&[4, 5], 15, -1.0, 1.0);
    check(|v| v[0].matmul(&v[1]), [a.clone(), b.clone()]);
    let ba = uniform(&[2, 3, 4], 16, -1.0, 1.0);
    let bb = uniform(&[2, 4, 2], 17, -1.0, 1.0);
    check(|v| v[0].bmm(&v[1]), [ba.clone(), bb.clone()]);
    // One operand constant: the single-gradient path.
    let cb = Var::constant(b);
    check(|v| v[0].matmul(&cb), [a.clone()]);
    let ca = Var::constant(a);
    check(|v| ca.matmul(&v[0]), [uniform(&[4, 2], 18, -1.0, 1.0)]);
    let cbb = Var::constant(bb);
    check(|v| v[0].bmm(&cbb), [ba.clone()]);
    let cba = Var::constant(ba);
    check(|v| cba.bmm(&v[0]), [uniform(&[2, 4, 3], 19, -1.0, 1.0)]);
}

// ---- reductions ----

#[test]
fn sum_and_mean_over_inner_outer_and_several_axes() {
    let x = uniform(&[2, 3, 4], 20, -1.0, 1.0);
    let axes_sets: [&[isize]; 6] = [&[-1], &[0], &[1], &[0, 2], &[], &[2, 0, 1]];
    for axes in axes_sets {
        for keepdim in [false, true] {
            check(|v| v[0].sum(axes, keepdim), [x.clone()]);
            check(|v| v[0].mean(axes, keepdim), [x.clone()]);
        }
    }
    check(|v| v[0].sum_all(), [x.clone()]);
    check(|v| v[0].mean_all(), [x]);
}

#[test]
fn max_along_each_axis() {
    // Continuous random values: no ties, so max is differentiable.
    let x = uniform(&[2, 3, 4], 21, -1.0, 1.0);
    for axis in [0, 1, 2, -1] {
        for keepdim in [false, true] {
            check(|v| v[0].max(axis, keepdim), [x.clone()]);
        }
    }
}

// ---- softmax ----

#[test]
fn softmax_and_log_softmax_along_each_axis_of_a_3d_tensor() {
    let x = uniform(&[2, 3, 4], 22, -2.0, 2.0);
    for axis in [0, 1, 2, -1, -3] {
        check(|v| v[0].softmax(axis), [x.clone()]);
        check(|v| v[0].log_softmax(axis), [x.clone()]);
    }
}

// ---- layout ----

#[test]
fn layout_ops() {
    let x = uniform(&[2, 3, 4], 23, -1.0, 1.0);
    check(|v| v[0].reshape(&[4, 6]), [x.clone()]);
    check(|v| v[0].reshape(&[24]), [x.clone()]);
    check(|v| v[0].exp()?.into_reshape(&[3, 8]), [x.clone()]);
    check(|v| v[0].clone().into_reshape(&[6, 4]), [x.clone()]);
    check(|v| v[0].permute(&[2, 0, 1]), [x.clone()]);
    check(|v| v[0].permute(&[1, 2, 0]), [x.clone()]);
    check(|v| v[0].narrow(1, 1, 2), [x.clone()]);
    check(|v| v[0].narrow(-1, 0, 3), [x.clone()]);
    check(|v| v[0].repeat(&[1, 2, 1]), [x.clone()]);
    check(|v| v[0].repeat(&[2, 1, 3, 2]), [x]);
}

#[test]
fn concat_of_three_inputs() {
    let a = uniform(&[2, 1, 3], 24, -1.0, 1.0);
    let b = uniform(&[2, 2, 3], 25, -1.0, 1.0);
    let c = uniform(&[2, 3, 3], 26, -1.0, 1.0);
    check(|v| Var::concat(&[&v[0], &v[1], &v[2]], 1), [a, b, c]);
    let d = uniform(&[2, 3], 27, -1.0, 1.0);
    let e = uniform(&[1, 3], 28, -1.0, 1.0);
    check(|v| Var::concat(&[&v[0], &v[1]], 0), [d.clone(), e]);
    // A constant among the inputs gets no gradient; the others still do.
    let k = Var::constant(uniform(&[2, 2], 29, -1.0, 1.0));
    check(|v| Var::concat(&[&v[0], &k], -1), [d]);
}

// ---- indexing ----

#[test]
fn index_select_with_repeated_indices() {
    let x = uniform(&[3, 4], 30, -1.0, 1.0);
    let index = Indices::from_vec(&[5], vec![2, 0, 2, 1, 2]).unwrap();
    check(|v| v[0].index_select(0, &index), [x.clone()]);
    let index = Indices::from_vec(&[3], vec![3, 3, 0]).unwrap();
    check(|v| v[0].index_select(-1, &index), [x]);
}

#[test]
fn gather_along_each_axis() {
    let x = uniform(&[3, 4], 31, -1.0, 1.0);
    let rows = Indices::from_vec(&[2, 4], vec![0, 2, 2, 1, 1, 1, 0, 2]).unwrap();
    check(|v| v[0].gather(0, &rows), [x.clone()]);
    let cols = Indices::from_vec(&[3, 2], vec![3, 0, 1, 1, 2, 3]).unwrap();
    check(|v| v[0].gather(1, &cols), [x]);
}

// ---- composites ----

#[test]
fn composite_softmax_of_affine_map() {
    // y = Σ softmax(x·w + b) ⊙ t, the expression of examples/tour.rs.
    let x = uniform(&[4, 3], 32, -1.0, 1.0);
    let w = uniform(&[3, 5], 33, -1.0, 1.0);
    let b = uniform(&[5], 34, -1.0, 1.0);
    let t = Var::constant(uniform(&[4, 5], 35, 0.0, 1.0));
    check(
        |v| {
            v[0].matmul(&v[1])?
                .add(&v[2])?
                .softmax(-1)?
                .mul(&t)?
                .sum_all()
        },
        [x, w, b],
    );
}

#[test]
fn composite_leaf_used_many_times() {
    // x appears four times: the gradient contributions must add up.
    let x = uniform(&[2, 3], 36, 0.5, 1.5);
    check(
        |v| {
            let x = &v[0];
            x.mul(x)?.add(&x.exp()?)?.div(&x.sqrt()?)
        },
        [x],
    );
}

#[test]
fn composite_with_layout_and_reductions() {
    let x = uniform(&[2, 3, 4], 37, -1.0, 1.0);
    check(
        |v| {
            let x = &v[0];
            let m = x.mean(&[1], true)?; // [2,1,4]
            let centred = x.sub(&m)?; // [2,3,4]
            let var = centred.mul(&centred)?.mean(&[1], true)?.add_scalar(1e-3)?;
            centred
                .div(&var.sqrt()?)?
                .permute(&[0, 2, 1])?
                .reshape(&[8, 3])?
                .log_softmax(1)?
                .max(0, false)
        },
        [x],
    );
}

#[test]
fn large_input_uses_random_directions() {
    use autograd::gradcheck::{gradcheck, CheckMode, GradcheckConfig};
    let x = uniform(&[20, 20], 38, -1.0, 1.0);
    let report = gradcheck(
        |v| v[0].mul(&v[0])?.softmax(0),
        &[x],
        &GradcheckConfig::default(),
    )
    .unwrap();
    assert_eq!(report.inputs[0].mode, CheckMode::Directions(6));
    assert!(report.passed(), "{report}");
}
