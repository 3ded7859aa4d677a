//! The `memory` arm driver: an arm that exists only in this process. It reaches each target it
//! is sent at once (the safety filter has already limited the step), stops on the e-stop until
//! cleared, and can be told to fail, so a rig file's layout, the window and the control loop can
//! be tried with no controller at all. Its field in a rig file's arm table:
//!
//! ```toml
//! start = [-0.3, 0.0, 0.1]     # where the gripper starts, table frame (default: the box's centre)
//! ```

use std::sync::{Arc, Mutex, MutexGuard};

use rig::{Arm, ArmCommand, ArmState, DeviceStatus, EStopLine, EePose, RigError, RigFault};
use serde::Deserialize;

use crate::registry::{ArmDriver, ArmProbe, ConfiguredArm};
use crate::rig_file::{ArmSetup, FieldError};

/// The driver's registry entry.
pub const DRIVER: ArmDriver = ArmDriver {
    name: "memory",
    about: "an arm in crease's memory that reaches each target at once, no controller: start",
    configure,
};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Options {
    start: Option<[f64; 3]>,
}

/// A memory arm as its rig file configured it.
#[derive(Debug)]
struct MemoryConfigured {
    device: String,
    start: EePose,
}

fn configure(setup: &ArmSetup<'_>) -> Result<Box<dyn ConfiguredArm>, FieldError> {
    let options: Options = setup.options()?;
    let workspace = setup.description.workspace;
    let centre = [0, 1, 2].map(|k| 0.5 * (workspace.min[k] + workspace.max[k]));
    let start = options.start.unwrap_or(centre);
    if !workspace.contains(start) {
        return Err(FieldError::new(
            "start",
            format!("{start:?} lies outside the arm's workspace box"),
        ));
    }
    Ok(Box::new(MemoryConfigured {
        device: format!("{} arm", setup.side.name()),
        start: EePose::new(start[0], start[1], start[2], setup.base_yaw),
    }))
}

impl ConfiguredArm for MemoryConfigured {
    fn controller(&self) -> String {
        "memory".into()
    }

    fn start(&self) -> Result<Box<dyn Arm>, RigError> {
        Ok(Box::new(MemoryArm::new(self)))
    }

    fn probe(&self, _calls: usize) -> Result<ArmProbe, RigError> {
        Ok(ArmProbe {
            version: "memory arm".into(),
            problem: None,
            position: self.start.position,
            reply_latencies: Vec::new(),
            report_rate_hz: None,
        })
    }
}

/// An arm in memory; cloned handles share it, so a test can make it fail while a rig drives it.
#[derive(Clone)]
pub struct MemoryArm {
    device: String,
    shared: Arc<Mutex<Shared>>,
}

struct Shared {
    state: ArmState,
    fault: Option<String>,
    /// The arm answers nothing: its state is unknown, as a controller whose report went silent.
    silent: bool,
    commands: u64,
}

impl Shared {
    /// Why the arm is not answering or moving, if it is not.
    fn trouble(&self) -> Option<String> {
        match (&self.fault, self.silent) {
            (Some(fault), _) => Some(fault.clone()),
            (None, true) => Some("does not answer".into()),
            (None, false) => None,
        }
    }
}

impl MemoryArm {
    fn new(config: &MemoryConfigured) -> MemoryArm {
        MemoryArm {
            device: config.device.clone(),
            shared: Arc::new(Mutex::new(Shared {
                state: ArmState {
                    pose: config.start,
                    gripper: 1.0,
                },
                fault: None,
                silent: false,
                commands: 0,
            })),
        }
    }

    /// Makes the arm fault with `detail`, as a controller raising an error.
    pub fn raise_fault(&self, detail: &str) {
        lock(&self.shared).fault = Some(detail.into());
    }

    /// Makes the arm stop answering (or answer again), as a silent report stream.
    pub fn set_silent(&self, silent: bool) {
        lock(&self.shared).silent = silent;
    }

    /// Targets taken since the arm started.
    pub fn commands(&self) -> u64 {
        lock(&self.shared).commands
    }

    fn rig_fault(&self, detail: String) -> RigFault {
        RigFault {
            device: self.device.clone(),
            detail,
        }
    }
}

impl Arm for MemoryArm {
    fn device(&self) -> String {
        self.device.clone()
    }

    fn state(&self) -> Result<ArmState, RigFault> {
        let shared = lock(&self.shared);
        match shared.trouble() {
            Some(detail) => Err(self.rig_fault(detail)),
            None => Ok(shared.state),
        }
    }

    /// Reaches the target at once, unless faulted or silent.
    fn command(&self, command: ArmCommand) {
        let mut shared = lock(&self.shared);
        if shared.trouble().is_none() {
            shared.state = ArmState {
                pose: command.target,
                gripper: command.gripper,
            };
            shared.commands += 1;
        }
    }

    /// The arm stays where it is: it only moves when commanded.
    fn hold(&self) {}

    fn fault(&self) -> Option<RigFault> {
        lock(&self.shared)
            .trouble()
            .map(|detail| self.rig_fault(detail))
    }

