//! Batch normalisation over `(batch, spatial…)` per channel, train and eval
//! mode, forward and backward.
//!
//! # Math
//!
//! `x [B, C, …]` (rank 2 to 5, e.g. `[B, C, H, W]` or `[B, C, D, H, W]`),
//! per-channel affine `γ = weight [C]`, `β = bias [C]`, `N = B · Π spatial`.
//!
//! ```text
//! train: μ = (1/N) Σ x,   σ² = (1/N) Σ (x − μ)²  (biased),   r = 1/√(σ² + eps)
//!        y = (x − μ)·r·γ + β,   evaluated as  y = x·α + (β − μ·α),  α = r·γ
//!        returned for the running-stat update: μ and the unbiased σ²·N/(N − 1)
//! eval:  the same with μ = running_mean, σ² = running_var
//! ```
//!
//! Backward (`x̂ = (x − μ)·r`):
//!
//! ```text
//! dβ = Σ dy,   dγ = Σ dy·x̂
//! train: dx = γ·r·(dy − dβ/N − x̂·dγ/N)       (μ and σ² depend on x)
//! eval:  dx = γ·r·dy                           (running statistics are constants)
//! ```
//!
//! PyTorch: `F.batch_norm(x, running_mean, running_var, weight, bias,
//! training=True|False, momentum=0.1, eps=1e-5)` (`nn.BatchNorm2d/3d`). The
//! momentum update `running ← (1 − 0.1)·running + 0.1·batch_stat` is the
//! caller's (layers), from the returned `mean` and `var_unbiased`. Sums are
//! accumulated in f64, two-pass (mean, then squared deviations), as ATen's CPU
//! kernel does.

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::Tensor;
use rayon::prelude::*;

/// PyTorch's default `eps` of BatchNorm.
pub const BN_EPS: f64 = 1e-5;

/// Result of a train-mode forward.
#[derive(Clone, Debug)]
pub struct BatchNormTrain<T: Element> {
    /// The normalised output, shaped like `x`.
    pub out: Tensor<T>,
    /// `[C]` batch mean μ (saved for backward, and for the running mean).
    pub mean: Tensor<T>,
    /// `[C]` unbiased batch variance `σ²·N/(N − 1)`, for the running variance.
    pub var_unbiased: Tensor<T>,
    /// `[C]` `1/√(σ² + eps)` with the biased σ² (saved for backward).
    pub inv_std: Tensor<T>,
}

/// `(B, C, spatial size)` after checking `x` and every `[C]` parameter.
fn check(op: &'static str, x: &[usize], params: &[&[usize]]) -> Result<(usize, usize, usize)> {
    if !(2..=5).contains(&x.len()) {
        return Err(TensorError::BadRank {
            op,
            shape: x.to_vec(),
            expected: "rank 2 to 5 [B, C, spatial…]".into(),
        });
    }
    let c = x[1];
    for p in params {
        if *p != [c] {
            return Err(TensorError::ShapeMismatch {
                op,
                lhs: p.to_vec(),
                rhs: x.to_vec(),
                expected: format!("per-channel parameter of shape [{c}]"),
            });
        }
    }
    Ok((x[0], c, x[2..].iter().product()))
}

fn check_eps(op: &'static str, eps: f64) -> Result<()> {
    if !(eps >= 0.0 && eps.is_finite()) {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("eps must be finite and ≥ 0, got {eps}"),
        });
    }
    Ok(())
}

/// Applies `f(sum_so_far, x, dy)` over every element of channel `c`,
/// accumulating a pair of f64 sums.
fn channel_sums<T: Element>(
    x: &[T],
    dy: Option<&[T]>,
    (batch, channels, spatial): (usize, usize, usize),
    c: usize,
    f: impl Fn(&mut (f64, f64), f64, f64),
) -> (f64, f64) {
    let mut acc = (0.0, 0.0);
    for b in 0..batch {
        let start = (b * channels + c) * spatial;
        let xs = &x[start..start + spatial];
        match dy {
            Some(dy) => {
                for (&xv, &g) in xs.iter().zip(&dy[start..start + spatial]) {
                    f(&mut acc, xv.as_f64(), g.as_f64());
                }
            }
            None => xs.iter().for_each(|&xv| f(&mut acc, xv.as_f64(), 0.0)),
        }
    }
    acc
}

