//! crease's workflows as library calls: what the CLI's subcommands and the window's buttons do,
//! with the rig, the dataset and the policy crates underneath.
//!
//! - [`episode`]: one simulated episode on the control loop, driven by the scripted expert.
//! - [`stepped_policy`]: a diffusion policy on the simulated rig's stepped loop (`crease eval`,
//!   `crease rollout`).
//! - [`episode_sink`]: a recorder episode as the control loop's tick sink (every loop that
//!   records).
//! - [`episode_meta`]: every episode's metadata, built one way, its preference registered.
//! - [`record`]: expert demonstrations recorded into a dataset, and the one way a stepped
//!   episode is recorded.
//! - [`rollout`]: recorded, scored policy rollouts, optionally supervised by the expert.
//! - [`live_policy`]: the threaded policy runner as a real-time loop's policy, and its chunks
//!   recorded.
//! - [`live_session`]: the one live session: a rig in real time, whoever drives it, recording,
//!   takeover and the episode's end (the window, `crease teleop`, `crease rollout` on real arms).
//! - [`train`]: training on a dataset's catalog, with progress through a [`train::TrainObserver`].
//! - [`guide`]: a policy and a model of its losers as one checkpoint guided away from them.
//! - [`evaluate`]: a checkpoint scored over seeded runs in the simulator.
//! - [`ab_test`]: the paper's Bayesian A/B test of two policies' success rates.
//! - [`experiment`]: the paper's protocol end to end, resumably (`crease experiment`).
//! - [`checkpoints`]: the catalog as the one checkpoint index, exported to `checkpoints.json`.
//! - [`png_file`]: RGB frames as PNG files.
//! - [`panics`]: what a caught panic said.
//! - [`rig_check`]: a real rig's controllers read, jogged and benchmarked (`crease rig`).

pub mod ab_test;
pub mod checkpoints;
pub mod episode;
pub mod episode_meta;
pub mod episode_sink;
pub mod evaluate;
pub mod experiment;
pub mod guide;
pub mod live_policy;
pub mod live_session;
pub mod panics;
pub mod png_file;
pub mod record;
pub mod rig_check;
pub mod rollout;
pub mod stepped_policy;
pub mod train;
