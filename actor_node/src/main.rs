//! actor_node: simulator actors that stream experience to the learner over Zenoh.
//! The environment and transport arrive with later work; today it only documents itself.

use clap::Parser;

/// Runs simulator environments with the current policy and publishes transitions over Zenoh.
/// (Not implemented yet: the photometric simulator it will drive is `expo sim`.)
#[derive(Parser, Debug)]
#[command(name = "actor_node", version)]
struct Args {}

fn main() -> anyhow::Result<()> {
    let _ = Args::parse();
    anyhow::bail!("actor_node is not implemented yet; see `expo --help` for what runs today")
}
