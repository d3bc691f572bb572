//! The robot's uploader: each whole sequence in the spool, oldest first, to a dataset store, in
//! the background and paced to a bit rate.
//!
//! One sequence: offer its signed manifest; the store answers with the chunks it lacks; send
//! those, each one request, paced; commit. Any request unanswered within the timeout (the link
//! is down, the store is gone) ends the attempt; the next one starts again from the offer, so
//! only what the store still lacks is sent. A chunk refused for its digest is read from the
//! spool again and re-sent (a few times at most). A refusal for good (the store does not trust
//! this robot, the sequence fails its checks) is logged with the store's reason, counted, and
//! the sequence leaves the spool.
//!
//! Only the store's word counts: every request carries a fresh nonce, and an answer is taken
//! only when it names that nonce and verifies under the store's key (`--store-key`); any other
//! answer (a peer that declared a queryable on the upload keys) is ignored and counted
//! (`rogue_answers`), so no peer can make the robot delete what it collected. Each attempt signs
//! a fresh offer (its own nonce, an expiry `OFFER_TTL` ahead). A commit the store answers
//! `Pending` is asked again until it is done. A sequence the spool dropped mid-upload is left
//! (the store forgets its offer: the robot's next offers push it out, or it expires).

use crate::pack::{self, Chunks};
use crate::spool::Spool;
use crate::{RobotKey, TrustedStore};
use bus::Bus;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{keys, Message, Upload, UploadReply, UploadRequest};

/// Times a chunk refused for its digest is sent again before the attempt ends.
pub const CHUNK_TRIES: u32 = 3;

#[derive(Clone, Debug)]
pub struct UploadConfig {
    pub prefix: String,
    pub robot: String,
    /// The pace, kbit/s (1000 bits); 0: as fast as the link goes.
    pub kbps: f64,
    /// How long one request may wait for the store's answer.
    pub timeout: Duration,
    /// The wait before an attempt that failed on the link is made again.
    pub retry: Duration,
    /// How long a commit the store answers `Pending` is asked after, at most.
    pub commit_wait: Duration,
}

impl UploadConfig {
    pub fn new(prefix: &str, robot: &str, kbps: f64) -> Self {
        UploadConfig {
            prefix: prefix.into(),
            robot: robot.into(),
            kbps,
            timeout: Duration::from_secs(10),
            retry: Duration::from_secs(2),
            commit_wait: Duration::from_secs(600),
        }
    }
}

/// What the uploader did, for the node's metrics.
#[derive(Default, Debug)]
pub struct UploadStats {
    /// Sequences the store took.
    pub sequences: AtomicU64,
    /// Requests that carried a chunk, and their bytes (what went on the link, headers too).
    pub chunks_sent: AtomicU64,
    pub bytes_sent: AtomicU64,
    /// Chunks the store refused for their digest (and that were sent again).
    pub chunks_refused: AtomicU64,
    /// Attempts that ended unanswered (link down, no store), each resumed from the offer.
    pub link_failures: AtomicU64,
    /// Sequences the store refused for good (its reason logged), gone from the spool.
    pub refused: AtomicU64,
    /// Bytes the taken sequences' frames held raw, and as sent (PNG): the compression.
    pub raw_bytes: AtomicU64,
    pub file_bytes: AtomicU64,
    /// 1 while an upload is under way.
    pub active: AtomicU64,
    /// Answers that did not verify under the store's key or named another request's nonce:
    /// another peer answering, ignored.
    pub rogue_answers: AtomicU64,
    /// Sequences the spool dropped while they were uploaded (the store forgets their offers).
    pub dropped_mid_upload: AtomicU64,
}

/// How one attempt at a sequence ended.
#[derive(Debug, PartialEq)]
pub enum Outcome {
    /// The store has it.
    Done,
    /// The store refused it for good, for this reason.
    Refused(String),
    /// Try again later (no answer, or the store asked to), for this reason.
    Again(String),
    /// The spool dropped the sequence meanwhile: nothing left to send.
    Dropped,
}

/// A token bucket over bytes: `wait(n)` returns once `n` more bytes fit the pace.
pub struct Pace {
    kbps: f64,
    next: Instant,
}

