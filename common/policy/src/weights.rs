//! Policy weights as safetensors: the actor's tensors under the reference's names, float32 (or
//! on the wire in `WireForm::Q16`: the matrices as int16 rows and scales, widened on loading),
//! with metadata `format = expo-actor`, `version`, `net` (the architecture as JSON) and
//! `checksum` (FNV-1a lanes over the tensor values in name order, see `checksum_checked`). The same bytes travel on the wire and
//! sit in `.safetensors` files. Loading checks every name, shape, dtype and value, and says what
//! is wrong; a file without metadata (e.g. converted from the reference's PyTorch `state_dict`)
//! loads with the architecture read off its shapes.

use crate::net::NetConfig;
use imaging::{Error, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

pub const FORMAT: &str = "expo-actor";

/// Named float32 tensors: name, shape, row-major values.
pub type NamedTensors = Vec<(String, Vec<i64>, Vec<f32>)>;

/// A validated actor: architecture, version, tensors in `NetConfig::actor_shapes` order.
pub struct PolicyWeights {
    pub net: NetConfig,
    pub version: u64,
    pub checksum: u64,
    pub tensors: Vec<(String, Vec<i64>, Vec<f32>)>,
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x100_0000_01b3;

fn fnv1a(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= b as u64;
        *h = h.wrapping_mul(FNV_PRIME);
    }
}

/// The checksum: four interleaved FNV-1a (64-bit) lanes, value `i` of the concatenated tensors
/// (its bits as one 32-bit word) into lane `i % 4` and each tensor's name bytes into lane 0,
/// then FNV-1a over the four lane states. Independent lanes keep the multiplier busy: about
/// 0.6 ms for a full actor. Fails on the first non-finite value (tensor index, element).
fn checksum_checked(tensors: &[(String, Vec<i64>, Vec<f32>)]) -> std::result::Result<u64, (usize, usize, f32)> {
    let mut lanes = [FNV_OFFSET, FNV_OFFSET ^ 1, FNV_OFFSET ^ 2, FNV_OFFSET ^ 3];
    let mut k = 0usize;
    for (t, (name, _, data)) in tensors.iter().enumerate() {
        fnv1a(&mut lanes[0], name.as_bytes());
        let mut bad = false;
        for v in data {
            bad |= !v.is_finite();
            let l = &mut lanes[k & 3];
            *l = (*l ^ v.to_bits() as u64).wrapping_mul(FNV_PRIME);
            k += 1;
        }
        if bad {
            let (i, v) = data.iter().enumerate().find(|(_, v)| !v.is_finite()).expect("a non-finite value");
            return Err((t, i, *v));
        }
    }
    let mut h = FNV_OFFSET;
    for l in lanes {
        fnv1a(&mut h, &l.to_le_bytes());
    }
    Ok(h)
}

/// The checksum of finite tensors (0 when a value is not finite).
pub fn checksum(tensors: &[(String, Vec<i64>, Vec<f32>)]) -> u64 {
    checksum_checked(tensors).unwrap_or(0)
}

/// The byte-wise FNV-1a files written before `checksum` went word-wise still carry.
fn checksum_bytewise(tensors: &[(String, Vec<i64>, Vec<f32>)]) -> u64 {
    let mut h = FNV_OFFSET;
    for (name, _, data) in tensors {
        fnv1a(&mut h, name.as_bytes());
        for v in data {
            fnv1a(&mut h, &v.to_le_bytes());
        }
    }
    h
}

/// Serialises named float32 tensors (and optional metadata) as safetensors bytes.
pub fn serialize_f32(
    tensors: &[(String, Vec<i64>, Vec<f32>)],
    meta: Option<HashMap<String, String>>,
    origin: &str,
) -> Result<Vec<u8>> {
    let err = |e: safetensors::SafeTensorError| Error::Weights { origin: origin.to_string(), msg: e.to_string() };
    let raw: Vec<(&str, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, d)| {
            (n.as_str(), s.iter().map(|&x| x as usize).collect(), d.iter().flat_map(|v| v.to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(&str, TensorView)> = raw
        .iter()
        .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (*n, v)))
        .collect::<std::result::Result<_, _>>()
        .map_err(err)?;
    safetensors::tensor::serialize(views, &meta).map_err(err)
}

/// The values of a float32 safetensors view.
pub fn f32_values(view: &TensorView) -> Vec<f32> {
    view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// The values of an int16 safetensors view.
fn i16_values(view: &TensorView) -> Vec<i16> {
    view.data().chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]])).collect()
}

