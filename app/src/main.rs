//! The `crease` binary: one window for demonstrators, operators and annotators, and the command
//! line that scripts, tests and benchmarks use. Each subcommand lives in its own module.

mod sim_cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "crease", version, about = "Teach a bimanual robot to fold garments the way you like them folded.")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run, render and benchmark the simulated cloth-folding rig.
    #[command(subcommand)]
    Sim(sim_cli::SimCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(command) => sim_cli::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
