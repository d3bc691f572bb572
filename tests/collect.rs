//! The robot's brackets back to the learner's host over Zenoh: a camera node collecting bursts
//! on a simulated camera, its spool uploaded, signed, to `expo dataset serve` in another Zenoh
//! session; the store keeps each burst as a whole sequence with its provenance and announces
//! it; the frames of a burst are marked on the bus.

use crate::fixture;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use wire::{keys, Message};

/// The store's key pair under `dir/keys`: its secret half and its public half.
pub fn store_keys(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    policy::signing::generate(&dir.join("keys"), "store").unwrap()
}

fn serve_args(dir: &Path, key: &Path, robots: &[&Path], ep: &str, prefix: &str) -> launch::dataset::ServeArgs {
    use clap::Parser;
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        a: launch::dataset::ServeArgs,
    }
    let mut v =
        vec!["serve".to_string(), "--dir".into(), dir.display().to_string(), "--key".into(), key.display().to_string()];
    v.extend([
        "--listen".into(),
        ep.into(),
        "--prefix".into(),
        prefix.into(),
        "--metrics-every-s".into(),
        "0.2".into(),
    ]);
    for r in robots {
        v.extend(["--robots".into(), r.display().to_string()]);
    }
    Cli::try_parse_from(v).unwrap().a
}

