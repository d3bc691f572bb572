//! Zhang, Forster & Scaramuzza 2017.

use crate::control::{Controller, Observation};
use crate::image::{level8, Image};
use crate::response::Response;
use crate::Exposure;

/// Zhang, Forster & Scaramuzza 2017: ascend a weighted gradient metric through the camera
/// response. Pixels are ranked by gradient `G = Ix^2 + Iy^2` (Scharr) and weighted by a sine
/// bump peaking at percentile `p` with steepness `k`; the metric's derivative with respect to
/// log exposure follows from `dI/dln t = 1 / g'(I)`. Saturated pixels push exposure down; very
/// dark or bright frames fall back to a mean-brightness step.
pub struct Zhang {
    pub p: f64,
    pub k: f64,
    /// Step gain on the relative metric derivative, per frame.
    pub gain: f64,
    /// Largest step, EV per frame.
    pub max_step_ev: f64,
    /// Weight of the saturation compensation (per saturated fraction).
    pub w_saturation: f64,
    /// `1 / g'(I)` per 8-bit level, with g the log-irradiance response.
    inv_slope: [f32; 256],
    grey: Vec<f32>,
    deriv: Vec<f32>,
    pairs: Vec<(f32, f32)>,
}

impl Zhang {
    pub fn new(response: &Response) -> Self {
        let g = response.samples();
        let mut inv_slope = [0f32; 256];
        for (z, v) in inv_slope.iter_mut().enumerate() {
            let (a, b) = if z == 255 { (254, 255) } else { (z, z + 1) };
            // g' with respect to I in [0, 1]: 255 * (g[b] - g[a]).
            *v = (1.0 / (255.0 * (g[b] - g[a]))) as f32;
        }
        Zhang {
            p: 0.7,
            k: 5.0,
            gain: 0.5,
            max_step_ev: 1.0,
            w_saturation: 6.0,
            inv_slope,
            grey: Vec::new(),
            deriv: Vec::new(),
            pairs: Vec::new(),
        }
    }

    fn scharr(img: &[f32], w: usize, i: usize) -> (f32, f32) {
        let gx = 3.0 * (img[i - w + 1] - img[i - w - 1])
            + 10.0 * (img[i + 1] - img[i - 1])
            + 3.0 * (img[i + w + 1] - img[i + w - 1]);
        let gy = 3.0 * (img[i + w - 1] - img[i - w - 1])
            + 10.0 * (img[i + w] - img[i - w])
            + 3.0 * (img[i + w + 1] - img[i - w + 1]);
        (gx / 32.0, gy / 32.0)
    }

    /// The weighted metric and its derivative with respect to ln(exposure).
    pub fn metric(&mut self, frame: &Image<u16>) -> (f64, f64) {
        let (w, h) = (frame.width, frame.height);
        self.grey.clear();
        self.deriv.clear();
        for &v in &frame.data {
            let z = level8(v) as usize;
            self.grey.push(v as f32 / 65535.0);
            // Clipped pixels do not change with exposure.
            self.deriv.push(if z >= 254 || z == 0 { 0.0 } else { self.inv_slope[z] });
        }
        self.pairs.clear();
        for y in 1..h.saturating_sub(1) {
            for x in 1..w - 1 {
                let i = y * w + x;
                let (ix, iy) = Self::scharr(&self.grey, w, i);
                let (dx, dy) = Self::scharr(&self.deriv, w, i);
                self.pairs.push((ix * ix + iy * iy, 2.0 * (ix * dx + iy * dy)));
            }
        }
        self.pairs.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let s = self.pairs.len();
        if s == 0 {
            return (0.0, 0.0);
        }
        let peak = ((self.p * s as f64) as usize).clamp(1, s - 1);
        let (mut m, mut dm, mut wsum) = (0.0f64, 0.0f64, 0.0f64);
        for (i, &(g, dg)) in self.pairs.iter().enumerate() {
            let arg = if i <= peak {
                std::f64::consts::FRAC_PI_2 * i as f64 / peak as f64
            } else {
                std::f64::consts::FRAC_PI_2 - std::f64::consts::FRAC_PI_2 * (i - peak) as f64 / (s - peak) as f64
            };
            let wgt = arg.sin().powf(self.k);
            m += wgt * g as f64;
            dm += wgt * dg as f64;
            wsum += wgt;
        }
        (m / wsum, dm / wsum)
    }
}

impl Controller for Zhang {
    fn name(&self) -> String {
        "zhang".into()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        let mean = obs.frame.mean_normalised();
        let max_step = self.max_step_ev * std::f64::consts::LN_2;
        if !(0.1..=0.9).contains(&mean) {
            // Too dark or too bright for gradients to mean anything: step toward mid-grey.
            let step = (0.5 / mean.max(1.0 / 255.0)).ln().clamp(-max_step, max_step);
            return Exposure(e.0 * step.exp());
        }
        let (m, dm) = self.metric(obs.frame);
        let saturated = obs.frame.data.iter().filter(|&&v| v >= 64_250).count() as f64 / obs.frame.data.len() as f64;
        let step = self.gain * dm / m.max(1e-12) - self.w_saturation * saturated;
        Exposure(e.0 * step.clamp(-max_step, max_step).exp())
    }
}
