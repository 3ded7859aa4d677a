//! A policy on a rig's real-time control loop: the threaded runner fed by the one observation
//! builder, and its chunks recorded, as every live session's rollout runs it
//! ([`crate::live_session`]).

use std::sync::{Arc, Mutex};

use policy::executor::ObservationBuilder;
use policy::runner::{ActionSource, PolicyRunner};
use rig::RigCommand;
use teleop::arbiter::{PolicySource, SourceError, TickContext};

use crate::record::SharedWriter;

/// The threaded policy runner as the control loop's policy, shared so a window can read its
/// chunk and counters and swap its checkpoint.
pub type SharedRunner = Arc<Mutex<RunnerSource>>;

/// The live runner fed with observations built by the one observation builder.
pub struct RunnerSource {
    pub runner: PolicyRunner,
    builder: ObservationBuilder,
    /// Why the newest observation could not be built, if it could not.
    pub error: Option<String>,
}

impl RunnerSource {
    /// Runs `runner`, whose policy reads what `builder` builds.
    pub fn new(runner: PolicyRunner, builder: ObservationBuilder) -> Self {
        RunnerSource {
            runner,
            builder,
            error: None,
        }
    }
}

impl<R> PolicySource<R> for RunnerSource {
    fn observe(&mut self, context: &TickContext<'_, R>) {
        match self
            .builder
            .build(context.state, context.landmarks, context.frames)
        {
            Ok(observation) => {
                self.error = None;
                self.runner.observe(context.state.time_ns, observation);
            }
            Err(error) => self.error = Some(error.to_string()),
        }
    }

    fn act(&mut self, context: &TickContext<'_, R>) -> Result<Option<RigCommand>, SourceError> {
        Ok(self.runner.action_at(context.state.time_ns))
    }

    fn discard_pending(&mut self) {
        self.runner.flush();
    }

    fn pause(&mut self) {
        self.runner.pause();
    }

    fn resume(&mut self) {
        self.runner.resume();
    }
}

/// Writes each chunk the runner predicts into the episode being recorded
/// (`/policy/action_chunk`), once each.
#[derive(Debug, Default)]
pub struct ChunkRecorder {
    /// Chunks already written.
    recorded: u64,
}

impl ChunkRecorder {
    /// Records the runner's newest chunk if it is new and an episode is being recorded.
    pub fn record(
        &mut self,
        runner: &SharedRunner,
        writer: &SharedWriter,
    ) -> Result<(), recorder::RecorderError> {
        let source = runner.lock().unwrap_or_else(|e| e.into_inner());
        let chunks = source.runner.stats().chunks;
        if chunks <= self.recorded {
            return Ok(());
        }
        self.recorded = chunks;
        let step_s = source.runner.period_ns() as f64 * 1e-9;
        let actions = source.runner.upcoming();
        drop(source);
        let mut guard = writer.lock().unwrap_or_else(|e| e.into_inner());
        let (Some(writer), Some((first_ns, _))) = (guard.as_mut(), actions.first()) else {
            return Ok(());
        };
        let vectors: Vec<[f32; rig::ACTION_DIM]> = actions
            .iter()
            .map(|(_, a)| a.to_vector().map(|v| v as f32))
            .collect();
        writer.record_action_chunk(*first_ns, step_s, &vectors)
    }
}
