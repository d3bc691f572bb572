//! Exposure controllers behind one trait: the classical baselines (Built-in auto exposure,
//! Shim 2014, Zhang 2017, Zhang 2024, Fixed) here, Kim 2020 in `kim.rs`, the learned policy in the agent. Each sees the newest
//! working-size frame (and the network's stacked state) and returns the next exposure; the
//! allocation module then splits it into exposure time and gain.

use crate::dataset::Bracket;
use crate::image::{level8, Image, Interpolation};
use crate::response::{Response, ResponseLut};
use crate::synth::{choose_seed, synthesize};
use crate::{Error, Exposure, Result};
use nalgebra::{DMatrix, DVector};

/// What a controller sees each frame.
pub struct Observation<'a> {
    /// The newest frame at the working size (256x192 by default), 16-bit.
    pub frame: &'a Image<u16>,
    /// The stacked network state (oldest first), for learned controllers.
    pub stack: &'a [f32],
    /// The bracket of this moment at the working size (the sequence's own in simulation), for
    /// controllers that use one (Zhang 2024); `None` where no bracket can be had.
    pub bracket: Option<&'a Bracket>,
}

pub trait Controller: Send {
    fn name(&self) -> String;
    /// Forget per-sequence state (called at the start of a run).
    fn reset(&mut self) {}
    /// The exposure for the next frame, given the newest one and the exposure it was taken at.
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure;
    /// Whether this controller ever uses a bracket (a live camera asks `wants_bracket` only
    /// then, sparing the others its work). Default: no.
    fn takes_brackets(&self) -> bool {
        false
    }
    /// Whether the next decision wants a bracket of the moment (a live camera then captures one
    /// and passes it in `Observation::bracket`); `frame` is the newest frame. Default: never.
    fn wants_bracket(&self, _frame: &Image<u16>) -> bool {
        false
    }
}

/// A fixed exposure.
pub struct Fixed(pub Exposure);

impl Controller for Fixed {
    fn name(&self) -> String {
        format!("fixed:{}", self.0 .0)
    }
    fn next_exposure(&mut self, _: &Observation, _: Exposure) -> Exposure {
        self.0
    }
}

/// FLIR-like auto exposure: drive the mean intensity to `target` with a damped multiplicative
/// update, `e' = e * (1 + damping * (target / mean - 1))`.
pub struct BuiltIn {
    pub target: f64,
    pub damping: f64,
}

impl Default for BuiltIn {
    fn default() -> Self {
        BuiltIn { target: 0.5, damping: 0.2 }
    }
}

impl Controller for BuiltIn {
    fn name(&self) -> String {
        "builtin".into()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        // A black frame would ask for an infinite step: one 8-bit level is the floor.
        let m = obs.frame.mean_normalised().max(1.0 / 255.0);
        Exposure(e.0 * (1.0 + self.damping * (self.target / m - 1.0)))
    }
}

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

/// Splits an exposure into exposure time and analog gain: time first, up to `max_time_us`, then
/// gain up to `max_gain_db`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Allocation {
    pub min_time_us: f64,
    pub max_time_us: f64,
    pub max_gain_db: f64,
}

impl Default for Allocation {
    fn default() -> Self {
        Allocation { min_time_us: 1.0, max_time_us: 20_000.0, max_gain_db: 24.0 }
    }
}

impl Allocation {
    /// `(time_us, gain_db)` realising `e` as closely as the limits allow.
    pub fn split(&self, e: Exposure) -> (f64, f64) {
        let t = e.0.clamp(self.min_time_us, self.max_time_us);
        let g = if e.0 > t { (20.0 * (e.0 / t).log10()).min(self.max_gain_db) } else { 0.0 };
        (t, g)
    }
}

/// Builds a registered controller for a camera's response, from its argument if it takes one.
pub type Build = fn(Option<&str>, &Response) -> Result<Box<dyn Controller>>;

/// One classical controller a command line can name: a row of [`REGISTRY`].
pub struct Registered {
    /// Its name on a command line (`fixed` for `fixed:<us>`).
    pub name: &'static str,
    /// What follows `name:` for a controller that takes an argument.
    pub arg: Option<&'static str>,
    /// One line for help texts and docs.
    pub help: &'static str,
    /// Builds it for a camera of `response`, with the argument when it takes one (checked here:
    /// parsing builds it once to refuse a bad argument before anything runs).
    pub build: Build,
}

