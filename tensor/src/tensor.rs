//! The [`Tensor`]: a contiguous row-major n-dimensional array with a
//! reference-counted, copy-on-write buffer.
//!
//! # Shared storage
//!
//! The buffer sits behind an [`Arc`]: `clone()` shares it (one reference
//! count, no element copied) and the first [`Tensor::data_mut`] on a shared
//! buffer copies it (`Arc::make_mut`), so a tensor still behaves as a value:
//! writing to one clone never changes another. What this buys is that a
//! model's parameters, the autograd leaves made from them each step and the
//! tensors a recorded op saves for backward are one buffer, and an optimiser
//! that writes the parameter after the step's graph is gone writes it in
//! place (the buffer is unique again). [`Tensor::shares_data`] tells whether
//! two tensors use the same buffer (tests check the no-copy paths with it).
//! `Arc`, not `Rc`, keeps tensors `Send + Sync` for the parallel kernels and
//! for moving models across threads.
//!
//! When the last reference to a large buffer goes, its `Vec` returns to the
//! buffer pool ([`crate::pool`]) for the next kernel output of that size.

use std::sync::Arc;

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::shape::{numel, strides};

/// A contiguous, row-major n-dimensional array of `T` (default `f32`).
///
/// There are no views and no strides other than row-major: every kernel reads
/// `data()` as a flat slice, which keeps kernels simple and auditable. Ops that
/// change the layout (permute, narrow, …) copy.
#[derive(Clone, PartialEq)]
pub struct Tensor<T: Element = f32> {
    shape: Vec<usize>,
    data: Arc<Buffer<T>>,
}

/// A tensor's elements: a `Vec` that goes back to the pool when dropped.
#[derive(PartialEq)]
struct Buffer<T: Element>(Vec<T>);

impl<T: Element> Buffer<T> {
    fn new(v: Vec<T>) -> Self {
        T::pool().adopt(&v);
        Buffer(v)
    }

    /// The `Vec`, out of the pool's accounting.
    fn into_vec(mut self) -> Vec<T> {
        let v = std::mem::take(&mut self.0);
        T::pool().forget(&v);
        v
    }
}

impl<T: Element> Clone for Buffer<T> {
    /// The copy of copy-on-write, into a pooled buffer.
    fn clone(&self) -> Self {
        let mut v = crate::pool::take(self.0.len());
        v.copy_from_slice(&self.0);
        Buffer::new(v)
    }
}

impl<T: Element> Drop for Buffer<T> {
    fn drop(&mut self) {
        T::pool().give_back(std::mem::take(&mut self.0));
    }
}

impl<T: Element> std::ops::Deref for Buffer<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.0
    }
}

impl<T: Element> std::ops::DerefMut for Buffer<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.0
    }
}

