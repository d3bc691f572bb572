//! The wire: every message between nodes, one `encode` and one `decode`. Call sites never name
//! the codec (bincode 2 with serde today), so it can change here alone.
//!
//! A message is a 12-byte header, `b"EXPO"`, protocol version (u16 LE), kind (u8), reserved
//! (u8), payload length (u32 LE), then the payload. `decode` checks all of it, the size limit of
//! the kind, and that the payload is consumed exactly (trailing bytes are an error), then the
//! contents (finite numbers, frame sizes). Nothing here panics on bad bytes.
//!
//! Messages by direction:
//! - actor to learner: [`TransitionBatch`] (each new frame once, never whole stacks);
//! - learner to everyone: [`Weights`];
//! - learner to actors: [`Credit`] (flow control: the steps of each actor it took in);
//! - any node to monitors: [`Metrics`] (what each node's carries, with how it is exported:
//!   [`metrics`]); camera node: [`CameraTelemetry`] and [`Preview`];
//! - camera node to the robot's software (visual odometry, recorders): [`ImageFrame`], every
//!   frame at full resolution with the exposure and gain that made it.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

pub mod metrics;

pub const MAGIC: [u8; 4] = *b"EXPO";
/// 2: flow-control credit became a message kind of its own (`Credit`); a node of version 1
/// would read it as an unknown kind and never be granted credit, so the header says so first.
/// 3: a camera's frames and telemetry say "no policy" as none rather than version 0
/// (`policy_version: Option<u64>`), which changes their encoding.
/// 4: a camera's frames and telemetry say whether the frame was taken for data collection (a
/// burst of brackets, `collecting`: its exposure is no controller's, unfit for VO); uploads to
/// the dataset store (`Upload`, `UploadReply`, `Dataset`) came with it.
/// 5: the dataset store has a key of its own. A robot's request carries a nonce and the store's
/// answer is signed over it (`UploadRequest`, `UploadAnswer`); an offer carries its own nonce
/// and expiry under the robot's signature and the frames' declared size; a commit may answer
/// `Pending` (the store assembles off the request path); a `DatasetEntry` carries its
/// manifest's digest and the store's signature.
pub const PROTOCOL_VERSION: u16 = 5;
const HEADER: usize = 12;

/// Largest payload per kind, bytes.
pub const MAX_TRANSITIONS: usize = 8 << 20;
pub const MAX_WEIGHTS: usize = 64 << 20;
pub const MAX_SMALL: usize = 64 << 10;
pub const MAX_PREVIEW: usize = 1 << 20;
/// A full frame: 64 MiB holds a 20-megapixel Mono16 image with room to spare.
pub const MAX_IMAGE: usize = 64 << 20;
/// An upload request or its reply: a chunk (`MAX_CHUNK`) or a manifest with room to spare.
pub const MAX_UPLOAD: usize = 4 << 20;
/// Bytes of one uploaded chunk at most.
pub const MAX_CHUNK: usize = 1 << 20;
/// Files in one uploaded sequence at most (frames and their index).
pub const MAX_FILES: usize = 100_000;

#[derive(Debug, PartialEq)]
pub enum WireError {
    Short(usize),
    Magic([u8; 4]),
    Version { got: u16, expected: u16 },
    Kind(u8),
    TooLarge { kind: &'static str, len: usize, limit: usize },
    Length { declared: usize, actual: usize },
    Payload { kind: &'static str, msg: String },
    Trailing { kind: &'static str, extra: usize },
    Invalid { kind: &'static str, field: String, msg: String },
}

// Written out (not thiserror): this crate depends on serde and bincode only.
impl std::fmt::Display for WireError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WireError::Short(n) => write!(f, "message of {n} bytes is shorter than the 12-byte header"),
            WireError::Magic(m) => write!(f, "bad magic {m:?} (not an expo message)"),
            WireError::Version { got, expected } => write!(f, "protocol version {got}, this build speaks {expected}"),
            WireError::Kind(k) => write!(f, "unknown message kind {k}"),
            WireError::TooLarge { kind, len, limit } => {
                write!(f, "{kind} payload of {len} bytes exceeds the limit of {limit}")
            }
            WireError::Length { declared, actual } => {
                write!(f, "header says {declared} payload bytes, the message has {actual}")
            }
            WireError::Payload { kind, msg } => write!(f, "{kind} payload: {msg}"),
            WireError::Trailing { kind, extra } => write!(f, "{kind} payload: {extra} trailing bytes"),
            WireError::Invalid { kind, field, msg } => write!(f, "{kind}: field `{field}`: {msg}"),
        }
    }
}

impl std::error::Error for WireError {}

/// Byte vectors (frames, weights) as one length and a copy, not element by element.
mod bytes {
    use serde::{de, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> de::Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E: de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E: de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
            fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
                while let Some(b) = seq.next_element()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// One step of one episode as an actor sends it. `step == 0` is the episode's first frame (its
/// action, reward and done are unused); every later step carries the transition into `frame`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub episode: u64,
    pub step: u32,
    /// The new frame, `side * side` values quantised to u8 (as the replay stores them).
    #[serde(with = "bytes")]
    pub frame: Vec<u8>,
    pub action: f32,
    pub reward: f32,
    pub done: bool,
    /// The policy version that chose `action` (0: random warm-up actions).
    pub policy_version: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub actor: String,
    /// Frame side in pixels.
    pub side: u16,
    pub steps: Vec<Step>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    /// The learner run that made them: its start, microseconds since the Unix epoch. Receivers
    /// order weights by (run, version): a new run is taken, an older run's message is not.
    pub run: u64,
    pub version: u64,
    /// The checksum inside the safetensors metadata, repeated so a receiver can drop a stale or
    /// duplicate broadcast without parsing it.
    pub checksum: u64,
    #[serde(with = "bytes")]
    pub safetensors: Vec<u8>,
    /// An ed25519 signature (64 bytes) over the statement `policy::signing` defines (prefix,
    /// run, version, architecture, checksum, BLAKE3 of `safetensors`); empty: unsigned.
    #[serde(with = "bytes")]
    pub signature: Vec<u8>,
}

impl Weights {
    /// The message as `decode_weights` reads it in place (for the checks receivers share).
    pub fn as_ref(&self) -> WeightsRef<'_> {
        WeightsRef {
            run: self.run,
            version: self.version,
            checksum: self.checksum,
            safetensors: &self.safetensors,
            signature: &self.signature,
        }
    }
}

/// Bytes in an ed25519 signature.
pub const SIGNATURE_LEN: usize = 64;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub node: String,
    pub role: String,
    /// Named figures (steps/s, returns, versions, drops...).
    pub values: BTreeMap<String, f64>,
}

