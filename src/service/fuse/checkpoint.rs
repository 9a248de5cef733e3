//! A tenant's fused state with the stream position it reflects, in a
//! JetStream key-value bucket.
//!
//! A fleet of thousands of tracks outgrows one message (1 MiB by default),
//! so the state is written in chunks under a new generation
//! (`<tenant>.<generation>.<i>`), then the head (`<tenant>`) is updated to
//! name it, at the revision this process last read or wrote. That update is
//! the commit: a reader sees the old generation or the new one whole, and a
//! process that lost the tenant's shard fails it (another wrote the head
//! since) instead of overwriting its successor's state. The old
//! generation's chunks are deleted after.

use async_nats::jetstream::kv;
use bytes::Bytes;
use serde::{Deserialize, Serialize};

/// Bytes of one chunk: under the server's default `max_payload` of 1 MiB
/// with room for the headers.
const CHUNK_BYTES: usize = 512 << 10;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Head {
    generation: u64,
    /// The process that wrote it: two processes that both believe they hold
    /// the tenant write chunks under different keys, so the one fenced off
    /// cannot overwrite the chunks the head names.
    writer: String,
    chunks: u32,
    bytes: usize,
}

/// Where the tenant's checkpoint stands in the bucket, for the next write.
#[derive(Debug, Clone, Default)]
pub struct Position {
    /// The head's revision (0: no head yet).
    revision: u64,
    generation: u64,
    writer: String,
    chunks: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Another process wrote the tenant's checkpoint since this one did.
    #[error("the checkpoint of tenant {0:?} was written by another fuser: this process lost its shard")]
    Fenced(String),
    #[error("checkpoint of tenant {tenant:?}: {message}")]
    Bus { tenant: String, message: String },
}

/// The key of a tenant in the bucket: its subject token with `%` (not
/// allowed in keys) written `=`.
pub fn key_of(tenant: &str) -> String {
    crate::service::nats::subject_token(tenant).replace('%', "=")
}

/// Reads the tenant's checkpoint: its bytes and position, or none yet.
pub async fn load(kv: &kv::Store, tenant: &str) -> Result<Option<(Vec<u8>, Position)>, CheckpointError> {
    let bus = |e: &dyn std::fmt::Display| CheckpointError::Bus { tenant: tenant.into(), message: e.to_string() };
    let key = key_of(tenant);
    let Some(entry) = kv.entry(key.clone()).await.map_err(|e| bus(&e))? else { return Ok(None) };
    if !matches!(entry.operation, kv::Operation::Put) {
        return Ok(None);
    }
    let head: Head = serde_json::from_slice(&entry.value).map_err(|e| bus(&e))?;
    let mut bytes = Vec::with_capacity(head.bytes);
    for i in 0..head.chunks {
        let chunk = kv
            .get(format!("{key}.{}.{}.{i}", head.generation, head.writer))
            .await
            .map_err(|e| bus(&e))?
            .ok_or_else(|| bus(&format!("chunk {i} of generation {} is missing", head.generation)))?;
        bytes.extend_from_slice(&chunk);
    }
    if bytes.len() != head.bytes {
        return Err(bus(&format!("{} bytes read, the head says {}", bytes.len(), head.bytes)));
    }
    let at =
        Position { revision: entry.revision, generation: head.generation, writer: head.writer, chunks: head.chunks };
    Ok(Some((bytes, at)))
}

/// Writes `state` as the tenant's checkpoint after `at`, as `writer` (a
/// key token); answers the new position.
pub async fn store(
    kv: &kv::Store,
    tenant: &str,
    writer: &str,
    state: &[u8],
    at: &Position,
) -> Result<Position, CheckpointError> {
    let bus = |e: &dyn std::fmt::Display| CheckpointError::Bus { tenant: tenant.into(), message: e.to_string() };
    let key = key_of(tenant);
    let generation = at.generation + 1;
    let chunks: Vec<&[u8]> = state.chunks(CHUNK_BYTES).collect();
    for (i, chunk) in chunks.iter().enumerate() {
        kv.put(format!("{key}.{generation}.{writer}.{i}"), Bytes::copy_from_slice(chunk)).await.map_err(|e| bus(&e))?;
    }
    let head = Head { generation, writer: writer.into(), chunks: chunks.len() as u32, bytes: state.len() };
    let value: Bytes = serde_json::to_vec(&head).expect("a head serializes").into();
    let revision = if at.revision == 0 {
        kv.create(&key, value).await.map_err(|e| match e.kind() {
            kv::CreateErrorKind::AlreadyExists => CheckpointError::Fenced(tenant.into()),
            _ => bus(&e),
        })?
    } else {
        kv.update(&key, value, at.revision).await.map_err(|e| match e.kind() {
            kv::UpdateErrorKind::WrongLastRevision => CheckpointError::Fenced(tenant.into()),
            _ => bus(&e),
        })?
    };
    // The old generation is no longer named by the head; a chunk left by a
    // failed delete only takes room until the bucket's next write of it.
    for i in 0..at.chunks {
        let _ = kv.purge(format!("{key}.{}.{}.{i}", at.generation, at.writer)).await;
    }
    Ok(Position { revision, generation, writer: head.writer, chunks: head.chunks })
}
