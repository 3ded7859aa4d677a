//! The safety filter: the only way to make a [`SafeCommand`], and so the only way to move an arm.
//!
//! Every tick, whoever proposes a command (operator, policy, a script), the filter:
//! 1. holds if the e-stop is latched;
//! 2. rejects non-finite numbers (the previous proposal stays in force);
//! 3. holds if the source has been silent longer than the watchdog timeout;
//! 4. clamps targets into each arm's workspace box and the gripper into 0..1;
//! 5. limits the step of every target so speed, acceleration, yaw rate and gripper rate stay
//!    within the arm's [`MotionLimits`], braking early enough never to overshoot.

use serde::{Deserialize, Serialize};

use crate::description::{MotionLimits, RigDescription, WorkspaceBox};
use crate::pose::{ArmSide, PerArm, angle_difference, norm, sub};
use crate::state::{ArmCommand, RigCommand, RigState};

/// Default watchdog timeout: a source silent for longer than this means hold.
pub const DEFAULT_WATCHDOG_NS: u64 = 200_000_000;

/// A command that has passed the safety filter. It cannot be built any other way.
#[derive(Debug, PartialEq)]
pub struct SafeCommand {
    command: RigCommand,
}

impl SafeCommand {
    /// The filtered targets.
    pub fn command(&self) -> &RigCommand {
        &self.command
    }
}

/// Something the filter changed or refused, for logs and the GUI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Intervention {
    /// The e-stop is latched; the rig holds.
    EStopHold { reason: String },
    /// The proposal held NaN or infinity and was dropped.
    NonFinite,
    /// The source has been silent too long; the rig holds.
    WatchdogHold { silent_ms: u64 },
    /// A target lay outside the arm's workspace and was moved to its edge.
    ClampedToWorkspace { arm: ArmSide },
}

/// What one tick of the filter produced.
#[derive(Debug)]
pub struct SafetyOutput {
    /// The command to send to the rig.
    pub command: SafeCommand,
    /// What the filter changed, empty when the proposal went through untouched.
    pub interventions: Vec<Intervention>,
}

/// Stands between every command source and the rig.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    arms: PerArm<ArmLimits>,
    watchdog_ns: u64,
    /// The last command sent, its per-arm Cartesian velocity, and when.
    last_output: Option<(RigCommand, PerArm<[f64; 3]>, u64)>,
    /// The newest finite proposal and when it arrived.
    last_proposal: Option<(RigCommand, u64)>,
    estop: Option<String>,
}

#[derive(Debug, Clone, Copy)]
struct ArmLimits {
    workspace: WorkspaceBox,
    motion: MotionLimits,
}

impl SafetyFilter {
    /// A filter for this rig's workspace boxes and motion limits, with the default watchdog.
    pub fn new(description: &RigDescription) -> Self {
        SafetyFilter {
            arms: arm_limits(description),
            watchdog_ns: DEFAULT_WATCHDOG_NS,
            last_output: None,
            last_proposal: None,
            estop: None,
        }
    }

    /// Replaces the watchdog timeout.
    pub fn with_watchdog_ns(mut self, timeout_ns: u64) -> Self {
        self.watchdog_ns = timeout_ns;
        self
    }

    /// Latches the e-stop: every tick holds until [`SafetyFilter::clear_estop`].
    pub fn engage_estop(&mut self, reason: impl Into<String>) {
        if self.estop.is_none() {
            self.estop = Some(reason.into());
        }
    }

    /// Clears a latched e-stop. Motion resumes from where the rig is measured, and only on a
    /// proposal newer than the clear, so a stale command cannot restart it.
    pub fn clear_estop(&mut self) {
        self.estop = None;
        self.restart_motion();
    }

    /// Forgets the commands and proposals so far, e.g. when a new scene is laid out and the
    /// arms are somewhere else: the next tick starts from where the rig is measured and holds
    /// until a source proposes again. A latched e-stop stays latched.
    pub fn restart_motion(&mut self) {
        self.last_output = None;
        self.last_proposal = None;
    }

