//! The crate's one error type. Every failure a user can cause names what was
//! wrong (the field, the detection index, the file and line), so that the
//! front doors (CLI now; gRPC and HTTP map these variants in one table) never
//! invent their own wording.

use std::path::PathBuf;

pub use cylindtrack_core::text::{MAX_ECHO, echo, in_api_terms, serde_reason, truncate};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A value failed validation at the edge.
    #[error("invalid {field}: {message}")]
    InvalidInput { field: String, message: String },

    /// The caller broke an ordering rule (e.g. frame indices going backwards).
    #[error("{0}")]
    FailedPrecondition(String),

    /// A configuration key or value that does not exist or does not parse.
    #[error("configuration: {0}")]
    Config(String),

    /// A malformed line in an input file.
    #[error("{}:{line}: {reason}", path.display())]
    Parse { path: PathBuf, line: usize, reason: String },

    /// No such session (or other named thing).
    #[error("{0}")]
    NotFound(String),

    /// A configured limit was hit; the message names it.
    #[error("{0}")]
    ResourceExhausted(String),

    /// The service is draining or a dependency is missing.
    #[error("{0}")]
    Unavailable(String),

    /// Another replica took this session over (its lease expired here); this
    /// replica no longer tracks or writes it. Reattach to reach the owner.
    #[error("{0}")]
    LeaseLost(String),

    /// A request body in a media type the route does not take.
    #[error("{0}")]
    UnsupportedMediaType(String),

    /// A request larger than a configured limit (the message names it).
    #[error("{0}")]
    TooLarge(String),

    /// A route that exists, asked with a method it does not serve.
    #[error("{0}")]
    MethodNotAllowed(String),

    /// A request this service does not implement at all (an unknown HTTP
    /// method).
    #[error("{0}")]
    Unimplemented(String),

    /// No credential, or one that is malformed, unknown or revoked.
    #[error("{0}")]
    Unauthenticated(String),

    /// A valid identity without the right for this call.
    #[error("{0}")]
    PermissionDenied(String),

    /// A request that took longer than its configured time (the message
    /// names the limit).
    #[error("{0}")]
    DeadlineExceeded(String),

    /// An unexpected failure inside the service.
    #[error("internal error: {0}")]
    Internal(String),

    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}

impl From<cylindtrack_core::Error> for Error {
    fn from(e: cylindtrack_core::Error) -> Self {
        match e {
            cylindtrack_core::Error::InvalidInput { field, message } => Error::InvalidInput { field, message },
            cylindtrack_core::Error::FailedPrecondition(message) => Error::FailedPrecondition(message),
            cylindtrack_core::Error::Config(message) => Error::Config(message),
        }
    }
}

impl From<cylindtrack_eval::Error> for Error {
    fn from(e: cylindtrack_eval::Error) -> Self {
        match e {
            cylindtrack_eval::Error::InvalidInput { field, message } => Error::InvalidInput { field, message },
            cylindtrack_eval::Error::Parse { path, line, reason } => Error::Parse { path, line, reason },
            cylindtrack_eval::Error::Io { path, source } => Error::Io { path, source },
            cylindtrack_eval::Error::Internal(message) => Error::Internal(message),
            cylindtrack_eval::Error::Tracker(e) => Error::from(e),
        }
    }
}

impl From<cylindtrack_detector::Error> for Error {
    fn from(e: cylindtrack_detector::Error) -> Self {
        use cylindtrack_detector::Error as D;
        match e {
            D::InvalidInput { field, message } => Error::InvalidInput { field, message },
            D::Config(message) => Error::Config(message),
            D::Unavailable(message) => Error::Unavailable(message),
            D::ResourceExhausted(message) => Error::ResourceExhausted(message),
            D::Internal(message) => Error::Internal(message),
            D::Io { path, source } => Error::Io { path, source },
        }
    }
}

impl From<cylindtrack_store::Error> for Error {
    fn from(e: cylindtrack_store::Error) -> Self {
        use cylindtrack_store::Error as S;
        match e {
            S::InvalidInput { field, message } => Error::InvalidInput { field, message },
            S::Config(message) => Error::Config(message),
            S::NotFound(message) => Error::NotFound(message),
            S::Unavailable(message) => Error::Unavailable(message),
            S::Internal(message) => Error::Internal(message),
            S::Io { path, source } => Error::Io { path, source },
            S::Tracker(e) => Error::from(e),
            S::Detector(e) => Error::from(e),
        }
    }
}

