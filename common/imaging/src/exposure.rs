//! Exposure arithmetic: `e = t * 10^(g/20)` with t in µs and g in dB, and EV steps `e' = e * 2^EV`.

use serde::{Deserialize, Serialize};

/// A camera exposure in "exposure units": microseconds at 0 dB gain. Only ratios of exposures
/// enter the photometric maths, so the unit cancels as long as one sequence uses one unit.
#[derive(Clone, Copy, Debug, PartialEq, PartialOrd, Serialize, Deserialize)]
pub struct Exposure(pub f64);

impl Exposure {
    /// `e = t * 10^(g/20)`: exposure time `t_us` in µs, analog gain `gain_db` in dB.
    pub fn from_time_gain(t_us: f64, gain_db: f64) -> Self {
        Exposure(t_us * 10f64.powf(gain_db / 20.0))
    }
    pub fn value(self) -> f64 {
        self.0
    }
    /// `ln e`, the term the synthesis adds to the log irradiance.
    pub fn ln(self) -> f64 {
        self.0.ln()
    }
    /// `e * 2^ev`.
    pub fn shifted(self, ev: f64) -> Self {
        Exposure(self.0 * ev.exp2())
    }
    /// The EV step from `self` to `other`: `log2(other / self)`.
    pub fn ev_to(self, other: Exposure) -> f64 {
        (other.0 / self.0).log2()
    }
    pub fn is_valid(self) -> bool {
        self.0.is_finite() && self.0 > 0.0
    }
}

/// Inclusive bounds on the exposure the controller may choose, in exposure units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExposureBounds {
    pub min: f64,
    pub max: f64,
}

impl Default for ExposureBounds {
    /// The paper's bounds: 50 to 2e6 exposure units (50 µs to 2 s at 0 dB).
    fn default() -> Self {
        ExposureBounds { min: 50.0, max: 2.0e6 }
    }
}

impl ExposureBounds {
    pub fn new(min: f64, max: f64) -> crate::Result<Self> {
        if !(min.is_finite() && max.is_finite() && min > 0.0 && min <= max) {
            return Err(crate::Error::invalid("exposure bounds", format!("need 0 < min <= max, got [{min}, {max}]")));
        }
        Ok(ExposureBounds { min, max })
    }
    /// Clamps into the bounds; a NaN exposure becomes the lower bound rather than propagating.
    pub fn clamp(&self, e: Exposure) -> Exposure {
        if e.0.is_nan() {
            return Exposure(self.min);
        }
        Exposure(e.0.clamp(self.min, self.max))
    }
    /// One control step: `e' = clamp(e * 2^(2a))` for an action `a` in [-1, 1] (EV = 2a).
    pub fn step(&self, e: Exposure, action: f64) -> Exposure {
        let a = if action.is_nan() { 0.0 } else { action.clamp(-1.0, 1.0) };
        self.clamp(e.shifted(2.0 * a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gain_in_db_is_amplitude() {
        let e = Exposure::from_time_gain(1000.0, 20.0);
        assert!((e.0 - 10_000.0).abs() < 1e-9);
        let e = Exposure::from_time_gain(1000.0, 6.0);
        assert!((e.0 / 1000.0 - 1.995_262_3).abs() < 1e-6);
    }

    #[test]
    fn step_is_at_most_two_ev_and_clamped() {
        let b = ExposureBounds::default();
        assert_eq!(b.step(Exposure(1000.0), 1.0).0, 4000.0);
        assert_eq!(b.step(Exposure(1000.0), -1.0).0, 250.0);
        assert_eq!(b.step(Exposure(1000.0), 7.0).0, 4000.0);
        assert_eq!(b.step(Exposure(60.0), -1.0).0, 50.0);
        assert_eq!(b.step(Exposure(1.9e6), 1.0).0, 2.0e6);
        assert_eq!(b.step(Exposure(1000.0), f64::NAN).0, 1000.0);
        assert!((Exposure(1000.0).ev_to(Exposure(8000.0)) - 3.0).abs() < 1e-12);
    }
}
