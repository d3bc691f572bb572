//! `expo train --launch FILE.toml`: a local cluster (one learner, N actors) described by a
//! launch file, supervised like a dataflow: each node has a restart policy, its stderr goes to
//! OUT/logs/<node>.log, progress comes from the nodes' own metrics over Zenoh, and a budget of
//! updates or minutes (or Ctrl-C) stops it all cleanly (the learner checkpoints and writes the
//! final policy and plots).
//!
//! The launcher holds a Zenoh session of its own that every node connects to (the hub; Zenoh's
//! gossip then links the nodes directly), so nothing needs a fixed port on one machine.
//!
//! `netbed`: separate hosts on one machine (network namespaces on a bridge) for the tests and
//! `expo bench cluster`. Above `collect` (the loop's store) and `evaluation` (the curves drawn
//! at the end); below the benches and the `expo` command line.

pub mod netbed;

use anyhow::Context;
use bus;
use node::cluster::{ClusterConfig, Restart};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{self, keys, Message};

#[derive(Clone, Debug)]
pub struct LaunchOptions {
    pub file: PathBuf,
    pub out: PathBuf,
    pub budget_updates: Option<u64>,
    pub budget_minutes: Option<f64>,
    /// Show progress bars (else a status line in the log every 10 s).
    pub progress: bool,
    /// The checkpoint's update count when the run resumes one (the bar and the ETA start there).
    pub resumed_at: Option<u64>,
}

/// The time left of a run at `updates` of `budget` that went from `from` to `updates` in
/// `elapsed_s`, and of a minutes budget when there is one (the sooner of the two); `None` until
/// there is a rate to go by.
pub fn eta_s(from: u64, updates: u64, budget: u64, elapsed_s: f64, minutes: Option<f64>) -> Option<f64> {
    let by_minutes = minutes.map(|m| (m * 60.0 - elapsed_s).max(0.0));
    let done = updates.saturating_sub(from);
    let by_updates =
        (done > 0 && elapsed_s > 0.0).then(|| budget.saturating_sub(updates) as f64 * elapsed_s / done as f64);
    match (by_updates, by_minutes) {
        (Some(u), Some(m)) => Some(u.min(m)),
        (u, m) => u.or(m),
    }
}

