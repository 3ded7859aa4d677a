//! Who may command the window's rig in each control mode besides teleop's own operators
//! (keyboard, Quest headset) and the live policy runner ([`workflows::live_policy`]): the
//! simulator's scripted expert.

use rig::RigCommand;
use rig::task::Demonstrator;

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
