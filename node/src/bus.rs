//! Opening Zenoh sessions the way the fleet expects: by default peer mode, explicit
//! endpoints, multicast scouting off (gossip over the explicit links still lets peers
//! mesh), one process listening on a known endpoint and the others connecting to it; or
//! Zenoh's own configuration file (clients of a router in the compose fleet), with only
//! the flags given on top of it. With an identity ([`crate::pki`]) every link is Zenoh's
//! mutual TLS: a process listens on `tls/…` only, accepts links only from certificates
//! of its run's CA, and shows its own on every link it opens.

use crate::pki::{Identity, Pem};
use std::path::{Path, PathBuf};
use zenoh::{qos::CongestionControl, Session, Wait};

/// Why the bus could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh configuration: {0}")]
    Config(String),
    #[error("cannot open the zenoh session (listen {listen:?}, connect {connect:?}): {reason}")]
    Open {
        listen: Vec<String>,
        connect: Vec<String>,
        reason: String,
    },
    #[error("zenoh: {0}")]
    Zenoh(String),
}

pub type Result<T> = std::result::Result<T, BusError>;

/// Zenoh's runtime as convoy's processes use it, unless `ZENOH_RUNTIME` says otherwise:
/// two threads, one sending (`tx`) and one for the rest (receiving, accepting, the
/// network, handed over to the application runtime). A process of the fleet handles a
/// few links and a few messages a step; Zenoh's default (six threads) spends the step's
/// CPU on waking its own threads (measured, 8 agents on 2 cores: about 340 → 410 steps/s).
/// `tx` stays apart: with it handed over too, a client of a router loses its links.
pub const RUNTIME: &str =
    "(rx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 1))";

/// Sizes Zenoh's runtime for a process of the fleet ([`RUNTIME`]) when `ZENOH_RUNTIME`
/// is unset or empty. Call it first thing in `main`, before any thread or session.
pub fn size_runtime() {
    let unset = std::env::var_os("ZENOH_RUNTIME").is_none_or(|v| v.is_empty());
    if unset {
        std::env::set_var("ZENOH_RUNTIME", RUNTIME);
    }
}

/// The link lease of convoy's sessions, ms: a peer not heard for that long is gone
/// (keep-alives every quarter of it).
pub const LEASE_MS: u64 = 1000;

/// The link lease of a local run of `cavs` CAVs, ms: [`LEASE_MS`], or 32 ms per CAV
/// when that is longer (from 32 CAVs up). With hundreds of processes on a few cores,
/// one that goes unscheduled for longer than a second at start-up (256 agents with
/// mutual TLS on 2 cores, measured) loses its links and tokens, and the run with them.
pub fn lease_for(cavs: u32) -> u64 {
    (u64::from(cavs) * 32).max(LEASE_MS)
}

/// Where a process listens and whom it connects to.
///
/// Without a configuration file: peer mode, multicast scouting off, a link lease of
/// [`LEASE_MS`], listening on an ephemeral loopback port (so that gossiping peers can
/// connect to this one directly) unless `listen` says otherwise. With one, the file is Zenoh's own and holds: only
/// what is set here on top of it (`mode`, `listen` and `connect` when not empty, and
/// `lease_ms`) overrides it.
#[derive(Debug, Clone, Default)]
pub struct BusConfig {
    /// `peer`, `client` or `router`; `None`: the file's, else peer.
    pub mode: Option<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration file handed to Zenoh as is.
    pub zenoh_config: Option<PathBuf>,
    /// Mutual TLS with this identity on every link; `None`: plain TCP.
    pub tls: Option<Identity>,
    /// The link lease, ms (over a configuration file's); `None`: the file's, else
    /// [`LEASE_MS`].
    pub lease_ms: Option<u64>,
}