/// `1h02m`, `4m05s`, `9s`; `-` for none.
pub fn clock(s: Option<f64>) -> String {
    let Some(s) = s.filter(|s| s.is_finite()) else { return "-".into() };
    let s = s.round() as u64;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

/// What the launcher knows, shared with callers that embed it (tests).
#[derive(Clone, Debug, Default)]
pub struct LaunchStatus {
    /// The hub endpoint nodes (and `expo monitor`) connect to.
    pub endpoint: String,
    /// Process id of each running node.
    pub pids: BTreeMap<String, u32>,
    pub restarts: BTreeMap<String, u32>,
    /// The newest metrics of every node.
    pub metrics: BTreeMap<String, wire::Metrics>,
}

#[derive(Clone, Debug)]
pub struct LaunchSummary {
    pub updates: u64,
    pub restarts: BTreeMap<String, u32>,
    pub policy: PathBuf,
    pub plot: PathBuf,
    pub elapsed_s: f64,
    /// Why it stopped.
    pub reason: String,
}

struct Node {
    name: String,
    role: &'static str,
    args: Vec<String>,
    restart: Restart,
    child: Option<Child>,
    restarts: u32,
    /// When it may be started again (after a failure, with a back-off).
    due: Option<Instant>,
    done: bool,
}

/// Folder of the node binaries: $EXPO_BIN_DIR, else next to this executable (or one folder up,
/// for test binaries in target/<profile>/deps).
pub fn bin_dir() -> anyhow::Result<PathBuf> {
    if let Ok(d) = std::env::var("EXPO_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("locating this executable")?;
    let here = exe.parent().context("executable folder")?.to_path_buf();
    for d in [here.clone(), here.parent().map(Path::to_path_buf).unwrap_or_default()] {
        if d.join("learner_node").is_file() && d.join("actor_node").is_file() {
            return Ok(d);
        }
    }
    anyhow::bail!(
        "learner_node and actor_node are not next to {} (build them: cargo build --release --workspace, or set EXPO_BIN_DIR)",
        exe.display()
    )
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on a pid we spawned and have not reaped; no memory is touched.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

impl Node {
    fn start(&mut self, bin: &Path, logs: &Path, status: &Mutex<LaunchStatus>) -> anyhow::Result<()> {
        let log_path = logs.join(format!("{}.log", self.name));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let exe = bin.join(format!("{}_node", self.role));
        let child = Command::new(&exe)
            .args(&self.args)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {} ({})", self.name, exe.display()))?;
        if let Ok(mut s) = status.lock() {
            s.pids.insert(self.name.clone(), child.id());
        }
        tracing::info!("started {} (pid {}), log {}", self.name, child.id(), log_path.display());
        self.child = Some(child);
        self.due = None;
        Ok(())
    }
}

/// Runs the cluster until the learner spends its update budget, the minutes run out, or `stop`.
pub fn launch(
    opts: &LaunchOptions,
    stop: Arc<AtomicBool>,
    status: Arc<Mutex<LaunchStatus>>,
) -> anyhow::Result<LaunchSummary> {
    let cfg = ClusterConfig::read(&opts.file)?;
    anyhow::ensure!(cfg.actors.count > 0, "{}: actors.count must be at least 1", opts.file.display());
    anyhow::ensure!(
        !cfg.actors.seq.is_empty(),
        "{}: actors.seq: no training sequence (generate one with `expo dataset generate`)",
        opts.file.display()
    );
    let bin = bin_dir()?;
    let logs = opts.out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let file = std::fs::canonicalize(&opts.file).with_context(|| format!("reading {}", opts.file.display()))?;
    let budget = opts.budget_updates.unwrap_or(cfg.train.updates);

    // The hub: the launch file's listen endpoints, a port-0 loopback one made concrete.
    let mut hub_cfg = cfg.bus.clone();
    if hub_cfg.listen.is_empty() && hub_cfg.zenoh_config.is_none() {
        hub_cfg.listen.push(bus::LOOPBACK_ANY.into());
    }
    for l in &mut hub_cfg.listen {
        if l == bus::LOOPBACK_ANY {
            *l = bus::free_loopback_endpoint()?;
        }
    }
    let endpoint =
        hub_cfg.listen.first().cloned().context("bus.listen: the launcher needs an endpoint to listen on")?;
    let hub = bus::Bus::open(&hub_cfg)?;
    let prefix = cfg.bus.prefix.clone();
    std::fs::write(opts.out.join("endpoint.txt"), format!("{endpoint}\n")).context("writing endpoint.txt")?;
    status.lock().map_err(|_| anyhow::anyhow!("status lock"))?.endpoint = endpoint.clone();
    let connect = endpoint.replace("0.0.0.0", "127.0.0.1");
    let status2 = status.clone();
    let _metrics = hub.subscribe(&keys::all_metrics(&prefix), bus::counter(), move |_, m| {
        if let Message::Metrics(m) = m {
            if let Ok(mut st) = status2.lock() {
                st.metrics.insert(m.node.clone(), m);
            }
        }
    })?;

    // Signed weights: the launch file's keys, or a key pair made for this run (kept in
    // OUT/keys, reused when the run resumes) handed to the learner and trusted by the others.
    let (sign, trust) = run_keys(&cfg, &opts.out)?;
    let common_args = |name: &str| {
        let mut v = vec![
            "--config".to_string(),
            file.display().to_string(),
            "--connect".into(),
            connect.clone(),
            "--listen".into(),
            bus::LOOPBACK_ANY.into(),
            "--name".into(),
            name.to_string(),
        ];
        if let (Some(t), false) = (&trust, name == "learner") {
            v.extend(["--trust".into(), t.display().to_string()]);
        }
        v
    };
    let mut learner_args = common_args("learner");
    if let Some(k) = &sign {
        learner_args.extend(["--signing-key".into(), k.display().to_string()]);
    }
    learner_args.extend(["--out".into(), opts.out.display().to_string(), "--updates".into(), budget.to_string()]);
    let mut nodes = vec![Node {
        name: "learner".into(),
        role: "learner",
        args: learner_args,
        restart: cfg.learner.restart,
        child: None,
        restarts: 0,
        due: Some(Instant::now()),
        done: false,
    }];
    let collecting = !cfg.camera.camera.is_empty() && !cfg.camera.collect.is_empty();
    for i in 0..cfg.actors.count {
        let name = format!("actor-{i}");
        let mut args = common_args(&name);
        args.extend(["--seed".into(), (1000 + i as u64).to_string()]);
        if collecting {
            // The actors follow the launch's store, under its key (made with the store, below).
            let k = opts.out.join("keys").join(format!("{STORE_KEY}.pub"));
            args.extend(["--trust-store".into(), k.display().to_string()]);
        }
        nodes.push(Node {
            name,
            role: "actor",
            args,
            restart: cfg.actors.restart,
            child: None,
            restarts: 0,
            due: Some(Instant::now()),
            done: false,
        });
    }
    // The loop back from the robot: a dataset store on the hub's session, the robot's keys.
    let (store, _served) = match collecting {
        true => {
            let (s, d) = loop_store(&cfg, &opts.out, &hub)?;
            (Some(s), d)
        }
        false => (None, Vec::new()),
    };
    if !cfg.camera.camera.is_empty() {
        let mut camera_args = vec![
            "--camera".into(),
            cfg.camera.camera.clone(),
            "--controller".into(),
            cfg.camera.controller.clone(),
            "--fps".into(),
            cfg.camera.fps.to_string(),
            "--telemetry-csv".into(),
            opts.out.join("camera-telemetry.csv").display().to_string(),
        ];
        if collecting {
            camera_args.extend([
                "--collect".into(),
                cfg.camera.collect.clone(),
                "--spool".into(),
                opts.out.join("spool").display().to_string(),
                "--spool-mb".into(),
                cfg.camera.spool_mb.to_string(),
                "--robot-key".into(),
                opts.out.join("keys").join(format!("{ROBOT_KEY}.key")).display().to_string(),
                "--store-key".into(),
                opts.out.join("keys").join(format!("{STORE_KEY}.pub")).display().to_string(),
                "--upload-kbps".into(),
                cfg.camera.upload_kbps.to_string(),
            ]);
        }
        nodes.push(Node {
            name: "camera".into(),
            role: "camera",
            args: [common_args("camera"), camera_args].concat(),
            restart: cfg.camera.restart,
            child: None,
            restarts: 0,
            due: Some(Instant::now()),
            done: false,
        });
    }
    eprintln!("expo: cluster on {endpoint} (watch it: expo monitor --connect {connect} --prefix {prefix})");

    let started = Instant::now();
    let pb = if opts.progress {
        let pb = evaluation::ui::progress(budget as usize, "updates");
        pb.set_style(
            indicatif::ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} updates {prefix}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        pb.set_message("training");
        pb.set_position(opts.resumed_at.unwrap_or(0));
        Some(pb)
    } else {
        None
    };
    let mut last_line = Instant::now();
    let (mut last_round, mut round) = (Instant::now(), 0u32);
    let store_metrics = wire::keys::metrics(&prefix, "store");
    let mut updates = opts.resumed_at.unwrap_or(0);
    let reason;
    loop {
        if stop.load(Ordering::Relaxed) {
            reason = "stopped (Ctrl-C)".to_string();
            break;
        }
        if opts.budget_minutes.is_some_and(|m| started.elapsed().as_secs_f64() >= m * 60.0) {
            reason = format!("time budget of {} min spent", opts.budget_minutes.unwrap_or(0.0));
            break;
        }
        // Supervise.
        let mut learner_finished = false;
        for n in &mut nodes {
            if let Some(c) = &mut n.child {
                if let Ok(Some(st)) = c.try_wait() {
                    n.child = None;
                    if let Ok(mut s) = status.lock() {
                        s.pids.remove(&n.name);
                    }
                    let again = match n.restart {
                        Restart::Always => !(n.role == "learner" && st.success()),
                        Restart::OnFailure => !st.success(),
                        Restart::Never => false,
                    };
                    if n.role == "learner" && st.success() {
                        learner_finished = true;
                    }
                    if again && n.restarts < cfg.max_restarts {
                        n.restarts += 1;
                        if let Ok(mut s) = status.lock() {
                            s.restarts.insert(n.name.clone(), n.restarts);
                        }
                        tracing::warn!("{} exited ({st}); restart {} of {}", n.name, n.restarts, cfg.max_restarts);
                        n.due = Some(Instant::now() + Duration::from_millis(500));
                    } else {
                        if !st.success() {
                            tracing::warn!("{} exited ({st}); not restarted", n.name);
                        }
                        n.done = true;
                    }
                }
            }
            if n.child.is_none() && !n.done && n.due.is_some_and(|d| Instant::now() >= d) {
                n.start(&bin, &logs, &status)?;
            }
        }
        if learner_finished {
            reason = format!("update budget of {budget} spent");
            break;
        }
        if nodes[0].done {
            reason = "the learner failed and is not restarted (see logs/learner.log)".to_string();
            break;
        }
        if nodes.iter().filter(|n| n.role == "actor").all(|n| n.done) {
            reason = "every actor failed and none is restarted (see logs/)".to_string();
            break;
        }
        // Progress, from the nodes' metrics.
        let line = {
            let s = status.lock().map_err(|_| anyhow::anyhow!("status lock"))?;
            let l = s.metrics.get("learner").map(|m| &m.values);
            let get = |k: &str| l.and_then(|v| v.get(k)).copied();
            updates = get("updates").map_or(updates, |u| u as u64);
            let actors: usize = nodes.iter().filter(|n| n.role == "actor" && n.child.is_some()).count();
            let from = opts.resumed_at.unwrap_or(0);
            let eta = eta_s(from, updates, budget, started.elapsed().as_secs_f64(), opts.budget_minutes);
            format!(
                "ETA {} | frames {:.0} | episodes {:.0} | replay {:.0}% | {:.0} frames/s | {:.1} updates/s | return {} | version {} | actors {actors}/{}",
                clock(eta),
                get("inserted").unwrap_or(0.0),
                get("episodes").unwrap_or(0.0),
                100.0 * get("replay_fill").unwrap_or(0.0),
                get("frames_per_s").unwrap_or(0.0),
                get("updates_per_s").unwrap_or(0.0),
                get("mean_return").map_or("-".to_string(), |r| format!("{r:.2}")),
                get("version").unwrap_or(0.0),
                cfg.actors.count
            )
        };
        // The loop's rounds: what came in, what the learner made of it, what the robot runs.
        if let Some(store) = &store {
            if last_round.elapsed() >= LOOP_ROUND {
                last_round = Instant::now();
                round += 1;
                let m = store.metrics();
                if let Err(e) = hub.publish_metrics(&store_metrics, "store", "store", &m) {
                    tracing::warn!("store metrics: {e}");
                }
                let s = status.lock().map_err(|_| anyhow::anyhow!("status lock"))?;
                let text = loop_round(round, &m, &s.metrics);
                match &pb {
                    Some(pb) => pb.println(text),
                    None => eprintln!("{text}"),
                }
            }
        }
        match &pb {
            Some(pb) => {
                pb.set_position(updates);
                pb.set_prefix(line);
            }
            None if last_line.elapsed() >= Duration::from_secs(10) => {
                tracing::info!("{updates}/{budget} updates | {line}");
                last_line = Instant::now();
            }
            None => {}
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    // Shut down: the learner first (it checkpoints and writes the policy), then the actors.
    tracing::info!("stopping: {reason}");
    shutdown(&mut nodes[..1], Duration::from_secs(120));
    shutdown(&mut nodes[1..], Duration::from_secs(10));
    if let Some(pb) = &pb {
        pb.finish_and_clear();
    }
    if let Err(e) = evaluation::plot::training_curves(&opts.out) {
        tracing::warn!("drawing {}: {e:#}", opts.out.join("training.png").display());
    }
    let summary = LaunchSummary {
        updates: last_learner_updates(&opts.out).unwrap_or(updates),
        restarts: nodes.iter().map(|n| (n.name.clone(), n.restarts)).collect(),
        policy: opts.out.join("policy.safetensors"),
        plot: opts.out.join("training.png"),
        elapsed_s: started.elapsed().as_secs_f64(),
        reason,
    };
    Ok(summary)
}

/// The learner's signing key and the public key the other nodes trust: none to hand out when
/// the launch file names its own (`learner.signing_key`, `bus.trust`), else a pair for this run
/// in `out/keys` (made once, reused when the run resumes).
fn run_keys(cfg: &ClusterConfig, out: &Path) -> anyhow::Result<(Option<PathBuf>, Option<PathBuf>)> {
    if cfg.learner.signing_key.is_some() || !cfg.bus.trust.is_empty() {
        return Ok((None, None));
    }
    let dir = out.join("keys");
    let (secret, public) = (dir.join(format!("{RUN_KEY}.key")), dir.join(format!("{RUN_KEY}.pub")));
    if !(secret.exists() && public.exists()) {
        policy::signing::generate(&dir, RUN_KEY)?;
        eprintln!("expo: weights signed with {} (trusted: {})", secret.display(), public.display());
    }
    Ok((Some(secret), Some(public)))
}

/// The name of the key pair `expo train --launch` makes for a run.
pub const RUN_KEY: &str = "run";
/// The name of the robot key pair it makes when the camera collects (`camera.collect`).
pub const ROBOT_KEY: &str = "camera";
/// The store's key pair's name under OUT/keys (made once per launch folder).
pub const STORE_KEY: &str = "store";
/// How often the loop's round line is printed (and the store's metrics put).
pub const LOOP_ROUND: Duration = Duration::from_secs(10);

/// The dataset store of a launch whose camera collects: OUT/dataset, trusting the robot key
/// pair OUT/keys/camera.* (made once), answering on the launcher's own session while the
/// handles it returns are kept.
fn loop_store(
    cfg: &ClusterConfig,
    out: &Path,
    hub: &bus::Bus,
) -> anyhow::Result<(Arc<collect::store::Store>, Vec<bus::Declared>)> {
    let dir = out.join("keys");
    let public = dir.join(format!("{ROBOT_KEY}.pub"));
    if !(dir.join(format!("{ROBOT_KEY}.key")).exists() && public.exists()) {
        policy::signing::generate(&dir, ROBOT_KEY)?;
    }
    // The store's own pair too: the camera and the actors take its word only under it.
    let store_key = dir.join(format!("{STORE_KEY}.key"));
    if !(store_key.exists() && dir.join(format!("{STORE_KEY}.pub")).exists()) {
        policy::signing::generate(&dir, STORE_KEY)?;
    }
    let store = Arc::new(collect::store::Store::open(collect::store::StoreConfig::new(
        &out.join("dataset"),
        &cfg.bus.prefix,
        "store",
        collect::Robots::read(&[public])?,
        collect::StoreKey::read(&store_key)?,
    ))?);
    let served = store.serve(hub)?;
    eprintln!(
        "expo: the loop: the camera collects ({}) into {}, uploads to the store at {}; actors take its sequences in",
        cfg.camera.collect,
        out.join("spool").display(),
        out.join("dataset").display()
    );
    Ok((store, served))
}

/// One round line of the loop: data in, the learner's updates and version, what the robot
/// runs and how its frames sit.
pub fn loop_round(round: u32, store: &collect::store::StoreMetrics, nodes: &BTreeMap<String, wire::Metrics>) -> String {
    let fig = |node: &str, k: &str| nodes.get(node).and_then(|m| m.values.get(k)).copied();
    let share: Vec<String> = nodes
        .values()
        .filter(|m| m.role == "actor" && m.values.get("new_sequences").is_some_and(|n| *n > 0.0))
        .filter_map(|m| m.values.get("new_data_share").map(|s| format!("{:.0}%", 100.0 * s)))
        .collect();
    format!(
        "loop round {round}: data in {} sequences ({:.1} MB) | actors on new data {} | learner {} updates, v{} | \
         robot runs {}, on target {}, {} frames collected",
        store.dataset_sequences,
        store.dataset_bytes as f64 / 1e6,
        if share.is_empty() { "-".into() } else { share.join(" ") },
        fig("learner", "updates").unwrap_or(0.0),
        fig("learner", "version").unwrap_or(0.0),
        fig("camera", "policy_version").map_or("no policy".into(), |v| format!("v{v}")),
        fig("camera", "on_target_share").map_or("-".into(), |s| format!("{:.0}%", 100.0 * s)),
        fig("camera", "collect_frames").unwrap_or(0.0)
    )
}

/// SIGTERM to every running node, then SIGKILL to those still up after `grace`.
fn shutdown(nodes: &mut [Node], grace: Duration) {
    for n in nodes.iter() {
        if let Some(c) = &n.child {
            signal(c, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + grace;
    for n in nodes.iter_mut() {
        if let Some(mut c) = n.child.take() {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                    _ => {
                        tracing::warn!("{} did not stop in {:?}; killing it", n.name, grace);
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
    }
}

/// The update count of the newest checkpoint the learner wrote.
fn last_learner_updates(out: &Path) -> Option<u64> {
    agent::checkpoint::latest_updates(&out.join("checkpoints")).ok().flatten()
}

#[cfg(test)]
mod tests {
    use super::{clock, eta_s};

    #[test]
    fn the_eta_goes_by_this_starts_rate_and_the_sooner_budget() {
        // Resumed at 1000, 500 more in 100 s: 2500 left at 5 a second.
        assert_eq!(eta_s(1000, 1500, 4000, 100.0, None), Some(500.0));
        // A 5-minute budget ends first.
        assert_eq!(eta_s(1000, 1500, 4000, 100.0, Some(5.0)), Some(200.0));
        // No update yet since this start: only the minutes say.
        assert_eq!(eta_s(1000, 1000, 4000, 30.0, None), None);
        assert_eq!(eta_s(1000, 0, 4000, 30.0, Some(1.0)), Some(30.0));
        assert_eq!(eta_s(0, 4000, 4000, 10.0, None), Some(0.0));
    }

    #[test]
    fn a_clock_reads_as_hours_minutes_or_seconds() {
        assert_eq!(clock(None), "-");
        assert_eq!(clock(Some(9.4)), "9s");
        assert_eq!(clock(Some(245.0)), "4m05s");
        assert_eq!(clock(Some(3720.0)), "1h02m");
        assert_eq!(clock(Some(f64::INFINITY)), "-");
    }
}
