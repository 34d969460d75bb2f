//! Named parameters and buffers, keyed and ordered exactly like a PyTorch
//! `state_dict` ([`Params`], this file), the gradient store ([`Grads`],
//! `grads.rs`) and the dtype-neutral [`Array`] that the file formats
//! (safetensors, npy, checkpoints) exchange (`array.rs`).
//!
//! # One store, dense ids, no per-step copies
//!
//! [`Params`] holds plain tensors, no graph. Every entry gets a dense
//! [`ParamId`] (its state_dict position) when it is added; modules register
//! their entries at construction and keep the ids, so a forward pass
//! addresses the store by id and names are used only at load and save.
//! Each training step the model makes autograd values from the entries
//! ([`ParamVars`](crate::modules::ParamVars)); they *share* the store's
//! buffers, because a [`Tensor`] clone shares its reference-counted,
//! copy-on-write buffer instead of copying it. The tape returns the
//! gradients by id ([`Grads`], moved out of the leaves), and once the step's
//! graph is dropped the buffers are unique again, so the optimiser's update
//! ([`Params::tensor_mut_at`]) writes them in place. Per step nothing is
//! copied but the BN running statistics the forward recomputes.
//!
//! PyTorch equivalent: `module.state_dict()` (keys, order, values),
//! `module.named_parameters()` (the trainable subset), `p.requires_grad_(…)`,
//! `optimizer.zero_grad(set_to_none=False)` ([`Grads::zero`]).

use std::collections::HashMap;
use std::path::Path;

use tensor::{Element, Tensor};

use crate::error::{LayersError, Result, StateMismatch, TensorMismatch, MEMORY};

mod array;
mod grads;

pub(crate) use array::checked_numel;
pub use array::{Array, ArrayData, IntTensor};
pub use grads::Grads;

/// Whether an entry is learned (PyTorch `nn.Parameter`) or carried state
/// (`register_buffer`: BN running statistics and counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Parameter,
    Buffer,
}

/// The tensor of an entry: floating point (precision `T`) or `int64`.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<T: Element = f32> {
    Float(Tensor<T>),
    Int(IntTensor),
}

impl<T: Element> Value<T> {
    /// The shape of the stored tensor.
    pub fn shape(&self) -> &[usize] {
        match self {
            Value::Float(t) => t.shape(),
            Value::Int(t) => t.shape(),
        }
    }

    /// `T::NAME` for floats, `"i64"` for integers.
    pub fn dtype(&self) -> &'static str {
        match self {
            Value::Float(_) => T::NAME,
            Value::Int(_) => "i64",
        }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        tensor::shape::numel(self.shape())
    }

    /// The file representation.
    pub fn to_array(&self) -> Array {
        match self {
            Value::Float(t) => Array::from_tensor(t),
            Value::Int(t) => Array::from_int(t),
        }
    }
}

/// One named slot of a [`Params`].
#[derive(Debug, Clone, PartialEq)]
pub struct Entry<T: Element = f32> {
    kind: Kind,
    value: Value<T>,
    requires_grad: bool,
}

impl<T: Element> Entry<T> {
    /// Parameter or buffer.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// The stored tensor.
    pub fn value(&self) -> &Value<T> {
        &self.value
    }

    /// `true` if the optimiser updates this entry (never for buffers).
    pub fn requires_grad(&self) -> bool {
        self.requires_grad
    }
}

/// The dense id of a [`Params`] entry: its position in state_dict order,
/// fixed when the entry is added. Gradients ([`Grads`]) and the optimiser's
/// moments ([`Adam`](crate::Adam)) are indexed by it; names are used only to
/// load, save and look entries up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ParamId(pub usize);

impl std::fmt::Display for ParamId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "entry #{}", self.0)
    }
}

/// Named parameters and buffers in insertion order, which is the PyTorch
/// `state_dict` order when the model registers them in module order
/// (`conv.weight`, then `bn.weight`, `bn.bias`, `bn.running_mean`,
/// `bn.running_var`, `bn.num_batches_tracked`).
#[derive(Debug, Clone, PartialEq)]
pub struct Params<T: Element = f32> {
    entries: Vec<(String, Entry<T>)>,
    index: HashMap<String, usize>,
}

