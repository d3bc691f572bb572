//! The stages of the frame loop: what a frame does to the exposure. [`Stages`] is the list a
//! frame goes through: first the stages that may [`Claim`] it (data collection's bursts,
//! `collect::Collector`), then the controlling [`Stage`]: either control (the `ControlStep`
//! with the running policy or a classical controller, and the live bracket a controller such
//! as Zhang 2024 asks for) or bracket capture (the paper's five exposures in turn, each frame
//! kept once it shows the one asked for). No camera, no bus, no clock: the loop tells them the
//! time ([`Now`]).

use crate::source::Arrival;
use imaging::control::Allocation;
use imaging::Exposure;
use policy::step::{ControlStep, StepOut};
use policy::PolicyController as Policy;

/// The paper's bracket: 50 µs, 200 µs, 1 ms, 5 ms, 20 ms.
pub const BRACKET_US: [f64; 5] = [50.0, 200.0, 1000.0, 5000.0, 20_000.0];

/// How close a frame's exposure must be to the one asked for to count as taken with it: the
/// camera rounds to its increments.
pub const BRACKET_TOLERANCE: f64 = 0.02;

/// Frames a live bracket may take before it is given up (a camera that cannot show one of the
/// exposures within the tolerance).
pub const BRACKET_MAX_FRAMES: usize = 4 * BRACKET_US.len();

/// Bracketing capture as a state machine: hold an exposure until a frame shows it (by its
/// chunk data, or by the command that applied to it), record that frame, move to the next
/// exposure of the cycle. No camera, no clock: `frame` is told each frame's exposure.
#[derive(Clone, Debug)]
pub struct Bracketer {
    exposures: Vec<f64>,
    slot: usize,
}

impl Bracketer {
    /// Starts at the first exposure, which the caller writes before the first frame.
    pub fn new(exposures: &[f64]) -> Self {
        assert!(!exposures.is_empty(), "a bracket has at least one exposure");
        Bracketer { exposures: exposures.to_vec(), slot: 0 }
    }

    /// The exposure to hold now, µs.
    pub fn exposure(&self) -> f64 {
        self.exposures[self.slot]
    }

    /// A frame taken at `shown_us` arrived. `Some(us)`: record it as taken at `us` (it is the
    /// exposure asked for); the exposure to write next is then `exposure()`. `None`: let it
    /// pass (it still shows an earlier setting).
    pub fn frame(&mut self, shown_us: f64) -> Option<f64> {
        let want = self.exposure();
        if (shown_us - want).abs() > BRACKET_TOLERANCE * want {
            return None;
        }
        self.slot = (self.slot + 1) % self.exposures.len();
        Some(shown_us)
    }
}

/// A bracket captured live for a controller that asks for one (Zhang 2024): the paper's five
/// exposures at 0 dB, each held until a frame shows it, that frame kept. No camera, no clock.
pub struct LiveBracket {
    bracketer: Bracketer,
    bracket: imaging::dataset::Bracket,
    frames: usize,
}

/// What a frame did to a live bracket.
pub enum BracketStep {
    /// Hold this exposure (µs, 0 dB) for the next frame.
    Hold(f64),
    Done(imaging::dataset::Bracket),
    /// `BRACKET_MAX_FRAMES` passed without every exposure shown.
    GaveUp,
}

impl Default for LiveBracket {
    fn default() -> Self {
        Self::new()
    }
}

impl LiveBracket {
    pub fn new() -> Self {
        LiveBracket {
            bracketer: Bracketer::new(&BRACKET_US),
            bracket: imaging::dataset::Bracket { exposures: Vec::new(), images: Vec::new(), timestamp: 0.0 },
            frames: 0,
        }
    }

    /// The first exposure to write, µs.
    pub fn first(&self) -> f64 {
        self.bracketer.exposure()
    }

