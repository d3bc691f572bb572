//! The loop back from the robot against a hostile peer and a failing disk. The hostile peer is
//! `tests/py/rogue_store.py`, a Python Zenoh session written from the wire format alone (none
//! of expo's code): it announces datasets named `..` and `.`, answers every upload with `Done`
//! or with `Need` for a hash nobody has, announces a real sequence's name before the store
//! does and serves other bytes under it, and captures a robot's offer to replay it. Beside it
//! run the real store, a real actor and the robot's real uploader, all over Zenoh through an
//! `expo router`. The disk faults are real too: a store on a tmpfs too small for the commit.

use crate::fixture;
use collect::spool::Spool;
use std::io::BufRead as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{keys, Message};

/// A process killed when dropped (also when the test fails).
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `expo router` listening on a free loopback port: everyone in a test connects to it.
fn router() -> (Proc, String) {
    let ep = bus::free_loopback_endpoint().unwrap();
    let child = Command::new(launcher::bin_dir().unwrap().join("expo"))
        .args(["router", "--listen", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("expo router");
    // Up once a session can connect to it.
    let cfg = bus::BusConfig { prefix: "probe".into(), connect: vec![ep.clone()], ..Default::default() };
    bus::Bus::open_within(&cfg, Duration::from_secs(20)).expect("the router answers");
    (Proc(child), ep)
}

fn bus_on(ep: &str, prefix: &str) -> bus::Bus {
    let cfg = bus::BusConfig { prefix: prefix.into(), connect: vec![ep.into()], ..Default::default() };
    bus::Bus::open_within(&cfg, Duration::from_secs(20)).unwrap()
}

/// The hostile peer, started in one of its modes; `finish` ends it and returns its report.
struct Rogue {
    child: Option<Child>,
}

impl Rogue {
    fn start(ep: &str, prefix: &str, args: &[&str]) -> Rogue {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("py/rogue_store.py");
        let mut child = Command::new(fixture::ros_python())
            .arg(script)
            .args([ep, prefix])
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the checkers' Python (scripts/setup.sh)");
        let mut out = std::io::BufReader::new(child.stdout.as_mut().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "ready", "the rogue peer did not start");
        Rogue { child: Some(child) }
    }

    /// Closes its stdin (it stops) and reads the one JSON line it prints.
    fn finish(mut self) -> serde_json::Value {
        let mut child = self.child.take().unwrap();
        drop(child.stdin.take());
        let mut s = String::new();
        std::io::Read::read_to_string(child.stdout.as_mut().unwrap(), &mut s).unwrap();
        let status = child.wait().unwrap();
        assert!(status.success(), "the rogue peer: {status}");
        serde_json::from_str(s.lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {s}"))
    }
}

impl Drop for Rogue {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A whole sequence of `brackets` brackets of three exposures, `w` x `h` 16-bit frames whose
/// texture depends on `n` (so two sequences share no chunk), finished into the spool.
fn burst(spool: &Spool, robot: &str, n: u64, brackets: usize, (w, h): (usize, usize)) -> String {
    let name = format!("{robot}-{:013}", 1_700_000_000_000 + n);
    let dir = spool.begin(&name).unwrap();
    let mut sw = imaging::dataset::SequenceWriter::new(&dir).unwrap();
    std::fs::write(dir.join("crf.yaml"), imaging::Response::linear().to_g_func_yaml()).unwrap();
    for b in 0..brackets {
        for (k, t) in [100.0, 1000.0, 10_000.0].into_iter().enumerate() {
            let data = (0..w * h).map(|i| ((i * 37 + b * 11 + n as usize * 101) % 4096 * (k + 1) * 4) as u16).collect();
            let img = imaging::Image::from_vec(w, h, data).unwrap();
            sw.write_stamped(&img, b as f64 * 0.1 + k as f64 * 0.02, t, 0.0).unwrap();
        }
    }
    let c = collect::pack::Collected {
        provenance: wire::Provenance {
            robot: robot.into(),
            sequence: name.clone(),
            collected_unix_ms: 1_700_000_000_000 + n,
            policy_version: Some(3),
            brightness: [0.2, 0.6],
            brackets: brackets as u32,
        },
        raw_bytes: (brackets * 3 * w * h * 2) as u64,
    };
    spool.finish(&c).unwrap();
    name
}

/// Key pairs: robots' and the store's, under `dir`.
struct Keys {
    store_key: PathBuf,
    store_pub: PathBuf,
    robots: Vec<(PathBuf, PathBuf)>,
}

fn keys(dir: &Path, robots: &[&str]) -> Keys {
    let (store_key, store_pub) = policy::signing::generate(&dir.join("keys"), "store").unwrap();
    let robots = robots.iter().map(|r| policy::signing::generate(&dir.join("keys"), r).unwrap()).collect();
    Keys { store_key, store_pub, robots }
}

/// The real store, in process, on a Zenoh session through the router.
fn store(dir: &Path, k: &Keys, ep: &str, prefix: &str) -> (Arc<collect::store::Store>, Vec<bus::Declared>, bus::Bus) {
    let pubs: Vec<PathBuf> = k.robots.iter().map(|r| r.1.clone()).collect();
    let cfg = collect::store::StoreConfig::new(
        dir,
        prefix,
        "store",
        collect::Robots::read(&pubs).unwrap(),
        collect::StoreKey::read(&k.store_key).unwrap(),
    );
    let s = Arc::new(collect::store::Store::open(cfg).unwrap());
    let b = bus_on(ep, prefix);
    let served = s.serve(&b).unwrap();
    (s, served, b)
}

fn uploader(ep: &str, prefix: &str, robot: &str, key: &Path, k: &Keys, spool: Arc<Spool>) -> collect::upload::Uploader {
    let mut cfg = collect::upload::UploadConfig::new(prefix, robot, 0.0);
    cfg.retry = Duration::from_millis(500);
    collect::upload::Uploader::new(
        bus_on(ep, prefix),
        cfg,
        collect::RobotKey::read(key).unwrap(),
        collect::TrustedStore::read(&k.store_pub).unwrap(),
        spool,
    )
}

/// Runs `up` until the spool is empty (or `secs` pass); its stats after.
fn upload_all(mut up: collect::upload::Uploader, spool: &Spool, secs: u64) -> Arc<collect::upload::UploadStats> {
    let stats = up.stats.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let t = std::thread::spawn(move || up.run(&st));
    bus::wait_until(Duration::from_secs(secs), || spool.sequences().is_ok_and(|v| v.is_empty()));
    stop.store(true, Ordering::Relaxed);
    t.join().unwrap();
    stats
}

/// An actor following the store whose key is `store_pub`, in process, with its metrics.
struct Actor {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<anyhow::Result<actor_node::Summary>>>,
    metrics: Arc<Mutex<Option<wire::Metrics>>>,
    _sub: bus::Declared,
    _bus: bus::Bus,
}

impl Actor {
    fn start(d: &Path, ep: &str, prefix: &str, cache: &Path, store_pub: &Path) -> Actor {
        let launch = d.join("actor.toml");
        std::fs::write(&launch, crate::collect::actor_launch(fixture::hallway(), prefix, cache)).unwrap();
        let args = actor_node::Args {
            bus: node::BusArgs {
                config: Some(launch),
                name: Some("actor-0".into()),
                connect: vec![ep.into()],
                ..Default::default()
            },
            seq: vec![],
            envs: Some(1),
            seed: Some(5),
            steps: None,
            trust_store: Some(store_pub.to_path_buf()),
        };
        let b = bus_on(ep, prefix);
        let metrics = Arc::new(Mutex::new(None));
        let m2 = metrics.clone();
        let sub = b
            .subscribe(&keys::metrics(prefix, "actor-0"), bus::counter(), move |_, m| {
                if let Message::Metrics(m) = m {
                    *m2.lock().unwrap() = Some(m);
                }
            })
            .unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = Some(std::thread::spawn(move || actor_node::run(args, st)));
        Actor { stop, thread, metrics, _sub: sub, _bus: b }
    }

    fn fig(&self, k: &str) -> f64 {
        self.metrics.lock().unwrap().as_ref().and_then(|m| m.values.get(k).copied()).unwrap_or(0.0)
    }

    fn stop(mut self) -> actor_node::Summary {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap().unwrap()
    }
}

#[test]
fn datasets_named_dot_dot_or_dot_touch_nothing_outside_the_actors_cache() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-names";
    let k = keys(d.path(), &[]);
    let run = d.path().join("run");
    let cache = run.join("cache");
    // Sentinels: beside the cache folder, in it beside the actor's own, and in the actor's own.
    let sentinels =
        [run.join("beside-the-cache.txt"), cache.join("beside-the-actor.txt"), cache.join("actor-0/keep.txt")];
    for s in &sentinels {
        std::fs::create_dir_all(s.parent().unwrap()).unwrap();
        std::fs::write(s, b"still here").unwrap();
    }
    let actor = Actor::start(d.path(), &ep, prefix, &cache, &k.store_pub);
    // `robot1-1` decodes (a plain name) but is not signed by the store: it reaches the actor,
    // which ignores it; the dotted names are refused by the wire before any follower sees them.
    let rogue = Rogue::start(&ep, prefix, &["announce", "..", ".", ".staging", "robot1-1"]);
    let heard = bus::wait_until(Duration::from_secs(40), || actor.fig("new_rogue_entries") >= 3.0);
    let r = rogue.finish();
    let s = actor.stop();
    eprintln!("rogue: {r}");
    assert!(heard, "the actor never heard the rogue's entries: {:?}", actor_metrics_text(&s));
    assert!(r["puts"].as_u64().unwrap() >= 4, "{r}");
    for p in &sentinels {
        assert!(p.is_file(), "{} was deleted", p.display());
    }
    assert_eq!(s.new_sequences, 0);
    // The actor's own folder holds its sentinel and nothing the rogue named.
    let held: Vec<String> = std::fs::read_dir(cache.join("actor-0"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into())
        .collect();
    assert_eq!(held, ["keep.txt"], "{held:?}");
}

fn actor_metrics_text(s: &actor_node::Summary) -> String {
    format!("{s:?}")
}

#[test]
fn rogue_stores_answering_done_or_need_make_no_robot_drop_a_sequence_before_the_real_store_has_it() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-done";
    let k = keys(d.path(), &["robot1"]);
    let (store, _served, _b) = store(&d.path().join("store"), &k, &ep, prefix);
    let done = Rogue::start(&ep, prefix, &["done"]);
    let need = Rogue::start(&ep, prefix, &["need"]);
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    let names: Vec<String> = (1..=5).map(|n| burst(&spool, "robot1", n, 2, (64, 48))).collect();
    let up = uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, spool.clone());
    let stats = upload_all(up, &spool, 90);
    let (rd, rn) = (done.finish(), need.finish());
    eprintln!("done-rogue: {rd}\nneed-rogue: {rn}");
    let mut held: Vec<String> = store.entries().into_iter().map(|e| e.sequence).collect();
    held.sort();
    assert_eq!(held, names, "every sequence the robot collected reached the real store");
    assert!(spool.sequences().unwrap().is_empty());
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    assert_eq!((n(&stats.sequences), n(&stats.refused)), (5, 0));
    assert!(rd["answered"].as_u64().unwrap() > 0 && rn["answered"].as_u64().unwrap() > 0, "{rd} {rn}");
    assert!(n(&stats.rogue_answers) >= rd["answered"].as_u64().unwrap(), "every rogue answer ignored and counted");
    for name in &names {
        imaging::dataset::Sequence::open(&d.path().join("store").join(name)).unwrap();
    }
}

/// Bytes of every file under `dir`, by relative path.
fn files_of(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    for rel in ["cam0.txt", "crf.yaml", "collected.json"] {
        out.insert(rel.to_string(), std::fs::read(dir.join(rel)).unwrap());
    }
    for e in std::fs::read_dir(dir.join("cam0")).unwrap().flatten() {
        out.insert(format!("cam0/{}", e.file_name().to_string_lossy()), std::fs::read(e.path()).unwrap());
    }
    out
}

#[test]
fn an_actor_takes_only_the_real_stores_sequence_when_a_rogue_announces_its_name_first() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-first";
    let k = keys(d.path(), &["robot1"]);
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    let name = burst(&spool, "robot1", 1, 2, (64, 48));
    let original = files_of(&spool.dir().join(&name));
    // The rogue's bytes under the same name: another valid sequence.
    let other = Spool::open(&d.path().join("other"), 1 << 30).unwrap();
    let fake = burst(&other, "robot1", 7, 2, (64, 48));
    let fake_dir = d.path().join("fake").join(&name);
    std::fs::create_dir_all(fake_dir.parent().unwrap()).unwrap();
    std::fs::rename(other.dir().join(&fake), &fake_dir).unwrap();
    let rogue = Rogue::start(&ep, prefix, &["impersonate", &name, fake_dir.to_str().unwrap()]);
    let cache = d.path().join("cache");
    let actor = Actor::start(d.path(), &ep, prefix, &cache, &k.store_pub);
    assert!(bus::wait_until(Duration::from_secs(40), || actor.fig("new_rogue_entries") >= 2.0), "the rogue unheard");
    assert_eq!(actor.fig("new_sequences"), 0.0, "nothing taken from the rogue");
    // Now the real store takes the robot's upload and announces it.
    let (_store, _served, _b) = store(&d.path().join("store"), &k, &ep, prefix);
    upload_all(uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, spool.clone()), &spool, 60);
    let took = bus::wait_until(Duration::from_secs(60), || actor.fig("new_sequences") >= 1.0);
    let rogue_files = actor.fig("new_rogue_files");
    let r = rogue.finish();
    actor.stop();
    eprintln!("rogue: {r}; the actor ignored {rogue_files} file replies");
    assert!(took, "the actor never took the real sequence");
    assert_eq!(files_of(&cache.join("actor-0").join(&name)), original, "the actor holds the robot's bytes");
    assert!(
        r["file_answers"].as_u64().unwrap() > 0 && rogue_files > 0.0,
        "the rogue's files came and were ignored: {r}"
    );
}