/// Flow control, learner to actors: how many steps of each actor this learner run has taken
/// in. The run id tells an actor that the learner restarted (its counts start again).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Credit {
    pub learner: String,
    /// The learner run's id (microseconds since the epoch at its start; `Weights::run` too).
    pub run: u64,
    /// Steps taken in, by actor name.
    pub received: BTreeMap<String, u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraTelemetry {
    pub node: String,
    pub frame: u64,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub mean_intensity: f64,
    pub under_fraction: f64,
    pub over_fraction: f64,
    pub latency_ms: f64,
    /// The policy that chose the next setting; none while none steers (Built-in, a classical
    /// controller, the weights topic before valid weights came, a bracket capture).
    pub policy_version: Option<u64>,
    /// The frame was taken for data collection (a burst of brackets for the learner): its
    /// exposure is the bracket's, not the controller's.
    pub collecting: bool,
}

/// A downscaled 8-bit grey frame from a camera node, for people watching.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preview {
    pub node: String,
    pub frame: u64,
    pub width: u16,
    pub height: u16,
    /// Row-major, `width * height` values.
    #[serde(with = "bytes")]
    pub pixels: Vec<u8>,
}

/// Where a frame's exposure time and gain come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FrameMeta {
    /// The camera's chunk data for this very frame (`ChunkExposureTime`, `ChunkGain`).
    Chunk,
    /// The command that applied to this frame, by the node's count of the measured
    /// command-to-frame latency (the camera sends no chunk data).
    Commanded,
}

/// One camera frame at full resolution, as acquired.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageFrame {
    pub node: String,
    /// The frame counter, extended to 64 bits (GigE Vision 1.x counts 16-bit and wraps), and
    /// kept rising across camera reconnects. Gaps are frames this stream does not carry.
    pub frame: u64,
    /// The camera's timestamp, nanoseconds on its own clock (0: the camera gives none).
    pub camera_stamp_ns: u64,
    /// When the host had the frame, nanoseconds since the Unix epoch.
    pub host_stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    /// 8 (Mono8) or 16 (Mono16, little-endian).
    pub bits: u8,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub meta: FrameMeta,
    /// The policy version that set the exposure of the next frames (none: no policy steers).
    pub policy_version: Option<u64>,
    /// The frame was taken for data collection (a burst of brackets for the learner, the
    /// controller paused): its exposure is the bracket's, so a VO consumer should skip it.
    pub collecting: bool,
    /// Row-major, `width * height * bits / 8` bytes.
    #[serde(with = "bytes")]
    pub pixels: Vec<u8>,
}

/// Pixels of a grey frame held as 16-bit values (8-bit ones scaled by 257), as an
/// `ImageFrame` carries them: 8 bits back to one byte each, 16 bits little-endian.
pub fn mono_pixels(values: &[u16], bits: u8) -> Vec<u8> {
    if bits == 8 {
        values.iter().map(|&v| (v / 257) as u8).collect()
    } else {
        let mut b = Vec::with_capacity(values.len() * 2);
        for v in values {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }
}

/// The inverse of `mono_pixels`: a frame's bytes as 16-bit values (8-bit ones scaled by 257).
pub fn mono_values(pixels: &[u8], bits: u8) -> Vec<u16> {
    if bits == 8 {
        pixels.iter().map(|&v| v as u16 * 257).collect()
    } else {
        pixels.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
    }
}

/// A chunk's address: the BLAKE3 digest of its bytes.
pub type Hash = [u8; 32];

/// One file of an uploaded sequence: its path inside the sequence (`cam0.txt`,
/// `cam0/00000012.png`), its size, and its chunks in order (each `MAX_CHUNK` bytes but the last).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestFile {
    pub path: String,
    pub size: u64,
    pub chunks: Vec<Hash>,
}

/// Where a collected sequence came from, as the robot knows it: one struct for the manifest it
/// signs (`Manifest::provenance`) and the provenance file it writes beside the frames
/// (`collect::pack::Collected`, whose JSON has these fields in line).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The robot (its camera node's name), whose key must have signed the offer.
    pub robot: String,
    /// The sequence's name, unique per robot (the store names its folder by it).
    pub sequence: String,
    /// When the burst started, milliseconds since the Unix epoch.
    pub collected_unix_ms: u64,
    /// The policy steering the camera when the burst began (none: no policy steered).
    pub policy_version: Option<u64>,
    /// The scene's range: the lowest and highest mean intensity (0..1) of the frames the
    /// controller saw during the burst's brackets at their reference exposure.
    pub brightness: [f64; 2],
    /// Full brackets in it.
    pub brackets: u32,
}

/// What a robot collected, as it offers it to a dataset store: the files of one sequence in the
/// paper's layout and where they came from. The robot signs its encoding (`Upload::Offer`).
/// The provenance encodes as its fields in line (bincode frames no nested struct): the bytes of
/// protocol version 5, when they were this struct's own fields, so signatures made then verify.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub provenance: Provenance,
    /// The frames' size and bit depth as the camera gave them: every image of the sequence
    /// must declare exactly these in its PNG header (checked before anything decodes it).
    pub width: u32,
    pub height: u32,
    pub bits: u8,
    /// The chunk size its files were cut at.
    pub chunk_size: u32,
    pub files: Vec<ManifestFile>,
}

impl Manifest {
    /// The distinct chunks, in first-use order.
    pub fn chunks(&self) -> Vec<Hash> {
        let mut seen = std::collections::HashSet::new();
        self.files.iter().flat_map(|f| f.chunks.iter().copied()).filter(|h| seen.insert(*h)).collect()
    }

    /// The size of chunk `i` of `file`.
    pub fn chunk_len(&self, file: &ManifestFile, i: usize) -> u64 {
        let cs = self.chunk_size as u64;
        file.size.saturating_sub(i as u64 * cs).min(cs)
    }

    /// Bytes in all files.
    pub fn bytes(&self) -> u64 {
        self.files.iter().map(|f| f.size).sum()
    }

