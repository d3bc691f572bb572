//! Separate hosts on one machine (`launcher::netbed::Bed`: network namespaces on a bridge,
//! 198.18.0.0/24, always removed), joined through a Zenoh router, under faults. Needs root, as
//! CI and the developers' shells here are.

use crate::fixture;
use launcher::netbed::Bed;
use proxy::{Faults, Proxy};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// The fault-injecting TCP proxy (delay, loss as retransmissions, stalls, cuts).
mod proxy;

fn bin(name: &str) -> PathBuf {
    launcher::bin_dir().expect("node binaries built").join(name)
}

fn logs_tail(dir: &Path) -> String {
    let mut tail = String::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let t = std::fs::read_to_string(e.path()).unwrap_or_default();
        let last: Vec<&str> = t.lines().rev().take(6).collect();
        tail += &format!("--- {}\n{}\n", e.path().display(), last.into_iter().rev().collect::<Vec<_>>().join("\n"));
    }
    tail
}

/// A network small enough that training moves within seconds on two cores.
const TINY_NET: &str = "input = 42\nchannels = [16, 32, 32]\nhidden = 64";
/// The paper's network (a 7.8 MB weights message).
const PAPER_NET: &str = "input = 84\nchannels = [32, 64, 64]\nhidden = 512";

/// A launch file for client-mode nodes of `prefix` joining through `router`: a tiny network
/// and short episodes, so training moves within seconds on two cores.
fn launch_file(dir: &Path, prefix: &str, router: &str) -> PathBuf {
    launch_file_with(dir, prefix, router, TINY_NET)
}

/// The same with the network `net` (`[train.sac.net]`'s lines).
///
/// No `bus.mode`: every node, and the monitor, is told where the router is and not where to
/// listen, which joins it as a client by default (`BusMode::Auto`); as a peer it would hand
/// its loopback endpoint around and, measured on this bed, train nothing.
fn launch_file_with(dir: &Path, prefix: &str, router: &str, net: &str) -> PathBuf {
    let file = dir.join("launch.toml");
    std::fs::write(
        &file,
        format!(
            r#"
[bus]
prefix = "{prefix}"
connect = ["{router}"]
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
{net}
[train.env]
episode_len = 60
[train.replay]
capacity = 4000
[learner]
publish_every = 5
metrics_every_s = 0.3
[actors]
seq = ["{seq}"]
envs = 2
metrics_every_s = 0.3
"#,
            seq = fixture::hallway().display()
        ),
    )
    .unwrap();
    file
}

/// `actor-0` and `actor-1` on hosts `actor0` and `actor1`, from launch file `f`.
fn spawn_actors(bed: &mut Bed, f: &str, logs: &Path) {
    spawn_actors_via(bed, f, logs, [None, None]);
}

/// The same, actor `i` dialling `connect[i]` instead of the launch file's router.
fn spawn_actors_via(bed: &mut Bed, f: &str, logs: &Path, connect: [Option<String>; 2]) {
    for (i, (host, via)) in ["actor0", "actor1"].iter().zip(connect).enumerate() {
        let name = format!("actor-{i}");
        let seed = (1000 + i).to_string();
        let mut args = vec!["--config", f, "--name", &name, "--seed", &seed];
        if let Some(c) = &via {
            args.extend(["--connect", c]);
        }
        bed.spawn(host, &bin("actor_node"), &args, &logs.join(format!("{name}.log")));
    }
}

#[test]
fn through_a_router_hosts_that_share_no_network_stack_train_and_all_show_in_the_monitor() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut bed = Bed::new("router", &["router", "learner", "actor0", "actor1", "robot"]).unwrap();
    let router = format!("tcp/{}:7447", bed.addr("router"));
    let prefix = "t-bed";
    let file = launch_file(d.path(), prefix, &router);
    let f = file.to_str().unwrap();
    let out = d.path().join("run");
    bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router.log"));
    let learner = bed.spawn(
        "learner",
        &bin("learner_node"),
        &["--config", f, "--name", "learner", "--out", out.to_str().unwrap(), "--updates", "1500"],
        &logs.join("learner.log"),
    );
    spawn_actors(&mut bed, f, &logs);
    let seq = format!("sim:{}", fixture::hallway().display());
    bed.spawn(
        "robot",
        &bin("camera_node"),
        &["--config", f, "--camera", &seq, "--controller", "topic", "--insecure-accept-any-weights", "--fps", "20"],
        &logs.join("camera.log"),
    );
    // `expo monitor` on the robot host, through the router: every node, with the learner's
    // weights at the actors and at the camera.
    let end = Instant::now() + Duration::from_secs(150);
    let seen = loop {
        let m = monitor(&bed, "robot", &router, prefix);
        if ["actor-0", "actor-1", "camera"].iter().all(|n| fig(&m, n, "policy_version") > 0.0)
            && m.get("learner").is_some_and(|v| v["version"].as_f64().is_some())
        {
            break m.into_keys().collect::<Vec<_>>();
        }
        assert!(
            Instant::now() < end,
            "the monitor never saw every node with weights; last:\n{m:?}\n{}",
            logs_tail(&logs)
        );
    };
    assert!(["learner", "actor-0", "actor-1", "camera"].iter().all(|n| seen.contains(&n.to_string())), "{seen:?}");
    // The learner reaches its update budget through the router, and stops by itself.
    let end = Instant::now() + Duration::from_secs(180);
    let status = loop {
        if let Some(s) = bed.exited(learner) {
            break s;
        }
        assert!(Instant::now() < end, "the learner did not reach 1500 updates\n{}", logs_tail(&logs));
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success(), "learner: {status}\n{}", logs_tail(&logs));
    let log = std::fs::read_to_string(logs.join("actor-0.log")).unwrap_or_default();
    assert!(!log.contains("instead of an OpenSyn"), "an actor dialled a locator of another host's loopback:\n{log}");
}