#[test]
fn a_robot_collects_bursts_and_the_store_keeps_each_whole_with_its_provenance() {
    use clap::Parser;
    let d = fixture::tempdir();
    let (_, robot_pub) = policy::signing::generate(&d.path().join("keys"), "robot1").unwrap();
    let robot_key = d.path().join("keys/robot1.key");
    let store_dir = d.path().join("store");
    let spool = d.path().join("spool");
    let prefix = "collect-t";
    let ep = bus::free_loopback_endpoint().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (store_key, store_pub) = store_keys(d.path());
    let sa = serve_args(&store_dir, &store_key, &[&robot_pub], &ep, prefix);
    let st = stop.clone();
    let store = std::thread::spawn(move || launch::dataset::serve(&sa, &st));

    // The learner's side listens too: every announcement and every frame's mark.
    let cfg = bus::BusConfig { prefix: prefix.into(), connect: vec![ep.clone()], ..Default::default() };
    let watcher = bus::Bus::open_within(&cfg, Duration::from_secs(10)).unwrap();
    let announced = Arc::new(Mutex::new(Vec::new()));
    let a2 = announced.clone();
    let _ann = watcher
        .subscribe(&keys::all_dataset_new(prefix), bus::counter(), move |_, m| {
            if let Message::Dataset(e) = m {
                a2.lock().unwrap().push(e);
            }
        })
        .unwrap();
    let (marked, plain) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let (m2, p2) = (marked.clone(), plain.clone());
    let _img = watcher
        .subscribe(&keys::image(prefix, "robot1"), bus::counter(), move |_, m| {
            if let Message::Image(f) = m {
                if f.collecting { &m2 } else { &p2 }.fetch_add(1, Ordering::Relaxed);
            }
        })
        .unwrap();

    // An actor already running on the launch file's sequence takes the robot's in as they come.
    let launch = d.path().join("launch.toml");
    std::fs::write(&launch, actor_launch(fixture::hallway(), prefix, &d.path().join("cache"))).unwrap();
    let actor_stop = Arc::new(AtomicBool::new(false));
    let actor_args = actor_node::Args {
        bus: node::BusArgs {
            config: Some(launch),
            name: Some("actor-0".into()),
            connect: vec![ep.clone()],
            ..Default::default()
        },
        seq: vec![],
        envs: Some(2),
        seed: Some(5),
        steps: None,
        trust_store: Some(store_pub.clone()),
    };
    let (st2, actor_metrics) = (actor_stop.clone(), Arc::new(Mutex::new(None::<wire::Metrics>)));
    let am = actor_metrics.clone();
    let _am = watcher
        .subscribe(&keys::metrics(prefix, "actor-0"), bus::counter(), move |_, m| {
            if let Message::Metrics(m) = m {
                *am.lock().unwrap() = Some(m);
            }
        })
        .unwrap();
    let actor = std::thread::spawn(move || actor_node::run(actor_args, st2));

    let seq = fixture::hallway().display().to_string();
    let (spool_s, key_s) = (spool.display().to_string(), robot_key.display().to_string());
    let store_pub_s = store_pub.display().to_string();
    let argv = [
        "camera_node",
        "--camera",
        &format!("sim:{seq}"),
        "--sim-size",
        "128x96",
        "--fps",
        "60",
        "--frames",
        "150",
        "--command-latency",
        "1",
        "--collect",
        "burst:2,every:0.8",
        "--spool",
        &spool_s,
        "--robot-key",
        &key_s,
        "--store-key",
        &store_pub_s,
        "--upload-kbps",
        "0",
        "--upload-wait-s",
        "30",
        "--publish",
        "--name",
        "robot1",
        "--prefix",
        prefix,
        "--connect",
        &ep,
    ];
    let a = camera_node::Args::try_parse_from(argv).unwrap();
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    let c = &s.collect;
    eprintln!("{c:?}");
    assert!(c.collect_bursts_written >= 2, "150 frames at 60 fps with a burst every 0.8 s: {c:?}");
    assert_eq!(c.upload_sequences, c.collect_bursts_written, "every burst written reached the store: {c:?}");
    assert_eq!((c.upload_chunks_refused, c.upload_refused, c.spool_dropped), (0, 0, 0), "{c:?}");
    assert!(std::fs::read_dir(&spool).unwrap().flatten().all(|e| e.file_name() == ".partial"), "the spool is empty");
    // A burst of 2 brackets costs the controlled stream its 10 frames and the latency's tail,
    // and a few more where a frame came before the camera showed the exposure asked for.
    let per_burst = c.collect_frames_per_burst;
    assert!((11.0..=11.0 + 10.0).contains(&per_burst), "{per_burst} frames off target per burst: {c:?}");
    assert!(c.collect_png_ratio > 0.0 && c.collect_png_ratio < 1.0, "PNG compresses the 16-bit frames: {c:?}");

    // The store holds each burst whole, in the paper's layout, with its provenance.
    let got = bus::wait_until(Duration::from_secs(5), || announced.lock().unwrap().len() as u64 >= c.upload_sequences);
    assert!(got, "announcements: {:?}", announced.lock().unwrap());
    let entries: Vec<wire::DatasetEntry> = watcher
        .request(&keys::dataset_list(prefix), &[], Duration::from_secs(5))
        .unwrap()
        .iter()
        .filter_map(|b| match wire::decode(b) {
            Ok(Message::Dataset(e)) => Some(e),
            _ => None,
        })
        .collect();
    assert_eq!(entries.len() as u64, c.upload_sequences, "{entries:?}");
    for e in &entries {
        assert_eq!((e.robot.as_str(), e.brackets, e.frames, e.policy_version), ("robot1", 2, 10, None), "{e:?}");
        assert!(e.brightness[0] > 0.0 && e.brightness[0] <= e.brightness[1], "{e:?}");
        let dir = store_dir.join(&e.sequence);
        let sq = imaging::dataset::Sequence::open(&dir).unwrap();
        assert_eq!(sq.len(), 2);
        let b = sq.load_bracket(0, None).unwrap();
        let us: Vec<f64> = b.exposures.iter().map(|x| x.0).collect();
        assert_eq!(us, camera_node::BRACKET_US.to_vec(), "the paper's five exposures");
        let prov: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap()).unwrap();
        assert_eq!(prov["robot"], "robot1");
    }
    // Nothing half-made beside them.
    let staged = std::fs::read_dir(store_dir.join(".staging/chunks")).unwrap().count();
    assert_eq!(staged, 0, "chunks left in staging");

    // Consumers were told: as many marked frames on the bus as the node counted off target
    // (best effort: allow a frame or two lost on the way).
    let (marked, plain) = (marked.load(Ordering::Relaxed), plain.load(Ordering::Relaxed));
    assert!(marked + 2 >= c.collect_frames && marked <= c.collect_frames, "{marked} marked, {c:?}");
    assert!(plain + marked + 4 >= s.published && plain > marked, "{plain} plain, {marked} marked of {}", s.published);

    // The actor fetched every sequence over the bus and plays about half its episodes on them.
    let fig = |k: &str| actor_metrics.lock().unwrap().as_ref().and_then(|m| m.values.get(k).copied());
    let took = bus::wait_until(Duration::from_secs(30), || {
        fig("new_sequences") == Some(entries.len() as f64) && fig("episodes").is_some_and(|e| e >= 40.0)
    });
    actor_stop.store(true, Ordering::Relaxed);
    let a = actor.join().unwrap().unwrap();
    assert!(took, "the actor's figures: {:?}", actor_metrics.lock().unwrap());
    assert_eq!(a.new_sequences, entries.len() as u64, "{a:?}");
    assert!(fig("new_fetched_bytes").unwrap() > 0.0);
    for e in &entries {
        let got = d.path().join("cache/actor-0").join(&e.sequence);
        assert!(got.join("cam0.txt").is_file() && got.join("crf.yaml").is_file(), "{} fetched", e.sequence);
    }
    // Share 0.5 of the episodes begun since the first new sequence came: a binomial draw.
    let share = fig("new_data_share").unwrap();
    assert!(a.new_episodes >= 5 && (0.2..=0.8).contains(&share), "share {share}, {a:?}");
    stop.store(true, Ordering::Relaxed);
    store.join().unwrap().unwrap();
}

