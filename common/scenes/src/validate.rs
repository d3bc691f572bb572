//! Checks a response against real brackets: every frame of every bracket is predicted from the
//! next-shorter frame of the same bracket by synthesis; both the prediction and the real frame
//! get a 5x5 Gaussian blur (so sensor noise does not dominate), and the 8-bit mean absolute error
//! is taken over the pixels that are unsaturated in both real frames.

use imaging::dataset::Sequence;
use imaging::image::{gaussian_blur5, Image};
use imaging::response::Response;
use imaging::synth::synthesize;
use imaging::Result;
use serde::Serialize;

/// 8-bit levels at or below `lo`, or at or above `hi`, count as saturated.
#[derive(Clone, Copy, Debug)]
pub struct ValidateConfig {
    pub lo: u8,
    pub hi: u8,
}

impl Default for ValidateConfig {
    fn default() -> Self {
        ValidateConfig { lo: 5, hi: 250 }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PairError {
    pub bracket: usize,
    pub from_exposure: f64,
    pub to_exposure: f64,
    pub pixels: u64,
    pub mae8: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Validation {
    pub pairs: usize,
    /// Pixel-weighted mean absolute error over all pairs, 8-bit levels.
    pub mae8: f64,
    pub pixels: u64,
    pub per_pair: Vec<PairError>,
}

fn to_f32_8bit(img: &Image<u16>) -> Image<f32> {
    Image { width: img.width, height: img.height, data: img.data.iter().map(|&v| v as f32 / 257.0).collect() }
}

/// Validates `response` on every bracket of `seq` at the images' own resolution.
pub fn validate(seq: &Sequence, response: &Response, cfg: &ValidateConfig) -> Result<Validation> {
    let lut = response.lut();
    let (lo, hi) = (cfg.lo as u32 * 257, cfg.hi as u32 * 257);
    let ok = |v: u16| (v as u32) > lo && (v as u32) < hi;
    let mut per_pair = Vec::new();
    for b in 0..seq.len() {
        let br = seq.load_bracket(b, None)?;
        for j in 1..br.images.len() {
            let (src, dst) = (&br.images[j - 1], &br.images[j]);
            let pred = synthesize(&lut, src, br.exposures[j - 1], br.exposures[j]);
            let pb = gaussian_blur5(&to_f32_8bit(&pred))?;
            let tb = gaussian_blur5(&to_f32_8bit(dst))?;
            let (mut sum, mut n) = (0.0f64, 0u64);
            for p in 0..dst.data.len() {
                if ok(src.data[p]) && ok(dst.data[p]) {
                    sum += (pb.data[p] - tb.data[p]).abs() as f64;
                    n += 1;
                }
            }
            per_pair.push(PairError {
                bracket: b,
                from_exposure: br.exposures[j - 1].0,
                to_exposure: br.exposures[j].0,
                pixels: n,
                mae8: if n > 0 { sum / n as f64 } else { 0.0 },
            });
        }
    }
    let pixels: u64 = per_pair.iter().map(|p| p.pixels).sum();
    let mae8 =
        if pixels > 0 { per_pair.iter().map(|p| p.mae8 * p.pixels as f64).sum::<f64>() / pixels as f64 } else { 0.0 };
    Ok(Validation { pairs: per_pair.len(), mae8, pixels, per_pair })
}
