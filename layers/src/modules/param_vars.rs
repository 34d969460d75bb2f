//! [`ParamVars`]: the parameters of one forward pass as autograd values.

use std::collections::HashMap;

use autograd::Var;
use tensor::{Element, Tensor};

use crate::error::{LayersError, Result};
use crate::params::{Grads, Kind, ParamId, Params, Value};

/// The entries of a [`Params`] for one forward pass: every float entry as a
/// [`Var`] (a leaf for a trainable parameter when gradients are wanted, a
/// constant otherwise) and every integer buffer as a counter.
///
/// Batch norm in train mode writes its updated running statistics here
/// ([`ParamVars::set_buffer`]), so a module called several times in one pass
/// (FeatureNet, once per view) sees the statistics of its previous call, as
/// in PyTorch. [`ParamVars::store_buffers`] copies them back into the
/// [`Params`]; [`ParamVars::grads`] collects the leaves' gradients after
/// `backward` (PyTorch: `{n: p.grad for n, p in model.named_parameters()}`).
#[derive(Debug, Clone)]
pub struct ParamVars<T: Element = f32> {
    /// Float entries in state_dict order, with their ids in the [`Params`].
    vars: Vec<(ParamId, Var<T>)>,
    index: HashMap<String, usize>,
    counters: HashMap<String, i64>,
}

impl<T: Element> ParamVars<T> {
    /// Trainable parameters become leaves (gradients wanted), frozen
    /// parameters and buffers constants.
    pub fn leaves(params: &Params<T>) -> Self {
        Self::build(params, true)
    }

    /// Every entry a constant (inference, or a pass without gradients).
    pub fn constants(params: &Params<T>) -> Self {
        Self::build(params, false)
    }

    fn build(params: &Params<T>, with_grad: bool) -> Self {
        let mut vars = Vec::new();
        let mut index = HashMap::new();
        let mut counters = HashMap::new();
        for (i, (name, entry)) in params.iter().enumerate() {
            match entry.value() {
                Value::Float(t) => {
                    let leaf = with_grad && entry.requires_grad();
                    index.insert(name.to_string(), vars.len());
                    vars.push((ParamId(i), Var::new(t.clone(), leaf)));
                }
                Value::Int(t) => {
                    counters.insert(name.to_string(), t.data().first().copied().unwrap_or(0));
                }
            }
        }
        ParamVars {
            vars,
            index,
            counters,
        }
    }

    /// The value called `name`.
    pub fn get(&self, name: &str) -> Result<&Var<T>> {
        self.index
            .get(name)
            .map(|&i| &self.vars[i].1)
            .ok_or_else(|| LayersError::UnknownName {
                op: "ParamVars::get",
                name: name.into(),
            })
    }

    /// Replaces the value called `name` by `var` (same shape), e.g. a leaf
    /// made by a gradient checker.
    pub fn replace(&mut self, name: &str, var: Var<T>) -> Result<()> {
        let i = *self
            .index
            .get(name)
            .ok_or_else(|| LayersError::UnknownName {
                op: "ParamVars::replace",
                name: name.into(),
            })?;
        if self.vars[i].1.shape() != var.shape() {
            return Err(LayersError::BadTensor {
                op: "ParamVars::replace",
                name: name.into(),
                expected: format!("shape {:?}", self.vars[i].1.shape()),
                found: format!("shape {:?}", var.shape()),
            });
        }
        self.vars[i].1 = var;
        Ok(())
    }

    /// Replaces a buffer's value (a running statistic); the shape must stay.
    pub fn set_buffer(&mut self, name: &str, value: Tensor<T>) -> Result<()> {
        let i = *self
            .index
            .get(name)
            .ok_or_else(|| LayersError::UnknownName {
                op: "ParamVars::set_buffer",
                name: name.into(),
            })?;
        let slot = &mut self.vars[i].1;
        if slot.requires_grad() || slot.shape() != value.shape() {
            return Err(LayersError::BadTensor {
                op: "ParamVars::set_buffer",
                name: name.into(),
                expected: format!("a constant buffer of shape {:?}", slot.shape()),
                found: format!("shape {:?}", value.shape()),
            });
        }
        *slot = Var::constant(value);
        Ok(())
    }

    /// Adds one to an integer counter (`num_batches_tracked += 1`); returns the new value.
    pub fn increment_counter(&mut self, name: &str) -> Result<i64> {
        let c = self
            .counters
            .get_mut(name)
            .ok_or_else(|| LayersError::UnknownName {
                op: "ParamVars::increment_counter",
                name: name.into(),
            })?;
        *c += 1;
        Ok(*c)
    }

    /// The current value of a counter.
    pub fn counter(&self, name: &str) -> Result<i64> {
        self.counters
            .get(name)
            .copied()
            .ok_or_else(|| LayersError::UnknownName {
                op: "ParamVars::counter",
                name: name.into(),
            })
    }

    /// The gradient of every leaf that a `backward` reached, by [`ParamId`].
    pub fn grads(&self) -> Grads<T> {
        self.vars
            .iter()
            .filter_map(|(id, v)| v.grad().map(|g| (*id, g)))
            .collect()
    }

    /// Like [`ParamVars::grads`], but moves each gradient out of its leaf
    /// instead of copying it (the leaves are left without a gradient): the
    /// training step's way, one tensor move per parameter and no copy.
    pub fn take_grads(&self) -> Grads<T> {
        self.vars
            .iter()
            .filter_map(|(id, v)| v.take_grad().map(|g| (*id, g)))
            .collect()
    }

    /// Writes buffers (running statistics) and counters back into `params`.
    /// Parameters are left alone: the optimiser owns them.
    pub fn store_buffers(&self, params: &mut Params<T>) -> Result<()> {
        let buffers: Vec<String> = params
            .iter()
            .filter(|(_, e)| e.kind() == Kind::Buffer)
            .map(|(n, _)| n.to_string())
            .collect();
        for name in buffers {
            if let Some(&c) = self.counters.get(&name) {
                params.set_counter(&name, c)?;
            } else {
                params.set_tensor(&name, self.get(&name)?.value().clone())?;
            }
        }
        Ok(())
    }
}