impl Registered {
    /// As a command line writes it: `builtin`, `fixed:<us>`.
    pub fn usage(&self) -> String {
        match self.arg {
            Some(a) => format!("{}:{a}", self.name),
            None => self.name.to_string(),
        }
    }
}

fn fixed(arg: Option<&str>, _: &Response) -> Result<Box<dyn Controller>> {
    let s = arg.unwrap_or_default();
    let us: f64 =
        s.parse().map_err(|_| Error::invalid("controller", format!("`fixed:{s}`: expected fixed:<exposure in µs>")))?;
    if !(us.is_finite() && us > 0.0) {
        return Err(Error::invalid("controller", format!("`fixed:{s}`: the exposure must be positive")));
    }
    Ok(Box::new(Fixed(Exposure(us))))
}

/// Every classical controller, in the order help texts list them: the one table that parsing,
/// display, each binary's `--help` and `expo bench` read. A new controller is its own file and
/// a row here.
pub const REGISTRY: &[Registered] = &[
    Registered {
        name: "builtin",
        arg: None,
        help: "FLIR-like auto-exposure: the mean intensity driven to mid-grey",
        build: |_, _| Ok(Box::new(BuiltIn::default())),
    },
    Registered {
        name: "shim",
        arg: None,
        help: "Shim, Lee & Kweon 2014: toward the gamma that maximises gradient information",
        build: |_, _| Ok(Box::new(Shim::default())),
    },
    Registered {
        name: "zhang",
        arg: None,
        help: "Zhang, Forster & Scaramuzza 2017: ascends a weighted gradient metric",
        build: |_, r| Ok(Box::new(Zhang::new(r))),
    },
    Registered {
        name: "zhang24",
        arg: None,
        help: "Zhang et al. 2024: a bracket every 15 frames and at a light step, the best of 40 candidates",
        build: |_, r| Ok(Box::new(Zhang24::new(r))),
    },
    Registered {
        name: "kim",
        arg: None,
        help: "Kim, Cho & Kim 2020: exposure and gain by Bayesian optimisation of gradient and entropy",
        build: |_, r| Ok(Box::new(crate::kim::Kim::new(r))),
    },
    Registered { name: "fixed", arg: Some("<us>"), help: "an exposure held at <us> microseconds", build: fixed },
];

/// The controllers that are not classical, for help texts: a policy file, and the camera
/// node's weights topic.
pub const LEARNED_USAGE: [(&str, &str); 2] = [
    ("policy:<file.safetensors>", "a learned policy from a file"),
    ("topic", "camera_node only: the policy the learner broadcasts (Built-in until one arrives)"),
];

/// Every controller's usage, `|`-separated (`builtin | shim | ... | topic`): help texts' line.
pub fn usage_line() -> String {
    let mut all: Vec<String> = REGISTRY.iter().map(Registered::usage).collect();
    all.extend(LEARNED_USAGE.iter().map(|(u, _)| u.to_string()));
    all.join(" | ")
}

/// A help text naming every controller, one a line, for `--help`.
pub fn help_text(lead: &str) -> String {
    let mut lines = vec![lead.to_string()];
    lines.extend(REGISTRY.iter().map(|r| format!("  {:<28}{}", r.usage(), r.help)));
    lines.extend(LEARNED_USAGE.iter().map(|(u, h)| format!("  {u:<28}{h}")));
    lines.join("\n")
}