    /// The bytes a robot signs: the manifest's own encoding (bincode, as on the wire).
    pub fn encoded(&self) -> Vec<u8> {
        bincode::serde::encode_to_vec(self, config()).unwrap_or_default()
    }

    /// A manifest read back from its encoding (the store keeps it as `manifest.bin` beside the
    /// sequence; an actor fetches it and checks it against the entry's digest), checked as an
    /// offer's is.
    pub fn decode(bytes: &[u8]) -> Result<Manifest, WireError> {
        let name = "manifest";
        if bytes.len() > MAX_UPLOAD {
            return Err(WireError::TooLarge { kind: name, len: bytes.len(), limit: MAX_UPLOAD });
        }
        let m: Manifest = body(bytes, name)?;
        check_manifest(name, &m)?;
        Ok(m)
    }
}

/// 16 random bytes, used once: a request's (the store's answer names it) or an offer's.
pub type Nonce = [u8; 16];

/// The largest frame side a manifest may declare.
pub const MAX_SIDE: u32 = 16_384;

/// A robot's upload to a dataset store, one request per message (a query with this payload on
/// `keys::upload`); the store answers each with an `UploadReply`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Upload {
    /// A sequence offered, signed (ed25519 over `collect`'s statement of the manifest, the
    /// offer's nonce and its expiry): the store keeps it open until `expires_unix_ms` at most,
    /// and never takes the same nonce twice.
    Offer {
        manifest: Manifest,
        nonce: Nonce,
        expires_unix_ms: u64,
        #[serde(with = "bytes")]
        signature: Vec<u8>,
    },
    /// One chunk of an offered sequence.
    Chunk {
        robot: String,
        sequence: String,
        hash: Hash,
        #[serde(with = "bytes")]
        bytes: Vec<u8>,
    },
    /// Every chunk sent: assemble, check and keep the sequence. Asked again while the store
    /// answers `Pending`.
    Commit { robot: String, sequence: String },
}

/// One request of a robot (the payload of a query on `keys::upload`): the upload and a fresh
/// nonce, which the store's signed answer names, so an answer counts only for this request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UploadRequest {
    pub nonce: Nonce,
    pub upload: Upload,
}

impl Upload {
    /// The robot the request is from (as it says).
    pub fn robot(&self) -> &str {
        match self {
            Upload::Offer { manifest, .. } => &manifest.provenance.robot,
            Upload::Chunk { robot, .. } | Upload::Commit { robot, .. } => robot,
        }
    }
}

/// A dataset store's answer to one `Upload`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum UploadReply {
    /// The offer is taken: the chunks the store still lacks (none: send the commit).
    Need { missing: Vec<Hash> },
    /// The chunk is kept.
    Stored { hash: Hash },
    /// The sequence is in the dataset (now, or already: a second commit changes nothing);
    /// its files and folder are on the store's disk (fsynced) when this is sent.
    Done { sequence: String, frames: u32 },
    /// The commit is taken and under way (assembly and checks run off the request path): ask
    /// again.
    Pending { sequence: String },
    /// Refused, with the reason the robot logs; `retry`: the same request may pass later (the
    /// store was busy, the offer was forgotten), else the robot gives the sequence up.
    Refused { reason: String, retry: bool },
}

/// A store's answer to one `UploadRequest`: the reply, the request's nonce, and the store's
/// signature over both (ed25519 over `collect`'s statement: the prefix, the robot, the nonce and
/// the reply's encoding). A robot takes an answer only when it verifies under the store key it
/// was given and names its own request's nonce.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UploadAnswer {
    pub nonce: Nonce,
    pub reply: UploadReply,
    #[serde(with = "bytes")]
    pub signature: Vec<u8>,
}

impl UploadReply {
    /// The bytes a store signs of its reply (bincode, as on the wire).
    pub fn encoded(&self) -> Vec<u8> {
        bincode::serde::encode_to_vec(self, config()).unwrap_or_default()
    }
}

/// A sequence a dataset store took in: announced on `keys::dataset_new`, and the store's list
/// (`keys::dataset_list`) answers with one per sequence. Signed by the store (`signature`, over
/// the entry's encoding with the signature empty); `manifest` is the digest of the sequence's
/// manifest, which names every file's chunks: an actor checks each file it fetches against it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetEntry {
    /// The store's node name, and the sequence's folder name under its directory.
    pub store: String,
    pub sequence: String,
    /// The folder on the store's host, for actors that share its filesystem.
    pub path: String,
    pub robot: String,
    pub collected_unix_ms: u64,
    pub stored_unix_ms: u64,
    pub policy_version: Option<u64>,
    pub brightness: [f64; 2],
    pub brackets: u32,
    pub frames: u32,
    pub bytes: u64,
    pub manifest: Hash,
    #[serde(with = "bytes")]
    pub signature: Vec<u8>,
}

impl DatasetEntry {
    /// The bytes a store signs: the entry's encoding with its signature left empty.
    pub fn signed_bytes(&self) -> Vec<u8> {
        let unsigned = DatasetEntry { signature: Vec::new(), ..self.clone() };
        bincode::serde::encode_to_vec(&unsigned, config()).unwrap_or_default()
    }
}

/// Whether `p` is a relative path of plain chunks of `[A-Za-z0-9-_.]`, none starting with a
/// dot (so no `.`, `..` or hidden name), at most 4 deep: what an uploaded sequence may name.
pub fn safe_relative_path(p: &str) -> bool {
    let parts: Vec<&str> = p.split('/').collect();
    p.len() <= 200
        && parts.len() <= 4
        && parts.iter().all(|c| {
            !c.is_empty() && !c.starts_with('.') && c.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        })
}

