//! `expo monitor`: every node seen through liveliness and metrics, as a live table or (with
//! `--once --json`) one snapshot object for scripts. Cameras show their frame rate and, under
//! `drops`, frames skipped / incomplete. Under `data`: a dataset store's sequences and size,
//! an actor's share of episodes on new sequences (and how many it took in), a robot's
//! sequences uploaded / waiting in its spool; below the table, the newest sequence the store
//! announced.

use anyhow::Context;
use bus::{Bus, BusConfig, Declared};
use clap::Args;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{self, keys, Message};

/// How long a snapshot waits for liveliness replies.
const ALIVE_TIMEOUT: Duration = Duration::from_millis(500);

#[derive(Args, Debug, Clone)]
pub struct MonitorArgs {
    /// Zenoh endpoint(s) of the cluster (the launcher prints its own; default the demo's).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    #[arg(long, default_value = keys::DEFAULT_PREFIX)]
    pub prefix: String,
    /// Print one snapshot and exit.
    #[arg(long)]
    pub once: bool,
    /// With --once: a JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// A Zenoh JSON5 configuration instead of the defaults (see configs/zenoh/).
    #[arg(long)]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// `client`: through a Zenoh router (`expo router`) named by --connect; `peer`: as one of
    /// the cluster's peers; `auto`: client unless --zenoh-config says otherwise.
    #[arg(long, value_enum, default_value = "auto")]
    pub mode: bus::BusMode,
    /// Also serve every node's figures on http://ADDR/metrics for Prometheus to scrape
    /// (OpenMetrics when asked for, else Prometheus text), e.g. `0.0.0.0:9464`.
    #[arg(long)]
    pub serve: Option<std::net::SocketAddr>,
    /// Seconds to listen before a snapshot (metrics come about once a second).
    #[arg(long, default_value_t = 2.5)]
    pub wait: f64,
}

pub use crate::snapshot::{NodeView, Snapshot};

type Seen = Arc<Mutex<BTreeMap<String, (Instant, wire::Metrics)>>>;

/// How long `expo monitor --once` in client mode waits for its router before it says so and
/// stops (a live monitor keeps trying, as nodes do, and so follows a router that restarts).
pub const ROUTER_WAIT: Duration = Duration::from_secs(10);

/// Watches the bus; `snapshot` reads what it has seen.
pub struct Monitor {
    bus: Bus,
    prefix: String,
    seen: Seen,
    newest: Arc<Mutex<Option<wire::DatasetEntry>>>,
    _sub: Declared,
    _dataset: Declared,
}

impl Monitor {
    pub fn new(connect: &[String], prefix: &str) -> anyhow::Result<Self> {
        Self::with_config(BusConfig { prefix: prefix.to_string(), connect: connect.to_vec(), ..BusConfig::default() })
    }

    pub fn with_config(cfg: BusConfig) -> anyhow::Result<Self> {
        Self::on(Bus::open(&cfg)?, &cfg.prefix)
    }

    /// A monitor on an open bus (Zenoh, or a `MemoryHub`).
    pub fn on(bus: Bus, prefix: &str) -> anyhow::Result<Self> {
        let seen: Seen = Arc::new(Mutex::new(BTreeMap::new()));
        let s2 = seen.clone();
        let sub = bus.subscribe(&keys::all_metrics(prefix), bus::counter(), move |_, m| {
            if let Message::Metrics(m) = m {
                if let Ok(mut g) = s2.lock() {
                    g.insert(m.node.clone(), (Instant::now(), m));
                }
            }
        })?;
        let newest: Arc<Mutex<Option<wire::DatasetEntry>>> = Arc::default();
        let n2 = newest.clone();
        let dataset = bus.subscribe(&keys::all_dataset_new(prefix), bus::counter(), move |_, m| {
            if let (Message::Dataset(e), Ok(mut g)) = (m, n2.lock()) {
                if g.as_ref().is_none_or(|o| o.stored_unix_ms <= e.stored_unix_ms) {
                    *g = Some(e);
                }
            }
        })?;
        Ok(Monitor { bus, prefix: prefix.to_string(), seen, newest, _sub: sub, _dataset: dataset })
    }