/// `y[b, c, ·] = x[b, c, ·]·alpha[c] + beta[c]`, parallel over `(b, c)` planes.
fn affine<T: Element>(x: &[T], alpha: &[T], beta: &[T], spatial: usize) -> Vec<T> {
    let channels = alpha.len();
    let mut y = crate::pool::zeroed(x.len());
    if spatial == 0 {
        return y;
    }
    y.par_chunks_mut(spatial)
        .zip(x.par_chunks(spatial))
        .enumerate()
        .for_each(|(plane, (ys, xs))| {
            let (a, b) = (alpha[plane % channels], beta[plane % channels]);
            for (y, &x) in ys.iter_mut().zip(xs) {
                *y = x * a + b;
            }
        });
    y
}

fn vector<T: Element>(values: impl IntoIterator<Item = T>) -> Tensor<T> {
    let v: Vec<T> = values.into_iter().collect();
    let n = v.len();
    Tensor::from_vec(&[n], v).expect("length matches")
}

/// Train-mode batch norm: normalise with the batch statistics (see the module docs).
///
/// `x [B, C, …]`, `weight`, `bias [C]`. Errors on a rank outside 2..=5,
/// parameters not of shape `[C]`, a bad `eps`, or fewer than 2 values per
/// channel (PyTorch: "Expected more than 1 value per channel when training").
pub fn batch_norm_train<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: &Tensor<T>,
    eps: f64,
) -> Result<BatchNormTrain<T>> {
    let op = "batch_norm_train";
    let dims = check(op, x.shape(), &[weight.shape(), bias.shape()])?;
    check_eps(op, eps)?;
    let (batch, channels, spatial) = dims;
    let n = batch * spatial;
    if n < 2 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "expected more than 1 value per channel when training, got input {:?}",
                x.shape()
            ),
        });
    }
    let stats: Vec<(f64, f64)> = (0..channels)
        .into_par_iter()
        .map(|c| {
            let (sum, _) = channel_sums(x.data(), None, dims, c, |a, v, _| a.0 += v);
            let mean = sum / n as f64;
            let (sq, _) = channel_sums(x.data(), None, dims, c, |a, v, _| {
                a.0 += (v - mean) * (v - mean)
            });
            (mean, sq)
        })
        .collect();
    let mean = vector(stats.iter().map(|&(m, _)| T::of(m)));
    let inv_std = vector(
        stats
            .iter()
            .map(|&(_, sq)| T::of(1.0 / (sq / n as f64 + eps).sqrt())),
    );
    let var_unbiased = vector(stats.iter().map(|&(_, sq)| T::of(sq / (n - 1) as f64)));
    let alpha: Vec<T> = (0..channels)
        .map(|c| inv_std.data()[c] * weight.data()[c])
        .collect();
    let beta: Vec<T> = (0..channels)
        .map(|c| bias.data()[c] - mean.data()[c] * alpha[c])
        .collect();
    let out = Tensor::from_vec(x.shape(), affine(x.data(), &alpha, &beta, spatial))?;
    Ok(BatchNormTrain {
        out,
        mean,
        var_unbiased,
        inv_std,
    })
}

