//! The learning half of the paper: SAC with a CNN encoder, in libtorch through tch. Plain
//! library code (no Zenoh) shared by the learner, the actors and the camera node.
//!
//! - `nets`: the encoder, actor and twin critic with the reference's parameter names;
//! - `adam`: Adam written out so its state can be checkpointed (same update as torch.optim.Adam);
//! - `sac`: the update (twin Q, target networks, adaptive alpha), float32 or bfloat16 compute;
//! - `replay`: the compact replay buffer (each frame stored once) and the samples-per-insert limiter;
//! - `weights`: policy weights as safetensors bytes with a version, validated on load;
//! - `checkpoint`: whole-learner save and resume, atomic on disk;
//! - `policy`: a loaded actor as a `Controller`;
//! - `fast`: the int8 fully connected head for one-stack inference (camera, actors).

pub mod adam;
pub mod checkpoint;
pub mod fast;
pub mod nets;
pub mod policy;
pub mod replay;
pub mod sac;
pub mod trainer;
pub mod weights;

pub use nets::NetConfig;
pub use sac::{Precision, Sac, SacConfig};
