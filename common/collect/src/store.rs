//! The dataset store on the learner's host: takes robots' uploads, verifies every chunk, and
//! keeps whole sequences in the paper's layout with their provenance.
//!
//! On disk, under its directory: `<sequence>/` (cam0.txt, cam0/*.png, the robot's
//! collected.json, and `provenance.json`, the `DatasetEntry` it announced), and `.staging/`:
//! `offers/<robot>.<sequence>.offer` (each offer as it came, signature and all, so a store that
//! restarts keeps what it was promised) and `chunks/<blake3 hex>` (each chunk taken, so an
//! upload cut by a restart or a dropped link resumes from what is here). A sequence is assembled
//! under `.staging/assemble/`, checked as a dataset, and renamed into place: a reader of the
//! directory never sees half a sequence.

use crate::Robots;
use anyhow::{Context as _, Result};
use bus::{Bus, Declared};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use wire::{keys, DatasetEntry, Hash, Manifest, Message, Upload, UploadReply};

/// The provenance file beside each stored sequence.
pub const PROVENANCE: &str = "provenance.json";
/// Offers one robot may have open at once (bounds what a robot can make the store keep).
pub const MAX_OPEN_OFFERS: usize = 8;
/// The largest file a fetch is answered with (a 16-bit frame of 4096 x 4096 is 32 MiB raw).
pub const MAX_FILE_BYTES: u64 = 64 << 20;

#[derive(Clone)]
pub struct StoreConfig {
    pub dir: PathBuf,
    pub prefix: String,
    /// The store's node name (in every `DatasetEntry`).
    pub name: String,
    pub robots: Robots,
    /// The largest sequence taken, bytes.
    pub max_sequence_bytes: u64,
}

/// What the store did, for its metrics.
#[derive(Default, Debug)]
pub struct StoreStats {
    pub offers: AtomicU64,
    /// Offers refused (untrusted robot, bad signature, too large, malformed).
    pub offers_refused: AtomicU64,
    pub chunks_stored: AtomicU64,
    /// Chunks whose bytes did not hash to their address.
    pub chunks_refused: AtomicU64,
    /// Chunks sent although the store held them already (a robot's resend).
    pub duplicate_chunks: AtomicU64,
    pub sequences: AtomicU64,
    /// Sequences whose files failed the dataset's checks.
    pub sequences_refused: AtomicU64,
    pub bytes: AtomicU64,
}

/// The store's figures, published as its metrics (role `store`) for the monitor.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StoreMetrics {
    /// Sequences held, their bytes and brackets.
    pub dataset_sequences: u64,
    pub dataset_bytes: u64,
    pub dataset_brackets: u64,
    /// The newest sequence's arrival and collection (ms since the Unix epoch; 0: none yet).
    pub dataset_newest_stored_unix_ms: u64,
    pub dataset_newest_collected_unix_ms: u64,
    pub store_offers: u64,
    pub store_offers_refused: u64,
    pub store_open_offers: u64,
    pub store_chunks_stored: u64,
    pub store_chunks_refused: u64,
    pub store_duplicate_chunks: u64,
    pub store_sequences_refused: u64,
    /// Robots whose keys the store trusts.
    pub store_robots: u64,
}

struct Offer {
    manifest: Manifest,
    /// Chunk digest to its length (every position it takes has this length, checked at offer).
    chunks: HashMap<Hash, u64>,
}

/// The newest by arrival (then name).
fn newest_of(entries: &[DatasetEntry]) -> Option<&DatasetEntry> {
    entries.iter().max_by_key(|e| (e.stored_unix_ms, e.sequence.as_str()))
}

pub struct Store {
    cfg: StoreConfig,
    offers: Mutex<HashMap<(String, String), Offer>>,
    entries: Mutex<Vec<DatasetEntry>>,
    bus: OnceLock<Bus>,
    pub stats: Arc<StoreStats>,
}

fn refuse(reason: impl Into<String>, retry: bool) -> UploadReply {
    UploadReply::Refused { reason: reason.into(), retry }
}