/// How the tensors of weights travel: float32 as trained, or `q16`: each fully connected layer's
/// weight matrix as 16-bit integers with one float32 scale per output row (`<name>.q16_scale`),
/// the rest float32: 4.1 MB for the paper's actor instead of 7.8 (the matrices are 94% of it).
/// Receivers widen it back (`q * scale`) and run exactly what the sender signed. bfloat16 was
/// tried and refused: at a trained scale it moved actions by 4.5e-3, past the 1e-3 bar;
/// 16-bit rows move them by about 1e-5 (`weights_q16_max_action_deviation` in `expo bench`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WireForm {
    #[default]
    F32,
    Q16,
}

/// Largest magnitude of a quantised weight.
const Q16_MAX: f32 = 32767.0;
/// The suffix of a quantised matrix's per-row scales.
pub const Q16_SCALE: &str = ".q16_scale";

/// One matrix quantised per row: the integers, the scales, and the values they stand for.
fn quantise_rows(values: &[f32], rows: usize) -> (Vec<i16>, Vec<f32>, Vec<f32>) {
    let cols = values.len() / rows.max(1);
    let (mut q, mut scales, mut back) = (Vec::with_capacity(values.len()), Vec::with_capacity(rows), Vec::new());
    for row in values.chunks(cols.max(1)) {
        let m = row.iter().fold(0f32, |m, v| m.max(v.abs()));
        let sc = if m > 0.0 { m / Q16_MAX } else { 0.0 };
        scales.push(sc);
        for &v in row {
            let k = if sc > 0.0 { (v / sc).round().clamp(-Q16_MAX, Q16_MAX) as i16 } else { 0 };
            q.push(k);
            back.push(k as f32 * sc);
        }
    }
    (q, scales, back)
}

/// Whether the wire form quantises tensor `name` of `shape` (the fully connected matrices).
fn q16_quantises(name: &str, shape: &[i64]) -> bool {
    name.ends_with(".weight") && shape.len() == 2 && shape[0] > 0
}

impl PolicyWeights {
    /// Weights from tensors already in `NetConfig::actor_shapes` order (the trainer's actor).
    pub fn new(net: &NetConfig, tensors: NamedTensors, version: u64) -> Self {
        PolicyWeights { net: net.clone(), version, checksum: checksum(&tensors), tensors }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        serialize_f32(&self.tensors, Some(self.metadata()), "<encode>")
    }

    fn metadata(&self) -> HashMap<String, String> {
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("version".to_string(), self.version.to_string());
        meta.insert("checksum".to_string(), format!("{:016x}", self.checksum));
        meta.insert("net".to_string(), serde_json::to_string(&self.net).expect("NetConfig serialises"));
        meta
    }

    /// The safetensors bytes in wire form `form`, and what a receiver then loads when that is
    /// not these weights themselves (`Q16`: the values the integers stand for, with their
    /// checksum); `F32` copies nothing.
    pub fn encode_as(&self, form: WireForm) -> Result<(Option<PolicyWeights>, Vec<u8>)> {
        match form {
            WireForm::F32 => Ok((None, self.to_bytes()?)),
            WireForm::Q16 => self.encode_q16().map(|(w, b)| (Some(w), b)),
        }
    }

