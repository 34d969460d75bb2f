//! Test helpers shared by the network-kernel tests (conv, batch_norm,
//! grid_sample, interpolate): seeded random tensors, central finite
//! differences of `loss = sum(f(x) · r)`, and closeness assertions.

use crate::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A tensor with entries uniform in `[lo, hi)`, reproducible from `seed`.
pub fn random(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

/// `sum(a · b)` over all elements.
pub fn dot(a: &Tensor<f64>, b: &Tensor<f64>) -> f64 {
    assert_eq!(a.shape(), b.shape(), "dot: shapes differ");
    a.data().iter().zip(b.data()).map(|(x, y)| x * y).sum()
}

/// Central finite differences of `loss(x) = sum(f(x) · r)` with respect to
/// every element of `x` (step `h`), compared against `analytic`.
pub fn check_gradient(
    name: &str,
    x: &Tensor<f64>,
    analytic: &Tensor<f64>,
    r: &Tensor<f64>,
    f: impl Fn(&Tensor<f64>) -> Tensor<f64>,
) {
    assert_eq!(x.shape(), analytic.shape(), "{name}: gradient shape");
    let h = 1e-6;
    let mut probe = x.clone();
    for i in 0..x.numel() {
        let orig = probe.data()[i];
        probe.data_mut()[i] = orig + h;
        let plus = dot(&f(&probe), r);
        probe.data_mut()[i] = orig - h;
        let minus = dot(&f(&probe), r);
        probe.data_mut()[i] = orig;
        let numeric = (plus - minus) / (2.0 * h);
        let got = analytic.data()[i];
        assert!(
            (numeric - got).abs() <= 1e-6 * (1.0 + numeric.abs()),
            "{name}: element {i}: finite difference {numeric} vs analytic {got}"
        );
    }
}

/// Asserts `|a − b| ≤ tol · (1 + |b|)` element-wise, naming the first bad index.
pub fn assert_close<T: crate::Element>(name: &str, a: &Tensor<T>, b: &Tensor<T>, tol: f64) {
    assert_eq!(a.shape(), b.shape(), "{name}: shapes differ");
    for (i, (x, y)) in a.data().iter().zip(b.data()).enumerate() {
        let (x, y) = (x.as_f64(), y.as_f64());
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{name}: element {i}: {x} vs {y} (shape {:?})",
            a.shape()
        );
    }
}
