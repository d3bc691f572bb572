//! New training data while the actor runs: the sequences a dataset store (`expo dataset
//! serve`) took in from robots. A thread of its own asks the store's list at start and every
//! `RELIST` after (a store that came up later, an announcement missed), hears its announcements
//! (`<prefix>/dataset/new/<sequence>`), and for each sequence not yet held fetches its files
//! over the bus (`<prefix>/dataset/file/<sequence>/<path>`: its index `cam0.txt`, its
//! provenance and response curve, then every image the index names)
//! into the actor's cache (written whole, then renamed), loads it (decoding every image: what
//! does not load is logged and skipped) and hands it to the actor loop, which adds it to its
//! environments between two steps.
//!
//! Nothing received is trusted: an entry names a sequence (a key chunk) and nothing else is
//! taken from it but provenance; a file's path must be a plain relative path of the index's
//! own form; every image is bounded in size and must decode; a sequence must load as one.

use anyhow::{anyhow, Context as _};
use bus::Bus;
use sim::env::SequenceData;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{keys, DatasetEntry, Message};

/// How often the store's list is asked again.
const RELIST: Duration = Duration::from_secs(10);
/// How long one fetch of a file may take.
const FETCH_TIMEOUT: Duration = Duration::from_secs(20);
/// Files in one fetched sequence at most.
const MAX_FILES: usize = 20_000;

/// A sequence ready for the environments.
pub struct Arrived {
    pub entry: DatasetEntry,
    pub data: Arc<SequenceData>,
}

/// What the follower did, for the metrics.
#[derive(Default, Debug)]
pub struct FollowStats {
    /// Sequences loaded, and those that could not be (fetch or load failed; logged).
    pub loaded: AtomicU64,
    pub failed: AtomicU64,
    /// Bytes fetched over the bus.
    pub fetched_bytes: AtomicU64,
    /// The newest loaded sequence's collection time (ms since the Unix epoch).
    pub newest_collected_unix_ms: AtomicU64,
}

pub struct Follower {
    pub rx: Receiver<Arrived>,
    pub stats: Arc<FollowStats>,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    _sub: Option<bus::Declared>,
}

impl Follower {
    /// Starts following the store under `prefix`, fetching into `cache`, loading at the
    /// environment's working size.
    pub fn start(bus: &Bus, prefix: &str, cache: PathBuf) -> anyhow::Result<Follower> {
        let (tx, rx) = channel();
        let stats = Arc::new(FollowStats::default());
        let heard: Arc<Mutex<Vec<DatasetEntry>>> = Arc::default();
        let h2 = heard.clone();
        let sub = bus.subscribe(&keys::all_dataset_new(prefix), bus::counter(), move |_, m| {
            if let Message::Dataset(e) = m {
                h2.lock().unwrap_or_else(|p| p.into_inner()).push(e);
            }
        })?;
        let quit = Arc::new(AtomicBool::new(false));
        let (bus, prefix, st, stop) = (bus.clone(), prefix.to_string(), stats.clone(), quit.clone());
        let thread = std::thread::Builder::new()
            .name("dataset".into())
            .spawn(move || follow(&bus, &prefix, &cache, heard, tx, &st, &stop))?;
        Ok(Follower { rx, stats, quit, thread: Some(thread), _sub: Some(sub) })
    }

    /// Tells the thread to stop; it ends once a request under way is answered or times out
    /// (not waited for: the actor's end is not held up by a store that does not answer).
    pub fn stop(&mut self) {
        self.quit.store(true, Ordering::Relaxed);
        self.thread.take();
    }
}

impl Drop for Follower {
    fn drop(&mut self) {
        self.stop();
    }
}

