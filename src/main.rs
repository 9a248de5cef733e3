//! The `cylindtrack` command line: parse and dispatch, nothing else.

use clap::{Parser, Subcommand};
use cylindtrack::commands::{accuracy, bench, eval, health, render, simulate, track};
use cylindtrack::service::{self, config::ServiceConfig};
use cylindtrack::tracker::Preset;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "cylindtrack", version, about = "Depth-aware cylindrical multi-object tracking for 360-degree video")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Track MOTChallenge detections offline (a det.txt, or a MOTChallenge tree).
    Track {
        /// A det.txt (7, 10 or 11 columns, depth last), or a directory of
        /// <seq>/det/det.txt with <seq>/seqinfo.ini (and <seq>/ego.txt).
        #[arg(long)]
        detections: PathBuf,
        /// Output file (or directory, in directory mode).
        #[arg(long)]
        out: PathBuf,
        /// Frame width in pixels (file mode).
        #[arg(long)]
        width: Option<f64>,
        /// Frame height in pixels (file mode).
        #[arg(long)]
        height: Option<f64>,
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// gated (the default), cylindtrack (the paper's), bytetrack, deptr, or an ablation row (e.g. ablation_5:3).
        #[arg(long, default_value = Preset::DEFAULT.name())]
        preset: String,
        /// Override one setting, e.g. --set lambda_z=0.3 --set overlap=sph.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Per-frame camera yaw change: lines frame,yaw_change_radians.
        #[arg(long)]
        ego: Option<PathBuf>,
        /// Sequences tracked at once in directory mode (default: the cores);
        /// the output is the same for any number.
        #[arg(long)]
        threads: Option<usize>,
        /// Also print, on stderr, where the time went (JSON: read_seconds,
        /// tracking_seconds, finishing_seconds, total_seconds).
        #[arg(long)]
        timings: bool,
    },
    /// Run the tracking service (gRPC + HTTP). With no flags: loopback, defaults.
    Serve {
        /// gRPC listen address (default 127.0.0.1:50051).
        #[arg(long)]
        grpc_addr: Option<String>,
        /// HTTP listen address (default 127.0.0.1:8080).
        #[arg(long)]
        http_addr: Option<String>,
        /// A TOML configuration file; CYLINDTRACK__SECTION__KEY variables override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Log JSON lines.
        #[arg(long)]
        log_json: bool,
        /// Where the embedded SQLite store lives (default ./data).
        #[arg(long)]
        data_dir: Option<PathBuf>,
        /// none, sqlite, sqlite://PATH or postgres://... (default sqlite under --data-dir).
        #[arg(long)]
        store_url: Option<String>,
        /// Print the configuration these flags, the file and the environment
        /// make (TOML; with none of them, the defaults) and exit.
        #[arg(long)]
        print_config: bool,
    },
    /// Fuse the fleets of every replica's robots, read from NATS JetStream
    /// (docs/fleet-scale.md): a fuser process beside the replicas.
    Fuse {
        /// The NATS server (overrides nats.url).
        #[arg(long)]
        nats: Option<String>,
        /// Fuse only these tenants (comma-separated; default: every tenant
        /// found on the stream, shared out with the other fuser processes).
        #[arg(long, value_delimiter = ',')]
        tenants: Vec<String>,
        /// A TOML configuration file (`serve`'s; `[fuse]`, `[fleet.fuser]`,
        /// `[nats]`, `[auth]` are read); CYLINDTRACK__SECTION__KEY variables override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// HTTP listen address of the fleet routes, metrics and health (default 127.0.0.1:8081).
        #[arg(long)]
        http_addr: Option<String>,
        /// gRPC listen address of WatchFleet and health (default 127.0.0.1:50053).
        #[arg(long)]
        grpc_addr: Option<String>,
        /// Log JSON lines.
        #[arg(long)]
        log_json: bool,
    },
    /// Stream a MOTChallenge detection file through a running service and
    /// print the tracks (the offline `track` format).
    Stream {
        #[arg(long, default_value = "127.0.0.1:50051")]
        target: String,
        /// A MOTChallenge detection file to send.
        #[arg(long, required_unless_present = "images", conflicts_with = "images")]
        detections: Option<PathBuf>,
        /// Or a folder of frames (NNNNNN.jpg/.png, as `simulate --render` writes) for the service's detector.
        #[arg(long)]
        images: Option<PathBuf>,
        #[arg(long)]
        width: u32,
        #[arg(long)]
        height: u32,
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// The preset of a session this opens: gated (the default), cylindtrack (the paper's), bytetrack, deptr.
        #[arg(long, default_value = Preset::DEFAULT.name())]
        preset: String,
        /// The session to open or attach to (default: a fresh `stream-<unix time>-<pid>`).
        #[arg(long)]
        session: Option<String>,
        /// Close the session once every frame is answered (otherwise it stays
        /// until the server's idle timeout, and stored after it).
        #[arg(long)]
        close: bool,
        /// Send the frames at --fps, as the camera would, so that the web view
        /// (/ui) can be watched live; without it frames go as fast as answered.
        #[arg(long)]
        realtime: bool,
        /// Write the tracks here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        client: cylindtrack::client::ClientOptions,
    },
    /// Stream synthetic sessions at a server and report frames/s and latency.
    Loadgen {
        #[arg(long, default_value = "127.0.0.1:50051")]
        target: String,
        #[arg(long, default_value_t = 1)]
        sessions: usize,
        #[arg(long, default_value_t = 1000)]
        frames: u64,
        #[arg(long, default_value_t = 20)]
        detections: usize,
        /// Frames per second per session (0: as fast as answers come).
        #[arg(long, default_value_t = 0.0)]
        rate: f64,
        /// The sessions' preset: gated (the default), cylindtrack (the paper's), bytetrack, deptr.
        #[arg(long, default_value = Preset::DEFAULT.name())]
        preset: String,
        /// Send the frames in this folder (NNNNNN.jpg/.png, cycled) for the server's detector instead of detections.
        #[arg(long)]
        images: Option<PathBuf>,
        /// Frame geometry of the sessions (the images' size with --images).
        #[arg(long, default_value_t = 2048)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Leave the sessions open on the server (default: close each after its last frame).
        #[arg(long, conflicts_with = "purge")]
        keep_sessions: bool,
        /// Close each session with purge: its stored history is deleted too.
        #[arg(long)]
        purge: bool,
        /// Each session a robot of one fleet: frames carry its pose (a grid
        /// 10 m apart) and a timestamp, for a server with `[fleet] enabled`.
        #[arg(long)]
        fleet: bool,
        /// Appearance embeddings of this many values on every synthetic
        /// detection, one look per person (0: none).
        #[arg(long, default_value_t = 0)]
        embeddings: usize,
        #[command(flatten)]
        client: cylindtrack::client::ClientOptions,
    },
    /// Make a new API key: prints its `[[keys]]` entry (with the key's
    /// SHA-256 only) for the keys file on stdout, and the key itself once on stderr.
    Keygen {
        /// The identity's name, as the audit log shows it.
        #[arg(long)]
        name: String,
        #[arg(long)]
        tenant: String,
        /// reader, writer or admin.
        #[arg(long, default_value = "writer")]
        role: cylindtrack::service::auth::Role,
    },
    /// Score tracker output against ground truth: HOTA, CLEAR, Identity, BCIC.
    Eval(eval::EvalArgs),
    /// Benchmark helpers.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Simulate a panoramic scene as a MOTChallenge tree (gt, det with depth, ego yaw, frames).
    Simulate {
        #[command(flatten)]
        args: simulate::SimulateArgs,
        /// Root of the tree; the sequence goes to <out>/<scenario>-<seed>.
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw pictures of a sequence: space-time plot per preset, top-down lifted tracks, a frame with boxes.
    Render(render::RenderArgs),
    /// GET a URL of a running server (default its /readyz): exit 0 on a 200,
    /// 1 otherwise, with the reason on stderr. For container health checks:
    /// no shell or curl needed.
    Health(health::HealthArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Frames per second `cylindtrack fuse` sustains, with 1, 2, 4 ...
    /// processes sharing the tenants, on one stream (docs/fleet-scale.md).
    Fuse {
        #[arg(long, default_value = "nats://127.0.0.1:4222")]
        nats: String,
        /// Tenants, one to a shard.
        #[arg(long, default_value_t = 4)]
        tenants: usize,
        /// Robots of each tenant ...
        #[arg(long, default_value_t = 20)]
        robots: usize,
        /// ... the people each sees ...
        #[arg(long, default_value_t = 20)]
        people: usize,
        /// ... at this many frames per second ...
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// ... for this long.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        /// The counts of fuser processes to time, in turn.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
        fusers: Vec<usize>,
        /// Instead: 3 replicas on PostgreSQL and 2 fusers, a simulated fleet
        /// of --robots streaming in real time for --seconds, once without
        /// faults and once with --kills SIGKILLs of replicas and fusers.
        #[arg(long)]
        chaos: bool,
        /// With --chaos: the people in the hall ...
        #[arg(long, default_value_t = 40)]
        chaos_people: usize,
        /// ... the SIGKILLs ...
        #[arg(long, default_value_t = 6)]
        kills: usize,
        /// ... the scene's and the kills' seed ...
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// ... the PostgreSQL server (a database is made for each run) ...
        #[arg(long, default_value = "postgres://postgres@127.0.0.1:5432/postgres")]
        postgres: String,
        /// ... fuse.reorder_secs ...
        #[arg(long, default_value_t = 0.2)]
        reorder_secs: f64,
        /// ... and fleet.fuser.max_clock_skew.
        #[arg(long, default_value_t = 2.0)]
        clock_skew: f64,
        /// Also write the table here (Markdown) and its rows as JSON beside it.
        #[arg(long)]
        markdown: Option<PathBuf>,
    },
    /// Fleet identity on multi-robot scenes: the fuser against no fusion
    /// and nearest-neighbour merging, with localiser noise and with one
    /// localiser jump (docs/results/fleet.md).
    Fleet {
        #[arg(long, value_delimiter = ',', default_value = "warehouse,corridor")]
        scenarios: Vec<String>,
        /// Held-out seeds (the constants were chosen on seeds 1 and 2).
        #[arg(long, value_delimiter = ',', default_value = "101,102,103")]
        seeds: Vec<u64>,
        #[arg(long, default_value = "gated")]
        preset: String,
        /// Length of each scene, seconds (the scenario's own when left out).
        #[arg(long)]
        seconds: Option<f64>,
        /// Also write the table here (Markdown) and its rows as JSON beside it.
        #[arg(long)]
        markdown: Option<PathBuf>,
        /// A top-down PNG of the first scene: fleet tracks by fleet id, with
        /// fusion and without.
        #[arg(long)]
        figure: Option<PathBuf>,
        /// Also write each scene's fleet_gt.txt and every method's fleet
        /// tracks under DIR/<scenario>-<seed>-<condition>/, for `eval --fleet`.
        #[arg(long)]
        tracks_dir: Option<PathBuf>,
        /// Time the fuser instead: each frame's ingest on the scenarios
        /// (`load`: 50 robots, 1000 people) against the no-fusion
        /// baseline's, then loadgen's sessions against the service with
        /// fusion on and off, in one run (docs/results/fleet_cost.md).
        #[arg(long)]
        cost: bool,
        /// With --cost: loadgen's robots (sessions) ...
        #[arg(long, default_value_t = 50)]
        robots: usize,
        /// ... the people each sees ...
        #[arg(long, default_value_t = 20)]
        people: usize,
        /// ... their frames per second (each robot; 0: as fast as answers come) ...
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
        /// ... frames each ...
        #[arg(long, default_value_t = 300)]
        frames: u64,
        /// ... on-off pairs, run back to back in alternating order (medians reported) ...
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// ... and appearance embeddings of this many values on every detection (0: none).
        #[arg(long, default_value_t = 0)]
        embeddings: usize,
    },
    /// Event subscribers on one 30 fps session against streaming sessions'
    /// throughput and p99, rounds with and without, in one run.
    Events {
        #[arg(long, default_value_t = 16)]
        sessions: usize,
        #[arg(long, default_value_t = 50)]
        subscribers: usize,
        #[arg(long, default_value_t = 3000)]
        frames: u64,
        #[arg(long, default_value_t = 20)]
        detections: usize,
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Also write the table here (Markdown) and its JSON beside it.
        #[arg(long)]
        markdown: Option<PathBuf>,
    },
    /// Map-frame positions of tracks against the simulator's (simulated
    /// detections, and the reference detector on rendered frames).
    Map {
        #[arg(long, value_delimiter = ',', default_value = "turning,mixed,seam,crowd")]
        scenarios: Vec<String>,
        #[arg(long, default_value_t = 201)]
        seed: u64,
        #[arg(long, default_value_t = 300)]
        frames: u64,
        #[arg(long, default_value = "gated")]
        preset: String,
        /// The reference detector; `none` for simulated detections only.
        #[arg(long, default_value = "models/reference/detector.onnx")]
        model: String,
        /// Also write the table here (Markdown) and its JSON beside it.
        #[arg(long)]
        markdown: Option<PathBuf>,
    },
    /// Write the synthetic benchmark scene as MOTChallenge detections.
    Scene {
        #[arg(long)]
        objects: usize,
        #[arg(long, default_value_t = 1000)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// The service against a bare tonic echo of the same messages, in one run.
    Service {
        /// Concurrent sessions, comma-separated.
        #[arg(long, default_value = "1,16,256")]
        sessions: String,
        #[arg(long, default_value_t = 2000)]
        frames: u64,
        #[arg(long, default_value_t = 20)]
        detections: usize,
        /// Service-echo pairs per row, run back to back; medians are reported.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Measure the service with an API key against itself without one
        /// (instead of against the echo).
        #[arg(long, conflicts_with = "tls_dir")]
        keys: bool,
        /// Measure the service and the echo both with TLS; the folder holds
        /// ca.pem, server.pem and server.key (tools/make_test_certs.sh).
        #[arg(long)]
        tls_dir: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The detector: ort directly vs the batched pool per batch size, latency, and a 480x2048 JPEG stream.
    Detector {
        #[arg(long, default_value = "models/reference/detector.onnx")]
        model: PathBuf,
        #[arg(long, default_value = "1,2,4,8,16")]
        batches: String,
        /// Rendered frames per measurement.
        #[arg(long, default_value_t = 128)]
        frames: usize,
        /// ONNX Runtime intra-op threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// cpu, cuda or tensorrt.
        #[arg(long, default_value = "cpu")]
        provider: cylindtrack::detector::Provider,
        #[arg(long, default_value_t = 0)]
        device_id: i32,
        #[arg(long, default_value_t = 2000)]
        max_queue_delay_us: u64,
        /// Frames of the gRPC stream measurement (0 skips it).
        #[arg(long, default_value_t = 200)]
        stream_frames: usize,
        /// Alternating direct/pool passes per batch size (best of each).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// A second model measured beside this one in the stream and idle
        /// rows (e.g. the stateless reference beside models/sstc).
        #[arg(long)]
        baseline_model: Option<PathBuf>,
        /// Idle sessions that each detected one frame, for the resident
        /// memory row (0 skips it).
        #[arg(long, default_value_t = 0)]
        idle_sessions: usize,
        #[arg(long)]
        json: bool,
    },
    /// Resident memory per idle session with live tracks.
    Memory {
        #[arg(long, default_value_t = 10_000)]
        sessions: usize,
        #[arg(long, default_value_t = 50)]
        tracks: usize,
    },
    /// Serve only the echo baseline (for external load tools).
    Echo {
        #[arg(long, default_value = "127.0.0.1:50052")]
        grpc_addr: String,
    },
    /// Time Tracker::step per frame on the benchmark scene; prints JSON.
    Speed {
        /// Objects of the benchmark scene (`--scene bench`) or detections per
        /// frame of the loadgen stream (`--scene service`).
        #[arg(long)]
        objects: usize,
        /// `bench`: the tracker benchmark's 3840x1920 scene; `service`: the
        /// 2048x480 stream with depth that loadgen and `bench service` send.
        #[arg(long, default_value = "bench")]
        scene: String,
        #[arg(long, default_value_t = 1000)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "cylindtrack")]
        preset: String,
        /// Override one setting of the preset, e.g. --set recovery_gate=null.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Accuracy on the simulated suite: presets and the paper's ablation rows (HOTA, IDF1, AssA, MOTA, IDSW, BCIC).
    Accuracy(accuracy::AccuracyArgs),
}

fn runtime() -> cylindtrack::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| cylindtrack::Error::Internal(format!("cannot start the async runtime: {e}")))
}

fn run(cli: Cli) -> cylindtrack::Result<()> {
    match cli.command {
        Command::Serve { grpc_addr, http_addr, config, log_json, data_dir, store_url, print_config } => {
            let mut config = ServiceConfig::load(config.as_deref())?;
            config.store.data_dir = data_dir.unwrap_or(config.store.data_dir);
            config.store.url = store_url.unwrap_or(config.store.url);
            config.validate()?;
            config.grpc_addr = grpc_addr.unwrap_or(config.grpc_addr);
            config.http_addr = http_addr.unwrap_or(config.http_addr);
            config.log.json |= log_json;
            if print_config {
                let text = toml::to_string(&config)
                    .map_err(|e| cylindtrack::Error::Internal(format!("the configuration does not print: {e}")))?;
                print!("{text}");
                return Ok(());
            }
            service::init_logging(&config.log);
            runtime()?.block_on(service::run(config))?;
        }
        Command::Fuse { nats, tenants, config, http_addr, grpc_addr, log_json } => {
            let mut config = ServiceConfig::load(config.as_deref())?;
            config.nats.url = nats.unwrap_or(config.nats.url);
            if !tenants.is_empty() {
                config.fuse.tenants = tenants;
            }
            // Beside a replica on the same machine, the doors move up one.
            if config.http_addr == ServiceConfig::default().http_addr {
                config.http_addr = "127.0.0.1:8081".into();
            }
            if config.grpc_addr == ServiceConfig::default().grpc_addr {
                config.grpc_addr = "127.0.0.1:50053".into();
            }
            config.grpc_addr = grpc_addr.unwrap_or(config.grpc_addr);
            config.http_addr = http_addr.unwrap_or(config.http_addr);
            config.log.json |= log_json;
            config.validate()?;
            service::init_logging(&config.log);
            runtime()?.block_on(service::fuse::run(config))?;
        }
        Command::Stream {
            target,
            detections,
            images,
            width,
            height,
            fps,
            preset,
            session,
            close,
            realtime,
            out,
            client,
        } => {
            let source = match (&detections, &images) {
                (Some(d), _) => cylindtrack::client::stream::StreamSource::Detections(d),
                (None, Some(i)) => cylindtrack::client::stream::StreamSource::Images(i),
                (None, None) => {
                    return Err(cylindtrack::Error::invalid("--detections", "give a detection file or --images"));
                }
            };
            let session = session.unwrap_or_else(cylindtrack::client::stream::fresh_session_id);
            let options = cylindtrack::client::stream::StreamOptions {
                target: &target,
                source,
                width,
                height,
                fps,
                preset: &preset,
                session_id: &session,
                close,
                realtime,
                client: &client,
            };
            let summary = runtime()?.block_on(cylindtrack::client::stream::stream_file(&options))?;
            match out {
                Some(path) => cylindtrack::io::write_atomically(&path, &summary.text)?,
                None => print!("{}", summary.text),
            }
            eprintln!("{}", summary.line(&session));
        }
        Command::Loadgen {
            target,
            sessions,
            frames,
            detections,
            rate,
            preset,
            images,
            width,
            height,
            json,
            keep_sessions,
            purge,
            fleet,
            embeddings,
            client,
        } => {
            use cylindtrack::client::loadgen::SessionEnd;
            let images =
                images.as_deref().map(cylindtrack::client::loadgen::load_images).transpose()?.map(std::sync::Arc::new);
            let options = cylindtrack::client::loadgen::LoadOptions {
                target,
                sessions,
                frames,
                detections,
                rate,
                width,
                height,
                preset,
                prefix: format!("loadgen-{}", std::process::id()),
                images,
                client,
                end: match (keep_sessions, purge) {
                    (true, _) => SessionEnd::Keep,
                    (false, true) => SessionEnd::Purge,
                    (false, false) => SessionEnd::Close,
                },
                fleet,
                embeddings,
            };
            let report = runtime()?.block_on(cylindtrack::client::loadgen::run(options))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).expect("report serializes"));
            } else {
                print!("{}", report.to_text());
            }
            if report.frames_unanswered > 0 {
                return Err(cylindtrack::Error::Unavailable(format!(
                    "{} of {} frames got no response (the server went away or ended streams early)",
                    report.frames_unanswered,
                    report.frames_unanswered + report.frames_answered
                )));
            }
        }
        Command::Bench {
            command: BenchCommand::Service { sessions, frames, detections, rounds, keys, tls_dir, json },
        } => {
            let sessions = bench::parse_list(&sessions)?;
            let baseline = match (keys, tls_dir) {
                (true, _) => bench::Baseline::Keyless,
                (false, Some(dir)) => bench::Baseline::TlsEcho(dir),
                (false, None) => bench::Baseline::Echo,
            };
            let report = runtime()?.block_on(bench::service(&sessions, frames, detections, rounds, &baseline))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).expect("report serializes"));
            } else {
                print!("{}", bench::service_table(&report));
            }
        }
        Command::Bench {
            command:
                BenchCommand::Detector {
                    model,
                    batches,
                    frames,
                    threads,
                    provider,
                    device_id,
                    max_queue_delay_us,
                    stream_frames,
                    repeats,
                    baseline_model,
                    idle_sessions,
                    json,
                },
        } => {
            let options =
                cylindtrack::detector::EngineOptions { provider, device_id, allow_cpu_fallback: false, threads };
            let batches = bench::parse_list(&batches)?;
            let args = cylindtrack::commands::bench_detector::DetectorBenchArgs {
                model,
                batches,
                frames,
                options,
                max_queue_delay_us,
                stream_frames,
                repeats,
                baseline_model,
                idle_sessions,
            };
            let report = runtime()?.block_on(cylindtrack::commands::bench_detector::run(&args))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).expect("report serializes"));
            } else {
                print!("{}", cylindtrack::commands::bench_detector::table(&report));
            }
        }
        Command::Bench { command: BenchCommand::Memory { sessions, tracks } } => {
            let report = bench::memory(sessions, tracks)?;
            println!("{}", serde_json::to_string_pretty(&report).expect("report serializes"));
        }
        Command::Bench { command: BenchCommand::Echo { grpc_addr } } => {
            runtime()?.block_on(async {
                let (addr, task) = bench::echo::spawn(&grpc_addr).await?;
                eprintln!("echo serving on {addr}");
                let _ = task.await;
                Ok::<(), cylindtrack::Error>(())
            })?;
        }
        Command::Track { detections, out, width, height, fps, preset, overrides, ego, threads, timings } => {
            let options = track::TrackOptions { preset, overrides, width, height, fps, threads, timings };
            for path in track::run(&detections, ego.as_deref(), &out, &options)? {
                eprintln!("wrote {}", path.display());
            }
        }
        Command::Keygen { name, tenant, role } => {
            let (key, entry) = cylindtrack::service::auth::new_key(&name, &tenant, role)?;
            print!("{entry}");
            eprintln!("API key for {name:?} (shown once; only its hash is stored): {key}");
        }
        Command::Eval(args) => {
            print!("{}", eval::run(&args)?);
        }
        Command::Bench { command: BenchCommand::Scene { objects, frames, seed, out } } => {
            let scene = cylindtrack::sim::bench_scene(objects, frames, seed);
            cylindtrack::io::write_atomically(&out, scene.to_mot())?;
        }
        Command::Bench {
            command: BenchCommand::Speed { objects, scene, frames, seed, preset, overrides, repeats },
        } => {
            let report = bench::speed(&preset, &overrides, &scene, objects, frames, seed, repeats)?;
            println!("{}", serde_json::to_string(&report).expect("report serializes"));
        }
        Command::Simulate { args, out } => {
            eprintln!("wrote {}", simulate::run(&args, &out)?.display());
        }
        Command::Render(args) => {
            for path in render::run(&args)? {
                eprintln!("wrote {}", path.display());
            }
        }
        Command::Health(args) => {
            // Docker reads 1 as unhealthy and reserves 2, which errors exit with below.
            std::process::exit(health::run(&args));
        }
        Command::Bench {
            command: BenchCommand::Events { sessions, subscribers, frames, detections, rounds, markdown },
        } => {
            let report = runtime()?.block_on(bench::events::run(sessions, subscribers, frames, detections, rounds))?;
            let table = bench::events::markdown(&report);
            print!("{table}");
            if let Some(path) = markdown {
                cylindtrack::io::write_atomically(&path, &table)?;
                let json = serde_json::to_string_pretty(&report).expect("report serializes");
                cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
            }
        }
        Command::Bench { command: BenchCommand::Map { scenarios, seed, frames, preset, model, markdown } } => {
            use cylindtrack::commands::map_accuracy;
            let args = map_accuracy::MapBenchArgs {
                scenarios,
                seed,
                frames,
                preset,
                model: (model != "none").then(|| PathBuf::from(model)),
            };
            let rows = map_accuracy::run(&args)?;
            let table = map_accuracy::markdown(&args, &rows);
            print!("{table}");
            if let Some(path) = markdown {
                cylindtrack::io::write_atomically(&path, &table)?;
                let json = serde_json::to_string_pretty(&rows).expect("rows serialize");
                cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
            }
        }
        Command::Bench {
            command:
                BenchCommand::Fuse {
                    nats,
                    tenants,
                    robots,
                    people,
                    fps,
                    seconds,
                    fusers,
                    markdown,
                    chaos,
                    chaos_people,
                    kills,
                    seed,
                    postgres,
                    reorder_secs,
                    clock_skew,
                },
        } => {
            use cylindtrack::commands::bench::fuse;
            if chaos {
                use cylindtrack::commands::bench::fuse_chaos;
                let args = fuse_chaos::ChaosArgs {
                    nats,
                    postgres,
                    robots,
                    people: chaos_people,
                    seconds,
                    kills,
                    seed,
                    reorder_secs,
                    max_clock_skew: clock_skew,
                };
                let run = std::sync::Arc::new(fuse_chaos::scene(&args)?);
                let runs = runtime()?.block_on(async {
                    let clean = fuse_chaos::run_once(&args, run.clone(), false).await?;
                    let faulty = fuse_chaos::run_once(&args, run.clone(), true).await?;
                    Ok::<_, cylindtrack::Error>(vec![clean, faulty])
                })?;
                let table = fuse_chaos::markdown(&args, &runs);
                print!("{table}");
                if let Some(path) = markdown {
                    cylindtrack::io::write_atomically(&path, &table)?;
                    let json = serde_json::to_string_pretty(&runs).expect("rows serialize");
                    cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
                }
                return Ok(());
            }
            if fusers.is_empty()
                || fusers.contains(&0)
                || tenants == 0
                || robots == 0
                || !(fps.is_finite() && fps > 0.0)
            {
                return Err(cylindtrack::Error::invalid(
                    "--fusers",
                    "give counts of at least 1, and at least one tenant, robot and frame per second",
                ));
            }
            let args = fuse::FuseBenchArgs { nats, tenants, robots, people, fps, seconds, fusers };
            let rows = runtime()?.block_on(fuse::run(&args))?;
            let table = fuse::markdown(&args, &rows);
            print!("{table}");
            if let Some(path) = markdown {
                cylindtrack::io::write_atomically(&path, &table)?;
                let json = serde_json::to_string_pretty(&rows).expect("rows serialize");
                cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
            }
        }
        Command::Bench {
            command:
                BenchCommand::Fleet {
                    scenarios,
                    seeds,
                    preset,
                    seconds,
                    markdown,
                    figure,
                    tracks_dir,
                    cost,
                    robots,
                    people,
                    rate,
                    frames,
                    rounds,
                    embeddings,
                },
        } => {
            use cylindtrack::commands::bench::fleet;
            let args = fleet::FleetBenchArgs { scenarios, seeds, preset, seconds, figure, tracks_dir };
            if cost {
                let load = fleet::ServiceCostArgs { robots, people, rate, frames, rounds, embeddings };
                let rows = fleet::cost(&args, embeddings > 0)?;
                let service = runtime()?.block_on(fleet::service_cost(&load))?;
                let table = fleet::cost_markdown(&args, &rows, &load, &service);
                print!("{table}");
                if let Some(path) = markdown {
                    cylindtrack::io::write_atomically(&path, &table)?;
                    let json = serde_json::json!({ "fuser": rows, "service": service });
                    let json = serde_json::to_string_pretty(&json).expect("rows serialize");
                    cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
                }
                return Ok(());
            }
            let rows = fleet::run(&args)?;
            let table = fleet::markdown(&args, &rows);
            print!("{table}");
            if let Some(path) = markdown {
                cylindtrack::io::write_atomically(&path, &table)?;
                let json = serde_json::to_string_pretty(&rows).expect("rows serialize");
                cylindtrack::io::write_atomically(&path.with_extension("json"), &json)?;
            }
        }
        Command::Bench { command: BenchCommand::Accuracy(args) } => {
            let (printed, written) = accuracy::run(&args)?;
            print!("{printed}");
            for path in written {
                eprintln!("wrote {}", path.display());
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cylindtrack: {e}");
            ExitCode::from(2)
        }
    }
}

// The tracker and the gRPC stack allocate many small, short-lived buffers per
// frame, where mimalloc beats glibc's allocator by a wide margin (the
// measurement is in docs/benchmarks.md, under the allocator).
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
