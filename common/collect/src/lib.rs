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

use ed25519_dalek::{Signature, Signer as _, SigningKey, VerifyingKey};
use std::path::{Path, PathBuf};
use wire::{DatasetEntry, Hash, Manifest, Nonce, Upload, UploadAnswer, UploadReply};

/// What failed in collecting, spooling, uploading or storing a sequence.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder operation: what was being done (naming the path), and why it failed.
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A key file that cannot be used, or a frame that is not a PNG (the checks of `policy`
    /// and `imaging`).
    #[error(transparent)]
    Checked(#[from] imaging::Error),
    /// Something given or found on disk that is not what it must be: named, with why.
    #[error("{0}")]
    Invalid(String),
    /// The bus would not serve the store.
    #[error(transparent)]
    Bus(#[from] bus::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An I/O result with what was being done, as this crate's error.
pub(crate) trait Doing<T> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T>;
}

impl<T> Doing<T> for std::io::Result<T> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| Error::Io { what: what(), source })
    }
}
/// The first bytes of every signed statement, by what it signs (the scheme and its version).
pub const OFFER_TAG: &[u8] = b"expo-upload-offer-v2\0";
pub const ANSWER_TAG: &[u8] = b"expo-store-answer-v1\0";
pub const ENTRY_TAG: &[u8] = b"expo-store-entry-v1\0";

/// Chunk size the robot cuts files at: 64 KiB keeps one request under 30 ms at 20 Mbit/s, so
/// a paced upload never holds the link for long.
pub const CHUNK_SIZE: u32 = 64 << 10;

/// How long a robot's offer stays open by default (its expiry is in what it signs).
pub const OFFER_TTL: std::time::Duration = std::time::Duration::from_secs(3600);

/// `tag`, then each part with its length before it: no two different lists of parts make the
/// same bytes.
fn framed(tag: &[u8], parts: &[&[u8]]) -> Vec<u8> {
    let mut s = Vec::with_capacity(tag.len() + parts.iter().map(|p| p.len() + 8).sum::<usize>());
    s.extend_from_slice(tag);
    for p in parts {
        s.extend_from_slice(&(p.len() as u64).to_le_bytes());
        s.extend_from_slice(p);
    }
    s
}

/// What an offer's signature covers: the key prefix, the manifest's encoding (its robot,
/// sequence, provenance, frame size and every chunk digest), the offer's nonce and expiry.
pub fn offer_statement(prefix: &str, m: &Manifest, nonce: &Nonce, expires_unix_ms: u64) -> Vec<u8> {
    framed(OFFER_TAG, &[prefix.as_bytes(), &m.encoded(), nonce, &expires_unix_ms.to_le_bytes()])
}

/// What a store's answer covers: the prefix, the robot asking, the request's nonce and the reply.
pub fn answer_statement(prefix: &str, robot: &str, nonce: &Nonce, reply: &UploadReply) -> Vec<u8> {
    framed(ANSWER_TAG, &[prefix.as_bytes(), robot.as_bytes(), nonce, &reply.encoded()])
}

/// What a store's signature on a `DatasetEntry` covers: the prefix and the entry, unsigned.
pub fn entry_statement(prefix: &str, e: &DatasetEntry) -> Vec<u8> {
    framed(ENTRY_TAG, &[prefix.as_bytes(), &e.signed_bytes()])
}

/// A BLAKE3 digest of a manifest's encoding: what a stored sequence's entry names it by.
pub fn manifest_digest(m: &Manifest) -> Hash {
    *blake3::hash(&m.encoded()).as_bytes()
}

/// 16 bytes from the operating system's generator.
pub fn nonce() -> Nonce {
    use rand::RngCore as _;
    let mut n = [0u8; 16];
    rand::rngs::OsRng.fill_bytes(&mut n);
    n
}

/// The robot's secret key, signing its offers under one prefix.
pub struct RobotKey {
    key: SigningKey,
}

impl RobotKey {
    /// Reads a secret key file (PKCS#8 PEM, as `expo keys generate` writes it).
    pub fn read(path: &Path) -> Result<Self> {
        Ok(RobotKey { key: policy::signing::read_signing_key(path)? })
    }

    pub fn from_key(key: SigningKey) -> Self {
        RobotKey { key }
    }

    pub fn verifying_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    /// A signed offer of `m` with a fresh nonce, open until `expires_unix_ms`.
    pub fn offer(&self, prefix: &str, m: &Manifest, expires_unix_ms: u64) -> Upload {
        let n = nonce();
        let signature = self.key.sign(&offer_statement(prefix, m, &n, expires_unix_ms)).to_bytes().to_vec();
        Upload::Offer { manifest: m.clone(), nonce: n, expires_unix_ms, signature }
    }
}

/// The dataset store's secret key: it signs every answer to a robot and every entry it
/// announces or lists (`expo keys generate --name store`).
pub struct StoreKey {
    key: SigningKey,
}

impl StoreKey {
    pub fn read(path: &Path) -> Result<Self> {
        Ok(StoreKey { key: policy::signing::read_signing_key(path)? })
    }

    pub fn from_key(key: SigningKey) -> Self {
        StoreKey { key }
    }

    pub fn verifying_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    pub fn answer(&self, prefix: &str, robot: &str, nonce: Nonce, reply: UploadReply) -> UploadAnswer {
        let signature = self.key.sign(&answer_statement(prefix, robot, &nonce, &reply)).to_bytes().to_vec();
        UploadAnswer { nonce, reply, signature }
    }

