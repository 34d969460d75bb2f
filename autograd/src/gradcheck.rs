//! A reusable gradient checker: analytic gradients from `backward` against
//! central finite differences in `f64`.
//!
//! The scalar being differentiated is `L(x) = Σ_k f(x)_k · r_k` with a fixed,
//! seeded random `r` of the output's shape (a bare `Σ f(x)` would hide a
//! transposed or mis-indexed backward). For each input:
//! - small inputs (at most `full_jacobian_max_numel` elements): every element
//!   is perturbed, `∂L/∂x_j ≈ (L(x + ε e_j) − L(x − ε e_j)) / 2ε`, and compared
//!   with the analytic `d_x[j]`;
//! - larger inputs: `directions` random directions `v`, comparing the
//!   directional derivative `(L(x + ε v) − L(x − ε v)) / 2ε` with `⟨d_x, v⟩`.
//!
//! A value passes if `|analytic − numeric| ≤ atol + rtol · max(|analytic|, |numeric|)`.
//! The report names the worst value (relative to its allowance), its
//! multi-index (or direction number), and both numbers.
//!
//! ```
//! use autograd::gradcheck::{gradcheck, GradcheckConfig};
//! use tensor::Tensor;
//! let x = Tensor::<f64>::from_vec(&[2, 3], vec![0.1, -0.4, 0.7, 1.2, -0.9, 0.3]).unwrap();
//! let report = gradcheck(|v| v[0].exp()?.sum(&[1], false), &[x], &GradcheckConfig::default()).unwrap();
//! assert!(report.passed(), "{report}");
//! ```

use crate::error::{AutogradError, Result};
use crate::tape::no_grad;
use crate::var::Var;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use tensor::Tensor;

/// Step sizes, tolerances and sampling of a gradient check.
#[derive(Debug, Clone, PartialEq)]
pub struct GradcheckConfig {
    /// Finite-difference step `ε` (central differences). Default `1e-6`.
    pub eps: f64,
    /// Absolute tolerance. Default `1e-6`.
    pub atol: f64,
    /// Relative tolerance, on `max(|analytic|, |numeric|)`. Default `1e-5`.
    pub rtol: f64,
    /// Inputs with at most this many elements get the full Jacobian check
    /// (every element perturbed); larger ones get random directions. Default 128.
    pub full_jacobian_max_numel: usize,
    /// Number of random directions for large inputs. Default 6.
    pub directions: usize,
    /// Seed of `r` and of the random directions. Default `0x5eed`.
    pub seed: u64,
}

impl Default for GradcheckConfig {
    fn default() -> Self {
        GradcheckConfig {
            eps: 1e-6,
            atol: 1e-6,
            rtol: 1e-5,
            full_jacobian_max_numel: 128,
            directions: 6,
            seed: 0x5eed,
        }
    }
}

/// How one input was checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckMode {
    /// Every element perturbed.
    FullJacobian,
    /// This many random directions.
    Directions(usize),
}

/// The value with the largest `|analytic − numeric| / allowed` of one input.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// Multi-index of the element (full mode); empty in direction mode.
    pub index: Vec<usize>,
    /// Direction number (direction mode).
    pub direction: Option<usize>,
    pub analytic: f64,
    pub numeric: f64,
    /// `|analytic − numeric|`.
    pub error: f64,
    /// `atol + rtol · max(|analytic|, |numeric|)`.
    pub allowed: f64,
}

impl Mismatch {
    fn ratio(&self) -> f64 {
        if self.error.is_nan() {
            f64::INFINITY
        } else {
            self.error / self.allowed
        }
    }
}

/// The result for one input.
#[derive(Debug, Clone, PartialEq)]
pub struct InputReport {
    /// Position of the input in the `inputs` slice.
    pub input: usize,
    pub shape: Vec<usize>,
    pub mode: CheckMode,
    /// The worst value (`None` only for an empty input).
    pub worst: Option<Mismatch>,
    /// Values outside tolerance.
    pub failures: usize,
}

impl InputReport {
    pub fn passed(&self) -> bool {
        self.failures == 0
    }
}

/// The result of [`gradcheck`]: one entry per input.
#[derive(Debug, Clone, PartialEq)]
pub struct GradcheckReport {
    pub inputs: Vec<InputReport>,
}

