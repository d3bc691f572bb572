//! The learning half of the paper: SAC with a CNN encoder, in libtorch through tch. Plain
//! library code (no Zenoh) for the learner, the actors, evaluation and the camera node's exact
//! path. Weights parsing and the fast one-stack inference live below it, in `policy`.
//!
//! - `nets`: the encoder, actor and twin critic with the reference's parameter names;
//! - `adam`: Adam written out so its state can be checkpointed (same update as torch.optim.Adam);
//! - `sac`: the update (twin Q, target networks, adaptive alpha), float32 or bfloat16 compute;
//! - `cpu`: what the CPU computes natively (`--precision auto`), its name for reports;
//! - `replay`: the compact replay buffer (each frame stored once) and the samples-per-insert limiter;
//! - `checkpoint`: whole-learner save and resume, atomic on disk;
//! - `ingest`: transition batches from many actors into the replay, episode by episode;
//! - `policy`: a loaded actor as a `Controller` (exact, or `policy::fast` for one stack);
//! - `trainer`: the single-process training loop.

pub mod adam;
pub mod checkpoint;
pub mod cpu;
pub mod ingest;
pub mod nets;
pub mod policy;
pub mod replay;
pub mod sac;
pub mod trainer;

pub use nets::{policy_weights, NetConfig};
pub use sac::{Precision, Sac, SacConfig};
