//! A policy rollout in a live session: the threaded runner as the loop's policy, recorded with
//! its predicted chunks, hot-swapped on deploy, refused when the checkpoint does not fit the rig.

use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use anyhow::{Context, Result, anyhow, bail};
use policy::executor::{ObservationBuilder, check_fits};
use policy::remote::RemotePolicy;
use policy::runner::{ChunkPolicy, PolicyRunner, RunnerOptions};
use policy::{DiffusionPolicy, PolicyConfig, Precision};
use rig::RigCommand;

use super::{ControlMode, LiveSession, RecordingPlan};
use crate::live_policy::{ChunkRecorder, RunnerSource, SharedRunner};

/// A policy running on its own thread, ready to drive a session.
pub struct LivePolicy {
    runner: PolicyRunner,
    /// The checkpoint's name, as the window lists it.
    checkpoint: String,
    precision: Precision,
    /// What the policy reads and commands.
    config: PolicyConfig,
}

/// A policy rollout in progress.
#[derive(Debug, Clone)]
pub struct RolloutStatus {
    pub checkpoint: String,
    pub precision: Precision,
    pub chunks: u64,
    pub takeovers: usize,
    /// Actions queued by the runner for the coming ticks.
    pub queued: usize,
    /// Why the policy does not act, if it does not (an observation it cannot build, an
    /// inference that failed).
    pub error: Option<String>,
}

/// The live policy of a rollout.
pub(super) struct Rollout {
    runner: SharedRunner,
    checkpoint: String,
    precision: Precision,
    /// Writes the runner's chunks into the recording.
    chunks: ChunkRecorder,
}

impl LivePolicy {
    /// Starts `policy`'s runner, prepared for inference as it is, named `checkpoint`.
    pub fn start(policy: DiffusionPolicy, checkpoint: String) -> LivePolicy {
        let precision = policy.inference_precision();
        LivePolicy::running(policy, checkpoint, precision)
    }

    /// Connects to a policy served at `address` (`crease policy serve`). A chunk that does not
    /// come within `deadline` stops the runner: the loop holds the arms and the rollout's status
    /// names the server, until the rollout is started again.
    pub fn remote(address: &str, deadline: std::time::Duration) -> Result<LivePolicy> {
        let remote = RemotePolicy::connect(address, deadline)?;
        let hello = remote.hello().clone();
        let checkpoint = format!("{} at {address}", hello.checkpoint);
        Ok(LivePolicy::running(remote, checkpoint, hello.precision))
    }

    fn running(
        policy: impl ChunkPolicy + 'static,
        checkpoint: String,
        precision: Precision,
    ) -> LivePolicy {
        LivePolicy {
            config: policy.config().clone(),
            runner: PolicyRunner::start(policy, RunnerOptions::default(), false),
            checkpoint,
            precision,
        }
    }

    /// Loads the checkpoint at `dir` for inference in `precision` and starts it.
    pub fn load(dir: &Path, precision: Precision) -> Result<LivePolicy> {
        let (mut policy, _) = policy::checkpoint::load(dir, policy::device::select_device())
            .with_context(|| format!("loading {}", dir.display()))?;
        policy.prepare_for_inference(precision);
        Ok(LivePolicy::start(policy, dir.display().to_string()))
    }
}

impl LiveSession {
    /// Starts a recorded rollout of `policy`, ending the one before; a policy that does not fit
    /// the rig, or a recording that cannot start, is refused and nothing runs.
    pub fn start_rollout(&mut self, policy: LivePolicy, plan: &RecordingPlan) -> Result<()> {
        self.stop_rollout();
        let checkpoint = policy.checkpoint;
        self.fits(&policy.config).map_err(|mismatch| {
            anyhow!(
                "cannot roll out {checkpoint}: {mismatch}. Pick a checkpoint trained on this rig."
            )
        })?;
        self.start_recording(plan)
            .with_context(|| format!("cannot roll out {checkpoint}"))?;
        let source = RunnerSource::new(policy.runner, ObservationBuilder::new(&policy.config));
        self.deployed = Some(checkpoint.clone());
        self.rollout = Some(Rollout {
            runner: Arc::new(Mutex::new(source)),
            checkpoint,
            precision: policy.precision,
            chunks: ChunkRecorder::default(),
        });
        self.mode = ControlMode::Policy;
        self.apply_mode();
        Ok(())
    }

    /// Ends the rollout: closes an open takeover, keeps the recording, stops the runner.
    pub fn stop_rollout(&mut self) {
        if self.rollout.take().is_none() {
            return;
        }
        self.finish_recording(true);
        self.mode = ControlMode::Hold;
        self.apply_mode();
    }

    /// Hot-swaps the running policy, if the new one fits the rig and reads what the old one read.
    pub fn deploy(&mut self, policy: DiffusionPolicy, checkpoint: String) -> Result<()> {
        self.fits(&policy.config).map_err(|mismatch| {
            anyhow!(
                "cannot deploy {checkpoint}: {mismatch}. Pick a checkpoint trained on this rig."
            )
        })?;
        let Some(rollout) = &mut self.rollout else {
            bail!("No rollout is running: start one in the Operate tab first.");
        };
        let precision = policy.inference_precision();
        lock(&rollout.runner)
            .runner
            .swap(policy)
            .with_context(|| format!("cannot deploy {checkpoint}"))?;
        self.deployed = Some(checkpoint.clone());
        rollout.checkpoint = checkpoint;
        rollout.precision = precision;
        Ok(())
    }

    /// Whether a policy of `config` can drive the open rig.
    fn fits(&self, config: &PolicyConfig) -> Result<(), String> {
        let rig = self.rig().ok_or("no rig is open")?;
        check_fits(config, rig.description(), rig.landmarks().len()).map_err(|m| m.to_string())
    }

    /// Keeps a chunk the policy computed since the last tick, as it predicted it.
    pub(super) fn record_chunk(&mut self) {
        let Some(rollout) = &mut self.rollout else {
            return;
        };
        if let Err(error) = rollout
            .chunks
            .record(&rollout.runner, &self.recording.writer())
        {
            self.error = Some(format!("recording the predicted chunk failed: {error}"));
        }
    }
}

impl Rollout {
    /// The runner as the loop's policy source.
    pub(super) fn runner(&self) -> SharedRunner {
        self.runner.clone()
    }

    /// Why the newest observation could not be built, if it could not.
    pub(super) fn observation_error(&self) -> Option<String> {
        lock(&self.runner).error.clone()
    }

    pub(super) fn status(&self, takeovers: usize) -> RolloutStatus {
        let source = lock(&self.runner);
        RolloutStatus {
            checkpoint: self.checkpoint.clone(),
            precision: self.precision,
            chunks: source.runner.stats().chunks,
            takeovers,
            queued: source.runner.queued(),
            error: source.error.clone().or_else(|| source.runner.error()),
        }
    }

    /// The action in force and the queued ones.
    pub(super) fn upcoming(&self) -> Vec<RigCommand> {
        let upcoming = lock(&self.runner).runner.upcoming();
        upcoming.into_iter().map(|(_, command)| command).collect()
    }
}

fn lock(runner: &SharedRunner) -> MutexGuard<'_, RunnerSource> {
    runner.lock().unwrap_or_else(|e| e.into_inner())
}
