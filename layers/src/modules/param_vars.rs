//! [`ParamVars`]: the parameters of one forward pass as autograd values,
//! addressed by [`ParamId`].

use autograd::Var;
use tensor::{Element, Tensor};

use crate::error::{LayersError, Result};
use crate::params::{Grads, Kind, ParamId, Params, Value};

/// One entry of a pass: a float entry as a value, an integer buffer as a counter.
#[derive(Debug, Clone)]
enum Slot<T: Element> {
    Float(Var<T>),
    Counter(i64),
}

/// The entries of a [`Params`] for one forward pass, one slot per entry in
/// id (state_dict) order: every float entry as a [`Var`] (a leaf for a
/// trainable parameter when gradients are wanted, a constant otherwise)
/// and every integer buffer as a counter. Modules address it with the
/// [`ParamId`]s they were given at construction; no name is looked up.
///
/// Building it copies no tensor data: each `Var` shares its entry's buffer
/// ([`Tensor`]'s storage is reference-counted, copy-on-write), so the
/// per-pass cost is one small allocation per entry. Once the pass's graph
/// and this value are dropped the store's buffers are unique again and the
/// optimiser writes them in place.
///
/// Batch norm in train mode writes its updated running statistics here
/// ([`ParamVars::set_buffer`]), so a module called several times in one pass
/// (FeatureNet, once per view) sees the statistics of its previous call, as
/// in PyTorch. [`ParamVars::store_buffers`] puts them back into the
/// [`Params`]; [`ParamVars::take_grads`] collects the leaves' gradients after
/// `backward` (PyTorch: `{n: p.grad for n, p in model.named_parameters()}`).
#[derive(Debug, Clone)]
pub struct ParamVars<T: Element = f32> {
    slots: Vec<Slot<T>>,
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
        let slots = params
            .iter()
            .map(|(_, entry)| match entry.value() {
                // A clone shares the buffer: no element is copied.
                Value::Float(t) => {
                    Slot::Float(Var::new(t.clone(), with_grad && entry.requires_grad()))
                }
                Value::Int(t) => Slot::Counter(t.data().first().copied().unwrap_or(0)),
            })
            .collect();
        ParamVars { slots }
    }

    fn unknown(op: &'static str, id: ParamId) -> LayersError {
        LayersError::UnknownName {
            op,
            name: id.to_string(),
        }
    }

    fn var_mut(&mut self, op: &'static str, id: ParamId) -> Result<&mut Var<T>> {
        match self.slots.get_mut(id.0) {
            Some(Slot::Float(v)) => Ok(v),
            _ => Err(Self::unknown(op, id)),
        }
    }

    /// The value of float entry `id`.
    pub fn get(&self, id: ParamId) -> Result<&Var<T>> {
        match self.slots.get(id.0) {
            Some(Slot::Float(v)) => Ok(v),
            _ => Err(Self::unknown("ParamVars::get", id)),
        }
    }

    /// Replaces the value of entry `id` by `var` (same shape), e.g. a leaf
    /// made by a gradient checker.
    pub fn replace(&mut self, id: ParamId, var: Var<T>) -> Result<()> {
        let slot = self.var_mut("ParamVars::replace", id)?;
        if slot.shape() != var.shape() {
            return Err(LayersError::BadTensor {
                op: "ParamVars::replace",
                name: id.to_string(),
                expected: format!("shape {:?}", slot.shape()),
                found: format!("shape {:?}", var.shape()),
            });
        }
        *slot = var;
        Ok(())
    }

    /// Replaces a buffer's value (a running statistic); the shape must stay.
    pub fn set_buffer(&mut self, id: ParamId, value: Tensor<T>) -> Result<()> {
        let slot = self.var_mut("ParamVars::set_buffer", id)?;
        if slot.requires_grad() || slot.shape() != value.shape() {
            return Err(LayersError::BadTensor {
                op: "ParamVars::set_buffer",
                name: id.to_string(),
                expected: format!("a constant buffer of shape {:?}", slot.shape()),
                found: format!("shape {:?}", value.shape()),
            });
        }
        *slot = Var::constant(value);
        Ok(())
    }

    /// Adds one to the integer counter `id` (`num_batches_tracked += 1`);
    /// returns the new value.
    pub fn increment_counter(&mut self, id: ParamId) -> Result<i64> {
        match self.slots.get_mut(id.0) {
            Some(Slot::Counter(c)) => {
                *c += 1;
                Ok(*c)
            }
            _ => Err(Self::unknown("ParamVars::increment_counter", id)),
        }
    }

    /// The current value of counter `id`.
    pub fn counter(&self, id: ParamId) -> Result<i64> {
        match self.slots.get(id.0) {
            Some(Slot::Counter(c)) => Ok(*c),
            _ => Err(Self::unknown("ParamVars::counter", id)),
        }
    }

    fn float_vars(&self) -> impl Iterator<Item = (ParamId, &Var<T>)> {
        self.slots.iter().enumerate().filter_map(|(i, s)| match s {
            Slot::Float(v) => Some((ParamId(i), v)),
            Slot::Counter(_) => None,
        })
    }

    /// The gradient of every leaf that a `backward` reached, by [`ParamId`] (copies).
    pub fn grads(&self) -> Grads<T> {
        self.float_vars()
            .filter_map(|(id, v)| v.grad().map(|g| (id, g)))
            .collect()
    }

    /// Like [`ParamVars::grads`], but moves each gradient out of its leaf
    /// instead of copying it (the leaves are left without a gradient): the
    /// training step's way, one tensor move per parameter and no copy.
    pub fn take_grads(&self) -> Grads<T> {
        self.float_vars()
            .filter_map(|(id, v)| v.take_grad().map(|g| (id, g)))
            .collect()
    }

    /// Writes buffers (running statistics) and counters back into `params`
    /// (the store these values were built from), by id and without copying
    /// (the store shares the new statistics' buffers). Parameters are left
    /// alone: the optimiser owns them.
    pub fn store_buffers(&self, params: &mut Params<T>) -> Result<()> {
        if self.slots.len() != params.len() {
            return Err(LayersError::InvalidArgument {
                op: "ParamVars::store_buffers",
                message: format!(
                    "built from a store of {} entries, given one of {}",
                    self.slots.len(),
                    params.len()
                ),
            });
        }
        for (i, slot) in self.slots.iter().enumerate() {
            let id = ParamId(i);
            if params.entry_at(id).map(|e| e.kind()) != Some(Kind::Buffer) {
                continue;
            }
            match slot {
                Slot::Counter(c) => params.set_counter_at(id, *c)?,
                Slot::Float(v) => params.set_tensor_at(id, v.value().clone())?,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::modules::{BatchNorm, Conv, ConvConfig, Mode};
    use crate::{Adam, AdamConfig, Init};

    /// A conv + BN pass: the pass's values share the store's buffers, the
    /// gradients come out by id, and Adam then writes every parameter in
    /// place (the buffers are unique again once the pass is dropped).
    #[test]
    fn a_step_shares_the_store_and_updates_it_in_place() {
        let mut p = Params::<f32>::new();
        let mut init = Init::new(3);
        let conv = Conv::new(
            &mut p,
            &mut init,
            "c",
            ConvConfig::conv2d(2, 3, 3).padding(1),
        )
        .unwrap();
        let bn = BatchNorm::new(&mut p, "bn", 3).unwrap();
        let x = Var::constant(init.uniform(&[2, 2, 4, 5], 1.0));

        let mut vars = ParamVars::leaves(&p);
        for (id, _, t) in p.trainable_ids() {
            assert!(vars.get(id).unwrap().value().shares_data(t), "{id}");
        }
        let y = conv.forward(&vars, &x).unwrap(); // [2, 3, 4, 5]
        let y = bn.forward(&mut vars, &y, Mode::Train).unwrap();
        y.mul(&y).unwrap().sum_all().unwrap().backward().unwrap();
        let grads = vars.take_grads();
        let ids: Vec<ParamId> = p.trainable_ids().map(|(id, _, _)| id).collect();
        assert_eq!(grads.iter().map(|(id, _)| id).collect::<Vec<_>>(), ids);
        vars.store_buffers(&mut p).unwrap();
        assert_eq!(p.counter("bn.num_batches_tracked").unwrap(), 1);
        drop(vars);

        let before: Vec<(*const f32, f32)> = ids
            .iter()
            .map(|&id| {
                let t = p.tensor_at(id).unwrap();
                (t.data().as_ptr(), t.data()[0])
            })
            .collect();
        let mut adam = Adam::new(AdamConfig::default()).unwrap();
        adam.step(&mut p, &grads).unwrap();
        for (&id, (ptr, first)) in ids.iter().zip(before) {
            let t = p.tensor_at(id).unwrap();
            assert_eq!(t.data().as_ptr(), ptr, "{id} was copied");
            // (A bias before BN gets a zero gradient up to rounding: BN
            // removes any shift.)
            if grads.get(id).unwrap().data()[0].abs() > 1e-6 {
                assert_ne!(t.data()[0], first, "{id} was not updated");
            }
        }
    }

    #[test]
    fn ids_of_another_kind_are_refused() {
        let mut p = Params::<f32>::new();
        let bn = BatchNorm::new(&mut p, "bn", 2).unwrap();
        let mut vars = ParamVars::constants(&p);
        let counter = p.id("bn.num_batches_tracked").unwrap();
        let weight = p.id("bn.weight").unwrap();
        assert!(vars.get(counter).is_err());
        assert!(vars.increment_counter(weight).is_err());
        assert!(vars.get(ParamId(99)).is_err());
        assert!(vars
            .replace(weight, Var::constant(Tensor::zeros(&[3])))
            .is_err());
        assert_eq!(bn.num_parameters(), 4);
    }
}
