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

use crate::pack::{self, Chunks};
use crate::spool::Spool;
use crate::RobotKey;
use bus::Bus;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{keys, Message, Upload, UploadReply};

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
}

impl UploadConfig {
    pub fn new(prefix: &str, robot: &str, kbps: f64) -> Self {
        UploadConfig {
            prefix: prefix.into(),
            robot: robot.into(),
            kbps,
            timeout: Duration::from_secs(10),
            retry: Duration::from_secs(2),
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
    spool: Arc<Spool>,
    pace: Pace,
    pub stats: Arc<UploadStats>,
    /// Fault injection for the tests: the next N chunks go with one byte flipped (the store
    /// must refuse each and the uploader send it again).
    pub corrupt_next: Arc<AtomicU64>,
    /// The sequence under way: its folder, manifest, chunks and signature (made once per
    /// sequence, not per attempt).
    current: Option<(PathBuf, wire::Manifest, Chunks, Vec<u8>, pack::Collected)>,
}

impl Uploader {
    pub fn new(bus: Bus, cfg: UploadConfig, key: RobotKey, spool: Arc<Spool>) -> Self {
        let pace = Pace::new(cfg.kbps);
        Uploader { bus, cfg, key, spool, pace, stats: Arc::default(), corrupt_next: Arc::default(), current: None }
    }

    fn ask(&self, up: Upload) -> Result<UploadReply, String> {
        let bytes = wire::encode(&Message::Upload(up)).map_err(|e| format!("encoding the request: {e}"))?;
        self.ask_bytes(&bytes)
    }

    fn ask_bytes(&self, bytes: &[u8]) -> Result<UploadReply, String> {
        let key = keys::upload(&self.cfg.prefix, &self.cfg.robot);
        let replies = self.bus.request(&key, bytes, self.cfg.timeout).map_err(|e| e.to_string())?;
        for r in &replies {
            match wire::decode(r) {
                Ok(Message::UploadReply(m)) => return Ok(m),
                Ok(other) => tracing::warn!("{key}: a {} message in answer to an upload", other.kind().name()),
                Err(e) => tracing::warn!("{key}: an answer that does not decode: {e}"),
            }
        }
        Err(format!("no answer from a dataset store within {:.0} s", self.cfg.timeout.as_secs_f64()))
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
                Outcome::Done => {}
                Outcome::Refused(_) => {}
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
        }
        out
    }

    fn attempt(&mut self, dir: &Path, stop: &AtomicBool) -> Outcome {
        if self.current.as_ref().map(|c| c.0.as_path()) != Some(dir) {
            let made = Spool::collected(dir).and_then(|c| {
                let m = pack::manifest(dir, &c, crate::CHUNK_SIZE)?;
                Ok((m, c))
            });
            let (m, c) = match made {
                Ok(v) => v,
                // The spool dropped it meanwhile, or it is unreadable: nothing to send.
                Err(e) => return Outcome::Refused(format!("unreadable on the robot: {e:#}")),
            };
            let sig = self.key.sign(&self.cfg.prefix, &m);
            let chunks = Chunks::new(dir, &m);
            self.current = Some((dir.to_path_buf(), m, chunks, sig, c));
        }
        let (_, m, _, sig, _) = self.current.as_ref().expect("set above");
        let offer = Upload::Offer { manifest: m.clone(), signature: sig.clone() };
        let missing = match self.ask(offer) {
            Ok(UploadReply::Need { missing }) => missing,
            Ok(UploadReply::Done { .. }) => return self.done(),
            Ok(UploadReply::Refused { reason, retry: true }) => return Outcome::Again(reason),
            Ok(UploadReply::Refused { reason, retry: false }) => return Outcome::Refused(reason),
            Ok(other) => return Outcome::Again(format!("an answer out of turn: {other:?}")),
            Err(e) => {
                self.stats.link_failures.fetch_add(1, Ordering::Relaxed);
                return Outcome::Again(e);
            }
        };
        let (robot, sequence) = (m.robot.clone(), m.sequence.clone());
        for h in missing {
            let mut tries = 0;
            loop {
                let bytes = match self.current.as_ref().expect("set").2.read(&h) {
                    Ok(b) => b,
                    Err(e) => return Outcome::Refused(format!("unreadable on the robot: {e:#}")),
                };
                let mut sent = bytes;
                if self.corrupt_next.load(Ordering::Relaxed) > 0 {
                    self.corrupt_next.fetch_sub(1, Ordering::Relaxed);
                    sent[0] ^= 0x5a;
                }
                let req = Upload::Chunk { robot: robot.clone(), sequence: sequence.clone(), hash: h, bytes: sent };
                let req = match wire::encode(&Message::Upload(req)) {
                    Ok(b) => b,
                    Err(e) => return Outcome::Refused(format!("encoding a chunk: {e}")),
                };
                if !self.pace.wait(req.len(), stop) {
                    return Outcome::Again("stopping".into());
                }
                self.stats.chunks_sent.fetch_add(1, Ordering::Relaxed);
                self.stats.bytes_sent.fetch_add(req.len() as u64, Ordering::Relaxed);
                match self.ask_bytes(&req) {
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
                    Ok(UploadReply::Refused { reason, retry: false }) => return Outcome::Refused(reason),
                    Ok(other) => return Outcome::Again(format!("an answer out of turn: {other:?}")),
                    Err(e) => {
                        self.stats.link_failures.fetch_add(1, Ordering::Relaxed);
                        return Outcome::Again(e);
                    }
                }
            }
        }
        match self.ask(Upload::Commit { robot, sequence }) {
            Ok(UploadReply::Done { .. }) => self.done(),
            Ok(UploadReply::Refused { reason, retry: true }) => Outcome::Again(reason),
            Ok(UploadReply::Refused { reason, retry: false }) => Outcome::Refused(reason),
            Ok(other) => Outcome::Again(format!("an answer out of turn: {other:?}")),
            Err(e) => {
                self.stats.link_failures.fetch_add(1, Ordering::Relaxed);
                Outcome::Again(e)
            }
        }
    }

    fn done(&mut self) -> Outcome {
        if let Some((dir, m, _, _, c)) = &self.current {
            self.stats.sequences.fetch_add(1, Ordering::Relaxed);
            self.stats.raw_bytes.fetch_add(c.raw_bytes, Ordering::Relaxed);
            self.stats.file_bytes.fetch_add(m.bytes(), Ordering::Relaxed);
            tracing::info!(
                "uploaded {} ({} brackets, {} kB; {:.1}x smaller than raw)",
                dir.display(),
                m.brackets,
                m.bytes() / 1000,
                c.raw_bytes as f64 / m.bytes().max(1) as f64
            );
        }
        Outcome::Done
    }
}