impl GradcheckReport {
    /// `true` if every checked value is within tolerance.
    pub fn passed(&self) -> bool {
        self.inputs.iter().all(InputReport::passed)
    }

    /// The worst value over all inputs, with its input's report.
    pub fn worst(&self) -> Option<(&InputReport, &Mismatch)> {
        self.inputs
            .iter()
            .filter_map(|r| r.worst.as_ref().map(|w| (r, w)))
            .max_by(|a, b| a.1.ratio().total_cmp(&b.1.ratio()))
    }
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.direction {
            Some(d) => write!(f, "direction {d}")?,
            None => write!(f, "element {:?}", self.index)?,
        }
        write!(
            f,
            ": analytic {:.12e}, numeric {:.12e}, |diff| {:.3e} (allowed {:.3e})",
            self.analytic, self.numeric, self.error, self.allowed
        )
    }
}

impl fmt::Display for GradcheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.passed() { "passed" } else { "FAILED" };
        write!(f, "gradcheck {verdict}")?;
        if let Some((input, worst)) = self.worst() {
            write!(f, "; worst: input {} {worst}", input.input)?;
        }
        for r in &self.inputs {
            let mode = match r.mode {
                CheckMode::FullJacobian => "full Jacobian".to_string(),
                CheckMode::Directions(n) => format!("{n} random directions"),
            };
            write!(f, "\n  input {} {:?} ({mode}): ", r.input, r.shape)?;
            match &r.worst {
                Some(w) if r.passed() => write!(f, "ok, worst {w}")?,
                Some(w) => write!(f, "{} value(s) out of tolerance, worst {w}", r.failures)?,
                None => write!(f, "empty")?,
            }
        }
        Ok(())
    }
}

/// The function under test: inputs as `Var`s (leaves) in, one output out.
pub trait CheckedFn: Fn(&[Var<f64>]) -> Result<Var<f64>> {}
impl<F: Fn(&[Var<f64>]) -> Result<Var<f64>>> CheckedFn for F {}

/// Checks the gradient of `f` with respect to every input: analytic (from
/// `backward`) against central finite differences. Errors only if `f`
/// itself fails or the setup is wrong; a wrong gradient is a failed report.
pub fn gradcheck(
    f: impl CheckedFn,
    inputs: &[Tensor<f64>],
    config: &GradcheckConfig,
) -> Result<GradcheckReport> {
    let r = output_weights(&f, inputs, config)?;
    let analytic = analytic_gradients(&f, inputs, &r)?;
    compare_gradients(&f, inputs, &analytic, config)
}

/// `∂L/∂x_i` for every input by one `backward` (zeros for inputs the output
/// does not depend on), with `L = Σ f(x) · r`.
pub fn analytic_gradients(
    f: &impl CheckedFn,
    inputs: &[Tensor<f64>],
    r: &Tensor<f64>,
) -> Result<Vec<Tensor<f64>>> {
    let leaves: Vec<Var<f64>> = inputs.iter().map(|x| Var::leaf(x.clone())).collect();
    let y = f(&leaves)?;
    if y.requires_grad() {
        y.backward_with(r.clone())?;
    }
    Ok(leaves
        .iter()
        .zip(inputs)
        .map(|(leaf, x)| leaf.grad().unwrap_or_else(|| Tensor::zeros(x.shape())))
        .collect())
}

/// The fixed random `r` (uniform in `[-1, 1)`, from `config.seed`) of `f`'s
/// output shape.
pub fn output_weights(
    f: &impl CheckedFn,
    inputs: &[Tensor<f64>],
    config: &GradcheckConfig,
) -> Result<Tensor<f64>> {
    let y = evaluate(f, inputs)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    Ok(Tensor::from_fn(y.shape(), |_| rng.gen_range(-1.0..1.0)))
}

