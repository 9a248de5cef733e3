//! TLS on both listeners with rustls: the certificate and key (and the
//! client CA for mutual TLS) from PEM files, loaded again on SIGHUP and
//! whenever a file changes, without a restart: each new connection takes
//! the configuration in force, open connections keep theirs.
//!
//! The handshake runs before tonic or axum see the connection
//! (`doors::handshake`), so that one acceptor serves both doors and a reload
//! reaches both at once; the client certificate's subjects travel with the
//! connection to the request layer.

use crate::{Error, Result};
use arc_swap::ArcSwap;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};
use tracing::{info, warn};

/// `[tls]` in the service configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsSettings {
    /// The server's certificate chain (PEM); with `key`, both listeners
    /// speak TLS only.
    pub cert: Option<PathBuf>,
    /// Its private key (PEM: PKCS#8, PKCS#1 or SEC1).
    pub key: Option<PathBuf>,
    /// CA certificates (PEM) that client certificates are checked against;
    /// a client certificate then maps to an identity (`auth.certs`).
    pub client_ca: Option<PathBuf>,
    /// Refuse connections without a valid client certificate (mutual TLS).
    pub require_client_cert: bool,
}

impl TlsSettings {
    pub fn enabled(&self) -> bool {
        self.cert.is_some() || self.key.is_some()
    }

    pub fn validate(&self) -> Result<()> {
        if self.cert.is_some() != self.key.is_some() {
            return Err(Error::Config("tls.cert and tls.key go together: set both or neither".into()));
        }
        if !self.enabled() && (self.client_ca.is_some() || self.require_client_cert) {
            return Err(Error::Config("tls.client_ca and tls.require_client_cert need tls.cert and tls.key".into()));
        }
        if self.require_client_cert && self.client_ca.is_none() {
            return Err(Error::Config(
                "tls.require_client_cert needs tls.client_ca to check certificates against".into(),
            ));
        }
        Ok(())
    }

    fn files(&self) -> Vec<PathBuf> {
        [&self.cert, &self.key, &self.client_ca].into_iter().flatten().cloned().collect()
    }
}

/// The configuration in force, reloadable.
pub struct Tls {
    settings: TlsSettings,
    config: ArcSwap<rustls::ServerConfig>,
    /// The files' modification times at the last load.
    loaded: Mutex<Vec<Option<SystemTime>>>,
}

fn read_pem_certs(path: &PathBuf) -> Result<Vec<CertificateDer<'static>>> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(path)
        .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
    if certs.is_empty() {
        return Err(Error::Config(format!("{} holds no PEM certificate", path.display())));
    }
    Ok(certs)
}

fn modified_times(settings: &TlsSettings) -> Vec<Option<SystemTime>> {
    settings.files().iter().map(|p| std::fs::metadata(p).and_then(|m| m.modified()).ok()).collect()
}

fn build(settings: &TlsSettings) -> Result<rustls::ServerConfig> {
    let (Some(cert), Some(key)) = (&settings.cert, &settings.key) else {
        return Err(Error::Config("tls.cert and tls.key are required for TLS".into()));
    };
    let chain = read_pem_certs(cert)?;
    let key = PrivateKeyDer::from_pem_file(key).map_err(|e| Error::Config(format!("{}: {e}", key.display())))?;
    // ring rather than aws-lc-rs (rustls's default now, which deprecates
    // this): aws-lc-rs builds C with cmake, which a fresh machine here lacks,
    // and tonic's TLS is built on ring too (`tls-ring`).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| Error::Config(format!("tls: {e}")))?;
    let builder = match &settings.client_ca {
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for c in read_pem_certs(ca)? {
                roots.add(c).map_err(|e| Error::Config(format!("{}: {e}", ca.display())))?;
            }
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider);
            let verifier = if settings.require_client_cert { verifier } else { verifier.allow_unauthenticated() };
            builder
                .with_client_cert_verifier(verifier.build().map_err(|e| Error::Config(format!("tls.client_ca: {e}")))?)
        }
        None => builder.with_no_client_auth(),
    };
    let mut config = builder
        .with_single_cert(chain, key)
        .map_err(|e| Error::Config(format!("tls.cert and tls.key do not make a certificate: {e}")))?;
    // h2 for gRPC (and HTTP/2 clients), http/1.1 for the rest of HTTP.
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}

