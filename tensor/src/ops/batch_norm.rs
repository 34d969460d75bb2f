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
use crate::ops::simd::simd_dispatch;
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

/// Independent f64 accumulators of the per-channel sums: the element order
/// within a plane is fixed (element `i` goes to lane `i % LANES`, lanes added
/// in order at the end of the plane), so the sums do not depend on the thread
/// count, and the lanes break the one-add-per-element latency chain so the
/// loop vectorises (the widening `as_f64` is one conversion per element, kept
/// for ATen's f64 accuracy).
const LANES: usize = 8;

/// `Σ_i f(a_i, b_i)` over one plane (`a`, `b` of equal length) in [`LANES`]
/// f64 lanes (see there), a pair of sums at once, each with its own lanes:
/// one pass over the data. Fixed-size chunks so the loop vectorises.
#[inline(always)]
fn plane_sum<T: Element>(a: &[T], b: &[T], f: impl Fn(T, T) -> (f64, f64)) -> (f64, f64) {
    debug_assert_eq!(a.len(), b.len());
    let (mut first, mut second) = ([0.0f64; LANES], [0.0f64; LANES]);
    let (a_chunks, b_chunks) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (a_rest, b_rest) = (a_chunks.remainder(), b_chunks.remainder());
    for (av, bv) in a_chunks.zip(b_chunks) {
        for l in 0..LANES {
            let (u, v) = f(av[l], bv[l]);
            first[l] += u;
            second[l] += v;
        }
    }
    let mut total = (0.0, 0.0);
    for l in 0..LANES {
        total.0 += first[l];
        total.1 += second[l];
    }
    for (&u, &v) in a_rest.iter().zip(b_rest) {
        let (p, q) = f(u, v);
        total.0 += p;
        total.1 += q;
    }
    total
}

/// Plane `p` (`spatial` elements) of a `[B, C, spatial]` buffer.
#[inline(always)]
fn plane_of<T>(t: &[T], p: usize, spatial: usize) -> &[T] {
    &t[p * spatial..][..spatial]
}

/// Per-channel `Σ_b plane_sums(b·C + c)` (a pair) over the `B` planes of
/// channel `c`, in order `b = 0..B` (fixed order, any thread count).
fn channel_sum(
    (batch, channels, _): (usize, usize, usize),
    c: usize,
    plane_sums: impl Fn(usize) -> (f64, f64),
) -> (f64, f64) {
    let mut total = (0.0, 0.0);
    for b in 0..batch {
        let (u, v) = plane_sums(b * channels + c);
        total.0 += u;
        total.1 += v;
    }
    total
}

/// Per channel: the batch mean μ and `Σ (x − μ)²`, two-pass in f64.
fn batch_statistics<T: Element>(x: &[T], dims: (usize, usize, usize)) -> Vec<(f64, f64)> {
    let (batch, channels, spatial) = dims;
    let n = (batch * spatial) as f64;
    (0..channels)
        .into_par_iter()
        .map(|c| {
            let plane = |p: usize| &x[p * spatial..][..spatial];
            let (sum, _) = channel_sum(dims, c, |p| {
                plane_sum(plane(p), plane(p), |v, _| (v.as_f64(), 0.0))
            });
            let mean = sum / n;
            let (sq, _) = channel_sum(dims, c, |p| {
                plane_sum(plane(p), plane(p), |v, _| {
                    let d = v.as_f64() - mean;
                    (d * d, 0.0)
                })
            });
            (mean, sq)
        })
        .collect()
}

