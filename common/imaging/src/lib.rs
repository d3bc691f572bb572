//! expo's imaging core: photometric maths (exposure, response, synthesis) as plain functions on
//! plain types, the datasets (sequences, brackets, trajectories, BorealHDR, intrinsics, a
//! sequence loaded for simulation) and the classical controllers (Built-in, Shim, Zhang,
//! Zhang 2024, Kim). OpenCV's image codecs and resizing only: features and two-view geometry
//! are `vision`'s, the environment, rewards and evaluation `sim`'s, the synthetic scenes and
//! calibration `launch`'s, so the robot's camera node builds none of them. Cargo keeps libtorch
//! and Zenoh out of this crate: it opens no socket and runs no network.

pub mod borealhdr;
pub mod builtin;
pub mod control;
pub mod dataset;
pub mod error;
pub mod exposure;
pub mod fixed;
pub mod image;
pub mod imageio;
pub mod intrinsics;
pub mod kim;
pub mod registry;
pub mod response;
pub mod sequence;
pub mod shim;
pub mod synth;
pub mod trajectory;
pub mod zhang;
pub mod zhang24;

pub use error::{Error, Result};
pub use exposure::{Exposure, ExposureBounds};
pub use image::Image;
pub use response::{Response, ResponseLut};
