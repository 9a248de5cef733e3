//! The tracker's error: what a caller got wrong, naming the field. The
//! service maps it to gRPC codes and HTTP statuses at its edge; a library
//! user matches on it or prints it.

use std::fmt;

/// Why the tracker refused a value. Every message names what was wrong (the
/// field, the detection index) and repeats at most a bounded piece of the
/// caller's input ([`crate::text::echo`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// A value outside its documented range.
    InvalidInput {
        /// The field, e.g. `detections[3].score` or `fps`.
        field: String,
        /// What the value must be and what it was.
        message: String,
    },
    /// A call out of order, such as a frame index that goes backwards.
    FailedPrecondition(String),
    /// A preset or setting that does not exist or does not parse.
    Config(String),
}

impl Error {
    /// An [`Error::InvalidInput`] for `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidInput { field, message } => write!(f, "invalid {field}: {message}"),
            Error::FailedPrecondition(message) => f.write_str(message),
            Error::Config(message) => write!(f, "configuration: {message}"),
        }
    }
}

impl std::error::Error for Error {}

/// The tracker's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
