//! Who is calling, and what they may do. A caller presents an API key
//! (`authorization: Bearer <key>` or `x-api-key`, the same headers on gRPC
//! metadata and HTTP) or a TLS client certificate; either maps to an
//! identity with a tenant and a role. Keys are kept only as SHA-256 hashes:
//! a key is a high-entropy random string, so a fast unsalted hash is as hard
//! to invert as the key is to guess, and a leaked config or keys file gives
//! nothing to log in with. The request layer (`layers`) resolves the identity
//! once per request or stream; no handler reads a credential.

use crate::{Error, Result};
use arc_swap::ArcSwap;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::Mutex;
use std::time::{Instant, SystemTime};
use subtle::ConstantTimeEq;
use tokio_util::sync::CancellationToken;

/// What an identity may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Get, list and read the history of its tenant's sessions.
    Reader,
    /// And open, attach, stream to and close them.
    Writer,
    /// Every tenant (`x-cylindtrack-tenant` picks one), and what a writer may.
    Admin,
}

impl std::str::FromStr for Role {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "reader" => Ok(Role::Reader),
            "writer" => Ok(Role::Writer),
            "admin" => Ok(Role::Admin),
            other => Err(Error::invalid("role", format!("{other:?} is not one of reader, writer, admin"))),
        }
    }
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Reader => "reader",
            Role::Writer => "writer",
            Role::Admin => "admin",
        }
    }
}

/// Whether the service asks for credentials.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum AuthMode {
    /// Credentials are required when any key or certificate identity is
    /// configured; with none, the service is open and listens on loopback
    /// addresses only.
    #[default]
    Auto,
    /// Open, on any address: the operator said so.
    None,
    /// Credentials are required (a service with no identity configured then
    /// refuses every call but health).
    Required,
}

/// Who may read an endpoint that shows no session data but tells about the
/// service (Prometheus metrics, gRPC reflection).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Exposure {
    /// An admin's credential (the default for `/metrics`): the figures
    /// are the whole service's, every tenant's traffic together, which no
    /// tenant's reader should see.
    Admin,
    /// Any caller with a valid credential (the default for reflection).
    #[default]
    Authenticated,
    /// Anyone who reaches the port (e.g. a scraper inside the cluster).
    Open,
}

/// Per-identity limits; absent means only the service's own.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentityLimits {
    /// Sessions this identity holds open in memory here at once.
    pub max_sessions: Option<usize>,
    /// Frames per second across its sessions (a token bucket of one
    /// second's worth).
    pub max_fps: Option<f64>,
}

/// An API key: its name (logged, never the key), the SHA-256 of the key as
/// 64 hex digits, its tenant and role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyEntry {
    pub name: String,
    pub sha256: String,
    pub tenant: String,
    pub role: Role,
    #[serde(default, flatten)]
    pub limits: IdentityLimits,
}

/// A client-certificate identity: a certificate whose subject common name
/// or one of whose DNS/URI subject alternative names equals `subject` is
/// this identity (the certificate itself is checked against `tls.client_ca`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CertIdentity {
    pub subject: String,
    pub name: String,
    pub tenant: String,
    pub role: Role,
    #[serde(default, flatten)]
    pub limits: IdentityLimits,
}

/// `[auth]` in the service configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthSettings {
    pub mode: AuthMode,
    /// Keys in the configuration itself.
    pub keys: Vec<KeyEntry>,
    /// A TOML file of `[[keys]]` (and `[[certs]]`), read at start and again
    /// on SIGHUP and whenever it changes; a file that fails to parse keeps
    /// the keys in force and logs why.
    pub keys_file: Option<PathBuf>,
    pub certs: Vec<CertIdentity>,
    /// `/metrics` (on the HTTP port).
    pub metrics: Exposure,
    /// gRPC server reflection.
    pub reflection: Exposure,
}

impl Default for AuthSettings {
    fn default() -> Self {
        Self {
            mode: AuthMode::default(),
            keys: Vec::new(),
            keys_file: None,
            certs: Vec::new(),
            metrics: Exposure::Admin,
            reflection: Exposure::Authenticated,
        }
    }
}