fn follow(
    bus: &Bus,
    prefix: &str,
    cache: &Path,
    heard: Arc<Mutex<Vec<DatasetEntry>>>,
    tx: Sender<Arrived>,
    stats: &FollowStats,
    stop: &AtomicBool,
) {
    let mut done: HashSet<String> = HashSet::new();
    let mut listed: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        let mut todo: Vec<DatasetEntry> = std::mem::take(&mut *heard.lock().unwrap_or_else(|p| p.into_inner()));
        if listed.is_none_or(|t| t.elapsed() >= RELIST) {
            listed = Some(Instant::now());
            match bus.request(&keys::dataset_list(prefix), &[], Duration::from_secs(2)) {
                Ok(replies) => todo.extend(replies.iter().filter_map(|b| match wire::decode(b) {
                    Ok(Message::Dataset(e)) => Some(e),
                    _ => None,
                })),
                Err(e) => tracing::debug!("dataset list: {e}"),
            }
        }
        todo.sort_by_key(|e| e.collected_unix_ms);
        for e in todo {
            if stop.load(Ordering::Relaxed) || !done.insert(e.sequence.clone()) {
                continue;
            }
            match take(bus, prefix, cache, &e, stats) {
                Ok(data) => {
                    stats.loaded.fetch_add(1, Ordering::Relaxed);
                    stats.newest_collected_unix_ms.fetch_max(e.collected_unix_ms, Ordering::Relaxed);
                    tracing::info!(
                        "new training sequence {} from {} ({} brackets, collected under policy {})",
                        e.sequence,
                        e.robot,
                        e.brackets,
                        e.policy_version.map_or("none".into(), |v| format!("v{v}"))
                    );
                    if tx.send(Arrived { entry: e, data }).is_err() {
                        return;
                    }
                }
                Err(err) => {
                    stats.failed.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("new sequence {} from store `{}` not taken: {err:#}", e.sequence, e.store);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The sequence fetched into the cache and loaded. Always over the bus, also when the store
/// runs on this host: an entry's folder is the store's word, and a peer's word names no local
/// path this actor reads.
fn take(
    bus: &Bus,
    prefix: &str,
    cache: &Path,
    e: &DatasetEntry,
    stats: &FollowStats,
) -> anyhow::Result<Arc<SequenceData>> {
    let dir = fetch(bus, prefix, cache, &e.sequence, stats)?;
    let data = SequenceData::load(&dir, (256, 192), None).with_context(|| format!("loading {}", dir.display()))?;
    Ok(Arc::new(data))
}

/// The store's provenance file beside each stored sequence (`collect::store::PROVENANCE`).
const PROVENANCE: &str = "provenance.json";

fn get(bus: &Bus, prefix: &str, sequence: &str, path: &str, stats: &FollowStats) -> anyhow::Result<Vec<u8>> {
    let key = keys::dataset_file(prefix, sequence, path);
    let mut replies = bus.request(&key, &[], FETCH_TIMEOUT)?;
    let b = replies.pop().ok_or_else(|| anyhow!("{key}: no store answered"))?;
    stats.fetched_bytes.fetch_add(b.len() as u64, Ordering::Relaxed);
    Ok(b)
}

/// Fetches `sequence` into `cache/<sequence>`: the index, then each image it names, written
/// into a partial folder renamed into place once whole.
fn fetch(bus: &Bus, prefix: &str, cache: &Path, sequence: &str, stats: &FollowStats) -> anyhow::Result<PathBuf> {
    wire::check_name(sequence).map_err(|m| anyhow!("sequence `{sequence}`: {m}"))?;
    let to = cache.join(sequence);
    if to.join("cam0.txt").is_file() {
        return Ok(to);
    }
    let part = cache.join(format!(".{sequence}.partial"));
    let _ = std::fs::remove_dir_all(&part);
    std::fs::create_dir_all(part.join("cam0")).with_context(|| format!("creating {}", part.display()))?;
    let index = get(bus, prefix, sequence, "cam0.txt", stats)?;
    let text = std::str::from_utf8(&index).map_err(|_| anyhow!("{sequence}/cam0.txt: not text"))?;
    let rows = imaging::dataset::parse_cam0(text, &part.join("cam0.txt"))?;
    anyhow::ensure!(rows.len() <= MAX_FILES, "{sequence}/cam0.txt: {} rows, at most {MAX_FILES}", rows.len());
    std::fs::write(part.join("cam0.txt"), &index)?;
    // Its provenance, and the camera's response curve (one of the two the store requires).
    for side in [PROVENANCE, "pcalib.txt", "crf.yaml"] {
        if let Ok(b) = get(bus, prefix, sequence, side, stats) {
            std::fs::write(part.join(side), b)?;
        }
    }
    for r in &rows {
        // A robot's sequence is PNG (as its camera node writes it and the store checks).
        let name = format!("cam0/{:08}.png", r.image_id);
        anyhow::ensure!(wire::safe_relative_path(&name), "{sequence}/cam0.txt: image `{name}` is no plain file name");
        let b = get(bus, prefix, sequence, &name, stats)?;
        std::fs::write(part.join(&name), b).with_context(|| format!("writing {}", part.join(&name).display()))?;
    }
    if to.exists() {
        let _ = std::fs::remove_dir_all(&to);
    }
    std::fs::rename(&part, &to).with_context(|| format!("moving {} to {}", part.display(), to.display()))?;
    Ok(to)
}