    pub fn sign_entry(&self, prefix: &str, e: &mut DatasetEntry) {
        e.signature = Vec::new();
        e.signature = self.key.sign(&entry_statement(prefix, e)).to_bytes().to_vec();
    }
}

/// A public key's short fingerprint (the first 16 hex digits of BLAKE3 over its 32 bytes): what
/// the store prints at start and a robot or an actor logs, so an operator can see both hold the
/// same pair.
pub fn fingerprint(key: &VerifyingKey) -> String {
    blake3::hash(key.as_bytes()).to_hex()[..16].to_string()
}

/// The store a robot or an actor trusts: its public key (`--store-key`, `[actors] trust_store`).
#[derive(Clone)]
pub struct TrustedStore {
    key: VerifyingKey,
}

/// How to make the store's pair, for the errors of a robot or an actor given none.
pub const MAKE_STORE_KEY: &str = "make the store's key pair with `expo keys generate --name store --out keys`, \
     give the store `--key keys/store.key` and this side `keys/store.pub`";

impl TrustedStore {
    pub fn read(path: &Path) -> Result<Self> {
        Ok(TrustedStore { key: policy::signing::read_verifying_key(path)? })
    }

    pub fn from_key(key: VerifyingKey) -> Self {
        TrustedStore { key }
    }

    pub fn fingerprint(&self) -> String {
        fingerprint(&self.key)
    }

    /// The reply, when `a` verifies under the store's key for this robot's request `nonce`.
    pub fn verify_answer<'a>(
        &self,
        prefix: &str,
        robot: &str,
        nonce: &Nonce,
        a: &'a UploadAnswer,
    ) -> std::result::Result<&'a UploadReply, String> {
        if &a.nonce != nonce {
            return Err("an answer to another request (its nonce is not ours)".into());
        }
        let sig = Signature::from_slice(&a.signature).map_err(|e| format!("a malformed signature: {e}"))?;
        self.key
            .verify_strict(&answer_statement(prefix, robot, nonce, &a.reply), &sig)
            .map_err(|_| "an answer not signed by the store's key".to_string())?;
        Ok(&a.reply)
    }

    /// Whether the entry was signed by the store's key under `prefix`.
    pub fn verify_entry(&self, prefix: &str, e: &DatasetEntry) -> std::result::Result<(), String> {
        let sig = Signature::from_slice(&e.signature).map_err(|e| format!("a malformed signature: {e}"))?;
        self.key
            .verify_strict(&entry_statement(prefix, e), &sig)
            .map_err(|_| format!("entry `{}` is not signed by the store's key", e.sequence))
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
            return Err(Error::Invalid(
                "no robot public key given (--robots FILE.pub, its stem the robot's name)".into(),
            ));
        }
        let mut keys = Vec::new();
        for f in files {
            let name =
                f.file_stem().and_then(|s| s.to_str()).filter(|s| wire::check_name(s).is_ok()).ok_or_else(|| {
                    Error::Invalid(format!(
                        "{}: the file's stem names the robot: 1 to 64 of [A-Za-z0-9-_.]",
                        f.display()
                    ))
                })?;
            let k = policy::signing::read_verifying_key(f)?;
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

    /// Checks that `m`'s robot has a key here and that it signed this offer of `m` (its nonce
    /// and expiry) for `prefix`; the reason otherwise (what the robot is told and logs).
    pub fn verify(
        &self,
        prefix: &str,
        m: &Manifest,
        nonce: &Nonce,
        expires_unix_ms: u64,
        signature: &[u8],
    ) -> std::result::Result<(), String> {
        let (_, key) = self
            .keys
            .iter()
            .find(|(n, _)| *n == m.provenance.robot)
            .ok_or_else(|| format!("robot `{}` has no trusted key here", m.provenance.robot))?;
        let sig = Signature::from_slice(signature).map_err(|e| format!("a malformed signature: {e}"))?;
        key.verify_strict(&offer_statement(prefix, m, nonce, expires_unix_ms), &sig)
            .map_err(|_| format!("the offer's signature does not verify under robot `{}`'s key", m.provenance.robot))
    }
}

/// Milliseconds since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// Bytes as lower-case hex digits (a chunk's digest is its file name in the store, a nonce its
/// line in `.staging/spent`).
pub fn hex(h: &[u8]) -> String {
    h.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` through a temporary file and a rename: readers see the whole file
/// or none.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_renamed(path, bytes, false)
}

#[cfg(test)]
mod tests;

/// `write_atomic` with the temporary file fsynced before the rename: after a power cut the file
/// is whole or absent (the folder's own fsync, `sync_dir`, keeps the rename).
pub fn write_durable(path: &Path, bytes: &[u8]) -> Result<()> {
    write_renamed(path, bytes, true)
}

fn write_renamed(path: &Path, bytes: &[u8], durable: bool) -> Result<()> {
    use std::io::Write as _;
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp).doing(|| format!("creating {}", tmp.display()))?;
    f.write_all(bytes)
        .and_then(|_| if durable { f.sync_all() } else { Ok(()) })
        .doing(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).doing(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Fsyncs a folder: the names in it (a rename, a new file) survive a power cut.
pub fn sync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir).and_then(|d| d.sync_all()).doing(|| format!("syncing the folder {}", dir.display()))
}
