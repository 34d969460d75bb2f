//! Adam with PyTorch's exact update order.
//!
//! PyTorch equivalent: `torch.optim.Adam(params, lr, betas=(β1, β2), eps,
//! weight_decay, amsgrad=False, maximize=False, foreach=False,
//! capturable=False, differentiable=False, fused=None)`, i.e. the
//! single-tensor path that PyTorch takes for CPU tensors. Per parameter `p`
//! with gradient `g`, at its own step count `t` (1 on its first update):
//!
//! ```text
//! g    = g + wd · p                       if wd ≠ 0   (L2, not AdamW)
//! m    = m + (1 − β1) · (g − m)           (exp_avg.lerp_(g, 1 − β1) = β1·m + (1 − β1)·g)
//! v    = β2 · v + (1 − β2) · g · g        (exp_avg_sq.mul_(β2).addcmul_(g, g, 1 − β2))
//! bc1  = 1 − β1^t,  bc2 = 1 − β2^t        (in f64, like Python floats)
//! step_size = lr / bc1
//! denom = √v / √bc2 + eps
//! p    = p + (−step_size) · m / denom     (param.addcdiv_(m, denom, value=−step_size))
//! ```
//!
//! The scalars are computed in `f64` and rounded to `T` where PyTorch's
//! kernels round them (a Python float passed to a float32 kernel), and every
//! tensor operation is evaluated in the same order as PyTorch's CPU kernels.
//! PyTorch's vectorised `lerp` uses a fused multiply-add, which can differ
//! from this unfused form by one ulp of `m`.
//!
//! Parameters without a gradient are skipped and keep their state (PyTorch
//! skips `p.grad is None`).

use std::collections::BTreeMap;

use tensor::{Element, Tensor};

use crate::error::{LayersError, Result, StateMismatch, TensorMismatch, MEMORY};
use crate::params::{Grads, Kind, ParamId, Params};

/// Adam hyper-parameters. Defaults are SPEC §7.1's DTU recipe, which are
/// also PyTorch's defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate (> 0); the schedule overrides it per step via
    /// [`Adam::set_lr`]. Default 1e-3.
    pub lr: f64,
    /// First-moment decay β1 in `[0, 1)`. Default 0.9.
    pub beta1: f64,
    /// Second-moment decay β2 in `[0, 1)`. Default 0.999.
    pub beta2: f64,
    /// Denominator guard ε (> 0). Default 1e-8.
    pub eps: f64,
    /// L2 penalty added to the gradient (≥ 0). Default 0.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

impl AdamConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, value: f64, rule: &str| {
            Err(LayersError::InvalidArgument {
                op: "AdamConfig::validate",
                message: format!("{field} = {value} must be {rule}"),
            })
        };
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad("lr", self.lr, "finite and >= 0");
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return bad("beta1", self.beta1, "in [0, 1)");
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return bad("beta2", self.beta2, "in [0, 1)");
        }
        if !(self.eps.is_finite() && self.eps >= 0.0) {
            return bad("eps", self.eps, "finite and >= 0");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", self.weight_decay, "finite and >= 0");
        }
        Ok(())
    }
}

/// Per-parameter state (PyTorch `optimizer.state[p]`: `step`, `exp_avg`,
/// `exp_avg_sq`).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamSlot<T: Element = f32> {
    /// Number of updates this parameter has received.
    pub step: u64,
    /// First moment m.
    pub exp_avg: Tensor<T>,
    /// Second moment v.
    pub exp_avg_sq: Tensor<T>,
}

/// The optimiser: configuration plus one moment slot per parameter, indexed
/// by the parameter's [`ParamId`] (names only at checkpoint load and save,
/// through [`Adam::from_parts`] and [`Adam::slots_named`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Adam<T: Element = f32> {
    config: AdamConfig,
    state: Vec<Option<AdamSlot<T>>>,
}

impl<T: Element> Adam<T> {
    /// A fresh optimiser (no state yet; it is created on each parameter's
    /// first update, as in PyTorch).
    pub fn new(config: AdamConfig) -> Result<Self> {
        config.validate()?;
        Ok(Adam {
            config,
            state: Vec::new(),
        })
    }

