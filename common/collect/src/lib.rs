//! The robot's brackets back to the learner, with no human step.
//!
//! On the robot a camera node collects bursts of consecutive brackets into a bounded `Spool`
//! (one sequence in the paper's layout per burst, oldest dropped first and counted when the
//! spool is full); an `Uploader` sends each complete sequence in the background to a dataset
//! `Store` over the bus, paced to `--upload-kbps`. A sequence travels as a signed `Manifest`
//! (every file, its size and the BLAKE3 digests of its chunks) and then the chunks the store
//! still lacks: content-addressed, so a link that drops mid-upload resumes where the store
//! stands (the store says what it needs) and no chunk it holds is sent again; a chunk whose bytes
//! do not hash to its address is refused and sent again from the spool. The store assembles a
//! sequence only when every chunk is there, checks it as a dataset (cam0.txt, every image
//! decoded, whole brackets), writes it beside its provenance and renames it into place (never
//! half a sequence on disk), then announces it (`<prefix>/dataset/new/<sequence>`).
//!
//! Trust runs the weights path in reverse: a robot signs its offers with its own ed25519 key,
//! and the store takes offers only from robots whose public key it was given (`--robots`),
//! named by the key file (`robot1.pub` is robot `robot1`). A chunk is taken only when its
//! digest is in a manifest such a key signed, so a forged or unsigned upload stores nothing.

pub mod pack;
pub mod spool;
pub mod store;
pub mod upload;

use anyhow::{anyhow, Context as _, Result};
use ed25519_dalek::{Signature, Signer as _, SigningKey, VerifyingKey};
use std::path::{Path, PathBuf};
use wire::Manifest;

/// The first bytes of every signed upload statement (the scheme and its version).
pub const STATEMENT_TAG: &[u8] = b"expo-upload-v1\0";

/// Chunk size the robot cuts files at: 64 KiB keeps one request under 30 ms at 20 Mbit/s, so
/// a paced upload never holds the link for long.
pub const CHUNK_SIZE: u32 = 64 << 10;

/// What an offer's signature covers: the tag, the key prefix, and the manifest's encoding (its
/// robot, sequence, provenance and every chunk digest).
pub fn statement(prefix: &str, m: &Manifest) -> Vec<u8> {
    let body = m.encoded();
    let mut s = Vec::with_capacity(STATEMENT_TAG.len() + 8 + prefix.len() + body.len());
    s.extend_from_slice(STATEMENT_TAG);
    s.extend_from_slice(&(prefix.len() as u64).to_le_bytes());
    s.extend_from_slice(prefix.as_bytes());
    s.extend_from_slice(&body);
    s
}

/// The robot's secret key, signing its offers under one prefix.
pub struct RobotKey {
    key: SigningKey,
}

impl RobotKey {
    /// Reads a secret key file (PKCS#8 PEM, as `expo keys generate` writes it).
    pub fn read(path: &Path) -> Result<Self> {
        Ok(RobotKey { key: policy::signing::read_signing_key(path).map_err(|e| anyhow!("{e}"))? })
    }

    pub fn from_key(key: SigningKey) -> Self {
        RobotKey { key }
    }

    pub fn verifying_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    pub fn sign(&self, prefix: &str, m: &Manifest) -> Vec<u8> {
        self.key.sign(&statement(prefix, m)).to_bytes().to_vec()
    }
}

/// The robots a store takes uploads from: a public key per robot name.
#[derive(Clone, Default)]
pub struct Robots {
    keys: Vec<(String, VerifyingKey)>,
}

impl Robots {
    /// Reads each public key file (SPKI PEM); the robot's name is the file's stem
    /// (`keys/robot1.pub` is robot `robot1`). An empty list is an error: a store that trusts
    /// nobody takes nothing.
    pub fn read(files: &[PathBuf]) -> Result<Self> {
        if files.is_empty() {
            anyhow::bail!("no robot public key given (--robots FILE.pub, its stem the robot's name)");
        }
        let mut keys = Vec::new();
        for f in files {
            let name =
                f.file_stem().and_then(|s| s.to_str()).filter(|s| wire::check_name(s).is_ok()).ok_or_else(|| {
                    anyhow!("{}: the file's stem names the robot: 1 to 64 of [A-Za-z0-9-_.]", f.display())
                })?;
            let k = policy::signing::read_verifying_key(f).map_err(|e| anyhow!("{e}"))?;
            keys.push((name.to_string(), k));
        }
        Ok(Robots { keys })
    }

    pub fn from_keys(keys: Vec<(String, VerifyingKey)>) -> Self {
        Robots { keys }
    }

    pub fn names(&self) -> Vec<&str> {
        self.keys.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// Checks that `m`'s robot has a key here and that it signed `m` for `prefix`; the reason
    /// otherwise (what the robot is told and logs).
    pub fn verify(&self, prefix: &str, m: &Manifest, signature: &[u8]) -> std::result::Result<(), String> {
        let (_, key) = self
            .keys
            .iter()
            .find(|(n, _)| *n == m.robot)
            .ok_or_else(|| format!("robot `{}` has no trusted key here", m.robot))?;
        let sig = Signature::from_slice(signature).map_err(|e| format!("a malformed signature: {e}"))?;
        key.verify_strict(&statement(prefix, m), &sig)
            .map_err(|_| format!("the offer's signature does not verify under robot `{}`'s key", m.robot))
    }
}

/// Milliseconds since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// A digest as 64 hex digits (a chunk's file name in the store).
pub fn hex(h: &wire::Hash) -> String {
    h.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` through a temporary file and a rename: readers see the whole file
/// or none.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

#[cfg(test)]
mod tests;