/// Backward of [`batch_norm_train`]: `(d_x, d_weight, d_bias)`, from the saved
/// batch `mean` and `inv_std`.
pub fn batch_norm_train_backward<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    mean: &Tensor<T>,
    inv_std: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "batch_norm_train_backward";
    let dims = check(
        op,
        x.shape(),
        &[weight.shape(), mean.shape(), inv_std.shape()],
    )?;
    check_same_shape(op, x, d_out)?;
    let (batch, channels, spatial) = dims;
    let n = (batch * spatial) as f64;
    // Per channel: Σ dy and Σ dy·(x − μ).
    let sums: Vec<(f64, f64)> = (0..channels)
        .into_par_iter()
        .map(|c| {
            let m = mean.data()[c].as_f64();
            channel_sums(x.data(), Some(d_out.data()), dims, c, |a, v, g| {
                a.0 += g;
                a.1 += g * (v - m);
            })
        })
        .collect();
    let d_bias = vector(sums.iter().map(|&(s, _)| T::of(s)));
    let d_weight = vector(
        sums.iter()
            .zip(inv_std.data())
            .map(|(&(_, dot), &r)| T::of(dot * r.as_f64())),
    );
    // dx = (dy − Σdy/N − (x − μ)·k)·r·γ with k = Σ dy·(x − μ) · r² / N
    let mut d_x = vec![T::zero(); x.numel()];
    if spatial > 0 {
        d_x.par_chunks_mut(spatial)
            .enumerate()
            .for_each(|(plane, dxs)| {
                let c = plane % channels;
                let r = inv_std.data()[c].as_f64();
                let (sum, dot) = sums[c];
                let (m, mean_dy, k) = (mean.data()[c].as_f64(), sum / n, dot * r * r / n);
                let scale = r * weight.data()[c].as_f64();
                let xs = &x.data()[plane * spatial..][..spatial];
                let gs = &d_out.data()[plane * spatial..][..spatial];
                for ((d, &xv), &g) in dxs.iter_mut().zip(xs).zip(gs) {
                    let centred = xv.as_f64() - m;
                    *d = T::of((g.as_f64() - mean_dy - centred * k) * scale);
                }
            });
    }
    Ok((Tensor::from_vec(x.shape(), d_x)?, d_weight, d_bias))
}

/// Eval-mode batch norm: normalise with the running statistics.
///
/// `y = x·α + (β − running_mean·α)` with `α = γ/√(running_var + eps)`.
/// Errors on a rank outside 2..=5, parameters not of shape `[C]` or a bad `eps`.
pub fn batch_norm_eval<T: Element>(
    x: &Tensor<T>,
    running_mean: &Tensor<T>,
    running_var: &Tensor<T>,
    weight: &Tensor<T>,
    bias: &Tensor<T>,
    eps: f64,
) -> Result<Tensor<T>> {
    let op = "batch_norm_eval";
    let (_, channels, spatial) = check(
        op,
        x.shape(),
        &[
            running_mean.shape(),
            running_var.shape(),
            weight.shape(),
            bias.shape(),
        ],
    )?;
    check_eps(op, eps)?;
    let inv_std = eval_inv_std(running_var, eps);
    let alpha: Vec<T> = (0..channels)
        .map(|c| inv_std[c] * weight.data()[c])
        .collect();
    let beta: Vec<T> = (0..channels)
        .map(|c| bias.data()[c] - running_mean.data()[c] * alpha[c])
        .collect();
    Tensor::from_vec(x.shape(), affine(x.data(), &alpha, &beta, spatial))
}

fn eval_inv_std<T: Element>(running_var: &Tensor<T>, eps: f64) -> Vec<T> {
    running_var
        .data()
        .iter()
        .map(|&v| T::of(1.0 / (v.as_f64() + eps).sqrt()))
        .collect()
}

