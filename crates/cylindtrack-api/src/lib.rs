//! CylindTrack's API, shared by both doors of the service and by its
//! clients: the gRPC types generated once from `proto/` ([`proto`]), what a
//! session is ([`session`]), and the one conversion of each tracker and
//! session type to the proto ([`proto_wire`]) and to the JSON API
//! ([`json`]). It links the tracker crate, prost, tonic's generated-code
//! support and utoipa's schema derive, and nothing of the service; without
//! its `grpc` feature (on by default), only sessions and the JSON types.

pub mod json;
#[cfg(feature = "grpc")]
pub mod proto;
#[cfg(feature = "grpc")]
pub mod proto_wire;
pub mod session;