    /// The `Q16` wire form: what a receiver loads, and the bytes.
    pub fn encode_q16(&self) -> Result<(PolicyWeights, Vec<u8>)> {
        let err = |e: safetensors::SafeTensorError| Error::Weights { origin: "<encode>".into(), msg: e.to_string() };
        let mut received: NamedTensors = Vec::with_capacity(self.tensors.len());
        // (name, dtype, shape, bytes)
        let mut raw: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (n, shape, d) in &self.tensors {
            let dims: Vec<usize> = shape.iter().map(|&x| x as usize).collect();
            if q16_quantises(n, shape) {
                let (q, scales, back) = quantise_rows(d, dims[0]);
                raw.push((n.clone(), Dtype::I16, dims.clone(), q.iter().flat_map(|k| k.to_le_bytes()).collect()));
                let sb = scales.iter().flat_map(|v| v.to_le_bytes()).collect();
                raw.push((format!("{n}{Q16_SCALE}"), Dtype::F32, vec![dims[0]], sb));
                received.push((n.clone(), shape.clone(), back));
            } else {
                raw.push((n.clone(), Dtype::F32, dims, d.iter().flat_map(|v| v.to_le_bytes()).collect()));
                received.push((n.clone(), shape.clone(), d.clone()));
            }
        }
        let received = PolicyWeights::new(&self.net, received, self.version);
        let views: Vec<(&str, TensorView)> = raw
            .iter()
            .map(|(n, t, s, b)| TensorView::new(*t, s.clone(), b).map(|v| (n.as_str(), v)))
            .collect::<std::result::Result<_, _>>()
            .map_err(err)?;
        let bytes = safetensors::tensor::serialize(views, &Some(received.metadata())).map_err(err)?;
        Ok((received, bytes))
    }

