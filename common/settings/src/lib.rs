//! The hyper-parameters of training (`train`): plain, documented, validated data, a bad value
//! an error naming the field. No tch and no sockets, so every node, the camera node's lean build
//! included, reads the same files. The launch file that describes a distributed run is
//! `node::cluster`'s.

pub mod train;

pub use train::{Precision, Quant, ReplayConfig, SacConfig, TrainConfig};
