//! The `crease` binary: one window for demonstrators, operators and annotators, and the command
//! line that scripts, tests and benchmarks use. Each subcommand lives in its own module.

mod bench_output;
mod calibration;
mod dataset_cli;
mod eval_cli;
mod experiment_cli;
mod fake_lite6_cli;
mod gui;
mod policy_cli;
mod quest_sim_cli;
mod record_cli;
mod rerun_stream;
mod rerun_viewer;
mod rig_cli;
mod rollout_cli;
mod sim_cli;
mod teleop_cli;
mod train_cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "crease",
    version,
    about = "Teach a bimanual robot to fold garments the way you like them folded."
)]
struct Cli {
    /// Without a subcommand, crease opens its window on the simulated rig.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Open the window (what `crease` alone does), with options.
    Gui(gui::GuiArgs),
    /// Run, render and benchmark the simulated cloth-folding rig.
    #[command(subcommand)]
    Sim(sim_cli::SimCommand),
    /// Train a policy with DDPM or a preference loss on a dataset's catalog.
    Train(train_cli::TrainArgs),
    /// Distil a trained checkpoint into a student of 1 to 3 network evaluations per chunk.
    Distill(train_cli::DistillArgs),
    /// Roll a checkpoint out in the simulated rig and report the paper's score.
    Eval(eval_cli::EvalArgs),
    /// Run the paper's experiment in the simulator from a plan file, resumably.
    Experiment(experiment_cli::ExperimentArgs),
    /// Policy presets and the policy benchmark.
    #[command(subcommand)]
    Policy(policy_cli::PolicyCommand),
    /// Record episodes into a dataset (simulated expert demonstrations), or benchmark recording.
    #[command(subcommand)]
    Record(record_cli::RecordCommand),
    /// List, inspect, label and recover the episodes of a dataset.
    #[command(subcommand)]
    Dataset(dataset_cli::DatasetCommand),
    /// Headless teleop of a rig from a Quest2ROS headset; `teleop bench` measures it.
    Teleop(teleop_cli::TeleopArgs),
    /// A stand-in Quest headset that plays a controller script into a teleop endpoint.
    QuestSim(quest_sim_cli::QuestSimArgs),
    /// Headless policy rollouts on the simulated rig, recorded and scored, with auto-takeover.
    Rollout(rollout_cli::RolloutArgs),
    /// A fake Lite6 controller on the network, for demos and driver work without an arm.
    FakeLite6(fake_lite6_cli::FakeLite6Args),
    /// Check a real rig's devices (`rig check FILE`), or benchmark its streaming.
    #[command(subcommand)]
    Rig(rig_cli::RigCommand),
}

fn main() -> ExitCode {
    // Before any thread starts, so that every thread allocates from the main arena.
    policy::device::keep_freed_memory();
    let cli = Cli::parse();
    // What the crates log (a headset connecting, a frame dropped and why, a policy failing) goes
    // to stderr; CREASE_LOG takes a filter such as `debug` or `teleop=debug`.
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("CREASE_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let result = match cli.command {
        None => gui::run(gui::GuiArgs::default()),
        Some(Command::Gui(args)) => gui::run(args),
        Some(Command::Sim(command)) => sim_cli::run(command),
        Some(Command::Train(args)) => train_cli::run(args),
        Some(Command::Distill(args)) => train_cli::distill(args),
        Some(Command::Eval(args)) => eval_cli::run(args),
        Some(Command::Experiment(args)) => experiment_cli::run(args),
        Some(Command::Policy(command)) => policy_cli::run(command),
        Some(Command::Record(command)) => record_cli::run(command),
        Some(Command::Dataset(command)) => dataset_cli::run(command),
        Some(Command::Teleop(args)) => teleop_cli::run(args),
        Some(Command::QuestSim(args)) => quest_sim_cli::run(args),
        Some(Command::Rollout(args)) => rollout_cli::run(args),
        Some(Command::FakeLite6(args)) => fake_lite6_cli::run(args),
        Some(Command::Rig(command)) => rig_cli::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