/// The keys file's shape.
#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct KeysFile {
    keys: Vec<KeyEntry>,
    certs: Vec<CertIdentity>,
}

/// The SHA-256 of a key as 64 lowercase hex digits, as the config stores it.
pub fn hash_key(key: &str) -> String {
    hex::encode(Sha256::digest(key.as_bytes()))
}

/// A fresh key (32 random bytes from the operating system's generator, as
/// hex behind a `ct_` prefix) and its `[[keys]]` entry for a keys file.
pub fn new_key(name: &str, tenant: &str, role: Role) -> Result<(String, String)> {
    if name.is_empty() || tenant.is_empty() {
        return Err(Error::invalid("--name/--tenant", "must not be empty"));
    }
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes).map_err(|e| Error::Internal(format!("no randomness from the system: {e}")))?;
    let key = format!("ct_{}", hex::encode(bytes));
    let text = format!(
        "[[keys]]
name = {name:?}
sha256 = {:?}
tenant = {tenant:?}
role = {:?}
",
        hash_key(&key),
        role.name()
    );
    Ok((key, text))
}

/// A resolved caller: who, in which tenant, with what role and limits.
#[derive(Debug)]
pub struct Identity {
    pub name: String,
    pub tenant: String,
    pub role: Role,
    pub limits: IdentityLimits,
    /// The frame budget of `limits.max_fps`, shared by the identity's requests.
    bucket: Option<Mutex<Bucket>>,
    /// Cancelled when a reload removes or changes this identity, so that
    /// the streams it opened end instead of outliving the credential.
    revoked: CancellationToken,
    keyed: bool,
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

impl Identity {
    fn new(name: &str, tenant: &str, role: Role, limits: &IdentityLimits) -> Self {
        // Full at the start: one second's worth, and at least one frame.
        let bucket = limits.max_fps.map(|fps| Mutex::new(Bucket { tokens: fps.max(1.0), at: Instant::now() }));
        Self {
            name: name.into(),
            tenant: tenant.into(),
            role,
            limits: limits.clone(),
            bucket,
            revoked: CancellationToken::new(),
            keyed: true,
        }
    }

    /// Whether the same entry (name, tenant, role, limits) describes this
    /// identity, so that a reload keeps it, its frame budget and its streams.
    fn same_entry(&self, name: &str, tenant: &str, role: Role, limits: &IdentityLimits) -> bool {
        self.name == name && self.tenant == tenant && self.role == role && &self.limits == limits
    }

    /// Resolves when a reload has removed or changed this identity.
    pub async fn revoked(&self) {
        self.revoked.cancelled().await
    }

    /// Whether a credential stands behind this identity (not the anonymous
    /// caller of a service without credentials).
    pub fn is_keyed(&self) -> bool {
        self.keyed
    }

    pub fn is_revoked(&self) -> bool {
        self.revoked.is_cancelled()
    }

    /// The identity of every caller when credentials are off.
    pub fn anonymous(tenant: &str) -> Self {
        Self { keyed: false, ..Self::new("anonymous", tenant, Role::Writer, &IdentityLimits::default()) }
    }

    /// Takes one frame from the identity's budget.
    pub fn admit_frame(&self) -> Result<()> {
        let (Some(bucket), Some(fps)) = (&self.bucket, self.limits.max_fps) else { return Ok(()) };
        let mut b = bucket.lock().expect("frame budget");
        let now = Instant::now();
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * fps).min(fps.max(1.0));
        b.at = now;
        if b.tokens < 1.0 {
            return Err(Error::ResourceExhausted(format!(
                "identity {:?} is limited to {fps} frames per second (max_fps)",
                self.name
            )));
        }
        b.tokens -= 1.0;
        Ok(())
    }
}

/// Hashed keys and certificate subjects, swapped whole on a reload. Keys
/// are found by their hash: a bad key costs one hash and one lookup however
/// many keys there are.
#[derive(Default)]
struct Credentials {
    keys: HashMap<[u8; 32], Arc<Identity>>,
    certs: HashMap<String, Arc<Identity>>,
}

