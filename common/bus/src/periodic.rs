//! "Every N seconds" for the nodes' loops: metrics, curves, checkpoints. One clock and one rate
//! instead of an `Instant` and a last count kept by hand in each loop.

use std::time::{Duration, Instant};

/// A period that falls due: `due` answers the seconds since it last fell due (or since it was
/// made), once they reach the period, and starts the next one.
#[derive(Clone, Debug)]
pub struct Every {
    period: Duration,
    last: Instant,
}

impl Every {
    /// A period of `seconds` (negative or not finite: every call falls due).
    pub fn secs(seconds: f64) -> Self {
        let period = Duration::try_from_secs_f64(seconds.max(0.0)).unwrap_or(Duration::ZERO);
        Every { period, last: Instant::now() }
    }

    /// The seconds since the period began, when it is over; the next one starts now.
    pub fn due(&mut self) -> Option<f64> {
        let dt = self.last.elapsed();
        if dt < self.period {
            return None;
        }
        self.last = Instant::now();
        Some(dt.as_secs_f64().max(1e-9))
    }
}

/// A count's growth per second between readings.
#[derive(Clone, Copy, Debug, Default)]
pub struct Rate {
    last: u64,
}

impl Rate {
    /// Starts from `count` (a resumed learner's updates, say).
    pub fn from(count: u64) -> Self {
        Rate { last: count }
    }

    /// Per second over `dt` seconds since the last reading; `count` becomes the last.
    pub fn per_s(&mut self, count: u64, dt: f64) -> f64 {
        let grown = count.saturating_sub(self.last);
        self.last = count;
        grown as f64 / dt
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_period_falls_due_once_per_period_and_a_rate_is_growth_over_time() {
        let mut e = Every::secs(0.05);
        assert_eq!(e.due(), None, "not before the period");
        std::thread::sleep(Duration::from_millis(60));
        let dt = e.due().expect("due after the period");
        assert!(dt >= 0.05, "{dt}");
        assert_eq!(e.due(), None, "the next period started");
        assert!(Every::secs(0.0).due().is_some() && Every::secs(f64::NAN).due().is_some());
        let mut r = Rate::from(100);
        assert_eq!(r.per_s(150, 2.0), 25.0);
        assert_eq!(r.per_s(150, 1.0), 0.0);
        assert_eq!(r.per_s(10, 1.0), 0.0, "a count that went back (a restart) is no growth");
    }
}
