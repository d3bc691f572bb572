//! The upload path end to end in one process: a spool, an uploader and a store on a
//! `MemoryHub`, with the faults a robot's link and a store meet.

use crate::pack::Collected;
use crate::spool::Spool;
use crate::store::{Store, StoreConfig};
use crate::upload::{Outcome, UploadConfig, Uploader};
use crate::{RobotKey, Robots, StoreKey, TrustedStore};
use bus::{Bus, MemoryHub};
use ed25519_dalek::SigningKey;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The store's key in these tests.
const STORE_SEED: u8 = 200;

/// A request's encoding with a fresh nonce.
fn request(up: wire::Upload) -> Vec<u8> {
    wire::encode(&wire::Message::Upload(wire::UploadRequest { nonce: crate::nonce(), upload: up })).unwrap()
}

/// The store's reply to `req` on `key` (it always answers a request that decodes).
fn reply(store: &Store, key: &str, req: &[u8]) -> wire::UploadReply {
    store.handle(key, req).expect("an answer").reply
}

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
        provenance: wire::Provenance {
            robot: robot.into(),
            sequence: name.clone(),
            collected_unix_ms: 1_700_000_000_000 + n,
            policy_version: Some(7),
            brightness: [0.2, 0.6],
            brackets: brackets as u32,
        },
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
        let cfg = StoreConfig::new(
            self.store_dir.path(),
            "expo",
            "store",
            self.robots.clone(),
            StoreKey::from_key(key(STORE_SEED)),
        );
        Arc::new(Store::open(cfg).unwrap())
    }

    fn uploader(&self, robot: &str, seed: u8) -> Uploader {
        let mut cfg = UploadConfig::new("expo", robot, 0.0);
        cfg.timeout = Duration::from_millis(200);
        let store = TrustedStore::from_key(key(STORE_SEED).verifying_key());
        Uploader::new(Bus::memory(&self.hub), cfg, RobotKey::from_key(key(seed)), store, self.spool.clone())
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
    assert!(matches!(reply(&store, "expo/dataset/upload/robot1", &request(chunk)), wire::UploadReply::Refused { .. }));
    // And a robot cannot speak for another.
    let commit = request(wire::Upload::Commit { robot: "robot1".into(), sequence: name });
    match reply(&store, "expo/dataset/upload/robot2", &commit) {
        wire::UploadReply::Refused { reason, retry: false } => {
            assert!(reason.contains("asks on `robot2`'s key"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    assert!(store.entries().is_empty());
    assert_eq!(store.stats.offers_refused.load(Ordering::Relaxed), 2);
    staging_empty(bed.store_dir.path());
    assert_eq!(std::fs::read_dir(bed.store_dir.path()).unwrap().count(), 1, "only .staging");
    // Garbage never panics the store, and gets no answer (no nonce to sign over).
    for junk in [&b""[..], b"EXPO", &[0u8; 64]] {
        assert!(store.handle("expo/dataset/upload/robot1", junk).is_none());
    }
    assert_eq!(store.stats.requests_malformed.load(Ordering::Relaxed), 3);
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
            vec![wire::encode(&wire::Message::UploadReply(f.handle(k, p).unwrap())).unwrap()]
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

/// An offer of `name` in the spool, signed by robot1, open until `expires`.
fn offer_of(bed: &Bed, name: &str, expires: u64) -> Vec<u8> {
    let dir = bed.spool.dir().join(name);
    let m = crate::pack::manifest(&dir, &Spool::collected(&dir).unwrap(), crate::CHUNK_SIZE).unwrap();
    request(RobotKey::from_key(key(1)).offer("expo", &m, expires))
}

const UP1: &str = "expo/dataset/upload/robot1";

#[test]
fn an_answer_not_signed_by_the_store_for_this_request_is_ignored_and_the_robot_keeps_its_copy() {
    let bed = bed();
    // A peer that answers every request with Done, signed by a key of its own, naming the
    // request's nonce; and one that replays a real answer (the store's signature, another nonce).
    let rogue = crate::StoreKey::from_key(key(99));
    let _rogue = Bus::memory(&bed.hub)
        .respond(&wire::keys::all_uploads("expo"), move |k, p| {
            let Ok(wire::Message::Upload(r)) = wire::decode(p) else { return Vec::new() };
            let done = wire::UploadReply::Done { sequence: "x".into(), frames: 1 };
            let a = rogue.answer("expo", wire::keys::last(k), r.nonce, done);
            vec![wire::encode(&wire::Message::UploadReply(a)).unwrap()]
        })
        .unwrap();
    let name = burst(&bed.spool, "robot1", 1, 2);
    let mut up = bed.uploader("robot1", 1);
    let stop = AtomicBool::new(false);
    assert!(matches!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Again(_)));
    assert!(bed.spool.dir().join(&name).is_dir(), "kept: no store said Done");
    assert!(up.stats.rogue_answers.load(Ordering::Relaxed) >= 1);
    // The real store beside the rogue: its answers count, the rogue's are ignored.
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Done);
    assert_eq!(store.entries().len(), 1);
    // A store answer replayed for another request (its nonce) does not verify either.
    let trusted = TrustedStore::from_key(key(STORE_SEED).verifying_key());
    let a = crate::StoreKey::from_key(key(STORE_SEED)).answer(
        "expo",
        "robot1",
        [1; 16],
        wire::UploadReply::Done { sequence: name.clone(), frames: 6 },
    );
    assert!(trusted.verify_answer("expo", "robot1", &[1; 16], &a).is_ok());
    assert!(trusted.verify_answer("expo", "robot1", &[2; 16], &a).is_err());
    assert!(trusted.verify_answer("expo", "robot2", &[1; 16], &a).is_err());
    assert!(trusted.verify_answer("other", "robot1", &[1; 16], &a).is_err());
}

#[test]
fn nine_orphan_offers_lock_no_robot_out_and_their_chunks_are_collected() {
    let bed = bed();
    let store = bed.store();
    let later = crate::unix_ms() + 60_000;
    // Nine sequences offered and never sent (the spool dropped them, the robot restarted).
    for n in 1..=9 {
        let name = burst(&bed.spool, "robot1", n, 2);
        assert!(matches!(reply(&store, UP1, &offer_of(&bed, &name, later)), wire::UploadReply::Need { .. }));
        std::fs::remove_dir_all(bed.spool.dir().join(&name)).unwrap();
    }
    assert_eq!(store.open_offers(), crate::store::MAX_OPEN_OFFERS, "the oldest went for the newest");
    assert_eq!(store.stats.offers_evicted.load(Ordering::Relaxed), 1);
    // The tenth goes through whole, with no one stepping in.
    let name = burst(&bed.spool, "robot1", 10, 2);
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let mut up = bed.uploader("robot1", 1);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)), Outcome::Done);
    assert_eq!(store.entries().len(), 1);
    // A restart reconciles: expired offers go with their chunks, held ones too.
    drop(_serving);
    drop(store);
    let offers = bed.store_dir.path().join(".staging/offers");
    assert_eq!(std::fs::read_dir(&offers).unwrap().count(), crate::store::MAX_OPEN_OFFERS - 1);
    // A chunk no offer names (its offer ended while the store was down): collected at start.
    let stray = bed.store_dir.path().join(".staging/chunks").join(crate::hex(&[7; 32]));
    std::fs::write(&stray, b"orphan").unwrap();
    let store = bed.store();
    assert_eq!(store.open_offers(), crate::store::MAX_OPEN_OFFERS - 1);
    assert!(!stray.exists());
    assert_eq!(store.stats.chunks_collected.load(Ordering::Relaxed), 1, "only the orphan: the rest are named");
}

