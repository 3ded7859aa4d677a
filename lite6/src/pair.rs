//! Two Lite6 arms as one [`rig::Rig`]: the control loop's commands go to both arms together; a
//! fault of either holds both (the healthy one stays where it is) and is reported through
//! [`rig::Rig::faults`], which latches the loop's e-stop; the e-stop stops both controllers at
//! once. Cameras join in when the rig's camera drivers do; this rig has none of its own.

use std::time::{Duration, Instant};

use rig::{
    ArmSide, ArmState, CameraFrame, DeviceStatus, EStopLine, PerArm, Rig, RigDescription, RigError,
    RigFault, RigState, Robot, SafeCommand,
};

use crate::arm::Lite6Arm;
use crate::client::Lite6Error;
use crate::rig_file::Lite6RigFile;

/// How long an opened arm may take to send its first report.
const FIRST_REPORT_TIMEOUT: Duration = Duration::from_secs(2);

/// Two Lite6 arms, driven together.
pub struct ArmPair {
    description: RigDescription,
    arms: PerArm<Lite6Arm>,
    /// The last state each arm reported, held while a fault hides the current one.
    last: PerArm<Option<ArmState>>,
    opened: Instant,
}

impl ArmPair {
    /// Drives `arms` as the rig `description` describes.
    pub fn new(description: RigDescription, arms: PerArm<Lite6Arm>) -> ArmPair {
        ArmPair {
            description,
            arms,
            last: PerArm {
                left: None,
                right: None,
            },
            opened: Instant::now(),
        }
    }