impl<T: Element> Tensor<T> {
    /// A tensor from a shape and a row-major buffer; the length must match.
    pub fn from_vec(shape: &[usize], data: Vec<T>) -> Result<Self> {
        if numel(shape) != data.len() {
            return Err(TensorError::BadLength {
                op: "from_vec",
                shape: shape.to_vec(),
                len: data.len(),
            });
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data: Arc::new(Buffer::new(data)),
        })
    }

    /// A tensor filled with `value`.
    pub fn full(shape: &[usize], value: T) -> Self {
        Tensor {
            shape: shape.to_vec(),
            data: Arc::new(Buffer::new(vec![value; numel(shape)])),
        }
    }

    /// A tensor of zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, T::zero())
    }

    /// A tensor of ones.
    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, T::one())
    }

    /// A rank-0 tensor holding one value.
    pub fn scalar(value: T) -> Self {
        Tensor {
            shape: Vec::new(),
            data: Arc::new(Buffer::new(vec![value])),
        }
    }

    /// A tensor whose element at flat index `i` is `f(i)`.
    pub fn from_fn(shape: &[usize], f: impl FnMut(usize) -> T) -> Self {
        Tensor {
            shape: shape.to_vec(),
            data: Arc::new(Buffer::new((0..numel(shape)).map(f).collect())),
        }
    }

    /// The shape, outermost axis first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The number of axes.
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// The number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// Row-major strides in elements.
    pub fn strides(&self) -> Vec<usize> {
        strides(&self.shape)
    }

    /// The elements in row-major order.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The elements in row-major order, mutable. Copies the buffer first if
    /// it is shared with a clone (copy-on-write), so no other tensor sees
    /// the writes; a unique buffer is written in place. Take the slice once
    /// per loop, not once per element (each call checks the reference count).
    pub fn data_mut(&mut self) -> &mut [T] {
        Arc::make_mut(&mut self.data).as_mut_slice()
    }

    /// Gives up the buffer (copied only if it is shared).
    pub fn into_data(self) -> Vec<T> {
        Arc::try_unwrap(self.data)
            .unwrap_or_else(|shared| (*shared).clone())
            .into_vec()
    }

    /// Gives up shape and buffer (copied only if it is shared).
    pub fn into_parts(self) -> (Vec<usize>, Vec<T>) {
        let data = Arc::try_unwrap(self.data)
            .unwrap_or_else(|shared| (*shared).clone())
            .into_vec();
        (self.shape, data)
    }

    /// `true` if `self` and `other` use the same buffer (one is a clone of
    /// the other and neither has been written since).
    pub fn shares_data(&self, other: &Tensor<T>) -> bool {
        Arc::ptr_eq(&self.data, &other.data)
    }

    /// The element at a multi-index, or `None` if the index is out of range.
    pub fn get(&self, index: &[usize]) -> Option<T> {
        if index.len() != self.shape.len() || index.iter().zip(&self.shape).any(|(i, n)| i >= n) {
            return None;
        }
        let flat = index
            .iter()
            .zip(self.strides())
            .map(|(i, s)| i * s)
            .sum::<usize>();
        Some(self.data[flat])
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<T> {
        if self.data.len() != 1 {
            return Err(TensorError::BadRank {
                op: "item",
                shape: self.shape.clone(),
                expected: "exactly one element".into(),
            });
        }
        Ok(self.data[0])
    }

    /// The same data under a new shape with the same element count.
    /// Reshaping a contiguous tensor never copies.
    pub fn reshape(self, shape: &[usize]) -> Result<Self> {
        if numel(shape) != self.data.len() {
            return Err(TensorError::BadReshape {
                op: "reshape",
                from: self.shape,
                to: shape.to_vec(),
            });
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data: self.data,
        })
    }

    /// Converts every element to another precision (`f32` ↔ `f64`).
    pub fn cast<U: Element>(&self) -> Tensor<U> {
        Tensor {
            shape: self.shape.clone(),
            data: Arc::new(Buffer::new(
                self.data.iter().map(|v| U::of(v.as_f64())).collect(),
            )),
        }
    }

    /// Applies `f` to every element, producing a new tensor.
    pub fn map(&self, f: impl Fn(T) -> T + Sync + Send) -> Self {
        Tensor {
            shape: self.shape.clone(),
            data: Arc::new(Buffer::new(self.data.iter().map(|&v| f(v)).collect())),
        }
    }

    /// `true` if every element is finite.
    pub fn all_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }
}

impl<T: Element> std::fmt::Debug for Tensor<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        const SHOWN: usize = 8;
        write!(f, "Tensor<{}>{:?} [", T::NAME, self.shape)?;
        for (i, v) in self.data.iter().take(SHOWN).enumerate() {
            if i > 0 {
                write!(f, ", ")?;
            }
            write!(f, "{v:.6}")?;
        }
        if self.data.len() > SHOWN {
            write!(f, ", … ({} more)", self.data.len() - SHOWN)?;
        }
        write!(f, "]")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_vec_checks_length() {
        assert!(Tensor::<f32>::from_vec(&[2, 3], vec![0.0; 5]).is_err());
        let t = Tensor::<f32>::from_vec(&[2, 3], (0..6).map(|i| i as f32).collect()).unwrap();
        assert_eq!(t.get(&[1, 2]), Some(5.0));
        assert_eq!(t.get(&[2, 0]), None);
    }

    #[test]
    fn reshape_keeps_data_and_checks_count() {
        let t = Tensor::<f64>::from_fn(&[2, 3], |i| i as f64);
        let r = t.clone().reshape(&[3, 2]).unwrap();
        assert_eq!(r.data(), t.data());
        assert!(matches!(
            t.reshape(&[4, 2]),
            Err(TensorError::BadReshape { .. })
        ));
    }

    #[test]
    fn clones_share_the_buffer_until_written() {
        let a = Tensor::<f32>::from_fn(&[2, 3], |i| i as f32);
        let mut b = a.clone();
        assert!(b.shares_data(&a));
        let unique = Tensor::<f32>::zeros(&[4]);
        let mut c = unique;
        let before = c.data().as_ptr();
        c.data_mut()[0] = 1.0; // unique: written in place
        assert_eq!(c.data().as_ptr(), before);
        b.data_mut()[0] = 7.0; // shared: copied first, `a` unchanged
        assert!(!b.shares_data(&a));
        assert_eq!(a.data()[0], 0.0);
        assert_eq!(b.data()[..2], [7.0, 1.0]);
        assert_eq!(a.clone().into_data(), a.data());
    }
}
