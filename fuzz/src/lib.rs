//! `expo fuzz --target T --iterations N`: structure-aware fuzzing of every parser that takes
//! input from outside (the bus, files, launch files). Each input starts from a valid seed and is
//! mutated field by field (numbers to extremes, NaN, zero; vectors resized; strings broken;
//! shapes and architecture metadata changed) and/or byte by byte (flips, truncations,
//! insertions, interesting integers over length fields), then parsed. A panic is a finding:
//! caught, counted, its input kept, and the command fails. The report says how many inputs
//! were accepted and how many were refused with which error, so a run that never gets past the
//! first check shows itself.

use anyhow::Context;
use clap::{Args, ValueEnum};
use imaging::dataset::{group_brackets, parse_cam0};
use imaging::response::Response;
use policy::signing::{Signer, Trust};
use policy::swap::{Accept, Swap};
use policy::{NetConfig, PolicyWeights};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use wire::{CameraTelemetry, Message, Metrics, Preview, Step, TransitionBatch};

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    /// Every wire message kind through `wire::decode`.
    Wire,
    /// Weights messages through a camera node's checks (`decode_weights`, order, signature,
    /// architecture, `PolicyWeights::from_message`).
    WeightsMessage,
    /// Policy files through `PolicyWeights::from_bytes`.
    Weights,
    /// `cam0.txt` through `parse_cam0` and `group_brackets`.
    Cam0,
    /// `pcalib.txt` (inverse response as 256 irradiances).
    Pcalib,
    /// `g_func` YAML (inverse response as 256 log irradiances).
    Gfunc,
    /// Launch files through `ClusterConfig::parse` (TOML, every range check).
    Launch,
    /// ROS 2 CDR messages (`sensor_msgs/msg/Image`, expo's frame telemetry) and MCAP
    /// recordings through `ros::record::read_bytes` (what `expo dataset import-mcap` reads).
    Ros,
    /// Frame stacks through the `.npy` reader (what `expo policy act --stack` reads).
    Npy,
    /// The dataset store (`Store::handle`, commits inline) fed sequences of requests: a real
    /// small sequence's signed offers (fresh, replayed, expired, mutated), its chunks (right,
    /// flipped, unknown), commits and junk, from its robot and from others; a fresh store every
    /// 64 inputs. After each input the store's folder holds only whole sequences it lists.
    Store,
}

impl Target {
    /// Its name on the command line (`--target`), in the report and in findings' file names.
    pub fn name(self) -> String {
        self.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default()
    }

    pub const ALL: [Target; 10] = [
        Target::Wire,
        Target::WeightsMessage,
        Target::Weights,
        Target::Cam0,
        Target::Pcalib,
        Target::Gfunc,
        Target::Launch,
        Target::Ros,
        Target::Npy,
        Target::Store,
    ];
}