fn check_manifest(name: &'static str, f: &Manifest) -> Result<(), WireError> {
    let bad = |field: &str, msg: String| WireError::Invalid { kind: name, field: field.into(), msg };
    name_ok(name, "robot", &f.provenance.robot)?;
    name_ok(name, "sequence", &f.provenance.sequence)?;
    for (k, v) in f.provenance.brightness.iter().enumerate() {
        finite(name, &format!("brightness[{k}]"), *v)?;
    }
    if f.width == 0 || f.height == 0 || f.width > MAX_SIDE || f.height > MAX_SIDE {
        return Err(bad("width", format!("{}x{}: each side 1 to {MAX_SIDE}", f.width, f.height)));
    }
    if f.bits != 8 && f.bits != 16 {
        return Err(bad("bits", format!("{}: 8 or 16", f.bits)));
    }
    if f.chunk_size == 0 || f.chunk_size as usize > MAX_CHUNK {
        return Err(bad("chunk_size", format!("{}: 1 to {MAX_CHUNK}", f.chunk_size)));
    }
    if f.files.is_empty() || f.files.len() > MAX_FILES {
        return Err(bad("files", format!("{} files: 1 to {MAX_FILES}", f.files.len())));
    }
    let mut paths = std::collections::HashSet::new();
    for (i, file) in f.files.iter().enumerate() {
        if !safe_relative_path(&file.path) {
            return Err(bad(&format!("files[{i}].path"), format!("`{}` is no plain relative path", file.path)));
        }
        if !paths.insert(file.path.as_str()) {
            return Err(bad(&format!("files[{i}].path"), format!("`{}` twice", file.path)));
        }
        let want = file.size.div_ceil(f.chunk_size as u64);
        if file.chunks.len() as u64 != want {
            return Err(bad(
                &format!("files[{i}].chunks"),
                format!("{} chunks for {} bytes at {} per chunk", file.chunks.len(), file.size, f.chunk_size),
            ));
        }
    }
    Ok(())
}

fn check_upload(name: &'static str, m: &Upload) -> Result<(), WireError> {
    let bad = |field: &str, msg: String| WireError::Invalid { kind: name, field: field.into(), msg };
    match m {
        Upload::Offer { manifest: f, signature, .. } => {
            check_manifest(name, f)?;
            if signature.len() != SIGNATURE_LEN {
                return Err(bad("signature", format!("{} bytes, expected {SIGNATURE_LEN}", signature.len())));
            }
        }
        Upload::Chunk { robot, sequence, bytes, .. } => {
            name_ok(name, "robot", robot)?;
            name_ok(name, "sequence", sequence)?;
            if bytes.is_empty() || bytes.len() > MAX_CHUNK {
                return Err(bad("bytes", format!("{} bytes: 1 to {MAX_CHUNK}", bytes.len())));
            }
        }
        Upload::Commit { robot, sequence } => {
            name_ok(name, "robot", robot)?;
            name_ok(name, "sequence", sequence)?;
        }
    }
    Ok(())
}

#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    Transitions(TransitionBatch),
    Weights(Weights),
    Metrics(Metrics),
    CameraTelemetry(CameraTelemetry),
    Preview(Preview),
    Image(ImageFrame),
    Credit(Credit),
    Upload(UploadRequest),
    UploadReply(UploadAnswer),
    Dataset(DatasetEntry),
}

/// The one table of message kinds: the tag on the wire, a name for errors, the payload limit.
/// Adding a message is a variant here, one in `Message`, and the arms the compiler then asks for
/// (every match on kinds is exhaustive; an unknown tag is `WireError::Kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Transitions = 1,
    Weights = 2,
    Metrics = 3,
    CameraTelemetry = 4,
    Preview = 5,
    Image = 6,
    Credit = 7,
    Upload = 8,
    UploadReply = 9,
    Dataset = 10,
}

impl Kind {
    pub const ALL: [Kind; 10] = [
        Kind::Transitions,
        Kind::Weights,
        Kind::Metrics,
        Kind::CameraTelemetry,
        Kind::Preview,
        Kind::Image,
        Kind::Credit,
        Kind::Upload,
        Kind::UploadReply,
        Kind::Dataset,
    ];

    pub fn from_tag(tag: u8) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| *k as u8 == tag)
    }

    pub fn name(self) -> &'static str {
        match self {
            Kind::Transitions => "transitions",
            Kind::Weights => "weights",
            Kind::Metrics => "metrics",
            Kind::CameraTelemetry => "camera telemetry",
            Kind::Preview => "preview",
            Kind::Image => "image",
            Kind::Credit => "credit",
            Kind::Upload => "upload",
            Kind::UploadReply => "upload reply",
            Kind::Dataset => "dataset",
        }
    }

    /// Largest payload, bytes.
    pub fn limit(self) -> usize {
        match self {
            Kind::Transitions => MAX_TRANSITIONS,
            Kind::Weights => MAX_WEIGHTS,
            Kind::Metrics | Kind::CameraTelemetry | Kind::Credit => MAX_SMALL,
            Kind::Preview => MAX_PREVIEW,
            Kind::Image => MAX_IMAGE,
            Kind::Upload | Kind::UploadReply => MAX_UPLOAD,
            Kind::Dataset => MAX_SMALL,
        }
    }
}

impl Message {
    pub fn kind(&self) -> Kind {
        match self {
            Message::Transitions(_) => Kind::Transitions,
            Message::Weights(_) => Kind::Weights,
            Message::Metrics(_) => Kind::Metrics,
            Message::CameraTelemetry(_) => Kind::CameraTelemetry,
            Message::Preview(_) => Kind::Preview,
            Message::Image(_) => Kind::Image,
            Message::Credit(_) => Kind::Credit,
            Message::Upload(_) => Kind::Upload,
            Message::UploadReply(_) => Kind::UploadReply,
            Message::Dataset(_) => Kind::Dataset,
        }
    }
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_little_endian().with_limit::<{ 64 << 20 }>()
}

