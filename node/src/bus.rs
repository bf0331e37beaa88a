//! Opening Zenoh sessions the way the fleet expects: peer mode, explicit endpoints,
//! multicast scouting off (gossip over the explicit links still lets peers mesh).
//! One process listens on a known endpoint and the others connect to it.

use std::path::PathBuf;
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

/// Where a process listens and whom it connects to.
#[derive(Debug, Clone, Default)]
pub struct BusConfig {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`. Empty: an ephemeral loopback
    /// port, so that gossiping peers can still connect to this one directly.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration file handed to Zenoh as is; the endpoints above and
    /// multicast scouting (off) are set on top of it.
    pub zenoh_config: Option<PathBuf>,
}

impl BusConfig {
    /// Connects to `endpoint`, listening on an ephemeral loopback port.
    pub fn connect_to(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_owned()],
            ..Self::default()
        }
    }

    fn zenoh(&self) -> Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| BusError::Config(format!("{}: {e}", path.display())))?,
            None => zenoh::Config::default(),
        };
        let listen = if self.listen.is_empty() {
            vec!["tcp/127.0.0.1:0".to_owned()]
        } else {
            self.listen.clone()
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| BusError::Config(format!("{key} = {value}: {e}")))
        };
        set(&mut config, "mode", "\"peer\"".to_owned())?;
        set(
            &mut config,
            "scouting/multicast/enabled",
            "false".to_owned(),
        )?;
        set(&mut config, "listen/endpoints", json_list(&listen))?;
        set(&mut config, "connect/endpoints", json_list(&self.connect))?;
        Ok(config)
    }

    /// Opens the session.
    pub fn open(&self) -> Result<Session> {
        let config = self.zenoh()?;
        zenoh::open(config).wait().map_err(|e| BusError::Open {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            reason: e.to_string(),
        })
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".to_owned())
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
