//! Helpers shared by the integration tests.
#![allow(dead_code)]

use autograd::gradcheck::{gradcheck, CheckedFn, GradcheckConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

/// Uniform values in `[lo, hi)` from a fixed seed.
pub fn uniform(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

/// Uniform values with `|x|` in `[0.2, 1.5)` and a random sign: away from
/// the kinks of relu and abs at 0.
pub fn signed_away_from_zero(shape: &[usize], seed: u64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| {
        let magnitude = rng.gen_range(0.2..1.5);
        if rng.gen_bool(0.5) {
            magnitude
        } else {
            -magnitude
        }
    })
}

/// Runs the default gradient check and fails the test with its report.
pub fn check<const N: usize>(f: impl CheckedFn, inputs: [Tensor<f64>; N]) {
    let report = gradcheck(f, &inputs, &GradcheckConfig::default()).expect("f runs");
    assert!(report.passed(), "{report}");
}
