//! The dataset store on the learner's host: takes robots' uploads, verifies every chunk, and
//! keeps whole sequences in the paper's layout with their provenance.
//!
//! On disk, under its directory: `<sequence>/` (cam0.txt, cam0/*.png, the robot's
//! collected.json, `manifest.bin`, the manifest the robot signed, and `provenance.json`, the
//! signed `DatasetEntry` it announced), and `.staging/`: `offers/<robot>.<sequence>.offer`
//! (each offer as it came, signature and all, so a store that restarts keeps what it was
//! promised), `chunks/<blake3 hex>` (each chunk taken, so an upload cut by a restart or a
//! dropped link resumes from what is here) and `spent` (the nonces of offers that ended, until
//! their expiry: a replay is refused). A sequence is assembled under `.staging/assemble/`
//! (every chunk hashed again on the way), checked as a dataset, fsynced, and renamed into
//! place: a reader of the directory never sees half a sequence, and `Done` is sent only for
//! what a power cut would keep.
//!
//! Nothing that asks is trusted. Every answer is signed by the store's key over the asking
//! request's nonce (`UploadAnswer`), so a robot takes no other peer's word for it. An offer
//! counts only under the key of the robot it names, before its expiry, with a nonce never seen;
//! a robot holds at most `MAX_OPEN_OFFERS` offers and `robot_quota_bytes` of staging, its oldest
//! offers forgotten for its newest (a robot whose spool dropped a sequence mid-upload is never
//! locked out by its orphan), expired offers and chunks no offer names are collected, and the
//! store reconciles its offers with what it holds when it opens. Commits run on a thread of
//! their own (`Pending` until done); a fault of the store's own (I/O, a full disk) is
//! `retry: true` and the robot keeps its copy, content that fails the checks is
//! `retry: false`. Images are checked by their PNG header against the manifest's declared
//! size before anything decodes them, one frame at a time.

use crate::{Doing as _, Result};
use crate::{Robots, StoreKey};
use bus::{Bus, Declared};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use wire::{keys, DatasetEntry, Hash, Manifest, Message, Nonce, Upload, UploadAnswer, UploadReply, UploadRequest};

/// The provenance file beside each stored sequence.
pub const PROVENANCE: &str = "provenance.json";
/// The robot's signed manifest beside each stored sequence (its encoding; an actor checks it
/// against the entry's digest, then every file against it).
pub const MANIFEST: &str = "manifest.bin";
/// Offers one robot may have open at once; its newest offer makes room by forgetting its oldest.
pub const MAX_OPEN_OFFERS: usize = 8;
/// The largest file a fetch is answered with (a 16-bit frame of 4096 x 4096 is 32 MiB raw).
pub const MAX_FILE_BYTES: u64 = 64 << 20;
/// The furthest into the future an offer's expiry may lie.
pub const MAX_OFFER_TTL: Duration = Duration::from_secs(24 * 3600);
/// Commits queued for the assembling thread at most (one more is told to try again).
pub const COMMIT_QUEUE: usize = 16;
/// How long the outcome of a finished commit waits for its robot to ask.
const OUTCOME_KEPT: Duration = Duration::from_secs(600);

#[derive(Clone)]
pub struct StoreConfig {
    pub dir: PathBuf,
    pub prefix: String,
    /// The store's node name (in every `DatasetEntry`).
    pub name: String,
    pub robots: Robots,
    /// The store's own key: it signs every answer and entry.
    pub key: Arc<StoreKey>,
    /// The largest sequence taken, bytes.
    pub max_sequence_bytes: u64,
    /// Bytes one robot's open offers may stage at once.
    pub robot_quota_bytes: u64,
    /// The largest frame a manifest may declare, pixels.
    pub max_frame_pixels: u64,
}

impl StoreConfig {
    /// A store at `dir` with the default bounds: sequences up to 2 GB, 4 GB of staging per
    /// robot, frames up to 4096 x 4096.
    pub fn new(dir: &Path, prefix: &str, name: &str, robots: Robots, key: StoreKey) -> Self {
        StoreConfig {
            dir: dir.to_path_buf(),
            prefix: prefix.into(),
            name: name.into(),
            robots,
            key: Arc::new(key),
            max_sequence_bytes: 2_000_000_000,
            robot_quota_bytes: 4_000_000_000,
            max_frame_pixels: 4096 * 4096,
        }
    }
}

/// What the store did, for its metrics.
#[derive(Default, Debug)]
pub struct StoreStats {
    pub offers: AtomicU64,
    /// Offers refused (untrusted robot, bad signature, expired, replayed, too large, malformed).
    pub offers_refused: AtomicU64,
    /// Offers forgotten: past their expiry, or the oldest of a robot that offered more.
    pub offers_expired: AtomicU64,
    pub offers_evicted: AtomicU64,
    pub chunks_stored: AtomicU64,
    /// Chunks whose bytes did not hash to their address.
    pub chunks_refused: AtomicU64,
    /// Chunks sent although the store held them already (a robot's resend).
    pub duplicate_chunks: AtomicU64,
    /// Chunk files removed because no open offer named them any more.
    pub chunks_collected: AtomicU64,
    pub sequences: AtomicU64,
    /// Sequences whose files failed the dataset's checks.
    pub sequences_refused: AtomicU64,
    /// Commits that failed on the store's side (I/O, a full disk): the robot keeps its copy.
    pub commit_faults: AtomicU64,
    /// Requests that did not decode (no answer: no nonce to sign over).
    pub requests_malformed: AtomicU64,
    pub bytes: AtomicU64,
}