/// Every alive node's figures, as `expo monitor` on `host` reports them through `router`.
fn monitor(bed: &Bed, host: &str, router: &str, prefix: &str) -> std::collections::BTreeMap<String, serde_json::Value> {
    // A client whose router is down waits for it: bounded, so a dead router fails the wait
    // that called this, not the whole run.
    let o = bed.run(
        host,
        Path::new("timeout"),
        &[
            "20",
            bin("expo").to_str().unwrap(),
            "monitor",
            "--once",
            "--json",
            "--connect",
            router,
            "--prefix",
            prefix,
            "--wait",
            "1.2",
        ],
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_default();
    v["nodes"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .into_iter()
        .filter(|n| n["alive"] == true && n["age_s"].as_f64().is_some_and(|a| a < 3.0))
        .filter_map(|n| Some((n["name"].as_str()?.to_string(), n["values"].clone())))
        .collect()
}

/// Waits up to `secs` for `ok` on the monitor's view; the last view.
fn until(
    bed: &Bed,
    router: &str,
    prefix: &str,
    secs: u64,
    what: &str,
    logs: &Path,
    ok: impl Fn(&std::collections::BTreeMap<String, serde_json::Value>) -> bool,
) -> std::collections::BTreeMap<String, serde_json::Value> {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        let m = monitor(bed, "obs", router, prefix);
        if ok(&m) {
            return m;
        }
        assert!(
            Instant::now() < end,
            "timed out after {secs} s waiting for {what}; last view {m:?}\n{}",
            logs_tail(logs)
        );
    }
}

fn fig(m: &std::collections::BTreeMap<String, serde_json::Value>, node: &str, k: &str) -> f64 {
    m.get(node).and_then(|v| v[k].as_f64()).unwrap_or(-1.0)
}

#[test]
fn a_partitioned_actor_and_a_restarted_router_heal_by_themselves() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut bed = Bed::new("faults", &["router", "learner", "actor0", "actor1", "obs"]).unwrap();
    let router = format!("tcp/{}:7447", bed.addr("router"));
    let prefix = "t-faults";
    let file = launch_file(d.path(), prefix, &router);
    let f = file.to_str().unwrap();
    let out = d.path().join("run");
    let mut r = bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router.log"));
    let learner_args = ["--config", f, "--name", "learner", "--out", out.to_str().unwrap()];
    let mut learner = bed.spawn("learner", &bin("learner_node"), &learner_args, &logs.join("learner.log"));
    spawn_actors(&mut bed, f, &logs);
    let both = |m: &std::collections::BTreeMap<String, serde_json::Value>| {
        fig(m, "learner", "updates") > 0.0
            && fig(m, "actor-0", "policy_version") > 0.0
            && fig(m, "actor-1", "policy_version") > 0.0
    };
    let before = until(&bed, &router, prefix, 120, "training with both actors", &logs, |m| {
        both(m) && fig(m, "actor-1", "steps") > 0.0 && fig(m, "learner", "received.actor-1") > 0.0
    });
    let (u0, a0, s1) =
        (fig(&before, "learner", "updates"), fig(&before, "actor-0", "steps"), fig(&before, "actor-1", "steps"));
    let r1 = fig(&before, "learner", "received.actor-1");

    // actor1's host cut off for 10 s: the learner goes on with actor0.
    bed.link("actor1", false).unwrap();
    let t = Instant::now();
    // Past the monitor's 3 s age limit, the newest view of the cut's last 6 s (a view that saw
    // no node at all is a monitor that heard nothing in its wait on a loaded machine: the next
    // one is taken).
    std::thread::sleep(Duration::from_secs(4));
    let mut during = Default::default();
    while t.elapsed() < Duration::from_secs(9) {
        let m = monitor(&bed, "obs", &router, prefix);
        if !m.is_empty() {
            during = m;
        }
    }
    assert!(fig(&during, "learner", "updates") > u0, "the learner stopped while an actor was cut off: {during:?}");
    assert!(fig(&during, "actor-0", "steps") > a0, "the other actor stopped: {during:?}");
    assert!(!during.contains_key("actor-1"), "actor-1 still reports while cut off: the cut did not happen");
    while t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(100));
    }
    bed.link("actor1", true).unwrap();
    // It resumes by itself: it steps on, and the learner takes its transitions again.
    let healed = until(&bed, &router, prefix, 90, "the cut-off actor to resume by itself", &logs, |m| {
        fig(m, "actor-1", "steps") > s1 && fig(m, "learner", "received.actor-1") > r1
    });
    eprintln!(
        "partition healed: learner dropped {} stale transitions, version {}, lag of actor-1 {}",
        fig(&healed, "learner", "dropped_lag"),
        fig(&healed, "learner", "version"),
        fig(&healed, "learner", "lag.actor-1")
    );

    // The router killed and started again: every node reconnects, training goes on.
    let at = monitor(&bed, "obs", &router, prefix);
    bed.kill(r);
    std::thread::sleep(Duration::from_secs(2));
    r = bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router-2.log"));
    let (u, v0, v1) =
        (fig(&at, "learner", "updates"), fig(&at, "actor-0", "policy_version"), fig(&at, "actor-1", "policy_version"));
    let back = until(&bed, &router, prefix, 120, "every node back after the router restart", &logs, |m| {
        fig(m, "learner", "updates") > u
            && fig(m, "actor-0", "policy_version") > v0
            && fig(m, "actor-1", "policy_version") > v1
    });

    // The learner killed while the actors run, started again from its checkpoint: its versions
    // go on from there (not from 0), and the actors take the new run's weights.
    let (version, run) = (fig(&back, "learner", "version"), fig(&back, "learner", "run"));
    bed.kill(learner);
    learner = bed.spawn("learner", &bin("learner_node"), &learner_args, &logs.join("learner-2.log"));
    let again = until(&bed, &router, prefix, 120, "the restarted learner's weights at both actors", &logs, |m| {
        fig(m, "learner", "run") != run
            && fig(m, "learner", "version") > version
            && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "policy_version") > version)
    });
    let log = std::fs::read_to_string(logs.join("learner-2.log")).unwrap_or_default();
    assert!(log.contains("resumed from"), "the restarted learner did not resume from its checkpoint:\n{log}");
    eprintln!("learner restarted: version {version} before, {} after", fig(&again, "learner", "version"));
    bed.kill(learner);
    bed.kill(r);
}

