//! The simulated arms: an end effector that follows absolute Cartesian targets under velocity and
//! acceleration limits, inside its reach, and notices when it enters a singular region or pushes
//! into the table.
#![allow(clippy::needless_range_loop)] // 3-vector arithmetic reads best with axis indices.

use rig::pose::angle_difference;
use rig::{ArmCommand, ArmDescription, ArmSide, EePose, MotionLimits, WorkspaceBox};

/// Height below the table surface (metres) at which the gripper counts as pushed into the table.
pub const TABLE_COLLISION_Z: f64 = -0.008;

/// Floor of each arm's workspace box: low enough to pinch cloth lying on the table (the expert
/// grasps at -0.003 m), above [`TABLE_COLLISION_Z`], so a filtered command can press on the table
/// but never push into it, whatever a policy proposes.
pub const WORKSPACE_FLOOR_Z: f64 = -0.005;

/// How much harder the arm's drives can accelerate than its published limits (which the safety
/// filter enforces on commands). Real arms have this headroom; without it the arm lags a
/// filtered command that brakes at the limit and overshoots it, e.g. into the table.
pub const DRIVE_ACCELERATION_HEADROOM: f64 = 3.0;

/// The window an arm's acceleration is measured over, seconds: the grasp model's period, so a
/// faster control rate does not see jerks in what is one smooth motion at 10 Hz.
pub const ACCELERATION_WINDOW_S: f64 = crate::simrig::GRASP_PERIOD_S;

/// The geometry of one simulated arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmGeometry {
    /// Base (shoulder) position, table frame.
    pub base: [f64; 3],
    /// Largest distance of the end effector from the base; targets beyond are not reached.
    pub reach: f64,
    /// Beyond this distance from the base the arm is near its stretched-out singularity.
    pub singular_reach: f64,
    /// Closer than this horizontally to the base the arm is near its wrist-over-base singularity.
    pub min_radius: f64,
    pub limits: MotionLimits,
    pub workspace: WorkspaceBox,
    /// Where the arm starts, and where an idle arm waits.
    pub home: EePose,
}

impl ArmGeometry {
    /// The standard simulated arm of this side: bases at the table's sides, facing each other.
    pub fn standard(side: ArmSide) -> Self {
        let s = match side {
            ArmSide::Left => -1.0,
            ArmSide::Right => 1.0,
        };
        // The box reaches the far side of the garment area for either arm; its far top corners
        // poke into the singular band, as a real arm's box would.
        let (near, far) = (0.45, -0.28);
        let (xmin, xmax) = if s > 0.0 { (far, near) } else { (-near, -far) };
        ArmGeometry {
            base: [0.55 * s, 0.0, 0.0],
            reach: 1.0,
            singular_reach: 0.93,
            min_radius: 0.12,
            limits: MotionLimits {
                max_speed: 0.6,
                max_acceleration: 3.0,
                max_yaw_rate: 2.0,
                max_gripper_rate: 3.0,
            },
            workspace: WorkspaceBox {
                min: [xmin, -0.32, WORKSPACE_FLOOR_Z],
                max: [xmax, 0.32, 0.30],
            },
            home: EePose::new(
                0.30 * s,
                -0.12,
                0.20,
                if s > 0.0 { std::f64::consts::PI } else { 0.0 },
            ),
        }
    }

    /// The rig description of this arm.
    pub fn description(&self) -> ArmDescription {
        ArmDescription {
            model: "sim".into(),
            base: self.base,
            workspace: self.workspace,
            limits: self.limits,
        }
    }

    /// Why `p` would be singular, if it would.
    pub fn singularity(&self, p: [f64; 3]) -> Option<String> {
        let d = [
            p[0] - self.base[0],
            p[1] - self.base[1],
            p[2] - self.base[2],
        ];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let radius = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if dist > self.singular_reach {
            Some(format!(
                "stretched out: {dist:.3} m from the base (singular beyond {:.2} m)",
                self.singular_reach
            ))
        } else if radius < self.min_radius {
            Some(format!(
                "over its base: {radius:.3} m from the base axis (singular within {:.2} m)",
                self.min_radius
            ))
        } else {
            None
        }
    }
}

/// One arm's simulated state.
#[derive(Debug, Clone)]
pub struct Arm {
    pub geometry: ArmGeometry,
    pub pose: EePose,
    /// Cartesian velocity, m/s.
    pub velocity: [f64; 3],
    /// Gripper opening, 0 closed .. 1 open.
    pub gripper: f64,
    /// The target it is following.
    pub target: ArmCommand,
    /// The mean acceleration over the last [`ACCELERATION_WINDOW_S`] (at least one tick), m/s^2.
    pub peak_acceleration: f64,
    setpoint_from: [f64; 3],
    /// The recent ticks, oldest first: each one's length and the velocity it started with.
    recent_ticks: std::collections::VecDeque<(f64, [f64; 3])>,
}