    /// An optimiser with restored state (from a checkpoint), keyed by name:
    /// every name must be a trainable parameter of `params` with the moments'
    /// shape (otherwise the error lists what does not fit). Parameters
    /// without state are fine (not updated yet).
    pub fn from_parts(
        config: AdamConfig,
        params: &Params<T>,
        state: BTreeMap<String, AdamSlot<T>>,
    ) -> Result<Self> {
        config.validate()?;
        let mut mismatch = StateMismatch::default();
        let mut slots: Vec<Option<AdamSlot<T>>> = Vec::new();
        for (name, slot) in state {
            if slot.exp_avg.shape() != slot.exp_avg_sq.shape() {
                return Err(LayersError::BadTensor {
                    op: "Adam::from_parts",
                    name,
                    expected: format!("exp_avg_sq of shape {:?}", slot.exp_avg.shape()),
                    found: format!("shape {:?}", slot.exp_avg_sq.shape()),
                });
            }
            let found = Some((slot.exp_avg.shape().to_vec(), T::NAME.to_string()));
            let id = params.id(&name);
            match id.and_then(|id| params.entry_at(id).map(|e| (id, e))) {
                Some((id, e)) if e.kind() == Kind::Parameter => {
                    if e.value().shape() != slot.exp_avg.shape() {
                        mismatch.mismatched.push(TensorMismatch {
                            name,
                            expected: Some((e.value().shape().to_vec(), e.value().dtype().into())),
                            found,
                        });
                    } else {
                        if slots.len() <= id.0 {
                            slots.resize_with(id.0 + 1, || None);
                        }
                        slots[id.0] = Some(slot);
                    }
                }
                _ => mismatch.unexpected.push(TensorMismatch {
                    name,
                    expected: None,
                    found,
                }),
            }
        }
        if !mismatch.is_empty() {
            return Err(LayersError::StateMismatch {
                source: MEMORY.into(),
                mismatch,
            });
        }
        Ok(Adam {
            config,
            state: slots,
        })
    }

    /// The same state for another parameter set with the same names (ids
    /// may differ): `from` names this optimiser's ids, `to` gives the new ones.
    pub fn remap(&self, from: &Params<T>, to: &Params<T>) -> Result<Self> {
        let named = self
            .slots_named(from)
            .map(|(n, s)| (n.to_string(), s.clone()))
            .collect();
        Self::from_parts(self.config, to, named)
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Sets the learning rate used from the next step on (what
    /// `param_group["lr"] = lr` does for PyTorch's LR schedulers).
    pub fn set_lr(&mut self, lr: f64) -> Result<()> {
        let config = AdamConfig { lr, ..self.config };
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// The state of parameter `id`, if it was updated at least once.
    pub fn slot(&self, id: ParamId) -> Option<&AdamSlot<T>> {
        self.state.get(id.0).and_then(|s| s.as_ref())
    }

    /// All per-parameter states, in id (state_dict) order.
    pub fn slots(&self) -> impl Iterator<Item = (ParamId, &AdamSlot<T>)> {
        self.state
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.as_ref().map(|s| (ParamId(i), s)))
    }

    /// [`Adam::slots`] with the names of `params` (the set this optimiser
    /// steps), for checkpoints; ids unknown to `params` are left out.
    pub fn slots_named<'a>(
        &'a self,
        params: &'a Params<T>,
    ) -> impl Iterator<Item = (&'a str, &'a AdamSlot<T>)> + 'a {
        self.slots()
            .filter_map(|(id, s)| params.name_of(id).map(|n| (n, s)))
    }

    /// Which state slots do not fit `params`: slots of ids that are not
    /// trainable parameters (`unexpected`) or whose moment shapes differ
    /// (`mismatched`). Parameters without state are fine (not updated yet).
    pub fn check_against(&self, params: &Params<T>) -> Result<()> {
        let mut mismatch = StateMismatch::default();
        for (id, slot) in self.slots() {
            let found = Some((slot.exp_avg.shape().to_vec(), T::NAME.to_string()));
            let name = params
                .name_of(id)
                .map_or_else(|| id.to_string(), |n| n.to_string());
            match params.entry_at(id) {
                Some(e) if e.kind() == Kind::Parameter => {
                    if e.value().shape() != slot.exp_avg.shape() {
                        mismatch.mismatched.push(TensorMismatch {
                            name,
                            expected: Some((e.value().shape().to_vec(), e.value().dtype().into())),
                            found,
                        });
                    }
                }
                _ => mismatch.unexpected.push(TensorMismatch {
                    name,
                    expected: None,
                    found,
                }),
            }
        }
        if mismatch.is_empty() {
            Ok(())
        } else {
            Err(LayersError::StateMismatch {
                source: MEMORY.into(),
                mismatch,
            })
        }
    }