#[test]
fn delay_loss_stalls_and_cuts_on_the_actor_side_slow_training_but_never_stop_or_corrupt_it() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut bed = Bed::new("lossy", &["router", "learner", "actor0", "actor1", "obs"]).unwrap();
    let router = format!("tcp/{}:7447", bed.addr("router"));
    let prefix = "t-lossy";
    let file = launch_file(d.path(), prefix, &router);
    let f = file.to_str().unwrap();
    // Each actor host reaches the router through a proxy on its own host: 20 ms each way on
    // both; on actor0 one read in 20 also waits a retransmission timeout (a lossy link), actor1's
    // is stalled and then cut below.
    let upstream = format!("{}:7447", bed.addr("router"));
    let p0 = Proxy::start(&bed.ns("actor0"), "127.0.0.1:17447", &upstream, Faults::delay(20).lossy(0.05), 1);
    let p1 = Proxy::start(&bed.ns("actor1"), "127.0.0.1:17447", &upstream, Faults::delay(20), 2);
    bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router.log"));
    let out = d.path().join("run");
    bed.spawn(
        "learner",
        &bin("learner_node"),
        &["--config", f, "--name", "learner", "--out", out.to_str().unwrap()],
        &logs.join("learner.log"),
    );
    spawn_actors_via(&mut bed, f, &logs, [Some(p0.endpoint()), Some(p1.endpoint())]);
    let received = |m: &std::collections::BTreeMap<String, serde_json::Value>, a: &str| {
        fig(m, "learner", &format!("received.{a}"))
    };
    let start = until(&bed, &router, prefix, 150, "training with both actors behind their proxies", &logs, |m| {
        fig(m, "learner", "updates") > 0.0
            && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "policy_version") > 0.0 && received(m, a) > 0.0)
    });

    // 20 s of delayed and lossy links: training goes on, both actors' transitions come in, and
    // their policy lag (versions between the acting policy and the learner's) stays bounded.
    let mut lags = Vec::new();
    let t = Instant::now();
    let mut m = start.clone();
    while t.elapsed() < Duration::from_secs(20) {
        m = monitor(&bed, "obs", &router, prefix);
        lags.extend(["actor-0", "actor-1"].iter().map(|a| fig(&m, "learner", &format!("lag.{a}"))));
    }
    for (k, what) in [("updates", "learner updates"), ("version", "weights versions")] {
        assert!(fig(&m, "learner", k) > fig(&start, "learner", k), "{what} stopped on delayed links: {m:?}");
    }
    for a in ["actor-0", "actor-1"] {
        assert!(received(&m, a) > received(&start, a), "no transitions from {a} on a delayed link: {m:?}");
        assert!(fig(&m, a, "policy_version") > fig(&start, a, "policy_version"), "{a} took no new weights: {m:?}");
    }
    let max_lag = lags.iter().cloned().fold(0.0, f64::max);
    assert!(max_lag < MAX_LAG_VERSIONS, "policy lag {max_lag} versions on a 20 ms link (samples {lags:?})");
    assert!(p0.stats().2 > 0, "the lossy proxy held nothing back: the loss never happened");

    // actor1's link stalled 6 s (open, forwarding nothing): the learner goes on with actor0,
    // and actor1 carries on by itself when the link moves again.
    let before = monitor(&bed, "obs", &router, prefix);
    p1.stall(true);
    std::thread::sleep(Duration::from_secs(6));
    let during = monitor(&bed, "obs", &router, prefix);
    p1.stall(false);
    assert!(
        fig(&during, "learner", "updates") > fig(&before, "learner", "updates"),
        "a stalled actor stalled the learner"
    );
    assert!(received(&during, "actor-0") > received(&before, "actor-0"), "actor-0 stopped while actor-1 stalled");
    let r1 = received(&during, "actor-1");
    let resumed = until(&bed, &router, prefix, 60, "actor-1 to resume after its stall", &logs, |m| {
        received(m, "actor-1") > r1 && fig(m, "actor-1", "policy_version") > fig(&during, "actor-1", "policy_version")
    });

    // Its connection cut (reset): the actor's session dials again by itself and resumes.
    let (conns, _, _) = p1.stats();
    p1.cut();
    let r1 = received(&resumed, "actor-1");
    let after = until(&bed, &router, prefix, 90, "actor-1 to dial again after a cut", &logs, |m| {
        p1.stats().0 > conns && received(m, "actor-1") > r1
    });
    // Nothing the faults did reads as a bad message anywhere.
    for n in ["learner", "actor-0", "actor-1"] {
        assert_eq!(fig(&after, n, "bad_messages"), 0.0, "{n} counted bad messages: {after:?}");
    }
    for a in ["actor-0", "actor-1"] {
        assert_eq!(fig(&after, a, "weights_rejected"), 0.0, "{a} rejected weights: {after:?}");
    }
    eprintln!(
        "faulty links: policy lag max {max_lag:.1} versions (samples {lags:?}); after stall and cut: lag {} / {}, \
         stale dropped {}; proxies (connections, bytes, late reads): actor0 {:?}, actor1 {:?}",
        fig(&after, "learner", "lag.actor-0"),
        fig(&after, "learner", "lag.actor-1"),
        fig(&after, "learner", "dropped_lag"),
        p0.stats(),
        p1.stats()
    );
}