impl Credentials {
    /// Builds the credentials of `keys` and `certs`; an identity whose entry
    /// is unchanged in `previous` is carried over as it is.
    fn build(keys: &[KeyEntry], certs: &[CertIdentity], previous: &Credentials) -> Result<Self> {
        let mut out = Credentials::default();
        for k in keys {
            let digest = hex::decode(k.sha256.trim())
                .ok()
                .and_then(|d| <[u8; 32]>::try_from(d).ok())
                .ok_or_else(|| Error::Config(format!("auth key {:?}: sha256 must be 64 hex digits", k.name)))?;
            validate_tenant(&format!("auth key {:?}", k.name), &k.tenant)?;
            validate_limits(&k.name, &k.limits)?;
            let identity = match previous.keys.get(&digest) {
                Some(kept) if kept.same_entry(&k.name, &k.tenant, k.role, &k.limits) => kept.clone(),
                _ => Arc::new(Identity::new(&k.name, &k.tenant, k.role, &k.limits)),
            };
            if let Some(first) = out.keys.insert(digest, identity) {
                return Err(Error::Config(format!(
                    "auth keys {:?} and {:?} have the same sha256: one key would be two identities; remove one",
                    first.name, k.name
                )));
            }
        }
        for c in certs {
            if c.subject.is_empty() {
                return Err(Error::Config(format!("auth cert {:?}: subject must not be empty", c.name)));
            }
            validate_tenant(&format!("auth cert {:?}", c.name), &c.tenant)?;
            validate_limits(&c.name, &c.limits)?;
            let identity = match previous.certs.get(&c.subject) {
                Some(kept) if kept.same_entry(&c.name, &c.tenant, c.role, &c.limits) => kept.clone(),
                _ => Arc::new(Identity::new(&c.name, &c.tenant, c.role, &c.limits)),
            };
            if let Some(first) = out.certs.insert(c.subject.clone(), identity) {
                return Err(Error::Config(format!(
                    "auth certs {:?} and {:?} have the same subject {:?}; remove one",
                    first.name, c.name, c.subject
                )));
            }
        }
        Ok(out)
    }

    /// Ends the streams of every identity of `self` that `next` does not keep.
    fn revoke_missing_from(&self, next: &Credentials) {
        let kept: std::collections::HashSet<*const Identity> =
            next.keys.values().chain(next.certs.values()).map(Arc::as_ptr).collect();
        for id in self.keys.values().chain(self.certs.values()) {
            if !kept.contains(&Arc::as_ptr(id)) {
                id.revoked.cancel();
            }
        }
    }
}

/// Tenants are subject tokens on the bus and labels in the store: bounded,
/// and free of characters that would hide or forge text in a log.
pub const MAX_TENANT_LEN: usize = 128;

fn validate_tenant(whose: &str, tenant: &str) -> Result<()> {
    crate::session::id_problem(tenant, MAX_TENANT_LEN)
        .map_or(Ok(()), |why| Err(Error::Config(format!("{whose}: tenant {why}"))))
}

fn validate_limits(name: &str, limits: &IdentityLimits) -> Result<()> {
    if limits.max_sessions == Some(0) {
        return Err(Error::Config(format!("auth identity {name:?}: max_sessions must be at least 1")));
    }
    if let Some(fps) = limits.max_fps
        && !(fps.is_finite() && fps > 0.0)
    {
        return Err(Error::Config(format!("auth identity {name:?}: max_fps must be a positive number, got {fps}")));
    }
    Ok(())
}

/// The configured credentials, reloadable.
pub struct Authenticator {
    settings: AuthSettings,
    required: bool,
    credentials: ArcSwap<Credentials>,
    anonymous: Arc<Identity>,
    /// The keys file's modification time at the last load, or at the last
    /// failed one: a broken file is reported once, not at every poll.
    loaded: Mutex<Option<SystemTime>>,
}

impl Authenticator {
    pub fn new(settings: &AuthSettings, default_tenant: &str) -> Result<Self> {
        let auth = Self {
            settings: settings.clone(),
            required: false,
            credentials: ArcSwap::from_pointee(Credentials::default()),
            anonymous: Arc::new(Identity::anonymous(default_tenant)),
            loaded: Mutex::new(None),
        };
        let credentials = auth.read_credentials(&Credentials::default())?;
        let configured = !credentials.keys.is_empty() || !credentials.certs.is_empty();
        let required = match settings.mode {
            AuthMode::None => false,
            AuthMode::Required => true,
            AuthMode::Auto => configured || settings.keys_file.is_some(),
        };
        auth.credentials.store(Arc::new(credentials));
        Ok(Self { required, ..auth })
    }