    /// Parses and validates `bytes`; `origin` names them in errors; `expected`, when given, is
    /// the architecture the caller runs (a mismatch is an error, not a silent reshape).
    pub fn from_bytes(bytes: &[u8], origin: &str, expected: Option<&NetConfig>) -> Result<Self> {
        let err = |msg: String| Error::Weights { origin: origin.to_string(), msg };
        let st = SafeTensors::deserialize(bytes).map_err(|e| err(format!("not a safetensors file: {e:?}")))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| err(format!("bad header: {e:?}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if let Some(f) = meta.get("format") {
            if f != FORMAT {
                return Err(err(format!("format `{f}`, expected `{FORMAT}`")));
            }
        }
        let version = match meta.get("version") {
            Some(v) => v.parse::<u64>().map_err(|_| err(format!("metadata version `{v}` is not a number")))?,
            None => 0,
        };
        let net = match (meta.get("net"), expected) {
            (Some(j), _) => serde_json::from_str::<NetConfig>(j).map_err(|e| err(format!("metadata net: {e}")))?,
            // Several input sizes give the same shapes; the caller's architecture decides, and
            // the shape checks below hold it to the file.
            (None, Some(exp)) => exp.clone(),
            (None, None) => infer_net(&st).map_err(err)?,
        };
        if let Some(exp) = expected {
            if exp != &net {
                return Err(err(format!("architecture {net:?} does not match the expected {exp:?}")));
            }
        }
        net.validate().map_err(|e| err(e.to_string()))?;
        let shapes = net.actor_shapes().map_err(|e| err(e.to_string()))?;
        let mut tensors = Vec::with_capacity(shapes.len());
        let mut scale_names = Vec::new();
        for (name, shape) in &shapes {
            let view = st.tensor(name).map_err(|_| err(format!("missing tensor `{name}`")))?;
            let got: Vec<i64> = view.shape().iter().map(|&x| x as i64).collect();
            if &got != shape {
                return Err(err(format!("`{name}` has shape {got:?}, expected {shape:?}")));
            }
            let values = match view.dtype() {
                Dtype::F32 => f32_values(&view),
                // The smaller wire form (WireForm::Q16): integers and a scale per row.
                Dtype::I16 if q16_quantises(name, shape) => {
                    let sname = format!("{name}{Q16_SCALE}");
                    let sv = st.tensor(&sname).map_err(|_| err(format!("`{name}` is I16 without `{sname}`")))?;
                    if sv.dtype() != Dtype::F32 || sv.shape() != [shape[0] as usize] {
                        return Err(err(format!("`{sname}` must be F32 of shape [{}]", shape[0])));
                    }
                    let scales = f32_values(&sv);
                    if let Some(bad) = scales.iter().find(|v| !v.is_finite() || **v < 0.0) {
                        return Err(err(format!("`{sname}` holds {bad}, not a finite scale >= 0")));
                    }
                    let cols = view.data().len() / 2 / scales.len();
                    i16_values(&view).iter().enumerate().map(|(i, &k)| k as f32 * scales[i / cols]).collect()
                }
                d => return Err(err(format!("`{name}` is {d:?}, expected F32 (or I16 for a matrix)"))),
            };
            tensors.push((name.clone(), shape.clone(), values));
            if view.dtype() == Dtype::I16 {
                scale_names.push(format!("{name}{Q16_SCALE}"));
            }
        }
        let known: std::collections::HashSet<&str> =
            shapes.iter().map(|(n, _)| n.as_str()).chain(scale_names.iter().map(String::as_str)).collect();
        if let Some(extra) = st.names().into_iter().find(|n| !known.contains(n.as_str())) {
            return Err(err(format!("unexpected tensor `{extra}` (not an actor parameter)")));
        }
        let sum = checksum_checked(&tensors)
            .map_err(|(t, i, v)| err(format!("`{}` holds a non-finite value ({v}) at element {i}", tensors[t].0)))?;
        if let Some(c) = meta.get("checksum") {
            if *c != format!("{sum:016x}") && *c != format!("{:016x}", checksum_bytewise(&tensors)) {
                return Err(err(format!("checksum {c} does not match the tensors ({sum:016x})")));
            }
        }
        Ok(PolicyWeights { net, version, checksum: sum, tensors })
    }

    /// `from_bytes` for weights that came in a message whose header repeats their version and
    /// checksum: the two must agree with the weights themselves.
    pub fn from_message(
        version: u64,
        checksum: u64,
        bytes: &[u8],
        origin: &str,
        expected: Option<&NetConfig>,
    ) -> Result<Self> {
        let w = Self::from_bytes(bytes, origin, expected)?;
        if w.version != version || w.checksum != checksum {
            return Err(Error::Weights {
                origin: origin.to_string(),
                msg: format!(
                    "the message says version {version} checksum {checksum:016x}, the weights {} {:016x}",
                    w.version, w.checksum
                ),
            });
        }
        Ok(w)
    }

    pub fn read(path: &Path, expected: Option<&NetConfig>) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string(), expected)
    }

    /// Writes atomically (temporary file, then rename).
    pub fn write(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// The values of the tensor called `name`.
    pub fn tensor(&self, name: &str) -> Option<&[f32]> {
        self.tensors.iter().find(|(n, _, _)| n == name).map(|(_, _, d)| d.as_slice())
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, synced, then renamed, so a
/// reader sees the old file or the new one, never a part.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("file"),
        std::process::id()
    ));
    {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// The architecture of a metadata-less actor file, from its tensor shapes.
/// The architecture a safetensors header's metadata states, without reading the tensors
/// (validated: bounded sizes).
pub fn peek_net(bytes: &[u8]) -> std::result::Result<NetConfig, String> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| format!("not a safetensors file: {e:?}"))?;
    let j = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("net"))
        .ok_or_else(|| "no architecture (`net`) in the metadata".to_string())?;
    let net: NetConfig = serde_json::from_str(j).map_err(|e| format!("metadata net: {e}"))?;
    net.validate().map_err(|e| e.to_string())?;
    Ok(net)
}

