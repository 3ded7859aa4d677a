//! A policy on a rig's real-time control loop: the threaded runner fed by the one observation
//! builder, as the window's Operate tab runs it, and [`roll_out`], a recorded rollout of a
//! checkpoint on any rig in real time with operators who may take over (`crease rollout --rig
//! FILE.toml` on real arms).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use policy::Precision;
use policy::executor::{ObservationBuilder, check_fits};
use policy::runner::{ActionSource, PolicyRunner, RunnerOptions};
use recorder::{Dataset, EpisodeMeta, WriterOptions};
use rig::{Rig, RigCommand};
use teleop::arbiter::{Operator, PolicySource, SourceError, TickContext};
use teleop::control::{ControlLoop, LoopConfig, Pacing};

use crate::episode_sink::EpisodeSink;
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
/// (`/policy/action_chunk`), once each: the window's rollouts and [`roll_out`] alike.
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

/// A recorded real-time rollout.
pub struct LiveRolloutRequest {
    pub checkpoint: PathBuf,
    pub precision: Precision,
    pub duration: Duration,
    /// The episode's metadata (task, operator, rig); its source is set to rollout.
    pub meta: EpisodeMeta,
}

/// What a live rollout did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LiveRollout {
    pub episode: PathBuf,
    pub ticks: u64,
    pub chunks: u64,
    /// Takeover segments the operators recorded.
    pub takeovers: usize,
    /// Why the rig stopped early (an e-stop or a fault), if it did.
    pub stopped: Option<String>,
    /// Why the policy did not act at the end, if it did not (an observation it could not build,
    /// an inference that failed).
    pub policy_error: Option<String>,
}

/// Rolls the checkpoint out on `rig` for the request's duration in real time, `operators`
/// able to take over, recording one episode into `dataset`; `progress` sees the seconds run.
pub fn roll_out<R: Rig + 'static>(
    rig: R,
    operators: Vec<Box<dyn Operator<R>>>,
    dataset: &mut Dataset,
    request: LiveRolloutRequest,
    progress: &mut dyn FnMut(f64),
) -> Result<LiveRollout> {
    let (mut policy, _) =
        policy::checkpoint::load(&request.checkpoint, policy::device::select_device())
            .with_context(|| format!("loading {}", request.checkpoint.display()))?;
    policy.prepare_for_inference(request.precision);
    if let Err(mismatch) = check_fits(&policy.config, rig.description(), rig.landmarks().len()) {
        bail!(
            "{} does not fit this rig: {mismatch}",
            request.checkpoint.display()
        );
    }
    let builder = ObservationBuilder::new(&policy.config);
    let runner = PolicyRunner::start(policy, RunnerOptions::default(), false);
    let source: SharedRunner = Arc::new(Mutex::new(RunnerSource::new(runner, builder)));
    let mut meta = request.meta;
    meta.source = recorder::EpisodeSource::Rollout;
    let writer: SharedWriter = Arc::new(Mutex::new(Some(
        dataset.begin_episode(meta, WriterOptions::default())?,
    )));
    let mut chunks = ChunkRecorder::default();
    let mut chunk_error = None;
    let config = LoopConfig {
        rate_hz: rig.description().control_rate_hz,
        pacing: Pacing::RealTime,
        ..LoopConfig::default()
    };
    let mut control =
        ControlLoop::new(rig, config).with_sink(Box::new(EpisodeSink::new(writer.clone())));
    control.set_sources(operators, Some(Box::new(source.clone())));
    let started = Instant::now();
    let mut ticks = 0;
    let mut stopped = None;
    let segments = control.run(|_, _| {
        ticks += 1;
        progress(started.elapsed().as_secs_f64());
        if let Err(error) = chunks.record(&source, &writer) {
            chunk_error = Some(error);
            return false;
        }
        started.elapsed() < request.duration
    })?;
    if let Some(error) = chunk_error {
        bail!("recording the predicted chunk failed: {error}");
    }
    if let Some(reason) = control.estop_reason() {
        stopped = Some(reason.to_string());
    }
    let writer = writer.lock().unwrap_or_else(|e| e.into_inner()).take();
    let finished = match writer {
        Some(writer) => dataset.finish_episode(writer)?,
        None => bail!("the recording was closed before the rollout ended"),
    };
    let source = source.lock().unwrap_or_else(|e| e.into_inner());
    let chunks = source.runner.stats().chunks;
    let policy_error = source.error.clone().or_else(|| source.runner.error());
    drop(source);
    Ok(LiveRollout {
        episode: finished.path,
        ticks,
        chunks,
        takeovers: segments.len(),
        stopped,
        policy_error,
    })
}