#[test]
fn a_robots_offer_replayed_after_its_commit_is_refused_and_opens_nothing() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-replay";
    let k = keys(d.path(), &["robot1"]);
    let (store, _served, _b) = store(&d.path().join("store"), &k, &ep, prefix);
    let captured = d.path().join("offer.bin");
    let capture = Rogue::start(&ep, prefix, &["capture", captured.to_str().unwrap()]);
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    burst(&spool, "robot1", 1, 2, (64, 48));
    upload_all(uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, spool.clone()), &spool, 60);
    let c = capture.finish();
    assert_eq!(c["captured"], true, "{c}");
    assert_eq!(store.entries().len(), 1);
    let replay = Rogue::start(&ep, prefix, &["replay", captured.to_str().unwrap(), "robot1"]);
    let r = replay.finish();
    eprintln!("replay: {r}");
    let replies = r["replies"].as_array().unwrap();
    let real: Vec<&serde_json::Value> = replies.iter().filter(|x| x["kind"] != "error").collect();
    assert_eq!(real.len(), 1, "the store answered: {r}");
    assert_eq!(real[0]["kind"], "Refused", "{r}");
    assert!(real[0]["reason"].as_str().unwrap().contains("replayed"), "{r}");
    assert_eq!(store.open_offers(), 0);
}

