//! Kim, Cho & Kim 2020 (T-RO 36(4), "Proactive camera attribute control using Bayesian
//! optimization"): each frame, a mixed image-quality metric (a gradient term and an entropy term)
//! is maximised over both camera attributes, exposure and gain, by Bayesian optimisation on images
//! synthesised from the current frame through the response: a Gaussian process (squared
//! exponential kernel, nalgebra's Cholesky) models the metric over (EV change, gain), an upper
//! confidence bound picks the next attribute pair to synthesise, and after a few evaluations the
//! best one seen is taken. Gain buys brightness at the price of noise, which the synthesis from
//! one frame cannot show: it is charged per dB (`gain_penalty`). The chosen pair goes out as one
//! exposure (time x gain), which the camera's allocation splits again. A frame that is mostly
//! clipped (mean below 0.1 or above 0.9) cannot rank its synthesised images; there it steps
//! toward mid-grey, as the Zhang 2017 baseline does.
//!
//! Deterministic: the acquisition is maximised over a fixed grid, no random numbers.

use crate::control::{Controller, Observation};
use crate::image::{level8, Image, Interpolation};
use crate::response::{Response, ResponseLut};
use crate::synth::synthesize;
use crate::Exposure;
use nalgebra::{DMatrix, DVector};

pub struct Kim {
    /// Weight of the gradient term (the entropy term has 1 - alpha).
    pub alpha: f64,
    /// Shim's gradient mapping: gradients below `delta` count as noise, `lambda` the curve.
    pub delta: f64,
    pub lambda: f64,
    /// Metric evaluations (synthesised images) per frame, the current one included.
    pub evaluations: usize,
    /// The EV changes searched per frame, +-.
    pub max_ev: f64,
    /// Gains searched, dB.
    pub max_gain_db: f64,
    /// Metric charged per dB of gain, and per clipped fraction of the synthesised image (a
    /// darker candidate made from a clipped frame shows the clipped regions flat, not lost).
    pub gain_penalty: f64,
    pub clip_penalty: f64,
    /// GP length scales (EV, dB), signal noise, UCB weight.
    pub length: (f64, f64),
    pub noise: f64,
    pub kappa: f64,
    /// Fraction of the chosen EV change taken per frame (the synthesis from one frame cannot see
    /// past its own clipping, so steps stay partial).
    pub damping: f64,
    lut: ResponseLut,
    small: Image<u16>,
    grey: Vec<f32>,
}

impl Kim {
    pub fn new(response: &Response) -> Self {
        Kim {
            alpha: 0.5,
            delta: 0.06,
            lambda: 1000.0,
            evaluations: 10,
            max_ev: 3.0,
            max_gain_db: 12.0,
            gain_penalty: 0.004,
            clip_penalty: 1.0,
            length: (1.0, 6.0),
            noise: 1e-3,
            kappa: 2.0,
            damping: 0.7,
            lut: ResponseLut::new(response),
            small: Image::new(1, 1),
            grey: Vec::new(),
        }
    }