    /// Takes on the limits of another rig (the rig was reopened, perhaps as another one) and
    /// restarts motion. A latched e-stop stays latched: reopening is no way to clear it.
    pub fn reconfigure(&mut self, description: &RigDescription) {
        self.arms = arm_limits(description);
        self.restart_motion();
    }

    /// Why the e-stop is latched, if it is.
    pub fn estop_reason(&self) -> Option<&str> {
        self.estop.as_deref()
    }

    /// Forgets the current source's proposal, e.g. when control passes from one source to
    /// another: the rig holds until the new source speaks.
    pub fn forget_proposal(&mut self) {
        self.last_proposal = None;
    }

    /// One control tick at `now_ns`. `proposal` is the source's new command this tick, or `None`
    /// when it sent nothing new (its previous command stays in force until the watchdog fires).
    pub fn filter(
        &mut self,
        now_ns: u64,
        proposal: Option<&RigCommand>,
        measured: &RigState,
    ) -> SafetyOutput {
        let mut interventions = Vec::new();
        let (previous, velocity, previous_ns) =
            self.last_output
                .unwrap_or((RigCommand::hold(measured), PerArm::default(), now_ns));
        let dt = now_ns.saturating_sub(previous_ns) as f64 * 1e-9;

        if let Some(p) = proposal {
            if p.arms.left.is_finite() && p.arms.right.is_finite() {
                self.last_proposal = Some((*p, now_ns));
            } else {
                interventions.push(Intervention::NonFinite);
            }
        }

        let wanted = if let Some(reason) = &self.estop {
            interventions.push(Intervention::EStopHold {
                reason: reason.clone(),
            });
            None
        } else {
            match self.last_proposal {
                Some((_, at)) if now_ns.saturating_sub(at) > self.watchdog_ns => {
                    interventions.push(Intervention::WatchdogHold {
                        silent_ms: (now_ns - at) / 1_000_000,
                    });
                    None
                }
                Some((command, _)) => Some(command),
                None => None,
            }
        };

        let (command, new_velocity) = match wanted {
            // Holding stops at the last commanded target; the arm's own controller brakes.
            None => (previous, PerArm::default()),
            Some(wanted) => {
                let mut command = RigCommand::default();
                let mut new_velocity = PerArm::default();
                for side in ArmSide::BOTH {
                    let (arm, v) = self.limit_arm(
                        side,
                        previous.arms.get(side),
                        *velocity.get(side),
                        wanted.arms.get(side),
                        dt,
                        &mut interventions,
                    );
                    *command.arms.get_mut(side) = arm;
                    *new_velocity.get_mut(side) = v;
                }
                (command, new_velocity)
            }
        };
        self.last_output = Some((command, new_velocity, now_ns));
        SafetyOutput {
            command: SafeCommand { command },
            interventions,
        }
    }

