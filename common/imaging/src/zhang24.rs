//! Zhang et al. 2024.

use crate::control::{Controller, Observation};
use crate::dataset::Bracket;
use crate::image::{Image, Interpolation};
use crate::response::{Response, ResponseLut};
use crate::synth::{choose_seed, synthesize};
use crate::zhang::Zhang;
use crate::Exposure;

/// Zhang et al. 2024 (ICRA, "An image acquisition scheme for visual odometry based on image
/// bracketing and online attribute control"): every `period` frames, and at once when the
/// brightness leaves what the last choice predicted by more than `trigger` (a light step), it
/// takes the bracket of the moment, synthesises the frame at each of `candidates` exposures
/// (log-spaced over `range`) from the bracket's nearest seed through the response, scores each
/// with Zhang 2017's weighted gradient metric less a saturation penalty (and a prior toward
/// mid-grey, `grey_width`), and jumps to the best in one step: the paper's fastest reaction. In between, online control holds the brightness that
/// choice predicted (a damped multiplicative step, as Built-in does toward its target). Without
/// a bracket it is that online control alone, around mid-grey. Candidates are scored at a
/// quarter of the working size (64x48 for 256x192).
pub struct Zhang24 {
    pub period: usize,
    pub trigger: f64,
    pub candidates: usize,
    /// Exposures searched, the product of time (µs) and gain.
    pub range: (f64, f64),
    pub damping: f64,
    /// Score = metric x (1 - w_saturation x clipped fraction) x exp(-((mean - 0.5) / grey_width)^2).
    pub w_saturation: f64,
    /// Width of the prior toward mid-grey (our addition: without it the metric's optimum sits at
    /// a mean of 0.62-0.70 on our scenes, brighter than every other method's target).
    pub grey_width: f64,
    metric: Zhang,
    lut: ResponseLut,
    since: usize,
    predicted: Option<f64>,
    seeds: Vec<Image<u16>>,
}

impl Zhang24 {
    pub fn new(response: &Response) -> Self {
        Zhang24 {
            period: 15,
            trigger: 0.15,
            candidates: 40,
            range: (20.0, 320_000.0),
            damping: 0.3,
            w_saturation: 2.0,
            grey_width: 0.15,
            metric: Zhang::new(response),
            lut: ResponseLut::new(response),
            since: 0,
            predicted: None,
            seeds: Vec::new(),
        }
    }

    /// The best exposure for `b` and the mean brightness its synthesised frame has; none for an
    /// empty or malformed bracket.
    pub fn choose(&mut self, b: &Bracket) -> Option<(Exposure, f64)> {
        if b.images.is_empty() || b.images.len() != b.exposures.len() {
            return None;
        }
        self.seeds.clear();
        for img in &b.images {
            let (w, h) = ((img.width / 4).max(3), (img.height / 4).max(3));
            self.seeds.push(crate::image::resize(img, w, h, Interpolation::Area).ok()?);
        }
        let (lo, hi) = self.range;
        let n = self.candidates.max(2);
        let mut best: Option<(f64, Exposure, f64)> = None;
        for k in 0..n {
            let t = Exposure(lo * (hi / lo).powf(k as f64 / (n - 1) as f64));
            let s = choose_seed(&b.exposures, t);
            let img = synthesize(&self.lut, &self.seeds[s], b.exposures[s], t);
            let (m, _) = self.metric.metric(&img);
            let clipped =
                img.data.iter().filter(|&&v| !(256..64_250).contains(&v)).count() as f64 / img.data.len() as f64;
            let mean = img.mean_normalised();
            let prior = (-((mean - 0.5) / self.grey_width).powi(2)).exp();
            let score = m * (1.0 - self.w_saturation * clipped) * prior;
            if best.is_none_or(|(bs, _, _)| score > bs) {
                best = Some((score, t, mean));
            }
        }
        best.map(|(_, t, mean)| (t, mean))
    }
}

impl Zhang24 {
    /// A bracket decision is due `since` frames after the last one at brightness `mean`.
    fn due(&self, since: usize, mean: f64) -> bool {
        match self.predicted {
            None => true,
            Some(p) => since >= self.period || (mean - p).abs() > self.trigger,
        }
    }
}

impl Controller for Zhang24 {
    fn name(&self) -> String {
        "zhang24".into()
    }
    fn reset(&mut self) {
        (self.since, self.predicted) = (0, None);
    }
    fn takes_brackets(&self) -> bool {
        true
    }
    fn wants_bracket(&self, frame: &Image<u16>) -> bool {
        self.due(self.since + 1, frame.mean_normalised())
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        self.since += 1;
        let mean = obs.frame.mean_normalised();
        if self.due(self.since, mean) {
            if let Some((t, m)) = obs.bracket.and_then(|b| self.choose(b)) {
                (self.since, self.predicted) = (0, Some(m));
                return t;
            }
        }
        let target = self.predicted.unwrap_or(0.5);
        Exposure(e.0 * (1.0 + self.damping * (target / mean.max(1.0 / 255.0) - 1.0)))
    }
}
