//! New training data while the actor runs: the sequences a dataset store (`expo dataset
//! serve`) took in from robots. A thread of its own asks the store's list at start and every
//! `RELIST` after (a store that came up later, an announcement missed), hears its announcements
//! (`<prefix>/dataset/new/<sequence>`), and for each sequence not yet held fetches its files
//! over the bus (`<prefix>/dataset/file/<sequence>/<path>`) into the actor's cache (written
//! whole, then renamed), loads it and hands it to the actor loop, which adds it to its
//! environments between two steps.
//!
//! Nothing received is trusted. An entry counts only when the store's key (`trust_store`)
//! signed it; any other (a peer announcing first, a forged list reply) is ignored and counted.
//! The entry names its manifest by digest: the manifest is fetched and must hash to it, and
//! every file the manifest lists is fetched and must have its size and chunk digests, so of
//! all the peers that answer a fetch only the bytes the robot collected are taken. Every image
//! must be a grey PNG of the manifest's size, read from its header before anything decodes it.
//! A name is done only once its sequence is in; one that failed is tried again later. Every
//! path the follower writes or removes is checked to stay inside its cache (`inside`), on top
//! of the name rule (no `.`, `..` or leading dot).

use anyhow::{anyhow, Context as _};
use bus::Bus;
use collect::TrustedStore;
use sim::env::SequenceData;
use std::collections::{HashMap, HashSet};
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{keys, DatasetEntry, Manifest, ManifestFile, Message};

/// How often the store's list is asked again, and a failed sequence tried again.
const RELIST: Duration = Duration::from_secs(10);
/// How long one fetch of a file may take.
const FETCH_TIMEOUT: Duration = Duration::from_secs(20);
/// Files in one fetched sequence at most.
const MAX_FILES: usize = 20_000;
/// Bytes of one fetched sequence at most.
const MAX_SEQUENCE_BYTES: u64 = 4 << 30;
/// Pixels of one fetched frame at most (4096 x 4096).
const MAX_FRAME_PIXELS: u64 = 4096 * 4096;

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
    /// Entries not signed by the store, and file replies that did not match the manifest:
    /// other peers' words, ignored.
    pub rogue_entries: AtomicU64,
    pub rogue_files: AtomicU64,
}

pub struct Follower {
    pub rx: Receiver<Arrived>,
    pub stats: Arc<FollowStats>,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    _sub: Option<bus::Declared>,
}