/// A tmpfs mounted at a folder for the test, unmounted when dropped (also on failure).
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, kib: u64) -> Tmpfs {
        std::fs::create_dir_all(at).unwrap();
        let ok = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={kib}k"), "tmpfs"]).arg(at).status();
        assert!(ok.is_ok_and(|s| s.success()), "mounting a tmpfs needs root (the tests run as root)");
        Tmpfs(at.to_path_buf())
    }

    fn resize(&self, kib: u64) {
        let ok = Command::new("mount").args(["-o", &format!("remount,size={kib}k")]).arg(&self.0).status().unwrap();
        assert!(ok.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_disk_full_at_commit_leaves_the_robot_its_sequence_and_it_arrives_once_there_is_room() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-full";
    let k = keys(d.path(), &["robot1"]);
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    let name = burst(&spool, "robot1", 1, 3, (160, 120));
    let bytes = collect::spool::size_of(&spool.dir().join(&name));
    // Room for the staged chunks and half the assembled copy: the commit hits ENOSPC.
    let kib = (bytes + bytes / 2) / 1024 + 8;
    let disk = Tmpfs::mount(&d.path().join("store"), kib);
    let (store, _served, _b) = store(&disk.0, &k, &ep, prefix);
    let mut up = uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, spool.clone());
    let stats = up.stats.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let t = std::thread::spawn(move || up.run(&st));
    let faulted = bus::wait_until(Duration::from_secs(60), || store.stats.commit_faults.load(Ordering::Relaxed) >= 1);
    assert!(faulted, "no commit fault on a {kib} KiB disk for {bytes} bytes");
    assert!(spool.dir().join(&name).is_dir(), "the robot keeps its copy after the store's fault");
    assert!(store.entries().is_empty());
    eprintln!(
        "{bytes} bytes on a {kib} KiB tmpfs: the commit failed ({} faults so far); room made",
        store.stats.commit_faults.load(Ordering::Relaxed)
    );
    disk.resize(kib * 4);
    let arrived = bus::wait_until(Duration::from_secs(60), || spool.sequences().is_ok_and(|v| v.is_empty()));
    stop.store(true, Ordering::Relaxed);
    t.join().unwrap();
    assert!(arrived, "the sequence never arrived once there was room");
    assert_eq!(store.entries().len(), 1);
    assert_eq!(stats.refused.load(Ordering::Relaxed), 0, "never refused for good");
    imaging::dataset::Sequence::open(&disk.0.join(&name)).unwrap();
    drop(_served);
    drop(store);
}