    pub fn snapshot(&self) -> anyhow::Result<Snapshot> {
        let alive = self.bus.alive_nodes(&self.prefix, ALIVE_TIMEOUT)?;
        let seen = self.seen.lock().map_err(|_| anyhow::anyhow!("monitor lock"))?;
        let mut names: Vec<String> = alive.iter().cloned().chain(seen.keys().cloned()).collect();
        names.sort();
        names.dedup();
        let nodes = names
            .into_iter()
            .map(|n| {
                let m = seen.get(&n);
                NodeView {
                    role: m.map(|(_, m)| m.role.clone()).unwrap_or_else(|| "?".into()),
                    alive: alive.contains(&n),
                    age_s: m.map(|(t, _)| t.elapsed().as_secs_f64()),
                    values: m.map(|(_, m)| m.values.clone()).unwrap_or_default(),
                    name: n,
                }
            })
            .collect();
        let newest_sequence = self.newest.lock().ok().and_then(|g| g.clone());
        Ok(Snapshot { prefix: self.prefix.clone(), nodes, newest_sequence })
    }
}

fn fmt(v: Option<&f64>, digits: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.digits$}"))
}

/// The snapshot as a table.
pub fn table(s: &Snapshot) -> String {
    let mut out = format!(
        "{:<12} {:<8} {:<5} {:>10} {:>9} {:>8} {:>7} {:>8} {:>8} {:>14}\n",
        "node", "role", "alive", "rate", "return", "version", "lag", "drops", "replay", "data"
    );
    for n in &s.nodes {
        let v = &n.values;
        let (rate, version) = match n.role.as_str() {
            "learner" => (v.get("updates_per_s").map(|x| format!("{x:.2} upd/s")), v.get("version")),
            "actor" => (v.get("steps_per_s").map(|x| format!("{x:.0} st/s")), v.get("policy_version")),
            _ => (v.get("fps").map(|x| format!("{x:.0} fps")), v.get("policy_version")),
        };
        let lag = if n.role == "learner" {
            let lags: Vec<f64> = v.iter().filter(|(k, _)| k.starts_with("lag.")).map(|(_, x)| *x).collect();
            (!lags.is_empty()).then(|| lags.iter().sum::<f64>() / lags.len() as f64)
        } else {
            None
        };
        // Cameras: frames skipped (the loop was busy) / incomplete (packets lost).
        let drops = match n.role.as_str() {
            "camera" => match (v.get("skipped"), v.get("incomplete")) {
                (Some(s), Some(i)) => format!("{s:.0}/{i:.0}"),
                _ => "-".into(),
            },
            _ => fmt(v.get("dropped").or(v.get("orphans")), 0),
        };
        let data = match n.role.as_str() {
            "store" => match (v.get("dataset_sequences"), v.get("dataset_bytes")) {
                (Some(s), Some(b)) => format!("{s:.0} seq {:.0} MB", b / 1e6),
                _ => "-".into(),
            },
            "actor" => match (v.get("new_sequences"), v.get("new_data_share")) {
                (Some(s), Some(f)) if *s > 0.0 => format!("{:.0}% new of {s:.0}", 100.0 * f),
                _ => "-".into(),
            },
            "camera"
                if v.get("spool_bytes").is_some_and(|b| *b > 0.0)
                    || v.get("upload_sequences").is_some_and(|u| *u > 0.0) =>
            {
                format!(
                    "up {} spool {:.0} MB",
                    fmt(v.get("upload_sequences"), 0),
                    v.get("spool_bytes").copied().unwrap_or(0.0) / 1e6
                )
            }
            _ => "-".into(),
        };
        out.push_str(&format!(
            "{:<12} {:<8} {:<5} {:>10} {:>9} {:>8} {:>7} {:>8} {:>8} {:>14}\n",
            n.name,
            n.role,
            if n.alive { "yes" } else { "no" },
            rate.unwrap_or_else(|| "-".into()),
            fmt(v.get("mean_return"), 2),
            fmt(version, 0),
            fmt(lag.as_ref(), 1),
            drops,
            v.get("replay_fill").map_or("-".into(), |f| format!("{:.0}%", 100.0 * f)),
            data,
        ));
    }
    if let Some(e) = &s.newest_sequence {
        let age = (collect::unix_ms().saturating_sub(e.stored_unix_ms)) as f64 / 1e3;
        out.push_str(&format!(
            "newest sequence: {} from {} ({} brackets, policy {}), stored {age:.0} s ago by {}\n",
            e.sequence,
            e.robot,
            e.brackets,
            e.policy_version.map_or("none".into(), |v| format!("v{v}")),
            e.store
        ));
    }
    out
}

