//! camera_node: live exposure control of a GenICam camera, with policy hot-swap.
//! The camera and transport arrive with later work; today it only documents itself.

use clap::Parser;

/// Drives a camera frame by frame with a policy received over Zenoh.
/// (Not implemented yet: its simulated camera will replay `expo sim` sequences.)
#[derive(Parser, Debug)]
#[command(name = "camera_node", version)]
struct Args {}

fn main() -> anyhow::Result<()> {
    let _ = Args::parse();
    anyhow::bail!("camera_node is not implemented yet; see `expo --help` for what runs today")
}
