//! Recorded, scored policy rollouts on the simulated rig (`crease rollout`): the stepped policy
//! on the control loop with the safety filter, optionally supervised by the scripted expert,
//! which takes over when the policy stalls or goes wrong (its segments are marked in the
//! episode and are what the rollout teaches).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use drivers::TaskInfo;
use policy::Precision;
use policy::executor::SteppedExecutor;
use recorder::{Dataset, EpisodeSource};
use rig::Robot;
use serde::Serialize;
use sim::driver::SimDriver;
use sim::{Expert, SimOptions, SimRig, Task};
use teleop::supervisor::{AutoTakeover, AutoTakeoverConfig};
use teleop::takeover::TakeoverSegment;

use crate::episode::EpisodeOutcome;
use crate::episode_meta::EpisodeOrigin;
use crate::episode_sink::EpisodeSink;
use crate::record::{RunEnd, record_stepped_episode, recorded_outcome};
use crate::stepped_policy::{self, SharedPolicy, SteppedPolicy};

/// Rollouts of a checkpoint on one simulated task, seeds `first_seed`, +1, ...
#[derive(Debug, Clone)]
pub struct RolloutRequest {
    pub checkpoint: PathBuf,
    /// Garment folder; `None` for the default assets.
    pub assets: Option<PathBuf>,
    pub garment: String,
    pub preference: String,
    pub episodes: u64,
    pub first_seed: u64,
    /// The scripted expert's supervision, if it takes over.
    pub auto_takeover: Option<AutoTakeoverConfig>,
    pub precision: Precision,
}

/// One recorded rollout.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutEpisode {
    pub seed: u64,
    pub score: f64,
    pub end_reason: String,
    pub sim_seconds: f64,
    pub ticks: u64,
    pub takeovers: Vec<TakeoverSegment>,
    /// Chunks the policy inferred so far over the rollouts.
    pub inferences: u64,
    /// The episode's id in the catalog.
    pub id: String,
    /// The episode file.
    pub episode: String,
}

/// Rolls the request's checkpoint out into `dataset`, `on_episode` seeing each rollout.
pub fn roll_out(
    dataset: &mut Dataset,
    request: &RolloutRequest,
    on_episode: &mut dyn FnMut(&RolloutEpisode),
) -> Result<Vec<RolloutEpisode>> {
    if request.episodes == 0 {
        bail!("a rollout needs at least 1 episode");
    }
    if let Some(config) = &request.auto_takeover
        && !(config.stall_s.is_finite() && config.stall_s > 0.0)
    {
        bail!(
            "the auto-takeover's stall time, {} s, must be a positive number of seconds",
            config.stall_s
        );
    }
    let (loaded, task, image_size) = crate::evaluate::load_for_sim(
        &request.checkpoint,
        request.assets.as_deref(),
        &request.garment,
        &request.preference,
        request.precision,
    )?;
    let policy = Arc::new(Mutex::new(SteppedPolicy::new(SteppedExecutor::new(loaded))));
    let options = SimOptions::with_image_size(image_size);
    (0..request.episodes)
        .map(|k| {
            let seed = request.first_seed + k;
            let episode = roll_out_once(dataset, request, &policy, &task, seed, options)
                .with_context(|| format!("episode {seed}"))?;
            on_episode(&episode);
            Ok(episode)
        })
        .collect()
}

/// One recorded rollout from `seed`.
fn roll_out_once(
    dataset: &mut Dataset,
    request: &RolloutRequest,
    policy: &SharedPolicy,
    task: &Task,
    seed: u64,
    options: SimOptions,
) -> Result<RolloutEpisode> {
    let rig = SimDriver::new(SimRig::new(task, seed, options));
    let by = match request.auto_takeover {
        Some(_) => "expert",
        None => "policy",
    };
    let meta = EpisodeOrigin {
        task: &TaskInfo::of(task, Some(seed)),
        operator: by,
        source: EpisodeSource::Rollout,
        rig: rig.description().clone(),
        calibration: None,
    }
    .meta(dataset.catalog())?;
    let ((outcome, segments), summary) = record_stepped_episode(dataset, meta, |writer| {
        let sink = EpisodeSink::new(writer.clone());
        let supervisor = (request.auto_takeover)
            .map(|config| AutoTakeover::new(Expert::new(task, seed), config));
        let (control, segments) = stepped_policy::run_episode(
            policy,
            rig,
            Some(writer),
            |control| {
                let control = control.with_sink(Box::new(sink));
                match supervisor {
                    Some(supervisor) => control.with_operator(Box::new(supervisor)),
                    None => control,
                }
            },
            |_| {},
        )?;
        let outcome = EpisodeOutcome::of(control.rig().sim());
        let mut recorded = recorded_outcome(&outcome);
        recorded
            .figures
            .insert("takeovers".to_string(), segments.len().to_string());
        Ok(RunEnd {
            outcome: recorded,
            end_ns: (outcome.duration_s * 1e9).round() as u64,
            value: (outcome, segments),
        })
    })?;
    Ok(RolloutEpisode {
        seed,
        score: outcome.score.score,
        end_reason: outcome.score.end.map_or("none".into(), |r| r.to_string()),
        sim_seconds: outcome.duration_s,
        ticks: outcome.ticks,
        takeovers: segments,
        inferences: stepped_policy::lock(policy).executor.inferences(),
        id: summary.id.to_string(),
        episode: summary.path.display().to_string(),
    })
}