    /// The mixed metric of `img`: alpha x mean mapped gradient + (1 - alpha) x normalised
    /// entropy of the 8-bit histogram, both in [0, 1].
    pub fn metric(&mut self, img: &Image<u16>) -> f64 {
        let (w, h) = (img.width, img.height);
        self.grey.clear();
        self.grey.extend(img.data.iter().map(|&v| v as f32 / 65535.0));
        // Shim's mapping (control::Shim::metrics): central differences normalised by their
        // largest value, below `delta` noise, above it log-compressed.
        let norm = (self.lambda * (1.0 - self.delta) + 1.0).ln();
        let max_grad = std::f64::consts::FRAC_1_SQRT_2;
        let mut grad = 0.0f64;
        let mut n = 0usize;
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let i = y * w + x;
                let gx = (self.grey[i + 1] - self.grey[i - 1]) as f64 * 0.5;
                let gy = (self.grey[i + w] - self.grey[i - w]) as f64 * 0.5;
                let m = (gx * gx + gy * gy).sqrt() / max_grad;
                if m >= self.delta {
                    grad += (self.lambda * (m - self.delta) + 1.0).ln() / norm;
                }
                n += 1;
            }
        }
        let mut hist = [0u32; 256];
        for &v in &img.data {
            hist[level8(v) as usize] += 1;
        }
        let total = img.data.len().max(1) as f64;
        let entropy: f64 = hist
            .iter()
            .filter(|&&c| c > 0)
            .map(|&c| {
                let p = c as f64 / total;
                -p * p.ln()
            })
            .sum::<f64>()
            / 256f64.ln();
        self.alpha * grad / n.max(1) as f64 + (1.0 - self.alpha) * entropy
    }

    /// The score of (EV change, gain dB) on the current (downscaled) frame at exposure `e`.
    fn score(&mut self, e: Exposure, ev: f64, gain_db: f64) -> f64 {
        let t = Exposure(e.0 * 2f64.powf(ev) * 10f64.powf(gain_db / 20.0));
        let img = synthesize(&self.lut, &self.small, e, t);
        let clipped = img.data.iter().filter(|&&v| !(256..64_250).contains(&v)).count() as f64 / img.data.len() as f64;
        self.metric(&img) - self.gain_penalty * gain_db - self.clip_penalty * clipped
    }

    /// Bayesian optimisation of the score around exposure `e`: the best (EV change, gain) seen.
    pub fn optimise(&mut self, e: Exposure) -> (f64, f64) {
        let grid: Vec<(f64, f64)> = (0..=24)
            .flat_map(|i| {
                let ev = -self.max_ev + 2.0 * self.max_ev * i as f64 / 24.0;
                (0..=4).map(move |j| (ev, j as f64 / 4.0))
            })
            .map(|(ev, gf)| (ev, gf * self.max_gain_db))
            .collect();
        // Seeds: where we are, and the two ends of the EV range.
        let mut xs: Vec<(f64, f64)> = vec![(0.0, 0.0), (-self.max_ev, 0.0), (self.max_ev, 0.0)];
        let mut ys: Vec<f64> = xs.clone().into_iter().map(|(a, b)| self.score(e, a, b)).collect();
        while xs.len() < self.evaluations.max(3) {
            let Some(next) = self.next_point(&xs, &ys, &grid) else { break };
            ys.push(self.score(e, next.0, next.1));
            xs.push(next);
        }
        let best = ys.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i);
        xs[best]
    }

    fn kernel(&self, a: (f64, f64), b: (f64, f64)) -> f64 {
        let d = ((a.0 - b.0) / self.length.0).powi(2) + ((a.1 - b.1) / self.length.1).powi(2);
        (-0.5 * d).exp()
    }

    /// The grid point of highest upper confidence bound not yet evaluated.
    fn next_point(&self, xs: &[(f64, f64)], ys: &[f64], grid: &[(f64, f64)]) -> Option<(f64, f64)> {
        let n = xs.len();
        let mean = ys.iter().sum::<f64>() / n as f64;
        let sd = (ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / n as f64).sqrt().max(1e-9);
        let y = DVector::from_iterator(n, ys.iter().map(|v| (v - mean) / sd));
        let k = DMatrix::from_fn(n, n, |i, j| self.kernel(xs[i], xs[j]) + if i == j { self.noise } else { 0.0 });
        let chol = k.cholesky()?;
        let alpha = chol.solve(&y);
        let mut best: Option<(f64, (f64, f64))> = None;
        for &g in grid {
            if xs.iter().any(|x| (x.0 - g.0).abs() < 1e-9 && (x.1 - g.1).abs() < 1e-9) {
                continue;
            }
            let ks = DVector::from_iterator(n, xs.iter().map(|&x| self.kernel(x, g)));
            let mu = ks.dot(&alpha);
            let v = chol.solve(&ks);
            let var = (1.0 - ks.dot(&v)).max(0.0);
            let ucb = mu + self.kappa * var.sqrt();
            if best.is_none_or(|(b, _)| ucb > b) {
                best = Some((ucb, g));
            }
        }
        best.map(|(_, g)| g)
    }
}

impl Controller for Kim {
    fn name(&self) -> String {
        "kim".into()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        let f = obs.frame;
        let mean = f.mean_normalised();
        if !(0.1..=0.9).contains(&mean) {
            // Mostly clipped: every image synthesised from this frame is clipped the same way, so
            // the metric cannot rank them. Step toward mid-grey instead (the guard Zhang 2017's
            // baseline has too), at most the search's range.
            let step = (0.5 / mean.max(1.0 / 255.0)).log2().clamp(-self.max_ev, self.max_ev);
            return Exposure(e.0 * 2f64.powf(step));
        }
        let (w, h) = ((f.width / 4).max(3), (f.height / 4).max(3));
        match crate::image::resize(f, w, h, Interpolation::Area) {
            Ok(s) => self.small = s,
            Err(_) => return e,
        }
        let (ev, gain_db) = self.optimise(e);
        let step = self.damping * (ev + gain_db / (20.0 * 2f64.log10()));
        Exposure(e.0 * 2f64.powf(step))
    }
}