#[derive(Args, Debug)]
pub struct FuzzArgs {
    /// What to fuzz (repeatable; default: every target).
    #[arg(long, value_enum)]
    pub target: Vec<Target>,
    /// Inputs per target.
    #[arg(long, default_value_t = 1_000_000)]
    pub iterations: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// More seed files for the text targets (cam0.txt, pcalib.txt, *.yaml, *.toml: chosen by name).
    #[arg(long)]
    pub seeds: Vec<PathBuf>,
    /// Where inputs that panicked are written.
    #[arg(long, default_value = "fuzz-findings")]
    pub findings: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One target's run.
#[derive(Debug, Serialize)]
pub struct Report {
    pub target: Target,
    pub iterations: u64,
    pub panics: u64,
    /// Inputs the parser accepted.
    pub accepted: u64,
    /// Refused inputs by the start of their error message (which check refused them).
    pub refused: BTreeMap<String, u64>,
    pub seconds: f64,
    /// Files holding inputs that panicked.
    pub findings: Vec<PathBuf>,
}

/// Interesting numbers for integer and float fields.
const INTS: [u64; 12] = [0, 1, 2, 255, 256, 65_535, 65_536, 1 << 31, 1 << 32, i64::MAX as u64, u64::MAX - 1, u64::MAX];
const FLOATS: [f64; 10] = [0.0, -0.0, -1.0, 1.0, 1e308, -1e308, 1e-320, f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
const NUMBER_TOKENS: [&str; 17] = [
    "0",
    "-1",
    "1",
    "nan",
    "NaN",
    "inf",
    "-inf",
    ".nan",
    ".inf",
    "-.inf",
    "1e308",
    "-1e309",
    "1e-320",
    "18446744073709551616",
    "-0",
    "",
    "x",
];

struct Mutator {
    rng: ChaCha8Rng,
}

impl Mutator {
    fn int(&mut self) -> u64 {
        if self.rng.gen_bool(0.7) {
            INTS[self.rng.gen_range(0..INTS.len())]
        } else {
            self.rng.gen()
        }
    }

    fn float(&mut self) -> f64 {
        if self.rng.gen_bool(0.7) {
            FLOATS[self.rng.gen_range(0..FLOATS.len())]
        } else {
            self.rng.gen_range(-1e6..1e6)
        }
    }

    fn string(&mut self, s: &mut String) {
        match self.rng.gen_range(0..4) {
            0 => s.clear(),
            1 => s.push_str(["/", "*", "$*", "**", " ", "\0", "é", "a/b"][self.rng.gen_range(0..8)]),
            2 => *s = "n".repeat(self.rng.gen_range(0..300)),
            _ => s.insert(0, '#'),
        }
    }

    /// Shorter or longer, new elements copies of the first (nothing to copy: emptied).
    fn resize<T: Clone>(&mut self, v: &mut Vec<T>) {
        let n = match self.rng.gen_range(0..4) {
            0 => 0,
            1 => v.len().saturating_sub(1),
            2 => v.len() + 1,
            _ => self.rng.gen_range(0..v.len() * 2 + 2),
        };
        match v.first().cloned() {
            Some(x) => v.resize(n, x),
            None => v.clear(),
        }
    }

    /// One byte-level change.
    fn bytes(&mut self, b: &mut Vec<u8>) {
        if b.is_empty() {
            b.push(self.rng.gen());
            return;
        }
        let i = self.rng.gen_range(0..b.len());
        match self.rng.gen_range(0..8) {
            0 => b[i] ^= 1 << self.rng.gen_range(0..8),
            1 => b[i] = [0, 0xff, 0x7f, 0x80, 0xfb, 0xfc, 0xfd][self.rng.gen_range(0..7)],
            2 => b.truncate(i),
            3 => {
                let n = self.rng.gen_range(1..16);
                let ins: Vec<u8> = (0..n).map(|_| self.rng.gen()).collect();
                b.splice(i..i, ins);
            }
            4 => {
                let end = (i + self.rng.gen_range(1..64)).min(b.len());
                b.drain(i..end);
            }
            5 => {
                // An interesting integer over whatever is there (lengths, counts, ids).
                let v = self.int().to_le_bytes();
                for (k, x) in v.iter().enumerate().take(self.rng.gen_range(1..=8)) {
                    if i + k < b.len() {
                        b[i + k] = *x;
                    }
                }
            }
            6 => {
                let end = (i + self.rng.gen_range(1..64)).min(b.len());
                let dup = b[i..end].to_vec();
                b.splice(i..i, dup);
            }
            _ => b[i] = self.rng.gen(),
        }
    }

    /// One text-level change: a line, a number token, a delimiter, or bytes.
    fn text(&mut self, t: &str) -> String {
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        if lines.is_empty() {
            lines.push(String::new());
        }
        let i = self.rng.gen_range(0..lines.len());
        match self.rng.gen_range(0..7) {
            0 => {
                lines.remove(i);
            }
            6 => {
                // A number nudged (the structure and most checks still pass) or its digits
                // cut short.
                let toks = number_spans(&lines[i]);
                if let Some(&(a, b)) = toks.get(self.rng.gen_range(0..toks.len().max(1))) {
                    let rep = match lines[i][a..b].parse::<f64>() {
                        Ok(v) if self.rng.gen_bool(0.7) => format!("{}", v * (1.0 + self.rng.gen_range(-1e-6..1e-6))),
                        _ => lines[i][a..a + (b - a).div_ceil(2)].to_string(),
                    };
                    lines[i].replace_range(a..b, &rep);
                }
            }
            1 => {
                let l = lines[i].clone();
                lines.insert(i, l);
            }
            2 => {
                let j = self.rng.gen_range(0..lines.len());
                lines.swap(i, j);
            }
            3 | 4 => {
                // A number in the line becomes an interesting one.
                let toks: Vec<(usize, usize)> = number_spans(&lines[i]);
                if let Some(&(a, b)) = toks.get(self.rng.gen_range(0..toks.len().max(1))) {
                    let rep = NUMBER_TOKENS[self.rng.gen_range(0..NUMBER_TOKENS.len())];
                    lines[i].replace_range(a..b, rep);
                }
            }
            _ => {
                let mut b = lines[i].clone().into_bytes();
                self.bytes(&mut b);
                lines[i] = String::from_utf8_lossy(&b).into_owned();
            }
        }
        lines.join("\n")
    }
}

/// Byte ranges of number-like tokens in a line.
fn number_spans(l: &str) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let b = l.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit)) {
            let s = i;
            i += 1;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b".-+".contains(&b[i])) {
                i += 1;
            }
            out.push((s, i));
        } else {
            i += 1;
        }
    }
    out
}

/// A small valid actor (fast to parse, every layer present).
fn small_net() -> NetConfig {
    NetConfig { input: 36, frames: 2, channels: [4, 8, 8], hidden: 8 }
}

fn small_weights(version: u64) -> PolicyWeights {
    let net = small_net();
    let tensors = net
        .actor_shapes()
        .expect("valid")
        .into_iter()
        .map(|(n, s)| {
            let len = s.iter().product::<i64>() as usize;
            (n, s, (0..len).map(|i| ((i % 7) as f32 - 3.0) * 0.01).collect())
        })
        .collect();
    PolicyWeights::new(&net, tensors, version)
}

/// A valid Image and telemetry CDR payload, and a small recording (uncompressed) holding both.
fn ros_seeds() -> anyhow::Result<Vec<Vec<u8>>> {
    let f = wire::ImageFrame {
        node: "camera".into(),
        frame: 4,
        camera_stamp_ns: 1,
        host_stamp_ns: 2_000_000_003,
        width: 6,
        height: 4,
        bits: 8,
        exposure_us: 500.0,
        gain_db: 1.0,
        meta: wire::FrameMeta::Chunk,
        policy_version: Some(2),
        collecting: false,
        pixels: (0..24).collect(),
    };
    let t = ros::msg::FrameTelemetry {
        stamp: ros::msg::Time::from_ns(f.host_stamp_ns),
        frame_id: "camera".into(),
        frame: 4,
        exposure_us: 500.0,
        gain_db: 1.0,
        from_chunk_data: true,
        mean_intensity: 0.4,
        under_fraction: 0.0,
        over_fraction: 0.1,
        latency_ms: 0.3,
        policy_version: Some(2),
        collecting: false,
    };
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("seed.mcap");
    let mut r = ros::record::Recorder::create(&p, "/camera", "camera", None).map_err(anyhow::Error::msg)?;
    r.write(&f, Some(&t)).map_err(anyhow::Error::msg)?;
    r.write(&wire::ImageFrame { frame: 5, host_stamp_ns: 2_100_000_000, ..f.clone() }, None)
        .map_err(anyhow::Error::msg)?;
    r.finish().map_err(anyhow::Error::msg)?;
    Ok(vec![ros::msg::image_cdr(&f, "camera", f.host_stamp_ns), t.to_cdr(), std::fs::read(&p)?])
}

