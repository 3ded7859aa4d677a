//! One arm as its driver runs it ([`Arm`]: a Lite6 controller, an in-memory arm) and two of them
//! as one [`Rig`] ([`ArmPair`]): the control loop's commands go to both arms together; a fault of
//! either holds both (the healthy one stays where it is) and is reported through
//! [`Rig::faults`], which latches the loop's e-stop; the e-stop stops both at once. Whatever the
//! drivers, the pair's rules are these, so a new arm only says how it moves and how it fails.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::camera::CameraFrame;
use crate::description::RigDescription;
use crate::hardware::{DeviceStatus, EStopLine, Rig, RigError, RigFault, Robot};
use crate::pose::{ArmSide, PerArm};
use crate::safety::SafeCommand;
use crate::state::{ArmCommand, ArmState, RigState};

/// One arm of a rig, driven on a thread of its driver's own: every call returns at once.
pub trait Arm: Send {
    /// The arm as faults and the device list name it (`left arm`).
    fn device(&self) -> String;

    /// The measured pose (table frame) and gripper, or why there is none (a fault, a report
    /// that stopped arriving).
    fn state(&self) -> Result<ArmState, RigFault>;

    /// The newest target: the driver moves towards it.
    fn command(&self, command: ArmCommand);

    /// Stops moving towards any target: the arm stays where it was last sent.
    fn hold(&self);

    /// The fault that stopped the arm, if one did.
    fn fault(&self) -> Option<RigFault>;

    /// Whether a clear is on its way: its fault, if any, is the one being cleared.
    fn clearing(&self) -> bool;

    /// The connection as the operator is shown it.
    fn status(&self) -> DeviceStatus;

    /// Stops the arm now (its controller's stop state) until cleared.
    fn emergency_stop(&self);

    /// [`Arm::emergency_stop`] for another thread.
    fn estop_line(&self) -> EStopLine;

    /// Brings a faulted arm up again, on the driver's thread; returns at once
    /// ([`Arm::clearing`] says when it is done).
    fn clear_fault(&self);

    /// What its command stream has done, for `crease rig bench`; `None` where the driver does
    /// not count it.
    fn stream_stats(&self) -> Option<StreamStats> {
        None
    }
}

/// What an arm's command stream has sent, for `crease rig bench`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamStats {
    /// Targets sent and answered.
    pub commands: u64,
    /// The longest distance between two consecutive targets, metres.
    pub largest_step_m: f64,
    /// The most one target may move from the last at the arm's speed limit, metres.
    pub step_limit_m: f64,
    /// Reply times of the most recent commands.
    pub reply_latencies: VecDeque<Duration>,
}

/// Two arms, driven together.
pub struct ArmPair {
    description: RigDescription,
    arms: PerArm<Box<dyn Arm>>,
    /// The last state each arm reported, held while a fault hides the current one.
    last: PerArm<Option<ArmState>>,
    opened: Instant,
}

impl ArmPair {
    /// Drives `arms` as the rig `description` describes and waits up to `first_report` for each
    /// arm's first state, so the rig's state can be read once it is open.
    pub fn start(
        description: RigDescription,
        arms: PerArm<Box<dyn Arm>>,
        first_report: Duration,
    ) -> Result<ArmPair, RigError> {
        let deadline = Instant::now() + first_report;
        for side in ArmSide::BOTH {
            while arms.get(side).state().is_err() {
                if Instant::now() >= deadline {
                    return Err(RigError::Timeout {
                        device: arms.get(side).device(),
                        timeout_ms: first_report.as_millis() as u64,
                    });
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        Ok(ArmPair::new(description, arms))
    }

    /// Drives `arms` as the rig `description` describes, without waiting for them.
    pub fn new(description: RigDescription, arms: PerArm<Box<dyn Arm>>) -> ArmPair {
        ArmPair {
            description,
            arms,
            last: PerArm::default(),
            opened: Instant::now(),
        }
    }

    /// The rig clock's zero: states' `time_ns` count from it (cameras' frames should too).
    pub fn epoch(&self) -> Instant {
        self.opened
    }

    /// One arm.
    pub fn arm(&self, side: ArmSide) -> &dyn Arm {
        self.arms.get(side).as_ref()
    }

    fn faulted(&self) -> bool {
        ArmSide::BOTH
            .iter()
            .any(|&side| self.arms.get(side).fault().is_some())
    }
}

impl Robot for ArmPair {
    fn description(&self) -> &RigDescription {
        &self.description
    }

    /// Each arm's measured state; a faulted arm's last one (it is stopped where it was).
    fn read_state(&mut self) -> Result<RigState, RigError> {
        for side in ArmSide::BOTH {
            match self.arms.get(side).state() {
                Ok(state) => *self.last.get_mut(side) = Some(state),
                Err(fault) if self.last.get(side).is_none() => {
                    return Err(RigError::Disconnected {
                        device: fault.device,
                        detail: fault.detail,
                    });
                }
                Err(_) => {}
            }
        }
        let state = |side| self.last.get(side).expect("filled above");
        Ok(RigState {
            time_ns: self.opened.elapsed().as_nanos() as u64,
            arms: PerArm {
                left: state(ArmSide::Left),
                right: state(ArmSide::Right),
            },
        })
    }

    /// Both arms take their targets; while either is faulted both hold.
    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        let faulted = self.faulted();
        for side in ArmSide::BOTH {
            let arm = self.arms.get(side);
            if faulted {
                arm.hold();
            } else {
                arm.command(*command.command().arms.get(side));
            }
        }
        Ok(())
    }
}

impl Rig for ArmPair {
    /// Hardware keeps its own time.
    fn advance(&mut self, _dt_s: f64) {}

    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        Ok(Vec::new())
    }

    /// Each arm's fault, but for an arm being cleared: its old fault is on its way out (the arm
    /// holds meanwhile), and a failed start-up shows as its fault once it is done.
    fn faults(&self) -> Vec<RigFault> {
        ArmSide::BOTH
            .into_iter()
            .map(|side| self.arms.get(side))
            .filter(|arm| !arm.clearing())
            .filter_map(|arm| arm.fault())
            .collect()
    }

    fn devices(&self) -> Vec<DeviceStatus> {
        ArmSide::BOTH
            .into_iter()
            .map(|side| self.arms.get(side).status())
            .collect()
    }

    fn emergency_stop(&mut self) {
        for side in ArmSide::BOTH {
            self.arms.get(side).emergency_stop();
        }
    }

    fn estop_line(&self) -> Option<EStopLine> {
        let lines = ArmSide::BOTH.map(|side| self.arms.get(side).estop_line());
        Some(EStopLine::new(move || {
            lines.iter().for_each(EStopLine::pull)
        }))
    }

    /// Starts both arms' clears on their drivers' threads and returns: the control loop keeps
    /// ticking (both arms hold until neither is faulted), and an arm whose start-up fails
    /// reports its fault, which latches the loop again.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        for side in ArmSide::BOTH {
            self.arms.get(side).clear_fault();
        }
        Ok(())
    }
}
