//! A plain row-major grey image, the type the maths works on. OpenCV appears only at the edges
//! (`imageio` for files, `resize` here for the resampling the reference does with cv2.resize).

use crate::{Error, Result};
use opencv::boxed_ref::BoxedRef;
use opencv::core::{Mat, Size};
use opencv::prelude::*;

/// A single-channel image, row-major, `data.len() == width * height`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

impl<T> Default for Image<T> {
    fn default() -> Self {
        Image { width: 0, height: 0, data: Vec::new() }
    }
}

impl<T: Copy + Default> Image<T> {
    pub fn new(width: usize, height: usize) -> Self {
        Image { width, height, data: vec![T::default(); width * height] }
    }
    pub fn from_vec(width: usize, height: usize, data: Vec<T>) -> Result<Self> {
        if data.len() != width * height {
            return Err(Error::invalid("image data", format!("{} values for a {width}x{height} image", data.len())));
        }
        Ok(Image { width, height, data })
    }
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> T {
        self.data[y * self.width + x]
    }
    pub fn row(&self, y: usize) -> &[T] {
        &self.data[y * self.width..(y + 1) * self.width]
    }
    /// Mirror left-right.
    pub fn flip_horizontal(&mut self) {
        for row in self.data.chunks_mut(self.width) {
            row.reverse();
        }
    }
    /// Mirror top-bottom.
    pub fn flip_vertical(&mut self) {
        let w = self.width;
        for y in 0..self.height / 2 {
            let (top, bottom) = self.data.split_at_mut((self.height - 1 - y) * w);
            top[y * w..(y + 1) * w].swap_with_slice(&mut bottom[..w]);
        }
    }
}

impl Image<u16> {
    /// Mean of the normalised pixels, in [0, 1].
    pub fn mean_normalised(&self) -> f64 {
        let sum: u64 = self.data.iter().map(|&v| v as u64).sum();
        sum as f64 / (self.data.len().max(1) as f64 * 65535.0)
    }
    /// Fraction of pixels strictly above `level` (normalised, in [0, 1]).
    pub fn fraction_above(&self, level: f64) -> f64 {
        let hi = (level.clamp(0.0, 1.0) * 65535.0) as u16;
        self.data.iter().filter(|&&v| v > hi).count() as f64 / self.data.len().max(1) as f64
    }
    /// Fraction of pixels strictly below `level` (normalised, in [0, 1]).
    pub fn fraction_below(&self, level: f64) -> f64 {
        let lo = (level.clamp(0.0, 1.0) * 65535.0) as u16;
        self.data.iter().filter(|&&v| v < lo).count() as f64 / self.data.len().max(1) as f64
    }
    /// 8-bit copy for feature detection and viewing: `level8` of every pixel.
    pub fn to_u8(&self) -> Image<u8> {
        let mut out = Image::default();
        self.to_u8_into(&mut out);
        out
    }

    /// Like `to_u8`, reusing `out`'s buffer.
    pub fn to_u8_into(&self, out: &mut Image<u8>) {
        out.width = self.width;
        out.height = self.height;
        out.data.clear();
        out.data.extend(self.data.iter().map(|&v| level8(v)));
    }
}

/// The 8-bit level of a 16-bit value, `round(v / 257)` (so 65535 is 255 and 128 * 257 is 128).
#[inline]
pub fn level8(v: u16) -> u8 {
    ((v as u32 + 128) / 257) as u8
}

/// Element types the OpenCV bridge handles.
pub trait Pixel: opencv::core::DataType + Copy + Default + Send + Sync + 'static {}
impl Pixel for u8 {}
impl Pixel for u16 {}
impl Pixel for f32 {}

/// Borrows an image as an OpenCV Mat header (no copy) and runs `f` on it.
pub fn with_mat<T: Pixel, R>(img: &Image<T>, f: impl FnOnce(&BoxedRef<Mat>) -> Result<R>) -> Result<R> {
    let mat = Mat::new_rows_cols_with_data(img.height as i32, img.width as i32, &img.data)
        .map_err(Error::cv("wrapping an image"))?;
    f(&mat)
}

/// Copies a continuous single-channel Mat of element type `T` into an Image.
pub fn from_mat<T: Pixel>(mat: &Mat) -> Result<Image<T>> {
    let mat = if mat.is_continuous() { mat.clone() } else { mat.try_clone().map_err(Error::cv("copying"))? };
    let data = mat.data_typed::<T>().map_err(Error::cv("reading pixels"))?.to_vec();
    Image::from_vec(mat.cols() as usize, mat.rows() as usize, data)
}