/// Where `ros_seeds` keeps the MCAP recording (after an image and a telemetry CDR message).
const ROS_MCAP_SEED: usize = 2;

/// Offsets of the 8-byte length fields of an MCAP file's records (opcode, then length), and
/// inside each uncompressed chunk its uncompressed size, its records' length and theirs.
fn mcap_length_fields(b: &[u8]) -> Vec<usize> {
    fn walk(b: &[u8], mut i: usize, end: usize, out: &mut Vec<usize>) {
        let u64_at = |at: usize| b.get(at..at + 8).map(|x| u64::from_le_bytes(x.try_into().expect("8 bytes")));
        while i + 9 <= end {
            let (op, Some(len)) = (b[i], u64_at(i + 1)) else { return };
            out.push(i + 1);
            let body = i + 9;
            let Some(next) = usize::try_from(len).ok().and_then(|n| body.checked_add(n)).filter(|&n| n <= end) else {
                return;
            };
            // Chunk: start, end (u64 each), uncompressed size (u64), CRC (u32), compression
            // (u32 length + name), records' length (u64), records.
            if op == 0x06 && body + 32 <= next {
                out.push(body + 16);
                let name = u32::from_le_bytes(b[body + 28..body + 32].try_into().expect("4 bytes")) as usize;
                let records = body + 32 + name;
                if name == 0 && records + 8 <= next {
                    out.push(records);
                    walk(b, records + 8, next, out);
                }
            }
            i = next;
        }
    }
    let mut out = Vec::new();
    walk(b, 8, b.len(), &mut out);
    out
}

fn wire_seeds() -> Vec<Message> {
    let step = |k: u32| Step {
        episode: 1,
        step: k,
        frame: vec![k as u8; 16],
        action: 0.25,
        reward: -0.5,
        done: k == 2,
        policy_version: 3,
    };
    vec![
        Message::Transitions(TransitionBatch { actor: "actor-0".into(), side: 4, steps: (0..3).map(step).collect() }),
        Message::Weights(wire::Weights {
            run: 5,
            version: 1,
            checksum: 9,
            safetensors: small_weights(1).to_bytes().expect("serialises"),
            signature: vec![3; wire::SIGNATURE_LEN],
        }),
        Message::Metrics(Metrics {
            node: "learner".into(),
            role: "learner".into(),
            values: [("updates".to_string(), 10.0), ("fps".to_string(), 2.5)].into(),
        }),
        Message::CameraTelemetry(CameraTelemetry {
            node: "camera".into(),
            frame: 7,
            exposure_us: 5000.0,
            gain_db: 1.0,
            mean_intensity: 0.5,
            under_fraction: 0.01,
            over_fraction: 0.02,
            latency_ms: 0.4,
            policy_version: Some(2),
            collecting: false,
        }),
        Message::Preview(Preview { node: "camera".into(), frame: 1, width: 3, height: 2, pixels: vec![9; 6] }),
        Message::Image(wire::ImageFrame {
            node: "camera".into(),
            frame: 70_000,
            camera_stamp_ns: 5,
            host_stamp_ns: 6,
            width: 4,
            height: 2,
            bits: 16,
            exposure_us: 800.0,
            gain_db: 1.0,
            meta: wire::FrameMeta::Commanded,
            policy_version: Some(3),
            collecting: true,
            pixels: vec![7; 16],
        }),
        Message::Credit(wire::Credit {
            learner: "learner".into(),
            run: 5,
            received: [("actor-0".to_string(), 96), ("actor-1".to_string(), 64)].into(),
        }),
        Message::Upload(wire::UploadRequest {
            nonce: [4; 16],
            upload: wire::Upload::Offer {
                manifest: wire::Manifest {
                    provenance: wire::Provenance {
                        robot: "robot1".into(),
                        sequence: "robot1-0001".into(),
                        collected_unix_ms: 1_700_000_000_000,
                        policy_version: Some(4),
                        brightness: [0.1, 0.7],
                        brackets: 2,
                    },
                    width: 64,
                    height: 48,
                    bits: 16,
                    chunk_size: 8,
                    files: vec![
                        wire::ManifestFile { path: "cam0.txt".into(), size: 12, chunks: vec![[1; 32], [2; 32]] },
                        wire::ManifestFile { path: "cam0/00000000.png".into(), size: 8, chunks: vec![[3; 32]] },
                    ],
                },
                nonce: [6; 16],
                expires_unix_ms: 1_700_000_100_000,
                signature: vec![5; wire::SIGNATURE_LEN],
            },
        }),
        Message::Upload(wire::UploadRequest {
            nonce: [4; 16],
            upload: wire::Upload::Chunk {
                robot: "robot1".into(),
                sequence: "robot1-0001".into(),
                hash: [1; 32],
                bytes: vec![9; 8],
            },
        }),
        Message::Upload(wire::UploadRequest {
            nonce: [4; 16],
            upload: wire::Upload::Commit { robot: "robot1".into(), sequence: "robot1-0001".into() },
        }),
        Message::UploadReply(wire::UploadAnswer {
            nonce: [4; 16],
            reply: wire::UploadReply::Need { missing: vec![[1; 32], [3; 32]] },
            signature: vec![7; wire::SIGNATURE_LEN],
        }),
        Message::UploadReply(wire::UploadAnswer {
            nonce: [4; 16],
            reply: wire::UploadReply::Refused { reason: "1 bracket".into(), retry: false },
            signature: vec![7; wire::SIGNATURE_LEN],
        }),
        Message::UploadReply(wire::UploadAnswer {
            nonce: [4; 16],
            reply: wire::UploadReply::Pending { sequence: "robot1-0001".into() },
            signature: vec![7; wire::SIGNATURE_LEN],
        }),
        Message::Dataset(wire::DatasetEntry {
            store: "store".into(),
            sequence: "robot1-0001".into(),
            path: "/data/robot1-0001".into(),
            robot: "robot1".into(),
            collected_unix_ms: 1_700_000_000_000,
            stored_unix_ms: 1_700_000_001_000,
            policy_version: None,
            brightness: [0.1, 0.7],
            brackets: 2,
            frames: 6,
            bytes: 20,
            manifest: [8; 32],
            signature: vec![9; wire::SIGNATURE_LEN],
        }),
    ]
}

