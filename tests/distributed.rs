//! The distributed trainer with real processes on loopback: a Zenoh hub opened here (multicast
//! scouting off, a free port), learner_node and actor_node binaries connecting to it, every wait
//! under a deadline.

use crate::fixture;
use bus::{self, BusConfig};
use monitor::monitor::Monitor;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{self, keys, Message};

/// A tiny network and short episodes, so a cluster trains within seconds on two cores.
fn launch_file(dir: &Path, seq: &Path, prefix: &str, extra: &str) -> PathBuf {
    let text = format!(
        r#"
max_restarts = 3
[bus]
prefix = "{prefix}"
[train]
warmup = 200
updates = 1000000
checkpoint_every = 50
seed = 3
[train.sac]
batch = 32
threads = 1
cuda = false
[train.sac.net]
input = 42
channels = [16, 32, 32]
hidden = 64
[train.env]
episode_len = 60
[train.replay]
capacity = 4000
[learner]
publish_every = 5
metrics_every_s = 0.3
[actors]
seq = ["{}"]
envs = 2
metrics_every_s = 0.3
weights_timeout_s = 3.0
{extra}
"#,
        seq.display()
    );
    let p = dir.join("launch.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn bin(name: &str) -> PathBuf {
    launcher::bin_dir().expect("node binaries built (cargo build --release --workspace)").join(name)
}

struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(role: &str, file: &Path, hub: &str, name: &str, extra: &[&str], log: &Path) -> Proc {
    let f = std::fs::File::create(log).unwrap();
    let mut c = Command::new(bin(&format!("{role}_node")));
    c.args(["--config", file.to_str().unwrap(), "--connect", hub, "--listen", "tcp/127.0.0.1:0", "--name", name])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(f.try_clone().unwrap())
        .stderr(f);
    Proc(c.spawn().expect("start node"))
}

fn term(p: &Proc) {
    // SAFETY: kill(2) on a child we spawned and still own.
    unsafe {
        libc::kill(p.0.id() as i32, libc::SIGTERM);
    }
}

/// Polls `f` until it returns Some, or fails the test after `secs` with `what` and the logs.
fn wait_for<T>(secs: u64, what: &str, logs: &Path, mut f: impl FnMut() -> Option<T>) -> T {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        if Instant::now() > end {
            let mut tail = String::new();
            for e in std::fs::read_dir(logs).unwrap().flatten() {
                let t = std::fs::read_to_string(e.path()).unwrap_or_default();
                let last: Vec<&str> = t.lines().rev().take(8).collect();
                tail +=
                    &format!("--- {}\n{}\n", e.path().display(), last.into_iter().rev().collect::<Vec<_>>().join("\n"));
            }
            panic!("timed out after {secs} s waiting for {what}\n{tail}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn value(m: &Monitor, node: &str, key: &str) -> Option<f64> {
    let s = m.snapshot().ok()?;
    s.nodes.iter().find(|n| n.name == node && n.alive).and_then(|n| n.values.get(key).copied())
}

fn hub(prefix: &str) -> (bus::Bus, String) {
    let ep = bus::free_loopback_endpoint().unwrap();
    let cfg = BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() };
    (bus::Bus::open(&cfg).expect("hub session"), ep)
}

#[test]
fn learner_and_actors_train_survive_garbage_late_joiners_and_a_learner_restart() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let prefix = "t-dist";
    let file = launch_file(d.path(), fixture::hallway(), prefix, "");
    let (session, ep) = hub(prefix);
    let monitor = Monitor::new(std::slice::from_ref(&ep), prefix).unwrap();
    let out = d.path().join("learner");
    let out_s = out.to_str().unwrap().to_string();
    let learner = spawn("learner", &file, &ep, "learner", &["--out", &out_s], &logs.join("learner.log"));
    let a0 = spawn("actor", &file, &ep, "actor-0", &[], &logs.join("actor-0.log"));
    let a1 = spawn("actor", &file, &ep, "actor-1", &[], &logs.join("actor-1.log"));

    // Transitions arrive, the replay fills, updates run, actors act with broadcast weights.
    wait_for(90, "updates and both actors on broadcast weights", &logs, || {
        let u = value(&monitor, "learner", "updates")?;
        let r = value(&monitor, "learner", "replay_len")?;
        let v0 = value(&monitor, "actor-0", "policy_version")?;
        let v1 = value(&monitor, "actor-1", "policy_version")?;
        (u >= 20.0 && r >= 200.0 && v0 > 0.0 && v1 > 0.0).then_some(())
    });
    let v0 = value(&monitor, "actor-0", "policy_version").unwrap();
    wait_for(60, "actor-0's weight version to increase", &logs, || {
        (value(&monitor, "actor-0", "policy_version")? > v0).then_some(())
    });
    // The monitor sees every node with its role.
    let snap = monitor.snapshot().unwrap();
    for (n, role) in [("learner", "learner"), ("actor-0", "actor"), ("actor-1", "actor")] {
        assert!(snap.nodes.iter().any(|x| x.name == n && x.role == role && x.alive), "{n} missing from the monitor");
    }
    assert!(monitor::monitor::table(&snap).contains("actor-1"));

    // A late joiner gets the current weights before its first step.
    let learner_version = value(&monitor, "learner", "version").unwrap();
    let args = actor_node::Args {
        bus: node::BusArgs {
            config: Some(file.clone()),
            connect: vec![ep.clone()],
            listen: vec!["tcp/127.0.0.1:0".into()],
            name: Some("late".into()),
            ..Default::default()
        },
        seq: vec![],
        envs: Some(1),
        seed: Some(9),
        steps: Some(1),
        trust_store: None,
    };
    let late = actor_node::run(args, Arc::new(AtomicBool::new(false))).expect("late actor");
    assert!(
        late.versions_applied.first().is_some_and(|&v| v as f64 >= learner_version),
        "late joiner applied {:?} (learner at {learner_version})",
        late.versions_applied
    );
    // It acted with weights it applied, never random actions: the fetched version or, when a
    // broadcast landed between the fetch and the step, that newer one.
    assert_eq!(
        Some(&late.policy_version),
        late.versions_applied.last(),
        "it acted with the weights it applied ({:?})",
        late.versions_applied
    );

    // Garbage on the transitions keys is counted, never fatal.
    let bad_before = value(&monitor, "learner", "bad_messages").unwrap_or(0.0);
    let evil = keys::transitions(prefix, "evil");
    session.put_bytes(&evil, [0u8, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]).unwrap();
    session.put_bytes(&evil, b"EXPO garbage that is long enough").unwrap();
    let metrics = Message::Metrics(wire::Metrics { node: "evil".into(), role: "x".into(), values: Default::default() });
    session.put(&evil, &metrics).unwrap();
    let u_before = value(&monitor, "learner", "updates").unwrap();
    wait_for(30, "the learner to count 3 bad messages and keep updating", &logs, || {
        let bad = value(&monitor, "learner", "bad_messages")?;
        let u = value(&monitor, "learner", "updates")?;
        (bad >= bad_before + 3.0 && u > u_before).then_some(())
    });

    // The learner stops (SIGTERM: it checkpoints), comes back, resumes; actors carry on.
    let run = value(&monitor, "learner", "run").unwrap();
    term(&learner);
    let mut learner = learner;
    let status = wait_for(60, "the learner to exit", &logs, || learner.0.try_wait().ok().flatten());
    assert!(status.success(), "learner exit {status}");
    let ck = std::fs::read_to_string(out.join("checkpoints/LATEST")).unwrap();
    let at: f64 = ck.trim().trim_start_matches("ckpt-").parse().unwrap();
    assert!(at >= u_before, "checkpoint at {at}, the learner had {u_before} updates");
    drop(learner);
    let _learner2 = spawn("learner", &file, &ep, "learner", &["--out", &out_s], &logs.join("learner-2.log"));
    // Its first metrics (a new run id) already count the checkpoint's updates.
    let first = wait_for(60, "the restarted learner's first metrics", &logs, || {
        let s = monitor.snapshot().ok()?;
        let v = &s.nodes.iter().find(|n| n.name == "learner")?.values;
        (v.get("run")? != &run).then(|| v.get("updates").copied())?
    });
    assert!(first >= at, "the restarted learner reports {first} updates, its checkpoint had {at}");
    wait_for(120, "actors on versions past the checkpoint after the learner's restart", &logs, || {
        let v0 = value(&monitor, "actor-0", "policy_version")?;
        let v1 = value(&monitor, "actor-1", "policy_version")?;
        let u = value(&monitor, "learner", "updates")?;
        (u > at && v0 > at && v1 > at).then_some(())
    });
    let mut a0 = a0;
    let mut a1 = a1;
    assert!(a0.0.try_wait().unwrap().is_none() && a1.0.try_wait().unwrap().is_none(), "actors were not restarted");
}

#[test]
fn the_launcher_restarts_a_killed_actor_and_stops_on_its_budget_with_a_policy_and_plots() {
    let d = fixture::tempdir();
    let prefix = "t-launch";
    let file = launch_file(d.path(), fixture::hallway(), prefix, "count = 2");
    let out = d.path().join("run");
    let opts = launcher::LaunchOptions {
        file,
        out: out.clone(),
        budget_updates: Some(400),
        budget_minutes: Some(4.0),
        progress: false,
        resumed_at: None,
    };
    let status = Arc::new(Mutex::new(launcher::LaunchStatus::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (st, sp) = (status.clone(), stop.clone());
    let h = std::thread::spawn(move || launcher::launch(&opts, sp, st));
    let logs = out.join("logs");
    let updates = |s: &Mutex<launcher::LaunchStatus>| {
        s.lock().unwrap().metrics.get("learner").and_then(|m| m.values.get("updates").copied())
    };
    let pid = wait_for(90, "training with actor-0 running", d.path(), || {
        let s = status.lock().unwrap();
        let u = s.metrics.get("learner").and_then(|m| m.values.get("updates").copied())?;
        (u >= 10.0).then_some(())?;
        s.pids.get("actor-0").copied()
    });
    // SAFETY: kill(2) on the launcher's child, which it reaps.
    unsafe {
        libc::kill(pid as i32, libc::SIGKILL);
    }
    let u_kill = updates(&status).unwrap();
    wait_for(60, "actor-0 restarted and training going on", &logs, || {
        let s = status.lock().unwrap();
        let restarted = s.restarts.get("actor-0").copied().unwrap_or(0) >= 1;
        let new_pid = s.pids.get("actor-0").is_some_and(|&p| p != pid);
        drop(s);
        (restarted && new_pid && updates(&status)? > u_kill + 5.0).then_some(())
    });
    wait_for(240, "the launcher to stop on its budget", &logs, || h.is_finished().then_some(()));
    let s = h.join().unwrap().expect("launch");
    assert!(s.reason.contains("update budget"), "{}", s.reason);
    assert_eq!(s.updates, 400);
    assert_eq!(s.restarts["actor-0"], 1);
    let w = policy::PolicyWeights::read(&s.policy, None).expect("final policy");
    assert_eq!(w.version, 400);
    assert!(s.plot.is_file());
    let returns = std::fs::read_to_string(out.join("returns.csv")).unwrap();
    assert!(returns.lines().count() > 5, "episodes recorded: {} lines", returns.lines().count());
    drop(stop);
}

#[test]
fn the_example_configs_parse() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let demo = node::cluster::ClusterConfig::read(&root.join("configs/demo.toml")).expect("configs/demo.toml");
    assert_eq!(demo.actors.count, 2);
    assert_eq!(demo.bus.listen, ["tcp/127.0.0.1:7447"]);
    for f in ["learner-gpu", "actor", "router-client", "robot-auth"] {
        let cfg =
            BusConfig { zenoh_config: Some(root.join(format!("configs/zenoh/{f}.json5"))), ..BusConfig::default() };
        bus::check_config(&cfg).unwrap_or_else(|e| panic!("configs/zenoh/{f}.json5: {e}"));
    }
    // A broken launch file names the file and the field.
    let d = fixture::tempdir();
    let p = d.path().join("bad.toml");
    std::fs::write(&p, "[actors]\ncount = 2\nenvz = 3\n").unwrap();
    let e = node::cluster::ClusterConfig::read(&p).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("envz"), "{e}");
    std::fs::write(&p, "[learner]\npublish_every = 0\n").unwrap();
    let e = node::cluster::ClusterConfig::read(&p).unwrap_err().to_string();
    assert!(e.contains("learner.publish_every"), "{e}");
    std::fs::write(&p, "[camera]\ncamera = \"sim:seq\"\ncontroller = \"autopilot\"\n").unwrap();
    let e = node::cluster::ClusterConfig::read(&p).unwrap_err().to_string();
    assert!(e.contains("camera.controller") && e.contains("unknown controller `autopilot`"), "{e}");
}

fn lone_actor(file: &Path, name: &str, steps: u64) -> actor_node::Args {
    actor_node::Args {
        bus: node::BusArgs { config: Some(file.to_path_buf()), name: Some(name.into()), ..Default::default() },
        seq: vec![],
        envs: Some(2),
        seed: Some(1),
        steps: Some(steps),
        trust_store: None,
    }
}

#[test]
fn an_actor_without_a_learner_blocks_or_drops_and_counts_what_it_dropped() {
    let d = fixture::tempdir();
    // drop-oldest: it keeps stepping, the outbox stays at 2 batches, the rest is counted.
    let file = launch_file(d.path(), fixture::hallway(), "t-lone", "backpressure = \"drop-oldest\"\noutbox = 2");
    let s = actor_node::run(lone_actor(&file, "dropper", 600), Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(s.steps, 600);
    // 600 steps plus the episodes' first frames, in batches of 32; at most 2 batches kept.
    let made = 600 + s.episodes + 2;
    assert!(s.dropped >= made - 2 * 32 - 32 && s.dropped <= made, "dropped {} of {made}", s.dropped);
    // block: it stops after `in_flight` unacknowledged steps and waits.
    let file = launch_file(d.path(), fixture::hallway(), "t-lone", "in_flight = 64");
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let h = std::thread::spawn(move || actor_node::run(lone_actor(&file, "blocker", 100_000), s2));
    // Long enough to start beside a heavy test on 2 cores (4 s once saw no step at all while
    // the bench-train test ran 5 processes), and a longer wait only gives a non-blocking actor
    // more time to overshoot the bound below.
    std::thread::sleep(Duration::from_secs(12));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let s = h.join().unwrap().unwrap();
    assert!(s.steps > 0 && s.steps <= 64 + 2 * 32, "{} steps made with nobody taking them", s.steps);
    assert_eq!(s.dropped, 0);
}

#[test]
fn the_learner_ingest_links_episodes_counts_orphans_and_skips_stale_steps() {
    use agent::replay::{ReplayBuffer, ReplayConfig};
    use wire::{Step, TransitionBatch};
    let replay =
        ReplayBuffer::new(ReplayConfig { capacity: 100, side: 4, frames: 4, ..ReplayConfig::default() }).unwrap();
    let mut ing = agent::ingest::Ingest::new(replay, 5);
    let step = |episode, step, version, done| Step {
        episode,
        step,
        frame: vec![step as u8; 16],
        action: 0.5,
        reward: 1.0,
        done,
        policy_version: version,
    };
    let batch = |steps| TransitionBatch { actor: "a".into(), side: 4, steps };
    // Episode 1: start, two steps, the second stale (version 2 at learner version 10 > 5 lag).
    ing.insert(&batch(vec![step(1, 0, 0, false), step(1, 1, 9, false), step(1, 2, 2, false)]), 10, 0);
    assert_eq!((ing.counters.transitions, ing.counters.dropped_lag), (1, 1));
    // The stale step's frame still links the episode: step 3 goes in and ends it.
    ing.insert(&batch(vec![step(1, 3, 9, true)]), 10, 0);
    assert_eq!(ing.counters.transitions, 2);
    assert_eq!(ing.finished.len(), 1);
    assert_eq!((ing.finished[0].length, ing.finished[0].ret), (2, 2.0));
    // Episode 2 never started here (begun before a restart): orphans; a gap orphans the rest.
    ing.insert(&batch(vec![step(2, 5, 9, false), step(2, 6, 9, false)]), 10, 0);
    ing.insert(
        &batch(vec![step(3, 0, 0, false), step(3, 1, 9, false), step(3, 3, 9, false), step(3, 4, 9, false)]),
        10,
        0,
    );
    assert_eq!(ing.counters.orphans, 4);
    assert_eq!(ing.counters.transitions, 3);
    assert_eq!(ing.replay.len(), 3);
    // The stacks the replay rebuilds follow the links: the newest transition of episode 1 has
    // frames of steps 0, 1, 2 and 3.
    let (s, _, _, s2, done) = ing.replay.get(1).unwrap();
    assert!(done);
    let firsts: Vec<f32> = s2.chunks(16).map(|f| (f[0] * 255.0).round()).collect();
    assert_eq!(firsts, [0.0, 1.0, 2.0, 3.0]);
    assert_eq!(s.len(), 64);
}

/// The learner and an actor wired through the in-memory bus (no sockets, no processes): batches
/// flow to the learner, credit flows back, the learner updates and broadcasts weights, the actor
/// applies them, and nothing is dropped. The actor is named `run`, a valid name that the credit
/// once shared with the learner's run id (it was granted the id as its count, so never held).
#[test]
fn a_learner_and_an_actor_train_over_the_in_memory_bus() {
    use clap::Parser;
    let d = fixture::tempdir();
    let file = launch_file(d.path(), fixture::hallway(), "t-mem", "");
    let cfg = node::ClusterConfig::read(&file).unwrap();
    let hub = bus::MemoryHub::new();
    let stop = Arc::new(AtomicBool::new(false));
    let out = d.path().join("learner");
    let largs = learner_node::Args::try_parse_from(["learner_node", "--out", out.to_str().unwrap(), "--updates", "40"])
        .unwrap();
    let (h, c, s) = (hub.clone(), cfg.clone(), stop.clone());
    let learner = std::thread::spawn(move || learner_node::run_on(largs, c, &bus::Bus::memory(&h), s));
    let (h, c, s) = (hub.clone(), cfg, stop.clone());
    let actor = std::thread::spawn(move || {
        actor_node::run_on(lone_actor(&file, "run", 1_000_000), c, &bus::Bus::memory(&h), s)
    });
    let l = learner.join().unwrap().expect("learner");
    // The learner has spent its budget; the actor waits for credit that no longer comes.
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let a = actor.join().unwrap().expect("actor");
    assert_eq!(l.sac.updates, 40);
    assert!(l.ingest.counters.transitions >= 200, "{} transitions taken in", l.ingest.counters.transitions);
    assert_eq!(l.ingest.counters.orphans, 0, "every step followed its episode's start");
    assert!(!a.versions_applied.is_empty(), "the actor never applied broadcast weights");
    assert!(a.versions_applied.windows(2).all(|w| w[0] < w[1]), "versions {:?}", a.versions_applied);
    assert_eq!(a.dropped, 0);
    // Held by its own credit: no more than the default window (in_flight 64 and a batch of 32)
    // beyond what the learner received and acknowledged. (Not what it inserted: under load a
    // step can arrive more than `max_lag` versions old and be received, credited and dropped,
    // which once made 648 steps against 534 inserted.)
    let received: u64 = l.ingest.received().iter().map(|(_, r)| r).sum();
    assert!(
        a.steps <= received + 64 + 32,
        "{} steps made, {received} received ({} inserted, {} dropped as lagging): credit did not hold the actor",
        a.steps,
        l.ingest.counters.transitions,
        l.ingest.counters.dropped_lag
    );
    assert!(hub.puts() > 10, "traffic went through the hub");
    assert!(out.join("policy.safetensors").exists());
}

/// Every figure the three nodes publish, as they publish it (their metrics structs, every
/// optional figure present), each a distinct value.
fn every_nodes_metrics() -> Vec<(&'static str, wire::Metrics)> {
    let learner = learner_node::LearnerMetrics {
        mean_return: Some(1.0),
        critic_loss: Some(0.5),
        alpha: Some(0.1),
        per_actor: [("lag.actor-0".to_string(), 3.0), ("received.actor-0".to_string(), 640.0)].into(),
        updates_per_s: 12.5,
        updates: 400,
        ..Default::default()
    };
    let actor = actor_node::ActorMetrics { mean_return: Some(-2.0), steps: 96, blocked_s: 1.5, ..Default::default() };
    let camera = camera_node::CameraMetrics {
        exposure_readback_us: Some(5000.0),
        gain_readback_db: Some(0.0),
        latency_ms: 0.4,
        exposure_us: 5000.0,
        on_target_share: Some(0.8),
        ..Default::default()
    };
    let store = collect::store::StoreMetrics {
        dataset_sequences: 2,
        dataset_bytes: 1 << 20,
        dataset_brackets: 6,
        dataset_newest_stored_unix_ms: 1_700_000_000_000,
        dataset_newest_collected_unix_ms: 1_699_999_990_000,
        store_offers: 3,
        store_offers_refused: 1,
        store_open_offers: 0,
        store_chunks_stored: 40,
        store_chunks_refused: 1,
        store_duplicate_chunks: 0,
        store_sequences_refused: 0,
        store_offers_expired: 0,
        store_offers_evicted: 0,
        store_chunks_collected: 40,
        store_commit_faults: 0,
        store_requests_malformed: 0,
        store_robots: 1,
    };
    let msg = |m: bus::Result<Message>| match m.expect("metrics encode") {
        Message::Metrics(x) => x,
        other => panic!("{other:?}"),
    };
    vec![
        ("learner", msg(bus::metrics_message("learner", "learner", &learner))),
        ("actor", msg(bus::metrics_message("actor-0", "actor", &actor))),
        ("camera", msg(bus::metrics_message("camera", "camera", &camera))),
        ("store", msg(bus::metrics_message("store", "store", &store))),
    ]
}

/// A node that runs no policy says so by leaving its policy version out (the monitor shows
/// `-`), where it once said 0, the figure a policy published at version 0 also shows.
#[test]
fn a_node_without_a_policy_reports_none_rather_than_version_0() {
    let none = |m: bus::Result<Message>| match m.unwrap() {
        Message::Metrics(x) => x.values,
        other => panic!("{other:?}"),
    };
    let cam = none(bus::metrics_message("camera", "camera", &camera_node::CameraMetrics::default()));
    let actor = none(bus::metrics_message("actor-0", "actor", &actor_node::ActorMetrics::default()));
    assert!(!cam.contains_key("policy_version") && !actor.contains_key("policy_version"), "{cam:?} {actor:?}");
    let v0 = camera_node::CameraMetrics { policy_version: Some(0), policy_run: 7, ..Default::default() };
    let v0 = none(bus::metrics_message("camera", "camera", &v0));
    assert_eq!((v0.get("policy_version"), v0.get("policy_run")), (Some(&0.0), Some(&7.0)));
    let snapshot = monitor::monitor::Snapshot {
        prefix: "p".into(),
        nodes: vec![monitor::monitor::NodeView {
            name: "camera".into(),
            role: "camera".into(),
            alive: true,
            age_s: Some(0.1),
            values: cam,
        }],
        newest_sequence: None,
    };
    let table = monitor::monitor::table(&snapshot);
    let (head, row) = (table.lines().next().unwrap(), table.lines().nth(1).unwrap());
    // The version column (right-aligned, 8 wide) ends where the header's `version` ends.
    let end = head.find("version").unwrap() + "version".len();
    assert_eq!(row.get(end - 8..end).map(str::trim), Some("-"), "the version column of\n{table}");
}

#[test]
fn every_figure_the_nodes_publish_has_a_type_a_unit_and_help_on_the_metrics_page() {
    use monitor::metrics_page::{describe, rates};
    for (role, m) in every_nodes_metrics() {
        assert!(m.values.len() > 5, "{role}: {:?}", m.values);
        for k in m.values.keys() {
            assert!(
                rates().contains(&k.as_str()) || describe(k).is_some(),
                "the {role}'s figure `{k}` has no figure in wire::metrics (the monitor's page)"
            );
        }
    }
}

#[test]
fn the_monitor_serves_every_nodes_figures_as_prometheus_text_and_openmetrics_that_promtool_accepts() {
    let hub = bus::MemoryHub::new();
    let node = bus::Bus::memory(&hub);
    let mut alive = Vec::new();
    let m = Arc::new(Monitor::on(bus::Bus::memory(&hub), "t-om").unwrap());
    for (_, metrics) in every_nodes_metrics() {
        alive.push(node.alive("t-om", &metrics.node).unwrap());
        node.put(&keys::metrics("t-om", &metrics.node), &Message::Metrics(metrics)).unwrap();
    }
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (m2, st) = (m.clone(), stop.clone());
    let h = std::thread::spawn(move || monitor::monitor::serve(l, m2, st));
    let get = |path: &str, accept: &str| {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n{accept}\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    };
    let body = |page: &str| page.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();

    // What curl and promtool get: the Prometheus text format.
    let page = get("/metrics", "");
    assert!(page.starts_with("HTTP/1.1 200 OK"), "{page}");
    assert!(page.contains("Content-Type: text/plain; version=0.0.4"), "{page}");
    let text = body(&page);
    assert!(text.contains("# TYPE expo_updates_total counter\n"), "{text}");
    assert!(text.contains(r#"expo_updates_total{node="learner",role="learner"} 400"#), "{text}");
    assert!(text.contains(r#"expo_policy_lag_versions{node="learner",role="learner",peer="actor-0"} 3"#), "{text}");
    assert!(text.contains(r#"expo_blocked_seconds_total{node="actor-0",role="actor"} 1.5"#), "{text}");
    assert!(text.contains(r#"expo_frame_handling_seconds{node="camera",role="camera"} 0.0004"#), "{text}");
    assert!(text.contains(r#"expo_exposure_seconds{node="camera",role="camera"} 0.005"#), "{text}");
    assert!(text.contains(r#"expo_up{node="learner",role="learner"} 1"#), "{text}");
    assert!(!text.contains("_per_s") && !text.contains("expo figure"), "rates and placeholder help: {text}");
    // Debian's promtool, as a Prometheus user checks a target (installed by scripts/setup.sh).
    let check = |what: &str, page: &str| {
        let mut p = Command::new("promtool")
            .args(["check", "metrics"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("promtool (Debian's prometheus package; scripts/setup.sh installs it)");
        use std::io::Write;
        p.stdin.take().unwrap().write_all(page.as_bytes()).unwrap();
        let out = p.wait_with_output().unwrap();
        let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(
            out.status.success() && said.trim().is_empty(),
            "promtool check metrics on the {what} page: {said}\n{page}"
        );
    };
    check("text", &text);

    // What Prometheus asks for: OpenMetrics, the same families.
    let page = get("/metrics", "Accept: application/openmetrics-text;version=1.0.0,text/plain;version=0.0.4;q=0.5\r\n");
    assert!(page.contains("Content-Type: application/openmetrics-text"), "{page}");
    let om = body(&page);
    assert!(
        om.contains("# TYPE expo_updates counter\n") && om.contains("# UNIT expo_blocked_seconds seconds\n"),
        "{om}"
    );
    assert!(om.contains(r#"expo_updates_total{node="learner",role="learner"} 400"#), "{om}");
    assert!(om.trim_end().ends_with("# EOF"), "OpenMetrics ends with # EOF: {om}");
    assert!(get("/other", "").starts_with("HTTP/1.1 404"));
    // A node gone (its token dropped): up 0, its figures kept until they age out.
    drop(alive);
    let text = body(&get("/metrics", ""));
    assert!(text.contains(r#"expo_up{node="learner",role="learner"} 0"#), "{text}");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    h.join().unwrap();
}

#[test]
fn a_one_shot_monitor_whose_router_is_down_says_so_instead_of_waiting_for_ever() {
    let dead = bus::free_loopback_endpoint().unwrap();
    let t = Instant::now();
    let out = std::process::Command::new(launcher::bin_dir().unwrap().join("expo"))
        .args(["monitor", "--once", "--json", "--mode", "client", "--connect", &dead])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a monitor with no router succeeded: {err}");
    assert!(err.contains("no router answered"), "{err}");
    assert!(t.elapsed() < Duration::from_secs(60), "it took {:?}", t.elapsed());
}

/// `expo bench train`'s per-reward figures: a shipped agent's configuration (DRL-feat, the
/// costliest reward that needs no poses) launched as it ships gives frames and updates per
/// second from the learner's own counters, at the samples-per-insert ratio it asks for, in the
/// precision `auto` picks here.
#[test]
fn bench_train_runs_a_shipped_configuration_as_it_ships() {
    let d = fixture::tempdir();
    let config = bench::shipped_train_configs().into_iter().find(|p| p.ends_with("drl-feat.toml")).unwrap();
    let v = bench::nodes::shipped_figures(&[config], 4.0, d.path()).unwrap();
    let feat = &v["feat"];
    let (frames, updates) = (feat["frames_per_s"].as_f64().unwrap(), feat["updates_per_s"].as_f64().unwrap());
    assert!(frames > 0.0 && updates > 0.0, "{v}");
    // The learner holds the configured ratio (5.12 samples per inserted frame by default).
    let spi = feat["samples_per_insert"].as_f64().unwrap();
    assert!((2.5..8.0).contains(&spi), "samples per insert {spi}: {v}");
    assert_eq!(feat["batch"], 64, "{v}");
    assert_eq!(feat["precision"], if agent::cpu::native_bf16() { "bfloat16" } else { "float32" }, "{v}");
}

/// The `update` column of losses.csv (or `updates` of returns.csv) as the learner wrote it.
fn column(path: &Path, name: &str) -> Vec<u64> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut lines = text.lines();
    let Some(at) = lines.next().and_then(|h| h.split(',').position(|c| c == name)) else { return Vec::new() };
    lines.filter_map(|l| l.split(',').nth(at)?.parse().ok()).collect()
}

#[test]
fn a_launch_killed_at_a_random_moment_resumes_from_its_checkpoint_and_its_curves_go_on() {
    use rand::{Rng, SeedableRng};
    use std::os::unix::process::CommandExt;
    let d = fixture::tempdir();
    let file = launch_file(d.path(), fixture::hallway(), "t-resume", "count = 2");
    let out = d.path().join("run");
    let expo = bin("expo");
    let budget = 500u64;
    let log = std::fs::File::create(d.path().join("first.log")).unwrap();
    // Its own process group: the kill takes the launcher and every node at once, as a machine
    // taken away would.
    let mut first = Command::new(&expo)
        .args(["train", "--launch", file.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--budget-updates", &budget.to_string()])
        .stdout(Stdio::null())
        .stderr(log)
        .process_group(0)
        .spawn()
        .unwrap();
    let logs = out.join("logs");
    let losses = out.join("losses.csv");
    wait_for(120, "a second checkpoint", d.path(), || {
        (agent::checkpoint::latest_updates(&out.join("checkpoints")).ok()?? >= 100).then_some(())
    });
    // A moment drawn at random past it (seeded, so a failure repeats): anywhere between two
    // checkpoints, mid-write of a curve or of a checkpoint included.
    let pause = rand_chacha::ChaCha8Rng::seed_from_u64(0x6b11).gen_range(0..2500);
    std::thread::sleep(Duration::from_millis(pause));
    // SAFETY: kill(2) on the process group of a child we spawned and reap below.
    unsafe {
        libc::kill(-(first.id() as i32), libc::SIGKILL);
    }
    first.wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let ck = agent::checkpoint::latest_updates(&out.join("checkpoints")).unwrap().unwrap();
    let written = column(&losses, "update").last().copied().unwrap_or(0);
    assert!(ck >= 100 && ck < budget, "killed at checkpoint {ck}, losses written to {written}");

    // Started again as new, the folder is refused: two runs never mix in one.
    let again = Command::new(&expo)
        .args(["train", "--launch", file.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && e.contains(&format!("checkpointed at update {ck}")) && e.contains("--resume"),
        "{e}"
    );

    // `--resume DIR` alone: the run's own launch file and budget.
    let resumed = Command::new(&expo).args(["train", "--resume", out.to_str().unwrap()]).output().unwrap();
    let (o, e) = (String::from_utf8_lossy(&resumed.stdout), String::from_utf8_lossy(&resumed.stderr));
    assert!(resumed.status.success(), "{o}\n{e}");
    assert!(e.contains(&format!("resuming {} at update {ck} of {budget}", out.display())), "{e}");
    assert!(o.contains(&format!("update budget of {budget} spent")), "{o}");
    assert_eq!(launch::policy::inspect(&out.join("policy.safetensors")).unwrap()["version"], budget);
    let learner = std::fs::read_to_string(logs.join("learner.log")).unwrap();
    assert!(learner.contains(&format!("at update {ck}")), "the learner resumed from the checkpoint\n{learner}");
    // The curve goes on from the checkpoint: every update's losses exactly once, in order (the
    // rows the kill wrote past the checkpoint dropped, the resumed ones after them).
    assert_eq!(column(&losses, "update"), (1..=budget).collect::<Vec<_>>(), "killed at {ck}, written to {written}");
    // Returns in the order of their updates, and the frame count never starts over.
    let returns = out.join("returns.csv");
    for c in ["updates", "inserted"] {
        let v = column(&returns, c);
        assert!(v.len() > 4 && v.windows(2).all(|w| w[0] <= w[1]), "returns.csv `{c}` goes back: {v:?}");
    }
    let record: launch::train::RunRecord =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!((record.budget_updates, record.starts), (budget, vec![0, ck]));

    // Nothing to resume is an error naming the folder.
    let empty = d.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = Command::new(&expo).args(["train", "--resume", empty.to_str().unwrap()]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("no checkpoint to resume from") && e.contains("empty"), "{e}");
}