/// The one table from error kinds to wire codes: every front door (gRPC
/// status, in-band frame error, HTTP status) goes through it.
impl Error {
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            Error::InvalidInput { .. } | Error::Config(_) | Error::Parse { .. } => tonic::Code::InvalidArgument,
            Error::UnsupportedMediaType(_) => tonic::Code::InvalidArgument,
            Error::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
            Error::NotFound(_) => tonic::Code::NotFound,
            Error::ResourceExhausted(_) | Error::TooLarge(_) => tonic::Code::ResourceExhausted,
            Error::MethodNotAllowed(_) | Error::Unimplemented(_) => tonic::Code::Unimplemented,
            Error::Unauthenticated(_) => tonic::Code::Unauthenticated,
            Error::PermissionDenied(_) => tonic::Code::PermissionDenied,
            Error::Unavailable(_) => tonic::Code::Unavailable,
            Error::LeaseLost(_) => tonic::Code::Aborted,
            Error::DeadlineExceeded(_) => tonic::Code::DeadlineExceeded,
            Error::Internal(_) | Error::Io { .. } => tonic::Code::Internal,
        }
    }

    pub fn http_status(&self) -> u16 {
        match self {
            Error::InvalidInput { .. } | Error::Config(_) | Error::Parse { .. } => 400,
            Error::UnsupportedMediaType(_) => 415,
            Error::TooLarge(_) => 413,
            Error::MethodNotAllowed(_) => 405,
            Error::Unimplemented(_) => 501,
            Error::Unauthenticated(_) => 401,
            Error::PermissionDenied(_) => 403,
            Error::NotFound(_) => 404,
            Error::FailedPrecondition(_) | Error::LeaseLost(_) => 409,
            Error::ResourceExhausted(_) => 429,
            Error::Unavailable(_) => 503,
            Error::DeadlineExceeded(_) => 408,
            Error::Internal(_) | Error::Io { .. } => 500,
        }
    }

    /// The gRPC code's canonical name (`INVALID_ARGUMENT`), for in-band
    /// errors, JSON bodies and metrics labels.
    pub fn code_name(&self) -> &'static str {
        code_name(self.grpc_code())
    }
}

pub fn code_name(code: tonic::Code) -> &'static str {
    match code {
        tonic::Code::Ok => "OK",
        tonic::Code::Cancelled => "CANCELLED",
        tonic::Code::Unknown => "UNKNOWN",
        tonic::Code::InvalidArgument => "INVALID_ARGUMENT",
        tonic::Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        tonic::Code::NotFound => "NOT_FOUND",
        tonic::Code::AlreadyExists => "ALREADY_EXISTS",
        tonic::Code::PermissionDenied => "PERMISSION_DENIED",
        tonic::Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        tonic::Code::FailedPrecondition => "FAILED_PRECONDITION",
        tonic::Code::Aborted => "ABORTED",
        tonic::Code::OutOfRange => "OUT_OF_RANGE",
        tonic::Code::Unimplemented => "UNIMPLEMENTED",
        tonic::Code::Internal => "INTERNAL",
        tonic::Code::Unavailable => "UNAVAILABLE",
        tonic::Code::DataLoss => "DATA_LOSS",
        tonic::Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

impl Error {
    /// The message as the wire carries it: at most [`MAX_WIRE_MESSAGE`]
    /// bytes, so that no input echoed into it can outgrow a client's
    /// metadata limit (gRPC messages travel in a header).
    pub fn wire_message(&self) -> String {
        truncate(self.to_string(), MAX_WIRE_MESSAGE)
    }
}

/// The longest error message on the wire, bytes.
pub const MAX_WIRE_MESSAGE: usize = 1024;

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        tonic::Status::new(e.grpc_code(), e.wire_message())
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_messages_are_bounded() {
        // How much of an input a message repeats is the core's rule
        // (`text::echo`, tested there); the wire bounds the whole message.
        let long = "v".repeat(1 << 20);
        let e = Error::invalid("settings", long);
        assert!(e.wire_message().len() <= MAX_WIRE_MESSAGE + 32);
        // A cut never splits a character.
        let wide = Error::invalid("x", "é".repeat(2000));
        assert!(wide.wire_message().is_char_boundary(wide.wire_message().len()));
        assert!(Error::invalid("x", "short").wire_message().ends_with("short"));
    }
}
