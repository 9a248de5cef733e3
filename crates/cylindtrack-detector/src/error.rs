//! The detector's one error type, each naming what was wrong; the service
//! maps it to its own error, and so to gRPC codes and HTTP statuses, at its
//! edge.

use std::fmt;
use std::path::PathBuf;

/// Why loading a model or detecting failed.
#[derive(Debug)]
pub enum Error {
    /// A frame or setting that cannot be used (`field` names it).
    InvalidInput {
        /// The field, as the caller spelled it.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A model contract or runtime setting that does not hold.
    Config(String),
    /// No runtime or no model where one is needed.
    Unavailable(String),
    /// A bound of the pool was hit (its queue, a frame's size); the message
    /// names it.
    ResourceExhausted(String),
    /// ONNX Runtime or a worker failed in a way no input explains.
    Internal(String),
    /// A file that cannot be read.
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
}

/// The result of every fallible call of this crate.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An [`Error::InvalidInput`].
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }

    /// An [`Error::Io`] naming `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}

// The service's words for the same kinds, which it takes over one to one.
impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidInput { field, message } => write!(f, "invalid {field}: {message}"),
            Error::Config(message) => write!(f, "configuration: {message}"),
            Error::Unavailable(message) | Error::ResourceExhausted(message) => f.write_str(message),
            Error::Internal(message) => write!(f, "internal error: {message}"),
            Error::Io { path, source } => write!(f, "{}: {source}", path.display()),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