/// The policy lag the faults test allows: with `in_flight` = 64 steps per actor (the default)
/// and `publish_every` = 5, the versions an actor's transitions can trail by are bounded by the
/// credit window; a link whose queues grew without bound would pass this within seconds.
const MAX_LAG_VERSIONS: f64 = 100.0;

/// Learner updates per second over `secs`, from the monitor on `obs`; and the last view.
fn update_rate(
    bed: &Bed,
    router: &str,
    prefix: &str,
    secs: u64,
) -> (f64, std::collections::BTreeMap<String, serde_json::Value>) {
    let (t0, m0) = (Instant::now(), monitor(bed, "obs", router, prefix));
    std::thread::sleep(Duration::from_secs(secs));
    let m1 = monitor(bed, "obs", router, prefix);
    let du = fig(&m1, "learner", "updates") - fig(&m0, "learner", "updates");
    (du / t0.elapsed().as_secs_f64(), m1)
}

#[test]
fn a_robot_on_a_20_mbit_link_pulls_paper_size_weights_without_slowing_the_learner() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut bed = Bed::new("wifi", &["router", "learner", "actor0", "actor1", "robot", "obs"]).unwrap();
    bed.shape("robot", "20mbit").unwrap();
    let router = format!("tcp/{}:7447", bed.addr("router"));
    let prefix = "t-wifi";
    let file = launch_file_with(d.path(), prefix, &router, PAPER_NET);
    let f = file.to_str().unwrap();
    let out = d.path().join("run");
    bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router.log"));
    bed.spawn(
        "learner",
        &bin("learner_node"),
        &["--config", f, "--name", "learner", "--out", out.to_str().unwrap()],
        &logs.join("learner.log"),
    );
    spawn_actors(&mut bed, f, &logs);
    until(&bed, &router, prefix, 180, "training the paper's network with both actors", &logs, |m| {
        fig(m, "learner", "updates") > 0.0 && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "policy_version") > 0.0)
    });
    // The learner's pace with no robot.
    let (alone, _) = update_rate(&bed, &router, prefix, 15);

    // The robot on its 20 Mbit/s link pulls the weights a piece at a time.
    let seq = format!("sim:{}", fixture::hallway().display());
    let camera_args = ["--config", f, "--camera", &seq, "--controller", "topic", "--insecure-accept-any-weights"];
    let mut pulling = camera_args.to_vec();
    pulling.extend(["--fps", "20", "--weights-pull"]);
    bed.spawn("robot", &bin("camera_node"), &pulling, &logs.join("camera.log"));
    let first = until(&bed, &router, prefix, 120, "the first weights pulled over 20 Mbit/s", &logs, |m| {
        fig(m, "camera", "policy_version") > 0.0
    });
    let (with_robot, m) = update_rate(&bed, &router, prefix, 15);
    let again = until(&bed, &router, prefix, 60, "a newer version pulled", &logs, |m| {
        fig(m, "camera", "policy_version") > fig(&first, "camera", "policy_version")
    });
    // Telemetry kept flowing up the same link while weights came down it.
    assert!(fig(&again, "camera", "frames") > fig(&m, "camera", "frames"), "camera telemetry stopped: {again:?}");
    assert!(fig(&again, "camera", "fps") > 10.0, "the camera loop slowed on a slow link: {again:?}");
    assert_eq!(fig(&again, "camera", "weights_rejected"), 0.0, "pulled weights were rejected: {again:?}");
    let (broadcast_s, bytes) = (fig(&again, "camera", "weights_pull_s"), fig(&again, "camera", "weights_pull_bytes"));
    eprintln!(
        "20 Mbit/s robot: a {:.2} MB weights message pulled in {broadcast_s:.2} s ({} pulls, {} failed); \
         learner {alone:.2} updates/s alone, {with_robot:.2} with the robot pulling",
        bytes / 1e6,
        fig(&again, "camera", "weights_pulls"),
        fig(&again, "camera", "weights_pull_failed"),
    );
    assert!(
        with_robot >= 0.5 * alone,
        "the slow robot slowed the learner: {with_robot:.2} updates/s with it, {alone:.2} without"
    );
    assert!(bytes > 7e6, "not the paper's network: {bytes} bytes");
    assert!(broadcast_s >= bytes * 8.0 / 20e6 * 0.9, "{broadcast_s} s is faster than the link: the cap is not on");
}