/// A controller as a command line names it: a row of [`REGISTRY`] (with its argument),
/// `policy:<file.safetensors>` (a learned policy, built by the policy crates) or `topic` (the
/// camera node following the weights topic). The one parser every command shares.
#[derive(Clone, Debug, PartialEq)]
pub enum ControllerSpec {
    Classical { name: &'static str, arg: Option<String> },
    Policy(std::path::PathBuf),
    Topic,
}

impl std::str::FromStr for ControllerSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        if s == "topic" {
            return Ok(ControllerSpec::Topic);
        }
        if let Some(file) = s.strip_prefix("policy:").filter(|f| !f.is_empty()) {
            return Ok(ControllerSpec::Policy(file.into()));
        }
        let (name, arg) = match s.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (s, None),
        };
        let known = || format!("unknown controller `{s}`; known: {}", usage_line().replace(" | ", ", "));
        let r = REGISTRY.iter().find(|r| r.name == name).ok_or_else(|| Error::invalid("controller", known()))?;
        match (r.arg, arg) {
            (None, None) => {}
            (Some(_), Some(_)) => {
                (r.build)(arg, &Response::linear())?;
            }
            (None, Some(_)) => {
                return Err(Error::invalid("controller", format!("`{s}`: {name} takes no argument")));
            }
            (Some(a), None) => {
                return Err(Error::invalid("controller", format!("`{s}`: expected {name}:{a}")));
            }
        }
        Ok(ControllerSpec::Classical { name: r.name, arg: arg.map(str::to_string) })
    }
}

impl std::fmt::Display for ControllerSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ControllerSpec::Classical { name, arg: None } => write!(f, "{name}"),
            ControllerSpec::Classical { name, arg: Some(a) } => write!(f, "{name}:{a}"),
            ControllerSpec::Policy(p) => write!(f, "policy:{}", p.display()),
            ControllerSpec::Topic => write!(f, "topic"),
        }
    }
}

impl ControllerSpec {
    /// The classical controller this names; `None` for a policy or the topic.
    pub fn classical(&self, response: &Response) -> Option<Box<dyn Controller>> {
        let ControllerSpec::Classical { name, arg } = self else { return None };
        let r = REGISTRY.iter().find(|r| r.name == *name)?;
        // The argument was checked when the spec was parsed.
        (r.build)(arg.as_deref(), response).ok()
    }
}

/// A classical controller from its command-line name (a row of [`REGISTRY`]).
pub fn classical(spec: &str, response: &Response) -> Result<Box<dyn Controller>> {
    let s: ControllerSpec = spec.parse()?;
    s.classical(response).ok_or_else(|| Error::invalid("controller", format!("`{spec}` is not a classical controller")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allocation_uses_time_first_then_gain() {
        let a = Allocation::default();
        assert_eq!(a.split(Exposure(5000.0)), (5000.0, 0.0));
        let (t, g) = a.split(Exposure(200_000.0));
        assert_eq!(t, 20_000.0);
        assert!((g - 20.0).abs() < 1e-9);
        let (t, g) = a.split(Exposure(2.0e6));
        assert_eq!((t, g), (20_000.0, 24.0));
    }

    #[test]
    fn builtin_moves_toward_the_target() {
        let mut c = BuiltIn::default();
        let dark = Image::from_vec(4, 4, vec![10_000u16; 16]).unwrap();
        let bright = Image::from_vec(4, 4, vec![60_000u16; 16]).unwrap();
        let e = Exposure(1000.0);
        assert!(c.next_exposure(&Observation { frame: &dark, stack: &[], bracket: None }, e).0 > 1000.0);
        assert!(c.next_exposure(&Observation { frame: &bright, stack: &[], bracket: None }, e).0 < 1000.0);
    }

    #[test]
    fn unknown_controllers_are_named() {
        let r = Response::linear();
        let e = classical("magic", &r).err().unwrap().to_string();
        assert!(e.contains("unknown controller `magic`"), "{e}");
        assert!(classical("fixed:abc", &r).is_err());
        assert!(classical("fixed:-3", &r).is_err());
        assert!(classical("fixed:2500", &r).is_ok());
        assert!(classical("fixed", &r).is_err() && classical("builtin:3", &r).is_err());
    }

    #[test]
    fn every_registered_controller_parses_builds_and_prints_as_written() {
        let r = Response::linear();
        for c in REGISTRY {
            let text = match c.arg {
                Some(_) => format!("{}:2500", c.name),
                None => c.name.to_string(),
            };
            let spec: ControllerSpec = text.parse().unwrap();
            assert_eq!(spec.to_string(), text);
            assert!(spec.classical(&r).is_some(), "{text} builds");
            assert!(usage_line().contains(&c.usage()) && help_text("x").contains(c.help));
        }
        assert_eq!("topic".parse::<ControllerSpec>().unwrap(), ControllerSpec::Topic);
        assert!(matches!("policy:a.safetensors".parse::<ControllerSpec>().unwrap(), ControllerSpec::Policy(_)));
    }
}
