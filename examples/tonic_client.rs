//! A minimal Rust client of the tracking service with tonic: opens a `Track`
//! stream, sends a synthetic scene (two people walking, one of them across
//! the panorama's seam), prints the tracks of every frame, then closes the
//! session.
//!
//! ```text
//! cylindtrack serve &
//! cargo run --example tonic_client -- --target http://127.0.0.1:50051 [--api-key KEY] [--frames 60]
//! ```
//!
//! It uses the types and client stub this crate generates from
//! `proto/cylindtrack/v1/tracking.proto` (`cylindtrack::service::proto`). In
//! your own crate, generate the same with `tonic-prost-build` in a build
//! script (this crate's `build.rs` shows how) and replace the `use` below
//! with `mod pb { tonic::include_proto!("cylindtrack.v1"); }`.

use anyhow::{Context, bail};
use clap::Parser;
use cylindtrack::service::proto::{self as pb, track_request::Kind, tracking_service_client::TrackingServiceClient};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;

#[derive(Parser)]
struct Args {
    /// The service's gRPC address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    target: String,
    /// Sent as `authorization: Bearer <key>` on every call.
    #[arg(long)]
    api_key: Option<String>,
    #[arg(long, default_value = "example/cam-0")]
    session: String,
    #[arg(long, default_value_t = 60)]
    frames: u64,
}

const WIDTH: u32 = 1920;
const HEIGHT: u32 = 960;

/// Frame `f` of the scene: person 1 walks right mid-image; person 2 starts
/// near the right edge, straddles the seam (x + w > width) and comes back
/// in at x near 0, which the tracker sees as one continuous walk.
fn detections(f: u64) -> Vec<pb::Detection> {
    let person = |x: f64, y: f64| pb::Detection {
        r#box: Some(pb::Box { x: x.rem_euclid(WIDTH as f64), y, w: 60.0, h: 160.0 }),
        score: 0.9,
        ..Default::default()
    };
    vec![person(600.0 + 4.0 * f as f64, 400.0), person(1750.0 + 6.0 * f as f64, 420.0)]
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let target = if args.target.contains("://") { args.target.clone() } else { format!("http://{}", args.target) };
    let channel = tonic::transport::Endpoint::from_shared(target.clone())
        .with_context(|| format!("--target {target} is not a URI"))?
        .connect()
        .await
        .with_context(|| format!("cannot connect to the service at {target}; is `cylindtrack serve` running there?"))?;
    let bearer: Option<MetadataValue<_>> = match &args.api_key {
        Some(key) => Some(format!("Bearer {key}").parse().context("--api-key must be printable ASCII")?),
        None => None,
    };
    // An interceptor puts the credential on every call, the stream and the
    // unary CloseSession alike.
    let mut client = TrackingServiceClient::with_interceptor(channel, move |mut request: tonic::Request<()>| {
        if let Some(value) = &bearer {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    });

    // Requests go through a channel so that frames could come from a camera
    // while responses are read; dropping the sender half-closes the stream.
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let open = pb::SessionOpen {
        session_id: args.session.clone(),
        width: WIDTH,
        height: HEIGHT,
        fps: 30.0,
        ..Default::default()
    };
    tx.send(pb::TrackRequest { kind: Some(Kind::Open(open)) }).await?;
    let frames = args.frames;
    let sender = tokio::spawn(async move {
        for f in 1..=frames {
            let frame = pb::Frame {
                frame_index: f,
                input: Some(pb::frame::Input::Detections(pb::Detections { items: detections(f) })),
                ..Default::default()
            };
            if tx.send(pb::TrackRequest { kind: Some(Kind::Frame(frame)) }).await.is_err() {
                break; // the stream ended early; its status says why
            }
        }
    });

    let mut responses =
        client.track(ReceiverStream::new(rx)).await.with_context(|| format!("Track at {target} failed"))?.into_inner();
    while let Some(r) = responses.message().await.with_context(|| format!("Track stream from {target} failed"))? {
        // A rejected frame is answered in-band; the stream would go on, but
        // this scene should have none.
        if let Some(e) = r.error {
            bail!("frame {} rejected: {}: {}", r.frame_index, e.code, e.message);
        }
        let mut line = format!("frame {}", r.frame_index);
        for t in &r.tracks {
            let b = t.r#box.unwrap_or_default();
            line += &format!(" | {} {:.2} {:.2} {:.2} {:.2}", t.id, b.x, b.y, b.w, b.h);
        }
        println!("{line}");
    }
    sender.await?;

    let request = pb::CloseSessionRequest { session_id: args.session.clone(), purge: false };
    let closed = client.close_session(request).await.with_context(|| format!("CloseSession at {target} failed"))?;
    eprintln!("session {:?} closed: {}", args.session, closed.into_inner().closed);
    Ok(())
}
