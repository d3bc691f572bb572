//! Shim, Lee & Kweon 2014.

use crate::builtin::BuiltIn;
use crate::control::{Controller, Observation};
use crate::image::{level8, Image};
use crate::Exposure;
use nalgebra::{DMatrix, DVector};

/// Shim, Lee & Kweon 2014: pick the gamma that maximises a gradient-information metric, then
/// move exposure toward it.
pub struct Shim {
    pub gammas: Vec<f64>,
    pub delta: f64,
    pub lambda: f64,
    pub kp: f64,
    /// Per gamma, the 8-bit lookup `(z/255)^gamma`.
    luts: Vec<[f32; 256]>,
    grey: Vec<f32>,
}

impl Default for Shim {
    fn default() -> Self {
        Self::new(vec![1.0 / 1.9, 1.0 / 1.5, 1.0 / 1.2, 1.0, 1.2, 1.5, 1.9], 0.06, 1000.0, 0.2)
    }
}

impl Shim {
    pub fn new(gammas: Vec<f64>, delta: f64, lambda: f64, kp: f64) -> Self {
        let luts = gammas
            .iter()
            .map(|&g| {
                let mut l = [0f32; 256];
                for (z, v) in l.iter_mut().enumerate() {
                    *v = (z as f64 / 255.0).powf(g) as f32;
                }
                l
            })
            .collect();
        Shim { gammas, delta, lambda, kp, luts, grey: Vec::new() }
    }

    /// `M(gamma)` for every gamma: sum over pixels with normalised gradient magnitude `m >= delta`
    /// of `log(lambda (m - delta) + 1) / log(lambda (1 - delta) + 1)`. Gradients are central
    /// differences of intensities in [0, 1], normalised by their largest possible value.
    pub fn metrics(&mut self, frame: &Image<u16>) -> Vec<f64> {
        let (w, h) = (frame.width, frame.height);
        let norm = ((self.lambda * (1.0 - self.delta)) + 1.0).ln();
        let (delta, lambda) = (self.delta as f32, self.lambda as f32);
        let max_grad = std::f32::consts::FRAC_1_SQRT_2;
        let mut out = Vec::with_capacity(self.luts.len());
        for lut in &self.luts {
            self.grey.clear();
            self.grey.extend(frame.data.iter().map(|&v| lut[level8(v) as usize]));
            let g = &self.grey;
            let mut sum = 0f64;
            for y in 1..h.saturating_sub(1) {
                for x in 1..w - 1 {
                    let i = y * w + x;
                    let gx = 0.5 * (g[i + 1] - g[i - 1]);
                    let gy = 0.5 * (g[i + w] - g[i - w]);
                    let m = (gx * gx + gy * gy).sqrt() / max_grad;
                    if m >= delta {
                        sum += (lambda * (m - delta) + 1.0).ln() as f64;
                    }
                }
            }
            out.push(sum / norm);
        }
        out
    }

    /// The maximising gamma of a 5th-order least-squares polynomial through `M(gamma)`.
    pub fn best_gamma(&self, metrics: &[f64]) -> f64 {
        let n = self.gammas.len();
        let deg = 5.min(n - 1);
        let a = DMatrix::from_fn(n, deg + 1, |r, c| self.gammas[r].powi(c as i32));
        let b = DVector::from_column_slice(metrics);
        let scale = b.amax().max(1e-12);
        let coef = match a.clone().svd(true, true).solve(&(b / scale), 1e-12) {
            Ok(c) => c,
            Err(_) => return 1.0,
        };
        let (lo, hi) = self.gammas.iter().fold((f64::MAX, f64::MIN), |(l, h), &g| (l.min(g), h.max(g)));
        let mut best = (f64::MIN, 1.0);
        for k in 0..=1000 {
            let g = lo + (hi - lo) * k as f64 / 1000.0;
            let v: f64 = (0..=deg).map(|c| coef[c] * g.powi(c as i32)).sum();
            if v > best.0 {
                best = (v, g);
            }
        }
        best.1
    }
}

impl Controller for Shim {
    fn name(&self) -> String {
        "shim".into()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        let m = self.metrics(obs.frame);
        if m.iter().all(|&v| v <= 0.0) {
            // No gradient at any gamma (a black or white frame): fall back to brightness.
            return BuiltIn::default().next_exposure(obs, e);
        }
        let g = self.best_gamma(&m);
        let alpha = if g >= 1.0 { 0.5 } else { 1.0 };
        Exposure(e.0 * (1.0 + alpha * self.kp * (1.0 - g)))
    }
}