    /// Starts both arms of a rig file (each one's start-up sequence; the first error is
    /// returned, naming its controller) and waits for each one's first report, so the rig's
    /// state can be read once it is open.
    pub fn open(file: &Lite6RigFile) -> Result<ArmPair, Lite6Error> {
        let arms = PerArm {
            left: Lite6Arm::start(file.arms.left.clone())?,
            right: Lite6Arm::start(file.arms.right.clone())?,
        };
        let deadline = Instant::now() + FIRST_REPORT_TIMEOUT;
        for side in ArmSide::BOTH {
            while arms.get(side).state().is_err() {
                if Instant::now() >= deadline {
                    return Err(Lite6Error::NoReport {
                        addr: file.arms.get(side).endpoint.report,
                        timeout_ms: FIRST_REPORT_TIMEOUT.as_millis() as u64,
                    });
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        Ok(ArmPair::new(file.description.clone(), arms))
    }

    /// The rig clock's zero: states' `time_ns` count from it (cameras' frames should too).
    pub fn epoch(&self) -> Instant {
        self.opened
    }

    /// One arm.
    pub fn arm(&self, side: ArmSide) -> &Lite6Arm {
        self.arms.get(side)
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
            let arm = self.arms.get(side);
            match arm.state() {
                Ok(state) => *self.last.get_mut(side) = Some(state),
                Err(fault) if self.last.get(side).is_none() => {
                    return Err(RigError::Disconnected {
                        device: format!("{} arm", arm.name()),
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

    /// Each arm's fault, but for an arm being cleared: its old fault is on its way out (the
    /// arm holds meanwhile), and a failed start-up shows as its fault once it is done.
    fn faults(&self) -> Vec<RigFault> {
        ArmSide::BOTH
            .into_iter()
            .filter_map(|side| {
                let arm = self.arms.get(side);
                let fault = arm.fault().filter(|_| !arm.clearing());
                fault.map(|fault| RigFault {
                    device: format!("{} arm", arm.name()),
                    detail: fault.detail,
                })
            })
            .collect()
    }

    fn devices(&self) -> Vec<DeviceStatus> {
        ArmSide::BOTH
            .into_iter()
            .map(|side| {
                let arm = self.arms.get(side);
                let health = arm.health();
                DeviceStatus {
                    device: format!("{} arm", arm.name()),
                    fault: health.fault.map(|fault| fault.detail),
                    rate_hz: health.report_rate_hz,
                    last_heard: health.report_age,
                    reply_latency: health.reply_latency,
                }
            })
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

    /// Starts both arms' start-up sequences on their own threads and returns: the control loop
    /// keeps ticking (both arms hold until neither is faulted), and an arm whose start-up fails
    /// reports its fault, which latches the loop again.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        for side in ArmSide::BOTH {
            self.arms.get(side).clear_fault();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::ArmConfig;
    use crate::fake::{FakeController, FakeOptions, FaultPlan, loopback_pair};
    use crate::frames::BasePose;
    use crate::protocol::MotionState;
    use rig::{ArmDescription, MotionLimits, WorkspaceBox};
    use teleop::control::{ControlLoop, LoopConfig, Pacing};
    use teleop::testing::Nudge;

    /// The paper's layout: bases at the table's sides, facing each other.
    fn base(side: ArmSide) -> BasePose {
        match side {
            ArmSide::Left => BasePose {
                position: [-0.55, 0.0, 0.0],
                yaw: 0.0,
            },
            ArmSide::Right => BasePose {
                position: [0.55, 0.0, 0.0],
                yaw: std::f64::consts::PI,
            },
        }
    }

    fn description() -> RigDescription {
        let arm = |side| ArmDescription {
            model: "lite6".into(),
            base: base(side).position,
            workspace: WorkspaceBox {
                min: [-0.6, -0.4, -0.1],
                max: [0.6, 0.4, 0.5],
            },
            limits: MotionLimits {
                max_speed: 0.25,
                max_acceleration: 2.0,
                max_yaw_rate: 1.5,
                max_gripper_rate: 4.0,
            },
        };
        RigDescription {
            name: "two fake Lite6".into(),
            arms: PerArm {
                left: arm(ArmSide::Left),
                right: arm(ArmSide::Right),
            },
            cameras: Vec::new(),
            control_rate_hz: 50.0,
        }
    }

    fn pair() -> (PerArm<FakeController>, ArmPair) {
        let fake = || FakeController::loopback(FaultPlan::default()).unwrap();
        let fakes = PerArm {
            left: fake(),
            right: fake(),
        };
        let arm = |side: ArmSide| {
            let fake = fakes.get(side);
            Lite6Arm::start(ArmConfig {
                name: side.name().into(),
                endpoint: fake.endpoint(Duration::from_millis(300)),
                base: base(side),
                max_speed: 0.3,
                max_yaw_rate: 2.0,
                servo_rate_hz: 100.0,
                control_rate_hz: 50.0,
                report_max_age: Duration::from_millis(200),
            })
            .unwrap()
        };
        let arms = PerArm {
            left: arm(ArmSide::Left),
            right: arm(ArmSide::Right),
        };
        (fakes, ArmPair::new(description(), arms))
    }

    #[test]
    fn a_rig_file_opens_both_arms_on_their_controllers() {
        let (fakes, text) = loopback_pair(Duration::from_millis(300)).unwrap();
        let file = Lite6RigFile::parse(std::path::Path::new("loopback.toml"), &text).unwrap();
        let mut pair = ArmPair::open(&file).unwrap();
        let state = pair.read_state().expect("readable once open");
        let devices = pair.devices();
        assert_eq!(devices.len(), 2);
        assert!(devices.iter().all(|d| d.fault.is_none()), "{devices:?}");
        assert_eq!(devices[1].device, "right arm");
        // The fakes start at x = 87 mm in their base frames: inwards from each base.
        assert!((state.arms.left.pose.position[0] - (-0.55 + 0.087)).abs() < 1e-3);
        assert!((state.arms.right.pose.position[0] - (0.55 - 0.087)).abs() < 1e-3);
        assert_eq!(pair.description().name, "fake-arms");
        drop(pair);
        fakes.left.shut_down();
        fakes.right.shut_down();
    }

    fn wait_for_state(pair: &mut ArmPair) {
        let deadline = Instant::now() + Duration::from_secs(2);
        while pair.read_state().is_err() {
            assert!(Instant::now() < deadline, "no state from the fakes");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// A real-time loop on two fake arms whose operator moves the left arm 1 mm a tick
    /// towards the table's centre.
    fn nudged_loop() -> (PerArm<FakeController>, ControlLoop<ArmPair>) {
        let (fakes, mut pair) = pair();
        wait_for_state(&mut pair);
        let config = LoopConfig {
            pacing: Pacing::RealTime,
            wake_on_input: false,
            ..LoopConfig::default()
        };
        let nudge = Nudge {
            side: ArmSide::Left,
            step: 0.001,
        };
        let control = ControlLoop::new(pair, config).with_operator(Box::new(nudge));
        (fakes, control)
    }

    /// One real-time tick of the loop.
    fn tick(control: &mut ControlLoop<ArmPair>) {
        control.tick().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }

    /// Ticks until the loop's e-stop latches, failing after a deadline generous for a loaded
    /// host.
    fn tick_until_latched(control: &mut ControlLoop<ArmPair>) {
        let since = Instant::now();
        while control.estop_reason().is_none() {
            assert!(since.elapsed() < Duration::from_secs(10), "never latched");
            tick(control);
        }
    }

    #[test]
    fn a_fault_on_one_arm_latches_the_loop_holds_both_and_clears_on_the_operators_word() {
        let (fakes, mut control) = nudged_loop();
        let run = |control: &mut ControlLoop<ArmPair>, ticks: usize| {
            for _ in 0..ticks {
                control.tick().unwrap();
                std::thread::sleep(Duration::from_millis(20));
            }
        };
        run(&mut control, 15);
        let moved = fakes.left.arm().pose[0];
        assert!(
            moved > FakeOptions::default().start_pose[0] + 5.0,
            "{moved}"
        );
        fakes.right.raise_error(31);
        run(&mut control, 10);
        let reason = control.estop_reason().expect("latched").to_string();
        assert!(
            reason.contains("right arm") && reason.contains("C31"),
            "{reason}"
        );
        let held = fakes.left.arm().pose[0];
        run(&mut control, 10);
        assert!(
            (fakes.left.arm().pose[0] - held).abs() < 0.5,
            "the healthy arm holds"
        );
        control.clear_estop();
        assert_eq!(control.estop_reason(), None);
        // The start-up sequence runs on the arm's thread while the loop ticks on, holding.
        let cleared = Instant::now();
        while control.rig().arm(ArmSide::Right).fault().is_some() {
            assert!(cleared.elapsed() < Duration::from_secs(10), "never cleared");
            run(&mut control, 1);
        }
        assert_eq!(
            control.estop_reason(),
            None,
            "the fault being cleared latches nothing"
        );
        assert_eq!(
            fakes.right.arm().error,
            0,
            "the clear ran the start-up sequence"
        );
        run(&mut control, 15);
        assert!(fakes.left.arm().pose[0] > held + 5.0, "moving again");
        // The e-stop reaches both controllers.
        control.controls().engage_estop();
        run(&mut control, 2);
        for side in ArmSide::BOTH {
            assert_eq!(fakes.get(side).arm().state, MotionState::Stopped, "{side}");
        }
        drop(control);
        fakes.left.shut_down();
        fakes.right.shut_down();
    }

    #[test]
    fn a_clear_returns_at_once_and_the_loop_ticks_and_holds_while_the_arm_starts_up() {
        let (fakes, mut control) = nudged_loop();
        fakes.right.raise_error(31);
        tick_until_latched(&mut control);
        // Every reply of the start-up sequence comes 150 ms late (its deadline is 300 ms).
        fakes.right.inject(FaultPlan {
            reply_delay: Duration::from_millis(150),
            ..FaultPlan::default()
        });
        control.clear_estop();
        let right = |control: &ControlLoop<ArmPair>| control.rig().arm(ArmSide::Right).clearing();
        assert!(right(&control), "the clear did not wait for the start-up");
        assert_ne!(fakes.right.arm().error, 0);
        let held = fakes.left.arm().pose[0];
        let mut ticks = 0;
        while right(&control) {
            assert!(ticks < 1000, "the start-up never finished");
            tick(&mut control);
            ticks += 1;
        }
        assert!(
            ticks > 5,
            "the loop ticked while the arm started up ({ticks} ticks)"
        );
        assert!(
            (fakes.left.arm().pose[0] - held).abs() < 0.5,
            "both arms held meanwhile"
        );
        assert_eq!(control.estop_reason(), None);
        assert_eq!(fakes.right.arm().error, 0);
        drop(control);
        fakes.left.shut_down();
        fakes.right.shut_down();
    }

    #[test]
    fn a_report_stream_that_goes_silent_latches_the_loop_and_stops_commanding_that_arm() {
        let (fakes, mut control) = nudged_loop();
        for _ in 0..10 {
            tick(&mut control);
        }
        // The report connection stays open and sends nothing while the operator drives on.
        fakes.left.inject(FaultPlan {
            silence_reports_after: Some(0),
            ..FaultPlan::default()
        });
        tick_until_latched(&mut control);
        let reason = control.estop_reason().unwrap().to_string();
        assert!(
            reason.contains("left arm") && reason.contains("no report for 200 ms"),
            "{reason}"
        );
        let sent = fakes.left.arm().servo_commands;
        for _ in 0..15 {
            tick(&mut control);
        }
        assert_eq!(
            fakes.left.arm().servo_commands,
            sent,
            "nothing is commanded to an arm that is not measured"
        );
        drop(control);
        fakes.left.shut_down();
        fakes.right.shut_down();
    }
}