pub(crate) fn actor_launch(seq: &Path, prefix: &str, cache: &Path) -> String {
    format!(
        r#"
[bus]
prefix = "{prefix}"
[train.sac.net]
input = 42
channels = [16, 32, 32]
hidden = 64
[train.env]
episode_len = 20
[actors]
seq = ["{}"]
envs = 2
backpressure = "drop-oldest"
outbox = 2
metrics_every_s = 0.2
weights_timeout_s = 0.0
new_data_share = 0.5
dataset_cache = "{}"
"#,
        seq.display(),
        cache.display()
    )
}

/// A robot whose key the store was not given uploads nothing: its offer is refused with the
/// reason, the sequence leaves its spool as refused, the store holds nothing.
#[test]
fn a_store_refuses_a_robot_it_was_not_given_the_key_of() {
    use clap::Parser;
    let d = fixture::tempdir();
    let (_, trusted) = policy::signing::generate(&d.path().join("keys"), "robot1").unwrap();
    // robot2 signs with a key of its own, which the store was not given.
    policy::signing::generate(&d.path().join("other"), "robot2").unwrap();
    let key = d.path().join("other/robot2.key");
    let store_dir = d.path().join("store");
    let prefix = "collect-u";
    let ep = bus::free_loopback_endpoint().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (store_key, store_pub) = store_keys(d.path());
    let sa = serve_args(&store_dir, &store_key, &[&trusted], &ep, prefix);
    let st = stop.clone();
    let store = std::thread::spawn(move || launch::dataset::serve(&sa, &st));
    let seq = format!("sim:{}", fixture::hallway().display());
    let (spool, key) = (d.path().join("spool").display().to_string(), key.display().to_string());
    let store_pub = store_pub.display().to_string();
    let argv = [
        "camera_node",
        "--camera",
        &seq,
        "--sim-size",
        "64x48",
        "--fps",
        "60",
        "--frames",
        "40",
        "--command-latency",
        "1",
        "--collect",
        "burst:2,every:0.1",
        "--spool",
        &spool,
        "--robot-key",
        &key,
        "--store-key",
        &store_pub,
        "--upload-kbps",
        "0",
        "--upload-wait-s",
        "20",
        "--name",
        "robot2",
        "--prefix",
        prefix,
        "--connect",
        &ep,
    ];
    let s =
        camera_node::run(camera_node::Args::try_parse_from(argv).unwrap(), Arc::new(AtomicBool::new(false))).unwrap();
    let c = &s.collect;
    assert!(c.collect_bursts_written >= 1, "{c:?}");
    assert_eq!(c.upload_sequences, 0, "{c:?}");
    assert_eq!(c.upload_refused, c.collect_bursts_written, "each offer refused for good: {c:?}");
    assert_eq!(c.upload_chunks, 0, "no chunk goes before an offer is taken: {c:?}");
    let held: Vec<_> =
        std::fs::read_dir(&store_dir).unwrap().flatten().filter(|e| e.file_name() != ".staging").collect();
    assert!(held.is_empty(), "{held:?}");
    stop.store(true, Ordering::Relaxed);
    store.join().unwrap().unwrap();
}

