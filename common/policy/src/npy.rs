//! Reading float32 `.npy` arrays (NumPy's format 1.0-3.0, little-endian, C order): stacks of
//! frames for `expo policy act`, as NumPy writes them. Errors name the file.

use imaging::{Error, Result};
use std::path::Path;

/// Shape and values of a little-endian float32 C-order array.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_f32(&bytes, path)
}

/// `read_f32` on a file in memory (`path` names it in errors).
pub fn parse_f32(bytes: &[u8], path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let what = |m: &str| Error::Dataset { path: path.to_path_buf(), msg: m.to_string() };
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(what("not a .npy file (bad magic)"));
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        _ => return Err(what(&format!("unsupported .npy version {major}"))),
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).ok_or_else(|| what("truncated header"))?)
        .map_err(|_| what("header is not text"))?;
    let field = |key: &str| -> Result<&str> {
        let k = header.find(&format!("'{key}'")).ok_or_else(|| what(&format!("header lacks '{key}'")))?;
        Ok(header[k + key.len() + 2..].trim_start().trim_start_matches(':').trim_start())
    };
    let descr = field("descr")?;
    if !descr.starts_with("'<f4'") {
        return Err(what(&format!("dtype {} ; expected float32 ('<f4')", descr.split(',').next().unwrap_or(descr))));
    }
    if field("fortran_order")?.starts_with("True") {
        return Err(what("Fortran-ordered arrays are not supported"));
    }
    let shape_txt = field("shape")?;
    let open = shape_txt.find('(').ok_or_else(|| what("bad shape: no `(`"))?;
    let close = open + shape_txt[open..].find(')').ok_or_else(|| what("bad shape: no `)`"))?;
    let shape: Vec<usize> = shape_txt[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| what(&format!("bad dimension `{s}`"))))
        .collect::<Result<_>>()?;
    let want = shape
        .iter()
        .try_fold(4usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| what(&format!("shape {shape:?} overflows")))?;
    let data = &bytes[start + hlen..];
    if data.len() != want {
        return Err(what(&format!("{} data bytes for shape {shape:?} ({want} expected)", data.len())));
    }
    Ok((shape, data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
}

/// Writes a float32 array (tests and tools that record stacks).
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    std::fs::write(path, to_bytes(shape, data)).map_err(|e| Error::io(path, e))
}

/// A float32 array in `.npy` format 1.0 (the header padded to 64 bytes, as NumPy writes it).
pub fn to_bytes(shape: &[usize], data: &[f32]) -> Vec<u8> {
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
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header_file(dir: &Path, name: &str, header: &str, data: &[u8]) -> std::path::PathBuf {
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        let p = dir.join(name);
        std::fs::write(&p, out).unwrap();
        p
    }

    #[test]
    fn arrays_round_trip_and_malformed_ones_are_named_errors() {
        let d = tempfile::tempdir().unwrap();
        let good = d.path().join("good.npy");
        write_f32(&good, &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        assert_eq!(read_f32(&good).unwrap(), (vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
        let cases: [(&str, &str, &[u8], &str); 7] = [
            ("f8.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }", &[0; 8], "expected float32"),
            ("be.npy", "{'descr': '>f4', 'fortran_order': False, 'shape': (1,), }", &[0; 4], "expected float32"),
            ("f.npy", "{'descr': '<f4', 'fortran_order': True, 'shape': (1,), }", &[0; 4], "Fortran"),
            (
                "huge.npy",
                "{'descr': '<f4', 'fortran_order': False, 'shape': (4611686018427387904, 8), }",
                &[0; 4],
                "overflows",
            ),
            ("paren.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': )(, }", &[0; 4], "bad shape"),
            ("dim.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (-1,), }", &[0; 4], "bad dimension"),
            ("short.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }", &[0; 4], "12 expected"),
        ];
        for (name, header, data, want) in cases {
            let p = header_file(d.path(), name, header, data);
            let e = read_f32(&p).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(want), "{name}: {e}");
        }
        let p = d.path().join("magic.npy");
        std::fs::write(&p, b"NUMPY").unwrap();
        assert!(read_f32(&p).unwrap_err().to_string().contains("bad magic"));
        let p = header_file(d.path(), "trunc.npy", "{'descr'", &[]);
        let mut b = std::fs::read(&p).unwrap();
        b[8] = 0xff; // a header longer than the file
        std::fs::write(&p, b).unwrap();
        assert!(read_f32(&p).unwrap_err().to_string().contains("truncated header"));
    }
}