/// One field of a message changed (the structure kept, so the decoder's checks are reached).
fn mutate_message(m: &mut Mutator, msg: &mut Message) {
    match msg {
        Message::Transitions(b) => match m.rng.gen_range(0..7) {
            0 => m.string(&mut b.actor),
            1 => b.side = m.int() as u16,
            2 => m.resize(&mut b.steps),
            _ if b.steps.is_empty() => {}
            k => {
                let i = m.rng.gen_range(0..b.steps.len());
                let s = &mut b.steps[i];
                match k {
                    3 => m.resize(&mut s.frame),
                    4 => s.action = m.float() as f32,
                    5 => s.reward = m.float() as f32,
                    _ => (s.episode, s.step, s.policy_version) = (m.int(), m.int() as u32, m.int()),
                }
            }
        },
        Message::Weights(w) => match m.rng.gen_range(0..5) {
            0 => (w.run, w.version) = (m.int(), m.int()),
            1 => w.checksum = m.int(),
            2 => m.resize(&mut w.signature),
            3 => m.resize(&mut w.safetensors),
            _ => m.bytes(&mut w.safetensors),
        },
        Message::Metrics(x) => match m.rng.gen_range(0..3) {
            0 => m.string(&mut x.node),
            1 => {
                let v = m.float();
                x.values.insert("updates".into(), v);
            }
            _ => {
                let mut k = String::from("k");
                m.string(&mut k);
                x.values.insert(k, 1.0);
            }
        },
        Message::CameraTelemetry(t) => match m.rng.gen_range(0..5) {
            0 => m.string(&mut t.node),
            1 => t.exposure_us = m.float(),
            2 => t.under_fraction = m.float(),
            3 => t.over_fraction = m.float(),
            _ => (t.gain_db, t.mean_intensity, t.latency_ms) = (m.float(), m.float(), m.float()),
        },
        Message::Preview(p) => match m.rng.gen_range(0..3) {
            0 => (p.width, p.height) = (m.int() as u16, m.int() as u16),
            1 => m.resize(&mut p.pixels),
            _ => m.string(&mut p.node),
        },
        Message::Credit(c) => match m.rng.gen_range(0..3) {
            0 => m.string(&mut c.learner),
            1 => c.run = m.int(),
            _ => {
                let mut k = String::from("actor-");
                m.string(&mut k);
                c.received.insert(k, m.int());
            }
        },
        Message::Image(f) => match m.rng.gen_range(0..5) {
            0 => (f.width, f.height) = (m.int() as u32, m.int() as u32),
            1 => f.bits = m.int() as u8,
            2 => m.resize(&mut f.pixels),
            3 => (f.exposure_us, f.gain_db) = (m.float(), m.float()),
            _ => m.string(&mut f.node),
        },
        Message::Upload(wire::UploadRequest {
            upload: wire::Upload::Offer { manifest: f, signature, expires_unix_ms, .. },
            ..
        }) => match m.rng.gen_range(0..9) {
            0 => m.string(&mut f.provenance.sequence),
            1 => m.resize(signature),
            2 => f.chunk_size = m.int() as u32,
            7 => (f.width, f.height, f.bits) = (m.int() as u32, m.int() as u32, m.int() as u8),
            8 => *expires_unix_ms = m.int(),
            3 => f.provenance.brightness[m.rng.gen_range(0..2)] = m.float(),
            4 => m.resize(&mut f.files),
            _ if f.files.is_empty() => {}
            k => {
                let i = m.rng.gen_range(0..f.files.len());
                if k == 5 {
                    m.string(&mut f.files[i].path);
                } else {
                    f.files[i].size = m.int();
                }
            }
        },
        Message::Upload(wire::UploadRequest { upload: wire::Upload::Chunk { robot, bytes, .. }, .. }) => {
            match m.rng.gen_range(0..3) {
                0 => m.string(robot),
                1 => m.resize(bytes),
                _ => m.bytes(bytes),
            }
        }
        Message::Upload(wire::UploadRequest { upload: wire::Upload::Commit { robot, sequence }, .. }) => {
            if m.rng.gen_bool(0.5) {
                m.string(robot)
            } else {
                m.string(sequence)
            }
        }
        Message::UploadReply(a) => match (&mut a.reply, m.rng.gen_range(0..3)) {
            (_, 0) => m.resize(&mut a.signature),
            (wire::UploadReply::Need { missing }, _) => m.resize(missing),
            (wire::UploadReply::Refused { reason, .. }, _) => m.string(reason),
            (wire::UploadReply::Pending { sequence } | wire::UploadReply::Done { sequence, .. }, _) => {
                m.string(sequence)
            }
            _ => {}
        },
        Message::Dataset(d) => match m.rng.gen_range(0..5) {
            4 => m.resize(&mut d.signature),
            0 => m.string(&mut d.sequence),
            1 => m.string(&mut d.robot),
            2 => d.brightness[m.rng.gen_range(0..2)] = m.float(),
            _ => (d.frames, d.bytes) = (m.int() as u32, m.int()),
        },
    }
}

