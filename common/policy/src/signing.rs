//! Signed weights, end to end: the learner signs each weights message with an ed25519 key; a
//! receiver takes weights only when a key it trusts signed them, whatever routers and peers they
//! crossed (transport security alone trusts every hop).
//!
//! What is signed (`statement`): a tag naming the scheme, the key prefix the weights were
//! published under, the learner run, the version, the architecture, the checksum and the BLAKE3
//! digest of the safetensors bytes (which hold the tensors and their metadata). A message moved
//! to another prefix, relabelled with another run or version, or carrying other tensors no longer
//! verifies. Ordering (`Order`) is by (run, version), so a replay of an older message is refused
//! and a new learner run (a later start) is taken.
//!
//! Keys are PEM files: the secret key PKCS#8 (`expo keys generate` writes it owner-only), the
//! public key SubjectPublicKeyInfo, as OpenSSL writes and reads them.

use crate::weights::WireForm;
use crate::{NetConfig, PolicyWeights};
use ed25519_dalek::pkcs8::{DecodePrivateKey, DecodePublicKey, EncodePrivateKey, EncodePublicKey};
use ed25519_dalek::{Signature, Signer as _, SigningKey, VerifyingKey};
use imaging::{Error, Result};
use std::path::{Path, PathBuf};
use wire::{Message, WeightsRef};

/// The first bytes of every signed statement (the scheme and its version).
pub const STATEMENT_TAG: &[u8] = b"expo-weights-v1\0";

/// The bytes a weights signature covers.
pub fn statement(prefix: &str, run: u64, version: u64, net: &NetConfig, checksum: u64, digest: &[u8; 32]) -> Vec<u8> {
    let mut s = Vec::with_capacity(STATEMENT_TAG.len() + 8 + prefix.len() + 10 * 8 + 32);
    s.extend_from_slice(STATEMENT_TAG);
    s.extend_from_slice(&(prefix.len() as u64).to_le_bytes());
    s.extend_from_slice(prefix.as_bytes());
    for v in [run, version, net.input as u64, net.frames as u64]
        .into_iter()
        .chain(net.channels.iter().map(|&c| c as u64))
        .chain([net.hidden as u64, checksum])
    {
        s.extend_from_slice(&v.to_le_bytes());
    }
    s.extend_from_slice(digest);
    s
}

/// The digest of a weights payload.
pub fn digest(safetensors: &[u8]) -> [u8; 32] {
    *blake3::hash(safetensors).as_bytes()
}

/// Microseconds since the Unix epoch: a run id that a later start exceeds.
pub fn run_id_now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

fn key_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::invalid(&path.display().to_string(), msg.to_string())
}

/// Writes a new key pair, `DIR/NAME.key` (PKCS#8 PEM, owner-only) and `DIR/NAME.pub` (SPKI
/// PEM); refuses to overwrite either. Returns the two paths.
pub fn generate(dir: &Path, name: &str) -> Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let (secret, public) = (dir.join(format!("{name}.key")), dir.join(format!("{name}.pub")));
    for p in [&secret, &public] {
        if p.exists() {
            return Err(key_err(p, "exists already; not overwriting a key"));
        }
    }
    let mut seed = [0u8; 32];
    rand::RngCore::fill_bytes(&mut rand::rngs::OsRng, &mut seed);
    let key = SigningKey::from_bytes(&seed);
    let pem = key.to_pkcs8_pem(Default::default()).map_err(|e| key_err(&secret, e))?;
    write_private(&secret, pem.as_bytes())?;
    let pub_pem = key.verifying_key().to_public_key_pem(Default::default()).map_err(|e| key_err(&public, e))?;
    crate::weights::write_atomic(&public, pub_pem.as_bytes())?;
    Ok((secret, public))
}

/// Writes a new file only its owner can read (secret keys); an existing file is an error.
pub fn write_private(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    let mut f = o.open(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).and_then(|_| f.sync_all()).map_err(|e| Error::io(path, e))
}

