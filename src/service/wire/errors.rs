//! Errors in their wire forms, in one place: the JSON error body both
//! doors write, the HTTP answer of an [`Error`] (its status from the one
//! table in `crate::error`), axum's and tonic's refusals of what they could
//! not read, restated in the service's terms.

use crate::Error;
use axum::extract::rejection::{BytesRejection, JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// An error body: the gRPC code name and a message naming the field.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub code: String,
    pub message: String,
}

impl From<&Error> for ErrorBody {
    fn from(e: &Error) -> Self {
        Self { code: e.code_name().to_string(), message: e.wire_message() }
    }
}

/// An [`Error`] as an HTTP answer: its status and an [`ErrorBody`].
pub struct ApiError(Error);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        ApiError(e)
    }
}

impl From<cylindtrack_core::Error> for ApiError {
    fn from(e: cylindtrack_core::Error) -> Self {
        ApiError(e.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.0.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        (status, axum::Json(ErrorBody::from(&self.0))).into_response()
    }
}

/// axum's rejections, in the error table's terms: the message keeps the
/// field path or the byte where parsing stopped, in JSON's words (not
/// Rust's types), and repeats at most a few hundred bytes of the input.
fn body_error(status: StatusCode, text: String) -> Error {
    // serde repeats a refused value whole, which may be megabytes: cut
    // before the rewording, which reads every word.
    let text = crate::error::truncate(text, 4096)
        .replace("Failed to deserialize the JSON body into the target type: ", "")
        .replace("Failed to parse the request body as JSON: ", "not JSON: ");
    let text = crate::error::truncate(crate::error::in_api_terms(&text), 300);
    match status {
        StatusCode::UNSUPPORTED_MEDIA_TYPE => Error::UnsupportedMediaType(text),
        StatusCode::PAYLOAD_TOO_LARGE => {
            Error::TooLarge(format!("the body is larger than limits.max_message_bytes: {text}"))
        }
        _ => Error::invalid("body", text),
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        ApiError(body_error(r.status(), r.body_text()))
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        let text = r.body_text().replace("Failed to deserialize query string: ", "");
        ApiError(Error::invalid("query", crate::error::truncate(crate::error::in_api_terms(&text), 300)))
    }
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError(Error::invalid("path", crate::error::truncate(crate::error::in_api_terms(&r.body_text()), 300)))
    }
}

impl From<BytesRejection> for ApiError {
    fn from(r: BytesRejection) -> Self {
        ApiError(body_error(r.status(), r.body_text()))
    }
}

/// tonic's status for a request it could not read (over the size limit, or
/// not a protobuf message of the method's type), in the service's terms:
/// RESOURCE_EXHAUSTED naming `limits.max_message_bytes`, or INVALID_ARGUMENT
/// saying what was wrong without prost's decoder path. `None` for any other
/// status (a client that went away).
pub fn unreadable_request(status: &tonic::Status, max_message_bytes: usize) -> Option<tonic::Status> {
    match status.code() {
        // The door's own refusal of a large message (`doors::MessageGate`).
        tonic::Code::ResourceExhausted => Some(status.clone()),
        tonic::Code::OutOfRange if status.message().contains("too large") => Some(tonic::Status::resource_exhausted(
            format!("a request message is larger than limits.max_message_bytes ({max_message_bytes} bytes)"),
        )),
        tonic::Code::Internal if status.message().starts_with("failed to decode Protobuf message") => {
            const REASONS: &[&str] = &[
                "invalid wire type",
                "invalid varint",
                "invalid tag value",
                "invalid key value",
                "buffer underflow",
                "delimited length exceeded",
                "recursion limit reached",
                "unexpected end group tag",
                "invalid string value",
                "invalid enum value",
            ];
            let reason =
                REASONS.iter().find(|r| status.message().contains(**r)).copied().unwrap_or("malformed message");
            Some(tonic::Status::invalid_argument(format!(
                "a request message is not a valid protobuf message of the method's request type ({reason})"
            )))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    //! The restatements above read upstream wording (prost's decode
    //! errors as tonic reports them, axum's rejection texts): these pin
    //! that wording to the locked versions, so an upgrade that changes it
    //! fails here rather than leaking "Failed to deserialize ..." or
    //! "malformed message" to clients.
    use super::*;
    use axum::extract::{FromRequest, FromRequestParts};
    use prost::Message;

    #[test]
    fn prost_decode_errors_read_as_tonic_reports_them_name_their_reason() {
        use crate::service::proto as pb;
        // A key with wire type 7, an unknown varint field (15) whose value
        // never ends, a length past the end.
        for (bytes, reason) in [
            (&[0x0f_u8][..], "invalid wire type"),
            (&[0x78, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff][..], "invalid varint"),
            (&[0x12, 0x05, 0x01][..], "buffer underflow"),
        ] {
            let e = pb::TrackRequest::decode(bytes).unwrap_err();
            // tonic-prost's decoder turns a DecodeError into Internal with its Display.
            let status = tonic::Status::internal(e.to_string());
            let restated = unreadable_request(&status, 1024).expect("an unreadable request is restated");
            assert_eq!(restated.code(), tonic::Code::InvalidArgument);
            assert!(restated.message().contains(reason), "{bytes:?}: {} -> {}", status.message(), restated.message());
        }
    }

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Probe {
        x: u64,
    }

    fn json_request(body: &'static str) -> axum::extract::Request {
        http::Request::builder()
            .method("POST")
            .header("content-type", "application/json")
            .body(axum::body::Body::from(body))
            .unwrap()
    }

    #[tokio::test]
    async fn axum_rejection_texts_are_the_ones_restated() {
        let wrong_type = axum::Json::<Probe>::from_request(json_request(r#"{"x": "a"}"#), &()).await.unwrap_err();
        let text = wrong_type.body_text();
        assert!(text.starts_with("Failed to deserialize the JSON body into the target type: "), "{text}");
        let said = ApiError::from(wrong_type).0.to_string();
        assert!(!said.contains("Failed to") && said.contains("a non-negative integer"), "{said}");

        let not_json = axum::Json::<Probe>::from_request(json_request("{x"), &()).await.unwrap_err();
        assert!(
            not_json.body_text().starts_with("Failed to parse the request body as JSON: "),
            "{}",
            not_json.body_text()
        );
        let said = ApiError::from(not_json).0.to_string();
        assert!(said.contains("not JSON: ") && !said.contains("Failed to"), "{said}");

        let (mut parts, ()) = http::Request::builder().uri("/x?x=-1").body(()).unwrap().into_parts();
        let bad_query = axum::extract::Query::<Probe>::from_request_parts(&mut parts, &()).await.unwrap_err();
        assert!(bad_query.body_text().starts_with("Failed to deserialize query string: "), "{}", bad_query.body_text());
        let said = ApiError::from(bad_query).0.to_string();
        assert!(!said.contains("Failed to") && said.starts_with("invalid query: "), "{said}");
    }
}
