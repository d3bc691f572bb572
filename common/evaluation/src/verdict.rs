//! The table's verdict over worlds: one row is a scene at a speed judged on several worlds
//! (seeds of the scene: the same family, layout, lamps and textures drawn again) and several
//! runs of the judge per world (ORB-SLAM3 is multi-threaded, not deterministic). This module
//! is the one place the rule lives; the table calls it.
//!
//! The rule, and why:
//! - A run's score is its translation RMSE with a failed run (a crash, too few frames tracked,
//!   RMSE over `FAILURE_RMSE`) counted as `FAILURE_RMSE` itself: as bad as the worst score that
//!   still counts, so a failure weighs in a median and a difference without making them
//!   infinite, and never helps.
//! - A controller's figure on a row is the median over worlds of its median over runs. Beside
//!   it, the spread that comes from the world (lowest to highest per-world median) and the
//!   spread that comes from the judge's threads (the median over worlds of each world's
//!   lowest-to-highest run range): which of the two dominates says whether more runs or more
//!   worlds would sharpen the row.
//! - A world counts as failed for a controller when its median run failed; the row reports
//!   failures as a count of worlds ("2 of 3 failed"), never one knife-edge cut. A controller
//!   that failed in more than half the worlds is not a row's best.
//! - The paired comparison of two controllers is world by world (the same seed, so the same
//!   scene): every pair of their runs in a world counts a win, a tie (within `TIE` relative, or
//!   both failed) or a loss; over worlds the per-world medians give world wins, ties and
//!   losses, with the two-sided sign test's p over the worlds that did not tie.
//! - The leading group: the best, and every controller that the data cannot tell from it at the
//!   judge's resolution. A controller is out only when a bootstrap of the difference of its row
//!   figure and the best's (worlds resampled with replacement, and runs within each world,
//!   `RESAMPLES` times, seeded: the same input gives the same verdict) puts the 95% interval's
//!   lower end above `MARGIN` times the best's figure: it is worse than the best by more than
//!   the judge's resolution with about 97.5% one-sided confidence. One lucky run cannot take a
//!   controller in (its median over runs hides it), and one unlucky world cannot throw the best
//!   out (resampling worlds shows how much one world moves the figure).
//! - Why a margin: the bootstrap sees only the runs of one table, and ORB-SLAM3's run-to-run
//!   noise is heavy-tailed (most runs within a few percent, now and then one 50% off), so two
//!   runs a world rarely show the tail. With the margin at zero, the same table command run
//!   twice on dev seeds 11-13 (docs/seeds.md) contradicted itself on one row of six: a
//!   controller out of corridor x1's group in one run (Zhang, 0.021 against Kim's 0.016, worse
//!   in all three worlds) was that row's best in the other (0.018 against Kim's 0.018). Between
//!   the two runs a row figure moved by a median 5% and a quarter of them by more than 22%;
//!   `MARGIN` is that resolution, rounded down. On those runs it gives no contradiction at 0.15
//!   and above; 0.2 is kept for headroom. Held far-off exposures stay out where exposure
//!   decides (they are 2-4 times the best, or failed).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A run's RMSE at and above which it counts as failed (`judge::FAILURE_RMSE`).
pub use crate::judge::FAILURE_RMSE;

/// Two runs within this relative difference of each other tie.
pub const TIE: f64 = 0.01;
/// Bootstrap resamples per comparison.
pub const RESAMPLES: usize = 2000;
/// The interval the leading group is drawn with (two-sided).
pub const CONFIDENCE: f64 = 0.95;
/// The judge's resolution, relative to the best's figure: a controller is out of the leading
/// group only when it is worse than the best by more than this (with `CONFIDENCE`). Measured on
/// dev seeds (the module's notes).
pub const MARGIN: f64 = 0.2;

/// One controller's runs on one row: per world (in the row's world order, the same for every
/// controller), the RMSE of each run, `None` for a failed run.
#[derive(Clone, Debug, PartialEq)]
pub struct Runs {
    pub worlds: Vec<Vec<Option<f64>>>,
}

