//! Image files: 16-bit grey PNG/TIFF in, 8/16-bit PNG out, through OpenCV's imgcodecs.

use crate::image::{from_mat, with_mat, Image, Pixel};
use crate::{Error, Result};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use std::path::Path;

fn describe(mat: &Mat) -> String {
    let depth = match mat.depth() {
        opencv::core::CV_8U => "8-bit",
        opencv::core::CV_16U => "16-bit",
        opencv::core::CV_32F => "float",
        _ => "other-depth",
    };
    format!("{depth} {}-channel", mat.channels())
}

fn read_any(path: &Path) -> Result<Mat> {
    if !path.is_file() {
        return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such image file")));
    }
    let name = path.to_str().ok_or_else(|| Error::invalid("path", format!("{} is not UTF-8", path.display())))?;
    let mat = opencv::imgcodecs::imread(name, opencv::imgcodecs::IMREAD_UNCHANGED)
        .map_err(Error::cv(format!("reading {}", path.display())))?;
    if mat.empty() {
        return Err(Error::ImageFormat {
            path: path.into(),
            expected: "readable PNG or TIFF".into(),
            got: "a file OpenCV cannot decode".into(),
        });
    }
    Ok(mat)
}

/// Reads a 16-bit single-channel image. An 8-bit or colour file is an error, not a silent rescale.
pub fn read_u16(path: &Path) -> Result<Image<u16>> {
    let mat = read_any(path)?;
    if mat.depth() != opencv::core::CV_16U || mat.channels() != 1 {
        return Err(Error::ImageFormat { path: path.into(), expected: "16-bit 1-channel".into(), got: describe(&mat) });
    }
    from_mat(&mat)
}

/// Reads an 8-bit single-channel image (saved frames, what a judge saw).
pub fn read_u8(path: &Path) -> Result<Image<u8>> {
    let mat = read_any(path)?;
    if mat.depth() != opencv::core::CV_8U || mat.channels() != 1 {
        return Err(Error::ImageFormat { path: path.into(), expected: "8-bit 1-channel".into(), got: describe(&mat) });
    }
    from_mat(&mat)
}

/// Writes an 8- or 16-bit grey PNG (or any format OpenCV picks from the extension).
pub fn write<T: Pixel>(path: &Path, img: &Image<T>) -> Result<()> {
    let name = path.to_str().ok_or_else(|| Error::invalid("path", format!("{} is not UTF-8", path.display())))?;
    let ok = with_mat(img, |m| {
        opencv::imgcodecs::imwrite(name, m, &Vector::new()).map_err(Error::cv(format!("writing {}", path.display())))
    })?;
    if !ok {
        return Err(Error::io(path, std::io::Error::other("OpenCV could not write the image")));
    }
    Ok(())
}

/// What a PNG file says of itself in its first 33 bytes (signature and IHDR), read before any
/// decoder sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PngHeader {
    pub width: u32,
    pub height: u32,
    /// Bits per sample (1, 2, 4, 8 or 16).
    pub bits: u8,
    /// PNG colour type: 0 grey, 2 RGB, 3 palette, 4 grey and alpha, 6 RGBA.
    pub colour: u8,
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

/// The header of PNG `bytes` (only their first 33 are looked at); an error naming `origin` when
/// they are no PNG (a TIFF, a JPEG 2000, an EXR: codecs OpenCV would otherwise pick from the
/// content) or the IHDR is malformed.
pub fn png_header(bytes: &[u8], origin: &Path) -> Result<PngHeader> {
    let not = |got: String| Error::ImageFormat { path: origin.into(), expected: "PNG".into(), got };
    if bytes.len() < 33 || bytes[..8] != PNG_SIGNATURE {
        let head: String = bytes.iter().take(4).map(|b| format!("{b:02x}")).collect();
        return Err(not(format!("{} bytes starting {head}", bytes.len())));
    }
    if bytes[8..12] != [0, 0, 0, 13] || &bytes[12..16] != b"IHDR" {
        return Err(not("a PNG whose first chunk is no 13-byte IHDR".into()));
    }
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    Ok(PngHeader { width: be(16), height: be(20), bits: bytes[24], colour: bytes[25] })
}

/// Reads a 16-bit (or 8-bit) grey PNG whose header must say exactly `width` x `height` at `bits`
/// (what a robot's manifest declared), checked before the decoder runs: a file that declares
/// 60000 x 60000 or is no PNG costs 33 bytes of reading, not a decode.
pub fn read_png_declared(path: &Path, width: u32, height: u32, bits: u8) -> Result<Image<u16>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let h = png_header(&bytes, path)?;
    if (h.width, h.height, h.bits, h.colour) != (width, height, bits, 0) {
        return Err(Error::ImageFormat {
            path: path.into(),
            expected: format!("{width}x{height} {bits}-bit grey PNG (as declared)"),
            got: format!("{}x{} {}-bit, colour type {}", h.width, h.height, h.bits, h.colour),
        });
    }
    let buf = Vector::<u8>::from_slice(&bytes);
    let mat = opencv::imgcodecs::imdecode(&buf, opencv::imgcodecs::IMREAD_UNCHANGED)
        .map_err(Error::cv(format!("decoding {}", path.display())))?;
    if mat.empty() || mat.channels() != 1 || mat.cols() as u32 != width || mat.rows() as u32 != height {
        return Err(Error::ImageFormat {
            path: path.into(),
            expected: format!("{width}x{height} grey PNG that decodes"),
            got: if mat.empty() { "a file OpenCV cannot decode".into() } else { describe(&mat) },
        });
    }
    if bits == 8 {
        let img: Image<u8> = from_mat(&mat)?;
        return Ok(Image {
            width: img.width,
            height: img.height,
            data: img.data.iter().map(|&v| v as u16 * 257).collect(),
        });
    }
    from_mat(&mat)
}