    /// A frame shown at (`shown_us`, `shown_db`) arrived; `image` makes the copy to keep when it
    /// is the one asked for.
    pub fn frame(
        &mut self,
        shown_us: f64,
        shown_db: f64,
        image: impl FnOnce() -> imaging::Result<imaging::Image<u16>>,
    ) -> imaging::Result<BracketStep> {
        self.frames += 1;
        if shown_db.abs() < 0.1 {
            if let Some(us) = self.bracketer.frame(shown_us) {
                self.bracket.images.push(image()?);
                self.bracket.exposures.push(Exposure(us));
                if self.bracket.images.len() == BRACKET_US.len() {
                    return Ok(BracketStep::Done(std::mem::replace(&mut self.bracket, Self::new().bracket)));
                }
            }
        }
        if self.frames >= BRACKET_MAX_FRAMES {
            return Ok(BracketStep::GaveUp);
        }
        Ok(BracketStep::Hold(self.bracketer.exposure()))
    }
}

/// What a frame does to the exposure.
#[allow(clippy::large_enum_variant)] // one per run, made once, never moved in the loop
pub enum Stage {
    /// Exposure control: the step, the policy steering it (none: the classical controller, or
    /// Built-in until a policy comes), and a bracket being captured for the controller.
    Control { step: ControlStep, policy: Option<Policy>, live: Option<LiveBracket>, brackets: u64 },
    /// Bracket capture for a dataset: only frames at the exposure asked for pass.
    Capture(Bracketer),
}

impl Stage {
    /// The setting before the first frame.
    pub fn first_setting(&self) -> (f64, f64) {
        match self {
            Stage::Control { step, .. } => (step.alloc.split(Exposure(5000.0)).0, 0.0),
            Stage::Capture(b) => (b.exposure(), 0.0),
        }
    }

    /// Frames to wait past the command latency before a frame without chunk data counts as
    /// taken with a command: one for a capture (a command landing while a frame starts cannot
    /// mislabel it), none for control.
    pub fn hold(&self) -> u64 {
        matches!(self, Stage::Capture(_)) as u64
    }

    /// The version of the policy steering the camera, if one does.
    pub fn policy_version(&self) -> Option<u64> {
        match self {
            Stage::Control { policy, .. } => policy.as_ref().map(|p| p.version),
            Stage::Capture(_) => None,
        }
    }

    /// The control step (for the preview); none while capturing.
    pub fn control(&self) -> Option<&ControlStep> {
        match self {
            Stage::Control { step, .. } => Some(step),
            Stage::Capture(_) => None,
        }
    }

    /// Brackets captured for the controller so far.
    pub fn brackets(&self) -> u64 {
        match self {
            Stage::Control { brackets, .. } => *brackets,
            Stage::Capture(_) => 0,
        }
    }

    /// Moves a validated policy in between two frames; returns the one it replaces (to be
    /// dropped after the frame, off the critical path). A capture takes no policy.
    pub fn swap_in(&mut self, p: Policy) -> Option<Policy> {
        let Stage::Control { step, policy, .. } = self else { return Some(p) };
        if !step.fits(&p) {
            tracing::info!(
                "policy v{} takes {} frames of {}x{}: the stack starts over",
                p.version,
                p.net.frames,
                p.net.input,
                p.net.input
            );
            step.refit(p.net.input, p.net.frames);
        }
        policy.replace(p)
    }

