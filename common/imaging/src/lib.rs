//! expo's imaging core. Photometric maths (exposure, response, synthesis, calibration) are plain
//! functions on plain types; dataset readers and writers are the only file IO. Environments,
//! rewards, the classical controllers and the evaluation harness build on them. Cargo keeps
//! libtorch and Zenoh out of this crate: it opens no socket and runs no network.

pub mod ba;
pub mod borealhdr;
pub mod calibrate;
pub mod control;
pub mod dataset;
pub mod env;
pub mod error;
pub mod eval;
pub mod exposure;
pub mod features;
pub mod geometry;
pub mod image;
pub mod imageio;
pub mod kim;
pub mod response;
pub mod reward;
pub mod synth;
pub mod synthetic;
pub mod trajectory;
pub mod validate;
pub mod vo;
pub mod vocabulary;

pub use error::{Error, Result};
pub use exposure::{Exposure, ExposureBounds};
pub use image::Image;
pub use response::{Response, ResponseLut};