/// Answers `GET /metrics` on `listener` with a fresh snapshot, until `stop`: OpenMetrics to a
/// scraper whose `Accept` asks for it (Prometheus does), else the Prometheus text format
/// (`metrics_page`).
pub fn serve(listener: std::net::TcpListener, m: Arc<Monitor>, stop: Arc<std::sync::atomic::AtomicBool>) {
    use std::io::{BufRead, Write};
    let _ = listener.set_nonblocking(true);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let stream = match listener.accept() {
            Ok((s, _)) => s,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(e) => {
                tracing::warn!("metrics server: {e}");
                continue;
            }
        };
        let _ = stream.set_nonblocking(false);
        let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
        let mut reader = std::io::BufReader::new(&stream);
        let mut line = String::new();
        if reader.read_line(&mut line).is_err() {
            continue;
        }
        // The rest of the request head: only `Accept` matters.
        let (mut h, mut openmetrics) = (String::new(), false);
        while reader.read_line(&mut h).is_ok_and(|n| n > 2) {
            let l = h.to_ascii_lowercase();
            openmetrics |= l.starts_with("accept:") && l.contains("application/openmetrics-text");
            h.clear();
        }
        let (status, kind, body) = if line.starts_with("GET /metrics ") {
            let page = m.snapshot().and_then(|s| match openmetrics {
                true => crate::metrics_page::openmetrics(&s),
                false => Ok(crate::metrics_page::text(&s)),
            });
            match (page, openmetrics) {
                (Ok(b), true) => ("200 OK", "application/openmetrics-text; version=1.0.0; charset=utf-8", b),
                (Ok(b), false) => ("200 OK", "text/plain; version=0.0.4; charset=utf-8", b),
                (Err(e), _) => ("500 Internal Server Error", "text/plain", format!("{e:#}\n")),
            }
        } else {
            ("404 Not Found", "text/plain", "expo monitor serves /metrics\n".to_string())
        };
        let mut w = &stream;
        let _ = write!(
            w,
            "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
    }
}

pub fn run(a: MonitorArgs) -> anyhow::Result<()> {
    let cfg = BusConfig {
        prefix: a.prefix.clone(),
        mode: a.mode,
        connect: a.connect.clone(),
        zenoh_config: a.zenoh_config.clone(),
        ..BusConfig::default()
    };
    let m = match a.once {
        true => Monitor::on(Bus::open_within(&cfg, ROUTER_WAIT)?, &cfg.prefix)?,
        false => Monitor::with_config(cfg)?,
    };
    let m = Arc::new(m);
    if let Some(addr) = a.serve {
        let l = std::net::TcpListener::bind(addr).with_context(|| format!("--serve {addr}"))?;
        eprintln!("expo: metrics for Prometheus on http://{addr}/metrics");
        let (m2, stop) = (m.clone(), Arc::new(std::sync::atomic::AtomicBool::new(false)));
        std::thread::Builder::new().name("metrics-http".into()).spawn(move || serve(l, m2, stop))?;
    }
    if a.once {
        let wait = if a.wait.is_finite() { a.wait.clamp(0.0, node::cluster::MAX_SECONDS) } else { 0.0 };
        std::thread::sleep(Duration::from_secs_f64(wait));
        let s = m.snapshot()?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        } else {
            print!("{}", table(&s));
        }
        return Ok(());
    }
    loop {
        std::thread::sleep(Duration::from_secs(1));
        let s = m.snapshot()?;
        // Clear the screen and redraw.
        print!("\x1b[2J\x1b[H{} (prefix `{}`, Ctrl-C to quit)\n\n{}", a.connect.join(","), a.prefix, table(&s));
        use std::io::Write;
        std::io::stdout().flush()?;
    }
}