/// Per channel: `(Σ dy, Σ dy·(x − m_c))` for the backward passes.
fn grad_sums<T: Element>(
    x: &[T],
    dy: &[T],
    dims: (usize, usize, usize),
    mean: impl Fn(usize) -> f64 + Sync,
) -> Vec<(f64, f64)> {
    let spatial = dims.2;
    (0..dims.1)
        .into_par_iter()
        .map(|c| {
            let m = mean(c);
            let plane = |t, p| plane_of(t, p, spatial);
            channel_sum(dims, c, |p| {
                plane_sum(plane(x, p), plane(dy, p), |v, g| {
                    let g = g.as_f64();
                    (g, g * (v.as_f64() - m))
                })
            })
        })
        .collect()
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
    let stats = batch_statistics(x.data(), dims);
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
    let sums = grad_sums(x.data(), d_out.data(), dims, |c| mean.data()[c].as_f64());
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

/// Largest error amplification `|β|/|γ| + 2·|μ|·r` for which the fused
/// backward recovers `x̂ = (y − β)/γ` from the output: `y = x·α + (β − μ·α)`
/// is rounded to `T`, an absolute error of about `ε·|γ|·(|x̂| + 2·|μ|·r) +
/// ε·|β|`, which the division by `γ` turns into `ε·(|x̂| + amplification)`
/// in `x̂`. Above it (and for `|γ| < 1e-20`, `γ = 0`, non-finite values) the
/// channel keeps its input instead.
pub const RECOVERY_MAX_AMPLIFICATION: f64 = 64.0;

/// Result of the fused train-mode [`batch_norm_relu_train`].
#[derive(Clone, Debug)]
pub struct BatchNormReluTrain<T: Element> {
    /// `relu(bn(x))`, shaped like `x` (written over `x`'s buffer when it was
    /// not shared).
    pub out: Tensor<T>,
    /// `[C]` batch mean μ.
    pub mean: Tensor<T>,
    /// `[C]` unbiased batch variance, for the running variance.
    pub var_unbiased: Tensor<T>,
    /// `[C]` `1/√(σ² + eps)` (biased σ²).
    pub inv_std: Tensor<T>,
    /// What the backward needs besides `out` (`None` unless asked for).
    pub saved: Option<BatchNormReluSaved<T>>,
}

/// The part of `x` the fused backward cannot recover from the output: per
/// `(b, c)` plane, the inputs at the clipped positions (`out ≤ 0`) in order,
/// or every input of the plane for a channel whose `x̂` is not recovered
/// (see [`RECOVERY_MAX_AMPLIFICATION`]).
#[derive(Clone, Debug)]
pub struct BatchNormReluSaved<T: Element> {
    /// `[B·C]` planes of kept inputs.
    kept: Vec<Vec<T>>,
    /// `[C]`: `true` where the plane keeps all of its inputs.
    keeps_all: Vec<bool>,
}

impl<T: Element> BatchNormReluSaved<T> {
    /// Number of inputs kept (for the memory accounting of tests and docs).
    pub fn kept_len(&self) -> usize {
        self.kept.iter().map(Vec::len).sum()
    }

    /// `true` where channel `c` keeps every input (`x̂` not recovered).
    pub fn keeps_all(&self, c: usize) -> bool {
        self.keeps_all[c]
    }
}

/// Train-mode batch norm followed by ReLU in one pass over `x`, saving for
/// the backward only what cannot be recomputed from the output.
///
/// ```text
/// y = max(z, 0),   z = γ·x̂ + β,   x̂ = (x − μ)·r,   r = 1/√(σ² + eps)
/// ```
///
/// with the batch statistics and their running-stat outputs exactly as in
/// [`batch_norm_train`] (same sums, same order, so `out`, `mean`,
/// `var_unbiased` and `inv_std` equal `relu(batch_norm_train(x).out)` and its
/// statistics bit for bit). `x` is taken by value and overwritten with `y`
/// when its buffer is not shared (copy-on-write otherwise).
///
/// The backward (see [`batch_norm_relu_train_backward`]) needs `x̂` wherever
/// `dx` is non-zero — everywhere, since μ and σ² depend on every `x`. Where
/// `y > 0` it is recovered as `x̂ = (y − β)/γ` (the InPlace-ABN idea); where
/// `y ≤ 0` ReLU lost it, so those inputs are kept (`saved`, when `save`),
/// about half of `x` for a centred `β`. A channel whose recovery would be
/// inexact (`γ ≈ 0`, see [`RECOVERY_MAX_AMPLIFICATION`]) keeps all its inputs.
///
/// PyTorch: `F.relu(F.batch_norm(x, running_mean, running_var, weight, bias,
/// training=True, momentum, eps))`; the naive twin is [`batch_norm_train`]
/// followed by a ReLU. Errors as [`batch_norm_train`].
pub fn batch_norm_relu_train<T: Element>(
    x: Tensor<T>,
    weight: &Tensor<T>,
    bias: &Tensor<T>,
    eps: f64,
    save: bool,
) -> Result<BatchNormReluTrain<T>> {
    let op = "batch_norm_relu_train";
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
    let stats = batch_statistics(x.data(), dims);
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
    let shift: Vec<T> = (0..channels)
        .map(|c| bias.data()[c] - mean.data()[c] * alpha[c])
        .collect();
    let keeps_all: Vec<bool> = (0..channels)
        .map(|c| {
            let (g, b) = (weight.data()[c].as_f64(), bias.data()[c].as_f64());
            let (m, r) = (mean.data()[c].as_f64(), inv_std.data()[c].as_f64());
            let amplification = b.abs() / g.abs() + 2.0 * m.abs() * r;
            !(amplification <= RECOVERY_MAX_AMPLIFICATION && g.abs() >= 1e-20)
        })
        .collect();
    let shape = x.shape().to_vec();
    let mut data = x.into_data();
    let mut kept: Vec<Vec<T>> = Vec::new();
    if spatial > 0 {
        let planes = data.par_chunks_mut(spatial).enumerate();
        kept = planes
            .map(|(plane, ys)| {
                let c = plane % channels;
                let (a, b) = (alpha[c], shift[c]);
                // The same `x·α + shift` and `> 0` test as `affine` + relu.
                let mut keep = Vec::new();
                if !save {
                    ys.iter_mut().for_each(|v| *v = relu(*v * a + b));
                } else if keeps_all[c] {
                    keep.extend_from_slice(ys);
                    ys.iter_mut().for_each(|v| *v = relu(*v * a + b));
                } else {
                    // Branch-free compaction: every input is written at the
                    // cursor, which moves on only past a clipped one. The
                    // zeroed buffer is fresh (untouched) pages, so only the
                    // kept prefix is ever resident; the shrink then returns
                    // the rest.
                    keep = vec![T::zero(); spatial];
                    let mut kept_count = 0;
                    for v in ys.iter_mut() {
                        let (x, y) = (*v, *v * a + b);
                        let clipped = !(y > T::zero());
                        keep[kept_count.min(spatial - 1)] = x;
                        kept_count += usize::from(clipped);
                        *v = if clipped { T::zero() } else { y };
                    }
                    keep.truncate(kept_count);
                    keep.shrink_to_fit();
                }
                keep
            })
            .collect();
    }
    Ok(BatchNormReluTrain {
        out: Tensor::from_vec(&shape, data)?,
        mean,
        var_unbiased,
        inv_std,
        saved: save.then_some(BatchNormReluSaved { kept, keeps_all }),
    })
}

/// One plane of the fused backward's sums: `(Σ g, Σ g·x̂)` with `g = dy`
/// where `y > 0` (else 0) and `x̂ = (y − β)·(1/γ)`, in the lane order of
/// [`plane_sum`]; compiled for AVX2 where the CPU has it, the same sums on
/// every path.
#[inline(always)]
fn relu_grad_sums<T: Element>(ys: &[T], dys: &[T], beta: f64, inv_g: f64, out: &mut (f64, f64)) {
    *out = plane_sum(ys, dys, |v, d| {
        // Selected in `T` before widening: this form vectorises.
        let grad = if v > T::zero() { d } else { T::zero() }.as_f64();
        (grad, grad * ((v.as_f64() - beta) * inv_g))
    });
}

simd_dispatch!(avx2: relu_grad_sums_simd => relu_grad_sums(
    ys: &[T], dys: &[T], beta: f64, inv_g: f64, out: &mut (f64, f64),
));

/// One plane of the fused backward's `dx` (in place over `dxs = dy`), for a
/// channel that recovers `x̂`: `x̂ = (y − β)/γ` where `y > 0`, else from the
/// next kept input (a cursor that moves on past each clipped position,
/// branch-free; the `min` only guards the last one); `coefficients` are
/// `[β, 1/γ, μ, r, Σg/N, Σg·x̂/N, γ·r]`. `kept` is not empty.
#[inline(always)]
fn relu_dx<T: Element>(dxs: &mut [T], ys: &[T], kept: &[T], coefficients: &[f64; 7]) {
    let [beta, inv_g, m, r, mean_g, k, scale] = *coefficients;
    let last = kept.len() - 1;
    let mut cursor = 0;
    for (d, &v) in dxs.iter_mut().zip(ys) {
        let clipped = !(v > T::zero());
        let grad = if clipped { T::zero() } else { *d }.as_f64();
        let recovered = (v.as_f64() - beta) * inv_g;
        let restored = (kept[cursor.min(last)].as_f64() - m) * r;
        cursor += usize::from(clipped);
        let x_hat = if clipped { restored } else { recovered };
        *d = T::of((grad - mean_g - x_hat * k) * scale);
    }
}

simd_dispatch!(avx2: relu_dx_simd => relu_dx(
    dxs: &mut [T], ys: &[T], kept: &[T], coefficients: &[f64; 7],
));

#[inline(always)]
fn relu<T: Element>(v: T) -> T {
    if v > T::zero() {
        v
    } else {
        T::zero()
    }
}

/// Backward of [`batch_norm_relu_train`]: `(d_x, d_weight, d_bias)` from the
/// output `out`, the kept inputs `saved` and the per-channel `weight` (γ),
/// `bias` (β), `mean` (μ) and `inv_std` (r). With `g = d_out` where
/// `out > 0`, else 0 (the ReLU), and `x̂` recovered or recomputed:
///
/// ```text
/// x̂ = (out − β)/γ            where out > 0 and the channel recovers
///   = (x_kept − μ)·r          elsewhere
/// dβ = Σ g,   dγ = Σ g·x̂,   dx = γ·r·(g − dβ/N − x̂·dγ/N)
/// ```
///
/// (the batch-norm backward of the module docs with `dy = g`; the sums only
/// see `out > 0`, where `g` can be non-zero). Sums in f64, per channel over
/// the planes `b = 0..B` in order. `d_out` is overwritten with `d_x` when its
/// buffer is not shared.
pub fn batch_norm_relu_train_backward<T: Element>(
    out: &Tensor<T>,
    saved: BatchNormReluSaved<T>,
    weight: &Tensor<T>,
    bias: &Tensor<T>,
    mean: &Tensor<T>,
    inv_std: &Tensor<T>,
    d_out: Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "batch_norm_relu_train_backward";
    let dims = check(
        op,
        out.shape(),
        &[weight.shape(), bias.shape(), mean.shape(), inv_std.shape()],
    )?;
    check_same_shape(op, out, &d_out)?;
    let (batch, channels, spatial) = dims;
    let planes = batch * channels;
    if saved.kept.len() != if spatial > 0 { planes } else { 0 } || saved.keeps_all.len() != channels
    {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "saved state of {} planes / {} channels does not match the output {:?}",
                saved.kept.len(),
                saved.keeps_all.len(),
                out.shape()
            ),
        });
    }
    let n = (batch * spatial) as f64;
    let (y, dy) = (out.data(), d_out.data());
    let per_channel = |c: usize| {
        let g = weight.data()[c].as_f64();
        (
            g,
            bias.data()[c].as_f64(),
            mean.data()[c].as_f64(),
            inv_std.data()[c].as_f64(),
        )
    };
    // Per channel: Σ g and Σ g·x̂ (only `out > 0` contributes).
    let sums: Vec<(f64, f64)> = (0..channels)
        .into_par_iter()
        .map(|c| {
            let (g, b, m, r) = per_channel(c);
            let plane = |t, p| plane_of(t, p, spatial);
            let mask = |v: T, d: T| if v > T::zero() { d.as_f64() } else { 0.0 };
            if saved.keeps_all[c] {
                // The rare fallback: x̂ from the kept inputs, mask from `out`.
                channel_sum(dims, c, |p| {
                    let (ys, dys) = (plane(y, p), plane(dy, p));
                    let mut total = (0.0, 0.0);
                    for ((&v, &d), &xv) in ys.iter().zip(dys).zip(&saved.kept[p]) {
                        let grad = mask(v, d);
                        total.0 += grad;
                        total.1 += grad * ((xv.as_f64() - m) * r);
                    }
                    total
                })
            } else {
                let inv_g = 1.0 / g;
                channel_sum(dims, c, |p| {
                    let mut sums = (0.0, 0.0);
                    relu_grad_sums_simd(plane(y, p), plane(dy, p), b, inv_g, &mut sums);
                    sums
                })
            }
        })
        .collect();
    let d_bias = vector(sums.iter().map(|&(s, _)| T::of(s)));
    let d_weight = vector(sums.iter().map(|&(_, dot)| T::of(dot)));
    let shape = d_out.shape().to_vec();
    let mut d_x = d_out.into_data();
    if spatial > 0 {
        d_x.par_chunks_mut(spatial)
            .zip(saved.kept.into_par_iter())
            .enumerate()
            .for_each(|(plane, (dxs, kept))| {
                let c = plane % channels;
                let (g, b, m, r) = per_channel(c);
                let (sum, dot) = sums[c];
                let (mean_g, k, scale, inv_g) = (sum / n, dot / n, g * r, 1.0 / g);
                let ys = &y[plane * spatial..][..spatial];
                let dx = |d: T, v: T, x_hat: f64| {
                    let grad = if v > T::zero() { d } else { T::zero() }.as_f64();
                    T::of((grad - mean_g - x_hat * k) * scale)
                };
                if saved.keeps_all[c] {
                    for ((d, &v), &xv) in dxs.iter_mut().zip(ys).zip(&kept) {
                        *d = dx(*d, v, (xv.as_f64() - m) * r);
                    }
                } else if !kept.is_empty() {
                    let coefficients = [b, inv_g, m, r, mean_g, k, scale];
                    relu_dx_simd(dxs, ys, &kept, &coefficients);
                } else {
                    // Nothing clipped in this plane: x̂ is recovered everywhere.
                    for (d, &v) in dxs.iter_mut().zip(ys) {
                        *d = dx(*d, v, (v.as_f64() - b) * inv_g);
                    }
                }
            });
    }
    Ok((Tensor::from_vec(&shape, d_x)?, d_weight, d_bias))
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
    let sums = grad_sums(x.data(), d_out.data(), dims, |c| {
        running_mean.data()[c].as_f64()
    });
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

    /// The naive twin: `batch_norm_train` then ReLU, and its backward.
    fn unfused(
        x: &Tensor<f64>,
        w: &Tensor<f64>,
        b: &Tensor<f64>,
        d_out: &Tensor<f64>,
    ) -> (BatchNormTrain<f64>, Tensor<f64>, [Tensor<f64>; 3]) {
        let fwd = batch_norm_train(x, w, b, BN_EPS).unwrap();
        let y = fwd.out.map(relu);
        let masked = Tensor::from_fn(y.shape(), |i| {
            if y.data()[i] > 0.0 {
                d_out.data()[i]
            } else {
                0.0
            }
        });
        let (dx, dw, db) =
            batch_norm_train_backward(x, w, &fwd.mean, &fwd.inv_std, &masked).unwrap();
        (fwd, y, [dx, dw, db])
    }

    fn fused(
        x: &Tensor<f64>,
        w: &Tensor<f64>,
        b: &Tensor<f64>,
        d_out: &Tensor<f64>,
    ) -> (BatchNormReluTrain<f64>, [Tensor<f64>; 3]) {
        let mut fwd = batch_norm_relu_train(x.clone(), w, b, BN_EPS, true).unwrap();
        let saved = fwd.saved.take().unwrap();
        let (dx, dw, db) = batch_norm_relu_train_backward(
            &fwd.out,
            saved,
            w,
            b,
            &fwd.mean,
            &fwd.inv_std,
            d_out.clone(),
        )
        .unwrap();
        (fwd, [dx, dw, db])
    }

    #[test]
    fn fused_relu_matches_the_unfused_chain() {
        let shape = [2, 3, 4, 5, 3];
        // A mean far from 0 in channel 1 and a zero γ in channel 2 (kept whole).
        let x = Tensor::from_fn(&shape, {
            let r = random(&shape, 20, -2.0, 2.0);
            move |i| r.data()[i] + if (i / 60) % 3 == 1 { 3.0 } else { 0.0 }
        });
        let b = random(&[3], 22, -0.5, 0.5);
        for w in [
            random(&[3], 21, 0.5, 1.5),
            Tensor::from_vec(&[3], vec![1.2, -0.7, 0.0]).unwrap(),
            Tensor::from_vec(&[3], vec![1e-9, 2.0, -1e-30]).unwrap(),
        ] {
            let d_out = random(&shape, 23, -1.0, 1.0);
            let (naive, y, naive_grads) = unfused(&x, &w, &b, &d_out);
            let (fast, grads) = fused(&x, &w, &b, &d_out);
            // Forward and statistics: the same arithmetic, bit for bit.
            assert_eq!(fast.out.data(), y.data());
            assert_eq!(fast.mean.data(), naive.mean.data());
            assert_eq!(fast.var_unbiased.data(), naive.var_unbiased.data());
            assert_eq!(fast.inv_std.data(), naive.inv_std.data());
            for (name, (a, e)) in ["dx", "dw", "db"]
                .iter()
                .zip(grads.iter().zip(&naive_grads))
            {
                assert_close(name, a, e, 1e-12);
            }
            // Only the clipped inputs are kept, except where γ is ≈ 0.
            let saved = batch_norm_relu_train(x.clone(), &w, &b, BN_EPS, true)
                .unwrap()
                .saved
                .unwrap();
            let spatial = 60;
            let expected: usize = (0..3)
                .map(|c| {
                    if w.data()[c].abs() < 1e-6 {
                        assert!(saved.keeps_all(c));
                        2 * spatial
                    } else {
                        assert!(!saved.keeps_all(c));
                        (0..x.numel())
                            .filter(|i| (i / spatial) % 3 == c && y.data()[*i] <= 0.0)
                            .count()
                    }
                })
                .sum();
            assert_eq!(saved.kept_len(), expected);
        }
    }

    #[test]
    fn fused_relu_gradients_match_finite_differences() {
        let shape = [2, 3, 3, 4];
        let x = random(&shape, 30, -2.0, 2.0);
        let b = random(&[3], 32, -0.5, 0.5);
        let r = random(&shape, 33, -1.0, 1.0);
        let f = |x: &Tensor<f64>, w: &Tensor<f64>, b: &Tensor<f64>| {
            batch_norm_relu_train(x.clone(), w, b, BN_EPS, false)
                .unwrap()
                .out
        };
        // Ordinary γ, and a γ of 0 / 1e-12 (the keep-all fallback).
        for w in [
            random(&[3], 31, 0.5, 1.5),
            Tensor::from_vec(&[3], vec![0.8, 0.0, -1e-12]).unwrap(),
        ] {
            let (_, [dx, dw, db]) = fused(&x, &w, &b, &r);
            check_gradient("bn_relu d_x", &x, &dx, &r, |x| f(x, &w, &b));
            check_gradient("bn_relu d_w", &w, &dw, &r, |w| f(&x, w, &b));
            check_gradient("bn_relu d_b", &b, &db, &r, |b| f(&x, &w, b));
        }
    }

    #[test]
    fn fused_relu_f32_within_rounding_and_in_place() {
        let shape = [1, 4, 3, 40, 9];
        let x = random(&shape, 40, -3.0, 5.0);
        let w = random(&[4], 41, 0.5, 1.5);
        let b = random(&[4], 42, -1.0, 1.0);
        let d_out = random(&shape, 43, -1.0, 1.0);
        let (_, y, exact) = unfused(&x, &w, &b, &d_out);
        let x32 = x.cast::<f32>();
        let address = x32.data().as_ptr();
        let mut fwd = batch_norm_relu_train(x32, &w.cast(), &b.cast(), BN_EPS, true).unwrap();
        // The output went into the input's (unshared) buffer.
        assert_eq!(fwd.out.data().as_ptr(), address);
        assert_close("bn_relu f32 out", &fwd.out.cast::<f64>(), &y, 1e-5);
        let saved = fwd.saved.take().unwrap();
        let grads = batch_norm_relu_train_backward(
            &fwd.out,
            saved,
            &w.cast(),
            &b.cast(),
            &fwd.mean,
            &fwd.inv_std,
            d_out.cast(),
        )
        .unwrap();
        let grads = [grads.0, grads.1, grads.2];
        for (name, (a, e)) in ["dx", "dw", "db"].iter().zip(grads.iter().zip(&exact)) {
            assert_close(name, &a.cast::<f64>(), e, 1e-4);
        }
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