    /// Whether calls need a credential.
    pub fn required(&self) -> bool {
        self.required
    }

    pub fn settings(&self) -> &AuthSettings {
        &self.settings
    }

    fn read_credentials(&self, previous: &Credentials) -> Result<Credentials> {
        let mut keys = self.settings.keys.clone();
        let mut certs = self.settings.certs.clone();
        if let Some(path) = &self.settings.keys_file {
            let modified = std::fs::metadata(path).and_then(|m| m.modified()).ok();
            *self.loaded.lock().expect("keys file time") = modified;
            let file = read_keys_file(path)?;
            keys.extend(file.keys);
            certs.extend(file.certs);
        }
        Credentials::build(&keys, &certs, previous)
    }

    /// Reads the keys file again (SIGHUP, or it changed). On an error the
    /// keys in force stay and the error is returned for the log; otherwise
    /// the open streams of every identity removed or changed are ended.
    pub fn reload(&self) -> Result<usize> {
        let previous = self.credentials.load_full();
        let credentials = Arc::new(self.read_credentials(&previous)?);
        let n = credentials.keys.len() + credentials.certs.len();
        self.credentials.store(credentials.clone());
        previous.revoke_missing_from(&credentials);
        Ok(n)
    }

    /// Whether the keys file's modification time moved since the last load.
    pub fn keys_file_changed(&self) -> bool {
        let Some(path) = &self.settings.keys_file else { return false };
        let now = std::fs::metadata(path).and_then(|m| m.modified()).ok();
        now != *self.loaded.lock().expect("keys file time")
    }

    /// The identity behind a request's headers (and TLS client certificate
    /// subjects, when the connection presented one).
    /// No, a malformed, an unknown or a revoked credential is
    /// `Error::Unauthenticated`.
    pub fn resolve(&self, headers: &http::HeaderMap, peer_subjects: Option<&[String]>) -> Result<Arc<Identity>> {
        if !self.required {
            return Ok(self.anonymous.clone());
        }
        let credentials = self.credentials.load();
        match presented_key(headers)? {
            Some(key) => {
                let digest: [u8; 32] = Sha256::digest(key.as_bytes()).into();
                // The lookup by hash says nothing an attacker can use (the
                // hash of a random key leaks nothing of it); the found
                // entry is still compared in constant time.
                credentials
                    .keys
                    .get_key_value(&digest)
                    .filter(|(stored, _)| bool::from(stored.ct_eq(&digest)))
                    .map(|(_, identity)| identity.clone())
                    .ok_or_else(|| unauthenticated("the API key is not valid"))
            }
            None => {
                let subjects = peer_subjects.unwrap_or_default();
                subjects.iter().find_map(|s| credentials.certs.get(s)).cloned().ok_or_else(|| {
                    unauthenticated(if subjects.is_empty() {
                        "no credential: send `authorization: Bearer <key>` or `x-api-key`"
                    } else {
                        "the client certificate names no configured identity"
                    })
                })
            }
        }
    }
}

/// The key a request carries, if any; a malformed header is refused.
fn unauthenticated(why: &str) -> Error {
    Error::Unauthenticated(why.to_string())
}

/// The one value of `name`, if any; two are refused, since a proxy and the
/// service could each read a different one.
fn single_header<'h>(headers: &'h http::HeaderMap, name: &str) -> Result<Option<&'h http::HeaderValue>> {
    let mut values = headers.get_all(name).iter();
    let first = values.next();
    if values.next().is_some() {
        return Err(unauthenticated(&format!("{name} is sent more than once: send one credential")));
    }
    Ok(first)
}