/// Backward of [`batch_norm_eval`]: `(d_x, d_weight, d_bias)`; the running
/// statistics are constants.
pub fn batch_norm_eval_backward<T: Element>(
    x: &Tensor<T>,
    running_mean: &Tensor<T>,
    running_var: &Tensor<T>,
    weight: &Tensor<T>,
    eps: f64,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "batch_norm_eval_backward";
    let dims = check(
        op,
        x.shape(),
        &[running_mean.shape(), running_var.shape(), weight.shape()],
    )?;
    check_eps(op, eps)?;
    check_same_shape(op, x, d_out)?;
    let (_, channels, spatial) = dims;
    let inv_std = eval_inv_std(running_var, eps);
    let sums: Vec<(f64, f64)> = (0..channels)
        .into_par_iter()
        .map(|c| {
            let m = running_mean.data()[c].as_f64();
            channel_sums(x.data(), Some(d_out.data()), dims, c, |a, v, g| {
                a.0 += g;
                a.1 += g * (v - m);
            })
        })
        .collect();
    let d_bias = vector(sums.iter().map(|&(s, _)| T::of(s)));
    let d_weight = vector(
        sums.iter()
            .zip(&inv_std)
            .map(|(&(_, dot), &r)| T::of(dot * r.as_f64())),
    );
    let scale: Vec<T> = (0..channels)
        .map(|c| inv_std[c] * weight.data()[c])
        .collect();
    let zero = vec![T::zero(); channels];
    let d_x = affine(d_out.data(), &scale, &zero, spatial);
    Ok((Tensor::from_vec(x.shape(), d_x)?, d_weight, d_bias))
}

