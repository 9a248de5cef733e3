//! The evaluator's and the file readers' one error type. Each names what was
//! wrong: the option, or the file and line. The service maps it to its own
//! error (and so to gRPC codes and HTTP statuses) at its edge.

use std::fmt;
use std::path::PathBuf;

/// Why reading or evaluating failed.
#[derive(Debug)]
pub enum Error {
    /// An option or argument that cannot be used (`field` names it).
    InvalidInput {
        /// The option, as the caller spelled it (`--gt`, `preproc`).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A malformed line in an input file.
    Parse {
        /// The file.
        path: PathBuf,
        /// Its line, from 1.
        line: usize,
        /// What is wrong with the line.
        reason: String,
    },
    /// A file that cannot be read or written.
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// A reader's own inconsistency; never caused by input.
    Internal(String),
    /// The tracker's refusal (a frame size, a detection), kept as it is so
    /// that its kind reaches the caller.
    Tracker(cylindtrack_core::Error),
}

impl From<cylindtrack_core::Error> for Error {
    fn from(e: cylindtrack_core::Error) -> Self {
        Error::Tracker(e)
    }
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

// The same words as the service's error, which takes these variants over
// one to one: a CLI user sees the same message from either.
impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidInput { field, message } => write!(f, "invalid {field}: {message}"),
            Error::Parse { path, line, reason } => write!(f, "{}:{line}: {reason}", path.display()),
            Error::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Error::Internal(message) => write!(f, "internal error: {message}"),
            Error::Tracker(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            Error::Tracker(e) => Some(e),
            _ => None,
        }
    }
}