impl<T: Element> Default for Params<T> {
    fn default() -> Self {
        Params {
            entries: Vec::new(),
            index: HashMap::new(),
        }
    }
}

impl<T: Element> Params<T> {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    fn insert(&mut self, name: &str, kind: Kind, value: Value<T>) -> Result<()> {
        if name.is_empty() {
            return Err(LayersError::InvalidArgument {
                op: "Params::insert",
                message: "a tensor name must not be empty".into(),
            });
        }
        if self.index.contains_key(name) {
            return Err(LayersError::DuplicateName { name: name.into() });
        }
        let requires_grad = kind == Kind::Parameter && matches!(value, Value::Float(_));
        self.index.insert(name.to_string(), self.entries.len());
        self.entries.push((
            name.to_string(),
            Entry {
                kind,
                value,
                requires_grad,
            },
        ));
        Ok(())
    }

    /// Registers a trainable parameter (`requires_grad = true`).
    pub fn add_parameter(&mut self, name: &str, value: Tensor<T>) -> Result<()> {
        self.insert(name, Kind::Parameter, Value::Float(value))
    }

    /// Registers a float buffer (e.g. `bn.running_mean`); never trained.
    pub fn add_buffer(&mut self, name: &str, value: Tensor<T>) -> Result<()> {
        self.insert(name, Kind::Buffer, Value::Float(value))
    }

    /// Registers an `int64` buffer (e.g. `bn.num_batches_tracked`).
    pub fn add_int_buffer(&mut self, name: &str, value: IntTensor) -> Result<()> {
        self.insert(name, Kind::Buffer, Value::Int(value))
    }

