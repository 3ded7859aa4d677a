//! crease's end-to-end tests: each module drives the real `crease` binary (and, where a file
//! format is the point, the library crates and official readers) the way a user would.
//!
//! One test binary, not one per file: each links the whole application, and linking ten of
//! them took minutes of every fresh build.

mod common;
mod experiment_cli;
mod fake_lite6;
mod lerobot_export;
mod policy_cli;
mod recorder_cli;
mod recorder_interop;
mod recorder_kill;
mod rig_drivers;
mod sim_cli;
mod teleop_bench;
mod teleop_headset;
mod teleop_rollout;
