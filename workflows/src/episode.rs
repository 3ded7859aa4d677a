//! One simulated episode on the control loop: the rig, the safety filter and the scripted
//! expert as an operator, on a stepped clock at the rig's control rate. `crease sim run`,
//! `crease sim bench`, `crease record sim` and the window's expert mode all run the expert so.

use sim::driver::SimDriver;
use sim::{EndReason, Expert, GraspStats, ScoreReport, SimOptions, SimRig, Task};
use teleop::control::{ControlLoop, LoopConfig, Pacing, TickSink};
use teleop::supervisor::ScriptedOperator;

/// How one simulated episode went.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeOutcome {
    pub score: ScoreReport,
    /// Simulated seconds from the start to the end.
    pub duration_s: f64,
    /// Control-loop ticks.
    pub ticks: u64,
    pub grasp: GraspStats,
}

impl EpisodeOutcome {
    /// What the simulated rig says of the episode it ran.
    pub fn of(rig: &SimRig) -> Self {
        EpisodeOutcome {
            score: rig.score(),
            duration_s: rig.time_s(),
            ticks: rig.tick(),
            grasp: rig.stats,
        }
    }

    /// Whether the whole preference sequence was done.
    pub fn completed(&self) -> bool {
        matches!(self.score.end, Some(EndReason::Completed))
    }
}

/// A stepped loop on the simulated rig at the rig's control rate.
pub fn stepped_loop(rig: SimDriver) -> ControlLoop<SimDriver> {
    let rate_hz = rig::Robot::description(&rig).control_rate_hz;
    ControlLoop::new(rig, LoopConfig::fixed_periods(rate_hz, Pacing::Stepped))
}

/// Runs the expert of `task` for one episode from `seed` until the simulator ends it, each tick
/// also handed to `sinks` (recorders, frame writers).
pub fn run_expert(
    task: &Task,
    seed: u64,
    options: SimOptions,
    sinks: Vec<Box<dyn TickSink>>,
) -> anyhow::Result<EpisodeOutcome> {
    let rig = SimDriver::new(SimRig::new(task, seed, options));
    let mut control =
        stepped_loop(rig).with_operator(Box::new(ScriptedOperator::new(Expert::new(task, seed))));
    for sink in sinks {
        control = control.with_sink(sink);
    }
    control.run(|_, rig| !rig.sim().is_done())?;
    Ok(EpisodeOutcome::of(control.rig().sim()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rig::ControlSource;
    use std::sync::{Arc, Mutex};
    use teleop::arbiter::SourceError;
    use teleop::control::TickRecord;
    use teleop::takeover::TakeoverSegment;

    /// Keeps what a sink is handed: per tick, the time, the source and the frames' cameras.
    #[derive(Default)]
    struct Seen {
        ticks: Vec<(u64, ControlSource, Vec<String>, usize)>,
        finished: bool,
    }

    struct Keep(Arc<Mutex<Seen>>);

    impl TickSink for Keep {
        fn record(&mut self, tick: &TickRecord<'_>) -> Result<(), SourceError> {
            let cameras = tick.new_frames.iter().map(|f| f.camera.clone()).collect();
            self.0.lock().unwrap().ticks.push((
                tick.state.time_ns,
                tick.controller,
                cameras,
                tick.new_landmarks.len(),
            ));
            Ok(())
        }

        fn finish(&mut self, _: &[TakeoverSegment]) -> Result<(), SourceError> {
            self.0.lock().unwrap().finished = true;
            Ok(())
        }
    }

    #[test]
    fn the_expert_drives_every_tick_at_50_hz_and_the_cameras_deliver_at_10_hz() {
        let task = sim::TaskLibrary::builtin()
            .task("sleeves", "pref_1")
            .unwrap();
        let seen = Arc::new(Mutex::new(Seen::default()));
        let outcome = run_expert(
            &task,
            0,
            SimOptions::default(),
            vec![Box::new(Keep(seen.clone()))],
        )
        .unwrap();
        assert!(outcome.completed(), "{:?}", outcome.score.end_detail);
        assert!(outcome.score.score >= 0.95, "{}", outcome.score.score);
        let seen = seen.lock().unwrap();
        assert!(seen.finished);
        assert_eq!(seen.ticks.len() as u64, outcome.ticks);
        assert!(seen.ticks.iter().all(|t| t.1 == ControlSource::Operator));
        let period_ns = seen.ticks[1].0 - seen.ticks[0].0;
        assert_eq!(period_ns, 20_000_000, "50 Hz");
        let with_frames: Vec<_> = seen.ticks.iter().filter(|t| !t.2.is_empty()).collect();
        assert_eq!(with_frames[1].0 - with_frames[0].0, 100_000_000, "10 Hz");
        assert!(
            with_frames
                .iter()
                .all(|t| t.2.len() == task.cameras().len())
        );
        let landmarks = sim::SimRig::new(&task, 0, SimOptions::default())
            .landmarks()
            .len();
        assert!(with_frames.iter().all(|t| t.3 == landmarks));
        assert!(
            seen.ticks
                .iter()
                .filter(|t| t.2.is_empty())
                .all(|t| t.3 == 0)
        );
    }
}