fn infer_net(st: &SafeTensors) -> std::result::Result<NetConfig, String> {
    let shape = |n: &str| st.tensor(n).map(|t| t.shape().to_vec()).map_err(|_| format!("missing tensor `{n}`"));
    let c1 = shape("cnn.conv1.weight")?;
    let c2 = shape("cnn.conv2.weight")?;
    let c3 = shape("cnn.conv3.weight")?;
    let l1 = shape("l1.weight")?;
    if c1.len() != 4 || c2.len() != 4 || c3.len() != 4 || l1.len() != 2 {
        return Err("convolution weights must be 4-D and l1.weight 2-D".into());
    }
    let per_channel = l1[1] / c3[0].max(1);
    let side3 = (per_channel as f64).sqrt().round() as usize;
    if side3 * side3 * c3[0] != l1[1] {
        return Err(format!("l1.weight takes {} inputs, not conv3's {} channels times a square", l1[1], c3[0]));
    }
    // Invert the three valid convolutions (8/4, 4/2, 3/1) to the smallest input that fits.
    let input = ((side3 + 2 - 1) * 2 + 4 - 1) * 4 + 8;
    Ok(NetConfig { input, frames: c1[1], channels: [c1[0], c2[0], c3[0]], hidden: l1[0] })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> PolicyWeights {
        let net = NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 };
        let tensors: NamedTensors = net
            .actor_shapes()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(k, (n, s))| {
                let len = s.iter().product::<i64>() as usize;
                (n.clone(), s.clone(), (0..len).map(|i| ((i * 7 + k) % 101) as f32 * 0.0123 - 0.6).collect())
            })
            .collect();
        PolicyWeights::new(&net, tensors, 5)
    }

    #[test]
    fn the_q16_form_round_trips_to_what_the_sender_signed() {
        let w = small();
        let (sent, bytes) = w.encode_q16().unwrap();
        let back = PolicyWeights::from_bytes(&bytes, "t", Some(&w.net)).unwrap();
        assert_eq!(back.checksum, sent.checksum, "the receiver's checksum is the sender's");
        assert_eq!(back.tensors, sent.tensors);
        assert_ne!(back.checksum, w.checksum, "quantising changed something");
        for ((n, s, a), (_, _, b)) in w.tensors.iter().zip(&back.tensors) {
            let m = a.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            if q16_quantises(n, s) {
                assert!(worst <= m / Q16_MAX, "`{n}`: off by {worst}, more than half a step of its largest row");
            } else {
                assert_eq!(worst, 0.0, "`{n}` is not quantised");
            }
        }
        let (same, f32_bytes) = w.encode_as(WireForm::F32).unwrap();
        assert!(same.is_none(), "float32 is the weights as they are");
        assert_eq!(PolicyWeights::from_bytes(&f32_bytes, "t", None).unwrap().checksum, w.checksum);
    }

    #[test]
    fn a_q16_message_with_a_bad_or_missing_scale_is_refused() {
        let w = small();
        let (_, bytes) = w.encode_q16().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        // Each tensor's bytes through `f` (none: the tensor left out).
        type Edit<'a> = &'a dyn Fn(&str, Vec<u8>) -> Option<Vec<u8>>;
        let rebuild = |f: Edit| {
            let mut raw = Vec::new();
            for (n, v) in st.tensors() {
                if let Some(b) = f(&n, v.data().to_vec()) {
                    raw.push((n, v.dtype(), v.shape().to_vec(), b));
                }
            }
            let views: Vec<(&str, TensorView)> =
                raw.iter().map(|(n, t, s, b)| (n.as_str(), TensorView::new(*t, s.clone(), b).unwrap())).collect();
            safetensors::tensor::serialize(views, &None).unwrap()
        };
        let missing = rebuild(&|n, b| (!n.ends_with(Q16_SCALE)).then_some(b));
        let e = PolicyWeights::from_bytes(&missing, "t", Some(&w.net)).err().expect("refused").to_string();
        assert!(e.contains("without"), "{e}");
        let nan = rebuild(&|n, b| {
            Some(if n.ends_with(Q16_SCALE) {
                f32::NAN.to_le_bytes().iter().cycle().take(b.len()).copied().collect()
            } else {
                b
            })
        });
        let e = PolicyWeights::from_bytes(&nan, "t", Some(&w.net)).err().expect("refused").to_string();
        assert!(e.contains("not a finite scale"), "{e}");
    }
}
