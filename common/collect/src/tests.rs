//! The upload path end to end in one process: a spool, an uploader and a store on a
//! `MemoryHub`, with the faults a robot's link and a store meet.

use crate::pack::Collected;
use crate::spool::Spool;
use crate::store::{Store, StoreConfig};
use crate::upload::{Outcome, UploadConfig, Uploader};
use crate::{RobotKey, Robots};
use bus::{Bus, MemoryHub};
use ed25519_dalek::SigningKey;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn key(seed: u8) -> SigningKey {
    SigningKey::from_bytes(&[seed; 32])
}

/// Writes a burst of `brackets` brackets of three exposures, 64x48 16-bit frames with texture
/// (so PNG has something to compress), into the spool, and finishes it.
fn burst(spool: &Spool, robot: &str, n: u64, brackets: usize) -> String {
    let name = format!("{robot}-{:013}", 1_700_000_000_000 + n);
    let dir = spool.begin(&name).unwrap();
    let mut w = imaging::dataset::SequenceWriter::new(&dir).unwrap();
    std::fs::write(dir.join("crf.yaml"), imaging::Response::linear().to_g_func_yaml()).unwrap();
    for b in 0..brackets {
        for (k, t) in [100.0, 1000.0, 10_000.0].into_iter().enumerate() {
            let data = (0..64 * 48).map(|i| ((i * 37 + b * 11) % 4096 * (k + 1) * 4) as u16).collect();
            let img = imaging::Image::from_vec(64, 48, data).unwrap();
            w.write_stamped(&img, b as f64 * 0.1 + k as f64 * 0.02, t, 0.0).unwrap();
        }
    }
    let c = Collected {
        robot: robot.into(),
        sequence: name.clone(),
        collected_unix_ms: 1_700_000_000_000 + n,
        policy_version: Some(7),
        brightness: [0.2, 0.6],
        brackets: brackets as u32,
        raw_bytes: (brackets * 3 * 64 * 48 * 2) as u64,
    };
    spool.finish(&c).unwrap();
    name
}

struct Bed {
    hub: Arc<MemoryHub>,
    _robot_dir: tempfile::TempDir,
    store_dir: tempfile::TempDir,
    spool: Arc<Spool>,
    robots: Robots,
}

fn bed() -> Bed {
    let robot_dir = tempfile::tempdir().unwrap();
    let spool = Arc::new(Spool::open(robot_dir.path(), 1 << 30).unwrap());
    Bed {
        hub: MemoryHub::new(),
        _robot_dir: robot_dir,
        store_dir: tempfile::tempdir().unwrap(),
        spool,
        robots: Robots::from_keys(vec![("robot1".into(), key(1).verifying_key())]),
    }
}

impl Bed {
    fn store(&self) -> Arc<Store> {
        let cfg = StoreConfig {
            dir: self.store_dir.path().to_path_buf(),
            prefix: "expo".into(),
            name: "store".into(),
            robots: self.robots.clone(),
            max_sequence_bytes: 1 << 30,
        };
        Arc::new(Store::open(cfg).unwrap())
    }

    fn uploader(&self, robot: &str, seed: u8) -> Uploader {
        let mut cfg = UploadConfig::new("expo", robot, 0.0);
        cfg.timeout = Duration::from_millis(200);
        Uploader::new(Bus::memory(&self.hub), cfg, RobotKey::from_key(key(seed)), self.spool.clone())
    }
}

fn files_equal(a: &Path, b: &Path) {
    for rel in ["cam0.txt", "cam0/00000000.png", "cam0/00000005.png", "collected.json"] {
        assert_eq!(std::fs::read(a.join(rel)).unwrap(), std::fs::read(b.join(rel)).unwrap(), "{rel}");
    }
}

fn staging_empty(dir: &Path) {
    for d in ["chunks", "offers"] {
        let n = std::fs::read_dir(dir.join(".staging").join(d)).unwrap().count();
        assert_eq!(n, 0, "{d} left in the store's staging");
    }
}