/// The bus flags every convoy process takes.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BusArgs {
    /// Zenoh endpoints to connect to (over a configuration file's).
    #[arg(long, env = "CONVOY_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (over a configuration file's; without a file, an
    /// ephemeral loopback port).
    #[arg(long, env = "CONVOY_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Zenoh mode: peer, client or router (over a configuration file's; without a
    /// file, peer).
    #[arg(long, env = "CONVOY_ZENOH_MODE", value_parser = ["peer", "client", "router"])]
    pub mode: Option<String>,
    /// Zenoh configuration file (Zenoh's own JSON5), handed to Zenoh as is; the flags
    /// above override only what they set.
    #[arg(long, env = "CONVOY_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Mutual TLS on every link, with the run's certificate folder: `ca.pem` (the run's
    /// CA), `NAME.pem` and `NAME.key`, and the run's access control (`acl.json`) if the
    /// folder has it. Without it: plain TCP.
    #[arg(long, env = "CONVOY_TLS_DIR")]
    pub tls_dir: Option<PathBuf>,
    /// The certificate NAME in --tls-dir (default: the process's own name — its
    /// vehicle id, `bridge`, `memory`, `router`, `coordinator`).
    #[arg(long, env = "CONVOY_TLS_NAME", requires = "tls_dir")]
    pub tls_name: Option<String>,
    /// The link lease, ms (over a configuration file's): a process not heard for that
    /// long loses its links and its liveliness token. Default 1000 (or the file's); give
    /// every process of a run the same. A local `convoy run` gives its processes 32 ms per CAV when
    /// that is longer (hundreds of processes on a few cores can each go unscheduled for
    /// over a second).
    #[arg(long, env = "CONVOY_LEASE_MS", value_parser = clap::value_parser!(u64).range(100..=600_000))]
    pub lease_ms: Option<u64>,
}

impl BusArgs {
    /// The bus these flags give a process whose certificate is `name` unless
    /// `--tls-name` says otherwise.
    pub fn config(&self, name: &str) -> Result<BusConfig> {
        let tls = match &self.tls_dir {
            None => None,
            Some(dir) => {
                let name = self.tls_name.as_deref().unwrap_or(name);
                Some(identity(dir, name)?)
            }
        };
        Ok(BusConfig {
            mode: self.mode.clone(),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            zenoh_config: self.zenoh_config.clone(),
            tls,
            lease_ms: self.lease_ms,
        })
    }
}

/// `name`'s identity in the certificate folder `dir`, its files checked now (Zenoh
/// would only say that a link failed).
pub fn identity(dir: &Path, name: &str) -> Result<Identity> {
    let id = Identity::in_dir(dir, name).map_err(|e| BusError::Config(e.to_string()))?;
    for file in [Some(id.ca.as_path()), id.cert.file(), id.key.file()]
        .into_iter()
        .flatten()
    {
        std::fs::File::open(file).map_err(|e| {
            BusError::Config(format!("--tls-dir: cannot read {}: {e}", file.display()))
        })?;
    }
    Ok(id)
}

/// The address of a `tcp/HOST:PORT` or `tls/HOST:PORT` endpoint, resolved.
pub fn socket_addr(endpoint: &str) -> Option<std::net::SocketAddr> {
    let addr = endpoint
        .strip_prefix("tcp/")
        .or_else(|| endpoint.strip_prefix("tls/"))?;
    // Zenoh's endpoint metadata and configuration (`?…`, `#…`) are not the address.
    let addr = addr.split(['?', '#']).next()?;
    std::net::ToSocketAddrs::to_socket_addrs(addr).ok()?.next()
}

