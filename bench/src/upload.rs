//! `expo bench`'s figures of the loop back from the robot (`collect`): what a bracket costs on
//! the wire after compression, what the paced upload achieves, and what an upload running
//! beside the camera's control step does to the step's tail.
//!
//! - `collect_bytes_per_bracket`, `collect_png_ratio`: the paper's five exposures as the robot
//!   writes them (16-bit PNG), on BorealHDR's real frames when `../shared` is there, else on a
//!   generated corridor (`collect_input` says which);
//! - `upload_kbps` at `upload_pace_kbps` (20 000: the robot's 20 Mbit/s link): sequences of
//!   those brackets from a spool through a Zenoh session to a dataset store in another, on
//!   loopback, bytes of chunks sent over the time from the first offer to the last answer;
//! - `control_step_p99_ms` and `control_step_p99_during_upload_ms`: the control step's 99th
//!   percentile on the AVX2 kernel (the one `control_step_avx2_ms` names; the best kernel where
//!   AVX2 is missing, said in `control_step_p99_kernel`), idle and while that upload runs, and
//!   the medians beside them (the target is the p99 during an upload against
//!   `control_step_avx2_ms`, a median, + 0.2 ms).

use anyhow::Context as _;
use bus::{Bus, BusConfig};
use collect::pack::Collected;
use collect::spool::Spool;
use collect::store::{Store, StoreConfig};
use collect::upload::{UploadConfig, Uploader};
use ed25519_dalek::SigningKey;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The pace the figures are measured at, kbit/s: a 20 Mbit/s robot link.
pub const PACE_KBPS: f64 = 20_000.0;
/// Sequences uploaded, and brackets in each.
const SEQUENCES: usize = 3;
const BRACKETS: usize = 3;