    fn limit_arm(
        &self,
        side: ArmSide,
        previous: &ArmCommand,
        velocity: [f64; 3],
        wanted: &ArmCommand,
        dt: f64,
        interventions: &mut Vec<Intervention>,
    ) -> (ArmCommand, [f64; 3]) {
        let limits = self.arms.get(side);
        let motion = limits.motion;

        let target = limits.workspace.clamp(wanted.target.position);
        if target != wanted.target.position {
            interventions.push(Intervention::ClampedToWorkspace { arm: side });
        }
        if dt <= 0.0 {
            return (*previous, velocity);
        }

        // Speed towards the target, capped by the speed limit and by the speed from which the
        // arm can still brake to rest exactly at the target in whole ticks.
        let to_target = sub(target, previous.target.position);
        let distance = norm(to_target);
        let braking_speed = braking_speed(distance, motion.max_acceleration, dt);
        let speed = (distance / dt).min(motion.max_speed).min(braking_speed);
        let desired = if distance > 0.0 {
            to_target.map(|d| d / distance * speed)
        } else {
            [0.0; 3]
        };
        let change = sub(desired, velocity);
        let change_norm = norm(change);
        let max_change = motion.max_acceleration * dt;
        let new_velocity = if change_norm > max_change {
            [0, 1, 2].map(|i| velocity[i] + change[i] / change_norm * max_change)
        } else {
            desired
        };
        let mut position = [0, 1, 2].map(|i| previous.target.position[i] + new_velocity[i] * dt);
        // Never pass the target or leave the box.
        if norm(sub(position, previous.target.position)) >= distance {
            position = target;
        }
        let position = limits.workspace.clamp(position);
        let new_velocity = sub(position, previous.target.position).map(|d| d / dt);

        let yaw_step = angle_difference(wanted.target.yaw, previous.target.yaw);
        let max_yaw_step = motion.max_yaw_rate * dt;
        let yaw = previous.target.yaw + yaw_step.clamp(-max_yaw_step, max_yaw_step);

        let gripper_wanted = wanted.gripper.clamp(0.0, 1.0);
        let gripper_step = gripper_wanted - previous.gripper;
        let max_gripper_step = motion.max_gripper_rate * dt;
        let gripper = previous.gripper + gripper_step.clamp(-max_gripper_step, max_gripper_step);

        let command = ArmCommand {
            target: crate::pose::EePose { position, yaw },
            gripper,
        };
        (command, new_velocity)
    }
}

fn arm_limits(description: &RigDescription) -> PerArm<ArmLimits> {
    description.arms.map(|_, arm| ArmLimits {
        workspace: arm.workspace,
        motion: arm.limits,
    })
}