impl BusConfig {
    /// Connects to `endpoint` (as a peer listening on an ephemeral loopback port unless
    /// a configuration file says otherwise).
    pub fn connect_to(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_owned()],
            ..Self::default()
        }
    }

    /// The Zenoh configuration this describes. With an identity, every endpoint given
    /// must be `tls/…`: a plain one would open a link nobody authenticates.
    pub fn zenoh(&self) -> Result<zenoh::Config> {
        if self.tls.is_some() {
            if let Some(e) = self
                .listen
                .iter()
                .chain(&self.connect)
                .find(|e| !e.starts_with("tls/"))
            {
                return Err(BusError::Config(format!(
                    "{e}: with a certificate (--tls-dir) every endpoint is tls/HOST:PORT"
                )));
            }
        }
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| BusError::Config(format!("{key} = {value}: {e}")))
        };
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| BusError::Config(format!("{}: {e}", path.display())))?,
            None => {
                let mut c = zenoh::Config::default();
                set(&mut c, "mode", "\"peer\"".to_owned())?;
                set(&mut c, "scouting/multicast/enabled", "false".to_owned())?;
                // A process that stops answering (SIGSTOP, a frozen container, a cut
                // link) loses its links, and with them its liveliness token, within
                // LEASE_MS, not Zenoh's default 10 s.
                let lease = self.lease_ms.unwrap_or(LEASE_MS);
                set(&mut c, "transport/link/tx/lease", lease.to_string())?;
                set(&mut c, "transport/link/tx/keep_alive", "4".to_owned())?;
                // Hundreds of processes start at once: the one they connect to may
                // refuse some of them for a moment (a full accept queue), so keep
                // trying for 30 s, then fail with a clear error (a client's default
                // is one try). A listener takes that many handshakes at a time.
                set(&mut c, "connect/timeout_ms", "30000".to_owned())?;
                set(&mut c, "connect/exit_on_failure", "true".to_owned())?;
                set(
                    &mut c,
                    "connect/retry",
                    "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"
                        .to_owned(),
                )?;
                set(
                    &mut c,
                    "transport/unicast/accept_pending",
                    "2048".to_owned(),
                )?;
                set(&mut c, "transport/unicast/max_sessions", "4096".to_owned())?;
                // No message larger than the largest the protocol allows (Zenoh's
                // default is 1 GiB); each kind has its own, smaller cap on decoding.
                set(
                    &mut c,
                    "transport/link/rx/max_message_size",
                    convoy_proto::caps::ANY.to_string(),
                )?;
                if self.listen.is_empty() && self.mode.as_deref() != Some("client") {
                    let scheme = if self.tls.is_some() { "tls" } else { "tcp" };
                    set(
                        &mut c,
                        "listen/endpoints",
                        json_list(&[format!("{scheme}/127.0.0.1:0")]),
                    )?;
                }
                c
            }
        };
        if let Some(id) = &self.tls {
            set(
                &mut config,
                "transport/link/tls/root_ca_certificate",
                json_string(&id.ca.display().to_string()),
            )?;
            for (key, pem) in [
                ("listen_certificate", &id.cert),
                ("listen_private_key", &id.key),
                ("connect_certificate", &id.cert),
                ("connect_private_key", &id.key),
            ] {
                // A file by its path; PEM text held in memory as Zenoh's `…_base64`.
                let (key, value) = match pem {
                    Pem::File(file) => (key.to_owned(), file.display().to_string()),
                    Pem::Text(text) => {
                        use base64::Engine;
                        let b64 = base64::engine::general_purpose::STANDARD.encode(text);
                        (format!("{key}_base64"), b64)
                    }
                };
                config
                    .insert_json5(&format!("transport/link/tls/{key}"), &json_string(&value))
                    .map_err(|e| BusError::Config(format!("transport/link/tls/{key}: {e}")))?;
            }
            if id.acl.is_none() {
                tracing::warn!(
                    ca = %id.ca.display(),
                    "no access control beside the certificates (acl.json): every certificate of this CA may do anything on the bus"
                );
            }
            if let Some(file) = &id.acl {
                let policy = std::fs::read_to_string(file).map_err(|e| {
                    BusError::Config(format!("--tls-dir: cannot read {}: {e}", file.display()))
                })?;
                config
                    .insert_json5("access_control", &policy)
                    .map_err(|e| {
                        BusError::Config(format!("{}: not an access control: {e}", file.display()))
                    })?;
            }
            // Both ends show a certificate of the run's CA; a client checks that the
            // listener's names hold the address it dialled.
            set(
                &mut config,
                "transport/link/tls/enable_mtls",
                "true".to_owned(),
            )?;
            set(
                &mut config,
                "transport/link/tls/verify_name_on_connect",
                "true".to_owned(),
            )?;
        }
        // A lease given as a flag goes over a configuration file's (the compose fleet
        // scales its files' 1 s with the fleet).
        if let (Some(lease), Some(_)) = (self.lease_ms, &self.zenoh_config) {
            set(&mut config, "transport/link/tx/lease", lease.to_string())?;
        }
        if let Some(mode) = &self.mode {
            set(&mut config, "mode", format!("{mode:?}"))?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", json_list(&self.connect))?;
        }
        Ok(config)
    }

    /// Opens the session (and logs how long that took: the connection set-up).
    pub fn open(&self) -> Result<Session> {
        let config = self.zenoh()?;
        let started = std::time::Instant::now();
        let session = zenoh::open(config).wait().map_err(|e| BusError::Open {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            reason: e.to_string(),
        })?;
        tracing::info!(
            ms = started.elapsed().as_secs_f64() * 1e3,
            tls = self.tls.is_some(),
            access_control = self.tls.as_ref().is_some_and(|id| id.acl.is_some()),
            "zenoh session open"
        );
        Ok(session)
    }
}

