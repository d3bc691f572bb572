//! Two-view geometry for the pose reward and visual odometry: intrinsics, relative pose from
//! matched points (fundamental and homography models scored ORB-SLAM style, the better one
//! decomposed), and the SO(3) error against ground truth.

use crate::features::{matched_points, Features, Match};
pub use imaging::intrinsics::Intrinsics;
use imaging::{Error, Result};
use nalgebra::{Isometry3, Matrix3, Rotation3, Unit, Vector3};
use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;

/// A pixel as a ray on the normalised image plane of `k`.
fn normalise(k: &Intrinsics, p: &Point2f) -> Vector3<f64> {
    Vector3::new((p.x as f64 - k.cx) / k.fx, (p.y as f64 - k.cy) / k.fy, 1.0)
}

fn to_mat3(m: &Matrix3<f64>) -> Result<Mat> {
    let rows: Vec<Vec<f64>> = (0..3).map(|r| (0..3).map(|c| m[(r, c)]).collect()).collect();
    Mat::from_slice_2d(&rows).map_err(Error::cv("3x3 matrix"))
}

fn from_mat3(m: &Mat) -> Result<Matrix3<f64>> {
    let mut out = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            out[(r, c)] = *m.at_2d::<f64>(r as i32, c as i32).map_err(Error::cv("reading a 3x3 matrix"))?;
        }
    }
    Ok(out)
}

/// Which model the two-view reconstruction kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    Fundamental,
    Homography,
}

/// Relative pose of the second view: `x1 = R x0 + t`, t of unit length.
#[derive(Clone, Debug)]
pub struct RelativePose {
    pub rotation: Rotation3<f64>,
    pub translation: Unit<Vector3<f64>>,
    pub model: Model,
    /// Points in front of both cameras for the kept solution.
    pub inliers: usize,
}

/// ORB-SLAM's thresholds: chi-square at 95% for 2 (homography) and 1 (fundamental) degrees of
/// freedom, with both scores measured against the homography's so they are comparable.
const CHI2_H: f64 = 5.991;
const CHI2_F: f64 = 3.841;
/// Keep the homography when `S_H / (S_H + S_F)` exceeds this (ORB-SLAM paper: 0.45).
const RATIO_H: f64 = 0.45;
/// Fewer points than this in front of both cameras: no pose.
const MIN_POINTS: usize = 12;

fn score_h(h: &Matrix3<f64>, p0: &[Vector3<f64>], p1: &[Vector3<f64>]) -> f64 {
    let Some(hi) = h.try_inverse() else { return 0.0 };
    let transfer = |m: &Matrix3<f64>, a: &Vector3<f64>, b: &Vector3<f64>| {
        let q = m * a;
        if q.z.abs() < 1e-12 {
            return f64::INFINITY;
        }
        (q.x / q.z - b.x).powi(2) + (q.y / q.z - b.y).powi(2)
    };
    let mut s = 0.0;
    for (a, b) in p0.iter().zip(p1) {
        for e in [transfer(h, a, b), transfer(&hi, b, a)] {
            if e < CHI2_H {
                s += CHI2_H - e;
            }
        }
    }
    s
}

fn score_f(f: &Matrix3<f64>, p0: &[Vector3<f64>], p1: &[Vector3<f64>]) -> f64 {
    let line_dist2 = |l: Vector3<f64>, p: &Vector3<f64>| {
        let n = l.x * l.x + l.y * l.y;
        if n < 1e-24 {
            f64::INFINITY
        } else {
            (l.dot(p)).powi(2) / n
        }
    };
    let mut s = 0.0;
    for (a, b) in p0.iter().zip(p1) {
        for e in [line_dist2(f * a, b), line_dist2(f.transpose() * b, a)] {
            if e < CHI2_F {
                s += CHI2_H - e;
            }
        }
    }
    s
}

/// Points (normalised coordinates) in front of both cameras under `x1 = R x0 + t`.
fn cheirality(r: &Matrix3<f64>, t: &Vector3<f64>, n0: &[Vector3<f64>], n1: &[Vector3<f64>]) -> usize {
    n0.iter()
        .zip(n1)
        .filter(|(a, b)| {
            // Solve l1 * b = l0 * R a + t for (l0, l1) in the least-squares sense.
            let ra = r * *a;
            let m = nalgebra::Matrix3x2::from_columns(&[ra, -**b]);
            let mtm = m.transpose() * m;
            match mtm.try_inverse() {
                Some(inv) => {
                    let l = inv * (m.transpose() * (-t));
                    l.x > 0.0 && l.y > 0.0
                }
                None => false,
            }
        })
        .count()
}

