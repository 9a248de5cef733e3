//! Generated gRPC types (the proto is the source of truth).
#![allow(clippy::all, missing_docs)]

tonic::include_proto!("cylindtrack.v1");

/// The descriptor set that server reflection serves.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cylindtrack_descriptor");