    /// Number of entries (parameters and buffers).
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// `true` if nothing is registered.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// `true` if `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Entries in state_dict order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Entry<T>)> {
        self.entries.iter().map(|(n, e)| (n.as_str(), e))
    }

    /// Names in state_dict order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(n, _)| n.as_str())
    }

    /// The dense id of the entry called `name`.
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.index.get(name).map(|&i| ParamId(i))
    }

    /// The name of entry `id`.
    pub fn name_of(&self, id: ParamId) -> Option<&str> {
        self.entries.get(id.0).map(|(n, _)| n.as_str())
    }

    /// The entry with id `id`.
    pub fn entry_at(&self, id: ParamId) -> Option<&Entry<T>> {
        self.entries.get(id.0).map(|(_, e)| e)
    }

    /// The float tensor of entry `id`, mutable (the optimiser's update):
    /// its `data_mut` writes in place unless a live pass still shares the
    /// buffer, which it then copies first (copy-on-write, see the module
    /// doc); `None` for an unknown id or an integer buffer.
    pub fn tensor_mut_at(&mut self, id: ParamId) -> Option<&mut Tensor<T>> {
        match self.entries.get_mut(id.0).map(|(_, e)| &mut e.value) {
            Some(Value::Float(t)) => Some(t),
            _ => None,
        }
    }

    /// The float tensor of entry `id`.
    pub fn tensor_at(&self, id: ParamId) -> Option<&Tensor<T>> {
        match self.entries.get(id.0).map(|(_, e)| &e.value) {
            Some(Value::Float(t)) => Some(t),
            _ => None,
        }
    }

    /// Replaces the float tensor of entry `id` (a buffer's running statistic
    /// computed by a forward pass); the shape must stay the same.
    pub fn set_tensor_at(&mut self, id: ParamId, value: Tensor<T>) -> Result<()> {
        let name = self
            .name_of(id)
            .map_or_else(|| id.to_string(), str::to_string);
        match self.tensor_mut_at(id) {
            Some(t) if t.shape() == value.shape() => {
                *t = value;
                Ok(())
            }
            found => Err(LayersError::BadTensor {
                op: "Params::set_tensor_at",
                name,
                expected: match found {
                    Some(t) => format!("{}{:?}", T::NAME, t.shape()),
                    None => format!("a {} entry", T::NAME),
                },
                found: format!("{}{:?}", T::NAME, value.shape()),
            }),
        }
    }

    /// The value of the one-element integer buffer `id` (a counter).
    pub fn counter_at(&self, id: ParamId) -> Result<i64> {
        match self.entries.get(id.0) {
            Some((name, _)) => self.counter(name),
            None => Err(LayersError::UnknownName {
                op: "Params::counter_at",
                name: id.to_string(),
            }),
        }
    }

    /// Sets the one-element integer buffer `id`.
    pub fn set_counter_at(&mut self, id: ParamId, value: i64) -> Result<()> {
        self.counter_at(id)?;
        if let Some(Value::Int(t)) = self.entries.get_mut(id.0).map(|(_, e)| &mut e.value) {
            t.data_mut()[0] = value;
        }
        Ok(())
    }

    /// The trainable parameters with their ids, in state_dict order.
    pub fn trainable_ids(&self) -> impl Iterator<Item = (ParamId, &str, &Tensor<T>)> {
        self.entries
            .iter()
            .enumerate()
            .filter_map(|(i, (n, e))| match &e.value {
                Value::Float(t) if e.requires_grad => Some((ParamId(i), n.as_str(), t)),
                _ => None,
            })
    }

    /// The entry called `name`.
    pub fn get(&self, name: &str) -> Option<&Entry<T>> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }

    fn entry_mut(&mut self, op: &'static str, name: &str) -> Result<&mut Entry<T>> {
        match self.index.get(name) {
            Some(&i) => Ok(&mut self.entries[i].1),
            None => Err(LayersError::UnknownName {
                op,
                name: name.into(),
            }),
        }
    }

    fn entry(&self, op: &'static str, name: &str) -> Result<&Entry<T>> {
        self.get(name).ok_or_else(|| LayersError::UnknownName {
            op,
            name: name.into(),
        })
    }

    /// The float tensor called `name`.
    pub fn tensor(&self, name: &str) -> Result<&Tensor<T>> {
        match &self.entry("Params::tensor", name)?.value {
            Value::Float(t) => Ok(t),
            Value::Int(_) => Err(LayersError::BadTensor {
                op: "Params::tensor",
                name: name.into(),
                expected: format!("a {} tensor", T::NAME),
                found: "an i64 tensor".into(),
            }),
        }
    }

    /// Replaces the float tensor called `name`; the shape must stay the same.
    pub fn set_tensor(&mut self, name: &str, value: Tensor<T>) -> Result<()> {
        let entry = self.entry_mut("Params::set_tensor", name)?;
        match &mut entry.value {
            Value::Float(t) if t.shape() == value.shape() => {
                *t = value;
                Ok(())
            }
            other => Err(LayersError::BadTensor {
                op: "Params::set_tensor",
                name: name.into(),
                expected: format!("{}{:?}", other.dtype(), other.shape()),
                found: format!("{}{:?}", T::NAME, value.shape()),
            }),
        }
    }

    /// The elements of the float tensor called `name`, mutable in place
    /// (the shape cannot change through a slice).
    pub fn data_mut(&mut self, name: &str) -> Result<&mut [T]> {
        match &mut self.entry_mut("Params::data_mut", name)?.value {
            Value::Float(t) => Ok(t.data_mut()),
            Value::Int(_) => Err(LayersError::BadTensor {
                op: "Params::data_mut",
                name: name.into(),
                expected: format!("a {} tensor", T::NAME),
                found: "an i64 tensor".into(),
            }),
        }
    }

    /// The integer tensor called `name`.
    pub fn int(&self, name: &str) -> Result<&IntTensor> {
        match &self.entry("Params::int", name)?.value {
            Value::Int(t) => Ok(t),
            Value::Float(_) => Err(LayersError::BadTensor {
                op: "Params::int",
                name: name.into(),
                expected: "an i64 tensor".into(),
                found: format!("a {} tensor", T::NAME),
            }),
        }
    }

    /// The value of a one-element integer buffer (a counter).
    pub fn counter(&self, name: &str) -> Result<i64> {
        let t = self.int(name)?;
        match t.data() {
            [v] => Ok(*v),
            _ => Err(LayersError::BadTensor {
                op: "Params::counter",
                name: name.into(),
                expected: "one element".into(),
                found: format!("shape {:?}", t.shape()),
            }),
        }
    }

    /// Sets a one-element integer buffer.
    pub fn set_counter(&mut self, name: &str, value: i64) -> Result<()> {
        self.counter(name)?;
        if let Value::Int(t) = &mut self.entry_mut("Params::set_counter", name)?.value {
            t.data_mut()[0] = value;
        }
        Ok(())
    }

    /// Adds one to a counter (BatchNorm's `num_batches_tracked += 1`).
    pub fn increment_counter(&mut self, name: &str) -> Result<i64> {
        let next = self.counter(name)? + 1;
        self.set_counter(name, next)?;
        Ok(next)
    }

    /// Freezes or unfreezes a parameter (`p.requires_grad_(flag)`).
    /// Buffers can never require gradients.
    pub fn set_requires_grad(&mut self, name: &str, flag: bool) -> Result<()> {
        let entry = self.entry_mut("Params::set_requires_grad", name)?;
        if entry.kind == Kind::Buffer && flag {
            return Err(LayersError::InvalidArgument {
                op: "Params::set_requires_grad",
                message: format!("{name:?} is a buffer; buffers never require gradients"),
            });
        }
        entry.requires_grad = flag;
        Ok(())
    }

    /// The parameters the optimiser updates, in state_dict order.
    pub fn trainable(&self) -> impl Iterator<Item = (&str, &Tensor<T>)> {
        self.entries.iter().filter_map(|(n, e)| match &e.value {
            Value::Float(t) if e.requires_grad => Some((n.as_str(), t)),
            _ => None,
        })
    }

    /// Number of trainable scalars (PyTorch:
    /// `sum(p.numel() for p in model.parameters() if p.requires_grad)`).
    pub fn num_trainable(&self) -> usize {
        self.trainable().map(|(_, t)| t.numel()).sum()
    }

    /// Number of scalars in parameters, frozen or not.
    pub fn num_parameters(&self) -> usize {
        self.entries
            .iter()
            .filter(|(_, e)| e.kind == Kind::Parameter)
            .map(|(_, e)| e.value.numel())
            .sum()
    }

    /// Number of scalars in buffers (running stats and counters).
    pub fn num_buffer_elements(&self) -> usize {
        self.entries
            .iter()
            .filter(|(_, e)| e.kind == Kind::Buffer)
            .map(|(_, e)| e.value.numel())
            .sum()
    }

    /// The same set in another precision (counters unchanged).
    pub fn cast<U: Element>(&self) -> Params<U> {
        Params {
            entries: self
                .entries
                .iter()
                .map(|(n, e)| {
                    let value = match &e.value {
                        Value::Float(t) => Value::Float(t.cast::<U>()),
                        Value::Int(t) => Value::Int(t.clone()),
                    };
                    (
                        n.clone(),
                        Entry {
                            kind: e.kind,
                            value,
                            requires_grad: e.requires_grad,
                        },
                    )
                })
                .collect(),
            index: self.index.clone(),
        }
    }

    /// Every entry as a file array, in state_dict order.
    pub fn to_arrays(&self) -> Vec<(String, Array)> {
        self.entries
            .iter()
            .map(|(n, e)| (n.clone(), e.value.to_array()))
            .collect()
    }

    /// What differs between this set and `source` arrays: names missing
    /// from `source`, names only in `source`, and names whose shape differs
    /// or whose kind of data does not fit (float data for an integer buffer,
    /// integer or bool data for a float slot). Float precision may differ.
    pub fn diff_arrays(&self, source: &[(String, Array)]) -> StateMismatch {
        let mut mismatch = StateMismatch::default();
        let mut seen: HashMap<&str, &Array> = HashMap::new();
        for (name, array) in source {
            seen.insert(name.as_str(), array);
        }
        for (name, entry) in &self.entries {
            let expected = Some((
                entry.value.shape().to_vec(),
                entry.value.dtype().to_string(),
            ));
            match seen.get(name.as_str()) {
                None => mismatch.missing.push(TensorMismatch {
                    name: name.clone(),
                    expected,
                    found: None,
                }),
                Some(array) => {
                    let kind_fits = match entry.value {
                        Value::Float(_) => array.is_float(),
                        Value::Int(_) => array.is_int(),
                    };
                    if !kind_fits || array.shape != entry.value.shape() {
                        mismatch.mismatched.push(TensorMismatch {
                            name: name.clone(),
                            expected,
                            found: Some((array.shape.clone(), array.dtype().to_string())),
                        });
                    }
                }
            }
        }
        for (name, array) in source {
            if !self.index.contains_key(name) {
                mismatch.unexpected.push(TensorMismatch {
                    name: name.clone(),
                    expected: None,
                    found: Some((array.shape.clone(), array.dtype().to_string())),
                });
            }
        }
        mismatch
    }

    /// Strict load (PyTorch `load_state_dict(sd, strict=True)`): every entry
    /// must be in `source` with its shape, and `source` must hold nothing
    /// else; otherwise nothing is changed and the error lists every offending
    /// tensor. Float data of the other precision is converted.
    pub fn load_arrays(&mut self, source: &[(String, Array)]) -> Result<()> {
        self.load_arrays_except(source, |_| false)
    }

    /// Like [`Params::load_arrays`], but entries for which `keep(name)` is
    /// true are neither required nor loaded (they keep their current value,
    /// e.g. a re-initialised `conv0` when the number of views changes);
    /// a `source` tensor of that name is ignored.
    pub fn load_arrays_except(
        &mut self,
        source: &[(String, Array)],
        keep: impl Fn(&str) -> bool,
    ) -> Result<()> {
        let filtered: Vec<(String, Array)> =
            source.iter().filter(|(n, _)| !keep(n)).cloned().collect();
        let mut mismatch = self.diff_arrays(&filtered);
        mismatch.missing.retain(|m| !keep(&m.name));
        if !mismatch.is_empty() {
            return Err(LayersError::StateMismatch {
                source: MEMORY.into(),
                mismatch,
            });
        }
        for (name, array) in &filtered {
            check_loadable(name, array)?;
        }
        for (name, array) in filtered {
            let i = self.index[&name];
            let entry = &mut self.entries[i].1;
            entry.value = match entry.value {
                Value::Float(_) => Value::Float(array.to_tensor::<T>()?),
                Value::Int(_) => Value::Int(array.to_int()?),
            };
        }
        Ok(())
    }

    /// Strict load from another parameter set (same rules as
    /// [`Params::load_arrays`]).
    pub fn load_from(&mut self, source: &Params<T>) -> Result<()> {
        self.load_arrays(&source.to_arrays())
    }

    /// Strict load of a file's arrays, with the file named in errors.
    pub(crate) fn load_arrays_from_file(
        &mut self,
        source: &[(String, Array)],
        path: &Path,
    ) -> Result<()> {
        self.load_arrays(source).map_err(|e| e.at_path(path))
    }
}

