//! Worlds to train and judge on, as library code a test or tool uses without `expo`: the
//! embedded synthetic generator (`synthetic`: procedural HDR scenes, brackets through a response
//! with sensor noise, ground-truth trajectories), response calibration from brackets
//! (`calibrate`, Debevec & Malik) and the check of a response against real brackets
//! (`validate`). Above `imaging`, below the evaluation and the command line; the robot never
//! builds it.

pub mod calibrate;
pub mod synthetic;
pub mod validate;

use imaging::{Error, Response, Result};
use std::path::Path;

/// The response a sequence is rendered or checked with, and where it came from: `linear`, a
/// g_func YAML or pcalib file, or (none given) the sequence's own pcalib.txt or crf.yaml.
pub fn resolve_response(seq_dir: &Path, crf: Option<&str>) -> Result<(Response, String)> {
    match crf {
        Some("linear") => Ok((Response::linear(), "linear".into())),
        Some(p) => Ok((Response::from_file(Path::new(p))?, p.to_string())),
        None => {
            let p = Response::find_beside(seq_dir).ok_or_else(|| {
                Error::invalid(
                    &seq_dir.display().to_string(),
                    "no pcalib.txt or crf.yaml; pass --crf FILE (or --crf linear)",
                )
            })?;
            Ok((Response::from_file(&p)?, p.display().to_string()))
        }
    }
}