/// Encodes a message; fails only when it is larger than its kind allows.
pub fn encode(msg: &Message) -> Result<Vec<u8>, WireError> {
    let kind = msg.kind();
    let name = kind.name();
    let payload = match msg {
        Message::Transitions(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Weights(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Metrics(m) => bincode::serde::encode_to_vec(m, config()),
        Message::CameraTelemetry(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Preview(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Image(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Credit(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Upload(m) => bincode::serde::encode_to_vec(m, config()),
        Message::UploadReply(m) => bincode::serde::encode_to_vec(m, config()),
        Message::Dataset(m) => bincode::serde::encode_to_vec(m, config()),
    }
    .map_err(|e| WireError::Payload { kind: name, msg: e.to_string() })?;
    let max = kind.limit();
    if payload.len() > max {
        return Err(WireError::TooLarge { kind: name, len: payload.len(), limit: max });
    }
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(kind as u8);
    out.push(0);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&payload);
    Ok(out)
}

fn body<T: serde::de::DeserializeOwned>(payload: &[u8], kind: &'static str) -> Result<T, WireError> {
    let (v, used) = bincode::serde::decode_from_slice::<T, _>(payload, config())
        .map_err(|e| WireError::Payload { kind, msg: e.to_string() })?;
    if used != payload.len() {
        return Err(WireError::Trailing { kind, extra: payload.len() - used });
    }
    Ok(v)
}

fn finite(kind: &'static str, field: &str, v: f64) -> Result<(), WireError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(WireError::Invalid { kind, field: field.into(), msg: format!("{v} is not finite") })
    }
}

fn name_ok(kind: &'static str, field: &str, s: &str) -> Result<(), WireError> {
    // No leading dot: a name becomes a key chunk and, on a store or an actor, a folder's name
    // (`.` and `..` would be the folder itself or its parent; a hidden name is the store's own).
    if s.is_empty()
        || s.len() > 64
        || s.starts_with('.')
        || !s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        return Err(WireError::Invalid {
            kind,
            field: field.into(),
            msg: format!("`{s}`: 1 to 64 of [A-Za-z0-9-_.], not starting with a dot"),
        });
    }
    Ok(())
}

/// Checks the header; returns the kind, its name and the payload.
fn header(bytes: &[u8]) -> Result<(Kind, &'static str, &[u8]), WireError> {
    if bytes.len() < HEADER {
        return Err(WireError::Short(bytes.len()));
    }
    let magic: [u8; 4] = bytes[..4].try_into().expect("4 bytes");
    if magic != MAGIC {
        return Err(WireError::Magic(magic));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != PROTOCOL_VERSION {
        return Err(WireError::Version { got: version, expected: PROTOCOL_VERSION });
    }
    let kind = Kind::from_tag(bytes[6]).ok_or(WireError::Kind(bytes[6]))?;
    let (name, max) = (kind.name(), kind.limit());
    let declared = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
    if declared > max {
        return Err(WireError::TooLarge { kind: name, len: declared, limit: max });
    }
    let payload = &bytes[HEADER..];
    if payload.len() != declared {
        return Err(WireError::Length { declared, actual: payload.len() });
    }
    Ok((kind, name, payload))
}

/// A weights message read in place: the safetensors bytes borrow from the message (a full
/// actor is ~7.6 MB; receivers validate it straight from the network buffer).
#[derive(Debug, PartialEq, Deserialize)]
pub struct WeightsRef<'a> {
    pub run: u64,
    pub version: u64,
    pub checksum: u64,
    #[serde(borrow)]
    pub safetensors: &'a [u8],
    #[serde(borrow)]
    pub signature: &'a [u8],
}

fn signature_ok(kind: &'static str, signature: &[u8]) -> Result<(), WireError> {
    if !signature.is_empty() && signature.len() != SIGNATURE_LEN {
        return Err(WireError::Invalid {
            kind,
            field: "signature".into(),
            msg: format!("{} bytes, expected none or {SIGNATURE_LEN}", signature.len()),
        });
    }
    Ok(())
}

/// Decodes a weights message without copying its payload; other kinds are an error.
pub fn decode_weights(bytes: &[u8]) -> Result<WeightsRef<'_>, WireError> {
    let (kind, name, payload) = header(bytes)?;
    if kind != Kind::Weights {
        return Err(WireError::Invalid { kind: name, field: "kind".into(), msg: "expected weights".into() });
    }
    let (v, used): (WeightsRef, usize) = bincode::serde::borrow_decode_from_slice(payload, config())
        .map_err(|e| WireError::Payload { kind: name, msg: e.to_string() })?;
    if used != payload.len() {
        return Err(WireError::Trailing { kind: name, extra: payload.len() - used });
    }
    signature_ok(name, v.signature)?;
    Ok(v)
}

fn check_image(name: &'static str, m: &ImageFrame) -> Result<(), WireError> {
    name_ok(name, "node", &m.node)?;
    if m.bits != 8 && m.bits != 16 {
        return Err(WireError::Invalid { kind: name, field: "bits".into(), msg: format!("{}: 8 or 16", m.bits) });
    }
    if m.width == 0 || m.height == 0 {
        return Err(WireError::Invalid {
            kind: name,
            field: "width".into(),
            msg: format!("{}x{}: an empty frame", m.width, m.height),
        });
    }
    // In u128: two u32 sides and a depth cannot overflow it.
    let want = m.width as u128 * m.height as u128 * (m.bits as u128 / 8);
    if m.pixels.len() as u128 != want {
        return Err(WireError::Invalid {
            kind: name,
            field: "pixels".into(),
            msg: format!("{} bytes for {}x{} at {} bits", m.pixels.len(), m.width, m.height, m.bits),
        });
    }
    finite(name, "exposure_us", m.exposure_us)?;
    finite(name, "gain_db", m.gain_db)?;
    if m.exposure_us < 0.0 {
        return Err(WireError::Invalid {
            kind: name,
            field: "exposure_us".into(),
            msg: format!("{} < 0", m.exposure_us),
        });
    }
    Ok(())
}

/// Decodes and validates one message.
pub fn decode(bytes: &[u8]) -> Result<Message, WireError> {
    let (kind, name, payload) = header(bytes)?;
    match kind {
        Kind::Transitions => {
            let m: TransitionBatch = body(payload, name)?;
            name_ok(name, "actor", &m.actor)?;
            let want = m.side as usize * m.side as usize;
            for (i, s) in m.steps.iter().enumerate() {
                if s.frame.len() != want {
                    return Err(WireError::Invalid {
                        kind: name,
                        field: format!("steps[{i}].frame"),
                        msg: format!("{} values for a {}x{} frame", s.frame.len(), m.side, m.side),
                    });
                }
                finite(name, &format!("steps[{i}].action"), s.action as f64)?;
                finite(name, &format!("steps[{i}].reward"), s.reward as f64)?;
                if !(-1.0..=1.0).contains(&s.action) {
                    return Err(WireError::Invalid {
                        kind: name,
                        field: format!("steps[{i}].action"),
                        msg: format!("{} outside [-1, 1]", s.action),
                    });
                }
            }
            Ok(Message::Transitions(m))
        }
        Kind::Weights => {
            let m: Weights = body(payload, name)?;
            signature_ok(name, &m.signature)?;
            Ok(Message::Weights(m))
        }
        Kind::Metrics => {
            let m: Metrics = body(payload, name)?;
            name_ok(name, "node", &m.node)?;
            for (k, v) in &m.values {
                finite(name, &format!("values.{k}"), *v)?;
            }
            Ok(Message::Metrics(m))
        }
        Kind::Credit => {
            let m: Credit = body(payload, name)?;
            name_ok(name, "learner", &m.learner)?;
            for actor in m.received.keys() {
                name_ok(name, "received", actor)?;
            }
            Ok(Message::Credit(m))
        }
        Kind::Preview => {
            let m: Preview = body(payload, name)?;
            name_ok(name, "node", &m.node)?;
            if m.pixels.len() != m.width as usize * m.height as usize {
                return Err(WireError::Invalid {
                    kind: name,
                    field: "pixels".into(),
                    msg: format!("{} values for {}x{}", m.pixels.len(), m.width, m.height),
                });
            }
            Ok(Message::Preview(m))
        }
        Kind::Image => {
            let m: ImageFrame = body(payload, name)?;
            check_image(name, &m)?;
            Ok(Message::Image(m))
        }
        Kind::Upload => {
            let m: UploadRequest = body(payload, name)?;
            check_upload(name, &m.upload)?;
            Ok(Message::Upload(m))
        }
        Kind::UploadReply => {
            let m: UploadAnswer = body(payload, name)?;
            if m.signature.len() != SIGNATURE_LEN {
                return Err(WireError::Invalid {
                    kind: name,
                    field: "signature".into(),
                    msg: format!("{} bytes, expected {SIGNATURE_LEN}", m.signature.len()),
                });
            }
            if let UploadReply::Pending { sequence } | UploadReply::Done { sequence, .. } = &m.reply {
                name_ok(name, "sequence", sequence)?;
            }
            if let UploadReply::Refused { reason, .. } = &m.reply {
                if reason.len() > 4096 {
                    return Err(WireError::Invalid {
                        kind: name,
                        field: "reason".into(),
                        msg: "over 4096 bytes".into(),
                    });
                }
            }
            Ok(Message::UploadReply(m))
        }
        Kind::Dataset => {
            let m: DatasetEntry = body(payload, name)?;
            name_ok(name, "sequence", &m.sequence)?;
            name_ok(name, "robot", &m.robot)?;
            name_ok(name, "store", &m.store)?;
            for (f, v) in [("brightness[0]", m.brightness[0]), ("brightness[1]", m.brightness[1])] {
                finite(name, f, v)?;
            }
            if m.signature.len() != SIGNATURE_LEN {
                return Err(WireError::Invalid {
                    kind: name,
                    field: "signature".into(),
                    msg: format!("{} bytes, expected {SIGNATURE_LEN}", m.signature.len()),
                });
            }
            Ok(Message::Dataset(m))
        }
        Kind::CameraTelemetry => {
            let m: CameraTelemetry = body(payload, name)?;
            name_ok(name, "node", &m.node)?;
            for (f, v) in [
                ("exposure_us", m.exposure_us),
                ("gain_db", m.gain_db),
                ("mean_intensity", m.mean_intensity),
                ("latency_ms", m.latency_ms),
                ("under_fraction", m.under_fraction),
                ("over_fraction", m.over_fraction),
            ] {
                finite(name, f, v)?;
            }
            for (f, v) in [("under_fraction", m.under_fraction), ("over_fraction", m.over_fraction)] {
                if !(0.0..=1.0).contains(&v) {
                    return Err(WireError::Invalid { kind: name, field: f.into(), msg: format!("{v} outside [0, 1]") });
                }
            }
            Ok(Message::CameraTelemetry(m))
        }
    }
}

/// Key expressions, all under one prefix (default `expo`; one prefix per training run lets
/// several runs share a network):
///
/// | key | what | who puts |
/// |---|---|---|
/// | `<prefix>/transitions/<actor>` | `TransitionBatch` | each actor |
/// | `<prefix>/policy/weights` | `Weights` (put, and a queryable for the latest) | the learner |
/// | `<prefix>/metrics/<node>` | `Metrics`, about once a second | every node |
/// | `<prefix>/telemetry/<node>` | `CameraTelemetry`, every frame | camera nodes |
/// | `<prefix>/preview/<node>` | `Preview`, every N frames (`--preview-every`) | camera nodes |
/// | `<prefix>/image/<node>` | `ImageFrame`, every N frames (`--publish-every`) | camera nodes |
/// | `<prefix>/credit` | `Credit`: steps received per actor, and the learner's run id | the learner |
/// | `<prefix>/alive/<node>` | liveliness token | every node |
/// | `<prefix>/dataset/upload/<robot>` | `Upload` queries, `UploadReply` answers | robots ask, the store answers |
/// | `<prefix>/dataset/new/<sequence>` | `DatasetEntry`, once per sequence taken in | the dataset store |
/// | `<prefix>/dataset/list` | a query: one `DatasetEntry` per sequence | the store answers |
/// | `<prefix>/dataset/file/<sequence>/<path>` | a query: the file's bytes | the store answers |
pub mod keys {
    pub const DEFAULT_PREFIX: &str = "expo";

    /// A prefix is one or more `/`-separated chunks of `[A-Za-z0-9-_.]`, no wildcards.
    pub fn check_prefix(prefix: &str) -> Result<(), String> {
        let ok = !prefix.is_empty()
            && prefix
                .split('/')
                .all(|c| !c.is_empty() && c.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)));
        if ok {
            Ok(())
        } else {
            Err(format!("key prefix `{prefix}`: chunks of [A-Za-z0-9-_.] separated by single `/`"))
        }
    }
    pub fn transitions(prefix: &str, actor: &str) -> String {
        format!("{prefix}/transitions/{actor}")
    }
    pub fn all_transitions(prefix: &str) -> String {
        format!("{prefix}/transitions/*")
    }
    pub fn weights(prefix: &str) -> String {
        format!("{prefix}/policy/weights")
    }
    /// Where the learner serves its last weights messages to pull a piece at a time (robots
    /// on slow links; `bus::chunks`).
    pub fn weights_pieces(prefix: &str) -> String {
        format!("{prefix}/policy/pieces")
    }
    pub fn metrics(prefix: &str, node: &str) -> String {
        format!("{prefix}/metrics/{node}")
    }
    pub fn all_metrics(prefix: &str) -> String {
        format!("{prefix}/metrics/*")
    }
    pub fn telemetry(prefix: &str, node: &str) -> String {
        format!("{prefix}/telemetry/{node}")
    }
    pub fn preview(prefix: &str, node: &str) -> String {
        format!("{prefix}/preview/{node}")
    }
    pub fn image(prefix: &str, node: &str) -> String {
        format!("{prefix}/image/{node}")
    }
    pub fn alive(prefix: &str, node: &str) -> String {
        format!("{prefix}/alive/{node}")
    }
    /// Flow control: how many steps of each actor the learner has taken in.
    pub fn credit(prefix: &str) -> String {
        format!("{prefix}/credit")
    }
    /// A robot's uploads to the dataset store (queries with an `Upload` payload).
    pub fn upload(prefix: &str, robot: &str) -> String {
        format!("{prefix}/dataset/upload/{robot}")
    }
    pub fn all_uploads(prefix: &str) -> String {
        format!("{prefix}/dataset/upload/*")
    }
    /// A sequence the store took in (`DatasetEntry`).
    pub fn dataset_new(prefix: &str, sequence: &str) -> String {
        format!("{prefix}/dataset/new/{sequence}")
    }
    pub fn all_dataset_new(prefix: &str) -> String {
        format!("{prefix}/dataset/new/*")
    }
    /// The store's list: a query answered with one `DatasetEntry` per sequence.
    pub fn dataset_list(prefix: &str) -> String {
        format!("{prefix}/dataset/list")
    }
    /// One file of a stored sequence (a query answered with its bytes): how actors on other
    /// hosts fetch what the store took in.
    pub fn dataset_file(prefix: &str, sequence: &str, path: &str) -> String {
        format!("{prefix}/dataset/file/{sequence}/{path}")
    }
    pub fn all_dataset_files(prefix: &str) -> String {
        format!("{prefix}/dataset/file/**")
    }
    pub fn all_alive(prefix: &str) -> String {
        format!("{prefix}/alive/*")
    }
    /// The last chunk of a key (the node name in `.../metrics/<node>`).
    pub fn last(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or(key)
    }
}

