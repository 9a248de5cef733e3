//! TLS and mutual TLS on both doors, with certificates made for the test
//! (tools/make_test_certs.sh, openssl): tonic, the Python grpcio client, the
//! `stream` command and curl connect; a client without a certificate is
//! refused when mutual TLS is required, and a plaintext client fails with a
//! clear error; new certificates are taken without a restart.

#[macro_use]
mod tiers;

use cylindtrack::service::auth::{CertIdentity, KeyEntry, Role, hash_key};
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb};
use cylindtrack::service::{self, Server};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn make_certs(dir: &Path) {
    let out = Command::new("bash").arg(root().join("tools/make_test_certs.sh")).arg(dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

fn tls_config(dir: &Path, require_client_cert: bool) -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.tls.cert = Some(dir.join("server.pem"));
    c.tls.key = Some(dir.join("server.key"));
    c.tls.client_ca = Some(dir.join("ca.pem"));
    c.tls.require_client_cert = require_client_cert;
    c.auth.certs = vec![CertIdentity {
        subject: "robot-17".into(),
        name: "robot-17".into(),
        tenant: "fleet".into(),
        role: Role::Writer,
        limits: Default::default(),
    }];
    c.auth.keys = vec![KeyEntry {
        name: "ops-key".into(),
        sha256: hash_key("ops-secret"),
        tenant: "fleet".into(),
        role: Role::Writer,
        limits: Default::default(),
    }];
    c
}

async fn tls_channel(server: &Server, ca: &Path, client: Option<&Path>) -> Result<Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(std::fs::read(ca.join("ca.pem")).unwrap()))
        .domain_name("localhost");
    if let Some(dir) = client {
        tls = tls.identity(Identity::from_pem(
            std::fs::read(dir.join("client.pem")).unwrap(),
            std::fs::read(dir.join("client.key")).unwrap(),
        ));
    }
    Endpoint::from_shared(format!("https://{}", server.grpc_addr)).unwrap().tls_config(tls).unwrap().connect().await
}

/// `cylindtrack stream` of `det` (3840x1920) at `target`, flags to add.
fn stream_command(target: &str, det: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cylindtrack"));
    c.args(["stream", "--target", target, "--width", "3840", "--height", "1920", "--detections"]).arg(det);
    c
}

