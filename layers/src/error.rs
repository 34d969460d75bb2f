//! The one error type of the `layers` crate.

use std::fmt;
use std::path::{Path, PathBuf};

use tensor::TensorError;

/// A tensor that two state collections disagree on: by name, with both shapes
/// and dtypes (`None` on the side that lacks it).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorMismatch {
    /// State-dict key, e.g. `feature.conv0.0.conv.weight`.
    pub name: String,
    /// Shape and dtype the receiving side (the model) expects.
    pub expected: Option<(Vec<usize>, String)>,
    /// Shape and dtype the source (file, other state) holds.
    pub found: Option<(Vec<usize>, String)>,
}

/// Everything that differs between an expected set of named tensors and a
/// supplied one. Every offending tensor is listed, not only the first.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StateMismatch {
    /// Expected but absent from the source.
    pub missing: Vec<TensorMismatch>,
    /// In the source but not expected.
    pub unexpected: Vec<TensorMismatch>,
    /// Present on both sides with different shapes or dtypes.
    pub mismatched: Vec<TensorMismatch>,
}

impl StateMismatch {
    /// `true` when nothing differs.
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.mismatched.is_empty()
    }
}

fn describe(side: &Option<(Vec<usize>, String)>) -> String {
    match side {
        Some((shape, dtype)) => format!("{dtype}{shape:?}"),
        None => "nothing".into(),
    }
}

impl fmt::Display for StateMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} missing, {} unexpected, {} with a different shape or dtype",
            self.missing.len(),
            self.unexpected.len(),
            self.mismatched.len()
        )?;
        for (label, list) in [
            ("missing", &self.missing),
            ("unexpected", &self.unexpected),
            ("mismatched", &self.mismatched),
        ] {
            for m in list {
                write!(
                    f,
                    "\n  {label} {}: expected {}, found {}",
                    m.name,
                    describe(&m.expected),
                    describe(&m.found)
                )?;
            }
        }
        Ok(())
    }
}

/// Everything that can go wrong in `layers`: bad arguments, bad shapes,
/// unreadable or malformed files, and state that does not fit a model.
/// I/O and format errors carry the file path (or `<memory>` for byte
/// buffers) and what was expected there.
#[derive(Debug)]
pub enum LayersError {
    /// A tensor kernel rejected its arguments.
    Tensor(TensorError),
    /// A recorded op (a layer module's forward) failed; the autograd error
    /// names the op, the node ids and the shapes.
    Autograd(autograd::AutogradError),
    /// The operating system failed to read, write or rename a file.
    Io {
        path: PathBuf,
        /// What we were doing, e.g. `"reading a safetensors file"`.
        action: String,
        source: std::io::Error,
    },
    /// A file (or a stream inside one: a zip member, a pickle) is malformed
    /// at `location` (a byte offset, a member name, an opcode).
    Parse {
        path: PathBuf,
        location: String,
        /// What was expected there (and what was found).
        expected: String,
    },
    /// A file (or byte buffer) does not follow its format.
    Format {
        path: PathBuf,
        /// `"safetensors"`, `"npy"` or `"checkpoint"`.
        format: &'static str,
        /// What was expected at the failing spot and what was found.
        message: String,
    },
    /// Named tensors that do not fit the receiving parameter set or optimiser.
    StateMismatch {
        /// Where the state came from (a file, or `<memory>`).
        source: PathBuf,
        mismatch: StateMismatch,
    },
    /// A checkpoint written by another format version or for another model.
    Incompatible {
        path: PathBuf,
        what: &'static str,
        expected: String,
        found: String,
    },
    /// A parameter or buffer name that is not in the set.
    UnknownName { op: &'static str, name: String },
    /// A name inserted twice.
    DuplicateName { name: String },
    /// A tensor whose shape or dtype does not fit the named slot.
    BadTensor {
        op: &'static str,
        name: String,
        expected: String,
        found: String,
    },
    /// Any other bad argument (a negative learning rate, an empty shape, …).
    InvalidArgument { op: &'static str, message: String },
}

/// Label used as the path of errors about in-memory buffers.
pub const MEMORY: &str = "<memory>";

impl LayersError {
    pub(crate) fn io(path: &Path, action: impl Into<String>, source: std::io::Error) -> Self {
        LayersError::Io {
            path: path.to_path_buf(),
            action: action.into(),
            source,
        }
    }

    pub(crate) fn parse(
        path: &Path,
        location: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        LayersError::Parse {
            path: path.to_path_buf(),
            location: location.into(),
            expected: expected.into(),
        }
    }

    pub(crate) fn format(path: &Path, format: &'static str, message: impl Into<String>) -> Self {
        LayersError::Format {
            path: path.to_path_buf(),
            format,
            message: message.into(),
        }
    }

    /// Re-labels a `<memory>` error with the file it came from.
    pub fn at_path(self, path: &Path) -> Self {
        match self {
            LayersError::Format {
                path: p,
                format,
                message,
            } if p.as_os_str() == MEMORY => LayersError::Format {
                path: path.to_path_buf(),
                format,
                message,
            },
            LayersError::StateMismatch { source, mismatch } if source.as_os_str() == MEMORY => {
                LayersError::StateMismatch {
                    source: path.to_path_buf(),
                    mismatch,
                }
            }
            other => other,
        }
    }
}

impl fmt::Display for LayersError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LayersError::Tensor(e) => write!(f, "{e}"),
            LayersError::Autograd(e) => write!(f, "{e}"),
            LayersError::Io {
                path,
                action,
                source,
            } => write!(f, "{}: {action} failed: {source}", path.display()),
            LayersError::Parse {
                path,
                location,
                expected,
            } => write!(f, "{} {location}: {expected}", path.display()),
            LayersError::Format {
                path,
                format,
                message,
            } => write!(
                f,
                "{}: not a valid {format} file: {message}",
                path.display()
            ),
            LayersError::StateMismatch { source, mismatch } => write!(
                f,
                "{}: the tensors do not fit: {mismatch}",
                source.display()
            ),
            LayersError::Incompatible {
                path,
                what,
                expected,
                found,
            } => write!(
                f,
                "{}: {what} is {found:?}, expected {expected:?}",
                path.display()
            ),
            LayersError::UnknownName { op, name } => write!(f, "{op}: no tensor named {name:?}"),
            LayersError::DuplicateName { name } => {
                write!(f, "a tensor named {name:?} is already registered")
            }
            LayersError::BadTensor {
                op,
                name,
                expected,
                found,
            } => write!(f, "{op}: tensor {name:?} must be {expected}, got {found}"),
            LayersError::InvalidArgument { op, message } => write!(f, "{op}: {message}"),
        }
    }
}

impl std::error::Error for LayersError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LayersError::Tensor(e) => Some(e),
            LayersError::Autograd(e) => Some(e),
            LayersError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

impl From<TensorError> for LayersError {
    fn from(e: TensorError) -> Self {
        LayersError::Tensor(e)
    }
}

impl From<autograd::AutogradError> for LayersError {
    fn from(e: autograd::AutogradError) -> Self {
        LayersError::Autograd(e)
    }
}

/// `Result` with [`LayersError`].
pub type Result<T> = std::result::Result<T, LayersError>;