/// One of `configs/zenoh/`'s examples with its certificates from `tls` and its own as `cert`'s,
/// written into `dir`.
fn example_config(dir: &Path, example: &str, tls: &Path, cert: &str) -> PathBuf {
    let f = dir.join(format!("{cert}-{example}"));
    std::fs::write(&f, fixture::zenoh_example(example, tls, cert)).unwrap();
    f
}

#[test]
fn a_robot_over_mutual_tls_to_the_router_takes_signed_weights_and_a_stranger_cannot_join() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut bed = Bed::new("mtls", &["router", "learner", "actor0", "robot", "stranger", "obs"]).unwrap();
    let (tls, other) = (d.path().join("tls"), d.path().join("other-ca"));
    let san = vec![bed.addr("router")];
    let names = ["router", "robot"].map(String::from).to_vec();
    launch::tls::init(&launch::tls::TlsInitArgs { out: tls.clone(), names: names.clone(), san: san.clone() }).unwrap();
    // A certificate of the right name, signed by another CA.
    launch::tls::init(&launch::tls::TlsInitArgs { out: other.clone(), names, san }).unwrap();
    let keys = d.path().join("keys");
    let k = Command::new(bin("expo")).args(["keys", "generate", "--out", keys.to_str().unwrap()]).output().unwrap();
    assert!(k.status.success(), "{}", String::from_utf8_lossy(&k.stderr));

    let router = format!("tcp/{}:7447", bed.addr("router"));
    let router_tls = format!("tls/{}:7448", bed.addr("router"));
    let rcfg = example_config(d.path(), "router-mtls.json5", &tls, "router");
    let rc = rcfg.to_str().unwrap();
    bed.spawn(
        "router",
        &bin("expo"),
        &["router", "--listen", &router, "--listen", &router_tls, "--zenoh-config", rc],
        &logs.join("router.log"),
    );
    let prefix = "t-mtls";
    let file = launch_file(d.path(), prefix, &router);
    // The weights in the smaller wire form (int16 rows), signed: what is signed is what loads.
    let text = std::fs::read_to_string(&file).unwrap().replace("[learner]\n", "[learner]\nweights_wire = \"q16\"\n");
    std::fs::write(&file, text).unwrap();
    let f = file.to_str().unwrap();
    let out = d.path().join("run");
    let key = keys.join("learner.key");
    bed.spawn(
        "learner",
        &bin("learner_node"),
        &["--config", f, "--name", "learner", "--out", out.to_str().unwrap(), "--signing-key", key.to_str().unwrap()],
        &logs.join("learner.log"),
    );
    bed.spawn("actor0", &bin("actor_node"), &["--config", f, "--name", "actor-0"], &logs.join("actor-0.log"));
    // The robot: a client over mutual TLS only, trusting the learner's key, pulling.
    let seq = format!("sim:{}", fixture::hallway().display());
    let public = keys.join("learner.pub");
    let camera = |name: &str, zcfg: &Path| {
        [
            "--config",
            f,
            "--name",
            name,
            "--camera",
            &seq,
            "--controller",
            "topic",
            "--weights-pull",
            "--fps",
            "20",
            "--trust",
            public.to_str().unwrap(),
            "--connect",
            &router_tls,
            "--zenoh-config",
            zcfg.to_str().unwrap(),
        ]
        .map(String::from)
    };
    let good = camera("camera", &example_config(d.path(), "robot-client-mtls.json5", &tls, "robot"));
    let good: Vec<&str> = good.iter().map(String::as_str).collect();
    bed.spawn("robot", &bin("camera_node"), &good, &logs.join("camera.log"));
    let bad_dir = d.path().join("stranger");
    std::fs::create_dir_all(&bad_dir).unwrap();
    // It trusts the cluster's CA (the router's certificate checks out), but shows its own
    // CA's certificate: the router's mutual TLS is what must turn it away.
    let stranger_cfg = example_config(&bad_dir, "robot-client-mtls.json5", &other, "robot");
    let text = std::fs::read_to_string(&stranger_cfg).unwrap();
    let ca = |dir: &Path| dir.join("ca.pem").display().to_string();
    std::fs::write(&stranger_cfg, text.replace(&ca(&other), &ca(&tls))).unwrap();
    let bad = camera("stranger", &stranger_cfg);
    let bad: Vec<&str> = bad.iter().map(String::as_str).collect();
    bed.spawn("stranger", &bin("camera_node"), &bad, &logs.join("stranger.log"));

    let m = until(&bed, &router, prefix, 150, "signed weights at the robot over mutual TLS", &logs, |m| {
        fig(m, "camera", "policy_version") > 0.0 && fig(m, "learner", "version") > 0.0
    });
    assert_eq!(fig(&m, "camera", "policy_run"), fig(&m, "learner", "run"), "the robot runs another run's weights");
    assert_eq!(fig(&m, "camera", "weights_rejected"), 0.0, "the learner's signed weights were refused: {m:?}");
    let m = until(&bed, &router, prefix, 60, "q16 weights at the actor", &logs, |m| {
        fig(m, "actor-0", "policy_version") > 0.0
    });
    assert_eq!(fig(&m, "actor-0", "weights_rejected"), 0.0, "the actor refused q16 weights: {m:?}");
    std::thread::sleep(Duration::from_secs(3));
    let m = monitor(&bed, "obs", &router, prefix);
    assert!(m.contains_key("camera"), "{m:?}");
    assert!(!m.contains_key("stranger"), "a certificate of another CA joined through the router: {m:?}");
}

