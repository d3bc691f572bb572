//! Importer for BorealHDR's own layout (Gamache et al., IROS 2024):
//! `SRC/<camera>/<exposure_ms>/<timestamp_ns>.png`, 16-bit PNGs of the raw 12-bit Bayer RG
//! mosaic. Images are merged in timestamp order, turned to grey by averaging `bin x bin` blocks
//! (an even block holds R, G, G, B in the mosaic's own 1:2:1 ratio, so no demosaicing is needed
//! and the pattern's phase does not matter), and written in the paper's layout with 12-bit data
//! moved to the top of 16 bits.

use crate::image::Image;
use crate::{imageio, Error, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct ImportConfig {
    pub camera: String,
    /// Block size for Bayer-to-grey binning; even, at least 2.
    pub bin: usize,
    /// A photometric calibration to copy beside cam0.txt as pcalib.txt.
    pub pcalib: Option<PathBuf>,
}

#[derive(Clone, Debug)]
pub struct ImportSummary {
    pub images: usize,
    pub exposures_ms: Vec<f64>,
    pub width: usize,
    pub height: usize,
    pub skipped: Vec<String>,
}

struct Source {
    ns: u64,
    ms: f64,
    path: PathBuf,
}

fn scan(src: &Path, camera: &str) -> Result<(Vec<Source>, Vec<String>)> {
    let cam = src.join(camera);
    let dirs = std::fs::read_dir(&cam).map_err(|e| Error::io(&cam, e))?;
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    for d in dirs {
        let d = d.map_err(|e| Error::io(&cam, e))?;
        let name = d.file_name().to_string_lossy().to_string();
        let Ok(ms) = name.parse::<f64>() else {
            skipped.push(format!("{}: not an exposure folder (name is not a number of ms)", d.path().display()));
            continue;
        };
        if !(ms > 0.0 && ms.is_finite() && d.path().is_dir()) {
            skipped.push(format!("{}: not an exposure folder", d.path().display()));
            continue;
        }
        for f in std::fs::read_dir(d.path()).map_err(|e| Error::io(d.path(), e))? {
            let f = f.map_err(|e| Error::io(d.path(), e))?;
            let p = f.path();
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            match (p.extension().and_then(|e| e.to_str()), stem.parse::<u64>()) {
                (Some("png"), Ok(ns)) => out.push(Source { ns, ms, path: p }),
                _ => skipped.push(format!("{}: not `<timestamp_ns>.png`", p.display())),
            }
        }
    }
    if out.is_empty() {
        return Err(Error::Dataset { path: cam, msg: "no `<exposure_ms>/<timestamp_ns>.png` images".into() });
    }
    out.sort_by_key(|s| s.ns);
    Ok((out, skipped))
}

/// Averages `bin x bin` blocks of a raw mosaic into a grey image; 12-bit input (max < 4096) is
/// shifted left by 4 so the result spans 16 bits.
pub fn bin_mosaic(raw: &Image<u16>, bin: usize) -> Image<u16> {
    let (w, h) = (raw.width / bin, raw.height / bin);
    let shift = if raw.data.iter().all(|&v| v < 4096) { 16.0 } else { 1.0 };
    let norm = shift / (bin * bin) as f64;
    let mut out = Image::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut s = 0u64;
            for dy in 0..bin {
                let row = raw.row(y * bin + dy);
                s += row[x * bin..(x + 1) * bin].iter().map(|&v| v as u64).sum::<u64>();
            }
            out.data[y * w + x] = (s as f64 * norm).round().min(65535.0) as u16;
        }
    }
    out
}

pub fn import(src: &Path, out: &Path, cfg: &ImportConfig, progress: &(dyn Fn() + Sync)) -> Result<ImportSummary> {
    if cfg.bin < 2 || !cfg.bin.is_multiple_of(2) {
        return Err(Error::invalid("bin", format!("{} must be even and at least 2 (whole Bayer cells)", cfg.bin)));
    }
    let (sources, skipped) = scan(src, &cfg.camera)?;
    let cam_dir = out.join("cam0");
    std::fs::create_dir_all(&cam_dir).map_err(|e| Error::io(&cam_dir, e))?;
    let sizes: Vec<Result<(usize, usize)>> = sources
        .par_iter()
        .enumerate()
        .map(|(i, s)| {
            let raw = imageio::read_u16(&s.path)?;
            let grey = bin_mosaic(&raw, cfg.bin);
            imageio::write(&cam_dir.join(format!("{i:08}.png")), &grey)?;
            progress();
            Ok((grey.width, grey.height))
        })
        .collect();
    let mut size = None;
    for (s, r) in sources.iter().zip(sizes) {
        let wh = r?;
        if *size.get_or_insert(wh) != wh {
            return Err(Error::ImageFormat {
                path: s.path.clone(),
                expected: format!(
                    "the size of the first image ({}x{} after binning)",
                    size.unwrap().0,
                    size.unwrap().1
                ),
                got: format!("{}x{}", wh.0, wh.1),
            });
        }
    }
    let mut cam0 = String::from("# image_id timestamp expo_t_us gain_db (imported from BorealHDR)\n");
    for (i, s) in sources.iter().enumerate() {
        cam0.push_str(&format!("{i} {}.{:09} {} 0\n", s.ns / 1_000_000_000, s.ns % 1_000_000_000, s.ms * 1000.0));
    }
    let p = out.join("cam0.txt");
    std::fs::write(&p, cam0).map_err(|e| Error::io(&p, e))?;
    if let Some(pc) = &cfg.pcalib {
        crate::response::Response::from_pcalib(pc)?;
        let dst = out.join("pcalib.txt");
        std::fs::copy(pc, &dst).map_err(|e| Error::io(&dst, e))?;
    }
    let mut exposures_ms: Vec<f64> = sources.iter().map(|s| s.ms).collect();
    exposures_ms.sort_by(f64::total_cmp);
    exposures_ms.dedup();
    let (width, height) = size.unwrap_or((0, 0));
    Ok(ImportSummary { images: sources.len(), exposures_ms, width, height, skipped })
}