#[test]
fn a_collected_sequence_arrives_whole_once_with_its_provenance_and_leaves_the_spool() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let heard = Arc::new(std::sync::Mutex::new(Vec::new()));
    let h = heard.clone();
    let _sub = Bus::memory(&bed.hub)
        .subscribe(&wire::keys::all_dataset_new("expo"), bus::counter(), move |_, m| h.lock().unwrap().push(m))
        .unwrap();
    let name = burst(&bed.spool, "robot1", 1, 3);
    let copy = tempfile::tempdir().unwrap();
    for rel in ["cam0.txt", "cam0/00000000.png", "cam0/00000005.png", "collected.json"] {
        std::fs::create_dir_all(copy.path().join("cam0")).unwrap();
        std::fs::copy(bed.spool.dir().join(&name).join(rel), copy.path().join(rel)).unwrap();
    }
    let mut up = bed.uploader("robot1", 1);
    let stop = AtomicBool::new(false);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Done);
    let kept = bed.store_dir.path().join(&name);
    files_equal(copy.path(), &kept);
    let seq = imaging::dataset::Sequence::open(&kept).unwrap();
    assert_eq!(seq.len(), 3);
    let e = &store.entries()[0];
    assert_eq!((e.robot.as_str(), e.policy_version, e.brackets, e.frames), ("robot1", Some(7), 3, 9));
    assert_eq!(e.brightness, [0.2, 0.6]);
    let prov: wire::DatasetEntry =
        serde_json::from_slice(&std::fs::read(kept.join("provenance.json")).unwrap()).unwrap();
    assert_eq!(&prov, e);
    match &heard.lock().unwrap()[..] {
        [wire::Message::Dataset(d)] => assert_eq!(d, e),
        other => panic!("one announcement expected: {other:?}"),
    }
    assert!(bed.spool.sequences().unwrap().is_empty(), "uploaded, so gone from the spool");
    staging_empty(bed.store_dir.path());
    assert_eq!(store.stats.duplicate_chunks.load(Ordering::Relaxed), 0);
    // PNG shrinks the frames: the ratio a robot's link gains.
    let (raw, sent) = (up.stats.raw_bytes.load(Ordering::Relaxed), up.stats.file_bytes.load(Ordering::Relaxed));
    assert!(raw > sent, "raw {raw} vs {sent}");
    // A second upload of the same sequence changes nothing (the store answers Done at once).
    let again = burst(&bed.spool, "robot1", 1, 3);
    assert_eq!(again, name);
    let before = up.stats.chunks_sent.load(Ordering::Relaxed);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Done);
    assert_eq!(up.stats.chunks_sent.load(Ordering::Relaxed), before, "nothing sent twice");
    assert_eq!(store.entries().len(), 1);
    // The list answers late joiners.
    let listed = Bus::memory(&bed.hub).request(&wire::keys::dataset_list("expo"), &[], Duration::from_secs(1)).unwrap();
    assert_eq!(listed.len(), 1);
}

#[test]
fn a_chunk_with_a_bad_hash_is_refused_and_sent_again() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let name = burst(&bed.spool, "robot1", 1, 2);
    let mut up = bed.uploader("robot1", 1);
    up.corrupt_next.store(2, Ordering::Relaxed);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)), Outcome::Done);
    assert_eq!(store.stats.chunks_refused.load(Ordering::Relaxed), 2);
    assert_eq!(up.stats.chunks_refused.load(Ordering::Relaxed), 2);
    let seq = imaging::dataset::Sequence::open(&bed.store_dir.path().join(&name)).unwrap();
    assert_eq!(seq.len(), 2, "whole, from the good copies");
}

