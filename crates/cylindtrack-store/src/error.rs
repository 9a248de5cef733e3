//! The store's one error type; the service maps it to its own error (and so
//! to gRPC codes and HTTP statuses) at its edge, one kind to one kind.

use std::fmt;
use std::path::PathBuf;

/// Why a store call failed.
#[derive(Debug)]
pub enum Error {
    /// A request value the store cannot take (`field` names it).
    InvalidInput {
        /// The field, as the caller spelled it.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A `[store]` setting that does not hold.
    Config(String),
    /// No such session.
    NotFound(String),
    /// The database is not answering, or this replica may not write.
    Unavailable(String),
    /// A row the store cannot read back, or a failure no input explains.
    Internal(String),
    /// A file (the SQLite database's directory) that cannot be made.
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// A stored tracker that does not restore, with the tracker's reason.
    Tracker(cylindtrack_core::Error),
    /// A stored detector state that does not restore, with the detector's reason.
    Detector(cylindtrack_detector::Error),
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

impl From<cylindtrack_core::Error> for Error {
    fn from(e: cylindtrack_core::Error) -> Self {
        Error::Tracker(e)
    }
}

impl From<cylindtrack_detector::Error> for Error {
    fn from(e: cylindtrack_detector::Error) -> Self {
        Error::Detector(e)
    }
}

// The service's words for the same kinds.
impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidInput { field, message } => write!(f, "invalid {field}: {message}"),
            Error::Config(message) => write!(f, "configuration: {message}"),
            Error::NotFound(message) | Error::Unavailable(message) => f.write_str(message),
            Error::Internal(message) => write!(f, "internal error: {message}"),
            Error::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Error::Tracker(e) => e.fmt(f),
            Error::Detector(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            Error::Tracker(e) => Some(e),
            Error::Detector(e) => Some(e),
            _ => None,
        }
    }
}