/// CRC-32 (PNG's: reflected, polynomial 0xEDB88320), bit by bit.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
        }
    }
    !c
}

/// Rewrites a PNG's IHDR to declare `w` x `h`, its CRC made right (a decoder would trust it).
fn declare(png: &Path, w: u32, h: u32) {
    let mut b = std::fs::read(png).unwrap();
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    std::fs::write(png, b).unwrap();
}

fn peak_rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)).unwrap().parse().unwrap()
}

#[test]
fn frames_declaring_60000_by_60000_or_in_tiff_are_refused_before_decoding_with_memory_bounded() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-bomb";
    let k = keys(d.path(), &["robot1"]);
    let store_dir = d.path().join("store");
    let serve = Command::new(launcher::bin_dir().unwrap().join("expo"))
        .args(["dataset", "serve", "--connect", &ep, "--prefix", prefix, "--dir", store_dir.to_str().unwrap()])
        .args(["--key", k.store_key.to_str().unwrap(), "--robots", k.robots[0].1.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let serve = Proc(serve);
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    // A frame in the middle declares 60000 x 60000 (7.2 GB decoded), CRC and all.
    let a = burst(&spool, "robot1", 1, 2, (64, 48));
    declare(&spool.dir().join(&a).join("cam0/00000003.png"), 60000, 60000);
    // The first frame does (the manifest then declares it): refused at the offer.
    let b = burst(&spool, "robot1", 2, 2, (64, 48));
    declare(&spool.dir().join(&b).join("cam0/00000000.png"), 60000, 60000);
    // A TIFF beside the PNGs, and one named .png.
    let c = burst(&spool, "robot1", 3, 2, (64, 48));
    std::fs::write(spool.dir().join(&c).join("cam0/00000009.tif"), b"II*\0\x08\0\0\0 a tiff").unwrap();
    let e = burst(&spool, "robot1", 4, 2, (64, 48));
    std::fs::write(spool.dir().join(&e).join("cam0/00000002.png"), b"II*\0\x08\0\0\0 a tiff named png").unwrap();
    let mut up = uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, spool.clone());
    let stop = AtomicBool::new(false);
    let mut reasons = Vec::new();
    let until = Instant::now() + Duration::from_secs(40);
    for name in [&a, &b, &c, &e] {
        // Again while the store process is starting.
        loop {
            match up.upload(&spool.dir().join(name), &stop) {
                collect::upload::Outcome::Refused(why) => break reasons.push(why),
                collect::upload::Outcome::Again(why) if Instant::now() < until => {
                    eprintln!("{name}: {why}; again");
                    std::thread::sleep(Duration::from_millis(300));
                }
                other => panic!("{name}: {other:?}"),
            }
        }
    }
    let peak = peak_rss_kib(serve.0.id());
    eprintln!("refused: {reasons:#?}\nthe store's peak resident memory: {} MiB", peak / 1024);
    assert!(reasons[0].contains("00000003.png") && reasons[0].contains("60000x60000"), "{}", reasons[0]);
    assert!(reasons[1].contains("60000x60000"), "{}", reasons[1]);
    assert!(reasons[2].contains("PNG files only"), "{}", reasons[2]);
    assert!(reasons[3].contains("expected a PNG image"), "{}", reasons[3]);
    // A decode of the 60000 x 60000 frame alone would need 7 GB; the store never came near.
    assert!(peak < 400 * 1024, "the store's peak {peak} KiB");
    let held: Vec<_> =
        std::fs::read_dir(&store_dir).unwrap().flatten().filter(|e| e.file_name() != ".staging").collect();
    assert!(held.is_empty(), "{held:?}");
}

