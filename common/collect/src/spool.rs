//! The robot's spool: collected sequences on its disk until they are uploaded, bounded in size.
//!
//! A burst is written under `DIR/.partial/<sequence>/` and moved to `DIR/<sequence>/` when whole
//! (the uploader only sees whole ones). When the spool holds more than its limit, the oldest
//! collected sequences are dropped first (names sort by collection time), each counted and
//! logged, until it fits again.

use crate::pack::{Collected, COLLECTED};
use crate::{Doing as _, Error, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

pub const PARTIAL: &str = ".partial";

pub struct Spool {
    dir: PathBuf,
    limit: u64,
    /// Sequences dropped to make room, since the spool was opened.
    pub dropped: Arc<AtomicU64>,
    /// Bytes held at the last change the spool made or saw (opened, a burst finished and the
    /// spool trimmed, a sequence removed): what `bytes` reads, so no caller walks the folder.
    held: AtomicU64,
}

/// Bytes of the files under `p`.
pub fn size_of(p: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(p) else { return 0 };
    rd.flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                size_of(&p)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            }
        })
        .sum()
}

impl Spool {
    /// Opens (creates) a spool at `dir` holding at most `limit` bytes. A partial burst left by a
    /// node that stopped mid-burst is removed (it is no sequence).
    pub fn open(dir: &Path, limit: u64) -> Result<Spool> {
        let partial = dir.join(PARTIAL);
        if partial.exists() {
            std::fs::remove_dir_all(&partial).doing(|| format!("clearing {}", partial.display()))?;
        }
        std::fs::create_dir_all(&partial).doing(|| format!("creating the spool {}", partial.display()))?;
        let held = AtomicU64::new(size_of(dir));
        Ok(Spool { dir: dir.to_path_buf(), limit, dropped: Arc::new(AtomicU64::new(0)), held })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Where a burst named `sequence` is written while it is collected.
    pub fn begin(&self, sequence: &str) -> Result<PathBuf> {
        let p = self.dir.join(PARTIAL).join(sequence);
        std::fs::create_dir_all(&p).doing(|| format!("creating {}", p.display()))?;
        Ok(p)
    }

    /// A burst given up (the camera stopped, a write failed): its files go.
    pub fn abandon(&self, sequence: &str) {
        let _ = std::fs::remove_dir_all(self.dir.join(PARTIAL).join(sequence));
    }

    /// The burst is whole: its provenance is written beside it and it moves into the spool;
    /// then the oldest sequences go until the spool fits its limit. Returns how many went.
    pub fn finish(&self, c: &Collected) -> Result<u64> {
        let from = self.dir.join(PARTIAL).join(&c.provenance.sequence);
        let json = serde_json::to_vec_pretty(c).expect("plain data");
        crate::write_atomic(&from.join(COLLECTED), &json)?;
        let to = self.dir.join(&c.provenance.sequence);
        std::fs::rename(&from, &to).doing(|| format!("moving {} to {}", from.display(), to.display()))?;
        self.trim()
    }

    /// Drops the oldest whole sequences while the spool holds more than its limit.
    pub fn trim(&self) -> Result<u64> {
        let mut dropped = 0;
        let mut all = self.sequences()?;
        let mut total = size_of(&self.dir);
        while total > self.limit && !all.is_empty() {
            let oldest = all.remove(0);
            let n = size_of(&oldest);
            std::fs::remove_dir_all(&oldest).doing(|| format!("dropping {}", oldest.display()))?;
            total = total.saturating_sub(n);
            dropped += 1;
            let count = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
            tracing::warn!(
                "spool {} over its {} MB: dropped the oldest sequence {} ({} kB; {count} dropped so far)",
                self.dir.display(),
                self.limit / 1_000_000,
                oldest.display(),
                n / 1000
            );
        }
        self.held.store(total, Ordering::Relaxed);
        Ok(dropped)
    }

    /// The whole sequences waiting, oldest first.
    pub fn sequences(&self) -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .doing(|| format!("reading the spool {}", self.dir.display()))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir() && p.join(COLLECTED).is_file())
            .collect();
        v.sort();
        Ok(v)
    }

    /// A sequence's provenance, as the robot wrote it.
    pub fn collected(dir: &Path) -> Result<Collected> {
        let p = dir.join(COLLECTED);
        let text = std::fs::read(&p).doing(|| format!("reading {}", p.display()))?;
        serde_json::from_slice(&text)
            .map_err(|e| Error::Invalid(format!("{}: not a collected sequence's provenance: {e}", p.display())))
    }

    /// A sequence uploaded (or refused for good) leaves the spool.
    pub fn remove(&self, dir: &Path) -> Result<()> {
        let n = size_of(dir);
        std::fs::remove_dir_all(dir).doing(|| format!("removing {}", dir.display()))?;
        // Saturating: a trim on the writer's thread may have stored a total meanwhile.
        let _ = self.held.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |h| Some(h.saturating_sub(n)));
        Ok(())
    }

    /// Bytes held, as of the spool's last change (no walk of the folder: the camera's metrics
    /// read it on the frame loop).
    pub fn bytes(&self) -> u64 {
        self.held.load(Ordering::Relaxed)
    }
}