/// The real frames when the shared data is beside the workspace.
fn real_sequence() -> Option<PathBuf> {
    let shared = std::env::var_os("EXPO_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    let p = shared.join("data/borealhdr_sample");
    p.join("cam0.txt").is_file().then_some(p)
}

/// Writes `SEQUENCES` bursts of `BRACKETS` brackets (the source's brackets in turn, its own
/// exposures) into `spool`, as a robot's camera node does; the source's description.
fn fill_spool(spool: &Spool, robot: &str, work: &Path) -> anyhow::Result<String> {
    let (dir, what) = match real_sequence() {
        Some(p) => (p, "BorealHDR sample (real frames), 16-bit PNG"),
        None => {
            let gen = scenes::synthetic::GeneratorConfig::new(scenes::synthetic::SceneKind::Corridor, BRACKETS, 7);
            let d = work.join("corridor");
            scenes::synthetic::generate(&gen, &d, &|| {})?;
            (d, "generated corridor 512x384 (no ../shared), 16-bit PNG")
        }
    };
    let seq = imaging::dataset::Sequence::open(&dir)?;
    let response = imaging::Response::find_beside(&dir).context("the bench sequence's response curve")?;
    for s in 0..SEQUENCES {
        let name = format!("{robot}-{:013}", 1_700_000_000_000u64 + s as u64);
        let out = spool.begin(&name)?;
        std::fs::copy(&response, out.join(response.file_name().context("a response file name")?))?;
        let mut w = imaging::dataset::SequenceWriter::new(&out)?;
        let mut raw = 0u64;
        for b in 0..BRACKETS {
            let br = seq.load_bracket((s * BRACKETS + b) % seq.len(), None)?;
            for (img, e) in br.images.iter().zip(&br.exposures) {
                w.write_stamped(img, (b * 5) as f64 * 0.05, e.0, 0.0)?;
                raw += (img.width * img.height * 2) as u64;
            }
        }
        drop(w);
        let c = Collected {
            provenance: wire::Provenance {
                robot: robot.into(),
                sequence: name,
                collected_unix_ms: 1_700_000_000_000 + s as u64,
                policy_version: None,
                brightness: [0.0, 1.0],
                brackets: BRACKETS as u32,
            },
            raw_bytes: raw,
        };
        spool.finish(&c)?;
    }
    Ok(what.to_string())
}

/// `nodes::control_step_times` on `kernel` with the policy `w` (the paper's actor).
fn control_times(w: &policy::PolicyWeights, iters: usize, kernel: policy::fast::Kernel) -> anyhow::Result<Vec<f64>> {
    let mut policy = policy::PolicyController::fast_with(w, "bench", kernel)?;
    crate::nodes::control_step_times(&mut policy, iters)
}

fn p99(t: &[f64]) -> f64 {
    t[(t.len() * 99 / 100).min(t.len() - 1)]
}

pub fn figures(iters: usize) -> anyhow::Result<serde_json::Value> {
    let work = tempfile::tempdir()?;
    let robot = "robot1";
    let spool = Arc::new(Spool::open(&work.path().join("spool"), u64::MAX)?);
    let input = fill_spool(&spool, robot, work.path())?;
    let (png, raw): (u64, u64) = spool
        .sequences()?
        .iter()
        .map(|d| Spool::collected(d).map(|c| (collect::spool::size_of(d), c.raw_bytes)))
        .collect::<collect::Result<Vec<_>>>()?
        .into_iter()
        .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    let brackets = (SEQUENCES * BRACKETS) as f64;

    let kernel = match policy::fast::Kernel::Avx2.available() {
        true => policy::fast::Kernel::Avx2,
        false => policy::fast::Kernel::from_env().map_err(|e| anyhow::anyhow!(e))?,
    };
    tch::set_num_threads(1);
    let sac = agent::Sac::new(agent::SacConfig { threads: 1, cuda: false, ..agent::SacConfig::default() })?;
    let w = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    let idle = control_times(&w, iters, kernel)?;

    // A store in one session, the robot's uploader in another, on loopback.
    let ep = bus::free_loopback_endpoint()?;
    let prefix = "bench-upload";
    let store_bus = Bus::open(&BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() })?;
    let robot_bus = Bus::open_within(
        &BusConfig { prefix: prefix.into(), connect: vec![ep], ..BusConfig::default() },
        Duration::from_secs(10),
    )?;
    let key = SigningKey::from_bytes(&[7; 32]);
    let store_key = SigningKey::from_bytes(&[8; 32]);
    let trusted = collect::TrustedStore::from_key(store_key.verifying_key());
    let mut cfg = StoreConfig::new(
        &work.path().join("store"),
        prefix,
        "store",
        collect::Robots::from_keys(vec![(robot.into(), key.verifying_key())]),
        collect::StoreKey::from_key(store_key),
    );
    cfg.max_sequence_bytes = 1 << 32;
    cfg.robot_quota_bytes = 1 << 33;
    let store = Arc::new(Store::open(cfg)?);
    let _served = store.serve(&store_bus)?;
    let mut up = Uploader::new(
        robot_bus,
        UploadConfig::new(prefix, robot, PACE_KBPS),
        collect::RobotKey::from_key(key),
        trusted,
        spool.clone(),
    );
    let stats = up.stats.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let t0 = Instant::now();
    let uploading = std::thread::spawn(move || up.run(&st));
    // The control step measured while the upload runs (the first part of it at least).
    let during = control_times(&w, iters, kernel)?;
    let steps_done_at = stats.bytes_sent.load(Ordering::Relaxed);
    let done = bus::wait_until(Duration::from_secs(300), || spool.sequences().is_ok_and(|v| v.is_empty()));
    let elapsed = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    let _ = uploading.join();
    anyhow::ensure!(done, "bench upload: the spool did not empty within 300 s");
    let sent = stats.bytes_sent.load(Ordering::Relaxed);
    Ok(json!({
        "collect_bytes_per_bracket": png as f64 / brackets,
        "collect_png_ratio": png as f64 / raw as f64,
        "collect_input": input,
        "upload_kbps": sent as f64 * 8.0 / 1e3 / elapsed,
        "upload_pace_kbps": PACE_KBPS,
        "upload_bytes": sent,
        "upload_sequences": stats.sequences.load(Ordering::Relaxed),
        "upload_input": format!("{SEQUENCES} sequences of {BRACKETS} brackets, spool -> Uploader (Zenoh session) -> Store (another session), loopback TCP"),
        "control_step_median_ms": idle[idle.len() / 2],
        "control_step_median_during_upload_ms": during[during.len() / 2],
        "control_step_p99_ms": p99(&idle),
        "control_step_p99_during_upload_ms": p99(&during),
        "control_step_p99_upload_bytes_meanwhile": steps_done_at,
        "control_step_p99_kernel": kernel.name(),
    }))
}
