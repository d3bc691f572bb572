//! The bus: the one crate that depends on Zenoh. `Bus` opens a session the way every node does
//! and offers the few typed operations the nodes share (publish and subscribe `wire` messages by
//! key, a newest-value queryable and its query, liveliness); `Bus::memory` offers the same on an
//! in-process `MemoryHub`, so tests drive a node's loop without sockets. `BusArgs` are the flags
//! every node takes; `node_main` the shell every node binary runs in.
//!
//! Default session: peer mode, multicast scouting off, listening on loopback only
//! (`tcp/127.0.0.1:0`, a free port), connecting to the endpoints given. Machines join with
//! `connect` endpoints (or a `zenohd` router); a Zenoh JSON5 file replaces the defaults entirely
//! (TLS, user/password, access control live there). See docs/cluster.md for examples.
//! `EXPO_ZENOH_SET="key=json5;key=json5"` sets single Zenoh options on top, in every node (e.g.
//! `transport/link/tx/threads=2`), for experiments without a config file.

pub mod chunks;
pub mod memory;
pub mod newest;
pub mod periodic;

pub use memory::MemoryHub;
pub use newest::Newest;
pub use periodic::{Every, Rate};
pub mod config;
pub use config::{BusConfig, BusMode};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{keys, Message};
use zenoh::Wait;

/// The default log filter of every binary: our info lines, Zenoh's warnings (less its note that a
/// session started before any peer answered, which is normal here).
pub const LOG_FILTER: &str = "info,zenoh=warn,zenoh::net::runtime::orchestrator=error";

/// What the bus can fail at; each says what it was doing.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A session that cannot open, a key or endpoint Zenoh refuses.
    #[error("zenoh: {what}: {msg}")]
    Bus { what: String, msg: String },
    #[error("invalid argument `{name}`: {msg}")]
    Invalid { name: String, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn invalid(name: &str, msg: impl Into<String>) -> Self {
        Error::Invalid { name: name.to_string(), msg: msg.into() }
    }
    fn io(path: &str, source: std::io::Error) -> Self {
        Error::Io { path: path.to_string(), source }
    }
}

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

/// Checks that `cfg` (its Zenoh JSON5 file included) makes a valid Zenoh configuration.
pub fn check_config(cfg: &BusConfig) -> Result<()> {
    zenoh_config(cfg).map(|_| ())
}