#[test]
fn a_slow_commit_holds_up_no_other_robots_requests() {
    let d = fixture::tempdir();
    let (_router, ep) = router();
    let prefix = "hostile-slow";
    let k = keys(d.path(), &["robot1", "robot2"]);
    let (store, _served, _b) = store(&d.path().join("store"), &k, &ep, prefix);
    store.commit_delay_ms.store(6000, Ordering::Relaxed);
    let s1 = Arc::new(Spool::open(&d.path().join("spool1"), 1 << 30).unwrap());
    let s2 = Arc::new(Spool::open(&d.path().join("spool2"), 1 << 30).unwrap());
    burst(&s1, "robot1", 1, 2, (64, 48));
    burst(&s2, "robot2", 2, 3, (128, 96));
    let up1 = uploader(&ep, prefix, "robot1", &k.robots[0].0, &k, s1.clone());
    let up2 = uploader(&ep, prefix, "robot2", &k.robots[1].0, &k, s2.clone());
    let s1b = s1.clone();
    let first = std::thread::spawn(move || upload_all(up1, &s1b, 60));
    // robot1's commit is under way (its assembly takes 6 s) when robot2 starts.
    let t0 = Instant::now();
    while store.stats.chunks_stored.load(Ordering::Relaxed) == 0 && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    let started = Instant::now();
    let st2 = upload_all(up2, &s2, 60);
    let took = started.elapsed();
    let st1 = first.join().unwrap();
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    eprintln!(
        "robot2's upload beside robot1's slow commit: {:.1} s, {} requests lost, {} chunks",
        took.as_secs_f64(),
        n(&st2.link_failures),
        n(&st2.chunks_sent)
    );
    assert_eq!(store.entries().len(), 2);
    assert_eq!(n(&st2.link_failures), 0, "robot2's requests were all answered while robot1's commit ran");
    assert_eq!(n(&st1.link_failures), 0, "robot1 polled its commit, no request timed out");
    assert!(n(&st2.chunks_sent) > 0);
}