impl Pace {
    pub fn new(kbps: f64) -> Self {
        Pace { kbps, next: Instant::now() }
    }

    /// Sleeps until `n` bytes may go (returns early, false, when `stop` is set).
    pub fn wait(&mut self, n: usize, stop: &AtomicBool) -> bool {
        if self.kbps <= 0.0 {
            return !stop.load(Ordering::Relaxed);
        }
        let now = Instant::now();
        while Instant::now() < self.next {
            if stop.load(Ordering::Relaxed) {
                return false;
            }
            std::thread::sleep((self.next - Instant::now()).min(Duration::from_millis(50)));
        }
        self.next = self.next.max(now) + Duration::from_secs_f64(n as f64 * 8.0 / (self.kbps * 1000.0));
        true
    }
}

pub struct Uploader {
    bus: Bus,
    cfg: UploadConfig,
    key: RobotKey,
    store: TrustedStore,
    spool: Arc<Spool>,
    pace: Pace,
    pub stats: Arc<UploadStats>,
    /// Fault injection for the tests: the next N chunks go with one byte flipped (the store
    /// must refuse each and the uploader send it again).
    pub corrupt_next: Arc<AtomicU64>,
    /// The sequence under way: its folder, manifest, chunks (made once per sequence, not per
    /// attempt).
    current: Option<(PathBuf, wire::Manifest, Chunks, pack::Collected)>,
    /// Ignored answers are logged at most this often (a peer answering every chunk would
    /// otherwise fill the robot's log); all are counted.
    rogue_log: std::sync::Mutex<bus::Every>,
}

impl Uploader {
    /// An uploader of `spool`'s sequences signing with `key`, taking answers only from `store`.
    pub fn new(bus: Bus, cfg: UploadConfig, key: RobotKey, store: TrustedStore, spool: Arc<Spool>) -> Self {
        let pace = Pace::new(cfg.kbps);
        Uploader {
            bus,
            cfg,
            key,
            store,
            spool,
            pace,
            stats: Arc::default(),
            corrupt_next: Arc::default(),
            current: None,
            rogue_log: std::sync::Mutex::new(bus::Every::secs(10.0)),
        }
    }

    /// The request's encoding (a fresh nonce with it) and the nonce.
    fn request(&self, up: Upload) -> Result<(Vec<u8>, wire::Nonce), String> {
        let nonce = crate::nonce();
        let bytes = wire::encode(&Message::Upload(UploadRequest { nonce, upload: up }))
            .map_err(|e| format!("encoding the request: {e}"))?;
        Ok((bytes, nonce))
    }

    fn ask(&self, up: Upload) -> Result<UploadReply, String> {
        let (bytes, nonce) = self.request(up)?;
        self.ask_bytes(&bytes, &nonce)
    }

    /// The store's answer to one request: the first reply that names `nonce` and verifies under
    /// the store's key; every other reply is ignored and counted.
    fn ask_bytes(&self, bytes: &[u8], nonce: &wire::Nonce) -> Result<UploadReply, String> {
        let key = keys::upload(&self.cfg.prefix, &self.cfg.robot);
        let replies = self.bus.request(&key, bytes, self.cfg.timeout).map_err(|e| e.to_string())?;
        let mut ignored = 0;
        let mut answer = None;
        for r in &replies {
            let why = match wire::decode(r) {
                Ok(Message::UploadReply(a)) => {
                    match self.store.verify_answer(&self.cfg.prefix, &self.cfg.robot, nonce, &a) {
                        Ok(reply) => {
                            if answer.is_none() {
                                answer = Some(reply.clone());
                            }
                            continue;
                        }
                        Err(why) => why,
                    }
                }
                Ok(other) => format!("a {} message in answer to an upload", other.kind().name()),
                Err(e) => format!("an answer that does not decode: {e}"),
            };
            ignored += 1;
            let total = self.stats.rogue_answers.load(Ordering::Relaxed) + ignored;
            // The first at once, then one line per period.
            if total == 1 || self.rogue_log.lock().is_ok_and(|mut e| e.due().is_some()) {
                tracing::warn!("{key}: {why}; ignored ({total} answers from other peers so far)");
            }
        }
        self.stats.rogue_answers.fetch_add(ignored, Ordering::Relaxed);
        answer.ok_or_else(|| {
            format!(
                "no answer from the dataset store within {:.0} s ({ignored} from other peers ignored)",
                self.cfg.timeout.as_secs_f64()
            )
        })
    }