/// A free TCP port on 127.0.0.1 (bound, read, released; a race with other programs is
/// possible but rare).
pub fn free_port() -> std::io::Result<u16> {
    let listener = std::net::TcpListener::bind((std::net::Ipv4Addr::LOCALHOST, 0))?;
    Ok(listener.local_addr()?.port())
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".to_owned())
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

/// A publisher for the per-step path: reliable, blocking under congestion (a dropped
/// step message would make a run non-deterministic), not batched.
pub fn step_publisher(session: &Session, key: String) -> Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(|e| BusError::Zenoh(e.to_string()))
}

/// Puts one encoded message through a step publisher.
pub fn put(publisher: &zenoh::pubsub::Publisher<'_>, bytes: Vec<u8>) -> Result<()> {
    publisher
        .put(bytes)
        .wait()
        .map_err(|e| BusError::Zenoh(format!("put on {}: {e}", publisher.key_expr())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_port_is_bindable() -> std::io::Result<()> {
        let port = free_port()?;
        assert_ne!(port, 0);
        let _listener = std::net::TcpListener::bind((std::net::Ipv4Addr::LOCALHOST, port))?;
        Ok(())
    }

    fn get(c: &zenoh::Config, key: &str) -> String {
        c.get_json(key).unwrap_or_default()
    }

    #[test]
    fn without_a_file_a_peer_listens_on_loopback_with_multicast_off() {
        let c = BusConfig::connect_to("tcp/127.0.0.1:7000").zenoh().unwrap();
        assert_eq!(get(&c, "mode"), "\"peer\"");
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false");
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/127.0.0.1:7000\"]");
        let client = BusConfig {
            mode: Some("client".into()),
            ..BusConfig::connect_to("tcp/127.0.0.1:7000")
        };
        let c = client.zenoh().unwrap();
        assert_eq!(get(&c, "mode"), "\"client\"");
        // Zenoh's default listens for routers and peers only.
        assert!(!get(&c, "listen/endpoints").contains("client"));
        assert_eq!(get(&c, "transport/link/tx/lease"), LEASE_MS.to_string());
        let longer = BusConfig {
            lease_ms: Some(8192),
            ..BusConfig::connect_to("tcp/127.0.0.1:7000")
        };
        assert_eq!(
            get(&longer.zenoh().unwrap(), "transport/link/tx/lease"),
            "8192"
        );
    }

    #[test]
    fn a_lease_flag_goes_over_a_configuration_files() {
        let file =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/client.json5");
        let from_file = BusConfig {
            zenoh_config: Some(file.clone()),
            ..BusConfig::default()
        };
        assert_eq!(
            get(&from_file.zenoh().unwrap(), "transport/link/tx/lease"),
            "1000"
        );
        let scaled = BusConfig {
            lease_ms: Some(8192),
            ..from_file
        };
        let c = scaled.zenoh().unwrap();
        assert_eq!(get(&c, "transport/link/tx/lease"), "8192");
        assert_eq!(get(&c, "mode"), "\"client\"", "the rest is the file's");
    }

    #[test]
    fn a_run_of_many_cavs_gets_a_longer_lease() {
        assert_eq!(lease_for(8), LEASE_MS);
        assert_eq!(lease_for(32), 1024);
        assert_eq!(lease_for(256), 8192);
    }

    #[test]
    fn a_file_holds_except_for_the_flags_given() {
        let dir = std::env::temp_dir().join(format!("convoy-bus-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(
            &file,
            "{ mode: 'client', connect: { endpoints: ['tcp/router:7447'] }, scouting: { multicast: { enabled: false } } }",
        )
        .unwrap();
        let only_file = BusConfig {
            zenoh_config: Some(file.clone()),
            ..BusConfig::default()
        };
        let c = only_file.zenoh().unwrap();
        assert_eq!(get(&c, "mode"), "\"client\"");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/router:7447\"]");
        let flags = BusConfig {
            mode: Some("peer".into()),
            connect: vec!["tcp/other:1".into()],
            zenoh_config: Some(file),
            ..BusConfig::default()
        };
        let c = flags.zenoh().unwrap();
        assert_eq!(get(&c, "mode"), "\"peer\"");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/other:1\"]");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