fn check_same_shape<T: Element>(op: &'static str, x: &Tensor<T>, d_out: &Tensor<T>) -> Result<()> {
    if x.shape() != d_out.shape() {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.shape().to_vec(),
            rhs: x.shape().to_vec(),
            expected: "d_out shaped like x".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nn_test_util::{assert_close, check_gradient, random};

    #[test]
    fn train_forward_hand_computed() {
        // One channel, values 1..4 over B = 2, spatial 2: μ = 2.5, σ² = 1.25,
        // unbiased 5/3; γ = 2, β = 1.
        let x = Tensor::<f64>::from_vec(&[2, 1, 1, 2], vec![1., 2., 3., 4.]).unwrap();
        let (w, b) = (
            Tensor::from_vec(&[1], vec![2.]).unwrap(),
            Tensor::from_vec(&[1], vec![1.]).unwrap(),
        );
        let r = batch_norm_train(&x, &w, &b, 0.0).unwrap();
        assert_eq!(r.mean.data(), &[2.5]);
        assert!((r.var_unbiased.data()[0] - 5.0 / 3.0).abs() < 1e-15);
        let s = 1.25f64.sqrt();
        let expected: Vec<f64> = [1., 2., 3., 4.]
            .iter()
            .map(|v| (v - 2.5) / s * 2.0 + 1.0)
            .collect();
        assert_close(
            "bn train",
            &r.out,
            &Tensor::from_vec(&[2, 1, 1, 2], expected).unwrap(),
            1e-15,
        );
        // eps is honoured
        let r = batch_norm_train(&x, &w, &b, 1e-5).unwrap();
        assert!((r.inv_std.data()[0] - 1.0 / (1.25f64 + 1e-5).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn eval_forward_hand_computed() {
        let x = Tensor::<f64>::from_vec(&[1, 2, 1, 1, 2], vec![1., 2., 3., 4.]).unwrap();
        let rm = Tensor::from_vec(&[2], vec![1., -1.]).unwrap();
        let rv = Tensor::from_vec(&[2], vec![4., 0.25]).unwrap();
        let w = Tensor::from_vec(&[2], vec![1., 2.]).unwrap();
        let b = Tensor::from_vec(&[2], vec![0., 0.5]).unwrap();
        let y = batch_norm_eval(&x, &rm, &rv, &w, &b, 0.0).unwrap();
        // channel 0: (x − 1)/2; channel 1: (x + 1)/0.5·2 + 0.5
        assert_eq!(y.data(), &[0., 0.5, 16.5, 20.5]);
    }

    #[test]
    fn train_gradients_match_finite_differences() {
        for shape in [[2, 3, 2, 3].as_slice(), [2, 2, 3, 1, 2].as_slice()] {
            let x = random(shape, 1, -2.0, 2.0);
            let w = random(&[shape[1]], 2, 0.5, 1.5);
            let b = random(&[shape[1]], 3, -1.0, 1.0);
            let fwd = batch_norm_train(&x, &w, &b, BN_EPS).unwrap();
            let r = random(shape, 4, -1.0, 1.0);
            let (dx, dw, db) =
                batch_norm_train_backward(&x, &w, &fwd.mean, &fwd.inv_std, &r).unwrap();
            check_gradient("bn d_x", &x, &dx, &r, |x| {
                batch_norm_train(x, &w, &b, BN_EPS).unwrap().out
            });
            check_gradient("bn d_w", &w, &dw, &r, |w| {
                batch_norm_train(&x, w, &b, BN_EPS).unwrap().out
            });
            check_gradient("bn d_b", &b, &db, &r, |b| {
                batch_norm_train(&x, &w, b, BN_EPS).unwrap().out
            });
        }
    }

    #[test]
    fn eval_gradients_match_finite_differences() {
        let shape = [2, 3, 2, 2, 3];
        let x = random(&shape, 5, -2.0, 2.0);
        let rm = random(&[3], 6, -1.0, 1.0);
        let rv = random(&[3], 7, 0.5, 2.0);
        let w = random(&[3], 8, 0.5, 1.5);
        let b = random(&[3], 9, -1.0, 1.0);
        let r = random(&shape, 10, -1.0, 1.0);
        let (dx, dw, db) = batch_norm_eval_backward(&x, &rm, &rv, &w, BN_EPS, &r).unwrap();
        let f = |x: &Tensor<f64>, w: &Tensor<f64>, b: &Tensor<f64>| {
            batch_norm_eval(x, &rm, &rv, w, b, BN_EPS).unwrap()
        };
        check_gradient("bn eval d_x", &x, &dx, &r, |x| f(x, &w, &b));
        check_gradient("bn eval d_w", &w, &dw, &r, |w| f(&x, w, &b));
        check_gradient("bn eval d_b", &b, &db, &r, |b| f(&x, &w, b));
    }

    #[test]
    fn f32_matches_f64() {
        let x = random(&[2, 4, 3, 50, 7], 11, -3.0, 5.0);
        let w = random(&[4], 12, 0.5, 1.5);
        let b = random(&[4], 13, -1.0, 1.0);
        let exact = batch_norm_train(&x, &w, &b, BN_EPS).unwrap();
        let single = batch_norm_train(&x.cast::<f32>(), &w.cast(), &b.cast(), BN_EPS).unwrap();
        assert_close("bn f32 out", &single.out.cast::<f64>(), &exact.out, 1e-5);
        assert_close(
            "bn f32 var",
            &single.var_unbiased.cast::<f64>(),
            &exact.var_unbiased,
            1e-6,
        );
    }

    #[test]
    fn bad_arguments_are_errors() {
        let c = Tensor::<f32>::ones(&[3]);
        let x = Tensor::<f32>::zeros(&[2, 3, 4, 4]);
        assert!(batch_norm_train(&Tensor::zeros(&[3]), &c, &c, BN_EPS).is_err());
        assert!(batch_norm_train(&Tensor::zeros(&[1, 3, 1, 1, 1, 1]), &c, &c, BN_EPS).is_err());
        assert!(batch_norm_train(&x, &Tensor::ones(&[2]), &c, BN_EPS).is_err());
        assert!(batch_norm_train(&Tensor::zeros(&[1, 3, 1, 1]), &c, &c, BN_EPS).is_err());
        assert!(batch_norm_train(&x, &c, &c, f64::NAN).is_err());
        assert!(batch_norm_eval(&x, &c, &Tensor::ones(&[4]), &c, &c, BN_EPS).is_err());
        let fwd = batch_norm_train(&x, &c, &c, BN_EPS).unwrap();
        let bad = Tensor::zeros(&[2, 3, 4, 3]);
        assert!(batch_norm_train_backward(&x, &c, &fwd.mean, &fwd.inv_std, &bad).is_err());
        assert!(batch_norm_eval_backward(&x, &c, &c, &c, BN_EPS, &bad).is_err());
    }
}
