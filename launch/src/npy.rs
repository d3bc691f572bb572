//! Reading float32 `.npy` arrays (NumPy's format 1.0-3.0, little-endian, C order), for
//! `expo policy act`.

use anyhow::{bail, Context};
use std::path::Path;

/// Shape and values of a little-endian float32 C-order array.
pub fn read_f32(path: &Path) -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let what = |m: &str| format!("{}: {m}", path.display());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!(what("not a .npy file (bad magic)"));
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        _ => bail!(what(&format!("unsupported .npy version {major}"))),
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).context(what("truncated header"))?)
        .context(what("header is not text"))?;
    let field = |key: &str| -> anyhow::Result<&str> {
        let k = header.find(&format!("'{key}'")).with_context(|| what(&format!("header lacks '{key}'")))?;
        Ok(header[k + key.len() + 2..].trim_start().trim_start_matches(':').trim_start())
    };
    let descr = field("descr")?;
    if !descr.starts_with("'<f4'") {
        bail!(what(&format!("dtype {} ; expected float32 ('<f4')", descr.split(',').next().unwrap_or(descr))));
    }
    if field("fortran_order")?.starts_with("True") {
        bail!(what("Fortran-ordered arrays are not supported"));
    }
    let shape_txt = field("shape")?;
    let open = shape_txt.find('(').context(what("bad shape"))?;
    let close = shape_txt.find(')').context(what("bad shape"))?;
    let shape: Vec<usize> = shape_txt[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().with_context(|| what(&format!("bad dimension `{s}`"))))
        .collect::<anyhow::Result<_>>()?;
    let n: usize = shape.iter().product();
    let data = &bytes[start + hlen..];
    if data.len() != 4 * n {
        bail!(what(&format!("{} data bytes for shape {shape:?} ({} expected)", data.len(), 4 * n)));
    }
    Ok((shape, data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
}

/// Writes a float32 array (tests and tools that record stacks).
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> anyhow::Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {tuple}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}
