//! How a node joins the bus: the launch file's `[bus]` section, which `node::cluster` reads
//! with the rest of the file and `Bus::open` turns into a Zenoh configuration.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use wire::keys;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BusConfig {
    /// Every key starts with this (see `wire::keys`).
    pub prefix: String,
    /// Endpoints to connect to, e.g. `tcp/10.0.0.5:7447`.
    pub connect: Vec<String>,
    /// `auto` (the default: `client` when `connect` names endpoints and nothing says to listen,
    /// else `peer`), `peer` (nodes connect to each other and to what `connect` names) or
    /// `client` (through a Zenoh router, `expo router`: the node listens on nothing, so no
    /// locator that means something on one host only is passed around).
    pub mode: BusMode,
    /// Endpoints to listen on; none given: nothing for a client, `tcp/127.0.0.1:0` (loopback,
    /// any free port) for a peer, or what the Zenoh file says.
    pub listen: Vec<String>,
    /// A Zenoh JSON5 configuration file (see configs/zenoh/); `connect` and `listen`, when
    /// given, replace its endpoints.
    pub zenoh_config: Option<PathBuf>,
    /// Public keys (SPKI PEM, `expo keys generate`) whose signed weights receivers take; empty:
    /// actors take unsigned weights, a camera node following the topic refuses to start.
    pub trust: Vec<PathBuf>,
}

/// How a node joins the bus.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BusMode {
    /// `client` when the node is told where to connect and not where to listen (no `listen`,
    /// no Zenoh file): joining a router across hosts, where a peer would hand its loopback
    /// endpoint around and train nothing; `peer` otherwise.
    #[default]
    Auto,
    Peer,
    Client,
}

impl BusMode {
    pub fn as_str(self) -> &'static str {
        match self {
            BusMode::Auto => "auto",
            BusMode::Peer => "peer",
            BusMode::Client => "client",
        }
    }
}

impl BusConfig {
    /// The mode this node joins in, `auto` decided (see `BusMode::Auto`).
    pub fn joins_as(&self) -> BusMode {
        match self.mode {
            BusMode::Auto if !self.connect.is_empty() && self.listen.is_empty() && self.zenoh_config.is_none() => {
                BusMode::Client
            }
            BusMode::Auto => BusMode::Peer,
            m => m,
        }
    }
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            prefix: keys::DEFAULT_PREFIX.into(),
            mode: BusMode::Auto,
            connect: Vec::new(),
            listen: Vec::new(),
            zenoh_config: None,
            trust: Vec::new(),
        }
    }
}
