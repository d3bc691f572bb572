//! The exposure controller's contract: what a controller sees each frame (`Observation`), the
//! trait every controller implements (`Controller`), and how an exposure becomes exposure time
//! and gain (`Allocation`). The classical controllers are a file each (`builtin`, `shim`,
//! `zhang`, `zhang24`, `kim`, `fixed`), named on command lines through `registry`; the learned
//! policy lives in the policy crates.

use crate::dataset::Bracket;
use crate::image::Image;
use crate::Exposure;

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
}
