//! The dtype-neutral [`Array`] that the file formats (safetensors, npy,
//! checkpoints) exchange, and the `int64` [`IntTensor`] of BatchNorm's
//! counters.

use serde::{Deserialize, Serialize};
use tensor::{Element, Tensor};

use crate::error::{LayersError, Result};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
