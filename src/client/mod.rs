//! Clients of the service: `stream` (a file or a folder of frames through a
//! running service) and `loadgen` (synthetic sessions, frames/s and latency).

pub mod loadgen;
pub mod stream;

/// A `Track` request carrying the session id as `x-session-id`, the header a
/// load balancer hashes on to send every stream of a session to one replica
/// (docker/envoy.yaml). An id that is not a valid header value goes without.
pub fn routed<T>(message: T, session_id: &str) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    if let Ok(value) = session_id.parse() {
        request.metadata_mut().insert("x-session-id", value);
    }
    request
}