fn presented_key(headers: &http::HeaderMap) -> Result<Option<&str>> {
    let malformed = || unauthenticated("malformed credential: expected `authorization: Bearer <key>`");
    let bearer = match single_header(headers, http::header::AUTHORIZATION.as_str())? {
        Some(value) => {
            let value = value.to_str().map_err(|_| malformed())?;
            let (scheme, key) = value.split_once(' ').ok_or_else(malformed)?;
            if !scheme.eq_ignore_ascii_case("bearer") || key.trim().is_empty() {
                return Err(malformed());
            }
            Some(key.trim())
        }
        None => None,
    };
    let api_key = match single_header(headers, "x-api-key")? {
        Some(value) => {
            let key = value.to_str().map_err(|_| malformed())?.trim();
            if key.is_empty() {
                return Err(malformed());
            }
            Some(key)
        }
        None => None,
    };
    match (bearer, api_key) {
        (Some(a), Some(b)) if a != b => {
            Err(unauthenticated("authorization and x-api-key carry different keys: send one credential"))
        }
        (Some(key), _) | (None, Some(key)) => Ok(Some(key)),
        (None, None) => Ok(None),
    }
}

fn read_keys_file(path: &Path) -> Result<KeysFile> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::Config(format!("auth.keys_file {}: cannot be read: {e}", path.display())))?;
    parse_keys_file(&text).map_err(|e| Error::Config(format!("auth.keys_file {}: {e}", path.display())))
}

/// TOML through figment's parser, which the configuration already uses.
fn parse_keys_file(text: &str) -> std::result::Result<KeysFile, String> {
    use figment::providers::{Format, Toml};
    figment::Figment::from(Toml::string(text)).extract().map_err(|e| e.to_string())
}