fn det_file(dir: &Path) -> PathBuf {
    let det = dir.join("det.txt");
    let made = Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["bench", "scene", "--objects", "8", "--frames", "40", "--seed", "3", "--out"])
        .arg(&det)
        .status()
        .unwrap();
    assert!(made.success());
    det
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_maps_the_certificate_to_an_identity_and_refuses_the_rest() {
    needs!("service_tls", Pip);
    let dir = tempfile::tempdir().unwrap();
    make_certs(dir.path());
    let server = service::start(tls_config(dir.path(), true)).await.unwrap();

    // tonic with the client certificate: robot-17, a writer of tenant fleet.
    let channel = tls_channel(&server, dir.path(), Some(dir.path())).await.unwrap();
    let mut c = TrackingServiceClient::new(channel);
    let made = c
        .create_session(pb::CreateSessionRequest {
            open: Some(pb::SessionOpen { session_id: "cam".into(), width: 2048, height: 480, ..Default::default() }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(made.tenant, "fleet");

    // Without a client certificate the handshake is refused, even for a
    // caller whose API key the service takes (so only TLS can refuse it).
    let keyed = |channel: Channel| {
        TrackingServiceClient::with_interceptor(channel, |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", "Bearer ops-secret".parse().unwrap());
            Ok(r)
        })
    };
    let refused = match tls_channel(&server, dir.path(), None).await {
        Err(e) => Some(e.to_string()),
        Ok(channel) => keyed(channel).list_sessions(pb::ListSessionsRequest {}).await.err().map(|s| s.to_string()),
    };
    assert!(refused.is_some(), "a client without a certificate got through");

    // A plaintext client: the `stream` command says what failed and what to check.
    let det = det_file(dir.path());
    let out = stream_command(&server.grpc_addr.to_string(), &det).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("cannot") && stderr.contains("--tls-ca"), "{stderr}");

    // TLS without the client certificate the server requires: the message
    // names the setting and the flags, not only a transport error.
    let ca = dir.path().join("ca.pem");
    let by_name = format!("localhost:{}", server.grpc_addr.port());
    let out = stream_command(&by_name, &det).arg("--tls-ca").arg(&ca).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("client certificate") && stderr.contains("--tls-cert"), "{stderr}");

    // The `stream` command with the client certificate.
    let out = stream_command(&by_name, &det)
        .args(["--session", "tls/cam-0", "--close"])
        .arg("--tls-ca")
        .arg(&ca)
        .arg("--tls-cert")
        .arg(dir.path().join("client.pem"))
        .arg("--tls-key")
        .arg(dir.path().join("client.key"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).lines().count() > 100);

    // The Python grpcio client.
    let python = tiers::venv_python();
    let out = Command::new(&python)
        .arg(root().join("tools/client_example.py"))
        .args(["--target", &format!("localhost:{}", server.grpc_addr.port()), "--width", "3840", "--height", "1920"])
        .args(["--timeout", "60", "--detections"])
        .arg(&det)
        .arg("--tls-ca")
        .arg(&ca)
        .arg("--tls-cert")
        .arg(dir.path().join("client.pem"))
        .arg("--tls-key")
        .arg(dir.path().join("client.key"))
        .output()
        .unwrap_or_else(|e| panic!("{}: {e} (make python-env)", python.display()));
    assert!(out.status.success(), "python client over mTLS: {}", String::from_utf8_lossy(&out.stderr));

    // HTTP over the same TLS, with curl.
    let curl = |extra: &[&str]| {
        let out = Command::new("curl")
            .args(["-s", "-o", "/dev/null", "-w", "%{http_code}", "--cacert"])
            .arg(&ca)
            .args(extra)
            .arg(format!("https://localhost:{}/v1/sessions", server.http_addr.port()))
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let cert = dir.path().join("client.pem").display().to_string();
    let key = dir.path().join("client.key").display().to_string();
    assert_eq!(curl(&["--cert", &cert, "--key", &key]), "200");
    // With a valid key and no certificate: no HTTP answer at all (curl
    // prints 000), where a missing mTLS check would answer 200.
    assert_eq!(curl(&["-H", "authorization: Bearer ops-secret"]), "000", "no client certificate, no answer");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_an_api_key_and_certificates_reloaded_without_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    make_certs(dir.path());
    let server = service::start(tls_config(dir.path(), false)).await.unwrap();
    let keyed = |channel: Channel| {
        TrackingServiceClient::with_interceptor(channel, |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", "Bearer ops-secret".parse().unwrap());
            Ok(r)
        })
    };
    let mut c = keyed(tls_channel(&server, dir.path(), None).await.unwrap());
    c.list_sessions(pb::ListSessionsRequest {}).await.unwrap();
    // Without the key nor a certificate: TLS is up, the call is not.
    let mut bare = TrackingServiceClient::new(tls_channel(&server, dir.path(), None).await.unwrap());
    assert_eq!(bare.list_sessions(pb::ListSessionsRequest {}).await.unwrap_err().code(), tonic::Code::Unauthenticated);

    // New certificates from a new CA, written over the old files.
    let old = tempfile::tempdir().unwrap();
    std::fs::copy(dir.path().join("ca.pem"), old.path().join("ca.pem")).unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    make_certs(dir.path());
    let mut taken = false;
    for _ in 0..100 {
        let new_ok = match tls_channel(&server, dir.path(), None).await {
            Ok(ch) => keyed(ch).list_sessions(pb::ListSessionsRequest {}).await.is_ok(),
            Err(_) => false,
        };
        if new_ok {
            taken = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(taken, "the new certificate is served without a restart");
    assert!(tls_channel(&server, old.path(), None).await.is_err(), "the old CA no longer verifies the server");
    // The connection made before the reload goes on.
    c.list_sessions(pb::ListSessionsRequest {}).await.unwrap();
    server.shutdown().await.unwrap();
}