/// The store's figures, published as its metrics (role `store`; declared with how each is
/// exported in `wire::metrics`).
pub use wire::metrics::StoreMetrics;

struct Offer {
    manifest: Manifest,
    nonce: Nonce,
    expires_unix_ms: u64,
    /// When it was taken (ms since the Unix epoch): the oldest goes first.
    taken_unix_ms: u64,
    /// Chunk digest to its length (every position it takes has this length, checked at offer).
    chunks: HashMap<Hash, u64>,
}

type Key = (String, String);

enum Job {
    Running,
    Finished(UploadReply, Instant),
}

/// Why an assembly failed: the content (for good) or the store itself (try again).
enum Fault {
    Content(String),
    Store(String),
}

/// The newest by arrival (then name).
fn newest_of(entries: &[DatasetEntry]) -> Option<&DatasetEntry> {
    entries.iter().max_by_key(|e| (e.stored_unix_ms, e.sequence.as_str()))
}

pub struct Store {
    cfg: StoreConfig,
    offers: Mutex<HashMap<Key, Offer>>,
    entries: Mutex<Vec<DatasetEntry>>,
    /// Nonces of offers that ended, to their expiry.
    spent: Mutex<HashMap<Nonce, u64>>,
    jobs: Mutex<HashMap<Key, Job>>,
    commits: OnceLock<SyncSender<Key>>,
    swept: Mutex<Option<Instant>>,
    bus: OnceLock<Bus>,
    pub stats: Arc<StoreStats>,
    /// Fault injection for the tests: each commit's assembly waits this long first (a slow disk).
    pub commit_delay_ms: AtomicU64,
}