/// Safetensors bytes with one structural change: the architecture metadata, the version or
/// checksum metadata, a tensor's shape or values, a tensor missing or extra; else bytes. One in
/// five starts from the q16 wire form instead.
fn mutate_weights(m: &mut Mutator, base: &PolicyWeights) -> Vec<u8> {
    if m.rng.gen_bool(0.2) {
        // The q16 wire form (int16 rows and their scales), mutated byte-wise: past the header
        // most changes land in the integers or the scales.
        let mut b = base.encode_q16().map(|(_, b)| b).unwrap_or_default();
        for _ in 0..m.rng.gen_range(0..4) {
            m.bytes(&mut b);
        }
        return b;
    }
    let mut tensors = base.tensors.clone();
    let mut net = serde_json::to_value(&base.net).expect("serialises");
    let mut meta: BTreeMap<String, String> = BTreeMap::new();
    meta.insert("format".into(), policy::weights::FORMAT.into());
    meta.insert("version".into(), base.version.to_string());
    meta.insert("checksum".into(), format!("{:016x}", base.checksum));
    match m.rng.gen_range(0..9) {
        0 => {
            let field = ["input", "frames", "hidden"][m.rng.gen_range(0..3)];
            net[field] = serde_json::json!(m.int());
        }
        1 => net["channels"][m.rng.gen_range(0..3)] = serde_json::json!(m.int()),
        2 => net["input"] = serde_json::json!(m.float()),
        3 => {
            let k = ["version", "checksum", "format"][m.rng.gen_range(0..3)];
            let mut v = meta[k].clone();
            m.string(&mut v);
            meta.insert(k.into(), v);
        }
        4 => {
            let i = m.rng.gen_range(0..tensors.len());
            let d = m.rng.gen_range(0..tensors[i].1.len());
            tensors[i].1[d] = m.int().min(1 << 20) as i64;
            let n: i64 = tensors[i].1.iter().product();
            tensors[i].2.resize(n.clamp(0, 1 << 22) as usize, 0.5);
        }
        5 => {
            let i = m.rng.gen_range(0..tensors.len());
            tensors.remove(i);
        }
        6 => tensors.push(("extra.weight".into(), vec![2], vec![1.0, 2.0])),
        7 => {
            let i = m.rng.gen_range(0..tensors.len());
            let j = m.rng.gen_range(0..tensors[i].2.len());
            tensors[i].2[j] = m.float() as f32;
        }
        _ => {}
    }
    let mut meta: std::collections::HashMap<String, String> = meta.into_iter().collect();
    meta.insert("net".into(), net.to_string());
    let mut bytes = policy::weights::serialize_f32(&tensors, Some(meta), "fuzz").unwrap_or_default();
    if m.rng.gen_bool(0.3) {
        for _ in 0..m.rng.gen_range(1..4) {
            m.bytes(&mut bytes);
        }
    }
    bytes
}

fn cam0_seed() -> String {
    let mut s = String::from("# id timestamp exposure_us gain_db\n");
    for k in 0..40 {
        let e = [50, 200, 1000, 5000, 20000][k % 5];
        s.push_str(&format!("{k} {:.6} {e} 0\n", 1_695_668_703.0 + k as f64 * 0.05));
    }
    s
}

fn text_seeds(target: Target, extra: &[PathBuf]) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let demo = Response::from_samples(
        (0..256).map(|z| ((z as f64 + 1.0) / 256.0).powf(2.2).ln()).collect(),
        Path::new("<built-in>"),
    )?;
    let mut v: Vec<(String, PathBuf)> = match target {
        Target::Cam0 => vec![(cam0_seed(), "cam0.txt".into())],
        Target::Pcalib => {
            let t: Vec<String> = demo.samples().iter().map(|g| format!("{}", g.exp())).collect();
            vec![(t.join(" "), "pcalib.txt".into())]
        }
        Target::Gfunc => {
            // The flow style we write, and the block style other tools write.
            let block: Vec<String> = demo.samples().iter().map(|g| format!("  - {g}")).collect();
            vec![
                (demo.to_g_func_yaml(), "g_func.yaml".into()),
                (format!("g_func:\n{}\n", block.join("\n")), "g_func_block.yaml".into()),
            ]
        }
        Target::Launch => vec![
            (include_str!("../../configs/demo.toml").to_string(), "demo.toml".into()),
            (node::ClusterConfig::default().to_toml(), "defaults.toml".into()),
        ],
        _ => Vec::new(),
    };
    for f in extra {
        let name = f.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
        let fits = match target {
            Target::Cam0 => name.starts_with("cam0"),
            Target::Pcalib => name.starts_with("pcalib"),
            Target::Gfunc => name.ends_with(".yaml") || name.ends_with(".yml"),
            Target::Launch => name.ends_with(".toml"),
            _ => false,
        };
        if fits {
            let mut t = std::fs::read_to_string(f).with_context(|| format!("reading seed {}", f.display()))?;
            if target == Target::Cam0 {
                // Long sequences: the first brackets are as good a seed, and fast.
                t = t.lines().take(60).collect::<Vec<_>>().join("\n");
            }
            v.push((t, f.clone()));
        }
    }
    Ok(v)
}

/// The first words of an error, values blanked (numbers, and words the mutations made: odd
/// characters or long runs), so the report groups inputs by the check that refused them.
fn reason(e: &str) -> String {
    let plain = |c: char| c.is_ascii_alphabetic() || "_.:`,;()[]/-='\"".contains(c);
    let words: Vec<String> = e
        .split_whitespace()
        .map(|w| if w.len() <= 32 && w.chars().all(plain) { w.to_string() } else { "#".to_string() })
        .take(5)
        .collect();
    words.join(" ")
}

/// A real dataset store and a small real sequence to offer it, for `Target::Store`.
struct StoreBed {
    work: tempfile::TempDir,
    store: Option<collect::store::Store>,
    manifest: wire::Manifest,
    chunks: Vec<(wire::Hash, Vec<u8>)>,
    robot: collect::RobotKey,
    /// Offers sent so far (a replay picks one).
    sent: std::cell::RefCell<Vec<Vec<u8>>>,
    generation: u32,
}

const STORE_PREFIX: &str = "fuzz";