    /// One optimiser step (`optimizer.step()`) at the configured learning
    /// rate, updating each parameter's storage in place. Every gradient must
    /// belong to a trainable parameter of the same shape; this is checked
    /// before anything is changed.
    pub fn step(&mut self, params: &mut Params<T>, grads: &Grads<T>) -> Result<()> {
        for (id, grad) in grads.iter() {
            let entry = params.entry_at(id);
            let trainable =
                entry.is_some_and(|e| e.requires_grad() && e.value().shape() == grad.shape());
            let name = || {
                params
                    .name_of(id)
                    .map_or_else(|| id.to_string(), |n| n.to_string())
            };
            if !trainable {
                let expected = match entry {
                    Some(e) if e.requires_grad() => format!("shape {:?}", e.value().shape()),
                    Some(_) => "no gradient (a buffer or frozen parameter)".into(),
                    None => "no gradient (unknown parameter id)".into(),
                };
                return Err(LayersError::BadTensor {
                    op: "Adam::step",
                    name: name(),
                    expected,
                    found: format!("a gradient of shape {:?}", grad.shape()),
                });
            }
            // Restored state (from_parts) must fit too.
            if let Some(slot) = self.slot(id) {
                if slot.exp_avg.shape() != grad.shape() {
                    return Err(LayersError::BadTensor {
                        op: "Adam::step",
                        name: name(),
                        expected: format!("optimizer state of shape {:?}", grad.shape()),
                        found: format!("state of shape {:?}", slot.exp_avg.shape()),
                    });
                }
            }
        }
        if self.state.len() < params.len() {
            self.state.resize_with(params.len(), || None);
        }

        let c = self.config;
        let weight_decay = T::of(c.weight_decay);
        let one_minus_beta1 = T::of(1.0 - c.beta1);
        let beta2 = T::of(c.beta2);
        let one_minus_beta2 = T::of(1.0 - c.beta2);
        let eps = T::of(c.eps);
        // PyTorch's lerp switches formula at |weight| = 0.5 to stay accurate.
        let lerp_small = (1.0 - c.beta1).abs() < 0.5;

        // Every gradient was checked to be a trainable parameter's above.
        for (id, grad) in grads.iter() {
            let slot = self.state[id.0].get_or_insert_with(|| AdamSlot {
                step: 0,
                exp_avg: Tensor::zeros(grad.shape()),
                exp_avg_sq: Tensor::zeros(grad.shape()),
            });
            slot.step += 1;
            let t = slot.step as f64;
            let bias_correction1 = 1.0 - c.beta1.powf(t);
            let bias_correction2 = 1.0 - c.beta2.powf(t);
            let neg_step_size = T::of(-(c.lr / bias_correction1));
            let bias_correction2_sqrt = T::of(bias_correction2.sqrt());

            let Some(p) = params.tensor_mut_at(id) else {
                continue; // unreachable: checked above
            };
            let p = p.data_mut();
            let m = slot.exp_avg.data_mut();
            let v = slot.exp_avg_sq.data_mut();
            for i in 0..p.len() {
                let mut g = grad.data()[i];
                if c.weight_decay != 0.0 {
                    g += weight_decay * p[i];
                }
                m[i] = if lerp_small {
                    m[i] + one_minus_beta1 * (g - m[i])
                } else {
                    g - (g - m[i]) * (T::one() - one_minus_beta1)
                };
                v[i] *= beta2;
                v[i] += one_minus_beta2 * g * g;
                let denom = v[i].sqrt() / bias_correction2_sqrt + eps;
                p[i] += neg_step_size * m[i] / denom;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_param(value: f64) -> Params<f64> {
        let mut p = Params::new();
        p.add_parameter("w", Tensor::full(&[1], value)).unwrap();
        p
    }

    fn grads(value: f64) -> Grads<f64> {
        let mut g = Grads::new();
        g.set(ParamId(0), Tensor::full(&[1], value)); // "w"
        g
    }

    #[test]
    fn first_step_moves_by_lr_times_sign() {
        // After one step m̂ = g and v̂ = g², so the update is lr·g/(|g| + eps).
        let mut p = one_param(1.0);
        let mut adam = Adam::new(AdamConfig::default()).unwrap();
        adam.step(&mut p, &grads(0.5)).unwrap();
        let w = p.tensor("w").unwrap().data()[0];
        let expected = 1.0 - 1e-3 * 0.5 / (0.5 + 1e-8);
        assert!((w - expected).abs() < 1e-15, "{w} vs {expected}");
    }

    #[test]
    fn matches_a_hand_rolled_two_step_run_with_weight_decay() {
        let config = AdamConfig {
            lr: 0.1,
            weight_decay: 0.5,
            ..AdamConfig::default()
        };
        let mut p = one_param(2.0);
        let mut adam = Adam::new(config).unwrap();
        let (mut w, mut m, mut v) = (2.0f64, 0.0f64, 0.0f64);
        for (t, g0) in [(1, 0.3), (2, -0.7)] {
            adam.step(&mut p, &grads(g0)).unwrap();
            let g = g0 + 0.5 * w;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            let m_hat = m / (1.0 - 0.9f64.powi(t));
            let v_hat = v / (1.0 - 0.999f64.powi(t));
            w -= 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        }
        let got = p.tensor("w").unwrap().data()[0];
        assert!((got - w).abs() < 1e-12, "{got} vs {w}");
        assert_eq!(adam.slot(ParamId(0)).unwrap().step, 2);
    }

    #[test]
    fn skips_params_without_grad_and_rejects_bad_grads() {
        let mut p = one_param(1.0);
        p.add_parameter("frozen", Tensor::full(&[2], 3.0)).unwrap();
        p.set_requires_grad("frozen", false).unwrap();
        p.add_buffer("buf", Tensor::zeros(&[1])).unwrap();
        let mut adam = Adam::new(AdamConfig::default()).unwrap();
        adam.step(&mut p, &Grads::new()).unwrap();
        assert_eq!(p.tensor("w").unwrap().data(), &[1.0]);
        assert!(adam.slot(ParamId(0)).is_none());

        for (id, shape, says) in [
            (0, vec![2], "w"),
            (1, vec![2], "frozen"),
            (2, vec![1], "buf"),
            (3, vec![1], "unknown parameter id"),
        ] {
            let mut g = grads(1.0);
            g.set(ParamId(id), Tensor::zeros(&shape));
            let err = adam.step(&mut p, &g).unwrap_err();
            assert!(err.to_string().contains(says), "{err}");
        }
        // Nothing changed by the refused steps.
        assert_eq!(p.tensor("w").unwrap().data(), &[1.0]);
    }

    #[test]
    fn restored_state_of_another_shape_is_an_error() {
        let mut state = BTreeMap::new();
        state.insert(
            "w".to_string(),
            AdamSlot {
                step: 1,
                exp_avg: Tensor::zeros(&[3]),
                exp_avg_sq: Tensor::zeros(&[3]),
            },
        );
        let p = one_param(1.0);
        let err = Adam::from_parts(AdamConfig::default(), &p, state.clone()).unwrap_err();
        assert!(err.to_string().contains("mismatched w"), "{err}");
        let err = Adam::from_parts(AdamConfig::default(), &Params::new(), state).unwrap_err();
        assert!(err.to_string().contains("unexpected w"), "{err}");
    }

    #[test]
    fn config_is_validated() {
        assert!(Adam::<f32>::new(AdamConfig {
            beta1: 1.0,
            ..AdamConfig::default()
        })
        .is_err());
        let mut adam = Adam::<f32>::new(AdamConfig::default()).unwrap();
        assert!(adam.set_lr(-1.0).is_err());
        adam.set_lr(5e-4).unwrap();
        assert_eq!(adam.config().lr, 5e-4);
    }

    #[test]
    fn check_against_names_stale_state() {
        let mut p = one_param(1.0);
        let mut adam = Adam::new(AdamConfig::default()).unwrap();
        adam.step(&mut p, &grads(1.0)).unwrap();
        adam.check_against(&p).unwrap();
        let mut other = Params::<f64>::new();
        other.add_parameter("w", Tensor::zeros(&[3])).unwrap();
        let err = adam.check_against(&other).unwrap_err();
        assert!(err.to_string().contains("mismatched w"), "{err}");
        let err = adam.check_against(&Params::new()).unwrap_err();
        assert!(err.to_string().contains("unexpected entry #0"), "{err}");
    }
}