/// Refuses weights that would only give nonsense: a NaN or ±∞ anywhere (an
/// all-NaN confidence map later, or a silently wrong depth), and a negative
/// BatchNorm `running_var` (its square root is NaN in eval mode). The error
/// names the tensor, the flat index and the value.
fn check_loadable(name: &str, array: &Array) -> Result<()> {
    let bad = |index: usize, value: f64, what: &str| LayersError::InvalidArgument {
        op: "load",
        message: format!(
            "tensor {name:?}{:?}: element {index} is {value} ({what})",
            array.shape
        ),
    };
    let values: Box<dyn Iterator<Item = f64> + '_> = match &array.data {
        ArrayData::F32(v) => Box::new(v.iter().map(|&x| x as f64)),
        ArrayData::F64(v) => Box::new(v.iter().copied()),
        _ => return Ok(()),
    };
    let variance = name.ends_with("running_var");
    for (i, x) in values.enumerate() {
        if !x.is_finite() {
            return Err(bad(i, x, "weights must be finite"));
        }
        if variance && x < 0.0 {
            return Err(bad(i, x, "a BatchNorm running variance must be ≥ 0"));
        }
    }
    Ok(())
}

/// One line per entry (`name  kind dtype[shape]`), then the totals: the
/// audit view of a model's state.
impl<T: Element> std::fmt::Display for Params<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let width = self.names().map(str::len).max().unwrap_or(0);
        for (name, e) in self.iter() {
            let kind = match (e.kind, e.requires_grad) {
                (Kind::Parameter, true) => "param",
                (Kind::Parameter, false) => "frozen",
                (Kind::Buffer, _) => "buffer",
            };
            writeln!(
                f,
                "{name:<width$}  {kind:<6} {}{:?}",
                e.value.dtype(),
                e.value.shape()
            )?;
        }
        write!(
            f,
            "{} entries, {} trainable scalars, {} parameter scalars, {} buffer scalars",
            self.len(),
            self.num_trainable(),
            self.num_parameters(),
            self.num_buffer_elements()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_weights_and_negative_variances_are_refused_and_nothing_changes() {
        let mut p = Params::<f32>::new();
        p.add_parameter("c.weight", Tensor::ones(&[2, 2])).unwrap();
        p.add_buffer("bn.running_var", Tensor::ones(&[2])).unwrap();
        let arrays = |w: [f32; 4], v: [f32; 2]| {
            vec![
                (
                    "c.weight".to_string(),
                    Array::new(&[2, 2], ArrayData::F32(w.to_vec())).unwrap(),
                ),
                (
                    "bn.running_var".to_string(),
                    Array::new(&[2], ArrayData::F32(v.to_vec())).unwrap(),
                ),
            ]
        };
        let e = p
            .load_arrays(&arrays([0.5, f32::NAN, 0.5, 0.5], [1.0, 1.0]))
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "load: tensor \"c.weight\"[2, 2]: element 1 is NaN (weights must be finite)"
        );
        let e = p
            .load_arrays(&arrays([0.5; 4], [1.0, -0.5]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"bn.running_var\"[2]: element 1 is -0.5 (a BatchNorm running variance must be ≥ 0)"), "{e}");
        let e = p
            .load_arrays(&arrays([0.5, 0.5, f32::INFINITY, 0.5], [1.0, 1.0]))
            .unwrap_err();
        assert!(e.to_string().contains("element 2 is inf"), "{e}");
        assert_eq!(
            p.tensor("c.weight").unwrap().data(),
            &[1.0; 4],
            "nothing changed"
        );
        p.load_arrays(&arrays([0.5; 4], [0.0, 2.0])).unwrap();
    }

    fn bn_block() -> Params<f32> {
        let mut p = Params::new();
        p.add_parameter("c.conv.weight", Tensor::ones(&[4, 3, 3, 3]))
            .unwrap();
        p.add_parameter("c.bn.weight", Tensor::ones(&[4])).unwrap();
        p.add_parameter("c.bn.bias", Tensor::zeros(&[4])).unwrap();
        p.add_buffer("c.bn.running_mean", Tensor::zeros(&[4]))
            .unwrap();
        p.add_buffer("c.bn.running_var", Tensor::ones(&[4]))
            .unwrap();
        p.add_int_buffer("c.bn.num_batches_tracked", IntTensor::scalar(0))
            .unwrap();
        p
    }

    #[test]
    fn keeps_insertion_order_and_counts() {
        let p = bn_block();
        let names: Vec<_> = p.names().collect();
        assert_eq!(
            names,
            [
                "c.conv.weight",
                "c.bn.weight",
                "c.bn.bias",
                "c.bn.running_mean",
                "c.bn.running_var",
                "c.bn.num_batches_tracked"
            ]
        );
        assert_eq!(p.num_trainable(), 108 + 8);
        assert_eq!(p.num_buffer_elements(), 9);
        assert!(!p.get("c.bn.running_var").unwrap().requires_grad());
        assert_eq!(
            p.get("c.bn.num_batches_tracked").unwrap().value().dtype(),
            "i64"
        );
    }

    #[test]
    fn display_lists_every_entry_and_the_totals() {
        let mut p = bn_block();
        p.set_requires_grad("c.bn.bias", false).unwrap();
        let text = p.to_string();
        assert!(
            text.contains("c.conv.weight             param  f32[4, 3, 3, 3]"),
            "{text}"
        );
        assert!(
            text.contains("c.bn.bias                 frozen f32[4]"),
            "{text}"
        );
        assert!(
            text.contains("c.bn.num_batches_tracked  buffer i64[]"),
            "{text}"
        );
        assert!(
            text.ends_with(
                "6 entries, 112 trainable scalars, 116 parameter scalars, 9 buffer scalars"
            ),
            "{text}"
        );
    }

    #[test]
    fn rejects_duplicates_and_bad_updates() {
        let mut p = bn_block();
        assert!(matches!(
            p.add_buffer("c.bn.bias", Tensor::zeros(&[4])),
            Err(LayersError::DuplicateName { .. })
        ));
        assert!(p.set_tensor("c.bn.bias", Tensor::zeros(&[5])).is_err());
        assert!(p.set_tensor("nope", Tensor::zeros(&[4])).is_err());
        assert!(p
            .set_tensor("c.bn.num_batches_tracked", Tensor::zeros(&[]))
            .is_err());
        assert!(p.set_requires_grad("c.bn.running_mean", true).is_err());
        assert!(p.tensor("c.bn.num_batches_tracked").is_err());
    }

    #[test]
    fn freezing_changes_the_trainable_count() {
        let mut p = bn_block();
        p.set_requires_grad("c.conv.weight", false).unwrap();
        assert_eq!(p.num_trainable(), 8);
        assert_eq!(p.num_parameters(), 116);
    }

    #[test]
    fn counters_increment() {
        let mut p = bn_block();
        assert_eq!(p.increment_counter("c.bn.num_batches_tracked").unwrap(), 1);
        assert_eq!(p.increment_counter("c.bn.num_batches_tracked").unwrap(), 2);
        assert_eq!(p.counter("c.bn.num_batches_tracked").unwrap(), 2);
        assert!(p.counter("c.bn.bias").is_err());
    }

    #[test]
    fn strict_load_lists_every_problem_and_changes_nothing() {
        let mut p = bn_block();
        let before = p.clone();
        let mut source = bn_block().to_arrays();
        source.retain(|(n, _)| n != "c.bn.bias");
        source[0].1 = Array::from_tensor(&Tensor::<f32>::zeros(&[4, 2, 3, 3]));
        source.push((
            "c.extra".into(),
            Array::from_tensor(&Tensor::<f32>::zeros(&[1])),
        ));
        let last = source.len() - 2;
        source[last].1 = Array::from_tensor(&Tensor::<f32>::zeros(&[]));
        let err = p.load_arrays(&source).unwrap_err();
        let LayersError::StateMismatch { mismatch, .. } = &err else {
            panic!("wrong error {err}");
        };
        assert_eq!(mismatch.missing.len(), 1);
        assert_eq!(mismatch.missing[0].name, "c.bn.bias");
        assert_eq!(mismatch.unexpected[0].name, "c.extra");
        let bad: Vec<_> = mismatch
            .mismatched
            .iter()
            .map(|m| m.name.as_str())
            .collect();
        assert_eq!(bad, ["c.conv.weight", "c.bn.num_batches_tracked"]);
        let text = err.to_string();
        assert!(
            text.contains("expected f32[4, 3, 3, 3], found f32[4, 2, 3, 3]"),
            "{text}"
        );
        assert_eq!(p, before);
    }

    #[test]
    fn load_except_keeps_the_named_entries() {
        let mut p = bn_block();
        let mut other = bn_block();
        other
            .set_tensor("c.bn.bias", Tensor::full(&[4], 2.0))
            .unwrap();
        let mut source = other.to_arrays();
        source[0].1 = Array::from_tensor(&Tensor::<f32>::zeros(&[4, 8, 3, 3]));
        p.load_arrays_except(&source, |n| n == "c.conv.weight")
            .unwrap();
        assert_eq!(p.tensor("c.bn.bias").unwrap().data(), &[2.0; 4]);
        assert_eq!(p.tensor("c.conv.weight").unwrap().data()[0], 1.0);
    }
}