#[test]
fn an_offer_past_its_expiry_or_replayed_is_refused_and_an_expired_one_is_forgotten() {
    let bed = bed();
    let store = bed.store();
    let name = burst(&bed.spool, "robot1", 1, 2);
    let past = offer_of(&bed, &name, crate::unix_ms() - 1);
    match reply(&store, UP1, &past) {
        wire::UploadReply::Refused { reason, retry: true } => assert!(reason.contains("expired"), "{reason}"),
        other => panic!("{other:?}"),
    }
    let far = offer_of(&bed, &name, crate::unix_ms() + 48 * 3600 * 1000);
    assert!(matches!(reply(&store, UP1, &far), wire::UploadReply::Refused { retry: true, .. }));
    // Open for 1.5 s: the sweep forgets it after that.
    let soon = offer_of(&bed, &name, crate::unix_ms() + 1500);
    assert!(matches!(reply(&store, UP1, &soon), wire::UploadReply::Need { .. }));
    assert_eq!(store.open_offers(), 1);
    std::thread::sleep(Duration::from_millis(2600));
    let commit = request(wire::Upload::Commit { robot: "robot1".into(), sequence: name.clone() });
    assert!(matches!(reply(&store, UP1, &commit), wire::UploadReply::Refused { retry: true, .. }));
    assert_eq!(store.open_offers(), 0);
    assert_eq!(store.stats.offers_expired.load(Ordering::Relaxed), 1);
    // The same offer again (its nonce spent): refused for good, to whoever replays it.
    match reply(&store, UP1, &soon) {
        wire::UploadReply::Refused { reason, .. } => assert!(reason.contains("expired") || reason.contains("replayed")),
        other => panic!("{other:?}"),
    }
    // A fresh offer, sent whole and committed; its replay afterwards changes nothing.
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let fresh = offer_of(&bed, &name, crate::unix_ms() + 60_000);
    let mut up = bed.uploader("robot1", 1);
    assert!(matches!(reply(&store, UP1, &fresh), wire::UploadReply::Need { .. }));
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)), Outcome::Done);
    match reply(&store, UP1, &fresh) {
        wire::UploadReply::Refused { reason, retry: false } => assert!(reason.contains("replayed"), "{reason}"),
        other => panic!("a replay after the commit: {other:?}"),
    }
    assert_eq!(store.open_offers(), 0, "a replay after the commit opens nothing");
}