impl Runs {
    /// Scores, a failed run as `FAILURE_RMSE`.
    fn scores(&self, w: usize) -> Vec<f64> {
        self.worlds[w].iter().map(|r| score(*r)).collect()
    }

    /// World `w`'s median run, a failed run as `FAILURE_RMSE` (the figure a row takes per world).
    pub fn world_median(&self, w: usize) -> f64 {
        median(&self.scores(w))
    }
}

fn score(r: Option<f64>) -> f64 {
    match r {
        Some(v) if v.is_finite() && v < FAILURE_RMSE => v,
        _ => FAILURE_RMSE,
    }
}

/// The median of `v` (the mean of the middle two for an even count); `FAILURE_RMSE` when empty.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return FAILURE_RMSE;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

/// A controller on a row, over its worlds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// The median over worlds of the per-world median run (failures as `FAILURE_RMSE`).
    pub median: f64,
    /// Lowest and highest per-world median: the spread the world makes.
    pub world_spread: (f64, f64),
    /// The median over worlds of each world's highest minus lowest run: the spread the judge's
    /// threads make.
    pub thread_spread: f64,
    /// Worlds whose median run failed, of all worlds.
    pub worlds_failed: usize,
    pub worlds: usize,
}

impl Summary {
    /// Failed in more than half its worlds: never a row's best.
    pub fn mostly_failed(&self) -> bool {
        2 * self.worlds_failed > self.worlds
    }
}

pub fn summarise(r: &Runs) -> Summary {
    let n = r.worlds.len();
    let medians: Vec<f64> = (0..n).map(|w| r.world_median(w)).collect();
    let ranges: Vec<f64> = (0..n)
        .map(|w| {
            let s = r.scores(w);
            let (lo, hi) = s.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
            if s.is_empty() {
                0.0
            } else {
                hi - lo
            }
        })
        .collect();
    Summary {
        median: median(&medians),
        world_spread: medians.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x))),
        thread_spread: median(&ranges),
        worlds_failed: medians.iter().filter(|&&m| m >= FAILURE_RMSE).count(),
        worlds: n,
    }
}

/// `a` against `b` on the same worlds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Paired {
    /// Every pair of runs within a world: `a` lower (a win for `a`), within `TIE`, higher.
    pub wins: usize,
    pub ties: usize,
    pub losses: usize,
    /// World by world, by the per-world medians.
    pub world_wins: usize,
    pub world_ties: usize,
    pub world_losses: usize,
    /// The two-sided sign test's p over the worlds that did not tie (1 when all tied).
    pub sign_p: f64,
    /// The bootstrap interval (`CONFIDENCE`) of `a`'s row figure minus `b`'s.
    pub interval: (f64, f64),
}

/// -1: `x` better (lower), 0: a tie, 1: worse.
fn compare(x: f64, y: f64) -> i8 {
    if (x - y).abs() <= TIE * x.max(y) {
        0
    } else if x < y {
        -1
    } else {
        1
    }
}

/// Two-sided sign test: the chance of a split at least as uneven as `k` of `n` under a fair coin.
pub fn sign_test(wins: usize, losses: usize) -> f64 {
    let n = wins + losses;
    if n == 0 {
        return 1.0;
    }
    let k = wins.min(losses);
    // P(X <= k) for X ~ Binomial(n, 1/2), doubled.
    let mut p = 0.0;
    let mut c = 1.0f64; // C(n, 0)
    for i in 0..=k {
        if i > 0 {
            c = c * (n - i + 1) as f64 / i as f64;
        }
        p += c;
    }
    (2.0 * p / 2f64.powi(n as i32)).min(1.0)
}

/// The row figure (median over worlds of per-world medians) of a resample: `worlds` picks the
/// worlds, and each world's runs are drawn again with replacement.
fn resampled(r: &Runs, worlds: &[usize], rng: &mut ChaCha8Rng) -> f64 {
    let medians: Vec<f64> = worlds
        .iter()
        .map(|&w| {
            let s = r.scores(w);
            if s.is_empty() {
                return FAILURE_RMSE;
            }
            let draw: Vec<f64> = (0..s.len()).map(|_| s[rng.gen_range(0..s.len())]).collect();
            median(&draw)
        })
        .collect();
    median(&medians)
}