/// Who a request runs as, and in which tenant. Handlers read it from the
/// request's extensions and never from a request field or header.
#[derive(Debug, Clone)]
pub struct Caller {
    pub identity: Arc<Identity>,
    /// The identity's tenant; an admin's may be another, by the
    /// `x-cylindtrack-tenant` header.
    pub tenant: Arc<str>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&str, &str)]) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        for (k, v) in pairs {
            h.insert(http::HeaderName::from_bytes(k.as_bytes()).unwrap(), v.parse().unwrap());
        }
        h
    }

    fn settings() -> AuthSettings {
        AuthSettings {
            keys: vec![KeyEntry {
                name: "fleet-a".into(),
                sha256: hash_key("secret-a"),
                tenant: "a".into(),
                role: Role::Writer,
                limits: IdentityLimits::default(),
            }],
            certs: vec![CertIdentity {
                subject: "robot-17.fleet".into(),
                name: "robot-17".into(),
                tenant: "a".into(),
                role: Role::Reader,
                limits: IdentityLimits::default(),
            }],
            ..Default::default()
        }
    }

    #[test]
    fn a_new_key_resolves_through_its_own_entry() {
        let (key, entry) = new_key("robot-9", "fleet", Role::Reader).unwrap();
        assert!(key.starts_with("ct_") && key.len() == 67, "{key}");
        assert!(!entry.contains(&key), "the entry holds only the hash");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys.toml");
        std::fs::write(&path, &entry).unwrap();
        let auth = Authenticator::new(&AuthSettings { keys_file: Some(path), ..Default::default() }, "d").unwrap();
        let id = auth.resolve(&headers(&[("x-api-key", &key)]), None).unwrap();
        assert_eq!((id.name.as_str(), id.tenant.as_str(), id.role), ("robot-9", "fleet", Role::Reader));
        assert_ne!(new_key("a", "b", Role::Writer).unwrap().0, new_key("a", "b", Role::Writer).unwrap().0);
        assert!("root".parse::<Role>().is_err() && "admin".parse::<Role>().unwrap() == Role::Admin);
        assert!(new_key("", "b", Role::Writer).is_err());
    }

    #[test]
    fn the_hash_is_sha256_of_the_key() {
        // The SHA-256 test vector of "abc" (FIPS 180-2).
        assert_eq!(hash_key("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn keys_resolve_by_either_header_and_bad_ones_are_refused() {
        let auth = Authenticator::new(&settings(), "default").unwrap();
        assert!(auth.required());
        let id = auth.resolve(&headers(&[("authorization", "Bearer secret-a")]), None).unwrap();
        assert_eq!((id.name.as_str(), id.tenant.as_str(), id.role), ("fleet-a", "a", Role::Writer));
        assert_eq!(auth.resolve(&headers(&[("x-api-key", "secret-a")]), None).unwrap().name, "fleet-a");
        for bad in [
            vec![("authorization", "Bearer nope")],
            vec![("authorization", "Basic c2VjcmV0LWE=")],
            vec![("authorization", "Bearer")],
            vec![("x-api-key", "")],
            vec![],
        ] {
            assert!(matches!(auth.resolve(&headers(&bad), None), Err(Error::Unauthenticated(_))), "{bad:?}");
        }
        let subjects = vec!["robot-17.fleet".to_string()];
        assert_eq!(auth.resolve(&headers(&[]), Some(&subjects)).unwrap().role, Role::Reader);
        let strangers = vec!["robot-99".to_string()];
        assert!(auth.resolve(&headers(&[]), Some(&strangers)).is_err());
    }

    #[test]
    fn without_identities_the_caller_is_anonymous_in_the_default_tenant() {
        let auth = Authenticator::new(&AuthSettings::default(), "default").unwrap();
        assert!(!auth.required());
        let id = auth.resolve(&headers(&[("authorization", "garbage")]), None).unwrap();
        assert_eq!((id.name.as_str(), id.tenant.as_str()), ("anonymous", "default"));
        let required = AuthSettings { mode: AuthMode::Required, ..Default::default() };
        assert!(Authenticator::new(&required, "default").unwrap().required());
    }

    #[test]
    fn a_bad_hash_or_limit_is_a_config_error_naming_the_key() {
        let mut s = settings();
        s.keys[0].sha256 = "abc".into();
        assert!(Authenticator::new(&s, "d").err().unwrap().to_string().contains("fleet-a"));
        let mut s = settings();
        s.keys[0].limits.max_fps = Some(0.0);
        assert!(Authenticator::new(&s, "d").err().unwrap().to_string().contains("max_fps"));
    }

    #[test]
    fn the_frame_budget_refuses_past_its_rate() {
        let id = Identity::new("n", "t", Role::Writer, &IdentityLimits { max_sessions: None, max_fps: Some(5.0) });
        let admitted = (0..20).filter(|_| id.admit_frame().is_ok()).count();
        assert_eq!(admitted, 5, "a burst gets one second's worth");
        let e = id.admit_frame().unwrap_err();
        assert_eq!(e.code_name(), "RESOURCE_EXHAUSTED");
        assert!(e.to_string().contains("max_fps"));
    }

    #[test]
    fn a_keys_file_reloads_and_a_broken_one_keeps_the_keys_in_force() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys.toml");
        let entry = |name: &str, key: &str| {
            format!("[[keys]]\nname = \"{name}\"\nsha256 = \"{}\"\ntenant = \"b\"\nrole = \"reader\"\n", hash_key(key))
        };
        std::fs::write(&path, entry("one", "k1")).unwrap();
        let auth =
            Authenticator::new(&AuthSettings { keys_file: Some(path.clone()), ..Default::default() }, "d").unwrap();
        assert!(auth.required());
        assert!(auth.resolve(&headers(&[("x-api-key", "k1")]), None).is_ok());
        std::fs::write(&path, entry("two", "k2")).unwrap();
        assert_eq!(auth.reload().unwrap(), 1);
        assert!(auth.resolve(&headers(&[("x-api-key", "k1")]), None).is_err(), "revoked");
        assert!(auth.resolve(&headers(&[("x-api-key", "k2")]), None).is_ok(), "added");
        std::fs::write(&path, "[[keys]]\nname = ").unwrap();
        assert!(auth.reload().is_err());
        assert!(auth.resolve(&headers(&[("x-api-key", "k2")]), None).is_ok(), "still in force");
    }

    #[test]
    fn a_duplicate_hash_or_subject_refuses_the_load_naming_both_entries() {
        let mut s = settings();
        s.keys.push(KeyEntry { name: "admin-b".into(), tenant: "b".into(), role: Role::Admin, ..s.keys[0].clone() });
        let e = Authenticator::new(&s, "d").err().expect("refused").to_string();
        assert!(e.contains("fleet-a") && e.contains("admin-b") && e.contains("same sha256"), "{e}");
        let mut s = settings();
        s.certs.push(CertIdentity { name: "other".into(), ..s.certs[0].clone() });
        let e = Authenticator::new(&s, "d").err().expect("refused").to_string();
        assert!(e.contains("robot-17") && e.contains("other"), "{e}");
        let mut s = settings();
        s.keys[0].tenant = "a\u{2028}b".into();
        assert!(Authenticator::new(&s, "d").err().expect("refused").to_string().contains("tenant"));
    }

    #[test]
    fn a_deleted_keys_file_is_an_error_naming_the_setting_and_the_keys_stay() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys.toml");
        std::fs::write(&path, new_key("one", "b", Role::Reader).unwrap().1).unwrap();
        let auth =
            Authenticator::new(&AuthSettings { keys_file: Some(path.clone()), ..Default::default() }, "d").unwrap();
        std::fs::remove_file(&path).unwrap();
        assert!(auth.keys_file_changed());
        let e = auth.reload().unwrap_err().to_string();
        assert!(e.contains("auth.keys_file") && e.contains("cannot be read"), "{e}");
        assert!(!auth.keys_file_changed(), "a failed reload is not tried again until the file changes");
        assert_eq!(auth.credentials.load().keys.len(), 1, "the keys in force stay");
    }

    #[test]
    fn a_reload_keeps_unchanged_identities_and_revokes_the_others() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys.toml");
        let entry = |name: &str, key: &str, role: &str| {
            format!("[[keys]]\nname = \"{name}\"\nsha256 = \"{}\"\ntenant = \"b\"\nrole = \"{role}\"\n", hash_key(key))
        };
        std::fs::write(
            &path,
            entry("kept", "k1", "reader") + &entry("gone", "k2", "reader") + &entry("demoted", "k3", "writer"),
        )
        .unwrap();
        let auth =
            Authenticator::new(&AuthSettings { keys_file: Some(path.clone()), ..Default::default() }, "d").unwrap();
        let id = |key: &str| auth.resolve(&headers(&[("x-api-key", key)]), None).unwrap();
        let (kept, gone, demoted) = (id("k1"), id("k2"), id("k3"));
        std::fs::write(&path, entry("kept", "k1", "reader") + &entry("demoted", "k3", "reader")).unwrap();
        auth.reload().unwrap();
        assert!(!kept.is_revoked() && Arc::ptr_eq(&kept, &id("k1")), "the same identity, budget and streams");
        assert!(gone.is_revoked(), "removed");
        assert!(demoted.is_revoked(), "changed: its streams were opened with the old role");
        assert_eq!(id("k3").role, Role::Reader);
    }

    #[test]
    fn keys_are_found_by_hash_among_many() {
        let keys: Vec<KeyEntry> = (0..20_000)
            .map(|i| KeyEntry {
                name: format!("k{i}"),
                sha256: hash_key(&format!("key-{i}")),
                tenant: "t".into(),
                role: Role::Reader,
                limits: IdentityLimits::default(),
            })
            .collect();
        let auth = Authenticator::new(&AuthSettings { keys, ..Default::default() }, "d").unwrap();
        assert_eq!(auth.resolve(&headers(&[("x-api-key", "key-12345")]), None).unwrap().name, "k12345");
        assert!(auth.resolve(&headers(&[("x-api-key", "key-20000")]), None).is_err());
    }

    #[test]
    fn duplicated_or_conflicting_credentials_are_refused() {
        let auth = Authenticator::new(&settings(), "default").unwrap();
        let mut two = http::HeaderMap::new();
        two.append(http::header::AUTHORIZATION, "Bearer secret-a".parse().unwrap());
        two.append(http::header::AUTHORIZATION, "Bearer secret-a".parse().unwrap());
        assert!(auth.resolve(&two, None).unwrap_err().to_string().contains("more than once"));
        let conflicting = headers(&[("authorization", "Bearer secret-a"), ("x-api-key", "other")]);
        assert!(auth.resolve(&conflicting, None).unwrap_err().to_string().contains("different keys"));
        let same = headers(&[("authorization", "Bearer secret-a"), ("x-api-key", "secret-a")]);
        assert_eq!(auth.resolve(&same, None).unwrap().name, "fleet-a");
    }
}