/// Reads a secret key (PKCS#8 PEM).
pub fn read_signing_key(path: &Path) -> Result<SigningKey> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    SigningKey::from_pkcs8_pem(&text).map_err(|e| key_err(path, format!("not an ed25519 secret key (PKCS#8 PEM): {e}")))
}

/// Reads a public key (SubjectPublicKeyInfo PEM).
pub fn read_verifying_key(path: &Path) -> Result<VerifyingKey> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let key = VerifyingKey::from_public_key_pem(&text)
        .map_err(|e| key_err(path, format!("not an ed25519 public key (SPKI PEM): {e}")))?;
    if key.is_weak() {
        return Err(key_err(path, "a weak (small-order) public key"));
    }
    Ok(key)
}

/// Signs weights messages for one learner run under one prefix.
pub struct Signer {
    key: SigningKey,
    prefix: String,
    pub run: u64,
}

impl Signer {
    pub fn new(key: SigningKey, prefix: &str, run: u64) -> Self {
        Signer { key, prefix: prefix.to_string(), run }
    }

    pub fn read(path: &Path, prefix: &str, run: u64) -> Result<Self> {
        Ok(Self::new(read_signing_key(path)?, prefix, run))
    }

    pub fn verifying_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    /// The signature of weights whose safetensors bytes are `safetensors`.
    pub fn sign(&self, version: u64, net: &NetConfig, checksum: u64, safetensors: &[u8]) -> Vec<u8> {
        let s = statement(&self.prefix, self.run, version, net, checksum, &digest(safetensors));
        self.key.sign(&s).to_bytes().to_vec()
    }

    /// `w` as an encoded, signed weights message.
    pub fn message(&self, w: &PolicyWeights) -> Result<Vec<u8>> {
        self.message_as(w, WireForm::F32)
    }

    /// `w` as an encoded, signed weights message with its tensors in wire form `form` (what is
    /// signed is what the receiver loads).
    pub fn message_as(&self, w: &PolicyWeights, form: WireForm) -> Result<Vec<u8>> {
        let (received, safetensors) = w.encode_as(form)?;
        let w = received.as_ref().unwrap_or(w);
        let signature = self.sign(w.version, &w.net, w.checksum, &safetensors);
        let m = wire::Weights { run: self.run, version: w.version, checksum: w.checksum, safetensors, signature };
        wire::encode(&Message::Weights(m)).map_err(|e| Error::invalid("weights message", e.to_string()))
    }
}

/// An unsigned weights message (what a receiver that trusts keys refuses).
pub fn unsigned_message(w: &PolicyWeights, run: u64) -> Result<Vec<u8>> {
    unsigned_message_as(w, run, WireForm::F32)
}

/// An unsigned weights message with its tensors in wire form `form`.
pub fn unsigned_message_as(w: &PolicyWeights, run: u64, form: WireForm) -> Result<Vec<u8>> {
    let (received, safetensors) = w.encode_as(form)?;
    let w = received.as_ref().unwrap_or(w);
    let m = wire::Weights { run, version: w.version, checksum: w.checksum, safetensors, signature: vec![] };
    wire::encode(&Message::Weights(m)).map_err(|e| Error::invalid("weights message", e.to_string()))
}

/// Why a weights message was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Reject {
    /// No signature, and this receiver trusts keys.
    Unsigned,
    /// A signature no trusted key made (or over other bytes).
    Untrusted,
    /// Not newer than the weights this receiver runs (a replay, or an older run).
    Stale { run: u64, version: u64, current: (u64, u64) },
    /// The message or the weights in it are malformed.
    Invalid(String),
}

impl std::fmt::Display for Reject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reject::Unsigned => write!(f, "unsigned, and this node trusts only signed weights"),
            Reject::Untrusted => write!(f, "signed by no trusted key"),
            Reject::Stale { run, version, current } => write!(
                f,
                "run {run} version {version} is not newer than the running run {} version {}",
                current.0, current.1
            ),
            Reject::Invalid(m) => write!(f, "{m}"),
        }
    }
}

/// The public keys a receiver takes weights from.
pub struct Trust {
    keys: Vec<(String, VerifyingKey)>,
}