/// The Zenoh configuration `cfg` describes.
fn zenoh_config(cfg: &BusConfig) -> Result<zenoh::Config> {
    keys::check_prefix(&cfg.prefix).map_err(|m| Error::invalid("bus.prefix", m))?;
    let mut z = match &cfg.zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(bus_err(format!("reading {}", p.display())))?,
        None => {
            let mut z = zenoh::Config::default();
            z.insert_json5("mode", &format!("\"{}\"", cfg.joins_as().as_str())).map_err(bus_err("mode"))?;
            z.insert_json5("scouting/multicast/enabled", "false").map_err(bus_err("scouting"))?;
            // Room for 16 batches (1 MB) per link before a put blocks: a weights broadcast then
            // fills every subscriber's link at once instead of one link after the other
            // (4 subscribers: 45 ms instead of 55 here).
            z.insert_json5("transport/link/tx/queue/size/data", "16").map_err(bus_err("tx queue"))?;
            if cfg.joins_as() == BusMode::Client {
                // A node may start before its router: keep trying (as peers do) instead of
                // failing to open; a lost router is reconnected the same way.
                z.insert_json5("connect/exit_on_failure", "false").map_err(bus_err("connect"))?;
                z.insert_json5("connect/timeout_ms", "-1").map_err(bus_err("connect"))?;
            }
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
    let listen = match (&cfg.zenoh_config, cfg.listen.is_empty(), cfg.joins_as()) {
        // A client reaches everything through its router and listens on nothing.
        (_, _, BusMode::Client) => Vec::new(),
        (None, true, _) => vec![LOOPBACK_ANY.to_string()],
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

/// A publisher sending at once (no batching) and dropping under congestion.
fn declare_stream(s: &zenoh::Session, key: &str) -> Result<zenoh::pubsub::Publisher<'static>> {
    s.declare_publisher(key.to_string())
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .express(true)
        .wait()
        .map_err(bus_err(format!("declaring the publisher {key}")))
}

/// Runs a Zenoh router (Zenoh's own router mode) listening on `listen` until `stop`: the hub
/// that client-mode nodes on other hosts connect to. Multicast scouting stays off.
pub fn run_router(listen: &[String], zenoh_config: Option<&std::path::Path>, stop: &AtomicBool) -> Result<()> {
    let mut z = match zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(bus_err(format!("reading {}", p.display())))?,
        None => zenoh::Config::default(),
    };
    z.insert_json5("mode", r#""router""#).map_err(bus_err("mode"))?;
    z.insert_json5("scouting/multicast/enabled", "false").map_err(bus_err("scouting"))?;
    if !listen.is_empty() {
        let l = serde_json::to_string(listen).expect("strings serialise");
        z.insert_json5("listen/endpoints", &l).map_err(bus_err(format!("listen {listen:?}")))?;
    }
    let session = zenoh::open(z).wait().map_err(bus_err(format!("starting the router on {listen:?}")))?;
    tracing::info!("router {} listening on {listen:?}", session.zid());
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
    }
    session.close().wait().map_err(bus_err("closing the router"))?;
    Ok(())
}

/// Opens a session. Connect endpoints that are not up yet are retried in the background.
fn open(cfg: &BusConfig) -> Result<zenoh::Session> {
    let z = zenoh_config(cfg)?;
    zenoh::open(z)
        .wait()
        .map_err(bus_err(format!("opening a session (listen {:?}, connect {:?})", cfg.listen, cfg.connect)))
}

/// Asks the weights queryables for their weights: the replies, newest (run, version) first;
/// none when nobody answers within `timeout`. Waits for a queryable to be known first (a
/// session that has only just connected has not heard of it yet). Replies that do not decode as
/// weights are skipped (and logged).
fn weights_replies(session: &zenoh::Session, prefix: &str, timeout: Duration) -> Result<Vec<wire::Weights>> {
    let key = keys::weights(prefix);
    let querier = session.declare_querier(&key).timeout(timeout).wait().map_err(bus_err(format!("querier {key}")))?;
    if !wait_until(timeout, || querier.matching_status().wait().map(|m| m.matching()).unwrap_or(false)) {
        return Ok(Vec::new());
    }
    let replies = querier.get().wait().map_err(bus_err(format!("query {key}")))?;
    let mut all = WeightReplies { key: &key, replies: Vec::new() };
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            all.offer(&sample.payload().to_bytes());
        }
    }
    Ok(all.newest_first())
}

/// Polls `known` every 10 ms until it holds or `timeout` has passed; whether it held.
pub fn wait_until(timeout: Duration, mut known: impl FnMut() -> bool) -> bool {
    let deadline = std::time::Instant::now() + timeout;
    while !known() {
        if std::time::Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

/// Most replies to one weights query kept (any peer may answer; the receiver verifies each).
const MAX_WEIGHT_REPLIES: usize = 8;
/// Queries a `respond` queryable holds while its threads are busy.
pub const RESPOND_QUEUE: usize = 64;
/// Threads answering one `respond` queryable.
pub const RESPOND_WORKERS: usize = 4;
/// A query that waited this long for a thread is skipped: its asker (10 s timeouts) is gone.
pub const RESPOND_STALE: Duration = Duration::from_secs(10);

pub use memory::Responder;

/// One of a `respond` queryable's threads: takes the next query, skips it when stale, answers
/// it, and keeps going past a panic of the answer (logged with the key).
fn respond_worker(rx: &std::sync::Mutex<std::sync::mpsc::Receiver<(Instant, zenoh::query::Query)>>, f: &Responder) {
    loop {
        let next = match rx.lock() {
            Ok(r) => r.recv(),
            Err(p) => p.into_inner().recv(),
        };
        let Ok((arrived, q)) = next else { return };
        let key = q.key_expr().as_str().to_string();
        if arrived.elapsed() > RESPOND_STALE {
            tracing::warn!(
                "{key}: a query that waited {:.0} s skipped (its asker gave up)",
                arrived.elapsed().as_secs_f64()
            );
            continue;
        }
        let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&key, &payload))) {
            Ok(replies) => {
                for r in replies {
                    if let Err(e) = q.reply(q.key_expr().clone(), r).wait() {
                        tracing::warn!("answering a query on {key}: {e}");
                    }
                }
            }
            Err(p) => {
                let what =
                    p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned());
                tracing::error!(
                    "answering {key} panicked ({}); the query goes unanswered, the next is served",
                    what.unwrap_or_default()
                );
            }
        }
    }
}

