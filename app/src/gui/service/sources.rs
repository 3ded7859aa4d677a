//! Who may command the window's rig in each [`ControlMode`]: teleop's own operators (keyboard,
//! Quest headset), the simulator's scripted expert, and the live policy runner, all as sources
//! of the one control loop.

use std::sync::{Arc, Mutex};

use policy::executor::ObservationBuilder;
use policy::runner::{ActionSource, PolicyRunner};
use rig::RigCommand;
use rig::task::Demonstrator;
use teleop::arbiter::{Operator, OperatorInput, PolicySource, SourceError, TickContext};
use teleop::takeover::{EngageSignal, TakeoverReason};

use super::super::live_rig::LiveRig;

/// The rig the window's control loop drives: whichever was opened.
pub type WindowRig = Box<dyn LiveRig>;

/// The simulator's scripted expert as an always-engaged operator. It is asked once per
/// simulated control period (the period it counts in) and its answer holds in between.
pub struct ExpertOperator {
    expert: sim::Expert,
    /// The simulated tick it last answered at, and its answer.
    last: Option<(u64, RigCommand)>,
}

impl ExpertOperator {
    /// The expert for the task and seed on `rig`; `None` on hardware.
    pub fn for_rig(rig: &WindowRig) -> Option<Self> {
        let sim = rig.sim()?.sim();
        Some(ExpertOperator {
            expert: sim::Expert::new(sim.task(), sim.seed()),
            last: None,
        })
    }
}

impl Operator<WindowRig> for ExpertOperator {
    fn poll(&mut self, context: &TickContext<'_, WindowRig>) -> OperatorInput {
        let proposal = context.rig.sim().map(|driver| {
            let tick = driver.sim().tick();
            match self.last {
                Some((asked, command)) if asked == tick => command,
                _ => {
                    let command = Demonstrator::act(&mut self.expert, driver);
                    self.last = Some((tick, command));
                    command
                }
            }
        });
        OperatorInput {
            signal: EngageSignal {
                engaged: true,
                reason: TakeoverReason::Key,
                by: "expert".into(),
                detail: String::new(),
            },
            proposal,
            received_at: None,
            safety: Vec::new(),
        }
    }
}

/// The threaded policy runner as the control loop's policy, shared so the window can read its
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

impl PolicySource<WindowRig> for RunnerSource {
    fn observe(&mut self, context: &TickContext<'_, WindowRig>) {
        let landmarks = context.rig.landmarks();
        match self
            .builder
            .build(context.state, &landmarks, context.frames)
        {
            Ok(observation) => {
                self.error = None;
                self.runner.observe(context.state.time_ns, observation);
            }
            Err(error) => self.error = Some(error.to_string()),
        }
    }

    fn act(
        &mut self,
        context: &TickContext<'_, WindowRig>,
    ) -> Result<Option<RigCommand>, SourceError> {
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