/// `a` against `b`, matched world by world (both must have the same worlds); `seed` seeds the
/// bootstrap.
pub fn paired(a: &Runs, b: &Runs, seed: u64) -> Paired {
    let n = a.worlds.len().min(b.worlds.len());
    let (mut wins, mut ties, mut losses) = (0, 0, 0);
    let (mut ww, mut wt, mut wl) = (0, 0, 0);
    for w in 0..n {
        for x in a.scores(w) {
            for y in b.scores(w) {
                match compare(x, y) {
                    -1 => wins += 1,
                    0 => ties += 1,
                    _ => losses += 1,
                }
            }
        }
        match compare(a.world_median(w), b.world_median(w)) {
            -1 => ww += 1,
            0 => wt += 1,
            _ => wl += 1,
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut diffs: Vec<f64> = (0..RESAMPLES)
        .map(|_| {
            let worlds: Vec<usize> = (0..n).map(|_| rng.gen_range(0..n.max(1))).collect();
            resampled(a, &worlds, &mut rng) - resampled(b, &worlds, &mut rng)
        })
        .collect();
    diffs.sort_by(f64::total_cmp);
    let tail = (1.0 - CONFIDENCE) / 2.0;
    let at = |q: f64| diffs[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    Paired {
        wins,
        ties,
        losses,
        world_wins: ww,
        world_ties: wt,
        world_losses: wl,
        sign_p: sign_test(ww, wl),
        interval: if n == 0 { (0.0, 0.0) } else { (at(tail), at(1.0 - tail)) },
    }
}

/// A row's best and leading group (indices into `row`): the best is the lowest row figure among
/// the controllers that did not fail in most worlds; a controller is in the group unless its
/// bootstrap interval against the best lies wholly above `MARGIN` times the best's figure. `None` when every controller
/// failed in most worlds. `seed` seeds the bootstraps (one per row: the same row, the same
/// verdict).
pub fn leading(row: &[Runs], seed: u64) -> Option<(usize, Vec<usize>)> {
    let s: Vec<Summary> = row.iter().map(summarise).collect();
    let best =
        (0..row.len()).filter(|&i| !s[i].mostly_failed()).min_by(|&x, &y| s[x].median.total_cmp(&s[y].median))?;
    let resolution = MARGIN * s[best].median;
    let group = (0..row.len())
        .filter(|&i| {
            i == best
                || (!s[i].mostly_failed() && paired(&row[i], &row[best], seed ^ i as u64).interval.0 <= resolution)
        })
        .collect();
    Some((best, group))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs(worlds: &[&[f64]]) -> Runs {
        Runs {
            worlds: worlds
                .iter()
                .map(|w| w.iter().map(|&v| if v.is_nan() { None } else { Some(v) }).collect())
                .collect(),
        }
    }

    const F: f64 = f64::NAN; // a failed run

    #[test]
    fn medians_spreads_and_failed_worlds_are_what_the_runs_say() {
        let r = runs(&[&[0.10, 0.12, 0.30], &[0.20, 0.22, 0.21], &[F, F, 0.5]]);
        let s = summarise(&r);
        // Per-world medians 0.12, 0.21, 1 (two of three runs failed): the row figure is 0.21.
        assert_eq!(s.median, 0.21);
        assert_eq!(s.world_spread, (0.12, FAILURE_RMSE));
        // Ranges 0.20, 0.02, 0.5: their median.
        assert!((s.thread_spread - 0.20).abs() < 1e-12);
        assert_eq!((s.worlds_failed, s.worlds), (1, 3));
        assert!(!s.mostly_failed());
        assert!(summarise(&runs(&[&[F], &[F], &[0.1]])).mostly_failed());
    }

    #[test]
    fn the_sign_test_gives_the_binomial_tails() {
        assert_eq!(sign_test(0, 0), 1.0);
        assert!((sign_test(9, 0) - 2.0 / 512.0).abs() < 1e-12);
        assert!((sign_test(3, 0) - 0.25).abs() < 1e-12, "three worlds can never reach 5%");
        // 8 of 10: P(X <= 2) = (1 + 10 + 45) / 1024, doubled.
        assert!((sign_test(2, 8) - 112.0 / 1024.0).abs() < 1e-12);
        assert_eq!(sign_test(5, 5), 1.0);
    }

    #[test]
    fn pairs_are_counted_world_by_world() {
        let a = runs(&[&[0.10, 0.20], &[0.30, F]]);
        let b = runs(&[&[0.15, 0.15], &[0.30, 0.30]]);
        let p = paired(&a, &b, 1);
        // World 1: 0.10 beats both, 0.20 loses both; world 2: 0.30 ties both, the failure loses both.
        assert_eq!((p.wins, p.ties, p.losses), (2, 2, 4));
        // Medians: 0.15 = 0.15 (tie); 0.65 against 0.30 (loss).
        assert_eq!((p.world_wins, p.world_ties, p.world_losses), (0, 1, 1));
    }

    #[test]
    fn a_controller_clearly_worse_in_every_world_is_out_and_one_lucky_run_does_not_bring_it_in() {
        let best = runs(&[&[0.10, 0.11, 0.10], &[0.12, 0.12, 0.13], &[0.09, 0.10, 0.10], &[0.11, 0.10, 0.12]]);
        let close = runs(&[&[0.11, 0.10, 0.12], &[0.12, 0.13, 0.11], &[0.10, 0.09, 0.11], &[0.10, 0.12, 0.11]]);
        // Far worse, but one run in one world as good as the best's (the old rule took it in).
        let lucky = runs(&[&[0.30, 0.31, 0.09], &[0.33, 0.30, 0.32], &[0.29, 0.31, 0.30], &[0.30, 0.32, 0.31]]);
        let failing = runs(&[&[F, F, 0.1], &[F, F, F], &[F, 0.1, F], &[0.1, 0.1, 0.1]]);
        let row = [best.clone(), close, lucky, failing];
        let (b, group) = leading(&row, 7).unwrap();
        assert_eq!(b, 0);
        assert_eq!(group, vec![0, 1], "the close one in, the lucky and the failing out");
        // The same input, the same verdict.
        assert_eq!(leading(&row, 7), leading(&row, 7));
        let p = paired(&row[2], &best, 3);
        assert!(p.interval.0 > 0.05 && p.world_losses == 4, "{p:?}");
    }

    #[test]
    fn one_unlucky_world_does_not_throw_the_best_out() {
        // B is best in three worlds and fails one; A is steady, a little worse everywhere.
        let b = runs(&[&[0.10, 0.10, 0.11], &[0.10, 0.11, 0.10], &[F, F, F], &[0.09, 0.10, 0.10]]);
        let a = runs(&[&[0.14, 0.15, 0.14], &[0.15, 0.14, 0.15], &[0.15, 0.14, 0.16], &[0.14, 0.15, 0.15]]);
        let (best, group) = leading(&[b, a], 5).unwrap();
        assert_eq!(best, 0, "the lower median over worlds");
        assert_eq!(group, vec![0, 1], "resampling the failed world keeps the steady one in the group");
    }

    #[test]
    fn a_controller_worse_everywhere_by_less_than_the_judges_resolution_stays_in() {
        // Every run of `near` is 10% above the best's (under `MARGIN`), of `far` 40% above: the
        // bootstrap is sure of both differences, and only the one past the resolution is out.
        let best = runs(&[&[0.10, 0.10], &[0.12, 0.12], &[0.09, 0.09]]);
        let scaled = |k: f64| runs(&[&[0.10 * k, 0.10 * k], &[0.12 * k, 0.12 * k], &[0.09 * k, 0.09 * k]]);
        let row = [best.clone(), scaled(1.1), scaled(1.4)];
        assert!(paired(&row[1], &best, 1).interval.0 > 0.0, "the bootstrap alone would throw it out");
        let (b, group) = leading(&row, 3).unwrap();
        assert_eq!((b, group), (0, vec![0, 1]));
    }

    #[test]
    fn a_row_where_everyone_fails_most_worlds_has_no_best() {
        let f = runs(&[&[F, F], &[F, 0.2], &[F, F]]);
        assert_eq!(leading(&[f.clone(), f], 1), None);
    }
}