/// The replies to a weights query that decode as weights; the others are logged. Unverified:
/// the receiver takes the newest one that passes its checks (a forged reply claiming a later
/// version must not hide the real one).
struct WeightReplies<'a> {
    key: &'a str,
    replies: Vec<wire::Weights>,
}

impl WeightReplies<'_> {
    fn offer(&mut self, bytes: &[u8]) {
        match wire::decode(bytes) {
            Ok(Message::Weights(w)) if self.replies.len() < MAX_WEIGHT_REPLIES => self.replies.push(w),
            Ok(Message::Weights(_)) => tracing::warn!("{}: more than {MAX_WEIGHT_REPLIES} replies", self.key),
            Ok(_) => tracing::warn!("{}: a reply that is not weights", self.key),
            Err(e) => tracing::warn!("{}: bad reply: {e}", self.key),
        }
    }

    fn newest_first(mut self) -> Vec<wire::Weights> {
        self.replies.sort_by_key(|w| std::cmp::Reverse((w.run, w.version)));
        self.replies
    }
}

/// Names of the nodes alive now.
fn alive_nodes(session: &zenoh::Session, prefix: &str, timeout: Duration) -> Result<Vec<String>> {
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

/// A connection to the bus: Zenoh, or an in-process `MemoryHub` (a clone is another handle on
/// the same session). Nodes reach the network only through this type; it never names the codec
/// (messages are `wire::Message`s).
#[derive(Clone)]
pub struct Bus {
    inner: Inner,
}

#[derive(Clone)]
enum Inner {
    Zenoh(zenoh::Session),
    Memory(Arc<MemoryHub>),
}

/// Puts on one key (keeps the declaration, so repeated puts are cheap).
pub struct Publisher {
    key: String,
    inner: PubInner,
}

enum PubInner {
    Zenoh(zenoh::pubsub::Publisher<'static>),
    Memory(Arc<MemoryHub>),
}

/// A declared subscriber, queryable or liveliness token; dropping it withdraws it.
pub struct Declared {
    _inner: DeclInner,
}

#[allow(dead_code)] // held for their drop
enum DeclInner {
    Subscriber(zenoh::pubsub::Subscriber<()>),
    Queryable(zenoh::query::Queryable<()>),
    Token(zenoh::liveliness::LivelinessToken),
    Memory(Arc<MemoryHub>, u64),
}

impl Drop for DeclInner {
    fn drop(&mut self) {
        if let DeclInner::Memory(hub, id) = self {
            hub.remove(*id);
        }
    }
}

/// The newest value behind a queryable: `set` replaces it, queries get it.
pub struct Latest {
    slot: memory::Slot,
    _decl: Declared,
}

impl Latest {
    pub fn set(&self, bytes: Arc<Vec<u8>>) {
        self.slot.put_shared(bytes);
    }
}

/// Values served a piece at a time (`chunks`): `set` makes one the newest.
pub struct Served {
    store: Arc<chunks::ChunkStore>,
    _decl: Option<Declared>,
}

impl Served {
    /// Serves `bytes` under `tag` (one key chunk, e.g. `RUN-VERSION`) as the newest value.
    pub fn set(&self, tag: &str, bytes: Arc<Vec<u8>>) {
        self.store.set(tag, bytes);
    }
}

/// How a pull asks for its pieces.
#[derive(Clone, Copy, Debug)]
pub struct Pull {
    /// Bytes per piece.
    pub piece: usize,
    /// Pieces asked for before the first has come (keeps a link busy across its round trip;
    /// bounds what a router holds for this receiver).
    pub window: usize,
    /// Longest wait for one piece.
    pub timeout: Duration,
}

impl Default for Pull {
    fn default() -> Self {
        Pull { piece: 64 * 1024, window: 4, timeout: Duration::from_secs(10) }
    }
}

/// Largest value a pull takes (a weights message is at most `wire`'s limit for weights).
pub const MAX_PULL: usize = 512 << 20;

/// Puts raw payloads with a per-sample attachment on one key (a foreign protocol's samples:
/// rmw_zenoh's). Zenoh only.
pub struct AttachedPublisher {
    key: String,
    publisher: zenoh::pubsub::Publisher<'static>,
}

impl AttachedPublisher {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn put(&self, payload: Vec<u8>, attachment: &[u8]) -> Result<()> {
        self.publisher
            .put(payload)
            .attachment(attachment.to_vec())
            .wait()
            .map_err(bus_err(format!("put on {}", self.key)))
    }

    /// Whether anyone subscribes to this key now.
    pub fn has_subscribers(&self) -> bool {
        self.publisher.matching_status().wait().map(|m| m.matching()).unwrap_or(false)
    }
}

impl Publisher {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Encodes and puts one message (blocking while the link is congested).
    pub fn put(&self, msg: &Message) -> Result<()> {
        let bytes = wire::encode(msg).map_err(|e| Error::invalid(&self.key, e.to_string()))?;
        self.put_bytes(bytes)
    }

    /// Puts an encoded message (or, in tests, any bytes).
    pub fn put_bytes(&self, bytes: impl AsRef<[u8]>) -> Result<()> {
        match &self.inner {
            PubInner::Zenoh(p) => p.put(bytes.as_ref()).wait().map_err(bus_err(format!("put on {}", self.key))),
            PubInner::Memory(hub) => {
                hub.put(&self.key, bytes.as_ref());
                Ok(())
            }
        }
    }

    /// Whether anyone subscribes to this key now.
    pub fn has_subscribers(&self) -> bool {
        match &self.inner {
            PubInner::Zenoh(p) => p.matching_status().wait().map(|m| m.matching()).unwrap_or(false),
            PubInner::Memory(hub) => hub.has_subscribers(&self.key),
        }
    }
}

impl Bus {
    /// A Zenoh session as `cfg` describes (connect endpoints not up yet are retried in the
    /// background).
    pub fn open(cfg: &BusConfig) -> Result<Bus> {
        Ok(Bus { inner: Inner::Zenoh(open(cfg)?) })
    }

    /// `open`, except that a client-mode session whose router does not answer within `within`
    /// fails (for tools a person waits on, such as `expo monitor`, instead of retrying for ever
    /// as nodes do). A JSON5 file's own connect settings are left as they are.
    pub fn open_within(cfg: &BusConfig, within: Duration) -> Result<Bus> {
        let mut z = zenoh_config(cfg)?;
        if cfg.joins_as() == BusMode::Client && cfg.zenoh_config.is_none() {
            z.insert_json5("connect/exit_on_failure", "true").map_err(bus_err("connect"))?;
            z.insert_json5("connect/timeout_ms", &within.as_millis().to_string()).map_err(bus_err("connect"))?;
        }
        let session = zenoh::open(z).wait().map_err(|e| Error::Bus {
            what: format!("reaching the router at {:?}", cfg.connect),
            msg: format!("{e} (no router answered within {:.0} s)", within.as_secs_f64()),
        })?;
        Ok(Bus { inner: Inner::Zenoh(session) })
    }

    /// A handle on an in-process network.
    pub fn memory(hub: &Arc<MemoryHub>) -> Bus {
        Bus { inner: Inner::Memory(hub.clone()) }
    }

    /// Declares a publisher on `key` (congestion control: block).
    pub fn publisher(&self, key: &str) -> Result<Publisher> {
        let inner = match &self.inner {
            Inner::Zenoh(s) => PubInner::Zenoh(
                s.declare_publisher(key.to_string())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait()
                    .map_err(bus_err(format!("declaring the publisher {key}")))?,
            ),
            Inner::Memory(hub) => PubInner::Memory(hub.clone()),
        };
        Ok(Publisher { key: key.to_string(), inner })
    }

    /// Declares a publisher for a stream where a late sample is worth nothing (camera frames):
    /// sent at once (no batching), dropped rather than waited for when the link is congested,
    /// so a slow subscriber never stalls the sender.
    pub fn stream_publisher(&self, key: &str) -> Result<Publisher> {
        let inner = match &self.inner {
            Inner::Zenoh(s) => PubInner::Zenoh(declare_stream(s, key)?),
            Inner::Memory(hub) => PubInner::Memory(hub.clone()),
        };
        Ok(Publisher { key: key.to_string(), inner })
    }

    /// A publisher of raw payloads with attachments on `key` (any key, not only this bus's
    /// prefix), streaming like `stream_publisher`. Zenoh only: foreign protocols live there.
    pub fn attached_publisher(&self, key: &str) -> Result<AttachedPublisher> {
        match &self.inner {
            Inner::Zenoh(s) => Ok(AttachedPublisher { key: key.to_string(), publisher: declare_stream(s, key)? }),
            Inner::Memory(_) => Err(Error::invalid(key, "attachments need a Zenoh bus, not the in-memory one")),
        }
    }

    /// Declares a liveliness token on any key (a foreign protocol's: rmw_zenoh's graph).
    pub fn token(&self, key: &str) -> Result<Declared> {
        let inner = match &self.inner {
            Inner::Zenoh(s) => DeclInner::Token(
                s.liveliness().declare_token(key.to_string()).wait().map_err(bus_err(format!("liveliness {key}")))?,
            ),
            Inner::Memory(hub) => DeclInner::Memory(hub.clone(), hub.token(key)),
        };
        Ok(Declared { _inner: inner })
    }

    /// This session's Zenoh id as Zenoh writes it (`None` on the in-memory bus).
    pub fn zid(&self) -> Option<String> {
        match &self.inner {
            Inner::Zenoh(s) => Some(s.zid().to_string()),
            Inner::Memory(_) => None,
        }
    }

    /// Encodes and puts one message on `key`.
    pub fn put(&self, key: &str, msg: &Message) -> Result<()> {
        let bytes = wire::encode(msg).map_err(|e| Error::invalid(key, e.to_string()))?;
        self.put_bytes(key, bytes)
    }

    /// Puts `m` (a typed metrics struct) on `key` as a `Metrics` message.
    pub fn publish_metrics(&self, key: &str, node: &str, role: &str, m: &impl serde::Serialize) -> Result<()> {
        self.put(key, &metrics_message(node, role, m)?)
    }

    /// Puts bytes on `key` as they are (an encoded message; tests put garbage with it).
    pub fn put_bytes(&self, key: &str, bytes: impl AsRef<[u8]>) -> Result<()> {
        match &self.inner {
            Inner::Zenoh(s) => s
                .put(key, bytes.as_ref())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(bus_err(format!("put on {key}"))),
            Inner::Memory(hub) => {
                hub.put(key, bytes.as_ref());
                Ok(())
            }
        }
    }

    /// Calls `f(key, payload)` for every sample on `pattern`, undecoded (for receivers that read
    /// a message in place, e.g. weights).
    pub fn subscribe_bytes(&self, pattern: &str, f: impl Fn(&str, &[u8]) + Send + Sync + 'static) -> Result<Declared> {
        let inner = match &self.inner {
            Inner::Zenoh(s) => DeclInner::Subscriber(
                s.declare_subscriber(pattern.to_string())
                    .callback(move |sample| f(sample.key_expr().as_str(), &sample.payload().to_bytes()))
                    .wait()
                    .map_err(bus_err(format!("subscribing to {pattern}")))?,
            ),
            Inner::Memory(hub) => DeclInner::Memory(hub.clone(), hub.subscribe(pattern, Arc::new(f))),
        };
        Ok(Declared { _inner: inner })
    }

    /// Calls `f(key, message)` for every sample on `pattern` that decodes and validates; the
    /// others are logged (rate-limited) and counted in `bad`, never fatal.
    pub fn subscribe(
        &self,
        pattern: &str,
        bad: Arc<AtomicU64>,
        f: impl Fn(&str, Message) + Send + Sync + 'static,
    ) -> Result<Declared> {
        self.subscribe_bytes(pattern, move |key, bytes| {
            if let Some(m) = decode_or_count(bytes, key, &bad) {
                f(key, m)
            }
        })
    }

    /// A queryable on `key` that answers with the newest value `Latest::set` was given.
    pub fn serve_latest(&self, key: &str) -> Result<Latest> {
        let slot: memory::Slot = Arc::new(Newest::default());
        let inner = match &self.inner {
            Inner::Zenoh(s) => {
                let slot2 = slot.clone();
                DeclInner::Queryable(
                    s.declare_queryable(key.to_string())
                        .callback(move |q| {
                            let v = slot2.get();
                            if let Some(bytes) = v {
                                if let Err(e) = q.reply(q.key_expr().clone(), bytes.as_slice()).wait() {
                                    tracing::warn!("answering a query on {}: {e}", q.key_expr());
                                }
                            }
                        })
                        .wait()
                        .map_err(bus_err(format!("declaring the queryable {key}")))?,
                )
            }
            Inner::Memory(hub) => DeclInner::Memory(hub.clone(), hub.serve(key, slot.clone())),
        };
        Ok(Latest { slot, _decl: Declared { _inner: inner } })
    }

    /// Serves the last `keep` values set on the returned handle under `key`, for receivers that
    /// pull them a piece at a time (`pull_head`, `pull`) instead of subscribing. Zenoh only: on
    /// the in-memory bus nobody can pull (the handle still takes values).
    pub fn serve_pieces(&self, key: &str, keep: usize) -> Result<Served> {
        let store = Arc::new(chunks::ChunkStore::new(keep));
        let decl = match &self.inner {
            Inner::Zenoh(s) => {
                let (st, base) = (store.clone(), format!("{key}/"));
                let q = s
                    .declare_queryable(format!("{key}/**"))
                    .callback(move |q| {
                        let k = q.key_expr().as_str();
                        let answer = match k.strip_prefix(&base).and_then(chunks::parse_ask) {
                            Some(chunks::Ask::Head) => st.head().map(|(t, n)| chunks::head_reply(&t, n).into_bytes()),
                            Some(chunks::Ask::Piece { tag, offset, len }) => st.piece(tag, offset, len),
                            None => None,
                        };
                        // No answer (an unknown or dropped tag, a malformed ask): the query ends
                        // without a reply, which the puller reads as "gone".
                        if let Some(bytes) = answer {
                            if let Err(e) = q.reply(q.key_expr().clone(), bytes).wait() {
                                tracing::warn!("answering {k}: {e}");
                            }
                        }
                    })
                    .wait()
                    .map_err(bus_err(format!("declaring the queryable {key}/**")))?;
                Some(Declared { _inner: DeclInner::Queryable(q) })
            }
            Inner::Memory(_) => None,
        };
        Ok(Served { store, _decl: decl })
    }

    /// A queryable on `pattern` that answers each query by `f(key, payload)`: the replies, none
    /// to end the query unanswered (requests: a robot's uploads to the dataset store). The
    /// payload is whatever the asker sent: `f` trusts none of it. `respond_with` with no busy
    /// answer.
    pub fn respond(
        &self,
        pattern: &str,
        f: impl Fn(&str, &[u8]) -> Vec<Vec<u8>> + Send + Sync + 'static,
    ) -> Result<Declared> {
        self.respond_with(pattern, None, f)
    }

    /// `respond` with a pool: on Zenoh, `RESPOND_WORKERS` threads of their own answer the
    /// queries (they may read and write files: Zenoh's own threads, which carry every other
    /// message of the session, never wait for them), so one slow request does not hold the
    /// others up. At most `RESPOND_QUEUE` queries wait; one more is answered at once by
    /// `busy(key, payload)` (a cheap "try again", the asker's to read) or, with none, left
    /// unanswered; either is counted in the log. A query that waited longer than
    /// `RESPOND_STALE` (its asker has given up) is skipped. A panic in `f` is logged with the
    /// query's key and the worker goes on with the next query.
    pub fn respond_with(
        &self,
        pattern: &str,
        busy: Option<Responder>,
        f: impl Fn(&str, &[u8]) -> Vec<Vec<u8>> + Send + Sync + 'static,
    ) -> Result<Declared> {
        let f: Responder = Arc::new(f);
        let inner = match &self.inner {
            Inner::Zenoh(s) => {
                let (tx, rx) = std::sync::mpsc::sync_channel::<(Instant, zenoh::query::Query)>(RESPOND_QUEUE);
                let rx = Arc::new(std::sync::Mutex::new(rx));
                for i in 0..RESPOND_WORKERS {
                    let (rx, f) = (rx.clone(), f.clone());
                    // Each ends when the queryable goes (its callback, and so the sender, dropped).
                    std::thread::Builder::new()
                        .name(format!("respond-{i}"))
                        .spawn(move || respond_worker(&rx, &f))
                        .map_err(|e| Error::invalid(pattern, format!("starting its responder threads: {e}")))?;
                }
                let name = pattern.to_string();
                let full = std::sync::Mutex::new(Every::secs(10.0));
                let turned = std::sync::atomic::AtomicU64::new(0);
                DeclInner::Queryable(
                    s.declare_queryable(pattern.to_string())
                        .callback(move |q| {
                            if let Err(std::sync::mpsc::TrySendError::Full((_, q))) = tx.try_send((Instant::now(), q)) {
                                let n = turned.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                                if let Some(b) = &busy {
                                    let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                                    for r in b(q.key_expr().as_str(), &payload) {
                                        let _ = q.reply(q.key_expr().clone(), r).wait();
                                    }
                                }
                                if full.lock().ok().is_some_and(|mut e| e.due().is_some()) {
                                    tracing::warn!(
                                        "{name}: {RESPOND_QUEUE} queries waiting; {} turned away ({n} so far, {})",
                                        q.key_expr(),
                                        if busy.is_some() { "told to try again" } else { "unanswered" }
                                    );
                                }
                            }
                        })
                        .wait()
                        .map_err(bus_err(format!("declaring the queryable {pattern}")))?,
                )
            }
            Inner::Memory(hub) => DeclInner::Memory(hub.clone(), hub.respond(pattern, f)),
        };
        Ok(Declared { _inner: inner })
    }

    /// Asks `key` with `payload` and waits up to `timeout` for the answers (`respond`): every
    /// reply that came, none when nobody answered in time. Unverified: any peer may answer.
    pub fn request(&self, key: &str, payload: &[u8], timeout: Duration) -> Result<Vec<Vec<u8>>> {
        match &self.inner {
            Inner::Zenoh(s) => {
                let replies = s
                    .get(key)
                    .payload(payload.to_vec())
                    // Every reply: a list answers with one per entry, all on the same key, which
                    // the default consolidation would fold into the newest.
                    .consolidation(zenoh::query::ConsolidationMode::None)
                    .timeout(timeout)
                    .wait()
                    .map_err(bus_err(format!("query {key}")))?;
                let mut out = Vec::new();
                while let Ok(reply) = replies.recv() {
                    if let Ok(sample) = reply.result() {
                        out.push(sample.payload().to_bytes().into_owned());
                    }
                }
                Ok(out)
            }
            Inner::Memory(hub) => Ok(hub.request(key, payload)),
        }
    }

    /// The tag and length of the newest value served on `key` (`serve_pieces`); none when no
    /// server answers within `timeout` or it has no value yet. Unverified: any peer may answer.
    pub fn pull_head(&self, key: &str, timeout: Duration) -> Result<Option<(String, usize)>> {
        let Inner::Zenoh(s) = &self.inner else {
            return Err(Error::invalid(key, "pulling needs a Zenoh bus, not the in-memory one"));
        };
        let sel = format!("{key}/head");
        let replies = s.get(&sel).timeout(timeout).wait().map_err(bus_err(format!("query {sel}")))?;
        let mut head = None;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                let text = sample.payload().to_bytes();
                match std::str::from_utf8(&text).ok().and_then(chunks::parse_head_reply) {
                    Some((tag, n)) if n <= MAX_PULL => head = head.or(Some((tag, n))),
                    _ => tracing::warn!("{sel}: a reply that is no head ({} bytes)", text.len()),
                }
            }
        }
        Ok(head)
    }

    /// Pulls the `total` bytes served under `tag` on `key`, `p.window` pieces in flight at most.
    /// Fails, naming the piece, when one does not come whole within `p.timeout` (the value is
    /// no longer kept, the server or the link is gone).
    pub fn pull(&self, key: &str, tag: &str, total: usize, p: Pull) -> Result<Vec<u8>> {
        let Inner::Zenoh(s) = &self.inner else {
            return Err(Error::invalid(key, "pulling needs a Zenoh bus, not the in-memory one"));
        };
        if total > MAX_PULL {
            return Err(Error::invalid(key, format!("{total} bytes is more than a pull takes ({MAX_PULL})")));
        }
        let mut out = Vec::with_capacity(total);
        let mut plan = chunks::plan(total, p.piece);
        let mut inflight = std::collections::VecDeque::new();
        loop {
            while inflight.len() < p.window.max(1) {
                let Some((offset, len)) = plan.next() else { break };
                let sel = format!("{key}/{tag}/{offset}/{len}");
                let r = s.get(&sel).timeout(p.timeout).wait().map_err(bus_err(format!("query {sel}")))?;
                inflight.push_back((offset, len, r));
            }
            let Some((offset, len, replies)) = inflight.pop_front() else { break };
            let mut piece = None;
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result() {
                    let b = sample.payload().to_bytes();
                    if b.len() == len && piece.is_none() {
                        piece = Some(b.into_owned());
                    }
                }
            }
            let piece = piece.ok_or_else(|| {
                Error::invalid(key, format!("{tag}: bytes {offset}..{} did not come (gone, or no link)", offset + len))
            })?;
            out.extend_from_slice(&piece);
        }
        Ok(out)
    }

    /// The current weights, for a node that joins after the last broadcast: asks
    /// (`weights_replies`) and offers the replies, newest first, to `take` until it takes one
    /// (returns true; it does its own checks, since any peer may answer). Logs `none` when
    /// nobody answers and a failed query as a warning: either way the node goes on without.
    pub fn first_weights(
        &self,
        prefix: &str,
        timeout: Duration,
        none: &str,
        mut take: impl FnMut(&wire::Weights) -> bool,
    ) -> bool {
        match self.weights_replies(prefix, timeout) {
            Ok(replies) if replies.is_empty() => {
                tracing::info!("{none}");
                false
            }
            Ok(replies) => replies.iter().any(&mut take),
            Err(e) => {
                tracing::warn!("asking for the current weights: {e}");
                false
            }
        }
    }

    /// Asks the weights queryables for their weights: the replies (unverified: any peer may
    /// answer), newest (run, version) first; none when nobody answers within `timeout`. Waits
    /// for a queryable to be known first (a session that has only just connected has not heard
    /// of it yet). Replies that do not decode as weights are skipped.
    pub fn weights_replies(&self, prefix: &str, timeout: Duration) -> Result<Vec<wire::Weights>> {
        match &self.inner {
            Inner::Zenoh(s) => weights_replies(s, prefix, timeout),
            Inner::Memory(hub) => {
                let key = keys::weights(prefix);
                if !wait_until(timeout, || hub.has_queryable(&key)) {
                    return Ok(Vec::new());
                }
                let mut all = WeightReplies { key: &key, replies: Vec::new() };
                for bytes in hub.query(&key) {
                    all.offer(&bytes);
                }
                Ok(all.newest_first())
            }
        }
    }

    /// Declares this node's liveliness token (`<prefix>/alive/<node>`); dropping it withdraws it.
    pub fn alive(&self, prefix: &str, node: &str) -> Result<Declared> {
        let key = keys::alive(prefix, node);
        let inner = match &self.inner {
            Inner::Zenoh(s) => DeclInner::Token(
                s.liveliness().declare_token(&key).wait().map_err(bus_err(format!("liveliness {key}")))?,
            ),
            Inner::Memory(hub) => DeclInner::Memory(hub.clone(), hub.token(&key)),
        };
        Ok(Declared { _inner: inner })
    }

    /// Names of the nodes alive now.
    pub fn alive_nodes(&self, prefix: &str, timeout: Duration) -> Result<Vec<String>> {
        match &self.inner {
            Inner::Zenoh(s) => alive_nodes(s, prefix, timeout),
            Inner::Memory(hub) => {
                let mut v: Vec<String> =
                    hub.tokens(&keys::all_alive(prefix)).iter().map(|k| keys::last(k).to_string()).collect();
                v.sort();
                v.dedup();
                Ok(v)
            }
        }
    }
}

/// Counts of bad messages, shared between a subscriber's callback and the node.
pub fn counter() -> Arc<AtomicU64> {
    Arc::new(AtomicU64::new(0))
}

/// The value of a counter.
pub fn count(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

/// A metrics message from a typed struct (`#[derive(Serialize)]`): every number field (a bool
/// as 0 or 1) under its name; absent options and non-finite values are left out.
pub fn metrics_message(node: &str, role: &str, m: &impl serde::Serialize) -> Result<Message> {
    let v = serde_json::to_value(m).map_err(|e| Error::invalid("metrics", e.to_string()))?;
    let serde_json::Value::Object(fields) = v else {
        return Err(Error::invalid("metrics", "not a struct of named fields"));
    };
    let values = fields
        .into_iter()
        .filter_map(|(k, v)| {
            let x = match v {
                serde_json::Value::Number(n) => n.as_f64()?,
                serde_json::Value::Bool(b) => b as u8 as f64,
                _ => return None,
            };
            x.is_finite().then_some((k, x))
        })
        .collect();
    Ok(Message::Metrics(wire::Metrics { node: node.to_string(), role: role.to_string(), values }))
}