#[test]
fn a_store_stopped_between_the_rename_and_the_offers_removal_drops_the_offer_when_it_opens() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let name = burst(&bed.spool, "robot1", 1, 2);
    let raw = offer_of(&bed, &name, crate::unix_ms() + 60_000);
    let mut up = bed.uploader("robot1", 1);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &AtomicBool::new(false)), Outcome::Done);
    drop(_serving);
    drop(store);
    // As if the process died after the rename: the offer file is still there.
    let of = bed.store_dir.path().join(format!(".staging/offers/robot1.{name}.offer"));
    std::fs::write(&of, &raw).unwrap();
    let store = bed.store();
    assert_eq!(store.open_offers(), 0);
    assert!(!of.exists(), "reconciled away");
    assert_eq!(store.entries().len(), 1);
}

#[test]
fn a_fault_of_the_stores_own_disk_at_commit_leaves_the_robot_its_copy_and_it_arrives_later() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let name = burst(&bed.spool, "robot1", 1, 2);
    // The assembly folder cannot be made (a file where it should be): an I/O fault.
    let assemble = bed.store_dir.path().join(".staging/assemble");
    std::fs::write(&assemble, b"in the way").unwrap();
    let mut up = bed.uploader("robot1", 1);
    let stop = AtomicBool::new(false);
    match up.upload(&bed.spool.dir().join(&name), &stop) {
        Outcome::Again(why) => assert!(why.contains("the store's fault"), "{why}"),
        other => panic!("{other:?}"),
    }
    assert!(bed.spool.dir().join(&name).is_dir(), "the robot keeps its copy");
    assert_eq!(store.stats.commit_faults.load(Ordering::Relaxed), 1);
    std::fs::remove_file(&assemble).unwrap();
    let sent = up.stats.chunks_sent.load(Ordering::Relaxed);
    assert_eq!(up.upload(&bed.spool.dir().join(&name), &stop), Outcome::Done);
    assert_eq!(up.stats.chunks_sent.load(Ordering::Relaxed), sent, "its chunks were kept: none sent again");
}

