//! What every node process shares above the transport: the launch file (`cluster`: the bus,
//! the training, the learner, the actors and the camera in one TOML file, merged with a node's
//! own flags by `BusArgs`), and `node_main`, what each node binary runs first. Apart from
//! `bus` so that the transport builds without OpenCV or libtorch (the launch file's sections
//! are checked against the environment's and the controllers' types).

pub mod cluster;
pub mod error;

pub use bus::{BusConfig, BusMode};
pub use cluster::ClusterConfig;
pub use error::{Error, Result};

use std::path::PathBuf;
use wire::keys;

/// Every binary's log: to standard error, filtered by `RUST_LOG` (else `bus::LOG_FILTER`), coloured
/// only on a terminal so a log redirected to a file stays plain text.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| bus::LOG_FILTER.into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// What every node binary does first: logs to stderr (colours only on a terminal, filter from
/// `RUST_LOG`, else `bus::LOG_FILTER`; `init_logging`), SIGINT and SIGTERM set the flag `run` gets, and an error
/// ends the process with status 1 after one line naming it.
pub fn node_main<T>(name: &str, run: impl FnOnce(std::sync::Arc<std::sync::atomic::AtomicBool>) -> anyhow::Result<T>) {
    init_logging();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    let res = ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::Relaxed))
        .map_err(|e| anyhow::anyhow!("installing the SIGINT/SIGTERM handler: {e}"))
        .and_then(|()| run(stop));
    if let Err(e) = res {
        eprintln!("{name}: error: {e:#}");
        std::process::exit(1);
    }
}

/// The bus flags every node takes (flattened into each binary's arguments).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct BusArgs {
    /// A launch file (TOML, see configs/demo.toml): its [bus] section, and this node's own.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh endpoints to connect to, e.g. `tcp/198.18.0.1:7447` (repeatable; replaces the
    /// launch file's `bus.connect`).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Endpoints to listen on (repeatable; default: none for a client, else `tcp/127.0.0.1:0`,
    /// loopback on a free port; one given makes an `auto` node a peer).
    #[arg(long)]
    pub listen: Vec<String>,
    /// `client`: join through a Zenoh router (`expo router`) named by --connect, listening on
    /// nothing; `peer`; `auto` (the default): client when given --connect and nothing to
    /// listen on, else peer (replaces the launch file's `bus.mode`).
    #[arg(long, value_enum)]
    pub mode: Option<BusMode>,
    /// A Zenoh JSON5 configuration (TLS, user/password, access control: see configs/zenoh/);
    /// `--connect`/`--listen` replace its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Every key starts with this (default: the launch file's `bus.prefix`, else `expo`).
    #[arg(long)]
    pub prefix: Option<String>,
    /// This node's name, one key chunk of [A-Za-z0-9-_.] (default: the node's kind, e.g.
    /// `learner`, `camera`).
    #[arg(long)]
    pub name: Option<String>,
    /// A public key (SPKI PEM, from `expo keys generate`) whose signed weights this node takes
    /// (repeatable; added to the launch file's `bus.trust`).
    #[arg(long, value_name = "FILE.pub")]
    pub trust: Vec<PathBuf>,
}

impl BusArgs {
    /// The launch file (or the defaults) with these flags on top, checked.
    pub fn cluster(&self) -> Result<ClusterConfig> {
        let mut c =
            ClusterConfig::for_node(self.config.as_deref(), &self.connect, &self.listen, self.zenoh_config.as_deref())?;
        if let Some(p) = &self.prefix {
            keys::check_prefix(p).map_err(|m| Error::invalid("--prefix", m))?;
            c.bus.prefix = p.clone();
        }
        if let Some(m) = self.mode {
            c.bus.mode = m;
            if m == BusMode::Client && c.bus.connect.is_empty() && c.bus.zenoh_config.is_none() {
                return Err(Error::invalid("--mode", "client mode: give the router's endpoint with --connect"));
            }
        }
        c.bus.trust.extend(self.trust.iter().cloned());
        Ok(c)
    }

    /// `--name`, or `default`; checked as a key chunk.
    pub fn name_or(&self, default: &str) -> Result<String> {
        let n = self.name.clone().unwrap_or_else(|| default.to_string());
        wire::check_name(&n).map_err(|m| Error::invalid("--name", m))?;
        Ok(n)
    }
}
