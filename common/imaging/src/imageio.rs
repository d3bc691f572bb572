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
