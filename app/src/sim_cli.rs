//! `crease sim ...`: placeholder until the sim crate lands (replaced by the sim work).
use clap::Subcommand;

#[derive(Subcommand)]
pub enum SimCommand {}

pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {}
}