/// The shipped robot-side access control (configs/zenoh/robot-mtls.json5) on the robot's own
/// session, over mutual TLS: the store's certificate may answer its uploads, another
/// certificate the same CA signed may not even declare that it does, so it never sees a query.
#[test]
fn over_mutual_tls_only_the_stores_certificate_sees_and_answers_a_robots_uploads() {
    use bus::{Bus, BusConfig};
    let d = fixture::tempdir();
    let tls = d.path().join("tls");
    let names = ["robot", "store", "intruder"].map(String::from).to_vec();
    launch::tls::init(&launch::tls::TlsInitArgs { out: tls.clone(), names, san: vec![] }).unwrap();
    let prefix = "hostile-acl";
    let tls_ep = || bus::free_loopback_endpoint().unwrap().replacen("tcp/", "tls/", 1);
    let robot_ep = tls_ep();
    let robot_cfg = crate::camera::zenoh_file(&tls, "robot-mtls.json5", "robot", prefix, &robot_ep);
    let robot_bus =
        Bus::open(&BusConfig { prefix: prefix.into(), zenoh_config: Some(robot_cfg), ..BusConfig::default() }).unwrap();
    let peer = |cert: &str| {
        let cfg = crate::camera::zenoh_file(&tls, "learner-mtls.json5", cert, prefix, &tls_ep());
        let c = BusConfig {
            prefix: prefix.into(),
            connect: vec![robot_ep.clone()],
            zenoh_config: Some(cfg),
            ..BusConfig::default()
        };
        Bus::open_within(&c, Duration::from_secs(20)).unwrap()
    };
    let k = keys(d.path(), &["robot1"]);
    // The intruder first: it declares the upload queryable and counts what reaches it.
    let intruder = peer("intruder");
    let seen = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let s2 = seen.clone();
    let _rogue = intruder
        .respond(&keys::all_uploads(prefix), move |_, _| {
            s2.fetch_add(1, Ordering::Relaxed);
            Vec::new()
        })
        .unwrap();
    let store_bus = peer("store");
    let pubs = vec![k.robots[0].1.clone()];
    let cfg = collect::store::StoreConfig::new(
        &d.path().join("store"),
        prefix,
        "store",
        collect::Robots::read(&pubs).unwrap(),
        collect::StoreKey::read(&k.store_key).unwrap(),
    );
    let store = Arc::new(collect::store::Store::open(cfg).unwrap());
    let _served = store.serve(&store_bus).unwrap();
    let spool = Arc::new(Spool::open(&d.path().join("spool"), 1 << 30).unwrap());
    burst(&spool, "robot1", 1, 2, (64, 48));
    let mut ucfg = collect::upload::UploadConfig::new(prefix, "robot1", 0.0);
    ucfg.retry = Duration::from_millis(500);
    let up = collect::upload::Uploader::new(
        robot_bus,
        ucfg,
        collect::RobotKey::read(&k.robots[0].0).unwrap(),
        collect::TrustedStore::read(&k.store_pub).unwrap(),
        spool.clone(),
    );
    let stats = upload_all(up, &spool, 60);
    assert_eq!(store.entries().len(), 1, "the store's certificate answered the robot");
    assert_eq!(seen.load(Ordering::Relaxed), 0, "the intruder's queryable saw a robot's query");
    assert_eq!(stats.rogue_answers.load(Ordering::Relaxed), 0);
}

