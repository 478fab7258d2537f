//! The options of each backend, compiled whichever backends are: a program can parse its
//! command line and then learn from [`crate::open`] that a backend is missing.

use std::path::PathBuf;

/// Options of the iceoryx2 backend.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IceoryxOptions {
    /// Largest number of agents of a run; sizes the services of the topics every agent reads
    /// ([`crate::Audience::Every`]). All processes of a run must use the same value.
    pub max_agents: usize,
    /// Node name (shows in iceoryx2 tooling); default `coloc-<pid>`.
    pub node_name: Option<String>,
}

impl IceoryxOptions {
    /// Options for a run of up to `max_agents` agents.
    pub fn new(max_agents: usize) -> Self {
        Self {
            max_agents,
            node_name: None,
        }
    }
}

/// How a zenoh session takes part in a site (zenoh's `mode`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Listens and links to other peers directly (gossip makes a mesh).
    #[default]
    Peer,
    /// Opens no listener: every message goes through the routers it connects to.
    Client,
    /// Listens for clients and peers and forwards between them (a site's hub).
    Router,
}

impl ZenohMode {
    /// zenoh's name for it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

impl std::str::FromStr for ZenohMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [Self::Peer, Self::Client, Self::Router]
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| format!("unknown zenoh mode `{s}` (expected peer, client or router)"))
    }
}

/// Options of the zenoh backend.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ZenohOptions {
    /// The session's mode; `None`: the config file's, else peer.
    pub mode: Option<ZenohMode>,
    /// Multicast scouting (discovery on the local network); off unless asked for, here or in
    /// the config file.
    pub multicast_scouting: bool,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`; empty = `tcp/127.0.0.1:0` (an
    /// ephemeral loopback port) unless the config file sets `listen/endpoints` or the session
    /// is a client (which listens on nothing).
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// A zenoh JSON5 config file (field use: TLS, other interfaces, multicast...).
    pub config_file: Option<PathBuf>,
}

impl ZenohOptions {
    /// Listen on `listen`, connect to `connect`, no config file.
    pub fn endpoints(listen: &[&str], connect: &[&str]) -> Self {
        Self {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }
}

/// `tcp/127.0.0.1:PORT`.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}
