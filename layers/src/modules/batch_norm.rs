//! [`BatchNorm`]: `nn.BatchNorm2d` / `nn.BatchNorm3d` (the rank of the input decides).

use autograd::Var;
use tensor::{Element, Tensor};

use super::{join, Mode, ParamVars};
use crate::error::{LayersError, Result};
use crate::init::add_batch_norm;
use crate::params::{ParamId, Params};

/// Batch normalisation over the channel axis of `x [B, C, …]` (rank 4 or 5):
///
/// ```text
/// train: y = γ·(x − μ_B)/√(σ²_B + eps) + β     μ_B, σ²_B (biased) over (B, spatial)
///        running_mean ← (1 − m)·running_mean + m·μ_B
///        running_var  ← (1 − m)·running_var  + m·σ²_B·n/(n − 1)   (unbiased, n = B·spatial)
///        num_batches_tracked += 1
/// eval:  y = γ·(x − running_mean)/√(running_var + eps) + β
/// ```
///
/// PyTorch: `nn.BatchNorm{2,3}d(C, eps=1e-5, momentum=0.1, affine=True,
/// track_running_stats=True)`; sub-names `weight` (γ), `bias` (β),
/// `running_mean`, `running_var`, `num_batches_tracked`.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNorm {
    pub channels: usize,
    /// Running-average factor `m`. Default 0.1 (SPEC §3.1).
    pub momentum: f64,
    /// Added to the variance. Default 1e-5.
    pub eps: f64,
    /// `{prefix}`, the audit scope of its forward.
    pub(crate) prefix: String,
    weight: ParamId,
    bias: ParamId,
    running_mean: ParamId,
    running_var: ParamId,
    num_batches_tracked: ParamId,
}

impl BatchNorm {
    /// Registers `{prefix}.weight` (γ = 1), `.bias` (β = 0), `.running_mean`
    /// (0), `.running_var` (1) and `.num_batches_tracked` (0) in `params`,
    /// with PyTorch's defaults (momentum 0.1, eps 1e-5), and keeps their ids.
    pub fn new<T: Element>(params: &mut Params<T>, prefix: &str, channels: usize) -> Result<Self> {
        if channels == 0 {
            return Err(LayersError::InvalidArgument {
                op: "BatchNorm::new",
                message: format!("{prefix}: zero channels"),
            });
        }
        add_batch_norm(params, prefix, channels)?;
        let id = |sub: &str| {
            let name = join(prefix, sub);
            params.id(&name).ok_or(LayersError::UnknownName {
                op: "BatchNorm::new",
                name,
            })
        };
        Ok(BatchNorm {
            channels,
            momentum: 0.1,
            eps: 1e-5,
            prefix: prefix.to_string(),
            weight: id("weight")?,
            bias: id("bias")?,
            running_mean: id("running_mean")?,
            running_var: id("running_var")?,
            num_batches_tracked: id("num_batches_tracked")?,
        })
    }

    /// Number of trainable scalars (γ and β).
    pub fn num_parameters(&self) -> usize {
        2 * self.channels
    }

    /// Normalises `x`; in [`Mode::Train`] also updates the running statistics
    /// and the counter in `vars`.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        x: &Var<T>,
        mode: Mode,
    ) -> Result<Var<T>> {
        let _scope = autograd::module_scope(&self.prefix);
        let weight = vars.get(self.weight)?.clone();
        let bias = vars.get(self.bias)?.clone();
        match mode {
            Mode::Eval => {
                let running_mean = vars.get(self.running_mean)?.value();
                let running_var = vars.get(self.running_var)?.value();
                Ok(x.batch_norm_eval(running_mean, running_var, &weight, &bias, self.eps)?)
            }
            Mode::Train => {
                let (y, stats) = x.batch_norm_train(&weight, &bias, self.eps)?;
                let m = self.momentum;
                let update = |running: &Tensor<T>, batch: &Tensor<T>| {
                    Tensor::from_vec(
                        running.shape(),
                        running
                            .data()
                            .iter()
                            .zip(batch.data())
                            .map(|(&r, &b)| T::of((1.0 - m) * r.as_f64() + m * b.as_f64()))
                            .collect(),
                    )
                };
                let new_mean = update(vars.get(self.running_mean)?.value(), &stats.mean)?;
                let new_var = update(vars.get(self.running_var)?.value(), &stats.var_unbiased)?;
                vars.set_buffer(self.running_mean, new_mean)?;
                vars.set_buffer(self.running_var, new_var)?;
                vars.increment_counter(self.num_batches_tracked)?;
                Ok(y)
            }
        }
    }

    /// The eval-mode transform as a per-channel affine map, in f64:
    /// `bn(x)[c] = scale[c]·x[c] + shift[c]` with
    /// `scale = γ/√(running_var + eps)`, `shift = β − running_mean·scale`
    /// (what `ConvBnRelu` folds into its convolution).
    pub fn eval_affine<T: Element>(&self, vars: &ParamVars<T>) -> Result<(Vec<f64>, Vec<f64>)> {
        let data = |id| -> Result<Vec<f64>> {
            Ok(vars
                .get(id)?
                .value()
                .data()
                .iter()
                .map(|v| v.as_f64())
                .collect())
        };
        let (gamma, beta) = (data(self.weight)?, data(self.bias)?);
        let (mean, var) = (data(self.running_mean)?, data(self.running_var)?);
        let scale: Vec<f64> = gamma
            .iter()
            .zip(&var)
            .map(|(g, v)| g / (v + self.eps).sqrt())
            .collect();
        let shift = beta
            .iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((b, m), s)| b - m * s)
            .collect();
        Ok((scale, shift))
    }
}
