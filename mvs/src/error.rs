//! The one error type of the `mvs` crate.
//!
//! File errors carry the path, the place in the file (`line 8`, `header`,
//! `pixel data`, …) and what was expected, so a message alone is enough to
//! fix the input: `cams/00000003_cam.txt line 8: expected 3 numbers for
//! intrinsic row 1, got 2`.

use std::fmt;
use std::path::{Path, PathBuf};

/// Everything that can go wrong in `mvs` because of data or caller input.
#[derive(Debug)]
pub enum MvsError {
    /// The operating system refused a read, write, rename or directory listing.
    Io {
        path: PathBuf,
        /// What was being done: `"reading"`, `"writing"`, `"renaming into place"`, …
        action: &'static str,
        source: std::io::Error,
    },
    /// A file's content does not follow its format.
    Parse {
        path: PathBuf,
        /// Where: `"line 8"`, `"header"`, `"pixel data"`, `"line 3 token 5"`.
        location: String,
        /// What the format requires there, and what was found.
        expected: String,
    },
    /// An image file the `image` crate could not decode or encode.
    Image { path: PathBuf, message: String },
    /// A dataset folder that lacks a file the layout requires, or files that
    /// disagree with each other (sizes, view ids).
    Dataset { path: PathBuf, message: String },
    /// A configuration value or argument outside its allowed range; names the field.
    InvalidArgument {
        field: &'static str,
        message: String,
    },
    /// An external program (COLMAP) is missing or failed: names the program,
    /// what it was asked to do, and how to fix it or where its output went.
    Tool {
        /// The program and its subcommand: `"colmap mapper"`.
        tool: String,
        message: String,
    },
    /// A tensor kernel rejected its input (a broken shape contract).
    Tensor(tensor::TensorError),
    /// A recorded network op failed (names the op, node ids and shapes).
    Autograd(autograd::AutogradError),
    /// Parameters, weight files or layer modules: a missing, extra or
    /// mis-shaped tensor, an unreadable file, a failing layer.
    Layers(layers::LayersError),
}

impl MvsError {
    /// A [`MvsError::Parse`] at `location` of `path`.
    pub fn parse(path: &Path, location: impl Into<String>, expected: impl Into<String>) -> Self {
        MvsError::Parse {
            path: path.to_path_buf(),
            location: location.into(),
            expected: expected.into(),
        }
    }

    /// A [`MvsError::Io`] for `action` on `path`.
    pub fn io(path: &Path, action: &'static str, source: std::io::Error) -> Self {
        MvsError::Io {
            path: path.to_path_buf(),
            action,
            source,
        }
    }

    /// A [`MvsError::Dataset`] about `path`.
    pub fn dataset(path: &Path, message: impl Into<String>) -> Self {
        MvsError::Dataset {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// A [`MvsError::Tool`] about `tool`.
    pub fn tool(tool: impl Into<String>, message: impl Into<String>) -> Self {
        MvsError::Tool {
            tool: tool.into(),
            message: message.into(),
        }
    }

    /// A [`MvsError::InvalidArgument`] naming `field`.
    pub fn invalid(field: &'static str, message: impl Into<String>) -> Self {
        MvsError::InvalidArgument {
            field,
            message: message.into(),
        }
    }
}

impl fmt::Display for MvsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MvsError::Io {
                path,
                action,
                source,
            } => write!(f, "{}: error {action}: {source}", path.display()),
            MvsError::Parse {
                path,
                location,
                expected,
            } => write!(f, "{} {location}: {expected}", path.display()),
            MvsError::Image { path, message } => write!(f, "{}: image: {message}", path.display()),
            MvsError::Dataset { path, message } => write!(f, "{}: {message}", path.display()),
            MvsError::InvalidArgument { field, message } => write!(f, "{field}: {message}"),
            MvsError::Tool { tool, message } => write!(f, "{tool}: {message}"),
            MvsError::Tensor(e) => write!(f, "tensor: {e}"),
            MvsError::Autograd(e) => write!(f, "autograd: {e}"),
            MvsError::Layers(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for MvsError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            MvsError::Io { source, .. } => Some(source),
            MvsError::Tensor(e) => Some(e),
            MvsError::Autograd(e) => Some(e),
            MvsError::Layers(e) => Some(e),
            _ => None,
        }
    }
}

impl From<tensor::TensorError> for MvsError {
    fn from(e: tensor::TensorError) -> Self {
        MvsError::Tensor(e)
    }
}

impl From<autograd::AutogradError> for MvsError {
    fn from(e: autograd::AutogradError) -> Self {
        MvsError::Autograd(e)
    }
}

impl From<layers::LayersError> for MvsError {
    fn from(e: layers::LayersError) -> Self {
        MvsError::Layers(e)
    }
}

/// `Result` with [`MvsError`].
pub type Result<T> = std::result::Result<T, MvsError>;
