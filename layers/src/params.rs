//! Named parameters and buffers, keyed and ordered exactly like a PyTorch
//! `state_dict`, plus the gradient store and the dtype-neutral [`Array`]
//! that the file formats (safetensors, npy, checkpoints) exchange.
//!
//! [`Params`] holds plain tensors, no graph: each training step the model
//! makes autograd leaves from the trainable entries, the tape returns the
//! gradients indexed by each entry's dense [`ParamId`] ([`Grads`]), and the
//! optimiser updates the tensors here in place.
//!
//! PyTorch equivalent: `module.state_dict()` (keys, order, values),
//! `module.named_parameters()` (the trainable subset), `p.requires_grad_(…)`,
//! `optimizer.zero_grad(set_to_none=False)` ([`Grads::zero`]).

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tensor::{Element, Tensor};

use crate::error::{LayersError, Result, StateMismatch, TensorMismatch, MEMORY};

/// `prod(shape)`, or `None` on overflow (shapes read from files can be
/// arbitrary).
pub(crate) fn checked_numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// An integer tensor (PyTorch `int64`), used for BatchNorm's
/// `num_batches_tracked` counter so that its dtype survives a round trip.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IntTensor {
    shape: Vec<usize>,
    data: Vec<i64>,
}

impl IntTensor {
    /// From a shape and a row-major buffer; the length must match.
    pub fn from_vec(shape: &[usize], data: Vec<i64>) -> Result<Self> {
        if checked_numel(shape) != Some(data.len()) {
            return Err(LayersError::InvalidArgument {
                op: "IntTensor::from_vec",
                message: format!("shape {shape:?} does not hold {} elements", data.len()),
            });
        }
        Ok(IntTensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// A rank-0 integer (PyTorch `torch.tensor(value, dtype=torch.long)`).
    pub fn scalar(value: i64) -> Self {
        IntTensor {
            shape: Vec::new(),
            data: vec![value],
        }
    }

    /// The shape, outermost axis first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The elements in row-major order.
    pub fn data(&self) -> &[i64] {
        &self.data
    }

    /// The elements in row-major order, mutable.
    pub fn data_mut(&mut self) -> &mut [i64] {
        &mut self.data
    }
}

/// Element data of an [`Array`], one variant per supported file dtype.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ArrayData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    I32(Vec<i32>),
    Bool(Vec<bool>),
}

impl ArrayData {
    /// Appends the elements as little-endian bytes (bools as one byte 0/1),
    /// the raw layout of both safetensors and `.npy` bodies.
    pub fn extend_le_bytes(&self, out: &mut Vec<u8>) {
        match self {
            ArrayData::F32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            ArrayData::F64(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            ArrayData::I64(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            ArrayData::I32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            ArrayData::Bool(v) => v.iter().for_each(|&x| out.push(u8::from(x))),
        }
    }
}

/// A dtype-tagged n-d array exactly as a file stores it (row-major).
/// The bridge between [`Tensor`]/[`IntTensor`] and safetensors, npy and
/// checkpoint files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

impl Array {
    /// An array from a shape and data; the lengths must agree.
    pub fn new(shape: &[usize], data: ArrayData) -> Result<Self> {
        let array = Array {
            shape: shape.to_vec(),
            data,
        };
        if checked_numel(shape) != Some(array.len()) {
            return Err(LayersError::InvalidArgument {
                op: "Array::new",
                message: format!("shape {shape:?} does not hold {} elements", array.len()),
            });
        }
        Ok(array)
    }

    /// The fields are public, so a hand-built array may disagree with itself.
    fn check_len(&self, op: &'static str) -> Result<()> {
        if checked_numel(&self.shape) == Some(self.len()) {
            return Ok(());
        }
        Err(LayersError::InvalidArgument {
            op,
            message: format!(
                "shape {:?} does not hold {} elements",
                self.shape,
                self.len()
            ),
        })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match &self.data {
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::Bool(v) => v.len(),
        }
    }

    /// `true` for zero elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `"f32"`, `"f64"`, `"i64"`, `"i32"` or `"bool"`.
    pub fn dtype(&self) -> &'static str {
        match &self.data {
            ArrayData::F32(_) => "f32",
            ArrayData::F64(_) => "f64",
            ArrayData::I64(_) => "i64",
            ArrayData::I32(_) => "i32",
            ArrayData::Bool(_) => "bool",
        }
    }

    /// `true` for the floating-point dtypes.
    pub fn is_float(&self) -> bool {
        matches!(self.data, ArrayData::F32(_) | ArrayData::F64(_))
    }

    /// `true` for the integer dtypes.
    pub fn is_int(&self) -> bool {
        matches!(self.data, ArrayData::I64(_) | ArrayData::I32(_))
    }

    /// The array of a float tensor, in the tensor's own precision
    /// (`f32` → F32, `f64` → F64; exact).
    pub fn from_tensor<T: Element>(t: &Tensor<T>) -> Self {
        let data = if T::NAME == "f32" {
            ArrayData::F32(t.data().iter().map(|v| v.as_f64() as f32).collect())
        } else {
            ArrayData::F64(t.data().iter().map(|v| v.as_f64()).collect())
        };
        Array {
            shape: t.shape().to_vec(),
            data,
        }
    }

    /// The array of an integer tensor (I64).
    pub fn from_int(t: &IntTensor) -> Self {
        Array {
            shape: t.shape.clone(),
            data: ArrayData::I64(t.data.clone()),
        }
    }

    /// A float tensor of precision `T`; F32/F64 data is converted (f32 → f64
    /// is exact, f64 → f32 rounds to nearest). Integer and bool data is
    /// refused: silently turning labels or masks into floats hides bugs.
    pub fn to_tensor<T: Element>(&self) -> Result<Tensor<T>> {
        self.check_len("Array::to_tensor")?;
        let data: Vec<T> = match &self.data {
            ArrayData::F32(v) => v.iter().map(|&x| T::of(x as f64)).collect(),
            ArrayData::F64(v) => v.iter().map(|&x| T::of(x)).collect(),
            _ => {
                return Err(LayersError::BadTensor {
                    op: "Array::to_tensor",
                    name: String::new(),
                    expected: "f32 or f64 data".into(),
                    found: self.dtype().into(),
                })
            }
        };
        Ok(Tensor::from_vec(&self.shape, data)?)
    }

    /// An integer tensor; I64 and I32 data are accepted.
    pub fn to_int(&self) -> Result<IntTensor> {
        self.check_len("Array::to_int")?;
        let data = match &self.data {
            ArrayData::I64(v) => v.clone(),
            ArrayData::I32(v) => v.iter().map(|&x| x as i64).collect(),
            _ => {
                return Err(LayersError::BadTensor {
                    op: "Array::to_int",
                    name: String::new(),
                    expected: "i64 or i32 data".into(),
                    found: self.dtype().into(),
                })
            }
        };
        IntTensor::from_vec(&self.shape, data)
    }
}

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

    /// The float tensor of entry `id`, mutable in place (the optimiser's
    /// update); `None` for an unknown id or an integer buffer.
    pub fn tensor_mut_at(&mut self, id: ParamId) -> Option<&mut Tensor<T>> {
        match self.entries.get_mut(id.0).map(|(_, e)| &mut e.value) {
            Some(Value::Float(t)) => Some(t),
            _ => None,
        }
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
    fn inconsistent_arrays_are_refused_not_panicked_on() {
        let bogus = Array {
            shape: vec![usize::MAX, 4],
            data: ArrayData::F32(vec![1.0]),
        };
        assert!(bogus.to_tensor::<f32>().is_err());
        let bogus = Array {
            shape: vec![2],
            data: ArrayData::I64(vec![1]),
        };
        assert!(bogus.to_int().is_err());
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

    #[test]
    fn grads_accumulate_and_zero() {
        let p = bn_block();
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
