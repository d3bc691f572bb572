//! A sequence folder as a manifest of content-addressed chunks, and a chunk read back from it.

use crate::{Doing as _, Error, Result};
use std::collections::HashMap;
use std::io::{Read as _, Seek as _, SeekFrom};
use std::path::{Path, PathBuf};
use wire::{Hash, Manifest, ManifestFile};

/// What a robot knows of a sequence besides its files: the manifest's provenance (its fields in
/// line in `collected.json`), and the frames' raw size.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Collected {
    #[serde(flatten)]
    pub provenance: wire::Provenance,
    /// Bytes of the frames as the camera gave them (width x height x 2 per 16-bit frame),
    /// against the PNG files' bytes: the compression ratio.
    pub raw_bytes: u64,
}

/// The name of the provenance file the robot writes beside a collected sequence (it travels
/// with it, and the store reads the provenance from the signed manifest, not from this file).
pub const COLLECTED: &str = "collected.json";

/// Every regular file under `dir` as a relative path with `/`, sorted.
fn files(dir: &Path) -> Result<Vec<String>> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<String>) -> Result<()> {
        for e in std::fs::read_dir(d).doing(|| format!("reading {}", d.display()))? {
            let e = e.doing(|| format!("reading {}", d.display()))?;
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out)?;
            } else {
                let rel = p.strip_prefix(root).expect("under root");
                let rel =
                    rel.to_str().ok_or_else(|| Error::Invalid(format!("{}: a name that is not UTF-8", p.display())))?;
                out.push(rel.replace(std::path::MAIN_SEPARATOR, "/"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort();
    Ok(out)
}

/// The manifest of the sequence in `dir`: every file cut at `chunk_size`, each chunk's BLAKE3,
/// and the frames' size and depth as the first frame's PNG header gives them (the store holds
/// every frame to it).
pub fn manifest(dir: &Path, c: &Collected, chunk_size: u32) -> Result<Manifest> {
    let mut out = Vec::new();
    let mut frame = None;
    for rel in files(dir)? {
        if !wire::safe_relative_path(&rel) {
            return Err(Error::Invalid(format!("{}: `{rel}` is not a name an upload may carry", dir.display())));
        }
        let p = dir.join(&rel);
        let bytes = std::fs::read(&p).doing(|| format!("reading {}", p.display()))?;
        if frame.is_none() && rel.starts_with("cam0/") && rel.ends_with(".png") {
            frame = Some(imaging::imageio::png_header(&bytes, &p)?);
        }
        let chunks = bytes.chunks(chunk_size as usize).map(|c| *blake3::hash(c).as_bytes()).collect();
        out.push(ManifestFile { path: rel, size: bytes.len() as u64, chunks });
    }
    let frame = frame.ok_or_else(|| Error::Invalid(format!("{}: no frame (cam0/*.png) to upload", dir.display())))?;
    Ok(Manifest {
        provenance: c.provenance.clone(),
        width: frame.width,
        height: frame.height,
        bits: frame.bits,
        chunk_size,
        files: out,
    })
}

/// Where each chunk of a manifest lies: its file and offset (the first place it occurs).
pub struct Chunks {
    dir: PathBuf,
    at: HashMap<Hash, (String, u64, u64)>,
}

impl Chunks {
    pub fn new(dir: &Path, m: &Manifest) -> Chunks {
        let mut at = HashMap::new();
        for f in &m.files {
            for (i, h) in f.chunks.iter().enumerate() {
                at.entry(*h).or_insert((f.path.clone(), i as u64 * m.chunk_size as u64, m.chunk_len(f, i)));
            }
        }
        Chunks { dir: dir.to_path_buf(), at }
    }

    /// Whether the manifest names chunk `h`.
    pub fn has(&self, h: &Hash) -> bool {
        self.at.contains_key(h)
    }

    /// The chunk's bytes, read from its file again (checked against its digest: a file changed
    /// since the manifest was made is an error, not a chunk the store would refuse).
    pub fn read(&self, h: &Hash) -> Result<Vec<u8>> {
        let (rel, offset, len) =
            self.at.get(h).ok_or_else(|| Error::Invalid(format!("chunk {} is in no file", crate::hex(h))))?;
        let p = self.dir.join(rel);
        let mut f = std::fs::File::open(&p).doing(|| format!("opening {}", p.display()))?;
        f.seek(SeekFrom::Start(*offset)).doing(|| format!("reading {}", p.display()))?;
        let mut b = vec![0; *len as usize];
        f.read_exact(&mut b).doing(|| format!("reading {} at {offset}", p.display()))?;
        if blake3::hash(&b).as_bytes() != h {
            return Err(Error::Invalid(format!("{} changed since it was collected (chunk at {offset})", p.display())));
        }
        Ok(b)
    }
}