/// Relative pose from `prev` (view 0) to `cur` (view 1) given matches whose query side is `cur`.
/// `None` when there are too few matches or no model yields enough points in front.
pub fn relative_pose(
    cur: &Features,
    prev: &Features,
    matches: &[Match],
    k: &Intrinsics,
) -> Result<Option<RelativePose>> {
    if matches.len() < 8 {
        return Ok(None);
    }
    let (p1, p0) = matched_points(cur, prev, matches);
    let pix = |v: &Vector<Point2f>| -> Vec<Vector3<f64>> {
        v.iter().map(|p| Vector3::new(p.x as f64, p.y as f64, 1.0)).collect()
    };
    let (h0, h1) = (pix(&p0), pix(&p1));
    let (n0, n1): (Vec<_>, Vec<_>) =
        (p0.iter().map(|p| normalise(k, &p)).collect(), p1.iter().map(|p| normalise(k, &p)).collect());
    let mut mask = Mat::default();
    let hm = opencv::calib3d::find_homography(&p0, &p1, &mut mask, opencv::calib3d::RANSAC, 3.0)
        .map_err(Error::cv("findHomography"))?;
    let fm = opencv::calib3d::find_fundamental_mat(&p0, &p1, opencv::calib3d::FM_RANSAC, 1.0, 0.99, 1000, &mut mask)
        .map_err(Error::cv("findFundamentalMat"))?;
    let h = if hm.rows() == 3 && hm.cols() == 3 { Some(from_mat3(&hm)?) } else { None };
    let f = if fm.rows() == 3 && fm.cols() == 3 { Some(from_mat3(&fm)?) } else { None };
    let sh = h.map(|h| score_h(&h, &h0, &h1)).unwrap_or(0.0);
    let sf = f.map(|f| score_f(&f, &h0, &h1)).unwrap_or(0.0);
    if sh + sf <= 0.0 {
        return Ok(None);
    }
    let kk = k.matrix();
    let kmat = to_mat3(&kk)?;
    let best = if sh / (sh + sf) > RATIO_H {
        let h = h.expect("score > 0 implies a model");
        let (mut rs, mut ts, mut ns) = (Vector::<Mat>::new(), Vector::<Mat>::new(), Vector::<Mat>::new());
        opencv::calib3d::decompose_homography_mat(&to_mat3(&h)?, &kmat, &mut rs, &mut ts, &mut ns)
            .map_err(Error::cv("decomposeHomographyMat"))?;
        let mut best: Option<(Matrix3<f64>, Vector3<f64>, usize)> = None;
        for (r, t) in rs.iter().zip(ts.iter()) {
            let r = from_mat3(&r)?;
            let t = Vector3::new(
                *t.at::<f64>(0).map_err(Error::cv("t"))?,
                *t.at::<f64>(1).map_err(Error::cv("t"))?,
                *t.at::<f64>(2).map_err(Error::cv("t"))?,
            );
            if t.norm() < 1e-9 {
                continue;
            }
            let c = cheirality(&r, &t, &n0, &n1);
            if best.as_ref().is_none_or(|b| c > b.2) {
                best = Some((r, t, c));
            }
        }
        best.map(|(r, t, c)| (r, t, c, Model::Homography))
    } else {
        let f = f.expect("score > 0 implies a model");
        let e = kk.transpose() * f * kk;
        let (mut r, mut t) = (Mat::default(), Mat::default());
        let mut m2 = Mat::default();
        let good = opencv::calib3d::recover_pose_estimated(&to_mat3(&e)?, &p0, &p1, &kmat, &mut r, &mut t, &mut m2)
            .map_err(Error::cv("recoverPose"))? as usize;
        let t = Vector3::new(
            *t.at::<f64>(0).map_err(Error::cv("t"))?,
            *t.at::<f64>(1).map_err(Error::cv("t"))?,
            *t.at::<f64>(2).map_err(Error::cv("t"))?,
        );
        Some((from_mat3(&r)?, t, good, Model::Fundamental))
    };
    Ok(best.and_then(|(r, t, c, model)| {
        let ok = c >= MIN_POINTS && t.norm() > 1e-12 && r.iter().all(|x| x.is_finite());
        ok.then(|| RelativePose {
            rotation: Rotation3::from_matrix(&r),
            translation: Unit::new_normalize(t),
            model,
            inliers: c,
        })
    }))
}

/// Ground-truth relative motion `x1 = R x0 + t` between two camera-to-world poses.
pub fn relative_ground_truth(pose0: &Isometry3<f64>, pose1: &Isometry3<f64>) -> Isometry3<f64> {
    pose1.inverse() * pose0
}

/// Rotation error `|log(R_est^-1 R_gt)|` in radians and the distance between unit translations
/// (0 when the ground truth does not move).
pub fn pose_errors(est: &RelativePose, gt: &Isometry3<f64>) -> (f64, f64) {
    let rot = (est.rotation.inverse() * gt.rotation.to_rotation_matrix()).angle();
    let tg = gt.translation.vector;
    let trans = if tg.norm() < 1e-9 { 0.0 } else { (est.translation.into_inner() - tg / tg.norm()).norm() };
    (rot, trans)
}

/// The ground truth seen in mirrored images: `M T M` with M the mirror of the flipped axes.
pub fn mirror(gt: &Isometry3<f64>, hflip: bool, vflip: bool) -> Isometry3<f64> {
    let m = Matrix3::from_diagonal(&Vector3::new(if hflip { -1.0 } else { 1.0 }, if vflip { -1.0 } else { 1.0 }, 1.0));
    let r = m * gt.rotation.to_rotation_matrix().matrix() * m;
    let t = m * gt.translation.vector;
    Isometry3::from_parts(t.into(), nalgebra::UnitQuaternion::from_matrix(&r))
}
