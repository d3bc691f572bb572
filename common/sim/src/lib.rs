//! expo's simulator: the exposure-control environment (`env`, the paper's Sect. IV), its three
//! rewards (`reward`) and the evaluation harness (`eval`: controllers over a sequence, the
//! paper's figures, the keyframe VO), on `imaging` and `vision`. The actors and the learner's
//! tools run it; the camera node does not.

pub mod env;
pub mod eval;
pub mod reward;