impl StoreBed {
    fn new() -> anyhow::Result<StoreBed> {
        let work = tempfile::tempdir()?;
        let seq = work.path().join("robot1-1700000000000");
        let mut w = imaging::dataset::SequenceWriter::new(&seq)?;
        std::fs::write(seq.join("crf.yaml"), Response::linear().to_g_func_yaml())?;
        for b in 0..2 {
            for (k, t) in [100.0, 1000.0, 10_000.0].into_iter().enumerate() {
                let data = (0..16 * 12).map(|i| ((i * 37 + b * 11) % 4096 * (k + 1) * 4) as u16).collect();
                w.write_stamped(&imaging::Image::from_vec(16, 12, data)?, b as f64 * 0.1 + k as f64 * 0.02, t, 0.0)?;
            }
        }
        let c = collect::pack::Collected {
            provenance: wire::Provenance {
                robot: "robot1".into(),
                sequence: "robot1-1700000000000".into(),
                collected_unix_ms: 1_700_000_000_000,
                policy_version: Some(1),
                brightness: [0.2, 0.6],
                brackets: 2,
            },
            raw_bytes: 6 * 16 * 12 * 2,
        };
        // Small chunks: a sequence of many, so chunk requests vary.
        let manifest = collect::pack::manifest(&seq, &c, 256)?;
        let at = collect::pack::Chunks::new(&seq, &manifest);
        let chunks = manifest.chunks().into_iter().map(|h| Ok((h, at.read(&h)?))).collect::<anyhow::Result<_>>()?;
        let robot = collect::RobotKey::from_key(ed25519_dalek::SigningKey::from_bytes(&[11; 32]));
        let mut bed = StoreBed { work, store: None, manifest, chunks, robot, sent: Default::default(), generation: 0 };
        bed.renew()?;
        Ok(bed)
    }

    /// A fresh store in a folder of its own.
    fn renew(&mut self) -> anyhow::Result<()> {
        self.generation += 1;
        let dir = self.work.path().join(format!("store-{}", self.generation));
        let robots = collect::Robots::from_keys(vec![("robot1".into(), self.robot.verifying_key())]);
        let key = collect::StoreKey::from_key(ed25519_dalek::SigningKey::from_bytes(&[12; 32]));
        self.store = None;
        let _ = std::fs::remove_dir_all(self.work.path().join(format!("store-{}", self.generation - 1)));
        self.store = Some(collect::store::Store::open(collect::store::StoreConfig::new(
            &dir,
            STORE_PREFIX,
            "store",
            robots,
            key,
        ))?);
        self.sent.borrow_mut().clear();
        Ok(())
    }

    fn request(upload: wire::Upload, nonce: wire::Nonce) -> Vec<u8> {
        wire::encode(&Message::Upload(wire::UploadRequest { nonce, upload })).unwrap_or_default()
    }

    /// 1 to 12 requests, each `[asker: u8][len: u32 LE][bytes]`.
    fn input(&self, m: &mut Mutator, seeds: &[Message]) -> Vec<u8> {
        let mut out = Vec::new();
        let seq = self.manifest.provenance.sequence.clone();
        for _ in 0..m.rng.gen_range(1..=12) {
            let nonce: wire::Nonce = m.rng.gen();
            let now = collect::unix_ms();
            let req = match m.rng.gen_range(0..10) {
                0 | 1 => {
                    let b = Self::request(self.robot.offer(STORE_PREFIX, &self.manifest, now + 60_000), nonce);
                    self.sent.borrow_mut().push(b.clone());
                    b
                }
                // A replay of an offer sent before (after its commit, say).
                2 => self.sent.borrow().last().cloned().unwrap_or_default(),
                // Expired, or expiring too far ahead.
                3 => {
                    let when = [now.saturating_sub(1), now + (1u64 << 40), 0][m.rng.gen_range(0..3)];
                    Self::request(self.robot.offer(STORE_PREFIX, &self.manifest, when), nonce)
                }
                4..=6 => {
                    let (h, b) = &self.chunks[m.rng.gen_range(0..self.chunks.len())];
                    let mut bytes = b.clone();
                    let mut hash = *h;
                    match m.rng.gen_range(0..6) {
                        0 => m.bytes(&mut bytes),
                        1 => hash[0] ^= 1,
                        _ => {}
                    }
                    let up = wire::Upload::Chunk { robot: "robot1".into(), sequence: seq.clone(), hash, bytes };
                    Self::request(up, nonce)
                }
                7 | 8 => Self::request(wire::Upload::Commit { robot: "robot1".into(), sequence: seq.clone() }, nonce),
                _ => {
                    // Any upload seed, mutated field by field or byte by byte.
                    let ups: Vec<&Message> = seeds.iter().filter(|s| matches!(s, Message::Upload(_))).collect();
                    let mut msg = ups[m.rng.gen_range(0..ups.len())].clone();
                    mutate_message(m, &mut msg);
                    let mut b = wire::encode(&msg).unwrap_or_default();
                    if m.rng.gen_bool(0.3) {
                        m.bytes(&mut b);
                    }
                    b
                }
            };
            // Mostly the robot itself, sometimes another asking on its own key.
            out.push(if m.rng.gen_bool(0.9) { 0 } else { 1 });
            out.extend_from_slice(&(req.len() as u32).to_le_bytes());
            out.extend_from_slice(&req);
        }
        out
    }