/// Whether `s` can name a node (and so be a key chunk and a folder): 1 to 64 of
/// `[A-Za-z0-9-_.]`, not starting with a dot.
pub fn check_name(s: &str) -> Result<(), String> {
    name_ok("node", "name", s).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn batch() -> Message {
        Message::Transitions(TransitionBatch {
            actor: "actor-0".into(),
            side: 4,
            steps: vec![
                Step {
                    episode: 3,
                    step: 0,
                    frame: vec![7; 16],
                    action: 0.0,
                    reward: 0.0,
                    done: false,
                    policy_version: 0,
                },
                Step {
                    episode: 3,
                    step: 1,
                    frame: vec![9; 16],
                    action: -0.5,
                    reward: 0.25,
                    done: true,
                    policy_version: 12,
                },
            ],
        })
    }

    #[test]
    fn every_kind_round_trips() {
        let msgs = [
            batch(),
            Message::Weights(Weights {
                run: 9,
                version: 5,
                checksum: 77,
                safetensors: vec![1, 2, 3],
                signature: vec![4; 64],
            }),
            Message::Metrics(Metrics {
                node: "learner".into(),
                role: "learner".into(),
                values: [("updates".to_string(), 10.0)].into(),
            }),
            Message::CameraTelemetry(CameraTelemetry {
                node: "cam".into(),
                frame: 1,
                exposure_us: 5000.0,
                gain_db: 0.0,
                mean_intensity: 0.5,
                under_fraction: 0.0,
                over_fraction: 0.01,
                latency_ms: 0.4,
                policy_version: Some(3),
                collecting: false,
            }),
            Message::Preview(Preview {
                node: "cam".into(),
                frame: 9,
                width: 3,
                height: 2,
                pixels: vec![1, 2, 3, 4, 5, 6],
            }),
            Message::Image(image()),
            Message::Credit(Credit {
                learner: "learner".into(),
                run: 1_766_000_000_000_000,
                received: [("actor-0".to_string(), 640), ("run".to_string(), 3)].into(),
            }),
        ];
        for m in msgs {
            let bytes = encode(&m).unwrap();
            assert_eq!(decode(&bytes).unwrap(), m);
            if let Message::Weights(w) = &m {
                let r = decode_weights(&bytes).unwrap();
                assert_eq!(
                    (r.run, r.version, r.checksum, r.safetensors, r.signature),
                    (w.run, w.version, w.checksum, w.safetensors.as_slice(), w.signature.as_slice())
                );
                // A signature is 64 bytes or none.
                let short = Message::Weights(Weights { signature: vec![1; 63], ..w.clone() });
                let e = decode(&encode(&short).unwrap()).unwrap_err().to_string();
                assert!(e.contains("signature") && e.contains("63 bytes"), "{e}");
                assert!(decode_weights(&encode(&short).unwrap()).is_err());
            } else {
                assert!(decode_weights(&bytes).is_err(), "only weights decode as weights");
            }
        }
    }

    fn image() -> ImageFrame {
        ImageFrame {
            node: "cam".into(),
            frame: 70_000,
            camera_stamp_ns: 123,
            host_stamp_ns: 456,
            width: 3,
            height: 2,
            bits: 16,
            exposure_us: 1000.0,
            gain_db: 2.0,
            meta: FrameMeta::Chunk,
            policy_version: Some(4),
            collecting: false,
            pixels: (0..12).collect(),
        }
    }

    #[test]
    fn frames_must_hold_the_bytes_their_size_and_depth_say() {
        let bad = |f: fn(&mut ImageFrame)| {
            let mut m = image();
            f(&mut m);
            decode(&encode(&Message::Image(m)).unwrap()).unwrap_err().to_string()
        };
        assert!(bad(|m| m.bits = 8).contains("`pixels`: 12 bytes for 3x2 at 8 bits"));
        assert!(bad(|m| m.bits = 12).contains("`bits`: 12: 8 or 16"));
        assert!(bad(|m| m.width = 0).contains("empty frame"));
        assert!(bad(|m| m.pixels.pop().map_or((), drop)).contains("11 bytes for 3x2 at 16 bits"));
        assert!(bad(|m| m.exposure_us = f64::NAN).contains("`exposure_us`: NaN is not finite"));
        assert!(bad(|m| m.node = "a/b".into()).contains("`node`"));
        // A frame too large for its kind is refused when encoded, not sent.
        let huge = ImageFrame { width: 8192, height: 4097, pixels: vec![0; 8192 * 4097 * 2], ..image() };
        assert!(matches!(encode(&Message::Image(huge)), Err(WireError::TooLarge { kind: "image", .. })));
    }

    #[test]
    fn no_name_that_a_folder_or_its_parent_would_take_passes() {
        for bad in [".", "..", ".staging", ".x.partial"] {
            assert!(check_name(bad).is_err(), "`{bad}` passed as a name");
            assert!(!safe_relative_path(bad), "`{bad}` passed as a path");
            assert!(!safe_relative_path(&format!("cam0/{bad}")), "`cam0/{bad}` passed as a path");
        }
        for good in ["robot1-1700000000000", "a.b", "x_y-z"] {
            assert!(check_name(good).is_ok(), "{good}");
        }
        assert!(safe_relative_path("cam0/00000001.png"));
        // An entry naming `..` does not decode: no follower ever sees it.
        let e = DatasetEntry {
            store: "store".into(),
            sequence: "..".into(),
            path: "/x".into(),
            robot: "robot1".into(),
            collected_unix_ms: 1,
            stored_unix_ms: 2,
            policy_version: None,
            brightness: [0.1, 0.2],
            brackets: 2,
            frames: 10,
            bytes: 100,
            manifest: [0; 32],
            signature: vec![0; SIGNATURE_LEN],
        };
        let b = encode(&Message::Dataset(e.clone())).unwrap();
        assert!(matches!(decode(&b), Err(WireError::Invalid { field, .. }) if field == "sequence"));
        let ok = encode(&Message::Dataset(DatasetEntry { sequence: "robot1-1".into(), ..e })).unwrap();
        assert!(decode(&ok).is_ok());
    }

    #[test]
    fn a_manifest_reads_back_from_its_encoding_with_the_offers_checks() {
        let m = Manifest {
            provenance: Provenance {
                robot: "robot1".into(),
                sequence: "robot1-1".into(),
                collected_unix_ms: 5,
                policy_version: Some(2),
                brightness: [0.1, 0.9],
                brackets: 2,
            },
            width: 64,
            height: 48,
            bits: 16,
            chunk_size: 4,
            files: vec![ManifestFile { path: "cam0.txt".into(), size: 6, chunks: vec![[1; 32], [2; 32]] }],
        };
        assert_eq!(Manifest::decode(&m.encoded()).unwrap(), m);
        let wide = Manifest { width: MAX_SIDE + 1, ..m.clone() };
        assert!(matches!(Manifest::decode(&wide.encoded()), Err(WireError::Invalid { field, .. }) if field == "width"));
        let up = Manifest { files: vec![ManifestFile { path: "../x".into(), ..m.files[0].clone() }], ..m.clone() };
        assert!(Manifest::decode(&up.encoded()).is_err());
        let mut trailing = m.encoded();
        trailing.push(0);
        assert!(Manifest::decode(&trailing).is_err());
        // Protocol 5's layout, the provenance's fields in line with the rest: what robots signed
        // before the provenance was a struct of its own, byte for byte.
        let p = &m.provenance;
        let v5 = (
            (&p.robot, &p.sequence, p.collected_unix_ms, p.policy_version, p.brightness, p.brackets),
            (m.width, m.height, m.bits, m.chunk_size, &m.files),
        );
        assert_eq!(m.encoded(), bincode::serde::encode_to_vec(v5, config()).unwrap());
    }

    #[test]
    fn bad_headers_and_payloads_are_named() {
        let good = encode(&batch()).unwrap();
        assert_eq!(decode(&good[..5]), Err(WireError::Short(5)));
        let mut b = good.clone();
        b[0] = b'X';
        assert!(matches!(decode(&b), Err(WireError::Magic(_))));
        let mut b = good.clone();
        b[4] = 9;
        assert_eq!(decode(&b), Err(WireError::Version { got: 9, expected: 5 }));
        // A node of the first protocol (credit as a metrics map) is refused by name, one of the
        // second (version 0 for "no policy" in a camera's frames), one of the third (frames
        // without the `collecting` mark), and one of the fourth (unsigned store answers).
        for old in 1..=4 {
            b[4] = old;
            assert_eq!(decode(&b), Err(WireError::Version { got: old as u16, expected: 5 }));
        }
        let mut b = good.clone();
        b[6] = 42;
        assert_eq!(decode(&b), Err(WireError::Kind(42)));
        let mut b = good.clone();
        b.push(0);
        assert!(matches!(decode(&b), Err(WireError::Length { .. })));
        // Trailing bytes inside a consistent header.
        let mut b = good.clone();
        b.push(0);
        let n = (b.len() - HEADER) as u32;
        b[8..12].copy_from_slice(&n.to_le_bytes());
        assert_eq!(decode(&b), Err(WireError::Trailing { kind: "transitions", extra: 1 }));
        let mut b = good.clone();
        b[8..12].copy_from_slice(&(u32::MAX).to_le_bytes());
        assert!(matches!(decode(&b), Err(WireError::TooLarge { .. })));
        let Message::Transitions(mut t) = batch() else { unreachable!() };
        t.steps[1].frame.pop();
        let e = decode(&encode(&Message::Transitions(t.clone())).unwrap()).unwrap_err().to_string();
        assert!(e.contains("`steps[1].frame`: 15 values for a 4x4 frame"), "{e}");
        t.steps[1].frame.push(0);
        t.steps[1].reward = f32::NAN;
        let e = decode(&encode(&Message::Transitions(t)).unwrap()).unwrap_err().to_string();
        assert!(e.contains("`steps[1].reward`: NaN is not finite"), "{e}");
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let good = encode(&batch()).unwrap();
        for _ in 0..20_000 {
            let mut b = good.clone();
            for _ in 0..rng.gen_range(1..6) {
                let i = rng.gen_range(0..b.len());
                b[i] = rng.gen();
            }
            let _ = decode(&b);
            let n = rng.gen_range(0..64);
            let junk: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            let _ = decode(&junk);
        }
    }
}
