//! A pinhole camera's intrinsics (`camera.txt`), read and scaled to a working size.

use crate::{Error, Result};
use nalgebra::Matrix3;
use std::path::Path;

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl Intrinsics {
    /// Reads `camera.txt`: `fx fy cx cy width height` on one line.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let line = text.lines().position(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#')).unwrap_or(0);
        let v: Vec<f64> = text
            .lines()
            .nth(line)
            .unwrap_or("")
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| Error::Parse {
                path: path.into(),
                line: line + 1,
                msg: "expected numbers `fx fy cx cy width height`".into(),
            })?;
        if v.len() != 6 || v.iter().any(|x| !x.is_finite()) || v[0] <= 0.0 || v[1] <= 0.0 || v[4] < 1.0 || v[5] < 1.0 {
            return Err(Error::Parse {
                path: path.into(),
                line: line + 1,
                msg: "expected `fx fy cx cy width height`, positive".into(),
            });
        }
        Ok(Intrinsics { fx: v[0], fy: v[1], cx: v[2], cy: v[3], width: v[4] as usize, height: v[5] as usize })
    }

    /// The same camera for images resized to `width` x `height`.
    pub fn scaled(&self, width: usize, height: usize) -> Self {
        let (sx, sy) = (width as f64 / self.width as f64, height as f64 / self.height as f64);
        Intrinsics { fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy, width, height }
    }

    /// The camera matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
}