/// `expo bench upload` measures what it says: every sequence reaches the store, and the paced
/// upload never runs faster than its pace (a token bucket; the figure itself is reported, not
/// judged here).
#[test]
fn the_upload_bench_uploads_everything_within_its_pace() {
    let v = bench::upload::figures(100).unwrap();
    assert_eq!(v["upload_sequences"], 3, "{v}");
    let kbps = v["upload_kbps"].as_f64().unwrap();
    assert!(kbps > 0.0 && kbps <= bench::upload::PACE_KBPS * 1.05, "{kbps} kbit/s: {v}");
    let ratio = v["collect_png_ratio"].as_f64().unwrap();
    assert!(ratio > 0.0 && ratio < 1.0, "PNG does not compress: {v}");
    for k in ["control_step_p99_ms", "control_step_p99_during_upload_ms", "collect_bytes_per_bracket"] {
        assert!(v[k].as_f64().is_some_and(|x| x > 0.0), "{k}: {v}");
    }
}

/// `expo loop` on one machine: the launcher's store takes the simulated robot's bursts, the
/// actors play on them, the robot runs the learner's weights, and each round says so.
#[test]
fn expo_loop_runs_the_whole_loop_on_one_machine_and_prints_its_rounds() {
    let d = fixture::tempdir();
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/loop.toml")).unwrap();
    let text = text
        .replace("../data/synthetic/corridor", &fixture::hallway().display().to_string())
        .replace("../data/synthetic/switch", &fixture::scene("switch", 12).display().to_string())
        .replace("every:20", "every:6")
        .replace("tcp/127.0.0.1:7448", &bus::free_loopback_endpoint().unwrap());
    let file = d.path().join("loop.toml");
    std::fs::write(&file, text).unwrap();
    let out = d.path().join("run");
    let o = std::process::Command::new(launcher::bin_dir().unwrap().join("expo"))
        .args(["loop", "--launch", file.to_str().unwrap(), "--out", out.to_str().unwrap(), "--budget-minutes", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let rounds: Vec<&str> = err.lines().filter(|l| l.starts_with("loop round")).collect();
    assert!(rounds.len() >= 4, "{err}");
    let last = rounds.last().unwrap();
    let took = |k: &str| last.split(k).nth(1).and_then(|r| r.split_whitespace().next()).map(str::to_string);
    let n: u64 = took("data in ").unwrap().parse().unwrap();
    assert!(n >= 2, "{last}");
    assert!(!last.contains("on new data -") && last.contains("robot runs v"), "{last}");
    let stored = std::fs::read_dir(out.join("dataset"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("provenance.json").is_file())
        .count();
    assert!(stored as u64 >= n, "{stored} sequences on disk, the round said {n}");
}