/// Compares given `analytic` gradients (one per input) with finite
/// differences of `L = Σ f(x) · r`. [`gradcheck`] calls it with the gradients
/// from `backward`; calling it directly lets a test check the checker.
pub fn compare_gradients(
    f: &impl CheckedFn,
    inputs: &[Tensor<f64>],
    analytic: &[Tensor<f64>],
    config: &GradcheckConfig,
) -> Result<GradcheckReport> {
    if analytic.len() != inputs.len() {
        return Err(AutogradError::Gradcheck {
            message: format!(
                "{} analytic gradients for {} inputs",
                analytic.len(),
                inputs.len()
            ),
        });
    }
    if config.eps.is_nan() || config.eps <= 0.0 {
        return Err(AutogradError::Gradcheck {
            message: format!("eps must be positive, got {}", config.eps),
        });
    }
    let r = output_weights(f, inputs, config)?;
    let loss = |xs: &[Tensor<f64>]| -> Result<f64> {
        let y = evaluate(f, xs)?;
        if y.shape() != r.shape() {
            return Err(AutogradError::Gradcheck {
                message: format!(
                    "output shape changed from {:?} to {:?} under perturbation",
                    r.shape(),
                    y.shape()
                ),
            });
        }
        Ok(y.data().iter().zip(r.data()).map(|(a, b)| a * b).sum())
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0xd1ec_7105);
    let mut reports = Vec::with_capacity(inputs.len());
    for (i, (x, d_x)) in inputs.iter().zip(analytic).enumerate() {
        if d_x.shape() != x.shape() {
            return Err(AutogradError::Gradcheck {
                message: format!(
                    "analytic gradient of input {i} has shape {:?}, the input {:?}",
                    d_x.shape(),
                    x.shape()
                ),
            });
        }
        let mut perturbed: Vec<Tensor<f64>> = inputs.to_vec();
        let mut central = |direction: &dyn Fn(usize) -> f64| -> Result<f64> {
            let step = |sign: f64, xs: &mut Vec<Tensor<f64>>| {
                let values = xs[i].data_mut();
                for (j, (v, &x0)) in values.iter_mut().zip(x.data()).enumerate() {
                    *v = x0 + sign * config.eps * direction(j);
                }
            };
            step(1.0, &mut perturbed);
            let plus = loss(&perturbed)?;
            step(-1.0, &mut perturbed);
            let minus = loss(&perturbed)?;
            Ok((plus - minus) / (2.0 * config.eps))
        };
        let mut report = InputReport {
            input: i,
            shape: x.shape().to_vec(),
            mode: CheckMode::FullJacobian,
            worst: None,
            failures: 0,
        };
        let record = |report: &mut InputReport, m: Mismatch| {
            if m.error.is_nan() || m.error > m.allowed {
                report.failures += 1;
            }
            if report.worst.as_ref().is_none_or(|w| m.ratio() > w.ratio()) {
                report.worst = Some(m);
            }
        };
        if x.numel() <= config.full_jacobian_max_numel {
            for j in 0..x.numel() {
                let numeric = central(&|k| if k == j { 1.0 } else { 0.0 })?;
                let m = mismatch(d_x.data()[j], numeric, config);
                record(
                    &mut report,
                    Mismatch {
                        index: unravel(j, x.shape()),
                        ..m
                    },
                );
            }
        } else {
            report.mode = CheckMode::Directions(config.directions);
            for d in 0..config.directions {
                let v: Vec<f64> = (0..x.numel()).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let numeric = central(&|k| v[k])?;
                let analytic: f64 = d_x.data().iter().zip(&v).map(|(g, v)| g * v).sum();
                let m = mismatch(analytic, numeric, config);
                record(
                    &mut report,
                    Mismatch {
                        direction: Some(d),
                        ..m
                    },
                );
            }
        }
        reports.push(report);
    }
    Ok(GradcheckReport { inputs: reports })
}

fn mismatch(analytic: f64, numeric: f64, config: &GradcheckConfig) -> Mismatch {
    Mismatch {
        index: Vec::new(),
        direction: None,
        analytic,
        numeric,
        error: (analytic - numeric).abs(),
        allowed: config.atol + config.rtol * analytic.abs().max(numeric.abs()),
    }
}

/// `f` on constants, recording nothing.
fn evaluate(f: &impl CheckedFn, inputs: &[Tensor<f64>]) -> Result<Tensor<f64>> {
    no_grad(|| {
        let xs: Vec<Var<f64>> = inputs.iter().map(|x| Var::constant(x.clone())).collect();
        Ok(f(&xs)?.into_value())
    })
}

/// The multi-index of row-major flat index `flat` in `shape`.
fn unravel(mut flat: usize, shape: &[usize]) -> Vec<usize> {
    let mut index = vec![0; shape.len()];
    for (axis, &n) in shape.iter().enumerate().rev() {
        index[axis] = flat % n;
        flat /= n;
    }
    index
}
