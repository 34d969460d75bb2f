//! The one error type of the `tensor` crate.

use std::fmt;

/// Everything a caller can get wrong when calling a kernel. Each variant names
/// the op (`"add"`, `"conv3d"`, …) and the shapes involved, so a message alone
/// says what went wrong.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorError {
    /// Two shapes that had to agree (or broadcast) do not.
    ShapeMismatch {
        op: &'static str,
        lhs: Vec<usize>,
        rhs: Vec<usize>,
        /// What had to hold, e.g. `"broadcastable"` or `"lhs[1] == rhs[0]"`.
        expected: String,
    },
    /// An axis outside `-ndim..ndim`.
    BadAxis {
        op: &'static str,
        axis: isize,
        shape: Vec<usize>,
    },
    /// A reshape whose element count differs.
    BadReshape {
        op: &'static str,
        from: Vec<usize>,
        to: Vec<usize>,
    },
    /// A tensor of the wrong rank for the op.
    BadRank {
        op: &'static str,
        shape: Vec<usize>,
        expected: String,
    },
    /// A data buffer whose length does not match the shape.
    BadLength {
        op: &'static str,
        shape: Vec<usize>,
        len: usize,
    },
    /// An index (gather, index_select, narrow) outside its axis.
    IndexOutOfRange {
        op: &'static str,
        index: i64,
        axis_len: usize,
    },
    /// Any other bad argument: a stride of 0, an empty concat list, …
    InvalidArgument { op: &'static str, message: String },
}

impl fmt::Display for TensorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TensorError::ShapeMismatch {
                op,
                lhs,
                rhs,
                expected,
            } => write!(
                f,
                "{op}: shapes {lhs:?} and {rhs:?} do not match (expected {expected})"
            ),
            TensorError::BadAxis { op, axis, shape } => write!(
                f,
                "{op}: axis {axis} is out of range for shape {shape:?} (rank {})",
                shape.len()
            ),
            TensorError::BadReshape { op, from, to } => write!(
                f,
                "{op}: cannot reshape {from:?} ({} elements) into {to:?} ({} elements)",
                from.iter().product::<usize>(),
                to.iter().product::<usize>()
            ),
            TensorError::BadRank {
                op,
                shape,
                expected,
            } => write!(f, "{op}: got shape {shape:?}, expected {expected}"),
            TensorError::BadLength { op, shape, len } => write!(
                f,
                "{op}: shape {shape:?} needs {} elements, got a buffer of {len}",
                shape.iter().product::<usize>()
            ),
            TensorError::IndexOutOfRange {
                op,
                index,
                axis_len,
            } => write!(
                f,
                "{op}: index {index} is out of range for an axis of length {axis_len}"
            ),
            TensorError::InvalidArgument { op, message } => write!(f, "{op}: {message}"),
        }
    }
}

impl std::error::Error for TensorError {}

/// `Result` with [`TensorError`].
pub type Result<T> = std::result::Result<T, TensorError>;