/// Parses `WIDTHxHEIGHT` (a command-line size), each side at least `min`.
pub fn parse_size(s: &str, min: usize) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s.split_once('x').ok_or_else(|| format!("`{s}` is not WIDTHxHEIGHT"))?;
    let w: usize = w.parse().map_err(|_| format!("width `{w}` is not a number"))?;
    let h: usize = h.parse().map_err(|_| format!("height `{h}` is not a number"))?;
    if w < min || h < min {
        return Err(format!("{w}x{h} is too small"));
    }
    Ok((w, h))
}

/// How to resample when resizing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// Bilinear, cv2.resize's default: what the reference uses for 256x192 and 84x84.
    Linear,
    /// Pixel-area averaging: the right choice for large downscales such as Bayer binning.
    Area,
}

/// Resizes with OpenCV's `resize`, into `out` (reusing its buffer).
pub fn resize_into<T: Pixel>(src: &Image<T>, out: &mut Image<T>, interp: Interpolation) -> Result<()> {
    let flag = match interp {
        Interpolation::Linear => opencv::imgproc::INTER_LINEAR,
        Interpolation::Area => opencv::imgproc::INTER_AREA,
    };
    if out.data.len() != out.width * out.height {
        out.data.resize(out.width * out.height, T::default());
    }
    with_mat(src, |s| {
        let mut dst = Mat::new_rows_cols_with_data_mut(out.height as i32, out.width as i32, &mut out.data)
            .map_err(Error::cv("wrapping the output"))?;
        opencv::imgproc::resize(s, &mut dst, Size::new(out.width as i32, out.height as i32), 0.0, 0.0, flag)
            .map_err(Error::cv("resize"))
    })
}

/// Resizes into a new image of `width` x `height`.
pub fn resize<T: Pixel>(src: &Image<T>, width: usize, height: usize, interp: Interpolation) -> Result<Image<T>> {
    if src.width == width && src.height == height {
        return Ok(src.clone());
    }
    let mut out = Image::new(width, height);
    resize_into(src, &mut out, interp)?;
    Ok(out)
}

/// A 5x5 Gaussian blur (sigma from OpenCV's default for that size), as `crf validate` uses.
pub fn gaussian_blur5(src: &Image<f32>) -> Result<Image<f32>> {
    with_mat(src, |s| {
        let mut dst = Mat::default();
        opencv::imgproc::gaussian_blur(s, &mut dst, Size::new(5, 5), 0.0, 0.0, opencv::core::BORDER_DEFAULT)
            .map_err(Error::cv("GaussianBlur"))?;
        from_mat(&dst)
    })
}

/// Makes OpenCV run each call on the calling thread (benchmarks, and environments that are
/// already parallel across threads).
pub fn opencv_single_threaded() -> Result<()> {
    opencv::core::set_num_threads(1).map_err(Error::cv("setNumThreads"))
}

/// Lays images out in a grid with `gap` pixels of black between them: a contact sheet.
/// Every tile is resized to `tile` (area averaging).
pub fn contact_sheet(images: &[Image<u8>], cols: usize, tile: (usize, usize), gap: usize) -> Result<Image<u8>> {
    let cols = cols.max(1).min(images.len().max(1));
    let rows = images.len().div_ceil(cols).max(1);
    let (tw, th) = tile;
    let w = cols * tw + (cols + 1) * gap;
    let h = rows * th + (rows + 1) * gap;
    let mut sheet = Image::new(w, h);
    for (i, img) in images.iter().enumerate() {
        let t = resize(img, tw, th, Interpolation::Area)?;
        let (x0, y0) = (gap + (i % cols) * (tw + gap), gap + (i / cols) * (th + gap));
        for y in 0..th {
            sheet.data[(y0 + y) * w + x0..(y0 + y) * w + x0 + tw].copy_from_slice(t.row(y));
        }
    }
    Ok(sheet)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flips_mirror() {
        let mut img = Image::from_vec(3, 2, vec![1u16, 2, 3, 4, 5, 6]).unwrap();
        img.flip_horizontal();
        assert_eq!(img.data, vec![3, 2, 1, 6, 5, 4]);
        img.flip_vertical();
        assert_eq!(img.data, vec![6, 5, 4, 3, 2, 1]);
    }

    #[test]
    fn resize_of_constant_is_constant() {
        let img = Image::from_vec(256, 192, vec![0.25f32; 256 * 192]).unwrap();
        let small = resize(&img, 84, 84, Interpolation::Linear).unwrap();
        assert_eq!((small.width, small.height), (84, 84));
        assert!(small.data.iter().all(|&v| (v - 0.25).abs() < 1e-6));
    }
}
