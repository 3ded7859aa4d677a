//! Two Lite6 arms in a [`rig::ArmPair`] on fake controllers: a fault of either latches the
//! control loop and holds both, a clear runs the start-up sequence without blocking the loop,
//! and a report stream that goes silent stops the commanding of that arm.

use std::time::{Duration, Instant};

use crate::arm::{ArmConfig, Lite6Arm};
use crate::fake::{FakeController, FakeOptions, FaultPlan};
use crate::frames::BasePose;
use crate::protocol::MotionState;
use rig::{
    ArmDescription, ArmPair, ArmSide, MotionLimits, PerArm, RigDescription, Robot, WorkspaceBox,
};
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
    let arms: PerArm<Box<dyn rig::Arm>> = PerArm {
        left: Box::new(arm(ArmSide::Left)),
        right: Box::new(arm(ArmSide::Right)),
    };
    (fakes, ArmPair::new(description(), arms))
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