impl Store {
    /// Opens (creates) the store at `cfg.dir`, taking back the offers and sequences it held.
    pub fn open(cfg: StoreConfig) -> Result<Store> {
        for d in ["offers", "chunks"] {
            let p = cfg.dir.join(".staging").join(d);
            std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
        }
        let s = Store {
            cfg,
            offers: Mutex::default(),
            entries: Mutex::default(),
            bus: OnceLock::new(),
            stats: Arc::default(),
        };
        let mut entries = Vec::new();
        for e in std::fs::read_dir(&s.cfg.dir).with_context(|| format!("reading {}", s.cfg.dir.display()))?.flatten() {
            let p = e.path().join(PROVENANCE);
            if p.is_file() {
                let text = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
                match serde_json::from_slice::<DatasetEntry>(&text) {
                    Ok(entry) => entries.push(entry),
                    Err(e) => {
                        tracing::warn!("{}: not a provenance file ({e}); that sequence is not listed", p.display())
                    }
                }
            }
        }
        entries.sort_by(|a, b| a.sequence.cmp(&b.sequence));
        s.stats.sequences.store(entries.len() as u64, Ordering::Relaxed);
        s.stats.bytes.store(entries.iter().map(|e| e.bytes).sum(), Ordering::Relaxed);
        *s.entries.lock().expect("fresh") = entries;
        let offers = s.cfg.dir.join(".staging/offers");
        for e in std::fs::read_dir(&offers).with_context(|| format!("reading {}", offers.display()))?.flatten() {
            let bytes = std::fs::read(e.path()).unwrap_or_default();
            // Checked again as if it came now: a key no longer trusted loses its offers.
            match wire::decode(&bytes) {
                Ok(Message::Upload(Upload::Offer { manifest, signature })) => {
                    if let Err(why) = s.take_offer(&manifest, &signature, None) {
                        tracing::warn!("{}: {why}; dropped", e.path().display());
                        let _ = std::fs::remove_file(e.path());
                    }
                }
                _ => {
                    tracing::warn!("{}: not an offer; dropped", e.path().display());
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        Ok(s)
    }

    pub fn dir(&self) -> &Path {
        &self.cfg.dir
    }

    /// The sequences held, by name.
    pub fn entries(&self) -> Vec<DatasetEntry> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The newest sequence held (by arrival), if any.
    pub fn newest(&self) -> Option<DatasetEntry> {
        newest_of(&self.entries()).cloned()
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
            store_open_offers: self.offers.lock().unwrap_or_else(|p| p.into_inner()).len() as u64,
            store_chunks_stored: n(&self.stats.chunks_stored),
            store_chunks_refused: n(&self.stats.chunks_refused),
            store_duplicate_chunks: n(&self.stats.duplicate_chunks),
            store_sequences_refused: n(&self.stats.sequences_refused),
            store_robots: self.cfg.robots.names().len() as u64,
        }
    }

    fn chunk_path(&self, h: &Hash) -> PathBuf {
        self.cfg.dir.join(".staging/chunks").join(crate::hex(h))
    }

    fn offer_path(&self, robot: &str, sequence: &str) -> PathBuf {
        self.cfg.dir.join(".staging/offers").join(format!("{robot}.{sequence}.offer"))
    }

    /// Answers the store's queries on `bus` (uploads, the list) and announces each sequence
    /// taken in. Keep the handles: dropping them withdraws the store.
    pub fn serve(self: &Arc<Self>, bus: &Bus) -> Result<Vec<Declared>> {
        let _ = self.bus.set(bus.clone());
        let me = self.clone();
        let uploads = bus.respond(&keys::all_uploads(&self.cfg.prefix), move |key, payload| {
            let reply = me.handle(key, payload);
            match wire::encode(&Message::UploadReply(reply)) {
                Ok(b) => vec![b],
                Err(e) => {
                    tracing::warn!("encoding an upload reply: {e}");
                    Vec::new()
                }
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

    /// One request from the robot named by `key`'s last chunk; never panics on what it is sent.
    pub fn handle(&self, key: &str, payload: &[u8]) -> UploadReply {
        let asker = keys::last(key);
        let up = match wire::decode(payload) {
            Ok(Message::Upload(u)) => u,
            Ok(m) => return refuse(format!("a {} message is no upload", m.kind().name()), false),
            Err(e) => return refuse(format!("a request that does not decode: {e}"), false),
        };
        let robot = match &up {
            Upload::Offer { manifest, .. } => &manifest.robot,
            Upload::Chunk { robot, .. } | Upload::Commit { robot, .. } => robot,
        };
        if robot != asker {
            return refuse(format!("robot `{robot}` asks on `{asker}`'s key"), false);
        }
        match up {
            Upload::Offer { manifest, signature } => self.offer(manifest, signature, payload),
            Upload::Chunk { robot, sequence, hash, bytes } => self.chunk(&robot, &sequence, hash, &bytes),
            Upload::Commit { robot, sequence } => self.commit(&robot, &sequence),
        }
    }

    /// Checks an offer (trust, signature, names, size, chunk lengths) and keeps it in memory.
    fn take_offer(&self, m: &Manifest, signature: &[u8], count: Option<&AtomicU64>) -> std::result::Result<(), String> {
        self.cfg.robots.verify(&self.cfg.prefix, m, signature)?;
        if !m.sequence.starts_with(&format!("{}-", m.robot)) {
            return Err(format!("sequence `{}` does not start with its robot's name `{}-`", m.sequence, m.robot));
        }
        if m.bytes() > self.cfg.max_sequence_bytes {
            return Err(format!("{} bytes, more than this store takes ({})", m.bytes(), self.cfg.max_sequence_bytes));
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
        let mut offers = self.offers.lock().unwrap_or_else(|p| p.into_inner());
        let open = offers.keys().filter(|(r, s)| *r == m.robot && *s != m.sequence).count();
        if open >= MAX_OPEN_OFFERS {
            return Err(format!("robot `{}` has {open} uploads open already", m.robot));
        }
        if let Some(c) = count {
            c.fetch_add(1, Ordering::Relaxed);
        }
        offers.insert((m.robot.clone(), m.sequence.clone()), Offer { manifest: m.clone(), chunks });
        Ok(())
    }

    fn has(&self, sequence: &str) -> Option<DatasetEntry> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner()).iter().find(|e| e.sequence == sequence).cloned()
    }

    fn offer(&self, m: Manifest, signature: Vec<u8>, raw: &[u8]) -> UploadReply {
        if let Err(why) = self.cfg.robots.verify(&self.cfg.prefix, &m, &signature) {
            self.stats.offers_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused an offer of {} from {}: {why}", m.sequence, m.robot);
            return refuse(why, false);
        }
        if let Some(e) = self.has(&m.sequence) {
            return UploadReply::Done { sequence: e.sequence, frames: e.frames };
        }
        if let Err(why) = self.take_offer(&m, &signature, Some(&self.stats.offers)) {
            self.stats.offers_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("refused an offer of {} from {}: {why}", m.sequence, m.robot);
            let retry = why.contains("uploads open");
            return refuse(why, retry);
        }
        if let Err(e) = crate::write_atomic(&self.offer_path(&m.robot, &m.sequence), raw) {
            tracing::warn!("{e:#}: the offer is kept in memory only");
        }
        let missing: Vec<Hash> = m.chunks().into_iter().filter(|h| !self.chunk_path(h).is_file()).collect();
        tracing::info!(
            "{} offers {} ({} files, {} kB): {} of {} chunks to come",
            m.robot,
            m.sequence,
            m.files.len(),
            m.bytes() / 1000,
            missing.len(),
            m.chunks().len()
        );
        UploadReply::Need { missing }
    }

    fn chunk(&self, robot: &str, sequence: &str, hash: Hash, bytes: &[u8]) -> UploadReply {
        let len = {
            let offers = self.offers.lock().unwrap_or_else(|p| p.into_inner());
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

    fn commit(&self, robot: &str, sequence: &str) -> UploadReply {
        let key = (robot.to_string(), sequence.to_string());
        let m = {
            let offers = self.offers.lock().unwrap_or_else(|p| p.into_inner());
            match offers.get(&key) {
                Some(o) => o.manifest.clone(),
                None => {
                    return match self.has(sequence) {
                        Some(e) => UploadReply::Done { sequence: e.sequence, frames: e.frames },
                        None => refuse(format!("no open offer of {sequence} (offer it again)"), true),
                    }
                }
            }
        };
        let missing = m.chunks().iter().filter(|h| !self.chunk_path(h).is_file()).count();
        if missing > 0 {
            return refuse(format!("{missing} chunks of {sequence} have not come"), true);
        }
        let result = self.assemble(&m);
        // Either way the offer is over: its chunks go unless another offer uses them.
        self.offers.lock().unwrap_or_else(|p| p.into_inner()).remove(&key);
        let _ = std::fs::remove_file(self.offer_path(robot, sequence));
        self.collect_chunks(&m);
        match result {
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
                self.entries.lock().unwrap_or_else(|p| p.into_inner()).push(entry.clone());
                if let Some(bus) = self.bus.get() {
                    let k = keys::dataset_new(&self.cfg.prefix, &entry.sequence);
                    if let Err(e) = bus.put(&k, &Message::Dataset(entry)) {
                        tracing::warn!("announcing on {k}: {e}");
                    }
                }
                UploadReply::Done { sequence: sequence.to_string(), frames }
            }
            Err(why) => {
                self.stats.sequences_refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("refused {sequence} from {robot}: {why}");
                refuse(why, false)
            }
        }
    }

    /// Deletes the chunks of `m` no other open offer uses.
    fn collect_chunks(&self, m: &Manifest) {
        let offers = self.offers.lock().unwrap_or_else(|p| p.into_inner());
        let used: HashSet<Hash> = offers.values().flat_map(|o| o.chunks.keys().copied()).collect();
        for h in m.chunks() {
            if !used.contains(&h) {
                let _ = std::fs::remove_file(self.chunk_path(&h));
            }
        }
    }

    /// Writes the files from their chunks, checks the sequence, and renames it into place.
    fn assemble(&self, m: &Manifest) -> std::result::Result<DatasetEntry, String> {
        let tmp = self.cfg.dir.join(".staging/assemble").join(&m.sequence);
        let _ = std::fs::remove_dir_all(&tmp);
        let result = self.write_files(m, &tmp).and_then(|_| check_sequence(&tmp, m));
        let frames = match result {
            Ok(f) => f,
            Err(why) => {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(why);
            }
        };
        let to = self.cfg.dir.join(&m.sequence);
        let entry = DatasetEntry {
            store: self.cfg.name.clone(),
            sequence: m.sequence.clone(),
            path: std::fs::canonicalize(&self.cfg.dir)
                .unwrap_or(self.cfg.dir.clone())
                .join(&m.sequence)
                .display()
                .to_string(),
            robot: m.robot.clone(),
            collected_unix_ms: m.collected_unix_ms,
            stored_unix_ms: crate::unix_ms(),
            policy_version: m.policy_version,
            brightness: m.brightness,
            brackets: m.brackets,
            frames,
            bytes: m.bytes(),
        };
        let json = serde_json::to_vec_pretty(&entry).expect("plain data");
        let done = crate::write_atomic(&tmp.join(PROVENANCE), &json)
            .and_then(|_| std::fs::rename(&tmp, &to).with_context(|| format!("renaming into {}", to.display())));
        if let Err(e) = done {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(format!("the store cannot keep it: {e:#}"));
        }
        Ok(entry)
    }

    fn write_files(&self, m: &Manifest, tmp: &Path) -> std::result::Result<(), String> {
        use std::io::Write as _;
        for f in &m.files {
            let p = tmp.join(&f.path);
            let io = |e: std::io::Error| format!("the store cannot write {}: {e}", p.display());
            std::fs::create_dir_all(p.parent().expect("under tmp")).map_err(io)?;
            let mut out = std::io::BufWriter::new(std::fs::File::create(&p).map_err(io)?);
            for h in &f.chunks {
                let b = std::fs::read(self.chunk_path(h)).map_err(|e| format!("chunk {}: {e}", crate::hex(h)))?;
                out.write_all(&b).map_err(io)?;
            }
            out.flush().map_err(io)?;
        }
        Ok(())
    }
}

/// The checks a sequence passes before it is kept: the paper's layout (cam0.txt naming an image
/// for every row, whole brackets), at least two brackets (the simulator learns from motion
/// between them), the manifest's bracket count, and every image decoded, 16-bit, one size.
/// Returns its frame count; the reason otherwise.
pub fn check_sequence(dir: &Path, m: &Manifest) -> std::result::Result<u32, String> {
    let seq = imaging::dataset::Sequence::open(dir).map_err(|e| e.to_string())?;
    if seq.len() < 2 {
        return Err(format!("{} whole brackets: at least 2 (the simulator learns from motion)", seq.len()));
    }
    if seq.len() != m.brackets as usize {
        return Err(format!("{} whole brackets, the manifest says {}", seq.len(), m.brackets));
    }
    let Some(r) = seq.response_path() else {
        return Err("no response curve (pcalib.txt or crf.yaml): the simulator cannot re-expose the frames \
                    without the camera's (camera_node --response)"
            .into());
    };
    imaging::Response::from_file(&r).map_err(|e| e.to_string())?;
    let mut size = None;
    let mut frames = 0u32;
    for b in 0..seq.len() {
        let br = seq.load_bracket(b, None).map_err(|e| e.to_string())?;
        for im in &br.images {
            let s = (im.width, im.height);
            if *size.get_or_insert(s) != s {
                return Err(format!(
                    "bracket {b}: {}x{} frames among {}x{}",
                    s.0,
                    s.1,
                    size.unwrap().0,
                    size.unwrap().1
                ));
            }
            frames += 1;
        }
    }
    Ok(frames)
}
