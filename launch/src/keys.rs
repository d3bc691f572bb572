//! `expo keys generate`: an ed25519 key pair: the one a learner signs weights with and
//! receivers trust, or a robot's, which signs its uploads and the dataset store trusts
//! (`--name robot1`: the store reads the robot's name from the public key file's stem).

use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum KeysCmd {
    /// Write a new key pair: DIR/NAME.key (secret, PKCS#8 PEM, owner-only: the learner's
    /// `--signing-key`) and DIR/NAME.pub (public, SPKI PEM: receivers' `--trust`).
    Generate(GenerateArgs),
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
    #[arg(long)]
    pub out: PathBuf,
    /// File name of the pair (without extension).
    #[arg(long, default_value = "learner")]
    pub name: String,
}

pub fn run(cmd: KeysCmd) -> anyhow::Result<()> {
    match cmd {
        KeysCmd::Generate(a) => {
            anyhow::ensure!(
                !a.name.is_empty() && a.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)),
                "--name `{}`: letters, digits, `-`, `_` and `.` only",
                a.name
            );
            let (secret, public) = policy::signing::generate(&a.out, &a.name)?;
            println!("secret key (the learner's --signing-key, or a robot's --robot-key): {}", secret.display());
            println!(
                "public key (receivers' --trust for a learner's; `expo dataset serve --robots` for a robot's): {}",
                public.display()
            );
            Ok(())
        }
    }
}