    /// Feeds the requests to the store; accepted when the sequence is kept by the end. Checks
    /// the store's folder after: every sequence in it is listed, whole (its manifest and
    /// provenance beside it), and nothing but sequences and `.staging` is there.
    fn run(&self, input: &[u8]) -> Result<(), String> {
        let store = self.store.as_ref().ok_or("no store")?;
        let mut rest = input;
        let mut last = String::from("no request");
        while rest.len() >= 5 {
            let asker = if rest[0] == 0 { "robot1" } else { "robot2" };
            let n = (u32::from_le_bytes(rest[1..5].try_into().expect("4 bytes")) as usize).min(rest.len() - 5);
            let key = wire::keys::upload(STORE_PREFIX, asker);
            last = match store.handle(&key, &rest[5..5 + n]) {
                Some(a) => match a.reply {
                    wire::UploadReply::Refused { reason, .. } => reason,
                    r => format!("{r:?}").split([' ', '{']).next().unwrap_or("").to_string(),
                },
                None => "no answer (malformed)".into(),
            };
            rest = &rest[5 + n..];
        }
        let listed: std::collections::HashSet<String> = store.entries().into_iter().map(|e| e.sequence).collect();
        for e in std::fs::read_dir(store.dir()).map_err(|e| e.to_string())?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name == ".staging" {
                continue;
            }
            assert!(listed.contains(&name), "{name} in the store's folder but not listed");
            for f in [collect::store::MANIFEST, collect::store::PROVENANCE, "cam0.txt"] {
                assert!(e.path().join(f).is_file(), "{name} lacks {f}");
            }
        }
        if listed.contains(&self.manifest.provenance.sequence) {
            Ok(())
        } else {
            Err(last)
        }
    }
}

/// Runs at least this many inputs per target log their progress every tenth.
const PROGRESS_FROM: u64 = 100_000;

/// Runs one target for `iterations` inputs.
pub fn run_target(
    target: Target,
    iterations: u64,
    seed: u64,
    extra: &[PathBuf],
    findings: &Path,
) -> anyhow::Result<Report> {
    let mut m = Mutator { rng: ChaCha8Rng::seed_from_u64(seed ^ (target as u64 * 0x9e37)) };
    let mut report = Report {
        target,
        iterations,
        panics: 0,
        accepted: 0,
        refused: BTreeMap::new(),
        seconds: 0.0,
        findings: Vec::new(),
    };
    let t0 = Instant::now();
    let wire_msgs = wire_seeds();
    let base = small_weights(3);
    let key = ed25519_dalek::SigningKey::from_bytes(&[5; 32]);
    let signer = Signer::new(key.clone(), "fuzz", 10);
    let signed = signer.message(&base)?;
    let swap = Swap::new(
        Box::new(policy::PolicyController::fast),
        Accept {
            prefix: "fuzz".into(),
            trust: Some(Trust::from_keys(vec![("fuzz".into(), key.verifying_key())])),
            net: Some(small_net()),
        },
    );
    let texts = text_seeds(target, extra)?;
    let ros = ros_seeds()?;
    let mcap_lengths = mcap_length_fields(&ros[ROS_MCAP_SEED]);
    // A stack as `expo policy act` takes it (stacks x frames x side x side), small.
    let mut store_bed = if target == Target::Store { Some(StoreBed::new()?) } else { None };
    let npy_seed = policy::npy::to_bytes(&[2, 3, 4, 4], &(0..96).map(|x| x as f32 / 96.0).collect::<Vec<_>>());
    // Panics are findings, not crashes of the fuzzer: keep the default hook quiet meanwhile.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    // Long runs (the 1 000 000-input one takes minutes per target) say how far they are.
    let tenth = if iterations >= PROGRESS_FROM { iterations / 10 } else { u64::MAX };
    for i in 0..iterations {
        if i > 0 && i % tenth == 0 {
            tracing::info!(
                "{}: {i}/{iterations} inputs, {} panics so far, {:.0} s",
                target.name(),
                report.panics,
                t0.elapsed().as_secs_f64()
            );
        }
        let input: Vec<u8> = match target {
            Target::Wire => {
                let mut msg = wire_msgs[m.rng.gen_range(0..wire_msgs.len())].clone();
                let structural = m.rng.gen_bool(0.6);
                if structural {
                    mutate_message(&mut m, &mut msg);
                }
                let mut b = wire::encode(&msg).unwrap_or_default();
                if !structural || m.rng.gen_bool(0.3) {
                    m.bytes(&mut b);
                }
                b
            }
            Target::WeightsMessage => {
                let mut msg = match wire::decode(&signed) {
                    Ok(x) => x,
                    Err(e) => anyhow::bail!("the signed seed does not decode: {e}"),
                };
                match m.rng.gen_range(0..3) {
                    0 => mutate_message(&mut m, &mut msg),
                    1 => {
                        // Validly signed, structurally broken weights: past the signature.
                        if let Message::Weights(w) = &mut msg {
                            w.safetensors = mutate_weights(&mut m, &base);
                            w.signature = signer.sign(w.version, &small_net(), w.checksum, &w.safetensors);
                        }
                    }
                    _ => {}
                }
                let mut b = wire::encode(&msg).unwrap_or_default();
                if m.rng.gen_bool(0.3) {
                    m.bytes(&mut b);
                }
                b
            }
            Target::Weights => mutate_weights(&mut m, &base),
            Target::Ros => {
                // A tag byte says which parser the rest goes to.
                let k = m.rng.gen_range(0..ros.len());
                let mut b = ros[k].clone();
                match m.rng.gen_range(0..4) {
                    0 => m.resize(&mut b),
                    // A record's (or a chunk's) length field, where MCAP readers trust the file.
                    3 if k == ROS_MCAP_SEED && !mcap_lengths.is_empty() => {
                        let at = mcap_lengths[m.rng.gen_range(0..mcap_lengths.len())];
                        let was = u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"));
                        let v = match m.rng.gen_range(0..3) {
                            0 => m.int(),
                            1 => was.wrapping_add(m.rng.gen_range(1..=16)),
                            _ => was.wrapping_sub(m.rng.gen_range(1..=16)),
                        };
                        b[at..at + 8].copy_from_slice(&v.to_le_bytes());
                    }
                    _ => m.bytes(&mut b),
                }
                b.insert(0, k as u8);
                b
            }
            Target::Store => {
                let bed = store_bed.as_mut().expect("made for this target");
                if i % 64 == 0 {
                    bed.renew()?;
                }
                bed.input(&mut m, &wire_msgs)
            }
            Target::Npy => {
                // The header is text (a Python dict literal), the rest float32 data.
                let mut b = npy_seed.clone();
                let start = 10;
                let end = start + u16::from_le_bytes([b[8], b[9]]) as usize;
                match m.rng.gen_range(0..4) {
                    0 => {
                        let header = m.text(&String::from_utf8_lossy(&b[start..end]));
                        let mut out = b[..8].to_vec();
                        out.extend_from_slice(&(header.len().min(u16::MAX as usize) as u16).to_le_bytes());
                        out.extend_from_slice(header.as_bytes());
                        out.extend_from_slice(&b[end..]);
                        b = out;
                    }
                    1 => m.resize(&mut b),
                    _ => m.bytes(&mut b),
                }
                b
            }
            _ => {
                let (t, _) = &texts[m.rng.gen_range(0..texts.len())];
                let mut t = m.text(t);
                for _ in 0..m.rng.gen_range(0..3) {
                    t = m.text(&t);
                }
                t.into_bytes()
            }
        };
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(), String> {
            match target {
                Target::Wire => wire::decode(&input).map(|_| ()).map_err(|e| e.to_string()),
                Target::WeightsMessage => swap.validate(&input).map(|_| ()).map_err(|e| e.to_string()),
                Target::Weights => {
                    PolicyWeights::from_bytes(&input, "fuzz", None).map(|_| ()).map_err(|e| e.to_string())
                }
                Target::Cam0 => {
                    let text = String::from_utf8_lossy(&input);
                    let rows = parse_cam0(&text, Path::new("cam0.txt")).map_err(|e| e.to_string())?;
                    let layout = group_brackets(&rows, Path::new("cam0.txt"));
                    std::hint::black_box(layout);
                    Ok(())
                }
                Target::Pcalib => Response::parse_pcalib(&String::from_utf8_lossy(&input), Path::new("pcalib.txt"))
                    .map(|r| std::hint::black_box(r.lut()).g16(100))
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
                Target::Gfunc => {
                    Response::parse_g_func_yaml(&String::from_utf8_lossy(&input), Path::new("g_func.yaml"))
                        .map(|r| std::hint::black_box(r.lut()).g16(100))
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                }
                Target::Launch => {
                    node::ClusterConfig::parse(&String::from_utf8_lossy(&input), Path::new("launch.toml"))
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                }
                Target::Store => store_bed.as_ref().expect("made for this target").run(&input),
                Target::Npy => policy::npy::parse_f32(&input, Path::new("stack.npy"))
                    .map(|(shape, data)| std::hint::black_box((shape, data.len())))
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
                Target::Ros => {
                    let (tag, b) = input.split_first().ok_or("empty")?;
                    match tag {
                        0 => ros::msg::image_from_cdr(b).map(|_| ()).map_err(|e| e.to_string()),
                        1 => ros::msg::FrameTelemetry::from_cdr(b).map(|_| ()).map_err(|e| e.to_string()),
                        _ => ros::record::read_bytes(b, Path::new("fuzz.mcap")).map(|_| ()),
                    }
                }
            }
        }));
        match outcome {
            Ok(Ok(())) => report.accepted += 1,
            Ok(Err(e)) => *report.refused.entry(reason(&e)).or_default() += 1,
            Err(_) => {
                report.panics += 1;
                if report.findings.len() < 10 {
                    std::fs::create_dir_all(findings).with_context(|| format!("creating {}", findings.display()))?;
                    let f = findings.join(format!("{}-{}.bin", target.name(), report.panics));
                    std::fs::write(&f, &input).with_context(|| format!("writing {}", f.display()))?;
                    report.findings.push(f);
                }
            }
        }
    }
    std::panic::set_hook(hook);
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