impl Tls {
    /// `None` when TLS is off.
    pub fn load(settings: &TlsSettings) -> Result<Option<Arc<Tls>>> {
        settings.validate()?;
        if !settings.enabled() {
            return Ok(None);
        }
        let config = build(settings)?;
        Ok(Some(Arc::new(Tls {
            settings: settings.clone(),
            config: ArcSwap::from_pointee(config),
            loaded: Mutex::new(modified_times(settings)),
        })))
    }

    /// Reads the files again; on an error the configuration in force stays.
    pub fn reload(&self) -> Result<()> {
        let times = modified_times(&self.settings);
        let config = build(&self.settings)?;
        self.config.store(Arc::new(config));
        *self.loaded.lock().expect("tls file times") = times;
        Ok(())
    }

    pub fn files_changed(&self) -> bool {
        modified_times(&self.settings) != *self.loaded.lock().expect("tls file times")
    }

    /// An acceptor with the configuration in force now.
    pub fn acceptor(&self) -> tokio_rustls::TlsAcceptor {
        tokio_rustls::TlsAcceptor::from(self.config.load_full())
    }
}

/// The DNS and URI subject alternative names and the subject common names
/// of a client certificate, which `auth.certs` subjects are matched against.
pub fn certificate_subjects(cert: &CertificateDer<'_>) -> Vec<String> {
    let Ok((_, parsed)) = x509_parser::parse_x509_certificate(cert.as_ref()) else { return Vec::new() };
    let mut subjects: Vec<String> =
        parsed.subject().iter_common_name().filter_map(|cn| cn.as_str().ok().map(str::to_string)).collect();
    if let Ok(Some(san)) = parsed.subject_alternative_name() {
        for name in &san.value.general_names {
            match name {
                x509_parser::extensions::GeneralName::DNSName(s) | x509_parser::extensions::GeneralName::URI(s) => {
                    subjects.push(s.to_string())
                }
                _ => {}
            }
        }
    }
    subjects
}

/// What the request layer learns of a connection: the client certificate's
/// subjects (empty without one or without TLS).
#[derive(Debug, Clone, Default)]
pub struct PeerSubjects(pub Arc<Vec<String>>);

/// Watches for SIGHUP and for changed files, and reloads what changed.
pub fn spawn_reloader(
    tls: Option<Arc<Tls>>,
    auth: Arc<super::auth::Authenticator>,
    metrics: Arc<super::metrics::Metrics>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        #[cfg(unix)]
        let mut hangup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
        // Files are polled for changes rather than watched with inotify: a
        // Kubernetes Secret or ConfigMap volume swaps a symlink, which
        // inotify watches on the file itself do not see.
        let mut poll = tokio::time::interval(Duration::from_secs(1));
        loop {
            #[cfg(unix)]
            let forced = match hangup.as_mut() {
                Some(h) => tokio::select! { _ = h.recv() => true, _ = poll.tick() => false },
                None => {
                    poll.tick().await;
                    false
                }
            };
            #[cfg(not(unix))]
            let forced = {
                poll.tick().await;
                false
            };
            if forced || auth.keys_file_changed() {
                // A failed reload is reported once: the file is read again
                // only when it changes (or on SIGHUP).
                match auth.reload() {
                    Ok(n) => {
                        metrics.auth_keys_stale.set(0);
                        info!(target: "audit", event = "keys_reloaded", identities = n, "keys reloaded")
                    }
                    Err(e) => {
                        metrics.auth_reload_failures.inc();
                        metrics.auth_keys_stale.set(1);
                        warn!(target: "audit", event = "keys_reload_failed", error = %e, "keys file not reloaded; the keys in force stay")
                    }
                }
            }
            if let Some(tls) = &tls
                && (forced || tls.files_changed())
            {
                match tls.reload() {
                    Ok(()) => info!("TLS certificates reloaded"),
                    Err(e) => warn!(error = %e, "TLS certificates not reloaded; the ones in force stay"),
                }
            }
        }
    })
}