/// The shipped router access control (configs/zenoh/router-mtls.json5): a peer on the robots'
/// TLS port cannot serve a dataset key to the cluster (its list queryable is never seen by a
/// training host), while what robots are for still passes (its metrics reach the cluster).
#[test]
fn through_the_router_a_robots_tls_link_cannot_pose_as_the_store() {
    use bus::{Bus, BusConfig};
    let d = fixture::tempdir();
    let tls = d.path().join("tls");
    let names = ["router", "robot"].map(String::from).to_vec();
    launch::tls::init(&launch::tls::TlsInitArgs { out: tls.clone(), names, san: vec![] }).unwrap();
    let prefix = "hostile-router";
    let tcp = bus::free_loopback_endpoint().unwrap();
    let tls_ep = bus::free_loopback_endpoint().unwrap().replacen("tcp/", "tls/", 1);
    let cfg = d.path().join("router.json5");
    let text = fixture::zenoh_example("router-mtls.json5", &tls, "router")
        .replace("\"tcp/0.0.0.0:7447\"", &format!("\"{tcp}\""))
        .replace("\"tls/0.0.0.0:7448\"", &format!("\"{tls_ep}\""))
        .replace("expo/", &format!("{prefix}/"));
    assert!(text.contains(&format!("{prefix}/dataset/**")), "the shipped router has the dataset rules");
    std::fs::write(&cfg, text).unwrap();
    let _router = Proc(
        Command::new(launcher::bin_dir().unwrap().join("expo"))
            .args(["router", "--listen", &tcp, "--listen", &tls_ep, "--zenoh-config", cfg.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let cluster = bus_on(&tcp, prefix);
    let robot_cfg = crate::camera::zenoh_file(&tls, "robot-client-mtls.json5", "robot", prefix, &tls_ep)
        .to_str()
        .unwrap()
        .to_string();
    let text =
        std::fs::read_to_string(&robot_cfg).unwrap().replace("\"tls/router-host:7448\"", &format!("\"{tls_ep}\""));
    std::fs::write(&robot_cfg, text).unwrap();
    let robot = Bus::open_within(
        &BusConfig {
            prefix: prefix.into(),
            connect: vec![tls_ep.clone()],
            zenoh_config: Some(robot_cfg.into()),
            ..BusConfig::default()
        },
        Duration::from_secs(20),
    )
    .unwrap();
    // The robot poses as the store: a list answer and an announcement.
    let asked = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let a2 = asked.clone();
    let _list = robot
        .respond(&keys::dataset_list(prefix), move |_, _| {
            a2.fetch_add(1, Ordering::Relaxed);
            vec![b"not the store".to_vec()]
        })
        .unwrap();
    // What a robot does pass: its metrics reach the cluster.
    let heard = Arc::new(AtomicBool::new(false));
    let h2 = heard.clone();
    let _m = cluster
        .subscribe(&keys::metrics(prefix, "robot1"), bus::counter(), move |_, _| h2.store(true, Ordering::Relaxed))
        .unwrap();
    let passed = bus::wait_until(Duration::from_secs(20), || {
        let _ = robot.publish_metrics(
            &keys::metrics(prefix, "robot1"),
            "robot1",
            "camera",
            &serde_json::json!({"frames": 1}),
        );
        heard.load(Ordering::Relaxed)
    });
    assert!(passed, "the robot's metrics never reached the cluster through the router");
    let mut replies = 0;
    for _ in 0..5 {
        replies += cluster.request(&keys::dataset_list(prefix), &[], Duration::from_millis(500)).unwrap().len();
    }
    assert_eq!((replies, asked.load(Ordering::Relaxed)), (0, 0), "the robot's list answer reached the cluster");
}

/// The store's request pool (`bus::respond_with` on Zenoh): a query whose answer panics is
/// logged and the next one served; past the queue, askers are told "busy" at once instead of
/// waiting out their timeout; a slow answer holds up only its own worker.
#[test]
fn the_request_pool_survives_a_panic_and_answers_busy_when_full() {
    let (_router, ep) = router();
    let prefix = "hostile-pool";
    let server = bus_on(&ep, prefix);
    let client = bus_on(&ep, prefix);
    let key = format!("{prefix}/pool/q");
    let busy: bus::Responder = Arc::new(|_, _| vec![b"busy".to_vec()]);
    let _q = server
        .respond_with(&key, Some(busy), |_, p| match p {
            b"boom" => panic!("a bug in an answer"),
            b"slow" => {
                std::thread::sleep(Duration::from_millis(400));
                vec![b"slow done".to_vec()]
            }
            _ => vec![b"ok".to_vec()],
        })
        .unwrap();
    // Wait until the queryable is seen.
    assert!(bus::wait_until(Duration::from_secs(10), || {
        client.request(&key, b"hello", Duration::from_secs(1)).is_ok_and(|r| r == [b"ok".to_vec()])
    }));
    assert!(client.request(&key, b"boom", Duration::from_secs(2)).unwrap().is_empty(), "a panic answers nothing");
    for _ in 0..bus::RESPOND_WORKERS + 1 {
        assert_eq!(
            client.request(&key, b"after", Duration::from_secs(2)).unwrap(),
            [b"ok".to_vec()],
            "every worker lives"
        );
    }
    // Far more slow queries at once than workers and queue hold: the overflow is told busy.
    let n = bus::RESPOND_WORKERS + bus::RESPOND_QUEUE + 16;
    let t0 = Instant::now();
    let answers: Vec<Vec<Vec<u8>>> = std::thread::scope(|s| {
        let hs: Vec<_> =
            (0..n).map(|_| s.spawn(|| client.request(&key, b"slow", Duration::from_secs(30)).unwrap())).collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let busy = answers.iter().filter(|a| a.as_slice() == [b"busy".to_vec()]).count();
    let done = answers.iter().filter(|a| a.as_slice() == [b"slow done".to_vec()]).count();
    eprintln!("{n} slow queries at once: {done} answered, {busy} told busy, {:.1} s", t0.elapsed().as_secs_f64());
    assert_eq!(busy + done, n, "every query answered one way or the other");
    assert!(busy >= 1 && done >= bus::RESPOND_WORKERS, "{done} done, {busy} busy");
}

/// Without the store's key, neither side starts trusting the network: a robot asked to upload
/// and an actor asked to follow both refuse, saying how to make the pair.
#[test]
fn a_robot_or_an_actor_without_the_stores_key_refuses_to_start_and_says_how_to_make_one() {
    use clap::Parser;
    let d = fixture::tempdir();
    let k = keys(d.path(), &["robot1"]);
    let seq = format!("sim:{}", fixture::hallway().display());
    let spool = d.path().join("spool");
    let argv = [
        "camera_node",
        "--camera",
        &seq,
        "--frames",
        "5",
        "--collect",
        "burst:2,every:1",
        "--spool",
        spool.to_str().unwrap(),
        "--robot-key",
        k.robots[0].0.to_str().unwrap(),
        "--name",
        "robot1",
    ];
    let e = camera_node::run(camera_node::Args::try_parse_from(argv).unwrap(), Arc::new(AtomicBool::new(false)))
        .expect_err("a robot uploading with no store key started");
    let e = format!("{e:#}");
    assert!(e.contains("--store-key") && e.contains("expo keys generate --name store"), "{e}");
    let launch = d.path().join("actor.toml");
    let text =
        crate::collect::actor_launch(fixture::hallway(), "no-key", &d.path().join("cache")) + "follow_dataset = true\n";
    std::fs::write(&launch, text).unwrap();
    let args = actor_node::Args {
        bus: node::BusArgs { config: Some(launch), name: Some("actor-0".into()), ..Default::default() },
        seq: vec![],
        envs: Some(1),
        seed: Some(1),
        steps: Some(1),
        trust_store: None,
    };
    let e = format!(
        "{:#}",
        actor_node::run(args, Arc::new(AtomicBool::new(false))).expect_err("an actor followed with no key")
    );
    assert!(e.contains("trust_store") && e.contains("expo keys generate --name store"), "{e}");
}