impl Follower {
    /// Starts following the store under `prefix` whose key is `store`, fetching into `cache`.
    pub fn start(bus: &Bus, prefix: &str, cache: PathBuf, store: TrustedStore) -> anyhow::Result<Follower> {
        let (tx, rx) = channel();
        let stats = Arc::new(FollowStats::default());
        let heard: Arc<Mutex<Vec<DatasetEntry>>> = Arc::default();
        let h2 = heard.clone();
        let sub = bus.subscribe(&keys::all_dataset_new(prefix), bus::counter(), move |_, m| {
            if let Message::Dataset(e) = m {
                let mut h = h2.lock().unwrap_or_else(|p| p.into_inner());
                // Bounded: a peer flooding announcements costs at most this much memory.
                if h.len() < 1024 {
                    h.push(e);
                }
            }
        })?;
        std::fs::create_dir_all(&cache).with_context(|| format!("creating the dataset cache {}", cache.display()))?;
        let quit = Arc::new(AtomicBool::new(false));
        let f = Follow { bus: bus.clone(), prefix: prefix.to_string(), cache, store, stats: stats.clone() };
        let stop = quit.clone();
        let thread = std::thread::Builder::new().name("dataset".into()).spawn(move || f.run(heard, tx, &stop))?;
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

/// `root` joined with `rel`, when `rel` is a relative path of plain names (no `..`, no root, no
/// prefix) and the result, with every link in what exists of it resolved, stays inside `root`:
/// the one way the follower turns a name from the network into a path it writes or removes.
pub fn inside(root: &Path, rel: &str) -> anyhow::Result<PathBuf> {
    let r = Path::new(rel);
    anyhow::ensure!(
        !rel.is_empty()
            && rel.split('/').all(|c| !c.is_empty() && c != "." && c != "..")
            && r.components().all(|c| matches!(c, Component::Normal(_))),
        "`{rel}` is no plain relative path"
    );
    let root_real = std::fs::canonicalize(root).with_context(|| format!("resolving {}", root.display()))?;
    let p = root.join(r);
    // The deepest part that exists, resolved (a link in it may point anywhere).
    let mut probe = p.clone();
    while !probe.exists() {
        if !probe.pop() {
            break;
        }
    }
    let real = std::fs::canonicalize(&probe).with_context(|| format!("resolving {}", probe.display()))?;
    anyhow::ensure!(
        real.starts_with(&root_real) && (real != root_real || probe == root),
        "`{rel}` leads out of {}",
        root.display()
    );
    Ok(p)
}

struct Follow {
    bus: Bus,
    prefix: String,
    cache: PathBuf,
    store: TrustedStore,
    stats: Arc<FollowStats>,
}

impl Follow {
    fn run(&self, heard: Arc<Mutex<Vec<DatasetEntry>>>, tx: Sender<Arrived>, stop: &AtomicBool) {
        let mut done: HashSet<String> = HashSet::new();
        let mut failed: HashMap<String, Instant> = HashMap::new();
        let mut listed: Option<Instant> = None;
        while !stop.load(Ordering::Relaxed) {
            let mut todo: Vec<DatasetEntry> = std::mem::take(&mut *heard.lock().unwrap_or_else(|p| p.into_inner()));
            if listed.is_none_or(|t| t.elapsed() >= RELIST) {
                listed = Some(Instant::now());
                match self.bus.request(&keys::dataset_list(&self.prefix), &[], Duration::from_secs(2)) {
                    Ok(replies) => todo.extend(replies.iter().filter_map(|b| match wire::decode(b) {
                        Ok(Message::Dataset(e)) => Some(e),
                        _ => None,
                    })),
                    Err(e) => tracing::debug!("dataset list: {e}"),
                }
            }
            // Only the store's own entries: a peer's (unsigned, or signed by another key) is
            // never fetched, whatever name it takes.
            todo.retain(|e| self.signed(e));
            todo.sort_by_key(|e| e.collected_unix_ms);
            for e in todo {
                if stop.load(Ordering::Relaxed)
                    || done.contains(&e.sequence)
                    || failed.get(&e.sequence).is_some_and(|t| t.elapsed() < RELIST)
                {
                    continue;
                }
                match self.take(&e) {
                    Ok(data) => {
                        done.insert(e.sequence.clone());
                        failed.remove(&e.sequence);
                        self.stats.loaded.fetch_add(1, Ordering::Relaxed);
                        self.stats.newest_collected_unix_ms.fetch_max(e.collected_unix_ms, Ordering::Relaxed);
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
                        failed.insert(e.sequence.clone(), Instant::now());
                        self.stats.failed.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!("new sequence {} from store `{}` not taken (yet): {err:#}", e.sequence, e.store);
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Whether the trusted store signed `e` (else counted and ignored).
    fn signed(&self, e: &DatasetEntry) -> bool {
        match self.store.verify_entry(&self.prefix, e) {
            Ok(()) => true,
            Err(why) => {
                self.stats.rogue_entries.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("{why}; ignored");
                false
            }
        }
    }

    /// The sequence fetched into the cache (or found there, checked again) and loaded. Always
    /// over the bus, also when the store runs on this host: an entry's folder is the store's
    /// word for its own disk, not a path this actor reads.
    fn take(&self, e: &DatasetEntry) -> anyhow::Result<Arc<SequenceData>> {
        let dir = self.fetch(e)?;
        let data = SequenceData::load(&dir, (256, 192), None).with_context(|| format!("loading {}", dir.display()))?;
        Ok(Arc::new(data))
    }

    /// Every reply to one file query, each counted as fetched.
    fn replies(&self, sequence: &str, path: &str) -> anyhow::Result<Vec<Vec<u8>>> {
        let key = keys::dataset_file(&self.prefix, sequence, path);
        let replies = self.bus.request(&key, &[], FETCH_TIMEOUT)?;
        let n: usize = replies.iter().map(Vec::len).sum();
        self.stats.fetched_bytes.fetch_add(n as u64, Ordering::Relaxed);
        anyhow::ensure!(!replies.is_empty(), "{key}: no store answered");
        Ok(replies)
    }

    /// The manifest the entry names: the reply that hashes to its digest (every other reply
    /// counted as a rogue's), decoded and bounded.
    fn manifest(&self, e: &DatasetEntry) -> anyhow::Result<(Manifest, Vec<u8>)> {
        let b = self
            .pick(self.replies(&e.sequence, collect::store::MANIFEST)?, |b| blake3::hash(b).as_bytes() == &e.manifest)
            .ok_or_else(|| anyhow!("{}: no reply is the manifest the store signed", e.sequence))?;
        let m = Manifest::decode(&b).map_err(|err| anyhow!("{}/{}: {err}", e.sequence, collect::store::MANIFEST))?;
        anyhow::ensure!(
            m.provenance.sequence == e.sequence && m.provenance.robot == e.robot,
            "{}: the manifest is of {} from {}",
            e.sequence,
            m.provenance.sequence,
            m.provenance.robot
        );
        anyhow::ensure!(m.files.len() <= MAX_FILES, "{}: {} files, at most {MAX_FILES}", e.sequence, m.files.len());
        anyhow::ensure!(
            m.bytes() <= MAX_SEQUENCE_BYTES,
            "{}: {} bytes, at most {MAX_SEQUENCE_BYTES}",
            e.sequence,
            m.bytes()
        );
        anyhow::ensure!(
            m.width as u64 * m.height as u64 <= MAX_FRAME_PIXELS,
            "{}: {}x{} frames, at most {MAX_FRAME_PIXELS} pixels",
            e.sequence,
            m.width,
            m.height
        );
        Ok((m, b))
    }

    /// The first reply `ok` takes; every reply it does not is counted (another peer's).
    fn pick(&self, replies: Vec<Vec<u8>>, ok: impl Fn(&[u8]) -> bool) -> Option<Vec<u8>> {
        let mut chosen = None;
        for b in replies {
            if !ok(&b) {
                self.stats.rogue_files.fetch_add(1, Ordering::Relaxed);
            } else if chosen.is_none() {
                chosen = Some(b);
            }
        }
        chosen
    }

    /// Whether `b` is the file `f` of `m` (its size and every chunk's digest).
    fn matches(m: &Manifest, f: &ManifestFile, b: &[u8]) -> bool {
        b.len() as u64 == f.size
            && b.chunks(m.chunk_size as usize).zip(&f.chunks).all(|(c, h)| blake3::hash(c).as_bytes() == h)
            && b.len().div_ceil(m.chunk_size as usize) == f.chunks.len()
    }

    /// One file of `m`: the first reply that is it byte for byte; an image's header checked
    /// against the manifest's frame size before it is written.
    fn file(&self, m: &Manifest, f: &ManifestFile) -> anyhow::Result<Vec<u8>> {
        let b = self
            .pick(self.replies(&m.provenance.sequence, &f.path)?, |b| Self::matches(m, f, b))
            .ok_or_else(|| anyhow!("{}/{}: no reply matches the manifest", m.provenance.sequence, f.path))?;
        if f.path.ends_with(".png") {
            let h = imaging::imageio::png_header(&b, Path::new(&f.path))?;
            anyhow::ensure!(
                (h.width, h.height, h.bits, h.colour) == (m.width, m.height, m.bits, 0),
                "{}/{}: a {}x{} {}-bit PNG, the manifest declares {}x{} {}-bit grey",
                m.provenance.sequence,
                f.path,
                h.width,
                h.height,
                h.bits,
                m.width,
                m.height,
                m.bits
            );
        }
        Ok(b)
    }

    /// Whether the cached folder `dir` holds exactly what `m` lists (checked again each time:
    /// a cache is a copy, not a trust).
    fn cached(m: &Manifest, raw: &[u8], dir: &Path) -> bool {
        std::fs::read(dir.join(collect::store::MANIFEST)).is_ok_and(|b| b == raw)
            && m.files.iter().all(|f| std::fs::read(dir.join(&f.path)).is_ok_and(|b| Self::matches(m, f, &b)))
    }

    /// Fetches `e`'s sequence into `cache/<sequence>`: the manifest, then every file it lists,
    /// written into `cache/.partial/<sequence>` and renamed into place once whole; the entry
    /// itself as its provenance.
    fn fetch(&self, e: &DatasetEntry) -> anyhow::Result<PathBuf> {
        wire::check_name(&e.sequence).map_err(|m| anyhow!("sequence `{}`: {m}", e.sequence))?;
        let to = inside(&self.cache, &e.sequence)?;
        let (m, raw) = self.manifest(e)?;
        if Self::cached(&m, &raw, &to) {
            return Ok(to);
        }
        // Under `.partial/`: no sequence name starts with a dot, so none is ever this folder.
        let part = inside(&self.cache, &format!(".partial/{}", e.sequence))?;
        if part.exists() {
            std::fs::remove_dir_all(&part).with_context(|| format!("clearing {}", part.display()))?;
        }
        std::fs::create_dir_all(&part).with_context(|| format!("creating {}", part.display()))?;
        for f in &m.files {
            anyhow::ensure!(wire::safe_relative_path(&f.path), "{}: `{}` is no plain file name", e.sequence, f.path);
            let b = self.file(&m, f)?;
            let p = inside(&part, &f.path)?;
            if let Some(d) = p.parent() {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            std::fs::write(&p, b).with_context(|| format!("writing {}", p.display()))?;
        }
        std::fs::write(inside(&part, collect::store::MANIFEST)?, &raw)?;
        let prov = serde_json::to_vec_pretty(e).expect("plain data");
        std::fs::write(inside(&part, collect::store::PROVENANCE)?, prov)?;
        if to.exists() {
            std::fs::remove_dir_all(&to).with_context(|| format!("clearing {}", to.display()))?;
        }
        std::fs::rename(&part, &to).with_context(|| format!("moving {} to {}", part.display(), to.display()))?;
        Ok(to)
    }
}

#[cfg(test)]
mod tests {
    use super::{inside, Follow, FollowStats};
    use collect::spool::Spool;
    use rand::{Rng, SeedableRng};
    use std::sync::{Arc, Mutex};
    use wire::{DatasetEntry, Message};

    fn key(seed: u8) -> ed25519_dalek::SigningKey {
        ed25519_dalek::SigningKey::from_bytes(&[seed; 32])
    }

    /// A real sequence taken in by a real store (in process, commits inline): the store, its
    /// signed entry, the robot's files.
    fn stored(work: &std::path::Path) -> (Arc<collect::store::Store>, DatasetEntry) {
        let spool = Spool::open(&work.join("spool"), 1 << 30).unwrap();
        let name = "robot1-1700000000001";
        let dir = spool.begin(name).unwrap();
        let mut w = imaging::dataset::SequenceWriter::new(&dir).unwrap();
        std::fs::write(dir.join("crf.yaml"), imaging::Response::linear().to_g_func_yaml()).unwrap();
        for b in 0..2 {
            for (k, t) in [100.0, 1000.0, 10_000.0].into_iter().enumerate() {
                let data = (0..16 * 12).map(|i| ((i * 37 + b * 11) % 4096 * (k + 1) * 4) as u16).collect();
                w.write_stamped(&imaging::Image::from_vec(16, 12, data).unwrap(), b as f64 * 0.1, t, 0.0).unwrap();
            }
        }
        let c = collect::pack::Collected {
            provenance: wire::Provenance {
                robot: "robot1".into(),
                sequence: name.into(),
                collected_unix_ms: 1_700_000_000_001,
                policy_version: None,
                brightness: [0.2, 0.6],
                brackets: 2,
            },
            raw_bytes: 6 * 16 * 12 * 2,
        };
        spool.finish(&c).unwrap();
        let dir = spool.dir().join(name);
        let m = collect::pack::manifest(&dir, &c, 256).unwrap();
        let robots = collect::Robots::from_keys(vec![("robot1".into(), key(1).verifying_key())]);
        let cfg = collect::store::StoreConfig::new(
            &work.join("store"),
            "expo",
            "store",
            robots,
            collect::StoreKey::from_key(key(2)),
        );
        let store = Arc::new(collect::store::Store::open(cfg).unwrap());
        let ask = |up: wire::Upload| {
            let req =
                wire::encode(&Message::Upload(wire::UploadRequest { nonce: collect::nonce(), upload: up })).unwrap();
            store.handle("expo/dataset/upload/robot1", &req).unwrap().reply
        };
        let offer = collect::RobotKey::from_key(key(1)).offer("expo", &m, collect::unix_ms() + 60_000);
        let wire::UploadReply::Need { missing } = ask(offer) else { panic!("no Need") };
        let chunks = collect::pack::Chunks::new(&dir, &m);
        for h in missing {
            let bytes = chunks.read(&h).unwrap();
            ask(wire::Upload::Chunk { robot: "robot1".into(), sequence: name.into(), hash: h, bytes });
        }
        assert!(matches!(
            ask(wire::Upload::Commit { robot: "robot1".into(), sequence: name.into() }),
            wire::UploadReply::Done { .. }
        ));
        let e = store.entries()[0].clone();
        (store, e)
    }

    /// The follower's fetch fed by a peer that answers each file query with the store's bytes,
    /// mutated ones (flipped, cut, grown, another file's, a PNG header declaring 60000 x 60000),
    /// several replies in any order, or none; and entries with their fields changed. Whatever it
    /// is sent: no panic, nothing written outside the cache, and a sequence taken is exactly the
    /// robot's bytes.
    #[test]
    fn the_follower_fed_mutated_replies_takes_only_the_robots_bytes_and_writes_only_in_its_cache() {
        let work = tempfile::tempdir().unwrap();
        let (store, entry) = stored(work.path());
        let original = work.path().join("store").join(&entry.sequence);
        let hub = bus::MemoryHub::new();
        let rng = Arc::new(Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(11)));
        let (st, r2) = (store.clone(), rng.clone());
        let _peer = bus::Bus::memory(&hub)
            .respond(&wire::keys::all_dataset_files("expo"), move |k, _| {
                let mut rng = r2.lock().unwrap();
                let real = st.file(k).unwrap_or_default();
                let mut out = Vec::new();
                // Mostly the store's bytes among others', in any order; sometimes none of them.
                let with_real = rng.gen_bool(0.85);
                for _ in 0..rng.gen_range(0..3) {
                    let mut b = real.clone();
                    match rng.gen_range(0..8) {
                        0 if !b.is_empty() => {
                            let i = rng.gen_range(0..b.len());
                            b[i] ^= 1 << rng.gen_range(0..8);
                        }
                        1 => b.truncate(rng.gen_range(0..=b.len())),
                        2 => b.extend_from_slice(&[0; 7]),
                        3 if b.len() > 24 && b.starts_with(b"\x89PNG") => {
                            b[16..20].copy_from_slice(&60000u32.to_be_bytes());
                            b[20..24].copy_from_slice(&60000u32.to_be_bytes());
                        }
                        4 => b = st.file("expo/dataset/file/robot1-1700000000001/cam0.txt").unwrap_or_default(),
                        _ => {}
                    }
                    out.push(b);
                }
                if with_real {
                    let at = rng.gen_range(0..=out.len());
                    out.insert(at, real);
                }
                out
            })
            .unwrap();
        let cache = work.path().join("run/cache");
        std::fs::create_dir_all(&cache).unwrap();
        let sentinel = work.path().join("run/sentinel");
        std::fs::write(&sentinel, b"x").unwrap();
        let f = Follow {
            bus: bus::Bus::memory(&hub),
            prefix: "expo".into(),
            cache: cache.clone(),
            store: collect::TrustedStore::from_key(key(2).verifying_key()),
            stats: Arc::new(FollowStats::default()),
        };
        let (mut taken, mut refused) = (0, 0);
        for i in 0..300 {
            let mut e = entry.clone();
            match rng.lock().unwrap().gen_range(0..10) {
                0 => e.manifest[i % 32] ^= 1,
                1 => e.sequence = ["..", ".", "a/b", "robot1-2", ""][i % 5].into(),
                2 => e.robot = "robot2".into(),
                _ => {}
            }
            match if f.signed(&e) { f.take(&e) } else { Err(anyhow::anyhow!("unsigned")) } {
                Ok(_) => {
                    taken += 1;
                    assert_eq!(e, entry, "took an entry the store did not sign");
                    let got = cache.join(&entry.sequence);
                    for p in
                        ["cam0.txt", "crf.yaml", "cam0/00000000.png", "cam0/00000005.png", collect::store::MANIFEST]
                    {
                        assert_eq!(
                            std::fs::read(got.join(p)).unwrap(),
                            std::fs::read(original.join(p)).unwrap(),
                            "{p}"
                        );
                    }
                    // The next take fetches again rather than trusting the folder blindly.
                    std::fs::remove_dir_all(&got).unwrap();
                }
                Err(_) => refused += 1,
            }
            assert!(sentinel.is_file());
            for e in std::fs::read_dir(work.path().join("run")).unwrap().flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                assert!(n == "cache" || n == "sentinel", "{n} written beside the cache");
            }
        }
        eprintln!("{taken} taken, {refused} refused, {:?}", f.stats);
        // Both happen: the fuzz reaches past the checks, and the checks refuse.
        assert!(taken > 10 && refused > 10, "{taken} taken, {refused} refused");
        assert!(f.stats.rogue_files.load(std::sync::atomic::Ordering::Relaxed) > 0);
    }

    #[test]
    fn inside_keeps_every_path_in_its_folder_whatever_the_name_says() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("cache");
        std::fs::create_dir_all(root.join("seq/cam0")).unwrap();
        std::fs::create_dir_all(d.path().join("elsewhere")).unwrap();
        assert_eq!(inside(&root, "seq").unwrap(), root.join("seq"));
        assert_eq!(inside(&root, "seq/cam0/00000001.png").unwrap(), root.join("seq/cam0/00000001.png"));
        assert_eq!(inside(&root, "new-one").unwrap(), root.join("new-one"), "a path not made yet");
        for bad in ["..", ".", "", "/etc", "seq/../..", "../cache-sibling", "seq/./x", "a//b"] {
            assert!(inside(&root, bad).is_err(), "`{bad}` accepted");
        }
        // A link inside the cache that points out of it is refused too (the name is plain).
        std::os::unix::fs::symlink(d.path().join("elsewhere"), root.join("link")).unwrap();
        assert!(inside(&root, "link").is_err());
        assert!(inside(&root, "link/file").is_err());
    }
}