    /// One frame in; the setting to command next out (`time_us`, `gain_db` before rounding) with
    /// what the frame showed. `None`: the frame passes (a capture still waiting for the
    /// exposure it asked for); nothing is commanded and nothing recorded.
    pub fn process(&mut self, f: &Arrival) -> imaging::Result<Option<StepOut>> {
        let image = &f.frame.image;
        let (shown_us, shown_db) = (f.shown.exposure_us, f.shown.gain_db);
        match self {
            Stage::Capture(b) => {
                if b.frame(shown_us).is_none() {
                    return Ok(None);
                }
                let mean = image.mean_normalised();
                Ok(Some(StepOut { time_us: b.exposure(), gain_db: 0.0, mean, under: 0.0, over: 0.0 }))
            }
            Stage::Control { step, policy, live, brackets } => {
                let e = Exposure(shown_us * 10f64.powf(shown_db / 20.0));
                let held = |us: f64| StepOut {
                    time_us: us,
                    gain_db: 0.0,
                    mean: image.mean_normalised(),
                    ..StepOut::default()
                };
                let out = match live.as_mut() {
                    // A controller's bracket (Zhang 2024) is being captured; its frames still go out.
                    Some(b) => match b.frame(shown_us, shown_db, || step.bracket_frame(image))? {
                        BracketStep::Hold(us) => held(us),
                        BracketStep::Done(bracket) => {
                            *live = None;
                            *brackets += 1;
                            step.step_with(image, e, policy.as_mut(), Some(&bracket))?
                        }
                        BracketStep::GaveUp => {
                            *live = None;
                            tracing::warn!("a bracket took over {BRACKET_MAX_FRAMES} frames; given up");
                            step.step(image, e, policy.as_mut())?
                        }
                    },
                    None if step.wants_bracket(image, policy.is_some())? => {
                        let b = LiveBracket::new();
                        let first = b.first();
                        *live = Some(b);
                        held(first)
                    }
                    None => step.step(image, e, policy.as_mut())?,
                };
                Ok(Some(out))
            }
        }
    }
}

/// What the loop tells a claiming stage with each frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Now {
    /// Seconds since the node started, and the wall clock (ms since 1970, for names).
    pub seconds: f64,
    pub unix_ms: u64,
    /// The setting the camera runs now (time µs, gain dB): what to go back to.
    pub setting: (f64, f64),
    /// The version of the policy steering the camera, if one does.
    pub policy_version: Option<u64>,
}

/// A stage ahead of the controller that may take a frame for itself.
pub trait Claim: Send {
    /// The command-to-frame latency measured at start-up, frames.
    fn set_latency(&mut self, frames: u64);
    /// One frame in. `Some(out)`: the frame is this stage's (command `out`; the stages after it
    /// do not see it). The flag: whether the frame was taken for it (also on frames it lets
    /// through, such as the tail of a burst still at its exposures).
    fn claim(&mut self, f: &Arrival, now: &Now) -> (Option<StepOut>, bool);
    /// At the end of the run.
    fn finish(&mut self);
}

/// The stages a frame goes through, in order: the claims, then the controlling stage.
pub struct Stages {
    claims: Vec<Box<dyn Claim>>,
    /// The controlling stage (policies swap into it; the loop's figures come from it).
    pub main: Stage,
}

impl Stages {
    /// `main` alone.
    pub fn new(main: Stage) -> Self {
        Stages { claims: Vec::new(), main }
    }

    /// A stage ahead of the ones already claiming.
    pub fn claim_first(&mut self, c: Box<dyn Claim>) {
        self.claims.push(c);
    }

    /// Tells every claiming stage the command latency.
    pub fn set_latency(&mut self, frames: u64) {
        self.claims.iter_mut().for_each(|c| c.set_latency(frames));
    }

    /// What the loop tells the claims, `started` and `setting` its own.
    pub fn now(&self, started: std::time::Instant, setting: (f64, f64)) -> Now {
        let unix_ms = if self.claims.is_empty() { 0 } else { ::collect::unix_ms() };
        let policy_version = self.main.policy_version();
        Now { seconds: started.elapsed().as_secs_f64(), unix_ms, setting, policy_version }
    }

    /// One frame through the stages: the setting to command, and whether the frame was taken
    /// for a claim. `None`: the frame passes (nothing commanded, nothing recorded).
    pub fn process(&mut self, f: &Arrival, now: &Now) -> imaging::Result<Option<(StepOut, bool)>> {
        let mut taken = false;
        for c in &mut self.claims {
            let (out, t) = c.claim(f, now);
            taken |= t;
            if let Some(out) = out {
                return Ok(Some((out, taken)));
            }
        }
        Ok(self.main.process(f)?.map(|out| (out, taken)))
    }