#[test]
fn an_upload_signed_by_an_unknown_key_or_a_forged_one_is_refused_and_stores_nothing() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    // robot2 has no key at the store.
    let name = burst(&bed.spool, "robot2", 1, 2);
    let mut up = bed.uploader("robot2", 2);
    match up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)) {
        Outcome::Refused(why) => assert!(why.contains("robot `robot2` has no trusted key"), "{why}"),
        other => panic!("{other:?}"),
    }
    // robot1's name, another key: a forgery.
    let name = burst(&bed.spool, "robot1", 2, 2);
    let mut up = bed.uploader("robot1", 9);
    match up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)) {
        Outcome::Refused(why) => assert!(why.contains("does not verify under robot `robot1`'s key"), "{why}"),
        other => panic!("{other:?}"),
    }
    // Chunks sent without an offer the store took are refused too.
    let chunk = wire::Upload::Chunk { robot: "robot1".into(), sequence: name.clone(), hash: [0; 32], bytes: vec![1] };
    let req = wire::encode(&wire::Message::Upload(chunk)).unwrap();
    assert!(matches!(store.handle("expo/dataset/upload/robot1", &req), wire::UploadReply::Refused { .. }));
    // And a robot cannot speak for another.
    let commit =
        wire::encode(&wire::Message::Upload(wire::Upload::Commit { robot: "robot1".into(), sequence: name })).unwrap();
    match store.handle("expo/dataset/upload/robot2", &commit) {
        wire::UploadReply::Refused { reason, retry: false } => {
            assert!(reason.contains("asks on `robot2`'s key"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    assert!(store.entries().is_empty());
    assert_eq!(store.stats.offers_refused.load(Ordering::Relaxed), 2);
    staging_empty(bed.store_dir.path());
    assert_eq!(std::fs::read_dir(bed.store_dir.path()).unwrap().count(), 1, "only .staging");
    // Garbage never panics the store.
    for junk in [&b""[..], b"EXPO", &[0u8; 64]] {
        assert!(matches!(store.handle("expo/dataset/upload/robot1", junk), wire::UploadReply::Refused { .. }));
    }
}

#[test]
fn a_store_restarted_mid_upload_resumes_it_without_a_chunk_sent_twice() {
    let bed = bed();
    let name = burst(&bed.spool, "robot1", 1, 4);
    let total_chunks = {
        let c = Spool::collected(&bed.spool.dir().join(&name)).unwrap();
        crate::pack::manifest(&bed.spool.dir().join(&name), &c, crate::CHUNK_SIZE).unwrap().chunks().len()
    };
    assert!(total_chunks >= 8, "{total_chunks} chunks: too few to cut in the middle");
    // The first store answers the offer and 5 chunks, then is gone (stops answering).
    let first = bed.store();
    let answered = Arc::new(AtomicU64::new(0));
    let (f, a) = (first.clone(), answered.clone());
    let cut = Bus::memory(&bed.hub)
        .respond(&wire::keys::all_uploads("expo"), move |k, p| {
            if a.fetch_add(1, Ordering::Relaxed) >= 6 {
                return Vec::new();
            }
            vec![wire::encode(&wire::Message::UploadReply(f.handle(k, p))).unwrap()]
        })
        .unwrap();
    let mut up = bed.uploader("robot1", 1);
    let stop = AtomicBool::new(false);
    assert!(matches!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Again(_)));
    assert_eq!(first.stats.chunks_stored.load(Ordering::Relaxed), 5);
    drop(cut);
    drop(first);
    // A new store process on the same directory takes the offer and chunks back.
    let second = bed.store();
    let _serving = second.serve(&Bus::memory(&bed.hub)).unwrap();
    let sent_before = up.stats.chunks_sent.load(Ordering::Relaxed);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Done);
    let resent = up.stats.chunks_sent.load(Ordering::Relaxed) - sent_before;
    // The sixth chunk was sent and never answered: it is sent again, the five stored ones not.
    assert_eq!(resent as usize, total_chunks - 5);
    assert_eq!(second.stats.duplicate_chunks.load(Ordering::Relaxed), 0);
    assert_eq!(up.stats.link_failures.load(Ordering::Relaxed), 1);
    assert_eq!(imaging::dataset::Sequence::open(&bed.store_dir.path().join(&name)).unwrap().len(), 4);
    staging_empty(bed.store_dir.path());
}

#[test]
fn a_full_spool_drops_its_oldest_sequences_first_and_counts_them() {
    let d = tempfile::tempdir().unwrap();
    let probe = Spool::open(d.path(), u64::MAX).unwrap();
    burst(&probe, "robot1", 0, 2);
    let one = crate::spool::size_of(d.path());
    drop(probe);
    let d = tempfile::tempdir().unwrap();
    // Room for two and a half.
    let spool = Spool::open(d.path(), one * 5 / 2).unwrap();
    let names: Vec<String> = (1..=4).map(|n| burst(&spool, "robot1", n, 2)).collect();
    let left: Vec<String> =
        spool.sequences().unwrap().iter().map(|p| p.file_name().unwrap().to_str().unwrap().to_string()).collect();
    assert_eq!(left, names[2..], "the two oldest went");
    assert_eq!(spool.dropped.load(Ordering::Relaxed), 2);
    assert!(spool.bytes() <= one * 5 / 2);
    // A burst cut short (the node stopped) is no sequence: the next start clears it.
    spool.begin("robot1-9999999999999").unwrap();
    drop(spool);
    let spool = Spool::open(d.path(), one * 5 / 2).unwrap();
    assert_eq!(spool.sequences().unwrap().len(), 2);
    assert_eq!(std::fs::read_dir(d.path().join(crate::spool::PARTIAL)).unwrap().count(), 0);
}

#[test]
fn a_sequence_that_fails_the_datasets_checks_is_refused_with_its_reason_and_never_kept() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let name = burst(&bed.spool, "robot1", 1, 1);
    let mut up = bed.uploader("robot1", 1);
    match up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)) {
        Outcome::Refused(why) => assert!(why.contains("1 whole brackets: at least 2"), "{why}"),
        other => panic!("{other:?}"),
    }
    // A frame listed in cam0.txt whose file is not a PNG.
    let name = burst(&bed.spool, "robot1", 2, 2);
    std::fs::write(bed.spool.dir().join(&name).join("cam0/00000004.png"), b"not a png").unwrap();
    match up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)) {
        Outcome::Refused(why) => assert!(why.contains("00000004.png"), "{why}"),
        other => panic!("{other:?}"),
    }
    // No response curve: the simulator could not re-expose the frames.
    let name = burst(&bed.spool, "robot1", 3, 2);
    std::fs::remove_file(bed.spool.dir().join(&name).join("crf.yaml")).unwrap();
    match up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)) {
        Outcome::Refused(why) => assert!(why.contains("no response curve"), "{why}"),
        other => panic!("{other:?}"),
    }
    assert!(store.entries().is_empty());
    assert_eq!(store.stats.sequences_refused.load(Ordering::Relaxed), 3);
    assert!(!bed.store_dir.path().join(&name).exists());
    assert_eq!(std::fs::read_dir(bed.store_dir.path().join(".staging/assemble")).unwrap().count(), 0);
    staging_empty(bed.store_dir.path());
    assert!(bed.spool.sequences().unwrap().is_empty(), "refused for good: gone from the spool");
}
