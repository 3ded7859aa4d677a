//! crease's workflows as library calls: what the CLI's subcommands and the window's buttons do,
//! with the rig, the dataset and the policy crates underneath.
//!
//! - [`episode`]: one simulated episode on the control loop, driven by the scripted expert.
//! - [`stepped_policy`]: a diffusion policy on the simulated rig's stepped loop (`crease eval`,
//!   `crease rollout`).
//! - [`episode_sink`]: a recorder episode as the control loop's tick sink (every loop that
//!   records).

pub mod episode;
pub mod episode_sink;
pub mod stepped_policy;
