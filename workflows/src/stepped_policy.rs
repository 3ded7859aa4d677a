//! The policy of the simulated rig's stepped control loops (`crease eval`, `crease rollout`):
//! the stepped executor behind the loop's policy interface, and the one way both run an episode.
//! The loop runs at the rig's control rate (50 Hz by default); the executor applies each 10 Hz
//! action at its timestamp and holds it until the next.

use std::sync::{Arc, Mutex};

use policy::executor::SteppedExecutor;
use recorder::EpisodeWriter;
use rig::{ACTION_DIM, RigCommand};
use sim::driver::SimDriver;
use teleop::arbiter::{PolicySource, SourceError, TickContext};
use teleop::control::{ControlLoop, TickSummary};
use teleop::takeover::TakeoverSegment;

/// A policy shared between the loop that runs it and the caller that reads its counters.
pub type SharedPolicy = Arc<Mutex<SteppedPolicy>>;

/// Runs one simulated episode under `policy` (reset first, its chunks recorded into `writer`)
/// until the simulator ends it: the control loop on a stepped clock at the rig's rate,
/// `configure` adding sinks and operators, `on_tick` seeing every tick. Returns the loop (its
/// rig holds the score) and the takeover segments.
pub fn run_episode(
    policy: &SharedPolicy,
    rig: SimDriver,
    writer: Option<Arc<Mutex<Option<EpisodeWriter>>>>,
    configure: impl FnOnce(ControlLoop<SimDriver>) -> ControlLoop<SimDriver>,
    mut on_tick: impl FnMut(&TickSummary),
) -> anyhow::Result<(ControlLoop<SimDriver>, Vec<TakeoverSegment>)> {
    lock(policy).reset(writer);
    let mut control =
        configure(crate::episode::stepped_loop(rig).with_policy(Box::new(policy.clone())));
    let segments = control.run(|tick, rig| {
        on_tick(tick);
        !rig.sim().is_done()
    })?;
    if let Some(error) = lock(policy).error.take() {
        anyhow::bail!("the policy failed: {error}");
    }
    Ok((control, segments))
}

/// The shared policy, locked.
pub fn lock(policy: &SharedPolicy) -> std::sync::MutexGuard<'_, SteppedPolicy> {
    policy.lock().unwrap_or_else(|e| e.into_inner())
}

/// The diffusion policy in the stepped executor as the control loop's policy on the simulated
/// rig: on a stepped clock the loop waits for each inference instead of running ahead of it.
/// Each predicted chunk is recorded into the episode, if there is one.
pub struct SteppedPolicy {
    pub executor: SteppedExecutor,
    /// Why the policy failed, if it did (the loop holds and goes on).
    pub error: Option<String>,
    /// The episode each predicted chunk is recorded into (`/policy/action_chunk`).
    writer: Option<Arc<Mutex<Option<EpisodeWriter>>>>,
}

impl SteppedPolicy {
    /// Runs `executor`.
    pub fn new(executor: SteppedExecutor) -> Self {
        SteppedPolicy {
            executor,
            error: None,
            writer: None,
        }
    }

    /// Forgets everything of the previous episode; chunks go into `writer` from now on.
    pub fn reset(&mut self, writer: Option<Arc<Mutex<Option<EpisodeWriter>>>>) {
        self.executor.reset();
        self.error = None;
        self.writer = writer;
    }

    /// Keeps a predicted chunk in the episode, one action per policy period from `time_ns`.
    fn record_chunk(&mut self, time_ns: u64, chunk: &[Vec<f64>]) {
        let Some(writer) = &self.writer else {
            return;
        };
        let mut guard = writer.lock().unwrap_or_else(|e| e.into_inner());
        let Some(writer) = guard.as_mut() else {
            return;
        };
        let actions: Vec<[f32; ACTION_DIM]> = chunk
            .iter()
            .map(|a| std::array::from_fn(|k| a.get(k).map_or(f32::NAN, |v| *v as f32)))
            .collect();
        let step_s = 1.0 / self.executor.policy().config.rate_hz;
        if let Err(error) = writer.record_action_chunk(time_ns, step_s, &actions) {
            self.error = Some(format!("recording the action chunk: {error}"));
        }
    }
}

impl PolicySource<SimDriver> for SteppedPolicy {
    fn observe(&mut self, context: &TickContext<'_, SimDriver>) {
        let observation =
            self.executor
                .builder()
                .build(context.state, context.landmarks, context.frames);
        match observation {
            Ok(step) => self.executor.observe(context.state.time_ns, step),
            Err(e) => self.error = Some(e.to_string()),
        }
    }

    fn act(
        &mut self,
        context: &TickContext<'_, SimDriver>,
    ) -> Result<Option<RigCommand>, SourceError> {
        let step = self
            .executor
            .act(context.state.time_ns)
            .inspect_err(|e| self.error = Some(format!("{e:#}")))?;
        if let Some((time_ns, chunk)) = &step.new_chunk {
            self.record_chunk(*time_ns, chunk);
        }
        Ok(step.command)
    }

    fn discard_pending(&mut self) {
        self.executor.discard_pending();
    }
}
