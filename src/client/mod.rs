//! Clients of the service: `stream` (a file or a folder of frames through a
//! running service) and `loadgen` (synthetic sessions, frames/s and latency),
//! with the credentials and TLS options they share.

pub mod loadgen;
pub mod stream;

use crate::service::proto::tracking_service_client::TrackingServiceClient;
use crate::{Error, Result};
use std::path::PathBuf;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

/// How a client reaches a secured service.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ClientOptions {
    /// API key, sent as `authorization: Bearer <key>`.
    #[arg(long, env = "CYLINDTRACK_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// CA certificate (PEM) to verify the server with; turns TLS on.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS, with --tls-key.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The client certificate's private key (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the target's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
}

/// A tonic client that sends the API key with every call.
pub type Client = TrackingServiceClient<InterceptedService<Channel, Credentials>>;

/// Adds `authorization: Bearer <key>` to every call.
#[derive(Clone, Default)]
pub struct Credentials(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for Credentials {
    fn call(&mut self, mut request: tonic::Request<()>) -> std::result::Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

fn read(path: &PathBuf, flag: &str) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::invalid(flag, format!("{}: {e}", path.display())))
}

impl ClientOptions {
    pub fn tls(&self) -> bool {
        self.tls_ca.is_some() || self.tls_cert.is_some()
    }

    /// The URI of `target` (`host:port` or a URI), https with TLS.
    pub fn uri(&self, target: &str) -> String {
        if target.contains("://") {
            target.to_string()
        } else if self.tls() {
            format!("https://{target}")
        } else {
            format!("http://{target}")
        }
    }

    /// An endpoint with TLS set up as asked.
    pub fn endpoint(&self, target: &str) -> Result<Endpoint> {
        let uri = self.uri(target);
        let mut endpoint =
            Endpoint::from_shared(uri.clone()).map_err(|e| Error::invalid("--target", format!("{uri}: {e}")))?;
        if self.tls() || uri.starts_with("https://") {
            let mut tls = ClientTlsConfig::new();
            if let Some(ca) = &self.tls_ca {
                tls = tls.ca_certificate(Certificate::from_pem(read(ca, "--tls-ca")?));
            }
            if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
                tls = tls.identity(Identity::from_pem(read(cert, "--tls-cert")?, read(key, "--tls-key")?));
            }
            if let Some(domain) = &self.tls_domain {
                tls = tls.domain_name(domain.clone());
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| Error::invalid("--tls-ca", e.to_string()))?;
        }
        Ok(endpoint.tcp_nodelay(true))
    }

    pub fn credentials(&self) -> Result<Credentials> {
        match &self.api_key {
            None => Ok(Credentials(None)),
            Some(key) => format!("Bearer {key}")
                .parse()
                .map(|v| Credentials(Some(v)))
                .map_err(|_| Error::invalid("--api-key", "must be printable ASCII")),
        }
    }

    /// Connects, with a message that names the address and what to check
    /// when nothing answers there.
    pub async fn connect(&self, target: &str) -> Result<Channel> {
        let uri = self.uri(target);
        self.endpoint(target)?.connect().await.map_err(|e| {
            let mut cause = e.to_string();
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                cause = format!("{cause}: {s}");
                source = s.source();
            }
            let hint = if self.tls() {
                "is it running, with TLS, and does --tls-ca hold the CA that signed its certificate?"
            } else {
                "is it running? Start one with `cylindtrack serve`, or point --target at it (a server with TLS needs --tls-ca)"
            };
            Error::Unavailable(format!("cannot connect to the service at {uri} ({cause}); {hint}"))
        })
    }

    /// A failed call as a message that says what to check: the connection
    /// (a plaintext client at a TLS port sees the server hang up), or the
    /// credential.
    pub fn call_error(&self, target: &str, status: &tonic::Status) -> Error {
        let uri = self.uri(target);
        let said = format!("{}: {}", crate::error::code_name(status.code()), status.message());
        match status.code() {
            tonic::Code::Unauthenticated => Error::Unavailable(format!(
                "the service at {uri} wants a credential ({said}); pass --api-key (or set CYLINDTRACK_API_KEY), or a client certificate with --tls-cert and --tls-key"
            )),
            tonic::Code::PermissionDenied => {
                Error::Unavailable(format!("the service at {uri} refused this identity ({said})"))
            }
            // A plaintext client at a TLS port sees the connection closed, as
            // one of these depending on when the server hung up.
            tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Internal | tonic::Code::Cancelled
                if !self.tls() =>
            {
                Error::Unavailable(format!(
                    "cannot talk to the service at {uri} ({said}); if it serves TLS, pass --tls-ca with the CA that signed its certificate"
                ))
            }
            // A server that requires a client certificate ends the handshake
            // of a client without one; tonic reports only a transport error.
            tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Internal | tonic::Code::Cancelled
                if self.tls_cert.is_none() =>
            {
                Error::Unavailable(format!(
                    "the TLS connection to the service at {uri} failed ({said}); if the service requires a client \
                     certificate (tls.require_client_cert), pass --tls-cert and --tls-key"
                ))
            }
            _ => Error::Unavailable(format!("the service at {uri} answered {said}")),
        }
    }

    pub fn client(&self, channel: Channel) -> Result<Client> {
        Ok(TrackingServiceClient::with_interceptor(channel, self.credentials()?).max_decoding_message_size(64 << 20))
    }
}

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
