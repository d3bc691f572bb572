//! The Zenoh bus: opening a session the way every node does, and the few typed operations the
//! nodes share. Everything else about a node's traffic lives in the node.
//!
//! Default session: peer mode, multicast scouting off, listening on loopback only
//! (`tcp/127.0.0.1:0`, a free port), connecting to the endpoints given. Machines join with
//! `connect` endpoints (or a `zenohd` router); a Zenoh JSON5 file replaces the defaults entirely
//! (TLS, user/password, access control live there). See README.md for examples.
//! `EXPO_ZENOH_SET="key=json5;key=json5"` sets single Zenoh options on top, in every node (e.g.
//! `transport/link/tx/threads=2`), for experiments without a config file.

pub use crate::cluster::BusConfig;
use crate::wire::{self, keys, Message};
use crate::{Error, Result};
use std::time::Duration;
use zenoh::Wait;

pub use zenoh::Session;

/// The default log filter of every binary: our info lines, Zenoh's warnings (less its note that a
/// session started before any peer answered, which is normal here).
pub const LOG_FILTER: &str = "info,zenoh=warn,zenoh::net::runtime::orchestrator=error";

fn bus_err(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> Error {
    let what = what.into();
    move |e| Error::Bus { what, msg: e.to_string() }
}

/// Listening endpoint when none is configured: loopback, a port the system picks.
pub const LOOPBACK_ANY: &str = "tcp/127.0.0.1:0";

/// A loopback endpoint on a port free right now (the OS picks it; the port is released again
/// before Zenoh binds it, so a process racing for the same port could take it first).
pub fn free_loopback_endpoint() -> Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| Error::io("127.0.0.1:0", e))?;
    let port = l.local_addr().map_err(|e| Error::io("127.0.0.1:0", e))?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// The Zenoh configuration `cfg` describes.
pub fn zenoh_config(cfg: &BusConfig) -> Result<zenoh::Config> {
    keys::check_prefix(&cfg.prefix).map_err(|m| Error::invalid("bus.prefix", m))?;
    let mut z = match &cfg.zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(bus_err(format!("reading {}", p.display())))?,
        None => {
            let mut z = zenoh::Config::default();
            z.insert_json5("mode", r#""peer""#).map_err(bus_err("mode"))?;
            z.insert_json5("scouting/multicast/enabled", "false").map_err(bus_err("scouting"))?;
            // Room for 16 batches (1 MB) per link before a put blocks: a weights broadcast then
            // fills every subscriber's link at once instead of one link after the other
            // (4 subscribers: 45 ms instead of 55 here).
            z.insert_json5("transport/link/tx/queue/size/data", "16").map_err(bus_err("tx queue"))?;
            z
        }
    };
    if let Ok(extra) = std::env::var("EXPO_ZENOH_SET") {
        for kv in extra.split(';').filter(|s| !s.is_empty()) {
            let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
            z.insert_json5(k, v).map_err(bus_err(format!("EXPO_ZENOH_SET {k}")))?;
        }
    }
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    let listen = match (&cfg.zenoh_config, cfg.listen.is_empty()) {
        (None, true) => vec![LOOPBACK_ANY.to_string()],
        _ => cfg.listen.clone(),
    };
    if !listen.is_empty() {
        z.insert_json5("listen/endpoints", &list(&listen)).map_err(bus_err(format!("listen {listen:?}")))?;
    }
    if !cfg.connect.is_empty() {
        z.insert_json5("connect/endpoints", &list(&cfg.connect))
            .map_err(bus_err(format!("connect {:?}", cfg.connect)))?;
    }
    Ok(z)
}

/// Opens a session. Connect endpoints that are not up yet are retried in the background.
pub fn open(cfg: &BusConfig) -> Result<Session> {
    let z = zenoh_config(cfg)?;
    zenoh::open(z)
        .wait()
        .map_err(bus_err(format!("opening a session (listen {:?}, connect {:?})", cfg.listen, cfg.connect)))
}

/// Encodes and puts one message on `key` (blocking when the link is congested).
pub fn put(session: &Session, key: &str, msg: &Message) -> Result<()> {
    let bytes = wire::encode(msg).map_err(|e| Error::invalid(key, e.to_string()))?;
    session
        .put(key, bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(bus_err(format!("put on {key}")))
}

/// Asks the learner's queryable for the newest weights; `None` when no learner answers within
/// `timeout`. Waits for a queryable to be known first (a session that has only just connected
/// has not heard of it yet). Replies that do not decode as weights are skipped (and logged).
pub fn latest_weights(session: &Session, prefix: &str, timeout: Duration) -> Result<Option<wire::Weights>> {
    let key = keys::weights(prefix);
    let deadline = std::time::Instant::now() + timeout;
    let querier = session.declare_querier(&key).timeout(timeout).wait().map_err(bus_err(format!("querier {key}")))?;
    while !querier.matching_status().wait().map(|m| m.matching()).unwrap_or(false) {
        if std::time::Instant::now() >= deadline {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let replies = querier.get().wait().map_err(bus_err(format!("query {key}")))?;
    let mut best: Option<wire::Weights> = None;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        match wire::decode(&sample.payload().to_bytes()) {
            Ok(Message::Weights(w)) => {
                if best.as_ref().is_none_or(|b| w.version > b.version) {
                    best = Some(w);
                }
            }
            Ok(_) => tracing::warn!("{key}: a reply that is not weights"),
            Err(e) => tracing::warn!("{key}: bad reply: {e}"),
        }
    }
    Ok(best)
}

/// Declares this node's liveliness token (`<prefix>/alive/<node>`); dropping it withdraws it.
pub fn alive(session: &Session, prefix: &str, node: &str) -> Result<zenoh::liveliness::LivelinessToken> {
    let key = keys::alive(prefix, node);
    session.liveliness().declare_token(&key).wait().map_err(bus_err(format!("liveliness {key}")))
}

/// Names of the nodes alive now.
pub fn alive_nodes(session: &Session, prefix: &str, timeout: Duration) -> Result<Vec<String>> {
    let key = keys::all_alive(prefix);
    let replies =
        session.liveliness().get(&key).timeout(timeout).wait().map_err(bus_err(format!("liveliness {key}")))?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(s) = reply.result() {
            out.push(keys::last(s.key_expr().as_str()).to_string());
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Logs and counts what a subscriber could not decode: never fatal.
pub fn decode_or_count(bytes: &[u8], key: &str, bad: &std::sync::atomic::AtomicU64) -> Option<Message> {
    match wire::decode(bytes) {
        Ok(m) => Some(m),
        Err(e) => {
            let n = bad.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            // The first few in full, then every thousandth, so garbage cannot flood the log.
            if n <= 5 || n.is_multiple_of(1000) {
                tracing::warn!("{key}: bad message #{n} ({} bytes): {e}", bytes.len());
            }
            None
        }
    }
}

/// What every node binary does first: logs to stderr (colours only on a terminal, filter from
/// `RUST_LOG`, else `LOG_FILTER`), SIGINT and SIGTERM set the flag `run` gets, and an error
/// ends the process with status 1 after one line naming it.
pub fn node_main<T>(name: &str, run: impl FnOnce(std::sync::Arc<std::sync::atomic::AtomicBool>) -> anyhow::Result<T>) {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| LOG_FILTER.into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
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
