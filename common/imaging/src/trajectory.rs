//! Camera trajectories in TUM format: `timestamp tx ty tz qx qy qz qw`, one pose per line,
//! the camera-to-world transform.

use crate::{Error, Result};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::fmt::Write as _;
use std::path::Path;

/// A timestamped camera-to-world pose.
#[derive(Clone, Debug, PartialEq)]
pub struct StampedPose {
    pub timestamp: f64,
    pub pose: Isometry3<f64>,
}

pub fn to_tum(poses: &[StampedPose]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for p in poses {
        let t = p.pose.translation.vector;
        let q = p.pose.rotation.quaternion();
        let _ = writeln!(
            s,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            p.timestamp, t.x, t.y, t.z, q.i, q.j, q.k, q.w
        );
    }
    s
}

pub fn parse_tum(text: &str, origin: &Path) -> Result<Vec<StampedPose>> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let t = raw.split('#').next().unwrap_or("").trim();
        if t.is_empty() {
            continue;
        }
        let err = |msg: String| Error::Parse { path: origin.into(), line: i + 1, msg };
        let v: Vec<f64> = t
            .split_whitespace()
            .map(|f| f.parse::<f64>().map_err(|_| err(format!("`{f}` is not a number"))))
            .collect::<Result<_>>()?;
        if v.len() != 8 {
            return Err(err(format!("expected 8 fields `timestamp tx ty tz qx qy qz qw`, got {}", v.len())));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(err("non-finite value".into()));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 1e-9 {
            return Err(err("zero quaternion".into()));
        }
        out.push(StampedPose {
            timestamp: v[0],
            pose: Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(q)),
        });
    }
    Ok(out)
}

pub fn read_tum(path: &Path) -> Result<Vec<StampedPose>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_tum(&text, path)
}

/// Relative pose error over consecutive pairs, as evo computes it with delta = 1 frame and no
/// alignment: `E_i = (Q_i^-1 Q_{i+1})^-1 (P_i^-1 P_{i+1})`; RMSE and max of `|t(E)|` and of the
/// rotation angle of E (degrees).
pub fn relative_pose_error(gt: &[Isometry3<f64>], est: &[Isometry3<f64>]) -> (f64, f64, f64, f64) {
    let n = gt.len().min(est.len());
    let (mut t2, mut tmax, mut r2, mut rmax) = (0.0, 0.0f64, 0.0, 0.0f64);
    for i in 0..n.saturating_sub(1) {
        let e = (gt[i].inverse() * gt[i + 1]).inverse() * (est[i].inverse() * est[i + 1]);
        let t = e.translation.vector.norm();
        let r = e.rotation.angle().to_degrees();
        t2 += t * t;
        r2 += r * r;
        tmax = tmax.max(t);
        rmax = rmax.max(r);
    }
    let m = (n.saturating_sub(1)).max(1) as f64;
    ((t2 / m).sqrt(), tmax, (r2 / m).sqrt(), rmax)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn tum_round_trip() {
        let pose = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, 0.2, -0.3));
        let text = to_tum(&[StampedPose { timestamp: 12.5, pose }]);
        let back = parse_tum(&text, Path::new("gt.txt")).unwrap();
        assert_eq!(back.len(), 1);
        assert!((back[0].pose.translation.vector - pose.translation.vector).norm() < 1e-8);
        assert!(back[0].pose.rotation.angle_to(&pose.rotation) < 1e-8);
        let e = parse_tum("1 2 3\n", Path::new("gt.txt")).unwrap_err().to_string();
        assert!(e.starts_with("gt.txt:1: expected 8 fields"), "{e}");
    }
}
