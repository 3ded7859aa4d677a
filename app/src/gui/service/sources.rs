//! Who may command the window's rig in each control mode besides teleop's own operators
//! (keyboard, Quest headset): the simulator's scripted expert and the live policy runner, as
//! sources of the one control loop.

use std::sync::{Arc, Mutex};

use policy::executor::ObservationBuilder;
use policy::runner::{ActionSource, PolicyRunner};
use rig::RigCommand;
use rig::task::Demonstrator;
use teleop::arbiter::{PolicySource, SourceError, TickContext};

use crate::live_rig::LiveRig;

/// The rig the window's control loop drives: whichever was opened.
pub type WindowRig = Box<dyn LiveRig>;

/// The simulator's scripted expert on the window's rig: the expert of the simulated rig's task
/// and seed, as a [`teleop::supervisor::ScriptedOperator`] drives it.
pub struct WindowExpert(sim::Expert);

impl WindowExpert {
    /// The expert for the task and seed on `rig`; `None` on hardware.
    pub fn for_rig(rig: &WindowRig) -> Option<Self> {
        let sim = rig.sim()?.sim();
        Some(WindowExpert(sim::Expert::new(sim.task(), sim.seed())))
    }
}

impl Demonstrator<WindowRig> for WindowExpert {
    fn act(&mut self, rig: &WindowRig) -> Option<RigCommand> {
        Demonstrator::act(&mut self.0, rig.sim()?)
    }

    fn is_done(&self, rig: &WindowRig) -> bool {
        rig.sim()
            .is_none_or(|driver| Demonstrator::is_done(&self.0, driver))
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