    /// Uploads every whole sequence the spool holds, oldest first, until `stop`; an attempt
    /// that fails on the link waits `retry` and resumes.
    pub fn run(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            let next = match self.spool.sequences() {
                Ok(v) => v.into_iter().next(),
                Err(e) => {
                    tracing::warn!("{e:#}");
                    None
                }
            };
            let Some(dir) = next else {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            };
            match self.upload(&dir, stop) {
                Outcome::Done | Outcome::Refused(_) | Outcome::Dropped => {}
                Outcome::Again(why) => {
                    if !stop.load(Ordering::Relaxed) {
                        tracing::info!(
                            "upload of {}: {why}; again in {:.0} s",
                            dir.display(),
                            self.cfg.retry.as_secs_f64()
                        );
                    }
                    let until = Instant::now() + self.cfg.retry;
                    while Instant::now() < until && !stop.load(Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(50));
                    }
                }
            }
        }
    }

    /// One attempt at the sequence in `dir`.
    pub fn upload(&mut self, dir: &Path, stop: &AtomicBool) -> Outcome {
        self.stats.active.store(1, Ordering::Relaxed);
        let out = self.attempt(dir, stop);
        self.stats.active.store(0, Ordering::Relaxed);
        match &out {
            Outcome::Done => {
                self.current = None;
                if let Err(e) = self.spool.remove(dir) {
                    tracing::warn!("{e:#}");
                }
            }
            Outcome::Refused(why) => {
                self.current = None;
                self.stats.refused.fetch_add(1, Ordering::Relaxed);
                tracing::error!("the dataset store refused {}: {why}; it leaves the spool", dir.display());
                if let Err(e) = self.spool.remove(dir) {
                    tracing::warn!("{e:#}");
                }
            }
            Outcome::Again(_) => {}
            Outcome::Dropped => {
                self.current = None;
                self.stats.dropped_mid_upload.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("{} left the spool while it was uploaded (the spool was full)", dir.display());
            }
        }
        out
    }

    fn attempt(&mut self, dir: &Path, stop: &AtomicBool) -> Outcome {
        if !dir.join(pack::COLLECTED).is_file() {
            return Outcome::Dropped;
        }
        if self.current.as_ref().map(|c| c.0.as_path()) != Some(dir) {
            let made = Spool::collected(dir).and_then(|c| {
                let m = pack::manifest(dir, &c, crate::CHUNK_SIZE)?;
                Ok((m, c))
            });
            let (m, c) = match made {
                Ok(v) => v,
                Err(_) if !dir.exists() => return Outcome::Dropped,
                Err(e) => return Outcome::Refused(format!("unreadable on the robot: {e:#}")),
            };
            // Held to the store's own checks first: an offer it could not even decode would go
            // unanswered, and be sent again, for ever.
            if let Err(e) = wire::Manifest::decode(&m.encoded()) {
                return Outcome::Refused(format!("no store takes it: {e}"));
            }
            let chunks = Chunks::new(dir, &m);
            self.current = Some((dir.to_path_buf(), m, chunks, c));
        }
        let (_, m, _, _) = self.current.as_ref().expect("set above");
        let expires = crate::unix_ms() + crate::OFFER_TTL.as_millis() as u64;
        let offer = self.key.offer(&self.cfg.prefix, m, expires);
        let missing = match self.ask(offer) {
            Ok(UploadReply::Need { missing }) => missing,
            Ok(UploadReply::Done { .. }) => return self.done(),
            Ok(other) => return self.settle(other),
            Err(e) => return self.link_failed(e),
        };
        let (robot, sequence) = (m.provenance.robot.clone(), m.provenance.sequence.clone());
        for h in missing {
            let mut tries = 0;
            loop {
                let bytes = match self.current.as_ref().expect("set").2.read(&h) {
                    Ok(b) => b,
                    Err(_) if !dir.exists() => return Outcome::Dropped,
                    // A chunk the manifest does not hold: the store's confusion, not the
                    // sequence's fault (the next attempt offers again).
                    Err(e) if !self.current.as_ref().expect("set").2.has(&h) => {
                        return Outcome::Again(format!("the store asked for {e:#}"))
                    }
                    Err(e) => return Outcome::Refused(format!("unreadable on the robot: {e:#}")),
                };
                let mut sent = bytes;
                if self.corrupt_next.load(Ordering::Relaxed) > 0 {
                    self.corrupt_next.fetch_sub(1, Ordering::Relaxed);
                    sent[0] ^= 0x5a;
                }
                let req = Upload::Chunk { robot: robot.clone(), sequence: sequence.clone(), hash: h, bytes: sent };
                let (req, nonce) = match self.request(req) {
                    Ok(v) => v,
                    Err(e) => return Outcome::Refused(e),
                };
                if !self.pace.wait(req.len(), stop) {
                    return Outcome::Again("stopping".into());
                }
                self.stats.chunks_sent.fetch_add(1, Ordering::Relaxed);
                self.stats.bytes_sent.fetch_add(req.len() as u64, Ordering::Relaxed);
                match self.ask_bytes(&req, &nonce) {
                    Ok(UploadReply::Stored { hash }) if hash == h => break,
                    Ok(UploadReply::Refused { reason, retry: true }) if tries + 1 < CHUNK_TRIES => {
                        self.stats.chunks_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!("the store refused a chunk of {sequence}: {reason}; sending it again");
                        tries += 1;
                    }
                    Ok(UploadReply::Refused { reason, retry: true }) => {
                        self.stats.chunks_refused.fetch_add(1, Ordering::Relaxed);
                        return Outcome::Again(reason);
                    }
                    Ok(other) => return self.settle(other),
                    Err(e) => return self.link_failed(e),
                }
            }
        }
        // The store assembles off its request path: asked again while it says Pending.
        let since = Instant::now();
        loop {
            match self.ask(Upload::Commit { robot: robot.clone(), sequence: sequence.clone() }) {
                Ok(UploadReply::Done { .. }) => return self.done(),
                Ok(UploadReply::Pending { .. }) if since.elapsed() < self.cfg.commit_wait => {
                    let until = Instant::now() + Duration::from_millis(250);
                    while Instant::now() < until {
                        if stop.load(Ordering::Relaxed) {
                            return Outcome::Again("stopping".into());
                        }
                        std::thread::sleep(Duration::from_millis(25));
                    }
                }
                Ok(other) => return self.settle(other),
                Err(e) => return self.link_failed(e),
            }
        }
    }

    /// What an answer other than the one hoped for means for the attempt.
    fn settle(&self, reply: UploadReply) -> Outcome {
        match reply {
            UploadReply::Refused { reason, retry: true } => Outcome::Again(reason),
            UploadReply::Refused { reason, retry: false } => Outcome::Refused(reason),
            UploadReply::Done { .. } => Outcome::Again("a Done out of turn".into()),
            other => Outcome::Again(format!("an answer out of turn: {other:?}")),
        }
    }

    fn link_failed(&self, e: String) -> Outcome {
        self.stats.link_failures.fetch_add(1, Ordering::Relaxed);
        Outcome::Again(e)
    }

    fn done(&mut self) -> Outcome {
        if let Some((dir, m, _, c)) = &self.current {
            self.stats.sequences.fetch_add(1, Ordering::Relaxed);
            self.stats.raw_bytes.fetch_add(c.raw_bytes, Ordering::Relaxed);
            self.stats.file_bytes.fetch_add(m.bytes(), Ordering::Relaxed);
            tracing::info!(
                "uploaded {} ({} brackets, {} kB; {:.1}x smaller than raw)",
                dir.display(),
                m.provenance.brackets,
                m.bytes() / 1000,
                c.raw_bytes as f64 / m.bytes().max(1) as f64
            );
        }
        Outcome::Done
    }
}