pub fn run(a: FuzzArgs) -> anyhow::Result<()> {
    let targets = if a.target.is_empty() { Target::ALL.to_vec() } else { a.target.clone() };
    let mut reports = Vec::new();
    for t in targets {
        let r = run_target(t, a.iterations, a.seed, &a.seeds, &a.findings)?;
        // The summary goes to stderr also with --json (stdout then holds only the JSON).
        let refused: u64 = r.refused.values().sum();
        eprintln!(
            "{:<16} {} inputs in {:.1} s: {} panics, {} accepted, {} refused by {} distinct checks",
            t.name(),
            r.iterations,
            r.seconds,
            r.panics,
            r.accepted,
            refused,
            r.refused.len()
        );
        for f in &r.findings {
            eprintln!("  panic input: {}", f.display());
        }
        reports.push(r);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    }
    let panics: u64 = reports.iter().map(|r| r.panics).sum();
    anyhow::ensure!(panics == 0, "{panics} inputs panicked (kept in {})", a.findings.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mcap_seed_exposes_the_length_fields_of_its_records_and_of_those_in_its_chunk() {
        let ros = ros_seeds().unwrap();
        let b = &ros[ROS_MCAP_SEED];
        assert_eq!(&b[..8], b"\x89MCAP0\r\n");
        let at = mcap_length_fields(b);
        // Each offset holds a length the file can contain (the walk read it as one).
        assert!(at.iter().all(|&i| u64::from_le_bytes(b[i..i + 8].try_into().unwrap()) <= b.len() as u64));
        // Header, chunk, and past the chunk the summary records; inside the chunk schemas,
        // channels and the three messages (so more offsets than top-level records alone).
        let top = {
            let (mut i, mut n) = (8, 0);
            while i + 9 <= b.len() {
                n += 1;
                i += 9 + u64::from_le_bytes(b[i + 1..i + 9].try_into().unwrap()) as usize;
            }
            n
        };
        assert!(at.len() >= top + 2 + 3, "{} offsets for {top} top-level records", at.len());
    }
}
