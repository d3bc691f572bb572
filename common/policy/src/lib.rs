//! The policy runtime: what a node needs to run a trained actor, without libtorch.
//!
//! - `net`: the architecture (`NetConfig`) and the actor's parameter names and shapes;
//! - `weights`: `PolicyWeights`, safetensors bytes parsed and validated (names, shapes, dtype,
//!   finite values, checksum) before anything uses them; atomic writes;
//! - `fast`: one-stack inference on plain `f32` slices (`FastHead`): direct convolutions and an
//!   16-bit integer hidden layers, AVX-512, AVX2 or portable kernels chosen at run time;
//! - `runtime`: `PolicyController`, a policy as an exposure controller on a `OneStack` backend;
//! - `signing`: ed25519-signed weights messages (`Signer`), trusted keys (`Trust`), ordering by
//!   (run, version) (`Order`);
//! - `step`: `ControlStep`, the camera's per-frame computation (frame in, next exposure out);
//! - `swap`: `Swap`, new weights validated off the control loop and swapped in between frames.

pub mod fast;
pub mod net;
pub mod npy;
pub mod runtime;
pub mod signing;
pub mod step;
pub mod swap;
pub mod weights;

pub use net::NetConfig;
pub use runtime::{OneStack, PolicyController};
pub use weights::PolicyWeights;