    /// At the end of the run: every claim finished.
    pub fn finish(&mut self) {
        self.claims.iter_mut().for_each(|c| c.finish());
    }
}

/// The stage a run asks for: a capture, or control with `policy` (pinned) or `classical`.
pub fn control(
    alloc: Allocation,
    policy: Option<Policy>,
    classical: Option<Box<dyn imaging::control::Controller>>,
    net: &policy::NetConfig,
) -> Stage {
    let net = policy.as_ref().map_or(net, |p| &p.net);
    let step = ControlStep::new(alloc, classical, net.input, net.frames);
    Stage::Control { step, policy, live: None, brackets: 0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Frame;
    use crate::source::Shown;

    #[test]
    fn bracketing_keeps_a_frame_only_once_it_shows_the_exposure_asked_for() {
        let mut b = Bracketer::new(&[50.0, 200.0, 1000.0]);
        // What each frame showed: the camera lags the writes by two frames, rounds 200 to 201.
        let shown = [5000.0, 5000.0, 50.0, 50.0, 50.0, 201.0, 201.0, 1000.0, 50.0];
        let mut recorded = Vec::new();
        let mut writes = vec![b.exposure()];
        for us in shown {
            if let Some(us) = b.frame(us) {
                recorded.push(us);
                writes.push(b.exposure());
            }
        }
        // Each recorded frame is labelled with the exposure it showed, never the one before.
        assert_eq!(recorded, [50.0, 201.0, 1000.0, 50.0]);
        assert_eq!(writes, [50.0, 200.0, 1000.0, 50.0, 200.0]);
        // Far off (10%) is not "taken with it".
        let mut b = Bracketer::new(&[1000.0]);
        assert_eq!(b.frame(1100.0), None);
        assert_eq!(b.frame(1015.0), Some(1015.0));
    }

    fn arrival(level: u16, exposure_us: f64) -> Arrival {
        let mut image = imaging::Image::<u16>::new(64, 48);
        image.data.iter_mut().for_each(|p| *p = level);
        let frame = Frame { image, raw_id: 1, camera_stamp_ns: 0, host_stamp_ns: 0, bits: 8, chunk: None };
        let shown = Shown { exposure_us, gain_db: 0.0, meta: wire::FrameMeta::Commanded };
        Arrival { id: 1, frame, shown, skipped: 0, incomplete: 0 }
    }

    #[test]
    fn a_capture_passes_frames_until_one_shows_the_exposure_it_asked_for() {
        let mut s = Stage::Capture(Bracketer::new(&BRACKET_US));
        assert_eq!(s.first_setting(), (50.0, 0.0));
        assert_eq!(s.hold(), 1);
        assert!(s.process(&arrival(1000, 5000.0)).unwrap().is_none(), "still the old setting");
        let out = s.process(&arrival(1000, 50.0)).unwrap().expect("the frame at 50 µs is kept");
        assert_eq!((out.time_us, out.gain_db), (200.0, 0.0), "then the next exposure of the bracket");
        assert_eq!(s.policy_version(), None);
    }

    #[test]
    fn control_brightens_a_dark_frame_and_darkens_a_bright_one() {
        let alloc = Allocation::default();
        let net = policy::NetConfig::default();
        let mut s = control(alloc, None, None, &net);
        assert_eq!(s.hold(), 0);
        let dark = s.process(&arrival(3000, 2000.0)).unwrap().unwrap();
        let mut s = control(alloc, None, None, &net);
        let bright = s.process(&arrival(65_535, 2000.0)).unwrap().unwrap();
        let total = |o: &StepOut| o.time_us * 10f64.powf(o.gain_db / 20.0);
        assert!(total(&dark) > 2000.0 * 1.05, "dark: {dark:?}");
        assert!(total(&bright) < 2000.0 * 0.95, "bright: {bright:?}");
        assert!(bright.over > 0.9 && dark.under < 0.1, "{bright:?} {dark:?}");
    }
}