#[test]
fn bench_cluster_measures_across_hosts_and_the_router_fans_weights_out() {
    let o = Command::new(bin("expo")).args(["bench", "cluster", "--seconds", "3", "--json"]).output().unwrap();
    assert!(o.status.success(), "expo bench cluster: {}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let f = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"));
    assert!(f("cluster_ingest_per_s") > 0.0 && f("cluster_weights_broadcast_ms") > 0.0, "{v}");
    // Every transition is one 84x84 frame (7056 bytes) and its fields, framed: what went on the
    // actors' links per transition is that, not a fraction (puts never sent) or a multiple. (The
    // last few batches put as the learner host leaves are counted but may not go out: 2%.)
    let b = f("cluster_bytes_per_transition");
    assert!((7056.0 * 0.98..7056.0 * 1.1).contains(&b), "{b} bytes per transition on the wire");
    // The learner sends each broadcast once: the router fans it out to the 4 subscribers.
    let ratio = f("cluster_learner_bytes_4_over_1");
    assert!(ratio < 1.5, "the learner host sent {ratio} times the bytes for 4 subscribers as for 1");
    assert!(f("cluster_learner_bytes_per_broadcast_1_subscriber") >= f("cluster_weights_bytes"), "{v}");
}

/// On-target frames of a camera's `--telemetry-csv`: the share of frames a controller steered
/// (no burst's) whose mean intensity is within 0.2 of mid-grey, for policy versions in
/// `versions`; with the frames counted.
fn on_target(csv: &Path, versions: impl Fn(u64) -> bool) -> (f64, usize) {
    let text = std::fs::read_to_string(csv).unwrap_or_default();
    let means: Vec<f64> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            let version: u64 = c.get(7)?.parse().ok()?;
            (versions(version) && c.get(11) == Some(&"0")).then(|| c[3].parse().ok())?
        })
        .collect();
    let on = means.iter().filter(|m| (*m - 0.5).abs() <= 0.2).count();
    (on as f64 / means.len().max(1) as f64, means.len())
}

