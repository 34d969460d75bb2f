//! The gradient checker must not pass silently: it is compared against known
//! derivatives and fed deliberately wrong gradients.

use crate::common;

use autograd::gradcheck::{
    analytic_gradients, compare_gradients, gradcheck, output_weights, CheckMode, GradcheckConfig,
};
use autograd::Var;
use common::uniform;
use tensor::Tensor;

fn cube(v: &[Var<f64>]) -> autograd::Result<Var<f64>> {
    v[0].mul(&v[0])?.mul(&v[0])
}

#[test]
fn analytic_gradient_of_a_cube_is_three_x_squared_times_r() {
    let x = uniform(&[2, 3], 1, -1.0, 1.0);
    let config = GradcheckConfig::default();
    let r = output_weights(&cube, std::slice::from_ref(&x), &config).unwrap();
    let grads = analytic_gradients(&cube, std::slice::from_ref(&x), &r).unwrap();
    for ((g, xv), rv) in grads[0].data().iter().zip(x.data()).zip(r.data()) {
        let expected = 3.0 * xv * xv * rv;
        assert!((g - expected).abs() < 1e-12, "{g} vs {expected}");
    }
    // r is a fixed, non-trivial weighting (not all ones).
    assert!(r.data().iter().any(|v| (v - 1.0).abs() > 0.1));
    assert_eq!(r, output_weights(&cube, &[x], &config).unwrap());
}

#[test]
fn a_perturbed_gradient_fails_and_the_report_names_the_element() {
    let x = uniform(&[2, 3], 2, -1.0, 1.0);
    let y = uniform(&[3], 3, -1.0, 1.0);
    let f = |v: &[Var<f64>]| v[0].mul(&v[1])?.exp();
    let config = GradcheckConfig::default();
    let inputs = [x, y];
    let r = output_weights(&f, &inputs, &config).unwrap();
    let mut grads = analytic_gradients(&f, &inputs, &r).unwrap();
    let honest = compare_gradients(&f, &inputs, &grads, &config).unwrap();
    assert!(honest.passed(), "{honest}");

    // A 1e-3 error in one element of the second input's gradient.
    grads[1].data_mut()[2] += 1e-3;
    let report = compare_gradients(&f, &inputs, &grads, &config).unwrap();
    assert!(!report.passed());
    assert!(report.inputs[0].passed());
    assert_eq!(report.inputs[1].failures, 1);
    let (input, worst) = report.worst().unwrap();
    assert_eq!(input.input, 1);
    assert_eq!(worst.index, vec![2]);
    assert!(
        (worst.analytic - worst.numeric - 1e-3).abs() < 1e-6,
        "{worst}"
    );
    let text = report.to_string();
    assert!(
        text.contains("FAILED") && text.contains("element [2]"),
        "{text}"
    );
}

#[test]
fn a_transposed_gradient_fails() {
    // The classic bug a bare Σ f(x) would hide: with r-weighting, the
    // gradient of a [3,3] matmul input in transposed layout is wrong.
    let a = uniform(&[3, 3], 4, -1.0, 1.0);
    let b = uniform(&[3, 3], 5, -1.0, 1.0);
    let f = |v: &[Var<f64>]| v[0].matmul(&v[1]);
    let config = GradcheckConfig::default();
    let inputs = [a, b];
    let r = output_weights(&f, &inputs, &config).unwrap();
    let mut grads = analytic_gradients(&f, &inputs, &r).unwrap();
    grads[0] = grads[0].transposed();
    let report = compare_gradients(&f, &inputs, &grads, &config).unwrap();
    assert!(!report.passed(), "{report}");
    assert!(report.inputs[1].passed());
}

#[test]
fn directional_mode_catches_an_error_too() {
    let x = uniform(&[16, 16], 6, -1.0, 1.0);
    let f = |v: &[Var<f64>]| v[0].exp()?.sum(&[1], false);
    let config = GradcheckConfig::default();
    let inputs = [x];
    let r = output_weights(&f, &inputs, &config).unwrap();
    let mut grads = analytic_gradients(&f, &inputs, &r).unwrap();
    let honest = compare_gradients(&f, &inputs, &grads, &config).unwrap();
    assert_eq!(honest.inputs[0].mode, CheckMode::Directions(6));
    assert!(honest.passed(), "{honest}");
    grads[0].data_mut()[100] *= 1.01;
    let report = compare_gradients(&f, &inputs, &grads, &config).unwrap();
    assert!(!report.passed(), "{report}");
    assert!(report.worst().unwrap().1.direction.is_some());
}

#[test]
fn a_missing_gradient_path_fails() {
    // f detaches one use of x: backward sees only half of d(x·x)/dx.
    let x = uniform(&[2, 2], 7, 0.5, 1.5);
    let report = gradcheck(
        |v| v[0].detach().mul(&v[0]),
        &[x],
        &GradcheckConfig::default(),
    )
    .unwrap();
    assert!(!report.passed(), "{report}");
}

#[test]
fn setup_errors_are_reported() {
    let x = uniform(&[2], 8, 0.0, 1.0);
    let f = |v: &[Var<f64>]| v[0].exp();
    let bad = compare_gradients(
        &f,
        std::slice::from_ref(&x),
        &[],
        &GradcheckConfig::default(),
    );
    assert!(matches!(
        bad,
        Err(autograd::AutogradError::Gradcheck { .. })
    ));
    let wrong_shape = compare_gradients(
        &f,
        std::slice::from_ref(&x),
        &[Tensor::zeros(&[3])],
        &GradcheckConfig::default(),
    );
    assert!(wrong_shape.is_err());
    let zero_eps = GradcheckConfig {
        eps: 0.0,
        ..GradcheckConfig::default()
    };
    assert!(gradcheck(f, &[x], &zero_eps).is_err());
}

/// The transpose of a square matrix.
trait Transpose {
    fn transposed(&self) -> Self;
}

impl Transpose for Tensor<f64> {
    fn transposed(&self) -> Self {
        let n = self.shape()[0];
        Tensor::from_fn(self.shape(), |i| self.data()[(i % n) * n + i / n])
    }
}
