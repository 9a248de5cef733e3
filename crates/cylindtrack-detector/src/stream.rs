//! A stateful model's per-session state (docs/detector.md, "Stateful
//! models"): what one frame's inference returns and the session's next
//! frame is fed. The state belongs to the session (`SessionState`), not to
//! the pool: it lives and dies with the session, goes into its checkpoints,
//! and no other session's frame can ever be handed it.

use super::model::StreamSpec;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The state tensors after a session's frame `frame`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(into = "StoredStreamState", try_from = "StoredStreamState")]
pub struct StreamState {
    pub frame: u64,
    /// One flat tensor per `[[stream.state]]` entry, in the contract's order,
    /// without the batch dimension.
    pub tensors: Vec<Vec<f32>>,
}

/// Which sequence a frame belongs to and what it continues from.
#[derive(Debug, Clone)]
pub struct SequenceStep {
    /// Unique for the pool's lifetime per sequence (a session object, not its
    /// id: a closed and reopened id is a new sequence). Two frames of one
    /// sequence never share a batch.
    pub sequence: u64,
    pub frame: u64,
    /// The state after the sequence's previous frame; `None` starts it from
    /// the contract's initial values.
    pub previous: Option<Arc<StreamState>>,
}

impl StreamSpec {
    /// The state frame `frame` continues from: the previous one unless the
    /// sequence restarts (no state yet, a gap over `reset_gap`, or a frame
    /// that does not come after it).
    pub fn continued(&self, previous: Option<&Arc<StreamState>>, frame: u64) -> Option<Arc<StreamState>> {
        previous.filter(|p| frame > p.frame && frame - p.frame <= self.reset_gap && self.fits(p)).cloned()
    }

    /// Whether `state` has this contract's tensors (a checkpoint written
    /// under another model does not).
    pub fn fits(&self, state: &StreamState) -> bool {
        state.tensors.len() == self.state.len()
            && state.tensors.iter().zip(&self.state).all(|(t, s)| t.len() == s.values())
    }
}

/// The checkpoint form: each tensor as base64 of its little-endian f32 bytes,
/// exact and a third of the size of JSON numbers.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredStreamState {
    frame: u64,
    tensors: Vec<String>,
}

impl From<StreamState> for StoredStreamState {
    fn from(s: StreamState) -> Self {
        use base64::Engine as _;
        let tensors = s
            .tensors
            .iter()
            .map(|t| {
                let bytes: Vec<u8> = t.iter().flat_map(|v| v.to_le_bytes()).collect();
                base64::engine::general_purpose::STANDARD.encode(bytes)
            })
            .collect();
        Self { frame: s.frame, tensors }
    }
}

impl TryFrom<StoredStreamState> for StreamState {
    type Error = Error;

    fn try_from(s: StoredStreamState) -> Result<Self> {
        use base64::Engine as _;
        let mut tensors = Vec::with_capacity(s.tensors.len());
        let mut total = 0usize;
        for (k, text) in s.tensors.iter().enumerate() {
            let field = || format!("detector_state.tensors[{k}]");
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(text)
                .map_err(|e| Error::invalid(field(), format!("is not base64: {e}")))?;
            if bytes.len() % 4 != 0 {
                return Err(Error::invalid(field(), "does not hold whole f32 values"));
            }
            let values: Vec<f32> =
                bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            if values.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(field(), "holds a value that is not finite"));
            }
            total += values.len();
            if total > super::model::MAX_STATE_VALUES {
                return Err(Error::invalid("detector_state", "holds more values than any model's state may"));
            }
            tensors.push(values);
        }
        Ok(Self { frame: s.frame, tensors })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::StateTensor;

    fn spec(gap: u64) -> StreamSpec {
        StreamSpec {
            reset_gap: gap,
            state: vec![StateTensor { input: "s".into(), output: "s_out".into(), shape: vec![2, 3], initial: 0.0 }],
        }
    }

    #[test]
    fn a_checkpointed_state_reads_back_bit_for_bit() {
        let values = vec![0.1f32, -3.5e-30, f32::MAX, f32::MIN_POSITIVE, -0.0, 1.0 / 3.0];
        let state = StreamState { frame: 41, tensors: vec![values.clone()] };
        let text = serde_json::to_string(&state).unwrap();
        let back: StreamState = serde_json::from_str(&text).unwrap();
        assert_eq!(back.frame, 41);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.tensors[0]), bits(&values));
    }

    #[test]
    fn a_damaged_state_is_refused_by_name() {
        for (text, wanted) in [
            (r#"{"frame":1,"tensors":["@@@"]}"#, "not base64"),
            (r#"{"frame":1,"tensors":["AAA="]}"#, "whole f32"),
            // f32 NaN (0x7fc00000, little-endian)
            (r#"{"frame":1,"tensors":["AADAfw=="]}"#, "not finite"),
        ] {
            let e = serde_json::from_str::<StreamState>(text).unwrap_err().to_string();
            assert!(e.contains("detector_state.tensors[0]") && e.contains(wanted), "{text}: {e}");
        }
    }

    #[test]
    fn a_sequence_continues_within_the_gap_and_restarts_beyond_it() {
        let s = spec(3);
        let prev = Arc::new(StreamState { frame: 10, tensors: vec![vec![1.0; 6]] });
        assert!(s.continued(Some(&prev), 11).is_some());
        assert!(s.continued(Some(&prev), 13).is_some());
        assert!(s.continued(Some(&prev), 14).is_none(), "a gap of 4 > reset_gap 3");
        assert!(s.continued(Some(&prev), 10).is_none(), "the same frame again is not a continuation");
        assert!(s.continued(Some(&prev), 9).is_none());
        assert!(s.continued(None, 11).is_none());
        let other_model = Arc::new(StreamState { frame: 10, tensors: vec![vec![1.0; 5]] });
        assert!(s.continued(Some(&other_model), 11).is_none(), "a state of another shape restarts");
    }
}