/// The paper's loop closed with no human step: a robot (a simulated camera on a scene the
/// learner never trained on, behind a 20 Mbit/s cap) collects bursts and uploads them, signed,
/// to the dataset store on the learner's host; both actors take the sequences in while they
/// run; the robot pulls newer weights trained on them. The robot's link goes down in the
/// middle of an upload and comes back: the sequence arrives whole, once. The on-target share of
/// the robot's frames is reported before and after.
#[test]
fn a_robot_closes_the_loop_over_a_20_mbit_link_that_drops_mid_upload() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let keys = d.path().join("keys");
    let (robot_key, robot_pub) = policy::signing::generate(&keys, "robot1").unwrap();
    let (store_key, store_pub) = policy::signing::generate(&keys, "store").unwrap();
    let mut bed = Bed::new("loop", &["router", "learner", "actor0", "actor1", "robot", "obs"]).unwrap();
    bed.shape("robot", "20mbit").unwrap();
    let router = format!("tcp/{}:7447", bed.addr("router"));
    let prefix = "t-loop";
    let file = launch_file(d.path(), prefix, &router);
    let mut text = std::fs::read_to_string(&file).unwrap();
    text += &format!(
        "new_data_share = 0.5\ndataset_cache = \"{}\"\ntrust_store = \"{}\"\n",
        d.path().join("cache").display(),
        store_pub.display()
    );
    std::fs::write(&file, text).unwrap();
    let f = file.to_str().unwrap();
    let store_dir = d.path().join("store");
    bed.spawn("router", &bin("expo"), &["router", "--listen", &router], &logs.join("router.log"));
    let out = d.path().join("run");
    bed.spawn(
        "learner",
        &bin("learner_node"),
        &["--config", f, "--name", "learner", "--out", out.to_str().unwrap()],
        &logs.join("learner.log"),
    );
    let store_args = [
        "dataset",
        "serve",
        "--config",
        f,
        "--name",
        "store",
        "--dir",
        store_dir.to_str().unwrap(),
        "--key",
        store_key.to_str().unwrap(),
        "--robots",
    ];
    let mut store_args = store_args.to_vec();
    store_args.push(robot_pub.to_str().unwrap());
    bed.spawn("learner", &bin("expo"), &store_args, &logs.join("store.log"));
    spawn_actors(&mut bed, f, &logs);
    until(&bed, &router, prefix, 180, "training with both actors and the store up", &logs, |m| {
        fig(m, "learner", "updates") > 0.0
            && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "policy_version") > 0.0)
            && m.contains_key("store")
    });

    // The robot: a scene the learner never trained on (a tunnel; it trains on the hallway).
    let scene = format!("sim:{}", fixture::scene("tunnel", 12).display());
    let (spool, csv) = (d.path().join("spool"), d.path().join("robot.csv"));
    let robot = [
        "--config",
        f,
        "--camera",
        &scene,
        "--controller",
        "topic",
        "--insecure-accept-any-weights",
        "--weights-pull",
        "--fps",
        "20",
        "--name",
        "robot1",
        "--collect",
        "burst:3,every:15",
        "--spool",
        spool.to_str().unwrap(),
        "--robot-key",
        robot_key.to_str().unwrap(),
        "--store-key",
        store_pub.to_str().unwrap(),
        "--upload-kbps",
        "4000",
        "--telemetry-csv",
        csv.to_str().unwrap(),
    ];
    bed.spawn("robot", &bin("camera_node"), &robot, &logs.join("robot.log"));
    let first =
        until(&bed, &router, prefix, 120, "the robot's first sequence in the store and at both actors", &logs, |m| {
            fig(m, "store", "dataset_sequences") >= 1.0
                && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "new_sequences") >= 1.0)
        });
    let version_at_data = fig(&first, "learner", "version");

    // The link down in the middle of an upload, 15 s (past the upload's 10 s answer timeout and
    // Zenoh's 10 s lease: the attempt fails and the session is lost), then up: the robot
    // offers again and resumes where the store stands.
    let during =
        until(&bed, &router, prefix, 90, "an upload under way", &logs, |m| fig(m, "robot1", "upload_active") > 0.0);
    let held = fig(&during, "store", "dataset_sequences");
    bed.link("robot", false).unwrap();
    std::thread::sleep(Duration::from_secs(15));
    bed.link("robot", true).unwrap();
    let after =
        until(&bed, &router, prefix, 120, "the interrupted sequence stored after the link came back", &logs, |m| {
            fig(m, "robot1", "upload_link_failures") >= 1.0 && fig(m, "store", "dataset_sequences") > held
        });
    // Whole, once: every stored sequence loads, names are unique, nothing is left staged, and
    // at most the one chunk in flight when the link went was sent twice.
    let stored: Vec<_> = std::fs::read_dir(&store_dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name() != ".staging")
        .map(|e| e.path())
        .collect();
    for s in &stored {
        let sq = imaging::dataset::Sequence::open(s).unwrap_or_else(|e| panic!("{}: {e}", s.display()));
        assert_eq!(sq.len(), 3, "{}", s.display());
    }
    let dup = fig(&after, "store", "store_duplicate_chunks");
    assert!(dup <= 1.0, "{dup} chunks sent twice across the cut: {after:?}");
    eprintln!(
        "after the cut: {} attempts lost on the link, {} chunks sent twice, {} sequences stored",
        fig(&after, "robot1", "upload_link_failures"),
        dup,
        fig(&after, "store", "dataset_sequences")
    );
    assert_eq!(fig(&after, "store", "store_chunks_refused"), 0.0);

    // Newer weights trained with the robot's data reach the robot.
    let swapped = until(&bed, &router, prefix, 180, "weights trained on the robot's data at the robot", &logs, |m| {
        fig(m, "robot1", "policy_version") > version_at_data + 10.0
            && ["actor-0", "actor-1"].iter().all(|a| fig(m, a, "new_data_share") > 0.0)
    });
    std::thread::sleep(Duration::from_secs(5));
    let deployed = fig(&swapped, "robot1", "policy_version");
    let (before, n_before) = on_target(&csv, |v| v <= version_at_data as u64);
    let (after_share, n_after) = on_target(&csv, |v| v >= deployed as u64);
    let kbps = fig(&swapped, "robot1", "upload_bytes") * 8.0 / 1e3;
    eprintln!(
        "the loop: {} sequences stored ({:.1} MB), {} chunks sent twice across a 15 s cut; actors' new-data \
         share {:.2} / {:.2}; on-target frames at the robot {before:.2} ({n_before} frames, policy <= v{version_at_data}) \
         before, {after_share:.2} ({n_after} frames, policy >= v{deployed}) after; {kbps:.0} kbit uploaded; \
         {} frames off target for {} bursts",
        fig(&swapped, "store", "dataset_sequences"),
        fig(&swapped, "store", "dataset_bytes") / 1e6,
        dup,
        fig(&swapped, "actor-0", "new_data_share"),
        fig(&swapped, "actor-1", "new_data_share"),
        fig(&swapped, "robot1", "collect_frames"),
        fig(&swapped, "robot1", "collect_bursts"),
    );
    assert!(n_before > 0 && n_after > 0, "frames before {n_before}, after {n_after}");
    assert_eq!(fig(&swapped, "robot1", "upload_refused"), 0.0);
}

