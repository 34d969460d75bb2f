//! The one error type of the `autograd` crate.

use crate::tape::NodeId;
use std::fmt;
use tensor::TensorError;

/// One input of a failed op, as it appears in the tape dump: its node id
/// (`None` for a constant, which has no node) and its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Operand {
    pub node: Option<NodeId>,
    pub shape: Vec<usize>,
}

impl fmt::Display for Operand {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.node {
            Some(id) => write!(f, "{id} {:?}", self.shape),
            None => write!(f, "const {:?}", self.shape),
        }
    }
}

/// A kernel that rejected its inputs: the op, its operands and the kernel's
/// error. Boxed inside [`AutogradError::Op`] to keep `Result`s small.
#[derive(Debug, Clone, PartialEq)]
pub struct OpFailure {
    pub op: &'static str,
    pub inputs: Vec<Operand>,
    pub source: TensorError,
}

/// Everything that can go wrong while recording or differentiating. Each
/// variant names the op and the node ids involved (the same ids `dump()`
/// prints), and kernel failures carry the kernel's own [`TensorError`].
#[derive(Debug, Clone, PartialEq)]
pub enum AutogradError {
    /// A kernel rejected its inputs (shape mismatch, bad axis, bad reshape, …).
    Op(Box<OpFailure>),
    /// An input was recorded on a graph that `backward` has already consumed;
    /// `detach()` it to use its value as a constant.
    GraphConsumed { op: &'static str, node: NodeId },
    /// `backward` was called on a value that does not depend on any leaf
    /// requiring grad (a constant, or a result computed under `no_grad`).
    NoGraph { shape: Vec<usize> },
    /// `backward()` needs a one-element output; use `backward_with(seed)`.
    NotScalar {
        node: Option<NodeId>,
        shape: Vec<usize>,
    },
    /// The seed given to `backward_with` does not have the output's shape.
    SeedShape {
        node: Option<NodeId>,
        shape: Vec<usize>,
        seed_shape: Vec<usize>,
    },
    /// A vector-Jacobian product failed while running `backward` at `node`.
    Backward {
        op: &'static str,
        /// `None` when the output itself is a leaf.
        node: Option<NodeId>,
        source: Box<TensorError>,
    },
    /// A gradient check was set up wrongly (input count, shapes, config).
    Gradcheck { message: String },
}

impl fmt::Display for AutogradError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AutogradError::Op(failure) => {
                let OpFailure { op, inputs, source } = failure.as_ref();
                write!(f, "{op}(")?;
                for (i, input) in inputs.iter().enumerate() {
                    if i > 0 {
                        write!(f, ", ")?;
                    }
                    write!(f, "{input}")?;
                }
                write!(f, ") failed: {source}")
            }
            AutogradError::GraphConsumed { op, node } => write!(
                f,
                "{op}: input {node} belongs to a graph that backward() already consumed \
                 (detach() it to use its value as a constant)"
            ),
            AutogradError::NoGraph { shape } => write!(
                f,
                "backward: the output {shape:?} does not depend on any leaf that requires grad"
            ),
            AutogradError::NotScalar { node, shape } => write!(
                f,
                "backward: output {} has shape {shape:?}; backward() needs one element, \
                 use backward_with(seed)",
                describe(*node)
            ),
            AutogradError::SeedShape {
                node,
                shape,
                seed_shape,
            } => write!(
                f,
                "backward_with: output {} has shape {shape:?} but the seed has shape {seed_shape:?}",
                describe(*node)
            ),
            AutogradError::Backward { op, node, source } => {
                write!(f, "backward of {} {op} failed: {source}", describe(*node))
            }
            AutogradError::Gradcheck { message } => write!(f, "gradcheck: {message}"),
        }
    }
}

fn describe(node: Option<NodeId>) -> String {
    node.map_or_else(|| "leaf".to_string(), |id| id.to_string())
}

impl AutogradError {
    /// The kernel error underneath, if a kernel failed.
    pub fn tensor_error(&self) -> Option<&TensorError> {
        match self {
            AutogradError::Op(failure) => Some(&failure.source),
            AutogradError::Backward { source, .. } => Some(source),
            _ => None,
        }
    }
}

impl std::error::Error for AutogradError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.tensor_error()
            .map(|e| e as &(dyn std::error::Error + 'static))
    }
}

/// `Result` with [`AutogradError`].
pub type Result<T> = std::result::Result<T, AutogradError>;
