//! Response calibration from brackets: Debevec & Malik (SIGGRAPH 1997). Solves, in the least
//! squares sense, for the inverse response `g(z)` at the 256 levels and the log irradiance
//! `ln E_i` of sampled pixels:
//!
//! `sum_ij w(z_ij) [g(z_ij) - ln E_i - ln e_j]^2 + lambda sum_z w(z) [g(z-1) - 2 g(z) + g(z+1)]^2`
//!
//! with `g(128) = 0` fixing the free offset, `w` the hat weight, clipped levels (0 and 255)
//! left out. The per-sample unknowns are eliminated exactly (Schur complement), leaving a dense
//! 256x256 system solved by Cholesky.

use imaging::dataset::Sequence;
use imaging::image::{level8, resize, Interpolation};
use imaging::response::{Response, LEVELS};
use imaging::{Error, Result};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// Calibration settings.
#[derive(Clone, Debug)]
pub struct CalibrateConfig {
    /// Pixel locations sampled per bracket.
    pub samples_per_bracket: usize,
    /// At most this many brackets are used, evenly spread over the sequence.
    pub max_brackets: usize,
    /// Smoothness weight, per data row (scaled by the number of observations / 256).
    pub lambda: f64,
    /// Images are reduced to this width first (averages noise, keeps it fast).
    pub work_width: usize,
    pub seed: u64,
}

impl Default for CalibrateConfig {
    fn default() -> Self {
        CalibrateConfig { samples_per_bracket: 400, max_brackets: 30, lambda: 50.0, work_width: 160, seed: 1 }
    }
}

/// A calibrated response and how it was obtained.
#[derive(Debug)]
pub struct Calibration {
    pub response: Response,
    /// Observations (sample x exposure) that entered the fit.
    pub observations: usize,
    pub samples: usize,
    /// Levels raised to keep the curve strictly increasing after the fit.
    pub monotone_fixes: usize,
}

fn weight(z: u8) -> f64 {
    let z = z as f64;
    if z <= 127.5 {
        z + 1.0
    } else {
        256.0 - z
    }
}

/// Fits a response to the brackets of `seq`.
pub fn calibrate(seq: &Sequence, cfg: &CalibrateConfig) -> Result<Calibration> {
    let n_br = seq.len();
    if n_br == 0 {
        return Err(Error::Dataset { path: seq.dir.clone(), msg: "no full bracket to calibrate from".into() });
    }
    let used: Vec<usize> = if n_br <= cfg.max_brackets {
        (0..n_br).collect()
    } else {
        (0..cfg.max_brackets).map(|i| i * n_br / cfg.max_brackets).collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    // Each sample: its 8-bit level in every image of its bracket, and the bracket's log exposures.
    let mut obs: Vec<(Vec<u8>, Vec<f64>)> = Vec::new();
    for &b in &used {
        let br = seq.load_bracket(b, None)?;
        let (w0, h0) = (br.images[0].width, br.images[0].height);
        let w = cfg.work_width.min(w0);
        let h = (h0 * w / w0).max(1);
        let small: Vec<_> =
            br.images.iter().map(|im| resize(im, w, h, Interpolation::Area)).collect::<Result<Vec<_>>>()?;
        let ln_e: Vec<f64> = br.exposures.iter().map(|e| e.ln()).collect();
        // Stratify by the middle exposure's level so every part of the curve gets samples.
        let mid = &small[small.len() / 2];
        let mut by_level: Vec<Vec<usize>> = vec![Vec::new(); 16];
        for (p, &v) in mid.data.iter().enumerate() {
            by_level[(v >> 12) as usize].push(p);
        }
        let per_bin = cfg.samples_per_bracket.div_ceil(16);
        for bin in &by_level {
            for _ in 0..per_bin.min(bin.len()) {
                let p = bin[rng.gen_range(0..bin.len())];
                let z: Vec<u8> = small.iter().map(|im| level8(im.data[p])).collect();
                obs.push((z, ln_e.clone()));
            }
        }
    }
    // Normal equations [A B; B^T D] [g; lnE] = [a; d]. Each ln E_i meets only its own few
    // levels, so D is diagonal and the system reduces exactly to 256 unknowns through the Schur
    // complement S = A - B D^-1 B^T (sample count only costs time linearly).
    let n = obs.len();
    let mut s_mat = DMatrix::<f64>::zeros(LEVELS, LEVELS);
    let mut rhs = DVector::<f64>::zeros(LEVELS);
    let mut rows = 0usize;
    for (zs, ln_e) in &obs {
        // This sample's column of B (sparse: level -> coefficient), D_ii and d_i.
        let mut col: Vec<(usize, f64)> = Vec::with_capacity(zs.len());
        let (mut dii, mut di) = (0.0, 0.0);
        for (&z, &le) in zs.iter().zip(ln_e) {
            if z == 0 || z == 255 {
                continue;
            }
            // Row: sqrt(w) * (g[z] - lnE_i) = sqrt(w) * ln e_j
            let w = weight(z);
            let zi = z as usize;
            s_mat[(zi, zi)] += w;
            rhs[zi] += w * le;
            match col.iter_mut().find(|(k, _)| *k == zi) {
                Some((_, c)) => *c -= w,
                None => col.push((zi, -w)),
            }
            dii += w;
            di -= w * le;
            rows += 1;
        }
        if dii > 0.0 {
            for &(a, ca) in &col {
                rhs[a] -= ca * di / dii;
                for &(b, cb) in &col {
                    s_mat[(a, b)] -= ca * cb / dii;
                }
            }
        }
    }
    if rows < LEVELS {
        return Err(Error::Dataset {
            path: seq.dir.clone(),
            msg: format!("only {rows} unclipped observations; the brackets are too dark or too bright to calibrate"),
        });
    }
    let lambda = cfg.lambda * rows as f64 / LEVELS as f64;
    for z in 1..LEVELS - 1 {
        let w = lambda * weight(z as u8);
        let idx = [z - 1, z, z + 1];
        let coef = [1.0, -2.0, 1.0];
        for a in 0..3 {
            for b in 0..3 {
                s_mat[(idx[a], idx[b])] += w * coef[a] * coef[b];
            }
        }
    }
    // g(128) = 0, as a stiff row.
    s_mat[(128, 128)] += 1e6;
    let chol = s_mat
        .cholesky()
        .ok_or_else(|| Error::Dataset { path: seq.dir.clone(), msg: "calibration system is singular".into() })?;
    let x = chol.solve(&rhs);
    let mut g: Vec<f64> = (0..LEVELS).map(|z| x[z]).collect();
    let mut fixes = 0;
    for z in 1..LEVELS {
        if g[z] <= g[z - 1] {
            g[z] = g[z - 1] + 1e-4;
            fixes += 1;
        }
    }
    let response = Response::from_samples(g, Path::new("<calibration>"))?;
    Ok(Calibration { response, observations: rows, samples: n, monotone_fixes: fixes })
}