impl Trust {
    /// Reads each key file; an empty list is an error (use no `Trust` to accept anything).
    pub fn read(files: &[PathBuf]) -> Result<Self> {
        if files.is_empty() {
            return Err(Error::invalid("trust", "no public key given"));
        }
        let keys =
            files.iter().map(|f| read_verifying_key(f).map(|k| (f.display().to_string(), k))).collect::<Result<_>>()?;
        Ok(Trust { keys })
    }

    pub fn from_keys(keys: Vec<(String, VerifyingKey)>) -> Self {
        Trust { keys }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Checks that a trusted key signed `w` for `prefix`; returns that key's name (its file).
    /// The architecture comes from the safetensors header (read, not yet trusted: a wrong one
    /// fails the signature).
    pub fn verify(&self, prefix: &str, w: &WeightsRef) -> std::result::Result<&str, Reject> {
        if w.signature.is_empty() {
            return Err(Reject::Unsigned);
        }
        let sig = Signature::from_slice(w.signature).map_err(|_| Reject::Untrusted)?;
        let net = crate::weights::peek_net(w.safetensors).map_err(Reject::Invalid)?;
        let s = statement(prefix, w.run, w.version, &net, w.checksum, &digest(w.safetensors));
        self.keys
            .iter()
            .find(|(_, k)| k.verify_strict(&s, &sig).is_ok())
            .map(|(name, _)| name.as_str())
            .ok_or(Reject::Untrusted)
    }
}

/// The (run, version) of the weights running now; a message must be newer to be taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Order {
    pub run: u64,
    pub version: u64,
}

impl Order {
    pub fn check(self, run: u64, version: u64) -> std::result::Result<Order, Reject> {
        let next = Order { run, version };
        if next > self {
            Ok(next)
        } else {
            Err(Reject::Stale { run, version, current: (self.run, self.version) })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_keys_read_back_sign_and_verify_and_are_never_overwritten() {
        let d = std::env::temp_dir().join(format!("expo-keys-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let (secret, public) = generate(&d, "learner").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&secret).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "the secret key is owner-only");
        }
        let signer = Signer::read(&secret, "p", 1).unwrap();
        let trusted = read_verifying_key(&public).unwrap();
        assert_eq!(signer.verifying_key(), trusted);
        let text = std::fs::read_to_string(&public).unwrap();
        assert!(text.starts_with("-----BEGIN PUBLIC KEY-----"), "{text}");
        assert!(std::fs::read_to_string(&secret).unwrap().starts_with("-----BEGIN PRIVATE KEY-----"));
        let e = generate(&d, "learner").unwrap_err().to_string();
        assert!(e.contains("learner.key") && e.contains("exists"), "{e}");
        // A public key where a secret one is expected, and garbage: errors naming the file.
        let e = read_signing_key(&public).unwrap_err().to_string();
        assert!(e.contains("learner.pub") && e.contains("secret key"), "{e}");
        let junk = d.join("junk.pub");
        std::fs::write(&junk, "not a key").unwrap();
        let e = read_verifying_key(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.pub") && e.contains("public key"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn the_statement_names_every_field_it_covers() {
        let net = NetConfig::default();
        let base = statement("a", 1, 2, &net, 3, &[4; 32]);
        assert!(base.starts_with(STATEMENT_TAG));
        for other in [
            statement("b", 1, 2, &net, 3, &[4; 32]),
            statement("a", 9, 2, &net, 3, &[4; 32]),
            statement("a", 1, 9, &net, 3, &[4; 32]),
            statement("a", 1, 2, &NetConfig { hidden: 256, ..net.clone() }, 3, &[4; 32]),
            statement("a", 1, 2, &net, 9, &[4; 32]),
            statement("a", 1, 2, &net, 3, &[5; 32]),
        ] {
            assert_ne!(base, other);
        }
        // The prefix is length-prefixed: "ab" + run can't pose as "a" + another run.
        assert_ne!(statement("ab", 1, 2, &net, 3, &[4; 32]), statement("a", 1, 2, &net, 3, &[4; 32]));
    }
}