    fn clearing(&self) -> bool {
        false
    }

    fn status(&self) -> DeviceStatus {
        DeviceStatus {
            device: self.device.clone(),
            fault: self.fault().map(|fault| fault.detail),
            rate_hz: None,
            last_heard: None,
            reply_latency: None,
        }
    }

    fn emergency_stop(&self) {
        stop(&self.shared);
    }

    fn estop_line(&self) -> EStopLine {
        let shared = self.shared.clone();
        EStopLine::new(move || stop(&shared))
    }

    /// A raised fault or an e-stop clears at once; a silent arm stays silent.
    fn clear_fault(&self) {
        lock(&self.shared).fault = None;
    }
}

fn stop(shared: &Mutex<Shared>) {
    lock(shared).fault = Some("stopped by the e-stop".into());
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use rig::task::TaskKey;
    use rig::{ArmPair, ArmSide, PerArm, Robot};
    use teleop::control::{ControlLoop, LoopConfig, Pacing};
    use teleop::testing::Nudge;

    use super::*;
    use crate::choice::{RigChoice, open};
    use crate::rig_file::RigFile;

    fn memory_arms() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs/memory-arms.toml")
    }

    fn stepped() -> LoopConfig {
        LoopConfig {
            pacing: Pacing::Stepped,
            ..LoopConfig::default()
        }
    }

    fn nudge_left() -> Box<Nudge> {
        Box::new(Nudge {
            side: ArmSide::Left,
            step: 0.001,
        })
    }

    #[test]
    fn a_rig_file_of_memory_arms_opens_as_any_rig_does_and_its_arms_follow_the_filter() {
        let choice = RigChoice::Hardware {
            config: memory_arms(),
            task: TaskKey::new("trousers", "pref_1"),
        };
        let rig = open(&choice, None).unwrap();
        assert_eq!(rig.description().arms.left.model, "memory");
        assert!(rig.scene_view().is_none() && rig.scripted_demonstrator().is_none());
        let mut control = ControlLoop::new(rig, stepped()).with_operator(nudge_left());
        let start = control.rig_mut().read_state().unwrap().arms.left.pose;
        for _ in 0..20 {
            control.tick().unwrap();
        }
        let end = control.rig_mut().read_state().unwrap();
        let moved = end.arms.left.pose.position[0] - start.position[0];
        assert!(
            (0.010..=0.0201).contains(&moved),
            "{moved} m in 20 ticks of 1 mm"
        );
        assert_eq!(
            end.arms.right.pose.position,
            [0.4, 0.0, 0.1],
            "the right arm held"
        );
        assert_eq!(control.estop_reason(), None);
    }

    /// Two memory arms of the shipped file, with handles that make them fail while a loop
    /// drives them.
    fn pair() -> (PerArm<MemoryArm>, ControlLoop<ArmPair>) {
        let file = RigFile::load(&memory_arms()).unwrap();
        let arm = |side: ArmSide| {
            assert_eq!(file.description.arms.get(side).model, "memory");
            MemoryArm::new(&MemoryConfigured {
                device: format!("{side} arm"),
                start: EePose::new(
                    0.4 * if side == ArmSide::Left { -1.0 } else { 1.0 },
                    0.0,
                    0.1,
                    0.0,
                ),
            })
        };
        let arms = PerArm {
            left: arm(ArmSide::Left),
            right: arm(ArmSide::Right),
        };
        let boxed = PerArm::<Box<dyn Arm>> {
            left: Box::new(arms.left.clone()),
            right: Box::new(arms.right.clone()),
        };
        let first_state = std::time::Duration::from_secs(1);
        let pair = ArmPair::start(file.description.clone(), boxed, first_state).unwrap();
        (
            arms,
            ControlLoop::new(pair, stepped()).with_operator(nudge_left()),
        )
    }

    #[test]
    fn a_fault_or_a_silence_of_one_arm_latches_the_loop_and_holds_both() {
        let (arms, mut control) = pair();
        for trouble in ["fault", "silence"] {
            control.tick().unwrap();
            match trouble {
                "fault" => arms.right.raise_fault("C31: collision"),
                _ => arms.right.set_silent(true),
            }
            control.tick().unwrap();
            let reason = control.estop_reason().expect("latched").to_string();
            assert!(reason.contains("right arm"), "{trouble}: {reason}");
            let sent = arms.left.commands();
            for _ in 0..5 {
                control.tick().unwrap();
            }
            assert_eq!(
                arms.left.commands(),
                sent,
                "{trouble}: the healthy arm holds"
            );
            arms.right.set_silent(false);
            control.clear_estop();
            control.tick().unwrap();
            assert_eq!(control.estop_reason(), None, "{trouble}: cleared");
            control.tick().unwrap();
            assert!(arms.left.commands() > sent, "{trouble}: moving again");
        }
        control.controls().engage_estop();
        control.tick().unwrap();
        for side in ArmSide::BOTH {
            let fault = arms.get(side).fault().map(|f| f.detail);
            assert_eq!(fault.as_deref(), Some("stopped by the e-stop"), "{side}");
        }
    }
}
