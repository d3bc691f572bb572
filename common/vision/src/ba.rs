//! Bundle adjustment: camera poses and 3-D points refined together so that the points re-project
//! onto where they were seen, as ORB-SLAM's local BA does after each keyframe.
//!
//! Levenberg-Marquardt on the pixel reprojection error with a Huber kernel (ORB-SLAM's threshold,
//! the 95% chi-square of two degrees of freedom), points eliminated by the Schur complement: the
//! normal equations shrink to the poses' 6-per-pose block (dense, a few keyframes), solved by
//! Cholesky, and each point is recovered from its own 3x3 block. Poses update on the left
//! (`T <- exp(d) T`, world-to-camera), points in world coordinates. Poses marked fixed hold the
//! gauge: with two fixed poses at distinct centres the monocular scale is held too.
//!
//! No allocation per observation and no crate beyond nalgebra: apex-solver 1.5 (factor graphs
//! with `ExplicitSparseSchur`) brings 233 crates with its default features off (faer 0.24,
//! apex-io, tracing...) against imaging's 69, for a problem of at most a few hundred unknowns in
//! the pose block.

use crate::geometry::Intrinsics;
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix2x3, Matrix3, Matrix6, Matrix6x3, Point3, Vector2, Vector3, Vector6,
};

/// Huber threshold in pixels: sqrt of chi-square(2 dof, 95%) = 5.991, as ORB-SLAM.
pub const HUBER_PX: f64 = 2.447_651_936_2;
/// A point this close to (or behind) a camera's centre plane cannot be projected.
const MIN_DEPTH: f64 = 1e-6;

/// One sighting: pose `pose` saw point `point` at pixel `px`.
#[derive(Clone, Copy, Debug)]
pub struct Observation {
    pub pose: usize,
    pub point: usize,
    pub px: Vector2<f64>,
}

/// The problem: world-to-camera poses (some fixed), world points, their sightings.
pub struct Problem {
    pub k: Intrinsics,
    pub poses: Vec<Isometry3<f64>>,
    pub fixed: Vec<bool>,
    pub points: Vec<Vector3<f64>>,
    pub observations: Vec<Observation>,
}

/// What a solve did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Report {
    /// Robust cost (sum of Huber-weighted squared pixel errors) before and after.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// Steps taken (accepted or not).
    pub iterations: usize,
}

/// Huber cost of a squared error.
fn huber(e2: f64) -> f64 {
    let d = HUBER_PX;
    if e2 <= d * d {
        e2
    } else {
        2.0 * d * e2.sqrt() - d * d
    }
}

/// Cost given to a sighting whose point falls behind its camera (a 100-pixel error).
const BEHIND_COST: f64 = 2.0 * HUBER_PX * 100.0;

impl Problem {
    /// The pixel error of sighting `o` (none when the point is behind the camera).
    pub fn error(&self, o: &Observation) -> Option<Vector2<f64>> {
        let c = self.poses[o.pose] * Point3::from(self.points[o.point]);
        (c.z > MIN_DEPTH)
            .then(|| o.px - Vector2::new(self.k.fx * c.x / c.z + self.k.cx, self.k.fy * c.y / c.z + self.k.cy))
    }

    pub fn cost(&self) -> f64 {
        self.observations.iter().map(|o| self.error(o).map_or(BEHIND_COST, |r| huber(r.norm_squared()))).sum()
    }

