//! The actor's architecture: `settings::net` (the network's shape is a setting the launch file,
//! the weights file and the wire all carry), named here as well for the runtime's users.

pub use settings::net::*;
