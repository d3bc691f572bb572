//! learner_node: the SAC learner that owns the replay buffer and broadcasts weights.
//! The agent and transport arrive with later work; today it only documents itself.

use clap::Parser;

/// Trains SAC on transitions from actors and broadcasts policy weights over Zenoh.
/// (Not implemented yet: the datasets it will learn from come from `expo dataset`.)
#[derive(Parser, Debug)]
#[command(name = "learner_node", version)]
struct Args {}

fn main() -> anyhow::Result<()> {
    let _ = Args::parse();
    anyhow::bail!("learner_node is not implemented yet; see `expo --help` for what runs today")
}