    /// Runs at most `iterations` Levenberg-Marquardt steps; stops early when a step gains under
    /// 1e-6 of the cost. Every value stays finite: a step that is not is refused.
    pub fn solve(&mut self, iterations: usize) -> Report {
        let slot: Vec<Option<usize>> = {
            let mut n = 0;
            self.fixed
                .iter()
                .map(|&f| {
                    (!f).then(|| {
                        n += 1;
                        n - 1
                    })
                })
                .collect()
        };
        let np = slot.iter().flatten().count();
        // Sightings grouped by point.
        let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); self.points.len()];
        for (i, o) in self.observations.iter().enumerate() {
            by_point[o.point].push(i);
        }
        let initial_cost = self.cost();
        let mut cost = initial_cost;
        let mut lambda = 1e-4;
        let mut iterations_done = 0;
        // The linearised system: pose block, its right side, per point (Hll, bl, [(slot, W)]).
        let mut hpp = DMatrix::<f64>::zeros(6 * np, 6 * np);
        let mut bp = DVector::<f64>::zeros(6 * np);
        let mut hll = vec![Matrix3::<f64>::zeros(); self.points.len()];
        let mut bl = vec![Vector3::<f64>::zeros(); self.points.len()];
        let mut w: Vec<Vec<(usize, Matrix6x3<f64>)>> = vec![Vec::new(); self.points.len()];
        let mut relinearise = true;
        while iterations_done < iterations {
            iterations_done += 1;
            if relinearise {
                hpp.fill(0.0);
                bp.fill(0.0);
                for p in 0..self.points.len() {
                    hll[p] = Matrix3::zeros();
                    bl[p] = Vector3::zeros();
                    w[p].clear();
                    for &i in &by_point[p] {
                        let o = self.observations[i];
                        let pose = &self.poses[o.pose];
                        let c = pose * Point3::from(self.points[p]);
                        if c.z <= MIN_DEPTH {
                            continue;
                        }
                        let (fx, fy) = (self.k.fx, self.k.fy);
                        let iz = 1.0 / c.z;
                        let r = o.px - Vector2::new(fx * c.x * iz + self.k.cx, fy * c.y * iz + self.k.cy);
                        let e = r.norm();
                        let wt = if e <= HUBER_PX { 1.0 } else { HUBER_PX / e };
                        let jproj =
                            Matrix2x3::new(fx * iz, 0.0, -fx * c.x * iz * iz, 0.0, fy * iz, -fy * c.y * iz * iz);
                        let jx = jproj * pose.rotation.to_rotation_matrix().matrix();
                        hll[p] += jx.transpose() * jx * wt;
                        bl[p] += jx.transpose() * r * wt;
                        if let Some(s) = slot[o.pose] {
                            // d(c)/d(rotation) = -[c]x, d(c)/d(translation) = I.
                            let mut jc = nalgebra::Matrix3x6::<f64>::zeros();
                            jc.fixed_view_mut::<3, 3>(0, 0).copy_from(&-c.coords.cross_matrix());
                            jc.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
                            let jt = jproj * jc;
                            let h: Matrix6<f64> = jt.transpose() * jt * wt;
                            let mut block = hpp.fixed_view_mut::<6, 6>(6 * s, 6 * s);
                            block += h;
                            let mut rhs = bp.fixed_rows_mut::<6>(6 * s);
                            rhs += jt.transpose() * r * wt;
                            w[p].push((s, jt.transpose() * jx * wt));
                        }
                    }
                }
                relinearise = false;
            }
            // Schur complement with the damping applied.
            let mut s_mat = hpp.clone();
            for i in 0..6 * np {
                s_mat[(i, i)] += lambda * (1.0 + hpp[(i, i)]);
            }
            let mut s_rhs = bp.clone();
            let mut hinv = vec![Matrix3::<f64>::zeros(); self.points.len()];
            for p in 0..self.points.len() {
                let mut h = hll[p];
                if h == Matrix3::zeros() {
                    continue;
                }
                for i in 0..3 {
                    h[(i, i)] += lambda * (1.0 + hll[p][(i, i)]);
                }
                let Some(inv) = h.try_inverse() else { continue };
                hinv[p] = inv;
                for &(si, wi) in &w[p] {
                    let wi_inv = wi * inv;
                    let mut rhs = s_rhs.fixed_rows_mut::<6>(6 * si);
                    rhs -= wi_inv * bl[p];
                    for &(sj, wj) in &w[p] {
                        let mut block = s_mat.fixed_view_mut::<6, 6>(6 * si, 6 * sj);
                        block -= wi_inv * wj.transpose();
                    }
                }
            }
            let dp = if np == 0 { Some(DVector::zeros(0)) } else { s_mat.cholesky().map(|ch| ch.solve(&s_rhs)) };
            let Some(dp) = dp.filter(|d| d.iter().all(|v| v.is_finite())) else {
                lambda *= 10.0;
                continue;
            };
            let saved_poses = self.poses.clone();
            let saved_points = self.points.clone();
            for (i, s) in slot.iter().enumerate() {
                if let Some(s) = *s {
                    let d = Vector6::from_iterator(dp.rows(6 * s, 6).iter().copied());
                    let step = Isometry3::new(Vector3::new(d[3], d[4], d[5]), Vector3::new(d[0], d[1], d[2]));
                    self.poses[i] = step * self.poses[i];
                }
            }
            for p in 0..self.points.len() {
                if hinv[p] == Matrix3::zeros() {
                    continue;
                }
                let mut rhs = bl[p];
                for &(s, wi) in &w[p] {
                    rhs -= wi.transpose() * dp.fixed_rows::<6>(6 * s);
                }
                let dx = hinv[p] * rhs;
                if dx.iter().all(|v| v.is_finite()) {
                    self.points[p] += dx;
                }
            }
            let new_cost = self.cost();
            if new_cost.is_finite() && new_cost < cost {
                let gain = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                cost = new_cost;
                lambda = (lambda / 3.0).max(1e-9);
                relinearise = true;
                if gain < 1e-6 {
                    break;
                }
            } else {
                self.poses = saved_poses;
                self.points = saved_points;
                lambda *= 4.0;
                if lambda > 1e8 {
                    break;
                }
            }
        }
        Report { initial_cost, final_cost: cost, iterations: iterations_done }
    }

    /// ORB-SLAM's schedule: half the steps, then every sighting off by more than [`HUBER_PX`]
    /// (or behind its camera) is taken out and the rest solved again, so that the mismatches,
    /// which a Huber kernel only weakens, stop pulling. Returns the report (costs over what is
    /// kept) and the sightings taken out.
    pub fn solve_dropping_outliers(&mut self, iterations: usize) -> (Report, Vec<Observation>) {
        let first = self.solve(iterations.div_ceil(2));
        let (kept, dropped): (Vec<Observation>, Vec<Observation>) =
            self.observations.iter().partition(|o| self.error(o).is_some_and(|e| e.norm() <= HUBER_PX));
        self.observations = kept;
        let second = self.solve(iterations / 2);
        let report = Report {
            initial_cost: first.initial_cost,
            final_cost: second.final_cost,
            iterations: first.iterations + second.iterations,
        };
        (report, dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    fn camera() -> Intrinsics {
        Intrinsics { fx: 400.0, fy: 400.0, cx: 256.0, cy: 192.0, width: 512, height: 384 }
    }

    /// Five cameras walking forward through 300 points, every point seen by every camera where it
    /// projects, with `noise_px` of pixel noise; the true poses and points.
    fn scene(seed: u64, noise_px: f64) -> (Problem, Vec<Isometry3<f64>>, Vec<Vector3<f64>>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let k = camera();
        let points: Vec<Vector3<f64>> = (0..300)
            .map(|_| Vector3::new(rng.gen_range(-4.0..4.0), rng.gen_range(-3.0..3.0), rng.gen_range(4.0..15.0)))
            .collect();
        let poses: Vec<Isometry3<f64>> = (0..5)
            .map(|i| {
                let s = i as f64;
                let c2w = Isometry3::from_parts(
                    Translation3::new(0.2 * s, 0.05 * s, 0.3 * s),
                    UnitQuaternion::from_euler_angles(0.01 * s, 0.03 * s, 0.0),
                );
                c2w.inverse()
            })
            .collect();
        let mut observations = Vec::new();
        for (i, pose) in poses.iter().enumerate() {
            for (p, x) in points.iter().enumerate() {
                let c = pose * Point3::from(*x);
                let px = Vector2::new(k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy)
                    + Vector2::new(rng.gen_range(-noise_px..=noise_px), rng.gen_range(-noise_px..=noise_px));
                if px.x >= 0.0 && px.y >= 0.0 && px.x < 512.0 && px.y < 384.0 {
                    observations.push(Observation { pose: i, point: p, px });
                }
            }
        }
        let fixed = vec![true, true, false, false, false];
        (Problem { k, poses: poses.clone(), fixed, points: points.clone(), observations }, poses, points)
    }

    fn perturb(problem: &mut Problem, seed: u64) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for (i, p) in problem.poses.iter_mut().enumerate() {
            if !problem.fixed[i] {
                let d = Isometry3::new(
                    Vector3::new(rng.gen_range(-0.05..0.05), rng.gen_range(-0.05..0.05), rng.gen_range(-0.05..0.05)),
                    Vector3::new(rng.gen_range(-0.01..0.01), rng.gen_range(-0.01..0.01), rng.gen_range(-0.01..0.01)),
                );
                *p = d * *p;
            }
        }
        for x in &mut problem.points {
            *x += Vector3::new(rng.gen_range(-0.1..0.1), rng.gen_range(-0.1..0.1), rng.gen_range(-0.1..0.1));
        }
    }

    fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let d = a.inverse() * b;
        (d.translation.vector.norm(), d.rotation.angle())
    }

    #[test]
    fn recovers_perturbed_poses_and_points_with_the_gauge_held() {
        let (mut problem, poses, points) = scene(1, 0.0);
        perturb(&mut problem, 2);
        let before: Vec<(f64, f64)> = (2..5).map(|i| pose_error(&problem.poses[i], &poses[i])).collect();
        assert!(before.iter().all(|&(t, _)| t > 0.01), "{before:?}");
        let report = problem.solve(30);
        assert!(report.final_cost < 1e-12 * report.initial_cost.max(1.0) + 1e-9, "{report:?}");
        // Two fixed poses pin scale and frame: the truth comes back, not a similar copy of it.
        for (i, (got, want)) in problem.poses.iter().zip(&poses).enumerate() {
            let (t, r) = pose_error(got, want);
            assert!(t < 1e-6 && r < 1e-7, "pose {i}: {t} m, {r} rad ({report:?})");
        }
        assert_eq!(problem.poses[0], poses[0]);
        assert_eq!(problem.poses[1], poses[1]);
        // A point seen once is free along its ray; every other one is back where it was.
        let mut seen = vec![0; points.len()];
        problem.observations.iter().for_each(|o| seen[o.point] += 1);
        let worst = (0..points.len())
            .filter(|&p| seen[p] >= 2)
            .map(|p| (problem.points[p] - points[p]).norm())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "worst point off by {worst} m");
    }

    #[test]
    fn mismatches_are_dropped_and_pull_less_than_under_huber_alone() {
        let (mut problem, poses, _) = scene(3, 0.5);
        perturb(&mut problem, 4);
        // One sighting in ten moved 30-60 px in a random direction (mismatches): the Huber
        // kernel keeps them from pulling.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for o in problem.observations.iter_mut().step_by(10) {
            let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            o.px += Vector2::new(a.cos(), a.sin()) * rng.gen_range(30.0..60.0);
        }
        // Huber alone leaves them a pull: 1.5-2 cm of pose error here, against 3-4 mm for the
        // same noise without mismatches.
        let mut huber_only = Problem {
            observations: problem.observations.clone(),
            poses: problem.poses.clone(),
            points: problem.points.clone(),
            fixed: problem.fixed.clone(),
            k: problem.k,
        };
        huber_only.solve(30);
        let worst = |p: &Problem| (2..5).map(|i| pose_error(&p.poses[i], &poses[i]).0).fold(0.0, f64::max);
        assert!(worst(&huber_only) > 0.01, "Huber alone: {} m", worst(&huber_only));
        let before = problem.observations.len();
        let (report, dropped) = problem.solve_dropping_outliers(30);
        assert!(report.final_cost < report.initial_cost, "{report:?}");
        // The mismatches go, and few of the rest (0.5 px of noise is well inside 2.4 px, but the
        // first half still carries the mismatches' pull): 150 of 1320 dropped, 132 mismatched.
        let n = dropped.len();
        assert!(n >= before / 10 && n <= before / 10 + before / 50, "{n} of {before} dropped");
        // A mismatch along its epipolar line, on a point seen twice, is absorbed by moving the
        // point and survives: 1.1-1.3 cm here, where the same sightings less exactly the
        // mismatches give 2.5-4.7 mm. Still under 4% of the 0.37 m step, and better than Huber.
        for (i, (got, want)) in problem.poses.iter().zip(&poses).enumerate().skip(2) {
            let (t, r) = pose_error(got, want);
            assert!(t < 0.015 && r < 2e-3, "pose {i}: {t} m, {r} rad ({report:?})");
        }
        assert!(worst(&problem) < 0.8 * worst(&huber_only), "{} against {}", worst(&problem), worst(&huber_only));
        // The inliers fit within the noise.
        let mut errs: Vec<f64> =
            problem.observations.iter().filter_map(|o| problem.error(o)).map(|e| e.norm()).collect();
        errs.sort_by(f64::total_cmp);
        assert!(errs[errs.len() / 2] < 0.6, "median error {} px", errs[errs.len() / 2]);
    }

    #[test]
    fn nothing_to_move_is_a_no_op_and_a_point_behind_is_refused() {
        let (mut problem, poses, _) = scene(6, 0.0);
        problem.fixed = vec![true; 5];
        let report = problem.solve(5);
        assert_eq!(problem.poses, poses);
        assert!(report.final_cost <= report.initial_cost);
        let o = Observation { pose: 0, point: 0, px: Vector2::zeros() };
        problem.points[0] = Vector3::new(0.0, 0.0, -1.0);
        assert!(problem.error(&o).is_none());
    }
}
