//! [`Grads`]: the gradient store, one optional gradient per [`Params`]
//! entry, indexed by [`ParamId`].

use tensor::{Element, Tensor};

use super::{ParamId, Params};
use crate::error::{LayersError, Result};

/// Gradient store: one optional gradient per [`Params`] entry, indexed by
/// [`ParamId`] (PyTorch's `p.grad` for every parameter at once). The tape
/// fills it; the optimiser reads it. Names only through the `*_by_name`
/// helpers, which resolve them in a [`Params`].
#[derive(Debug, Clone, PartialEq)]
pub struct Grads<T: Element = f32> {
    slots: Vec<Option<Tensor<T>>>,
}

impl<T: Element> Default for Grads<T> {
    fn default() -> Self {
        Grads { slots: Vec::new() }
    }
}

impl<T: Element> Grads<T> {
    /// An empty store (every `p.grad` is `None`).
    pub fn new() -> Self {
        Self::default()
    }

    /// A zero gradient for every trainable parameter of `params`.
    pub fn zeros_like(params: &Params<T>) -> Self {
        params
            .trainable_ids()
            .map(|(id, _, t)| (id, Tensor::zeros(t.shape())))
            .collect()
    }

    /// Sets (replaces) the gradient of entry `id`.
    pub fn set(&mut self, id: ParamId, grad: Tensor<T>) {
        if self.slots.len() <= id.0 {
            self.slots.resize_with(id.0 + 1, || None);
        }
        self.slots[id.0] = Some(grad);
    }

    /// Sets the gradient of the entry called `name` in `params`.
    pub fn insert_by_name(
        &mut self,
        params: &Params<T>,
        name: &str,
        grad: Tensor<T>,
    ) -> Result<()> {
        let id = params.id(name).ok_or_else(|| LayersError::UnknownName {
            op: "Grads::insert_by_name",
            name: name.into(),
        })?;
        self.set(id, grad);
        Ok(())
    }

    /// Adds `grad` into the stored gradient of `id` (PyTorch's gradient
    /// accumulation across backward calls); the shapes must agree.
    pub fn accumulate(&mut self, id: ParamId, grad: &Tensor<T>) -> Result<()> {
        match self.slots.get_mut(id.0).and_then(|s| s.as_mut()) {
            None => {
                self.set(id, grad.clone());
                Ok(())
            }
            Some(stored) if stored.shape() == grad.shape() => {
                for (s, &g) in stored.data_mut().iter_mut().zip(grad.data()) {
                    *s += g;
                }
                Ok(())
            }
            Some(stored) => Err(LayersError::BadTensor {
                op: "Grads::accumulate",
                name: id.to_string(),
                expected: format!("shape {:?}", stored.shape()),
                found: format!("shape {:?}", grad.shape()),
            }),
        }
    }

    /// The gradient of entry `id`, if any.
    pub fn get(&self, id: ParamId) -> Option<&Tensor<T>> {
        self.slots.get(id.0).and_then(|s| s.as_ref())
    }

    /// The gradient of the entry called `name` in `params`, if any.
    pub fn get_by_name(&self, params: &Params<T>, name: &str) -> Option<&Tensor<T>> {
        params.id(name).and_then(|id| self.get(id))
    }

    /// Number of stored gradients.
    pub fn len(&self) -> usize {
        self.slots.iter().filter(|s| s.is_some()).count()
    }

    /// `true` if no gradient is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All stored gradients in id (state_dict) order.
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &Tensor<T>)> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.as_ref().map(|t| (ParamId(i), t)))
    }

    /// Fills every stored gradient with zeros, keeping the buffers
    /// (`optimizer.zero_grad(set_to_none=False)`).
    pub fn zero(&mut self) {
        for t in self.slots.iter_mut().flatten() {
            t.data_mut().iter_mut().for_each(|v| *v = T::zero());
        }
    }

    /// Drops every gradient (`optimizer.zero_grad(set_to_none=True)`).
    pub fn clear(&mut self) {
        self.slots.clear();
    }
}

impl<T: Element> FromIterator<(ParamId, Tensor<T>)> for Grads<T> {
    fn from_iter<I: IntoIterator<Item = (ParamId, Tensor<T>)>>(iter: I) -> Self {
        let mut g = Grads::new();
        for (id, t) in iter {
            g.set(id, t);
        }
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grads_accumulate_and_zero() {
        let mut p = Params::<f32>::new();
        p.add_parameter("c.conv.weight", Tensor::ones(&[4, 3, 3, 3]))
            .unwrap();
        p.add_parameter("c.bn.weight", Tensor::ones(&[4])).unwrap();
        p.add_parameter("c.bn.bias", Tensor::zeros(&[4])).unwrap();
        p.add_buffer("c.bn.running_mean", Tensor::zeros(&[4]))
            .unwrap();
        let mut g = Grads::zeros_like(&p);
        assert_eq!(g.len(), 3);
        let bias = p.id("c.bn.bias").unwrap();
        assert_eq!(bias, ParamId(2));
        g.accumulate(bias, &Tensor::full(&[4], 1.5)).unwrap();
        g.accumulate(bias, &Tensor::full(&[4], 1.0)).unwrap();
        assert_eq!(g.get_by_name(&p, "c.bn.bias").unwrap().data(), &[2.5; 4]);
        assert!(g.accumulate(bias, &Tensor::full(&[3], 1.0)).is_err());
        g.zero();
        assert_eq!(g.get(bias).unwrap().data(), &[0.0; 4]);
        g.clear();
        assert!(g.is_empty());
    }
}
