//! Test helpers for the kernel modules: seeded random tensors and a central
//! finite-difference check of a backward function.
//!
//! The check uses the loss `L(x) = Σ f(x) ⊙ r` with a fixed random `r`, so the
//! analytic gradient is `backward(d_out = r)`; a bare `Σ f(x)` would hide a
//! transposed or mis-indexed backward.

use crate::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A tensor of uniform values in `[lo, hi)` from a seeded ChaCha8 stream.
pub(crate) fn random(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

/// Asserts that `backward(r)` matches the central finite difference of
/// `L(x) = Σ f(x) ⊙ r` with respect to every element of `x`.
///
/// `f` is the forward as a function of the one input under test (others held
/// fixed by the closure); `backward` maps `d_out` to the gradient of that input.
/// Panics (this is a test) with the first mismatching element.
pub(crate) fn check_gradient(
    name: &str,
    x: &Tensor<f64>,
    f: impl Fn(&Tensor<f64>) -> Tensor<f64>,
    backward: impl Fn(&Tensor<f64>) -> Tensor<f64>,
) {
    const STEP: f64 = 1e-6;
    const TOLERANCE: f64 = 1e-6;
    let out = f(x);
    let r = random(out.shape(), 0x5eed ^ out.numel() as u64, -1.0, 1.0);
    let loss = |t: &Tensor<f64>| -> f64 {
        let y = f(t);
        assert_eq!(y.shape(), r.shape(), "{name}: forward changed shape");
        y.data().iter().zip(r.data()).map(|(a, b)| a * b).sum()
    };
    let analytic = backward(&r);
    assert_eq!(
        analytic.shape(),
        x.shape(),
        "{name}: gradient has the wrong shape"
    );
    let mut probe = x.clone();
    for i in 0..x.numel() {
        let original = probe.data()[i];
        probe.data_mut()[i] = original + STEP;
        let up = loss(&probe);
        probe.data_mut()[i] = original - STEP;
        let down = loss(&probe);
        probe.data_mut()[i] = original;
        let numeric = (up - down) / (2.0 * STEP);
        let got = analytic.data()[i];
        let scale = numeric.abs().max(got.abs()).max(1.0);
        assert!(
            (numeric - got).abs() <= TOLERANCE * scale,
            "{name}: d/dx[{i}] analytic {got} vs finite difference {numeric}"
        );
    }
}

/// Asserts two tensors have the same shape and agree to `tolerance` (absolute).
pub(crate) fn assert_close<T: crate::Element>(got: &Tensor<T>, want: &Tensor<T>, tolerance: f64) {
    assert_eq!(got.shape(), want.shape(), "shapes differ");
    for (i, (g, w)) in got.data().iter().zip(want.data()).enumerate() {
        let (g, w) = (g.as_f64(), w.as_f64());
        assert!(
            (g - w).abs() <= tolerance || (g.is_nan() && w.is_nan()),
            "element {i}: got {g}, want {w} (tolerance {tolerance})"
        );
    }
}

/// Shorthand for a tensor from literal values.
pub(crate) fn t64(shape: &[usize], data: &[f64]) -> Tensor<f64> {
    Tensor::from_vec(shape, data.to_vec()).expect("literal tensor has a matching length")
}
