//! The camera node against Aravis's fake GigE Vision camera (a real protocol peer on loopback,
//! started and stopped here; one test at a time uses it) and the simulated camera.

use crate::fixture;
use agent::{NetConfig, Sac, SacConfig};
use bus::{self, Bus, BusConfig};
use policy::signing::Signer;
use policy::PolicyWeights;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use wire::{self, keys, Message};

/// The fake camera process; one at a time (it binds the loopback interface).
struct Fake {
    child: Child,
    _lock: Option<MutexGuard<'static, ()>>,
}

static FAKE: Mutex<()> = Mutex::new(());

/// The fake camera's own GenICam description is the legacy one (`ExposureTimeAbs`, `GainRaw`);
/// this one of ours declares a Blackfly S's SFNC names on the same registers.
fn sfnc_xml() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/genicam/fake-sfnc.xml")
}

fn fake_process() -> Child {
    fake_process_with(&[])
}

fn fake_process_with(extra: &[&str]) -> Child {
    let child = Command::new("arv-fake-gv-camera-0.8")
        .args(["-i", "127.0.0.1"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("arv-fake-gv-camera-0.8 (aravis-tools, installed by scripts/setup.sh)");
    let end = Instant::now() + Duration::from_secs(15);
    while camera_node::aravis_cam::list().is_empty() {
        assert!(Instant::now() < end, "the fake camera did not appear in 15 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    child
}

impl Fake {
    fn start() -> Fake {
        Fake::start_with(&[])
    }
    /// With more of its options: `-g FILE` (a GenICam description), `-r N` (lose N of every
    /// thousand stream packets).
    fn start_with(extra: &[&str]) -> Fake {
        let lock = FAKE.lock().unwrap_or_else(|e| e.into_inner());
        Fake { child: fake_process_with(extra), _lock: Some(lock) }
    }
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Fake {
    fn drop(&mut self) {
        self.kill();
    }
}

fn args(camera: &str, controller: &str, frames: u64, csv: Option<&Path>) -> camera_node::Args {
    use clap::Parser;
    let mut v = vec!["camera_node", "--camera", camera, "--controller", controller];
    let n = frames.to_string();
    v.extend(["--frames", &n]);
    let c;
    if let Some(p) = csv {
        c = p.display().to_string();
        v.extend(["--telemetry-csv", &c]);
    }
    camera_node::Args::try_parse_from(v).unwrap()
}

/// A CSV row as (frame, exposure_us, mean, version, skipped, incomplete); the version column is
/// empty while no policy steers the camera.
type Row = (u64, f64, f64, Option<u64>, u64, u64);

fn rows(p: &Path) -> Vec<Row> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (
                c[0].parse().unwrap(),
                c[1].parse().unwrap(),
                c[3].parse().unwrap(),
                (!c[7].is_empty()).then(|| c[7].parse().unwrap()),
                c[8].parse().unwrap(),
                c[9].parse().unwrap(),
            )
        })
        .collect()
}

/// Every frame the camera sent between the first row and the last is accounted for: a row,
/// or counted as skipped (the loop was busy) or incomplete (packets lost). Nothing vanishes.
fn accounted(r: &[Row]) -> Result<(), String> {
    let span = r[r.len() - 1].0 - r[0].0;
    let counted = (r.len() - 1) as u64 + r[1..].iter().map(|x| x.4 + x.5).sum::<u64>();
    if span != counted {
        return Err(format!("frames {}..{}: {span} sent, {counted} seen or counted", r[0].0, r[r.len() - 1].0));
    }
    if r.windows(2).any(|w| w[1].0 <= w[0].0) {
        return Err("frame ids do not rise".into());
    }
    Ok(())
}

fn settled(r: &[Row], last: usize) -> (f64, f64) {
    let tail = &r[r.len() - last..];
    let mean = tail.iter().map(|x| x.2).sum::<f64>() / last as f64;
    let spread = tail.iter().map(|x| (x.2 - mean).abs()).fold(0.0, f64::max);
    (mean, spread)
}

#[test]
fn builtin_and_a_policy_hold_the_fake_camera_at_mid_grey_through_genicam() {
    let policy = crate::learning::small_policy().to_path_buf();
    let _fake = Fake::start();
    let d = fixture::tempdir();
    let csv = d.path().join("builtin.csv");
    let s = camera_node::run(args("aravis", "builtin", 80, Some(&csv)), Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(s.frames, 80);
    let r = rows(&csv);
    let (mean, spread) = settled(&r, 20);
    assert!((mean - 0.5).abs() < 0.1 && spread < 0.05, "builtin settles at {mean:.3} (spread {spread:.3})");
    // What the loop asked for is what the camera reports through GenICam.
    let (t, _g) = s.read_back.expect("read back");
    assert!((t - s.last_exposure.0).abs() <= 0.01 * t, "camera reports {t} us, the loop set {}", s.last_exposure.0);
    // No frame went missing unreported (the fake's 16-bit counter wraps within the run; the
    // node's ids rise through it).
    accounted(&r).unwrap();
    assert_eq!(s.command_latency, 1, "the fake camera applies a command from the next frame");

    let csv = d.path().join("policy.csv");
    let spec = format!("policy:{}", policy.display());
    let s = camera_node::run(args("aravis", &spec, 120, Some(&csv)), Arc::new(AtomicBool::new(false))).unwrap();
    let r = rows(&csv);
    let (mean, spread) = settled(&r, 30);
    assert!((mean - 0.5).abs() < 0.15 && spread < 0.1, "the policy settles at {mean:.3} (spread {spread:.3})");
    assert!(r.iter().all(|x| x.3 == Some(1_500)), "the pinned policy's version in every row");
    assert!(s.read_back.is_some());
}

/// An actor of `net` as a weights message: signed by `signer` (its run) or, without one,
/// unsigned; `tamper` changes the weights first (the checksum is recomputed, so only
/// the change is wrong).
fn weights_msg(
    net: &NetConfig,
    version: u64,
    signer: Option<&Signer>,
    tamper: impl FnOnce(&mut PolicyWeights),
) -> Vec<u8> {
    let sac = Sac::new(SacConfig { net: net.clone(), threads: 1, cuda: false, seed: version, ..SacConfig::default() })
        .unwrap();
    let mut w = agent::policy_weights(net, &sac.actor, version);
    tamper(&mut w);
    match signer {
        Some(s) => s.message(&w).unwrap(),
        // Claiming a later run than any here: refused as unsigned, not as old.
        None => policy::signing::unsigned_message(&w, 1_000_000).unwrap(),
    }
}

/// A launch file naming the bus prefix and the network the camera node takes.
fn camera_launch_file(dir: &Path, prefix: &str, net: &NetConfig) -> PathBuf {
    let text = format!(
        "[bus]\nprefix = \"{prefix}\"\n[train.sac.net]\ninput = {}\nframes = {}\nchannels = {:?}\nhidden = {}\n",
        net.input, net.frames, net.channels, net.hidden
    );
    let f = dir.join("camera.toml");
    std::fs::write(&f, text).unwrap();
    f
}

#[test]
fn weights_swap_in_while_streaming_and_only_trusted_newer_weights_of_its_network_are_taken() {
    let _fake = Fake::start();
    let d = fixture::tempdir();
    let prefix = "t-swap";
    let ep = bus::free_loopback_endpoint().unwrap();
    let hub =
        Bus::open(&BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() }).unwrap();
    let net = NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 };
    let (secret, public) = policy::signing::generate(&d.path().join("keys"), "learner").unwrap();
    let csv = d.path().join("swap.csv");
    let mut a = args("aravis", "topic", 1_000_000, Some(&csv));
    a.bus.config = Some(camera_launch_file(d.path(), prefix, &net));
    a.bus.connect = vec![ep];
    a.bus.trust = vec![public];
    a.preview_every = 10;
    // Previews: the network's view, at the size of the configured network's input.
    let sizes = Arc::new(Mutex::new(Vec::new()));
    let sz = sizes.clone();
    let _psub = hub
        .subscribe(&keys::preview(prefix, "camera"), bus::counter(), move |_, m| {
            if let Message::Preview(p) = m {
                sz.lock().unwrap().push((p.width, p.height, p.pixels.len()));
            }
        })
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let h = std::thread::spawn(move || camera_node::run(a, st));
    let key = keys::weights(prefix);
    let publisher = hub.publisher(&key).unwrap();
    let end = Instant::now() + Duration::from_secs(30);
    while !publisher.has_subscribers() {
        assert!(Instant::now() < end, "the camera node never subscribed to {key}");
        std::thread::sleep(Duration::from_millis(50));
    }
    // Streaming first (telemetry flowing), then the swaps.
    wait_for_telemetry(&hub, prefix, end);
    let learner = Signer::read(&secret, prefix, 1_000).unwrap();
    let intruder = Signer::new(ed25519_dalek::SigningKey::from_bytes(&[9; 32]), prefix, 1_000);
    let put = |m: Vec<u8>, ms: u64| {
        publisher.put_bytes(m).unwrap();
        std::thread::sleep(Duration::from_millis(ms));
    };
    std::thread::sleep(Duration::from_millis(800));
    put(weights_msg(&net, 1, Some(&learner), |_| {}), 1500);
    let v2 = weights_msg(&net, 2, Some(&learner), |_| {});
    put(v2.clone(), 1000);
    // The attacks, each refused with the policy left running: unsigned, signed by a key the
    // camera does not trust, a replay of the running weights, a NaN, valid weights of another
    // network, a 0-frame network.
    put(weights_msg(&net, 3, None, |_| {}), 300);
    put(weights_msg(&net, 3, Some(&intruder), |_| {}), 300);
    put(v2, 300);
    put(weights_msg(&net, 3, Some(&learner), |w| w.tensors[6].2[17] = f32::NAN), 300);
    let other = NetConfig { hidden: 32, ..net.clone() };
    put(weights_msg(&other, 4, Some(&learner), |_| {}), 300);
    put(weights_msg(&net, 5, Some(&learner), |w| w.net.frames = 0), 500);
    // A fresh learner run (a later start) with the trusted key starts again at version 1: taken.
    let fresh = Signer::read(&secret, prefix, 2_000).unwrap();
    put(weights_msg(&net, 1, Some(&fresh), |_| {}), 1000);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let s = h.join().unwrap().unwrap();
    assert_eq!(s.versions, [1, 2, 1], "versions swapped in");
    assert_eq!(s.rejected_by, [1, 1, 1, 3], "rejected as [unsigned, untrusted, stale, invalid]");
    assert!(s.max_swap_pause_ms < 5.0, "a swap paused the loop {:.3} ms", s.max_swap_pause_ms);
    let sizes = sizes.lock().unwrap().clone();
    assert!(sizes.len() >= 10, "{} previews", sizes.len());
    assert!(sizes.iter().all(|&p| p == (42, 42, 42 * 42)), "preview sizes {sizes:?}");
    let r = rows(&csv);
    let versions: Vec<u64> = r.iter().map(|x| x.3.unwrap_or(0)).collect();
    let first = |v, from: usize| {
        from + versions[from..].iter().position(|&x| x == v).unwrap_or_else(|| panic!("version {v} never ran"))
    };
    let (i1, i2) = (first(1, 0), first(2, 0));
    let i3 = first(1, i2);
    assert!(r[..i1].iter().all(|x| x.3.is_none()), "no policy before the first: {versions:?}");
    assert!(versions[i2..i3].iter().all(|&v| v == 2), "the refused weights never ran: {versions:?}");
    assert!(versions[i3..].iter().all(|&v| v == 1), "{versions:?}");
    // Nothing went missing unreported; around each swap at most one frame passed while a step
    // ran (a swap itself pauses the loop for microseconds, checked above).
    accounted(&r).unwrap();
    for i in [i1, i2, i3] {
        let w = &r[i.saturating_sub(5)..(i + 5).min(r.len())];
        assert!(w.iter().all(|p| p.4 <= 1), "frames skipped around the swap at row {i}: {w:?}");
    }
    // Under the attacks the stream goes on (a frame skipped while this test's own thread builds
    // the next message is not a stop).
    let gaps: Vec<u64> = r[i2..i3].windows(2).map(|p| p[1].0 - p[0].0).collect();
    assert!(gaps.iter().all(|&g| g <= 3) && gaps.len() >= 40, "the stream stopped under the attacks: {gaps:?}");
}

#[test]
fn a_vanished_camera_is_reported_and_reconnected() {
    let mut fake = Fake::start();
    let stop = Arc::new(AtomicBool::new(false));
    let a = args("aravis", "builtin", 120, None);
    let h = std::thread::spawn(move || camera_node::run(a, stop));
    std::thread::sleep(Duration::from_secs(2));
    fake.kill();
    // Long enough for the node to give the camera up (4 s without a frame) and reopen it.
    std::thread::sleep(Duration::from_secs(7));
    fake.child = fake_process();
    let s = h.join().unwrap().unwrap();
    assert!(s.outages >= 1, "the outage was not reported");
    assert!(s.reconnects >= 1, "no reconnect");
    assert_eq!(s.frames, 120);
}

#[test]
fn camera_input_errors_are_clear() {
    let _fake = Fake::start();
    let stop = Arc::new(AtomicBool::new(false));
    let e = camera_node::run(args("aravis:no-such-camera", "builtin", 5, None), stop.clone()).unwrap_err().to_string();
    assert!(e.contains("camera `no-such-camera` not found"), "{e}");
    let mut a = args("aravis", "builtin", 5, None);
    a.max_exposure_us = Some(1e9);
    let e = camera_node::run(a, stop.clone()).unwrap_err().to_string();
    assert!(e.contains("--max-exposure-us") && e.contains("exposure time is"), "{e}");
    // A bad controller is refused while the arguments are read, naming the flag.
    use clap::Parser;
    let e = camera_node::Args::try_parse_from(["camera_node", "--controller", "magic"]).unwrap_err().to_string();
    assert!(e.contains("--controller") && e.contains("unknown controller `magic`"), "{e}");
    let e = camera_node::Args::try_parse_from(["camera_node", "--controller", "fixed:-3"]).unwrap_err().to_string();
    assert!(e.contains("must be positive"), "{e}");
    let e = camera_node::run(args("usb:3", "builtin", 5, None), stop.clone()).unwrap_err().to_string();
    assert!(e.contains("expected aravis, aravis:ID or sim:SEQ_DIR"), "{e}");
    let e = camera_node::run(args("sim:/no/such/seq", "builtin", 5, None), stop.clone()).unwrap_err();
    assert!(format!("{e:#}").contains("/no/such/seq"), "{e:#}");
    // Following the weights topic without a key to trust is refused, unless asked for loudly.
    let e = camera_node::run(args("aravis", "topic", 5, None), stop.clone()).unwrap_err().to_string();
    assert!(e.contains("--trust") && e.contains("--insecure-accept-any-weights"), "{e}");
    let mut a = args("aravis", "topic", 5, None);
    a.insecure_accept_any_weights = true;
    assert_eq!(camera_node::run(a, stop.clone()).unwrap().frames, 5);
    let e = camera_node::Args::try_parse_from(["camera_node", "--fps", "1e-300"]).unwrap_err().to_string();
    assert!(e.contains("--fps") && e.contains("frames/s"), "{e}");
    let mut a = args("aravis", "topic", 5, None);
    a.bus.trust = vec![PathBuf::from("/no/such/key.pub")];
    let e = format!("{:#}", camera_node::run(a, stop).unwrap_err());
    assert!(e.contains("/no/such/key.pub"), "{e}");
}

#[test]
fn a_simulated_camera_beside_a_learner_follows_its_policy_versions() {
    let d = fixture::tempdir();
    let seq = fixture::hallway();
    let text = format!(
        r#"
[bus]
prefix = "t-simcam"
[train]
warmup = 200
updates = 1000000
seed = 2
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
count = 1
seq = ["{0}"]
metrics_every_s = 0.3
[camera]
camera = "sim:{0}"
controller = "topic"
fps = 20
"#,
        seq.display()
    );
    let file = d.path().join("launch.toml");
    std::fs::write(&file, text).unwrap();
    let out: PathBuf = d.path().join("run");
    let opts = launcher::LaunchOptions {
        file,
        out: out.clone(),
        budget_updates: None,
        budget_minutes: Some(3.0),
        progress: false,
        resumed_at: None,
    };
    let status = Arc::new(Mutex::new(launcher::LaunchStatus::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (st, sp) = (status.clone(), stop.clone());
    let h = std::thread::spawn(move || launcher::launch(&opts, sp, st));
    let value = |node: &str, k: &str| status.lock().unwrap().metrics.get(node).and_then(|m| m.values.get(k).copied());
    let end = Instant::now() + Duration::from_secs(120);
    let mut target = None;
    let ok = loop {
        if Instant::now() > end || h.is_finished() {
            break false;
        }
        std::thread::sleep(Duration::from_millis(200));
        let (Some(lv), Some(cv)) = (value("learner", "version"), value("camera", "policy_version")) else { continue };
        // Take a learner version, then see the camera reach it (and control a second's worth
        // of frames: a small learner can publish ten versions before the camera's tenth frame).
        let t = *target.get_or_insert(lv.max(10.0));
        if cv >= t && value("camera", "frames").is_some_and(|n| n >= 20.0) {
            break true;
        }
    };
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let res = h.join().unwrap();
    let log = std::fs::read_to_string(out.join("logs/camera.log")).unwrap_or_default();
    assert!(ok, "the camera's policy version never reached the learner's {target:?}; camera log:\n{log}");
    res.unwrap();
    let csv = std::fs::read_to_string(out.join("camera-telemetry.csv")).unwrap();
    assert!(csv.lines().count() > 20, "a row per frame the camera controlled: {csv}\n{log}");
}

#[test]
fn bracketing_capture_writes_a_dataset_ready_for_training_and_recording_keeps_the_stream() {
    let _fake = Fake::start();
    let d = fixture::tempdir();
    let out = d.path().join("brackets");
    let mcap = d.path().join("brackets.mcap");
    let mut a = args("aravis", "builtin", 3, None);
    a.bracket = Some(out.clone());
    a.record_mcap = Some(mcap.clone());
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(s.frames, 15);
    // The loader finds 3 full brackets of the paper's 5 exposures, brighter with exposure.
    let seq = imaging::dataset::Sequence::open(&out).expect("a dataset in the paper's layout");
    assert_eq!(seq.layout.brackets.len(), 3);
    let b = seq.load_bracket(0, None).unwrap();
    let us: Vec<f64> = b.exposures.iter().map(|e| e.0).collect();
    assert_eq!(us, camera_node::BRACKET_US);
    let means: Vec<f64> = b.images.iter().map(|im| im.mean_normalised()).collect();
    assert!(means.windows(2).all(|w| w[1] >= w[0]), "brightness rises with exposure: {means:?}");
    // The same capture recorded as MCAP and imported is the same training sequence.
    let imported = d.path().join("imported");
    assert_eq!(launch::record::import_mcap(&mcap, None, &imported).unwrap(), 15);
    let seq2 = imaging::dataset::Sequence::open(&imported).expect("imported in the paper's layout");
    assert_eq!(seq2.layout.brackets.len(), 3);
    for k in 0..3 {
        let (x, y) = (seq.load_bracket(k, None).unwrap(), seq2.load_bracket(k, None).unwrap());
        assert_eq!(x.exposures, y.exposures);
        assert!(x.images.iter().zip(&y.images).all(|(p, q)| p.data == q.data), "bracket {k}'s images differ");
    }
    // Plain recording: every controlled frame with the exposure it was taken at.
    let rec = d.path().join("rec");
    let mut a = args("aravis", "builtin", 12, None);
    a.record = Some(rec.clone());
    camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    let rows = std::fs::read_to_string(rec.join("cam0.txt")).unwrap();
    assert_eq!(rows.lines().count(), 12);
    assert!(rec.join("cam0/00000011.png").is_file());
}

/// One of the shipped Zenoh configurations (configs/zenoh/) with this test's certificate
/// folder, key prefix and listen endpoint, and `cert` in place of its own certificate name.
pub(crate) fn zenoh_file(dir: &Path, example: &str, cert: &str, prefix: &str, listen: &str) -> PathBuf {
    let text = fixture::zenoh_example(example, dir, cert)
        .replace("\"tls/0.0.0.0:7447\"", &format!("\"{listen}\""))
        .replace("\"tls/0.0.0.0:7448\"", &format!("\"{listen}\""))
        .replace("expo/", &format!("{prefix}/"));
    let f = dir.join(format!("{cert}-{example}"));
    std::fs::write(&f, text).unwrap();
    f
}

#[test]
fn over_mutual_tls_only_the_learners_certificate_delivers_weights_to_the_camera() {
    let d = fixture::tempdir();
    let tls = d.path().join("tls");
    let names = ["learner", "robot", "intruder"].map(String::from).to_vec();
    launch::tls::init(&launch::tls::TlsInitArgs { out: tls.clone(), names, san: vec![] }).unwrap();
    let prefix = "t-mtls";
    let tls_ep = |tcp: String| tcp.replacen("tcp/", "tls/", 1);
    let robot_ep = tls_ep(bus::free_loopback_endpoint().unwrap());
    let robot_cfg = zenoh_file(&tls, "robot-mtls.json5", "robot", prefix, &robot_ep);
    let net = NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 };
    let mut a = args(&format!("sim:{}", fixture::hallway().display()), "topic", 1_000_000, None);
    a.bus.config = Some(camera_launch_file(d.path(), prefix, &net));
    a.bus.zenoh_config = Some(robot_cfg);
    // Unsigned weights would be taken: whatever stops the intruder here is the transport.
    a.insecure_accept_any_weights = true;
    a.fps = Some(30.0);
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let h = std::thread::spawn(move || camera_node::run(a, st));

    let peer = |cert: &str| {
        let cfg = zenoh_file(&tls, "learner-mtls.json5", cert, prefix, &tls_ep(bus::free_loopback_endpoint().unwrap()));
        Bus::open(&BusConfig {
            prefix: prefix.into(),
            connect: vec![robot_ep.clone()],
            zenoh_config: Some(cfg),
            ..BusConfig::default()
        })
        .unwrap()
    };
    let learner = peer("learner");
    // The running version by the camera's telemetry (NO_POLICY: it says none runs).
    const NO_POLICY: u64 = u64::MAX - 1;
    let version = Arc::new(std::sync::atomic::AtomicU64::new(u64::MAX));
    let v2 = version.clone();
    let _tsub = learner
        .subscribe(&keys::telemetry(prefix, "camera"), bus::counter(), move |_, m| {
            if let Message::CameraTelemetry(t) = m {
                v2.store(t.policy_version.unwrap_or(NO_POLICY), std::sync::atomic::Ordering::Relaxed);
            }
        })
        .unwrap();
    let running = || version.load(std::sync::atomic::Ordering::Relaxed);
    let key = keys::weights(prefix);
    let wait = |what: &str, ok: &dyn Fn() -> bool| {
        let end = Instant::now() + Duration::from_secs(30);
        while !ok() {
            assert!(Instant::now() < end, "{what}");
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    let lp = learner.publisher(&key).unwrap();
    wait("the learner never saw the camera's weights subscriber over mTLS", &|| lp.has_subscribers());
    wait("no telemetry (without a policy) reached the learner", &|| running() == NO_POLICY);
    lp.put_bytes(weights_msg(&net, 1, None, |_| {})).unwrap();
    wait("the learner's weights never ran", &|| running() == 1);

    // A peer with a certificate the same CA signed, of another name: connected (it sees the
    // subscriber), but access control drops its put.
    let intruder = peer("intruder");
    let ip = intruder.publisher(&key).unwrap();
    wait("the intruder never connected", &|| ip.has_subscribers());
    ip.put_bytes(weights_msg(&net, 2, None, |_| {})).unwrap();
    // A peer with no certificate: the handshake fails, nothing reaches the camera.
    let bare = d.path().join("bare.json5");
    std::fs::write(
        &bare,
        format!(
            "{{ mode: \"peer\", listen: {{ endpoints: [] }}, scouting: {{ multicast: {{ enabled: false }} }}, transport: {{ link: {{ protocols: [\"tls\"], tls: {{ root_ca_certificate: \"{}\" }} }} }} }}",
            tls.join("ca.pem").display()
        ),
    )
    .unwrap();
    let stranger = Bus::open(&BusConfig {
        prefix: prefix.into(),
        connect: vec![robot_ep.clone()],
        zenoh_config: Some(bare),
        ..BusConfig::default()
    })
    .unwrap();
    let sp = stranger.publisher(&key).unwrap();
    sp.put_bytes(weights_msg(&net, 3, None, |_| {})).unwrap();
    std::thread::sleep(Duration::from_secs(3));
    assert!(!sp.has_subscribers(), "a peer without a certificate got through the handshake");
    assert_eq!(running(), 1, "weights from a peer other than the learner ran");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let s = h.join().unwrap().unwrap();
    assert_eq!(s.versions, [1], "versions swapped in");
    assert_eq!(s.rejected, 0, "the others' weights never reached the camera to be refused");
    assert!(s.frames > 60, "the camera kept streaming ({} frames)", s.frames);
}

/// Waits (until `end`) for the camera node `camera` to send telemetry.
fn wait_for_telemetry(bus: &Bus, prefix: &str, end: Instant) {
    let seen = Arc::new(AtomicBool::new(false));
    let s2 = seen.clone();
    let _tsub = bus
        .subscribe_bytes(&keys::telemetry(prefix, "camera"), move |_, _| {
            s2.store(true, std::sync::atomic::Ordering::Relaxed)
        })
        .unwrap();
    while !seen.load(std::sync::atomic::Ordering::Relaxed) {
        assert!(Instant::now() < end, "no telemetry from the camera node");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A simulated camera node that follows the weights (trusting one key, pulling them when `pull`)
/// on a fresh loopback endpoint, and a policy file of `version` for `expo policy publish`.
struct Deployment {
    d: tempfile::TempDir,
    prefix: &'static str,
    ep: String,
    secret: PathBuf,
    file: PathBuf,
    stop: Arc<AtomicBool>,
    node: std::thread::JoinHandle<anyhow::Result<camera_node::Summary>>,
}

impl Deployment {
    fn start(prefix: &'static str, pull: bool, version: u64) -> Self {
        let d = fixture::tempdir();
        let net = NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 };
        let (secret, public) = policy::signing::generate(&d.path().join("keys"), "deploy").unwrap();
        let ep = bus::free_loopback_endpoint().unwrap();
        let mut a = args(&format!("sim:{}", fixture::hallway().display()), "topic", 1_000_000, None);
        a.bus.config = Some(camera_launch_file(d.path(), prefix, &net));
        a.bus.listen = vec![ep.clone()];
        a.bus.trust = vec![public];
        a.weights_pull = pull;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let node = std::thread::spawn(move || camera_node::run(a, st));
        // A policy file, as `expo policy export` writes them.
        let sac =
            Sac::new(SacConfig { net: net.clone(), threads: 1, cuda: false, seed: 4, ..SacConfig::default() }).unwrap();
        let file = d.path().join("chosen.safetensors");
        agent::policy_weights(&net, &sac.actor, version).write(&file).unwrap();
        // The node opens its camera before the bus: it is up once its telemetry flows.
        let probe =
            Bus::open(&BusConfig { prefix: prefix.into(), connect: vec![ep.clone()], ..BusConfig::default() }).unwrap();
        wait_for_telemetry(&probe, prefix, Instant::now() + Duration::from_secs(60));
        Deployment { d, prefix, ep, secret, file, stop, node }
    }

    fn publish(&self, key: &Path, wait_s: f64) -> launch::policy::Published {
        launch::policy::publish(&launch::policy::PublishArgs {
            weights: self.file.clone(),
            key: key.to_path_buf(),
            connect: vec![self.ep.clone()],
            prefix: self.prefix.into(),
            zenoh_config: None,
            wait_s,
        })
        .unwrap()
    }

    fn stop(self) -> camera_node::Summary {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.node.join().unwrap().unwrap()
    }
}

#[test]
fn expo_policy_publish_deploys_a_signed_policy_to_a_running_camera_node() {
    let dep = Deployment::start("t-publish", false, 77);
    // Its weights subscriber is declared with the telemetry; `publish` waits for it too.
    let p = dep.publish(&dep.secret, 5.0);
    assert!(p.matched, "the camera node's weights subscriber was not found");
    // Signed with a key the camera does not trust: refused.
    let (other, _) = policy::signing::generate(&dep.d.path().join("keys"), "other").unwrap();
    dep.publish(&other, 5.0);
    std::thread::sleep(Duration::from_millis(500));
    let s = dep.stop();
    assert_eq!(s.versions, [77], "the published policy runs");
    assert_eq!(s.rejected_by[1], 1, "the untrusted key's message is refused: {:?}", s.rejected_by);
}

#[test]
fn a_robot_that_pulls_its_weights_takes_a_policy_expo_policy_publish_serves() {
    // `--weights-pull` (slow links) subscribes to nothing: without the pieces served by
    // `expo policy publish` it would never see the deployed policy.
    let dep = Deployment::start("t-publish-pull", true, 41);
    // Serves for 4 s after its 4 s wait: the robot asks for the newest head every half second.
    let p = dep.publish(&dep.secret, 4.0);
    assert!(!p.matched, "a pulling robot has no weights subscriber");
    let s = dep.stop();
    assert_eq!(s.versions, [41], "the published policy, pulled, runs");
    assert_eq!(s.rejected, 0);
}

/// The fake camera's exposure, read from a Mono16 frame's own pixels: it draws
/// `(256 * (x + y + frame)) % 65535 * scale` with `scale = 1 + gain + log10(exposure / 10 ms)`
/// (aravis src/arvfakecamera.c), so neighbours along a row differ by `256 * scale`. `None`
/// where the frame is too dark or too bright to tell.
fn fake_exposure_from_pixels(m: &wire::ImageFrame) -> Option<f64> {
    assert_eq!(m.bits, 16);
    let row: Vec<f64> =
        m.pixels[..m.width as usize * 2].chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f64).collect();
    let mut d: Vec<f64> = row.windows(2).map(|w| w[1] - w[0]).filter(|&d| d > 0.0 && d < 60_000.0).collect();
    let unclipped = row.windows(2).filter(|w| w[0] < 65_000.0 && w[1] < 65_000.0).count();
    if d.len() < 50 || unclipped < 50 {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let scale = d[d.len() / 2] / 256.0;
    (scale > 0.2).then(|| 10_000.0 * 10f64.powf(scale - 1.0 - m.gain_db))
}

/// Subscribes to a camera node's frames on `hub`.
fn frames_of(hub: &Bus, prefix: &str, node: &str) -> (Arc<Mutex<Vec<wire::ImageFrame>>>, bus::Declared) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    let sub = hub
        .subscribe(&keys::image(prefix, node), bus::counter(), move |_, m| {
            if let Message::Image(f) = m {
                g.lock().unwrap().push(f);
            }
        })
        .unwrap();
    (got, sub)
}

fn bus_pair(prefix: &str) -> (Bus, String) {
    let ep = bus::free_loopback_endpoint().unwrap();
    let hub =
        Bus::open(&BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() }).unwrap();
    (hub, ep)
}

#[test]
fn every_frame_goes_out_with_the_exposure_that_made_it() {
    let _fake = Fake::start();
    let d = fixture::tempdir();
    let prefix = "t-frames";
    let (hub, ep) = bus_pair(prefix);
    let (got, _sub) = frames_of(&hub, prefix, "camera");
    let csv = d.path().join("frames.csv");
    let mut a = args("aravis", "builtin", 60, Some(&csv));
    a.bus.connect = vec![ep];
    a.bus.prefix = Some(prefix.into());
    a.publish = true;
    std::thread::sleep(Duration::from_millis(500));
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let got = got.lock().unwrap().clone();
    assert_eq!(s.published, 60);
    assert!(got.len() >= 55, "{} of 60 frames arrived", got.len());
    let r = rows(&csv);
    for m in &got {
        assert_eq!((m.width, m.height, m.bits, m.node.as_str()), (512, 512, 16, "camera"));
        assert_eq!(m.meta, wire::FrameMeta::Commanded, "the fake camera sends no chunk data");
        assert!(m.host_stamp_ns > 1_700_000_000_000_000_000 && m.camera_stamp_ns > 0);
        // The same frame in the telemetry: same id, same exposure.
        let row = r.iter().find(|x| x.0 == m.frame).expect("the frame's telemetry row");
        assert_eq!(row.1, m.exposure_us);
    }
    assert!(got.windows(2).all(|w| w[1].frame > w[0].frame && w[1].host_stamp_ns >= w[0].host_stamp_ns));
    // The truth of the metadata: the exposure the fake drew each frame with, read from its
    // pixels, is the exposure the message names, through the controller's moves from 5 ms.
    let checked: Vec<(f64, f64)> =
        got.iter().filter_map(|m| fake_exposure_from_pixels(m).map(|e| (e, m.exposure_us))).collect();
    let moves = got.windows(2).filter(|w| (w[1].exposure_us - w[0].exposure_us).abs() > 100.0).count();
    assert!(checked.len() >= 40 && moves >= 3, "{} frames readable, {moves} exposure moves", checked.len());
    let right = checked.iter().filter(|(e, said)| (e - said).abs() <= 0.03 * said).count();
    assert!(
        right * 100 >= checked.len() * 95,
        "{right} of {} frames name the exposure they show: {checked:?}",
        checked.len()
    );
}

#[test]
fn the_simulated_camera_publishes_frames_stamped_with_their_own_settings() {
    let d = fixture::tempdir();
    let prefix = "t-simframes";
    let (hub, ep) = bus_pair(prefix);
    let (got, _sub) = frames_of(&hub, prefix, "sim");
    let csv = d.path().join("sim.csv");
    let cam = format!("sim:{}", fixture::hallway().display());
    let mut a = args(&cam, "builtin", 40, Some(&csv));
    a.bus.connect = vec![ep];
    a.bus.prefix = Some(prefix.into());
    a.bus.name = Some("sim".into());
    a.publish_every = Some(2);
    a.sim_size = (128, 96);
    a.fps = Some(40.0);
    std::thread::sleep(Duration::from_millis(500));
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(s.published, 20, "every 2nd of 40");
    let got = got.lock().unwrap().clone();
    assert!(got.len() >= 18, "{}", got.len());
    let r = rows(&csv);
    for m in &got {
        assert_eq!((m.width, m.height, m.bits, m.meta), (128, 96, 16, wire::FrameMeta::Chunk));
        let row = r.iter().find(|x| x.0 == m.frame).expect("row");
        // The pixels are the frame the controller saw (its telemetry mean is of the network's
        // 84x84 view of it).
        let mean = m.pixels.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f64).sum::<f64>()
            / (m.width * m.height) as f64
            / 65_535.0;
        assert!((mean - row.2).abs() < 0.005, "frame {}: pixels' mean {mean}, telemetry {}", m.frame, row.2);
        assert_eq!(row.1, m.exposure_us);
    }
}

#[test]
fn the_sfnc_camera_is_held_at_mid_grey_and_reads_back_through_its_own_names() {
    let xml = sfnc_xml();
    let _fake = Fake::start_with(&["-g", xml.to_str().unwrap()]);
    {
        let cam = camera_node::aravis_cam::AravisCamera::open(None, None, None).unwrap();
        let f = cam.features();
        assert_eq!(f.naming(), "SFNC");
        assert_eq!(f.exposure, camera_node::aravis_cam::Feature::Float("ExposureTime"));
        assert_eq!(f.gain, Some(camera_node::aravis_cam::Feature::Float("Gain")));
        assert_eq!((f.exposure_auto, f.gain_auto), (Some("ExposureAuto"), Some("GainAuto")));
    }
    let d = fixture::tempdir();
    let csv = d.path().join("sfnc.csv");
    let mut a = args("aravis", "builtin", 80, Some(&csv));
    a.fps = Some(30.0);
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    let r = rows(&csv);
    let (mean, spread) = settled(&r, 20);
    assert!((mean - 0.5).abs() < 0.1 && spread < 0.05, "settles at {mean:.3} (spread {spread:.3})");
    // Commands go out on the camera's 1 µs grid, and ExposureTime reads back what was set.
    assert!(r.iter().all(|x| x.1.fract() == 0.0), "exposures off the 1 µs grid");
    let (t, g) = s.read_back.expect("read back");
    assert_eq!((t, g), s.last_exposure, "ExposureTime/Gain read back");
    accounted(&r).unwrap();
}

#[test]
fn a_lossy_link_loses_frames_not_the_stream_nor_control() {
    // 0.5% of stream packets lost (the fake camera does not resend): many frames arrive
    // incomplete; they are counted and dropped, the stream and the control loop carry on.
    let _fake = Fake::start_with(&["-r", "5"]);
    let d = fixture::tempdir();
    let csv = d.path().join("lossy.csv");
    let t = Instant::now();
    let a = args("aravis", "builtin", 150, Some(&csv));
    let s = camera_node::run(a, Arc::new(AtomicBool::new(false))).unwrap();
    let took = t.elapsed();
    assert_eq!(s.frames, 150);
    assert!(took < Duration::from_secs(120), "150 frames took {took:?}");
    assert!(s.incomplete > 0, "no frame was incomplete: the loss did not happen, the test shows nothing");
    assert_eq!(s.reconnects, 0, "the stream was torn down {} times", s.reconnects);
    let r = rows(&csv);
    accounted(&r).unwrap();
    let (mean, _) = settled(&r, 20);
    assert!((mean - 0.5).abs() < 0.12, "control kept: settles at {mean:.3}");
    eprintln!(
        "-r 5: {} frames in {:.1} s ({:.1} fps), {} incomplete, {} outages",
        s.frames,
        took.as_secs_f64(),
        s.frames as f64 / took.as_secs_f64(),
        s.incomplete,
        s.outages
    );
}

#[test]
fn zhang24_captures_its_brackets_from_the_live_camera_and_holds_mid_grey_between_them() {
    let _fake = Fake::start();
    let d = fixture::tempdir();
    let csv = d.path().join("zhang24.csv");
    let s = camera_node::run(args("aravis", "zhang24", 150, Some(&csv)), Arc::new(AtomicBool::new(false))).unwrap();
    let r = rows(&csv);
    accounted(&r).unwrap();
    // Each bracket: five consecutive frames shown at the paper's exposures, in order (the
    // telemetry's exposure is what the frame was taken with, not what was asked).
    let is = |x: f64, us: f64| (x - us).abs() <= camera_node::BRACKET_TOLERANCE * us;
    let shown = r.windows(5).filter(|w| w.iter().zip(camera_node::BRACKET_US).all(|(x, us)| is(x.1, us))).count();
    assert!(s.brackets >= 4 && shown as u64 == s.brackets, "{} brackets, {shown} seen in the telemetry", s.brackets);
    // Between brackets the choice holds the camera near mid-grey (the node's starting 5 ms,
    // held, shows the fake's pattern at 0.35; 50 µs is black, 20 ms 0.61).
    let between: Vec<f64> = r[r.len() - 40..]
        .iter()
        .filter(|x| !camera_node::BRACKET_US.iter().any(|&us| is(x.1, us)))
        .map(|x| x.2)
        .collect();
    let mean = between.iter().sum::<f64>() / between.len() as f64;
    assert!(between.len() >= 20 && (mean - 0.5).abs() < 0.08, "{} frames between brackets at {mean:.3}", between.len());
}

/// A full disk under one recording (Linux's /dev/full fails every write with ENOSPC): the node
/// controls the camera to the end of its run, the other recording is whole, the log names the
/// file and the frame at once, and the node ends with status 1 naming what was not recorded.
#[test]
fn a_recording_that_fails_stops_alone_and_the_node_says_so_when_it_ends() {
    let d = fixture::tempdir();
    let mcap = d.path().join("run.mcap");
    let bin = launcher::bin_dir().expect("node binaries built").join("camera_node");
    let cam = format!("sim:{}", fixture::hallway().display());
    let out = Command::new(bin)
        .args(["--camera", &cam, "--sim-size", "160x120", "--fps", "60", "--frames", "120"])
        .args(["--controller", "builtin", "--command-latency", "1", "--telemetry-csv", "/dev/full"])
        .arg("--record-mcap")
        .arg(&mcap)
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let logged = err.lines().position(|l| {
        l.contains("ERROR") && l.contains("--telemetry-csv /dev/full") && l.contains("recording stopped at frame")
    });
    let stopped = err.lines().position(|l| l.contains("camera node stopped: 120 frames"));
    assert!(logged.is_some() && logged < stopped, "said at once, not only at the end: {err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(
        last.contains("--telemetry-csv /dev/full: stopped at frame")
            && last.contains("No space left on device")
            && last.contains("120 frames not recorded"),
        "{last}"
    );
    // The other recording has every frame, and control went on: the exposure moved from its
    // 5 ms start to put the scene on target.
    let t: Vec<ros::msg::FrameTelemetry> =
        ros::record::read(&mcap).unwrap().into_iter().filter_map(|r| r.telemetry).collect();
    assert_eq!(t.len(), 120, "every frame recorded in the MCAP");
    assert!(t.windows(2).all(|w| w[1].frame > w[0].frame));
    let tail: Vec<f64> = t[80..].iter().map(|x| x.mean_intensity).collect();
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    let moved = t.iter().map(|x| x.exposure_us).fold(f64::NAN, f64::min) < 0.8 * t[0].exposure_us
        || t.iter().map(|x| x.exposure_us).fold(f64::NAN, f64::max) > 1.25 * t[0].exposure_us;
    assert!(
        moved && (mean - 0.5).abs() < 0.12,
        "controlled: settles at {mean:.3}, exposures {:?}",
        t.iter().map(|x| x.exposure_us as u64).collect::<Vec<_>>()
    );
}