/// What the upload gets of a robot's 20 Mbit/s link, measured on the link itself (the robot
/// host's transmitted bytes): unpaced with a backlog of bursts in the spool, it fills most of
/// the link and no more than the cap lets through.
#[test]
fn an_unpaced_upload_fills_a_20_mbit_link_to_its_cap() {
    let d = fixture::tempdir();
    let logs = d.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let (robot_key, robot_pub) = policy::signing::generate(&d.path().join("keys"), "robot1").unwrap();
    let (store_key, store_pub) = policy::signing::generate(&d.path().join("keys"), "store").unwrap();
    let mut bed = Bed::new("cap", &["store", "robot"]).unwrap();
    bed.shape("robot", "20mbit").unwrap();
    let store = format!("tcp/{}:7447", bed.addr("store"));
    let prefix = "t-cap";
    let store_dir = d.path().join("store");
    let spool = d.path().join("spool");
    bed.spawn(
        "store",
        &bin("expo"),
        &[
            "dataset",
            "serve",
            "--listen",
            &store,
            "--prefix",
            prefix,
            "--dir",
            store_dir.to_str().unwrap(),
            "--key",
            store_key.to_str().unwrap(),
            "--robots",
            robot_pub.to_str().unwrap(),
        ],
        &logs.join("store.log"),
    );
    let scene = format!("sim:{}", fixture::hallway().display());
    bed.spawn(
        "robot",
        &bin("camera_node"),
        &[
            "--connect",
            &store,
            "--prefix",
            prefix,
            "--name",
            "robot1",
            "--camera",
            &scene,
            "--controller",
            "builtin",
            "--fps",
            "30",
            "--collect",
            "burst:3,every:0.5",
            "--spool",
            spool.to_str().unwrap(),
            "--robot-key",
            robot_key.to_str().unwrap(),
            "--store-key",
            store_pub.to_str().unwrap(),
            "--upload-kbps",
            "0",
        ],
        &logs.join("robot.log"),
    );
    // A backlog first: bursts come faster (about 28 Mbit/s of PNG) than the link takes them.
    let waiting = || {
        std::fs::read_dir(&spool)
            .map(|r| r.flatten().filter(|e| e.path().join("collected.json").is_file()).count())
            .unwrap_or(0)
    };
    let end = Instant::now() + Duration::from_secs(90);
    while waiting() < 3 {
        assert!(Instant::now() < end, "no backlog in the spool after 90 s\n{}", logs_tail(&logs));
        std::thread::sleep(Duration::from_millis(200));
    }
    let stored_before = std::fs::read_dir(&store_dir).map(|r| r.count()).unwrap_or(0);
    let (t0, tx0) = (Instant::now(), bed.tx_bytes("robot"));
    std::thread::sleep(Duration::from_secs(10));
    let kbps = (bed.tx_bytes("robot") - tx0) as f64 * 8.0 / t0.elapsed().as_secs_f64() / 1e3;
    let stored = std::fs::read_dir(&store_dir).map(|r| r.count()).unwrap_or(0);
    eprintln!("an unpaced upload through a 20 Mbit/s cap: {kbps:.0} kbit/s on the robot's link, {} sequences stored meanwhile", stored - stored_before);
    assert!(stored > stored_before, "nothing stored while uploading\n{}", logs_tail(&logs));
    assert!(kbps >= 10_000.0, "the upload took only {kbps:.0} kbit/s of a 20 Mbit/s link");
    assert!(kbps <= 21_000.0, "{kbps:.0} kbit/s through a 20 Mbit/s cap: the cap is not on");
}
