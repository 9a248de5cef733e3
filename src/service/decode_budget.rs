//! Image decoding's memory, shared by every session: the largest image a
//! session takes, what decoding one costs, and the one budget all decodes
//! draw from.

use super::config::Limits;
use super::metrics::Metrics;
use crate::{Error, Result};
use std::sync::Arc;

/// The pixels an image session may have when `limits.max_image_pixels` is
/// unset: a detector sees the model's input, so a frame far larger only
/// costs memory; 3840x1920 (a 4K panorama) is always allowed.
pub fn default_max_image_pixels(spec: &crate::detector::ModelSpec) -> u64 {
    let model = spec.input_len() as u64 / 3;
    (16 * model).max(3840 * 1920)
}

/// What one image frame holds at its peak: the bytes as sent, the decoder's
/// pixels (RGBA before the RGB8 copy: 4 + 3 bytes a pixel) and the model's
/// input tensor.
pub fn decode_bytes(image: &crate::detector::ImageInput, (w, h): (u32, u32), spec: &crate::detector::ModelSpec) -> u64 {
    image.data.len() as u64 + u64::from(w) * u64::from(h) * 7 + spec.input_len() as u64 * 4
}

/// One memory budget for every image being decoded and preprocessed, all
/// sessions together (`limits.decode_memory_bytes`): a frame waits for room
/// up to `limits.decode_wait_secs`, then is refused. Counted in KiB, the
/// semaphore's permits being u32 a request.
pub struct DecodeBudget {
    room: Arc<tokio::sync::Semaphore>,
    total_kib: u32,
    wait: std::time::Duration,
}

/// Held while a frame's decode memory is in use.
pub struct DecodeRoom {
    _permit: tokio::sync::OwnedSemaphorePermit,
    bytes: i64,
    gauge: prometheus::IntGauge,
}

impl Drop for DecodeRoom {
    fn drop(&mut self) {
        self.gauge.sub(self.bytes);
    }
}

fn in_mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / f64::from(1u32 << 20))
}

impl DecodeBudget {
    pub fn new(limits: &Limits) -> Self {
        let total_kib = u32::try_from(limits.decode_memory_bytes.div_ceil(1024)).unwrap_or(u32::MAX);
        Self {
            room: Arc::new(tokio::sync::Semaphore::new(total_kib as usize)),
            total_kib,
            wait: std::time::Duration::from_secs_f64(limits.decode_wait_secs),
        }
    }

    pub async fn reserve(&self, bytes: u64, metrics: &Metrics) -> Result<DecodeRoom> {
        let kib = bytes.div_ceil(1024).max(1);
        let refuse = |why: String| {
            metrics.quota_refusals.with_label_values(&["decode_memory", "service"]).inc();
            Err(Error::ResourceExhausted(why))
        };
        if kib > u64::from(self.total_kib) {
            return refuse(format!(
                "this image needs about {} to decode; limits.decode_memory_bytes is {}",
                in_mib(bytes),
                in_mib(u64::from(self.total_kib) * 1024)
            ));
        }
        let acquired = tokio::time::timeout(self.wait, self.room.clone().acquire_many_owned(kib as u32)).await;
        match acquired {
            Ok(Ok(permit)) => {
                let gauge = metrics.decode_memory_bytes.clone();
                gauge.add(bytes as i64);
                Ok(DecodeRoom { _permit: permit, bytes: bytes as i64, gauge })
            }
            Ok(Err(_)) => Err(Error::Unavailable("the decode budget is closed".into())),
            Err(_) => refuse(format!(
                "no decode memory free within limits.decode_wait_secs ({} s): the images in flight hold \
                 limits.decode_memory_bytes ({})",
                self.wait.as_secs_f64(),
                in_mib(u64::from(self.total_kib) * 1024)
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn budget(kib: usize, wait_secs: f64) -> DecodeBudget {
        DecodeBudget::new(&Limits {
            decode_memory_bytes: kib * 1024,
            decode_wait_secs: wait_secs,
            ..Default::default()
        })
    }

    #[tokio::test]
    async fn frames_share_one_budget_wait_for_room_and_give_it_back() {
        let metrics = crate::service::metrics::Metrics::new();
        let budget = budget(10, 0.2);
        let first = budget.reserve(6 * 1024, &metrics).await.unwrap();
        assert_eq!(metrics.decode_memory_bytes.get(), 6 * 1024);
        // A second frame does not fit beside the first: it waits, then is
        // refused naming the setting.
        let refused = budget.reserve(6 * 1024, &metrics).await.err().expect("no room");
        assert_eq!(refused.code_name(), "RESOURCE_EXHAUSTED");
        assert!(refused.to_string().contains("limits.decode_memory_bytes"), "{refused}");
        // One that fits beside it goes in at once.
        let small = budget.reserve(3 * 1024, &metrics).await.unwrap();
        drop((first, small));
        assert_eq!(metrics.decode_memory_bytes.get(), 0);
        // A waiting frame takes the room as soon as it is given back.
        let held = budget.reserve(8 * 1024, &metrics).await.unwrap();
        let waiting = {
            let budget = &budget;
            let metrics = &metrics;
            async move { budget.reserve(8 * 1024, metrics).await }
        };
        let (got, ()) = tokio::join!(waiting, async {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            drop(held);
        });
        assert!(got.is_ok());
    }

    #[test]
    fn a_frame_larger_than_the_whole_budget_is_refused_at_once() {
        use futures_util::FutureExt;
        let metrics = crate::service::metrics::Metrics::new();
        let budget = budget(4, 30.0);
        // Answered on the first poll: it does not wait for room that cannot come.
        let answer = budget.reserve(5 * 1024 * 1024, &metrics).now_or_never().expect("answered without waiting");
        let e = answer.err().expect("refused");
        assert!(e.to_string().contains("limits.decode_memory_bytes"), "{e}");
    }
}