/// The largest speed from which braking at `a` in ticks of `dt` (v, v - a dt, ..., then 0)
/// covers at most `distance`. Braking from v = (n + r) a dt, 0 <= r < 1, covers
/// dt ((n + 1) v - a dt n (n + 1) / 2); this inverts that.
fn braking_speed(distance: f64, a: f64, dt: f64) -> f64 {
    let unit = a * dt * dt;
    let n = (((1.0 + 8.0 * distance / unit).sqrt() - 1.0) / 2.0).floor();
    (distance + unit * n * (n + 1.0) / 2.0) / (dt * (n + 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::description::{ArmDescription, CameraDescription};
    use crate::pose::EePose;
    use crate::state::ArmState;

    const TICK_NS: u64 = 20_000_000;

    fn limits() -> MotionLimits {
        MotionLimits {
            max_speed: 0.5,
            max_acceleration: 2.0,
            max_yaw_rate: 1.0,
            max_gripper_rate: 2.0,
        }
    }

    fn description() -> RigDescription {
        let arm = |x: f64| ArmDescription {
            model: "test".into(),
            base: [x, -0.4, 0.0],
            workspace: WorkspaceBox {
                min: [-0.5, -0.4, 0.0],
                max: [0.5, 0.4, 0.4],
            },
            limits: limits(),
        };
        RigDescription {
            name: "test".into(),
            arms: PerArm {
                left: arm(-0.3),
                right: arm(0.3),
            },
            cameras: vec![CameraDescription {
                name: "birdseye".into(),
                width: 96,
                height: 96,
                fps: 10.0,
                mount: crate::description::CameraMount::BirdsEye,
            }],
            control_rate_hz: 50.0,
        }
    }

    fn at_rest() -> RigState {
        let arm = |x| ArmState {
            pose: EePose::new(x, 0.0, 0.2, 0.0),
            gripper: 1.0,
        };
        RigState {
            time_ns: 0,
            arms: PerArm {
                left: arm(-0.2),
                right: arm(0.2),
            },
        }
    }

    fn towards(x: f64, y: f64, z: f64) -> RigCommand {
        let mut command = RigCommand::hold(&at_rest());
        command.arms.right.target = EePose::new(x, y, z, 0.0);
        command
    }

    /// Runs the filter for `ticks` ticks on one repeated proposal, returning the right arm's
    /// commanded positions.
    fn run(filter: &mut SafetyFilter, proposal: &RigCommand, ticks: u64) -> Vec<[f64; 3]> {
        (0..ticks)
            .map(|k| {
                let out = filter.filter(k * TICK_NS, Some(proposal), &at_rest());
                out.command.command().arms.right.target.position
            })
            .collect()
    }

    #[test]
    fn targets_outside_the_workspace_are_clamped_to_its_edge() {
        let mut filter = SafetyFilter::new(&description());
        let proposal = towards(0.2, 0.0, -0.3);
        let first = filter.filter(0, Some(&proposal), &at_rest());
        assert!(
            first
                .interventions
                .contains(&Intervention::ClampedToWorkspace {
                    arm: ArmSide::Right
                })
        );
        let path = run(&mut filter, &proposal, 200);
        let last = path.last().unwrap();
        assert!(
            (last[2] - 0.0).abs() < 1e-9,
            "ends on the floor of the box: {last:?}"
        );
        assert!(path.iter().all(|p| p[2] >= 0.0));
    }

    #[test]
    fn speed_and_acceleration_stay_within_limits_and_the_target_is_reached_without_overshoot() {
        let mut filter = SafetyFilter::new(&description());
        let path = run(&mut filter, &towards(0.2, 0.35, 0.2), 150);
        let dt = TICK_NS as f64 * 1e-9;
        let mut previous_velocity = [0.0; 3];
        let mut previous = at_rest().arms.right.pose.position;
        for p in &path {
            let v = sub(*p, previous).map(|d| d / dt);
            assert!(norm(v) <= limits().max_speed + 1e-9, "speed {}", norm(v));
            let a = norm(sub(v, previous_velocity)) / dt;
            assert!(a <= limits().max_acceleration + 1e-6, "acceleration {a}");
            assert!(p[1] <= 0.35 + 1e-12, "overshoot to {}", p[1]);
            previous_velocity = v;
            previous = *p;
        }
        assert!((path.last().unwrap()[1] - 0.35).abs() < 1e-9);
    }

    #[test]
    fn non_finite_proposals_are_dropped_and_the_previous_one_stays_in_force() {
        let mut filter = SafetyFilter::new(&description());
        let good = towards(0.25, 0.0, 0.2);
        filter.filter(0, Some(&good), &at_rest());
        let mut bad = good;
        bad.arms.left.target.position[0] = f64::NAN;
        let out = filter.filter(TICK_NS, Some(&bad), &at_rest());
        assert!(out.interventions.contains(&Intervention::NonFinite));
        let command = out.command.command();
        assert!(command.arms.left.is_finite() && command.arms.right.is_finite());
        assert_eq!(command.arms.left.target.position[0], -0.2);
        assert!(
            command.arms.right.target.position[0] > 0.2,
            "still moving to the good target"
        );
    }

    #[test]
    fn a_silent_source_makes_the_rig_hold_after_the_watchdog_timeout() {
        let mut filter = SafetyFilter::new(&description());
        let proposal = towards(0.5, 0.0, 0.2);
        filter.filter(0, Some(&proposal), &at_rest());
        let mut held_at = None;
        let mut positions = Vec::new();
        for k in 1..30 {
            let out = filter.filter(k * TICK_NS, None, &at_rest());
            positions.push(out.command.command().arms.right.target.position[0]);
            if held_at.is_none()
                && out
                    .interventions
                    .iter()
                    .any(|i| matches!(i, Intervention::WatchdogHold { .. }))
            {
                held_at = Some(k * TICK_NS);
            }
        }
        let held_at = held_at.expect("watchdog never fired");
        assert!(held_at > DEFAULT_WATCHDOG_NS && held_at <= DEFAULT_WATCHDOG_NS + TICK_NS);
        let k = (held_at / TICK_NS) as usize - 1;
        assert!(
            positions[k..].windows(2).all(|w| w[0] == w[1]),
            "holds still"
        );
        assert!(positions[0] < positions[k - 1], "moved before the timeout");
    }

    #[test]
    fn the_estop_latches_until_cleared_and_a_stale_command_does_not_restart_motion() {
        let mut filter = SafetyFilter::new(&description());
        let proposal = towards(0.5, 0.0, 0.2);
        run(&mut filter, &proposal, 5);
        filter.engage_estop("operator pressed e-stop");
        let stopped = filter.filter(5 * TICK_NS, Some(&proposal), &at_rest());
        let here = stopped.command.command().arms.right.target.position;
        for k in 6..20 {
            let out = filter.filter(k * TICK_NS, Some(&proposal), &at_rest());
            assert_eq!(out.command.command().arms.right.target.position, here);
            assert!(matches!(
                out.interventions[0],
                Intervention::EStopHold { .. }
            ));
        }
        assert_eq!(filter.estop_reason(), Some("operator pressed e-stop"));
        filter.clear_estop();
        let measured = at_rest();
        let out = filter.filter(20 * TICK_NS, None, &measured);
        assert_eq!(*out.command.command(), RigCommand::hold(&measured));
        assert!(out.interventions.is_empty());
    }

    #[test]
    fn restarting_motion_or_reconfiguring_keeps_the_estop_latched() {
        let mut filter = SafetyFilter::new(&description());
        let proposal = towards(0.5, 0.0, 0.2);
        run(&mut filter, &proposal, 5);
        filter.engage_estop("e-stop button");
        filter.restart_motion();
        let mut other = description();
        other.arms.right.limits.max_speed = 0.1;
        filter.reconfigure(&other);
        let measured = at_rest();
        for k in 0..10 {
            let out = filter.filter(k * TICK_NS, Some(&proposal), &measured);
            assert_eq!(*out.command.command(), RigCommand::hold(&measured));
            assert!(matches!(
                out.interventions[0],
                Intervention::EStopHold { .. }
            ));
        }
        assert_eq!(filter.estop_reason(), Some("e-stop button"));
        // After the clear the new rig's limits apply.
        filter.clear_estop();
        let path = run(&mut filter, &proposal, 50);
        let steps = path.windows(2).map(|w| norm(sub(w[1], w[0])));
        let dt = TICK_NS as f64 * 1e-9;
        assert!(steps.fold(0.0, f64::max) <= 0.1 * dt + 1e-12);
    }

    #[test]
    fn yaw_and_gripper_rates_are_limited() {
        let mut filter = SafetyFilter::new(&description());
        let mut proposal = RigCommand::hold(&at_rest());
        proposal.arms.left.target.yaw = 3.0;
        proposal.arms.left.gripper = -5.0;
        let out = filter.filter(0, Some(&proposal), &at_rest());
        let out2 = filter.filter(TICK_NS, Some(&proposal), &at_rest());
        let (first, second) = (out.command.command(), out2.command.command());
        let dt = TICK_NS as f64 * 1e-9;
        assert_eq!(
            first.arms.left.target.yaw, 0.0,
            "no time passed on the first tick"
        );
        assert!((second.arms.left.target.yaw - limits().max_yaw_rate * dt).abs() < 1e-12);
        assert!((second.arms.left.gripper - (1.0 - limits().max_gripper_rate * dt)).abs() < 1e-12);
        let path: Vec<f64> = (2..100)
            .map(|k| {
                filter
                    .filter(k * TICK_NS, Some(&proposal), &at_rest())
                    .command
                    .command()
                    .arms
                    .left
                    .gripper
            })
            .collect();
        assert_eq!(*path.last().unwrap(), 0.0, "gripper clamped into 0..1");
    }
}
