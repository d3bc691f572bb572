//! A sequence loaded for simulation: every bracket at the working size, its reference exposures,
//! the response, and the ground truth where the sequence has it (the environment's and the
//! simulated camera's input).

use crate::dataset::{Bracket, Sequence};
use crate::intrinsics::Intrinsics;
use crate::response::{Response, ResponseLut};
use crate::synth::reference_exposure;
use crate::{Error, Exposure, ExposureBounds, Result};
use nalgebra::Isometry3;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// A sequence loaded for simulation: every bracket at the working size, the reference exposures,
/// the response, and (when the sequence has them) ground-truth poses and intrinsics.
pub struct SequenceData {
    pub dir: PathBuf,
    pub brackets: Vec<Bracket>,
    /// Per bracket: from expo_ref.txt, else the exposure whose synthesised mean is 0.5.
    pub expo_ref: Vec<Exposure>,
    pub poses: Option<Vec<Isometry3<f64>>>,
    /// Scaled to the working size.
    pub intrinsics: Option<Intrinsics>,
    pub response: Response,
    pub lut: ResponseLut,
    pub work_size: (usize, usize),
}

impl SequenceData {
    /// Loads `dir`; `response` overrides the sequence's own pcalib.txt / crf.yaml.
    pub fn load(dir: &Path, work_size: (usize, usize), response: Option<Response>) -> Result<Self> {
        let seq = Sequence::open(dir)?;
        let response = match response {
            Some(r) => r,
            None => {
                let p = seq.response_path().ok_or_else(|| Error::Dataset {
                    path: dir.into(),
                    msg: "no response curve (pcalib.txt or crf.yaml); pass one explicitly".into(),
                })?;
                Response::from_file(&p)?
            }
        };
        let lut = response.lut();
        let brackets: Vec<Bracket> =
            (0..seq.len()).into_par_iter().map(|b| seq.load_bracket(b, Some(work_size))).collect::<Result<_>>()?;
        let expo_ref = match &seq.expo_ref {
            Some(r) => r.clone(),
            None => brackets.par_iter().map(|b| reference_exposure(&lut, b, 0.5, &ExposureBounds::default())).collect(),
        };
        let gt = dir.join("groundtruth.txt");
        let poses = if gt.is_file() {
            let p = crate::trajectory::read_tum(&gt)?;
            if p.len() != brackets.len() {
                return Err(Error::Dataset {
                    path: gt,
                    msg: format!("{} poses for {} brackets", p.len(), brackets.len()),
                });
            }
            Some(p.into_iter().map(|s| s.pose).collect())
        } else {
            None
        };
        let cam = dir.join("camera.txt");
        let intrinsics =
            if cam.is_file() { Some(Intrinsics::read(&cam)?.scaled(work_size.0, work_size.1)) } else { None };
        Ok(SequenceData { dir: dir.into(), brackets, expo_ref, poses, intrinsics, response, lut, work_size })
    }

    pub fn len(&self) -> usize {
        self.brackets.len()
    }
    pub fn is_empty(&self) -> bool {
        self.brackets.is_empty()
    }
}