fn refuse(reason: impl Into<String>, retry: bool) -> UploadReply {
    UploadReply::Refused { reason: reason.into(), retry }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn unhex16(s: &str) -> Option<Nonce> {
    if s.len() != 32 {
        return None;
    }
    let mut n = [0u8; 16];
    for (i, b) in n.iter_mut().enumerate() {
        *b = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(n)
}

impl Store {
    /// Opens (creates) the store at `cfg.dir`, taking back the sequences it held and the offers
    /// still open; it reconciles them first: an offer whose sequence is held already (a stop
    /// between the rename and the offer's removal), expired, or no longer signed by a trusted
    /// key goes, then every chunk no open offer names.
    pub fn open(cfg: StoreConfig) -> Result<Store> {
        for d in ["offers", "chunks"] {
            let p = cfg.dir.join(".staging").join(d);
            std::fs::create_dir_all(&p).doing(|| format!("creating {}", p.display()))?;
        }
        let assemble = cfg.dir.join(".staging/assemble");
        if assemble.exists() {
            std::fs::remove_dir_all(&assemble).doing(|| format!("clearing {}", assemble.display()))?;
        }
        let s = Store {
            cfg,
            offers: Mutex::default(),
            entries: Mutex::default(),
            spent: Mutex::default(),
            jobs: Mutex::default(),
            commits: OnceLock::new(),
            swept: Mutex::default(),
            bus: OnceLock::new(),
            stats: Arc::default(),
            commit_delay_ms: AtomicU64::new(0),
        };
        let mut entries = Vec::new();
        for e in std::fs::read_dir(&s.cfg.dir).doing(|| format!("reading {}", s.cfg.dir.display()))?.flatten() {
            if e.file_name().to_string_lossy().starts_with('.') {
                continue;
            }
            let p = e.path().join(PROVENANCE);
            if p.is_file() {
                let text = std::fs::read(&p).doing(|| format!("reading {}", p.display()))?;
                match serde_json::from_slice::<DatasetEntry>(&text) {
                    Ok(mut entry) => {
                        // Signed again under this store's key (the key may have been renewed).
                        s.cfg.key.sign_entry(&s.cfg.prefix, &mut entry);
                        entries.push(entry)
                    }
                    Err(e) => {
                        tracing::warn!("{}: not a provenance file ({e}); that sequence is not listed", p.display())
                    }
                }
            }
        }
        entries.sort_by(|a, b| a.sequence.cmp(&b.sequence));
        s.stats.sequences.store(entries.len() as u64, Ordering::Relaxed);
        s.stats.bytes.store(entries.iter().map(|e| e.bytes).sum(), Ordering::Relaxed);
        *lock(&s.entries) = entries;
        let now = crate::unix_ms();
        if let Ok(text) = std::fs::read_to_string(s.spent_path()) {
            let mut spent = lock(&s.spent);
            for line in text.lines() {
                let mut it = line.split_whitespace();
                if let (Some(n), Some(Ok(t))) = (it.next().and_then(unhex16), it.next().map(str::parse::<u64>)) {
                    if t > now {
                        spent.insert(n, t);
                    }
                }
            }
        }
        let offers = s.cfg.dir.join(".staging/offers");
        for e in std::fs::read_dir(&offers).doing(|| format!("reading {}", offers.display()))?.flatten() {
            let bytes = std::fs::read(e.path()).unwrap_or_default();
            let taken = match wire::decode(&bytes) {
                Ok(Message::Upload(UploadRequest {
                    upload: Upload::Offer { manifest, nonce, expires_unix_ms, signature },
                    ..
                })) => {
                    if s.has(&manifest.provenance.sequence).is_some() {
                        Err(format!(
                            "{} is held already (the store stopped before it removed the offer)",
                            manifest.provenance.sequence
                        ))
                    } else {
                        // Checked again as if it came now: a key no longer trusted loses its offers.
                        s.cfg
                            .robots
                            .verify(&s.cfg.prefix, &manifest, &nonce, expires_unix_ms, &signature)
                            .and_then(|()| s.take_offer(&manifest, nonce, expires_unix_ms, now))
                    }
                }
                _ => Err("not an offer".into()),
            };
            if let Err(why) = taken {
                tracing::warn!("{}: {why}; dropped", e.path().display());
                let _ = std::fs::remove_file(e.path());
            }
        }
        s.collect_orphans();
        Ok(s)
    }

    pub fn dir(&self) -> &Path {
        &self.cfg.dir
    }

    /// The sequences held, by name (each signed by the store).
    pub fn entries(&self) -> Vec<DatasetEntry> {
        lock(&self.entries).clone()
    }

    /// The newest sequence held (by arrival), if any.
    pub fn newest(&self) -> Option<DatasetEntry> {
        newest_of(&self.entries()).cloned()
    }

    /// Offers open now.
    pub fn open_offers(&self) -> usize {
        lock(&self.offers).len()
    }

    pub fn metrics(&self) -> StoreMetrics {
        let entries = self.entries();
        let newest = newest_of(&entries);
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        StoreMetrics {
            dataset_sequences: entries.len() as u64,
            dataset_bytes: entries.iter().map(|e| e.bytes).sum(),
            dataset_brackets: entries.iter().map(|e| e.brackets as u64).sum(),
            dataset_newest_stored_unix_ms: newest.map_or(0, |e| e.stored_unix_ms),
            dataset_newest_collected_unix_ms: newest.map_or(0, |e| e.collected_unix_ms),
            store_offers: n(&self.stats.offers),
            store_offers_refused: n(&self.stats.offers_refused),
            store_offers_expired: n(&self.stats.offers_expired),
            store_offers_evicted: n(&self.stats.offers_evicted),
            store_open_offers: self.open_offers() as u64,
            store_chunks_stored: n(&self.stats.chunks_stored),
            store_chunks_refused: n(&self.stats.chunks_refused),
            store_duplicate_chunks: n(&self.stats.duplicate_chunks),
            store_chunks_collected: n(&self.stats.chunks_collected),
            store_sequences_refused: n(&self.stats.sequences_refused),
            store_commit_faults: n(&self.stats.commit_faults),
            store_requests_malformed: n(&self.stats.requests_malformed),
            store_robots: self.cfg.robots.names().len() as u64,
        }
    }

    fn chunk_path(&self, h: &Hash) -> PathBuf {
        self.cfg.dir.join(".staging/chunks").join(crate::hex(h))
    }

    fn offer_path(&self, robot: &str, sequence: &str) -> PathBuf {
        self.cfg.dir.join(".staging/offers").join(format!("{robot}.{sequence}.offer"))
    }

    fn spent_path(&self) -> PathBuf {
        self.cfg.dir.join(".staging/spent")
    }

    /// Answers the store's queries on `bus` (uploads, the list, files) and announces each
    /// sequence taken in; commits are assembled on a thread of its own from now on. Keep the
    /// handles: dropping them withdraws the store.
    pub fn serve(self: &Arc<Self>, bus: &Bus) -> Result<Vec<Declared>> {
        let _ = self.bus.set(bus.clone());
        let (tx, rx) = sync_channel::<Key>(COMMIT_QUEUE);
        if self.commits.set(tx).is_ok() {
            let weak = Arc::downgrade(self);
            std::thread::Builder::new()
                .name("store-commit".into())
                .spawn(move || {
                    for key in rx {
                        let Some(me) = weak.upgrade() else { return };
                        let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| me.run_commit(&key)));
                        let reply = out.unwrap_or_else(|_| {
                            tracing::error!("committing {} panicked; the robot is told to try again", key.1);
                            refuse("the store failed while assembling it; commit again", true)
                        });
                        lock(&me.jobs).insert(key, Job::Finished(reply, Instant::now()));
                    }
                })
                .doing(|| "starting the store's commit thread".into())?;
        }
        let me = self.clone();
        let busy = self.clone();
        let busy: bus::Responder = Arc::new(move |key: &str, payload: &[u8]| {
            busy.answer_only(key, payload, refuse("the store is busy; ask again", true))
        });
        let uploads =
            bus.respond_with(&keys::all_uploads(&self.cfg.prefix), Some(busy), move |key, payload| {
                match me.handle(key, payload).map(|a| wire::encode(&Message::UploadReply(a))) {
                    Some(Ok(b)) => vec![b],
                    Some(Err(e)) => {
                        tracing::warn!("encoding an upload reply: {e}");
                        Vec::new()
                    }
                    None => Vec::new(),
                }
            })?;
        let me = self.clone();
        let list = bus.respond(&keys::dataset_list(&self.cfg.prefix), move |_, _| {
            me.entries().into_iter().filter_map(|e| wire::encode(&Message::Dataset(e)).ok()).collect()
        })?;
        let me = self.clone();
        let files = bus.respond(&keys::all_dataset_files(&self.cfg.prefix), move |key, _| match me.file(key) {
            Ok(bytes) => vec![bytes],
            Err(why) => {
                tracing::debug!("{key}: {why}");
                Vec::new()
            }
        })?;
        Ok(vec![uploads, list, files])
    }

    /// `reply` signed for the request in `payload` (when it decodes), without acting on it.
    fn answer_only(&self, key: &str, payload: &[u8], reply: UploadReply) -> Vec<Vec<u8>> {
        match wire::decode(payload) {
            Ok(Message::Upload(req)) if req.upload.robot() == keys::last(key) => {
                let a = self.cfg.key.answer(&self.cfg.prefix, req.upload.robot(), req.nonce, reply);
                wire::encode(&Message::UploadReply(a)).map(|b| vec![b]).unwrap_or_default()
            }
            _ => Vec::new(),
        }
    }

    /// The bytes of one file of a held sequence, asked for as `<prefix>/dataset/file/<sequence>/<path>`;
    /// only a held sequence's plain relative paths (no `..`, no links out of it).
    pub fn file(&self, key: &str) -> std::result::Result<Vec<u8>, String> {
        let base = keys::all_dataset_files(&self.cfg.prefix);
        let rest = key.strip_prefix(base.trim_end_matches("**")).ok_or("not a file key")?;
        let (sequence, path) = rest.split_once('/').ok_or("no file named")?;
        if !self.entries().iter().any(|e| e.sequence == sequence) {
            return Err(format!("no sequence `{sequence}` here"));
        }
        if !wire::safe_relative_path(path) {
            return Err(format!("`{path}` is no plain relative path"));
        }
        let p = self.cfg.dir.join(sequence).join(path);
        let meta = std::fs::symlink_metadata(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        if !meta.is_file() || meta.len() > MAX_FILE_BYTES {
            return Err(format!("{}: not a plain file of at most {MAX_FILE_BYTES} bytes", p.display()));
        }
        std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display()))
    }

    /// One request from the robot named by `key`'s last chunk, answered signed over its nonce;
    /// none for a request that does not decode (there is no nonce to answer). Never panics on
    /// what it is sent.
    pub fn handle(&self, key: &str, payload: &[u8]) -> Option<UploadAnswer> {
        self.sweep();
        let asker = keys::last(key);
        let req = match wire::decode(payload) {
            Ok(Message::Upload(r)) => r,
            Ok(m) => {
                self.stats.requests_malformed.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("{key}: a {} message is no upload", m.kind().name());
                return None;
            }
            Err(e) => {
                self.stats.requests_malformed.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("{key}: a request that does not decode: {e}");
                return None;
            }
        };
        let robot = req.upload.robot().to_string();
        let reply = if robot != asker {
            refuse(format!("robot `{robot}` asks on `{asker}`'s key"), false)
        } else {
            match req.upload {
                Upload::Offer { manifest, nonce, expires_unix_ms, signature } => {
                    self.offer(manifest, nonce, expires_unix_ms, signature, payload)
                }
                Upload::Chunk { robot, sequence, hash, bytes } => self.chunk(&robot, &sequence, hash, &bytes),
                Upload::Commit { robot, sequence } => self.commit(&robot, &sequence),
            }
        };
        Some(self.cfg.key.answer(&self.cfg.prefix, &robot, req.nonce, reply))
    }

    /// Forgets expired offers and spent nonces, and outcomes nobody asked for (at most once a
    /// second).
    fn sweep(&self) {
        {
            let mut s = lock(&self.swept);
            if s.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
                return;
            }
            *s = Some(Instant::now());
        }
        let now = crate::unix_ms();
        let expired: Vec<Key> =
            lock(&self.offers).iter().filter(|(_, o)| o.expires_unix_ms <= now).map(|(k, _)| k.clone()).collect();
        for k in expired {
            tracing::info!("the offer of {} from {} expired; forgotten", k.1, k.0);
            self.stats.offers_expired.fetch_add(1, Ordering::Relaxed);
            self.forget(&k);
        }
        let pruned = {
            let mut spent = lock(&self.spent);
            let before = spent.len();
            spent.retain(|_, t| *t > now);
            before != spent.len()
        };
        if pruned {
            self.save_spent();
        }
        lock(&self.jobs).retain(|_, j| !matches!(j, Job::Finished(_, t) if t.elapsed() > OUTCOME_KEPT));
    }

    /// An offer ends without a sequence (expired, evicted): its file, its nonce spent, its chunks
    /// no other offer names.
    fn forget(&self, k: &Key) {
        let Some(o) = lock(&self.offers).remove(k) else { return };
        let _ = std::fs::remove_file(self.offer_path(&k.0, &k.1));
        self.spend(o.nonce, o.expires_unix_ms);
        self.collect_chunks(&o.manifest);
    }

    fn spend(&self, nonce: Nonce, until: u64) {
        lock(&self.spent).insert(nonce, until);
        self.save_spent();
    }

    fn save_spent(&self) {
        let text: String = lock(&self.spent).iter().map(|(n, t)| format!("{} {t}\n", crate::hex(n))).collect();
        if let Err(e) = crate::write_atomic(&self.spent_path(), text.as_bytes()) {
            tracing::warn!("{e:#}: spent offers kept in memory only");
        }
    }

    /// Checks an offer whose signature its caller verified (expiry, nonce, names, size, frame
    /// size, chunk lengths) and keeps it in memory, forgetting the robot's oldest offers while it
    /// holds too many or stages too much.
    fn take_offer(
        &self,
        m: &Manifest,
        nonce: Nonce,
        expires_unix_ms: u64,
        now: u64,
    ) -> std::result::Result<(), String> {
        if expires_unix_ms <= now {
            return Err(format!("an offer that expired {} s ago", (now - expires_unix_ms) / 1000));
        }
        if expires_unix_ms > now + MAX_OFFER_TTL.as_millis() as u64 {
            return Err(format!(
                "an offer expiring {} s ahead, more than the {} s taken (is the robot's clock right?)",
                (expires_unix_ms - now) / 1000,
                MAX_OFFER_TTL.as_secs()
            ));
        }
        if lock(&self.spent).contains_key(&nonce) {
            return Err("a replayed offer (its nonce was used before)".into());
        }
        if !m.provenance.sequence.starts_with(&format!("{}-", m.provenance.robot)) {
            return Err(format!(
                "sequence `{}` does not start with its robot's name `{}-`",
                m.provenance.sequence, m.provenance.robot
            ));
        }
        if m.bytes() > self.cfg.max_sequence_bytes {
            return Err(format!("{} bytes, more than this store takes ({})", m.bytes(), self.cfg.max_sequence_bytes));
        }
        if m.width as u64 * m.height as u64 > self.cfg.max_frame_pixels {
            return Err(format!(
                "{}x{} frames, more than the {} pixels this store takes",
                m.width, m.height, self.cfg.max_frame_pixels
            ));
        }
        let mut chunks = HashMap::new();
        for f in &m.files {
            for (i, h) in f.chunks.iter().enumerate() {
                let len = m.chunk_len(f, i);
                if *chunks.entry(*h).or_insert(len) != len {
                    return Err(format!("chunk {} has two lengths", crate::hex(h)));
                }
            }
        }
        let key = (m.provenance.robot.clone(), m.provenance.sequence.clone());
        let mut evicted = Vec::new();
        {
            let mut offers = lock(&self.offers);
            if let Some(o) = offers.get(&key) {
                if o.nonce == nonce {
                    return Ok(());
                }
            }
            // The robot's other offers, oldest first: they make room for this one.
            let mut mine: Vec<(u64, Key, u64)> = offers
                .iter()
                .filter(|(k, _)| k.0 == m.provenance.robot && **k != key)
                .map(|(k, o)| (o.taken_unix_ms, k.clone(), o.manifest.bytes()))
                .collect();
            mine.sort();
            let mut staged: u64 = mine.iter().map(|x| x.2).sum();
            let mut count = mine.len();
            for (_, k, b) in mine {
                if staged + m.bytes() <= self.cfg.robot_quota_bytes && count < MAX_OPEN_OFFERS {
                    break;
                }
                staged -= b;
                count -= 1;
                evicted.push(k);
            }
            if staged + m.bytes() > self.cfg.robot_quota_bytes {
                return Err(format!(
                    "{} bytes, more than a robot may stage here ({})",
                    m.bytes(),
                    self.cfg.robot_quota_bytes
                ));
            }
            if let Some(old) = offers
                .insert(key.clone(), Offer { manifest: m.clone(), nonce, expires_unix_ms, taken_unix_ms: now, chunks })
            {
                // The same sequence offered again under a fresh nonce: the old one is spent.
                lock(&self.spent).insert(old.nonce, old.expires_unix_ms);
            }
        }
        for k in evicted {
            tracing::warn!(
                "robot `{}` offered {}: its oldest open offer {} is forgotten",
                m.provenance.robot,
                m.provenance.sequence,
                k.1
            );
            self.stats.offers_evicted.fetch_add(1, Ordering::Relaxed);
            self.forget(&k);
        }
        Ok(())
    }

    fn has(&self, sequence: &str) -> Option<DatasetEntry> {
        lock(&self.entries).iter().find(|e| e.sequence == sequence).cloned()
    }

    fn offer(&self, m: Manifest, nonce: Nonce, expires: u64, signature: Vec<u8>, raw: &[u8]) -> UploadReply {
        if let Err(why) = self.cfg.robots.verify(&self.cfg.prefix, &m, &nonce, expires, &signature) {
            self.stats.offers_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused an offer of {} from {}: {why}", m.provenance.sequence, m.provenance.robot);
            return refuse(why, false);
        }
        // A replay (of an offer that ended: committed, expired, forgotten) is refused before
        // anything else; the robot itself signs a fresh offer, nonce and all, every attempt.
        if lock(&self.spent).contains_key(&nonce) {
            self.stats.offers_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused a replayed offer of {} from {}", m.provenance.sequence, m.provenance.robot);
            return refuse("a replayed offer (its nonce was used before)", false);
        }
        if let Some(e) = self.has(&m.provenance.sequence) {
            return UploadReply::Done { sequence: e.sequence, frames: e.frames };
        }
        if let Err(why) = self.take_offer(&m, nonce, expires, crate::unix_ms()) {
            self.stats.offers_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused an offer of {} from {}: {why}", m.provenance.sequence, m.provenance.robot);
            // The robot may try again after an expiry question (a clock) or a quota; a
            // replay's answer goes to whoever replayed it.
            let retry = why.contains("expir") || why.contains("stage here");
            return refuse(why, retry);
        }
        self.stats.offers.fetch_add(1, Ordering::Relaxed);
        if let Err(e) = crate::write_atomic(&self.offer_path(&m.provenance.robot, &m.provenance.sequence), raw) {
            tracing::warn!("{e:#}: the offer is kept in memory only");
        }
        let all = m.chunks();
        let total = all.len();
        let missing: Vec<Hash> = all.into_iter().filter(|h| !self.chunk_path(h).is_file()).collect();
        tracing::info!(
            "{} offers {} ({} files, {} kB): {} of {total} chunks to come",
            m.provenance.robot,
            m.provenance.sequence,
            m.files.len(),
            m.bytes() / 1000,
            missing.len()
        );
        UploadReply::Need { missing }
    }

    fn chunk(&self, robot: &str, sequence: &str, hash: Hash, bytes: &[u8]) -> UploadReply {
        let len = {
            let offers = lock(&self.offers);
            let Some(o) = offers.get(&(robot.to_string(), sequence.to_string())) else {
                return refuse(format!("no open offer of {sequence} (offer it again)"), true);
            };
            match o.chunks.get(&hash) {
                Some(&len) => len,
                None => return refuse(format!("chunk {} is not in {sequence}'s manifest", crate::hex(&hash)), false),
            }
        };
        let p = self.chunk_path(&hash);
        if p.is_file() {
            self.stats.duplicate_chunks.fetch_add(1, Ordering::Relaxed);
            return UploadReply::Stored { hash };
        }
        let got = blake3::hash(bytes);
        if got.as_bytes() != &hash || bytes.len() as u64 != len {
            self.stats.chunks_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused a chunk of {sequence} from {robot}: its bytes hash to {}", got.to_hex());
            return refuse(
                format!(
                    "chunk {}: {} bytes that hash to {} (expected {len} bytes)",
                    crate::hex(&hash),
                    bytes.len(),
                    got.to_hex()
                ),
                true,
            );
        }
        if let Err(e) = crate::write_atomic(&p, bytes) {
            return refuse(format!("the store cannot write: {e:#}"), true);
        }
        self.stats.chunks_stored.fetch_add(1, Ordering::Relaxed);
        UploadReply::Stored { hash }
    }

    /// A commit: with an assembling thread (`serve`), queued for it and `Pending` until its
    /// outcome is asked for; without one (a store used in process), assembled here.
    fn commit(&self, robot: &str, sequence: &str) -> UploadReply {
        let key = (robot.to_string(), sequence.to_string());
        if let Some(e) = self.has(sequence) {
            return UploadReply::Done { sequence: e.sequence, frames: e.frames };
        }
        {
            let mut jobs = lock(&self.jobs);
            match jobs.remove(&key) {
                Some(Job::Running) => {
                    jobs.insert(key, Job::Running);
                    return UploadReply::Pending { sequence: sequence.into() };
                }
                Some(Job::Finished(reply, _)) => return reply,
                None => {}
            }
        }
        let m = match lock(&self.offers).get(&key) {
            Some(o) => o.manifest.clone(),
            None => return refuse(format!("no open offer of {sequence} (offer it again)"), true),
        };
        let missing = m.chunks().iter().filter(|h| !self.chunk_path(h).is_file()).count();
        if missing > 0 {
            return refuse(format!("{missing} chunks of {sequence} have not come"), true);
        }
        let Some(tx) = self.commits.get() else { return self.run_commit(&key) };
        lock(&self.jobs).insert(key.clone(), Job::Running);
        if tx.try_send(key.clone()).is_err() {
            lock(&self.jobs).remove(&key);
            return refuse("the store has too many commits under way; commit again", true);
        }
        UploadReply::Pending { sequence: sequence.into() }
    }

    /// Assembles, checks and keeps one offered sequence; the answer its robot gets.
    fn run_commit(&self, key: &Key) -> UploadReply {
        let delay = self.commit_delay_ms.load(Ordering::Relaxed);
        if delay > 0 {
            std::thread::sleep(Duration::from_millis(delay));
        }
        let (robot, sequence) = (&key.0, &key.1);
        let m = match lock(&self.offers).get(key) {
            Some(o) => o.manifest.clone(),
            None => return refuse(format!("no open offer of {sequence} (offer it again)"), true),
        };
        match self.assemble(&m) {
            Ok(entry) => {
                let frames = entry.frames;
                self.stats.sequences.fetch_add(1, Ordering::Relaxed);
                self.stats.bytes.fetch_add(entry.bytes, Ordering::Relaxed);
                tracing::info!(
                    "stored {} from {robot}: {} brackets, {frames} frames, {} kB, brightness {:.2}..{:.2}",
                    entry.sequence,
                    entry.brackets,
                    entry.bytes / 1000,
                    entry.brightness[0],
                    entry.brightness[1]
                );
                lock(&self.entries).push(entry.clone());
                self.end_offer(key);
                if let Some(bus) = self.bus.get() {
                    let k = keys::dataset_new(&self.cfg.prefix, &entry.sequence);
                    if let Err(e) = bus.put(&k, &Message::Dataset(entry)) {
                        tracing::warn!("announcing on {k}: {e}");
                    }
                }
                UploadReply::Done { sequence: sequence.to_string(), frames }
            }
            Err(Fault::Content(why)) => {
                self.stats.sequences_refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("refused {sequence} from {robot}: {why}");
                self.end_offer(key);
                refuse(why, false)
            }
            Err(Fault::Store(why)) => {
                // The store's own fault: the offer and its chunks stay, the robot keeps its copy.
                self.stats.commit_faults.fetch_add(1, Ordering::Relaxed);
                tracing::error!("could not keep {sequence} from {robot}: {why}; the robot is told to try again");
                refuse(format!("{why} (the store's fault: try again)"), true)
            }
        }
    }

    /// The offer is over (its sequence kept or refused): its file, its nonce spent, its chunks.
    fn end_offer(&self, key: &Key) {
        let Some(o) = lock(&self.offers).remove(key) else { return };
        self.spend(o.nonce, o.expires_unix_ms);
        let _ = std::fs::remove_file(self.offer_path(&key.0, &key.1));
        self.collect_chunks(&o.manifest);
    }

    /// Deletes the chunks of `m` no other open offer uses.
    fn collect_chunks(&self, m: &Manifest) {
        let offers = lock(&self.offers);
        let used: HashSet<Hash> = offers.values().flat_map(|o| o.chunks.keys().copied()).collect();
        for h in m.chunks() {
            if !used.contains(&h) && std::fs::remove_file(self.chunk_path(&h)).is_ok() {
                self.stats.chunks_collected.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Deletes every file under `.staging/chunks` that no open offer names (chunks of offers
    /// that ended while the store was down, temporary files of a write cut short).
    fn collect_orphans(&self) {
        let dir = self.cfg.dir.join(".staging/chunks");
        let used: HashSet<String> =
            lock(&self.offers).values().flat_map(|o| o.chunks.keys().map(|h| crate::hex(h))).collect();
        let Ok(rd) = std::fs::read_dir(&dir) else { return };
        let mut n = 0;
        for e in rd.flatten() {
            if !used.contains(e.file_name().to_string_lossy().as_ref()) && std::fs::remove_file(e.path()).is_ok() {
                n += 1;
            }
        }
        if n > 0 {
            tracing::info!("{}: {n} chunks no open offer names, collected", dir.display());
            self.stats.chunks_collected.fetch_add(n, Ordering::Relaxed);
        }
    }

    /// Writes the files from their chunks (each hashed again), checks the sequence, writes its
    /// manifest and provenance, fsyncs it all and renames it into place.
    fn assemble(&self, m: &Manifest) -> std::result::Result<DatasetEntry, Fault> {
        let tmp = self.cfg.dir.join(".staging/assemble").join(&m.provenance.sequence);
        let _ = std::fs::remove_dir_all(&tmp);
        let out = self.assemble_in(m, &tmp);
        if out.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        out
    }

    fn assemble_in(&self, m: &Manifest, tmp: &Path) -> std::result::Result<DatasetEntry, Fault> {
        self.write_files(m, tmp)?;
        let frames = check_sequence(tmp, m).map_err(Fault::Content)?;
        let to = self.cfg.dir.join(&m.provenance.sequence);
        let mut entry = DatasetEntry {
            store: self.cfg.name.clone(),
            sequence: m.provenance.sequence.clone(),
            path: std::fs::canonicalize(&self.cfg.dir)
                .unwrap_or(self.cfg.dir.clone())
                .join(&m.provenance.sequence)
                .display()
                .to_string(),
            robot: m.provenance.robot.clone(),
            collected_unix_ms: m.provenance.collected_unix_ms,
            stored_unix_ms: crate::unix_ms(),
            policy_version: m.provenance.policy_version,
            brightness: m.provenance.brightness,
            brackets: m.provenance.brackets,
            frames,
            bytes: m.bytes(),
            manifest: crate::manifest_digest(m),
            signature: Vec::new(),
        };
        self.cfg.key.sign_entry(&self.cfg.prefix, &mut entry);
        let json = serde_json::to_vec_pretty(&entry).expect("plain data");
        let io = |e: crate::Error| Fault::Store(format!("the store cannot keep it: {e}"));
        crate::write_durable(&tmp.join(MANIFEST), &m.encoded()).map_err(io)?;
        crate::write_durable(&tmp.join(PROVENANCE), &json).map_err(io)?;
        crate::sync_dir(tmp).map_err(io)?;
        std::fs::rename(tmp, &to).doing(|| format!("renaming into {}", to.display())).map_err(io)?;
        crate::sync_dir(&self.cfg.dir).map_err(io)?;
        Ok(entry)
    }

    fn write_files(&self, m: &Manifest, tmp: &Path) -> std::result::Result<(), Fault> {
        use std::io::Write as _;
        let mut dirs = HashSet::new();
        for f in &m.files {
            let p = tmp.join(&f.path);
            let io = |e: std::io::Error| Fault::Store(format!("the store cannot write {}: {e}", p.display()));
            let parent = p.parent().expect("under tmp").to_path_buf();
            std::fs::create_dir_all(&parent).map_err(io)?;
            dirs.insert(parent);
            let file = std::fs::File::create(&p).map_err(io)?;
            let mut out = std::io::BufWriter::new(file);
            for (i, h) in f.chunks.iter().enumerate() {
                let cp = self.chunk_path(h);
                let b = std::fs::read(&cp).map_err(|e| Fault::Store(format!("chunk {}: {e}", crate::hex(h))))?;
                if blake3::hash(&b).as_bytes() != h || b.len() as u64 != m.chunk_len(f, i) {
                    // Damaged on this disk since it was taken: gone, so the next offer asks for it.
                    let _ = std::fs::remove_file(&cp);
                    return Err(Fault::Store(format!(
                        "chunk {} was damaged on the store's disk; offer the sequence again",
                        crate::hex(h)
                    )));
                }
                out.write_all(&b).map_err(io)?;
            }
            let file = out.into_inner().map_err(|e| io(e.into_error()))?;
            file.sync_all().map_err(io)?;
        }
        for d in dirs {
            crate::sync_dir(&d).map_err(|e| Fault::Store(format!("{e:#}")))?;
        }
        Ok(())
    }
}

/// The checks a sequence passes before it is kept: the paper's layout (cam0.txt naming an image
/// for every row, whole brackets), at least two brackets (the simulator learns from motion
/// between them), the manifest's bracket count, a response curve, and every image a grey PNG
/// whose header declares the manifest's size and depth (read before any decoder sees the file:
/// no other codec is reachable), then decoded, one at a time. Returns its frame count; the
/// reason otherwise.
pub fn check_sequence(dir: &Path, m: &Manifest) -> std::result::Result<u32, String> {
    let frames_dir = dir.join("cam0");
    if let Ok(rd) = std::fs::read_dir(&frames_dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !name.ends_with(".png") {
                return Err(format!("cam0/{name}: a robot's frames are PNG files only"));
            }
            let mut head = [0u8; 33];
            let n = std::fs::File::open(e.path())
                .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
                .map_err(|e| format!("cam0/{name}: {e}"))?;
            let h = imaging::imageio::png_header(&head[..n], &e.path()).map_err(|e| e.to_string())?;
            if (h.width, h.height, h.bits, h.colour) != (m.width, m.height, m.bits, 0) {
                return Err(format!(
                    "cam0/{name}: a {}x{} {}-bit PNG of colour type {}, the manifest declares {}x{} {}-bit grey",
                    h.width, h.height, h.bits, h.colour, m.width, m.height, m.bits
                ));
            }
        }
    }
    let seq = imaging::dataset::Sequence::open(dir).map_err(|e| e.to_string())?;
    if seq.len() < 2 {
        return Err(format!("{} whole brackets: at least 2 (the simulator learns from motion)", seq.len()));
    }
    if seq.len() != m.provenance.brackets as usize {
        return Err(format!("{} whole brackets, the manifest says {}", seq.len(), m.provenance.brackets));
    }
    let Some(r) = seq.response_path() else {
        return Err("no response curve (pcalib.txt or crf.yaml): the simulator cannot re-expose the frames \
                    without the camera's (camera_node --response)"
            .into());
    };
    imaging::Response::from_file(&r).map_err(|e| e.to_string())?;
    let mut frames = 0u32;
    for b in &seq.layout.brackets {
        for row in &b.rows {
            let p = seq.image_path(row).map_err(|e| e.to_string())?;
            imaging::imageio::read_png_declared(&p, m.width, m.height, m.bits).map_err(|e| e.to_string())?;
            frames += 1;
        }
    }
    Ok(frames)
}
