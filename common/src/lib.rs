//! expo's pure core. Photometric maths (exposure, response, synthesis, calibration) are plain
//! functions on plain types; dataset readers and writers are the only file IO. Only `bus` (the
//! `bus` feature, on for the nodes and the launcher) opens sockets: it is the one place that
//! talks Zenoh.

pub mod agent;
pub mod borealhdr;
#[cfg(feature = "bus")]
pub mod bus;
pub mod calibrate;
pub mod cluster;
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
pub mod plot;
pub mod response;
pub mod reward;
pub mod synth;
pub mod synthetic;
pub mod trajectory;
pub mod validate;
pub mod wire;

pub use error::{Error, Result};
pub use exposure::{Exposure, ExposureBounds};
pub use image::Image;
pub use response::{Response, ResponseLut};
