//! `cylindtrack stream`: a client that streams a MOTChallenge detection file,
//! or a folder of frames for the service's detector, through a running
//! service and prints the tracks it gets back, in the same format as the
//! offline `track` command.

use crate::geometry::ErpFrame;
use crate::service::proto::{self as pb, track_request};
use crate::{Error, Result};
use std::path::Path;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// What the client sends.
#[derive(Debug, Clone, Copy)]
pub enum StreamSource<'a> {
    /// A MOTChallenge detection file (depth as the 11th column).
    Detections(&'a Path),
    /// A folder of frames named by index (`000001.jpg`, `.png`), as
    /// `simulate --render` writes them; the service detects.
    Images(&'a Path),
}

pub struct StreamOptions<'a> {
    pub target: &'a str,
    pub source: StreamSource<'a>,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub preset: &'a str,
    pub session_id: &'a str,
    /// Close the session once every frame is answered.
    pub close: bool,
    /// Send frame k at `(k - 1) / fps` seconds after the first, as a camera
    /// would; otherwise as fast as the stream takes them.
    pub realtime: bool,
    pub client: &'a super::ClientOptions,
}

/// What a run streamed.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamSummary {
    /// The tracks in the offline `track` format.
    pub text: String,
    pub frames: u64,
    /// Distinct track ids in the answers.
    pub tracks: usize,
    pub seconds: f64,
}

impl StreamSummary {
    /// One line for the terminal.
    pub fn line(&self, session_id: &str) -> String {
        let rate = if self.seconds > 0.0 { self.frames as f64 / self.seconds } else { f64::INFINITY };
        format!(
            "session {session_id:?}: {} frames, {} tracks, {} ({:.2} s)",
            self.frames,
            self.tracks,
            crate::progress::rate_text(rate),
            self.seconds
        )
    }
}

/// A fresh session id for a run that names none.
pub fn fresh_session_id() -> String {
    let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    format!("stream-{unix}-{}", std::process::id())
}

/// Streams every frame from 1 to the last (empty ones included, as the
/// offline command steps them) and returns the MOTChallenge text with a
/// summary; a progress bar shows on a terminal.
pub async fn stream_file(o: &StreamOptions<'_>) -> Result<StreamSummary> {
    let frames = match o.source {
        StreamSource::Detections(path) => detection_frames(path, o)?,
        StreamSource::Images(dir) => image_frames(dir)?,
    };
    let total = frames.len() as u64;
    let mut client = o.client.client(o.client.connect(o.target).await?)?;
    let started = std::time::Instant::now();
    let bar = crate::progress::bar(o.session_id, total);
    let (tx, rx) = mpsc::channel(64);
    let open = pb::SessionOpen {
        session_id: o.session_id.to_string(),
        width: o.width,
        height: o.height,
        fps: o.fps,
        preset: o.preset.to_string(),
        ..Default::default()
    };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.ok();
    // Send from a task so that a slow reader never blocks the writer's
    // bounded channel forever.
    let period = (o.realtime && o.fps > 0.0).then(|| std::time::Duration::from_secs_f64(1.0 / o.fps));
    let sender = tokio::spawn(async move {
        let first = tokio::time::Instant::now();
        for (k, f) in frames.into_iter().enumerate() {
            if let Some(period) = period {
                tokio::time::sleep_until(first + period.mul_f64(k as f64)).await;
            }
            let Ok(f) = f() else { break };
            if tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(f)) }).await.is_err() {
                break;
            }
        }
    });
    let mut responses = client
        .track(super::routed(ReceiverStream::new(rx), o.session_id))
        .await
        .map_err(|s| o.client.call_error(o.target, &s))?
        .into_inner();
    let mut out = String::new();
    let mut ids = std::collections::HashSet::new();
    let mut answered = 0u64;
    while let Some(r) = responses.message().await.map_err(|s| o.client.call_error(o.target, &s))? {
        if let Some(e) = r.error {
            bar.abandon();
            return Err(Error::InvalidInput {
                field: format!("frame {}", r.frame_index),
                message: format!("{}: {}", e.code, e.message),
            });
        }
        answered += 1;
        bar.inc(1);
        ids.extend(r.tracks.iter().map(|t| t.id));
        for t in &r.tracks {
            let b = t.r#box.unwrap_or_default();
            out.push_str(&format!(
                "{},{},{:.2},{:.2},{:.2},{:.2},{:.4},-1,-1,-1\n",
                r.frame_index, t.id, b.x, b.y, b.w, b.h, t.score
            ));
        }
    }
    let _ = sender.await;
    bar.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    if o.close {
        let request = pb::CloseSessionRequest { session_id: o.session_id.to_string(), purge: false };
        client.close_session(request).await.map_err(|s| o.client.call_error(o.target, &s))?;
    }
    Ok(StreamSummary { text: out, frames: answered, tracks: ids.len(), seconds })
}

/// A frame built when the sender gets to it (images are read lazily).
type LazyFrame = Box<dyn FnOnce() -> Result<pb::Frame> + Send>;

/// Every frame from 1 to the last, empty ones included, as the offline
/// command steps them.
fn detection_frames(path: &Path, o: &StreamOptions<'_>) -> Result<Vec<LazyFrame>> {
    let frame = ErpFrame::new(o.width as f64, o.height as f64)?;
    let detections = crate::io::read_detections(path, &frame)?;
    let last = detections.keys().next_back().copied().unwrap_or(0);
    Ok((1..=last)
        .map(|f| {
            let items = detections
                .get(&f)
                .map(|dets| {
                    dets.iter()
                        .map(|d| pb::Detection {
                            r#box: Some(pb::Box { x: d.bbox.x, y: d.bbox.y, w: d.bbox.w, h: d.bbox.h }),
                            score: d.score,
                            depth: d.depth,
                            class_id: d.class,
                            embedding: Vec::new(),
                        })
                        .collect()
                })
                .unwrap_or_default();
            let frame = pb::Frame {
                frame_index: f,
                input: Some(pb::frame::Input::Detections(pb::Detections { items })),
                ..Default::default()
            };
            Box::new(move || Ok(frame)) as LazyFrame
        })
        .collect())
}

/// `NNNNNN.jpg` / `.png` files in frame order: (index, path, format).
pub fn image_files(dir: &Path) -> Result<Vec<(u64, std::path::PathBuf, pb::ImageFormat)>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut frames = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let format = match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("jpg" | "jpeg") => pb::ImageFormat::Jpeg,
            Some("png") => pb::ImageFormat::Png,
            _ => continue,
        };
        let Some(index) = path.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse::<u64>().ok()) else {
            continue;
        };
        frames.push((index, path, format));
    }
    if frames.is_empty() {
        return Err(Error::invalid("--images", format!("{} holds no frames named NNNNNN.jpg or .png", dir.display())));
    }
    frames.sort();
    Ok(frames)
}

fn image_frames(dir: &Path) -> Result<Vec<LazyFrame>> {
    Ok(image_files(dir)?
        .into_iter()
        .map(|(index, path, format)| {
            Box::new(move || {
                let data = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
                Ok(pb::Frame {
                    frame_index: index,
                    input: Some(pb::frame::Input::Image(pb::Image {
                        format: format as i32,
                        data,
                        width: 0,
                        height: 0,
                    })),
                    ..Default::default()
                })
            }) as LazyFrame
        })
        .collect())
}