impl Arm {
    /// An arm at rest at its home pose, gripper open.
    pub fn new(geometry: ArmGeometry) -> Self {
        Arm {
            geometry,
            pose: geometry.home,
            velocity: [0.0; 3],
            gripper: 1.0,
            target: ArmCommand {
                target: geometry.home,
                gripper: 1.0,
            },
            peak_acceleration: 0.0,
            setpoint_from: geometry.home.position,
            recent_ticks: std::collections::VecDeque::new(),
        }
    }

    /// Takes a new target at the start of a control tick. Like a real arm's controller, the arm
    /// interpolates its setpoint from the previous target to the new one over the tick.
    pub fn begin_tick(&mut self, command: ArmCommand) {
        self.setpoint_from = self.target.target.position;
        self.target = command;
    }

    /// Ends a control tick of `period` seconds that started at `start_velocity`: updates the
    /// mean acceleration over the window; the setpoint now rests at the target until the next
    /// tick.
    pub fn end_tick(&mut self, period: f64, start_velocity: [f64; 3]) {
        self.setpoint_from = self.target.target.position;
        self.recent_ticks.push_back((period, start_velocity));
        let mut span: f64 = self.recent_ticks.iter().map(|(dt, _)| dt).sum();
        while let Some(&(oldest, _)) = self.recent_ticks.front()
            && span - oldest >= ACCELERATION_WINDOW_S - 1e-9
        {
            self.recent_ticks.pop_front();
            span -= oldest;
        }
        let from = self.recent_ticks.front().map_or(self.velocity, |(_, v)| *v);
        let dv = [0, 1, 2].map(|k| self.velocity[k] - from[k]);
        self.peak_acceleration = (dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]).sqrt() / span;
    }

    /// Moves for `dt` seconds, a fraction `alpha` (0..1) through a control tick of `period`
    /// seconds: the setpoint is tracked with a short time constant plus the setpoint's own
    /// velocity, speed capped by the speed limit, velocity changes by the acceleration limit, the
    /// position kept within reach.
    pub fn advance(&mut self, dt: f64, alpha: f64, period: f64) {
        const TRACKING_TIME: f64 = 0.04;
        let lim = self.geometry.limits;
        let p = self.pose.position;
        let (from, to) = (self.setpoint_from, self.target.target.position);
        let setpoint = [0, 1, 2].map(|k| from[k] + (to[k] - from[k]) * alpha);
        let feed = [0, 1, 2].map(|k| {
            if alpha < 1.0 {
                (to[k] - from[k]) / period
            } else {
                0.0
            }
        });
        let mut desired = [0, 1, 2].map(|k| feed[k] + (setpoint[k] - p[k]) / TRACKING_TIME);
        // No faster than the speed limit, nor than the speed from which the arm can still brake
        // to rest at the target, so a lagging arm does not overshoot it.
        let to_target = [0, 1, 2].map(|k| to[k] - p[k]);
        let remaining = (to_target[0] * to_target[0]
            + to_target[1] * to_target[1]
            + to_target[2] * to_target[2])
            .sqrt();
        let drive_acceleration = DRIVE_ACCELERATION_HEADROOM * lim.max_acceleration;
        let cap = lim
            .max_speed
            .min((1.8 * drive_acceleration * remaining).sqrt());
        let speed =
            (desired[0] * desired[0] + desired[1] * desired[1] + desired[2] * desired[2]).sqrt();
        if speed > cap {
            desired = desired.map(|c| c * cap / speed);
        }
        let dv = [0, 1, 2].map(|k| desired[k] - self.velocity[k]);
        let dvn = (dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]).sqrt();
        let max_dv = drive_acceleration * dt;
        let scale = if dvn > max_dv { max_dv / dvn } else { 1.0 };
        for k in 0..3 {
            self.velocity[k] += dv[k] * scale;
        }
        let mut np = [0, 1, 2].map(|k| p[k] + self.velocity[k] * dt);
        // Reach: the arm cannot stretch beyond its length.
        let b = self.geometry.base;
        let d = [np[0] - b[0], np[1] - b[1], np[2] - b[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if r > self.geometry.reach {
            np = [0, 1, 2].map(|k| b[k] + d[k] / r * self.geometry.reach);
            self.velocity = [0, 1, 2].map(|k| (np[k] - p[k]) / dt);
        }
        self.pose.position = np;
        let dyaw = angle_difference(self.target.target.yaw, self.pose.yaw);
        let max_yaw = lim.max_yaw_rate * dt;
        self.pose.yaw += dyaw.clamp(-max_yaw, max_yaw);
        let dg = self.target.gripper.clamp(0.0, 1.0) - self.gripper;
        let max_g = lim.max_gripper_rate * dt;
        self.gripper += dg.clamp(-max_g, max_g);
    }
}