#[test]
fn a_chunk_damaged_on_the_stores_disk_is_found_at_assembly_and_asked_for_again() {
    let bed = bed();
    // Not served: commits run inline, so the test holds each step.
    let store = bed.store();
    let name = burst(&bed.spool, "robot1", 1, 2);
    let dir = bed.spool.dir().join(&name);
    let m = crate::pack::manifest(&dir, &Spool::collected(&dir).unwrap(), crate::CHUNK_SIZE).unwrap();
    let chunks = crate::pack::Chunks::new(&dir, &m);
    let robot = RobotKey::from_key(key(1));
    let offer = || request(robot.offer("expo", &m, crate::unix_ms() + 60_000));
    let wire::UploadReply::Need { missing } = reply(&store, UP1, &offer()) else { panic!("no Need") };
    for h in &missing {
        let c = wire::Upload::Chunk {
            robot: "robot1".into(),
            sequence: name.clone(),
            hash: *h,
            bytes: chunks.read(h).unwrap(),
        };
        assert!(matches!(reply(&store, UP1, &request(c)), wire::UploadReply::Stored { .. }));
    }
    // One byte of a stored chunk flips on the store's disk (a power cut, a bad sector).
    let victim = bed.store_dir.path().join(".staging/chunks").join(crate::hex(&missing[0]));
    let mut b = std::fs::read(&victim).unwrap();
    b[0] ^= 1;
    std::fs::write(&victim, b).unwrap();
    let commit = || request(wire::Upload::Commit { robot: "robot1".into(), sequence: name.clone() });
    match reply(&store, UP1, &commit()) {
        wire::UploadReply::Refused { reason, retry: true } => assert!(reason.contains("damaged"), "{reason}"),
        other => panic!("{other:?}"),
    }
    // Offered again, the store asks for exactly that chunk; sent, the commit keeps the sequence.
    let wire::UploadReply::Need { missing: again } = reply(&store, UP1, &offer()) else { panic!("no Need") };
    assert_eq!(again, vec![missing[0]]);
    let c = wire::Upload::Chunk {
        robot: "robot1".into(),
        sequence: name.clone(),
        hash: again[0],
        bytes: chunks.read(&again[0]).unwrap(),
    };
    assert!(matches!(reply(&store, UP1, &request(c)), wire::UploadReply::Stored { .. }));
    assert!(matches!(reply(&store, UP1, &commit()), wire::UploadReply::Done { .. }));
    imaging::dataset::Sequence::open(&bed.store_dir.path().join(&name)).unwrap();
}

#[test]
fn frames_that_are_no_png_of_the_declared_size_are_refused_before_any_decoding() {
    let bed = bed();
    let store = bed.store();
    let _serving = store.serve(&Bus::memory(&bed.hub)).unwrap();
    let mut up = bed.uploader("robot1", 1);
    let stop = AtomicBool::new(false);
    // A PNG header declaring 60000 x 60000 (its data would be 7.2 GB decoded).
    let name = burst(&bed.spool, "robot1", 1, 2);
    let f = bed.spool.dir().join(&name).join("cam0/00000003.png");
    let mut b = std::fs::read(&f).unwrap();
    b[16..20].copy_from_slice(&60000u32.to_be_bytes());
    b[20..24].copy_from_slice(&60000u32.to_be_bytes());
    std::fs::write(&f, &b).unwrap();
    match up.upload(&bed.spool.dir().join(&name), &stop) {
        Outcome::Refused(why) => assert!(why.contains("60000x60000") && why.contains("00000003.png"), "{why}"),
        other => panic!("{other:?}"),
    }
    // A TIFF beside the PNGs.
    let name = burst(&bed.spool, "robot1", 2, 2);
    std::fs::write(bed.spool.dir().join(&name).join("cam0/00000007.tif"), b"II*\0tiff").unwrap();
    match up.upload(&bed.spool.dir().join(&name), &stop) {
        Outcome::Refused(why) => assert!(why.contains("PNG files only"), "{why}"),
        other => panic!("{other:?}"),
    }
    // A TIFF named .png.
    let name = burst(&bed.spool, "robot1", 3, 2);
    std::fs::write(bed.spool.dir().join(&name).join("cam0/00000002.png"), b"II*\0 a tiff named png, long enough")
        .unwrap();
    match up.upload(&bed.spool.dir().join(&name), &stop) {
        Outcome::Refused(why) => assert!(why.contains("expected a PNG image"), "{why}"),
        other => panic!("{other:?}"),
    }
    assert!(store.entries().is_empty());
}

#[test]
fn the_store_and_those_trusting_it_print_the_same_short_fingerprint() {
    let store = StoreKey::from_key(key(STORE_SEED));
    let trusted = TrustedStore::from_key(key(STORE_SEED).verifying_key());
    let f = crate::fingerprint(&store.verifying_key());
    assert_eq!(f, trusted.fingerprint());
    assert_eq!(f.len(), 16);
    assert!(f.chars().all(|c| c.is_ascii_hexdigit()));
    assert_ne!(f, TrustedStore::from_key(key(1).verifying_key()).fingerprint());
}
