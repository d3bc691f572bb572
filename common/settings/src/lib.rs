//! The hyper-parameters of training (`train`, the environment's `env` and `reward`, and the
//! network's shape, `net`):
//! plain, documented, validated data, a bad value an error naming the field. No tch, no sockets
//! and no feature matching, so every node, the camera node's lean build included, reads the
//! same files. The launch file that describes a distributed run is `node::cluster`'s.

pub mod env;
pub mod net;
pub mod reward;
pub mod train;

pub use train::{Precision, Quant, ReplayConfig, SacConfig, TrainConfig};
