//! The simulated rig: two arms, a garment's cloth, the grasp model, the scorer and the cameras,
//! behind [`rig::Robot`].

use rig::{
    ArmSide, ArmState, CameraDescription, CameraFrame, CameraMount, EePose, PerArm, RigCommand,
    RigDescription, RigError, RigState, SafeCommand,
};

use crate::arm::{Arm, ArmGeometry, TABLE_COLLISION_Z};
use crate::assets::Task;
use crate::cloth::{Cloth, GripFrame};
use crate::render;
use crate::rng::Rng;
use crate::score::{EndReason, GraspEvent, ScoreReport, Scorer};

/// Default control rate of the simulated rig, Hz: the real rig's, so the loop, the safety
/// filter and the policy executor run on it as they would on hardware.
pub const DEFAULT_CONTROL_RATE_HZ: f64 = 50.0;
/// Frame rate of the simulated cameras, Hz: the rate of the paper's demonstrations and policy.
pub const CAMERA_RATE_HZ: f64 = 10.0;
/// Default camera image size (square), pixels.
pub const DEFAULT_IMAGE_SIZE: u32 = 96;
/// Physics substep, seconds: [`SimRig::advance`] splits its interval into steps about this long
/// (the cloth solver is tuned for it, whatever the control rate).
pub const SUBSTEP_S: f64 = 0.01;
/// The period the grasp model's per-period chances are given for, seconds ([`GraspChances`]).
pub const GRASP_PERIOD_S: f64 = 0.1;
/// Simulated seconds of settling before an episode starts (not counted in its time).
pub const SETTLE_S: f64 = 0.5;
/// A closing gripper grasps particles within this horizontal distance of its pinch point, metres.
pub const GRASP_RADIUS: f32 = 0.025;
/// ... and no higher than this above the fingertips (the fingers press down through the layers
/// below them, so everything under the fingertips down to the table is pinched).
pub const GRASP_ABOVE: f32 = 0.012;
/// Gripper opening below which a closing gripper grasps, and above which it releases.
pub const CLOSE_THRESHOLD: f64 = 0.5;
pub const OPEN_THRESHOLD: f64 = 0.6;
/// Half the table's extent, metres (the renderer's table).
pub const TABLE_HALF_SIZE: [f32; 2] = [0.6, 0.4];

/// The names of the cameras in rig order.
pub const CAMERA_NAMES: [&str; 3] = ["birdseye", "left_wrist", "right_wrist"];

/// Chances of the grasp model, per event or per [`GRASP_PERIOD_S`] (scaled to the control
/// period, so the control rate does not change how often a grasp slips).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspChances {
    /// A closure on cloth that still misses (the cloth slides out of the closing fingers).
    pub miss: f64,
    /// Per period of holding.
    pub slip: f64,
    /// Per period of holding, extra when the grasp holds a single particle.
    pub slip_few: f64,
    /// Per period, extra when the arm accelerated harder than `slip_acceleration` (m/s^2, over
    /// the last [`GRASP_PERIOD_S`]).
    pub slip_jerk: f64,
    pub slip_acceleration: f64,
}

impl Default for GraspChances {
    fn default() -> Self {
        GraspChances {
            miss: 0.03,
            slip: 0.0008,
            slip_few: 0.05,
            slip_jerk: 0.3,
            slip_acceleration: 2.5,
        }
    }
}

/// How a simulated rig is set up beyond its task and seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Size of every camera image, pixels.
    pub image_width: u32,
    pub image_height: u32,
    /// The rate the rig is commanded at, Hz: one [`SimRig::drive`] or control-loop tick a period.
    pub control_rate_hz: f64,
}

impl SimOptions {
    /// The default options with square images of `size` pixels.
    pub fn with_image_size(size: u32) -> Self {
        SimOptions {
            image_width: size,
            image_height: size,
            ..SimOptions::default()
        }
    }
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            image_width: DEFAULT_IMAGE_SIZE,
            image_height: DEFAULT_IMAGE_SIZE,
            control_rate_hz: DEFAULT_CONTROL_RATE_HZ,
        }
    }
}

/// The simulated rig for one episode of one task.
pub struct SimRig {
    task: Task,
    seed: u64,
    options: SimOptions,
    description: RigDescription,
    cloth: Cloth,
    arms: [Arm; 2],
    holding: [bool; 2],
    /// Whether each gripper has closed since it was last open (one grasp attempt per closure).
    closed_once: [bool; 2],
    rng: Rng,
    grasp_chances: GraspChances,
    scorer: Scorer,
    tick: u64,
    time_ns: u64,
    end: Option<EndReason>,
    /// Behind a cell so that observers holding `&SimRig` can render; its buffers are reused.
    renderer: std::cell::RefCell<render::Renderer>,
    events: Vec<GraspEvent>,
    grasp_buf: Vec<u32>,
    /// Counts of grasp outcomes over the episode: grasps, misses, slips.
    pub stats: GraspStats,
}

/// What the grasp model did over an episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GraspStats {
    pub grasps: u32,
    pub misses: u32,
    pub slips: u32,
}

impl SimRig {
    /// A rig for `task`, the garment laid on the table in a pose drawn from `seed`.
    pub fn new(task: &Task, seed: u64, options: SimOptions) -> Self {
        let garment = &task.garment;
        let mut rng = Rng::new(seed, 1);
        let mut cloth = Cloth::new(garment);
        let pose = garment.pose;
        let centre = [
            pose.centre[0] + rng.sym(pose.position_jitter),
            pose.centre[1] + rng.sym(pose.position_jitter),
        ];
        let yaw = rng.sym(pose.rotation_jitter_deg.to_radians());
        cloth.place(centre, yaw, pose.wrinkle, &mut rng);
        let scorer = Scorer::new(task, &cloth);
        let arms = [
            Arm::new(ArmGeometry::standard(ArmSide::Left)),
            Arm::new(ArmGeometry::standard(ArmSide::Right)),
        ];
        let description = Self::describe(task, options);
        let mut rig = SimRig {
            task: task.clone(),
            seed,
            options,
            description,
            grasp_buf: Vec::with_capacity(cloth.len()),
            cloth,
            arms,
            holding: [false; 2],
            closed_once: [false; 2],
            rng,
            grasp_chances: GraspChances::default(),
            scorer,
            tick: 0,
            time_ns: 0,
            end: None,
            renderer: std::cell::RefCell::new(render::Renderer::new()),
            events: Vec::with_capacity(4),
            stats: GraspStats::default(),
        };
        for _ in 0..(SETTLE_S / SUBSTEP_S).round() as u32 {
            rig.cloth.substep(SUBSTEP_S as f32, [None, None]);
        }
        rig
    }

    /// Replaces the chances of misses and slips (tests use zero chances for exact scenarios).
    pub fn set_grasp_chances(&mut self, chances: GraspChances) {
        self.grasp_chances = chances;
    }

    /// The rig description of a task: both arms, the task's cameras at the options' size.
    pub fn describe(task: &Task, options: SimOptions) -> RigDescription {
        let cameras = task
            .garment
            .cameras
            .iter()
            .map(|name| CameraDescription {
                name: name.clone(),
                width: options.image_width,
                height: options.image_height,
                fps: CAMERA_RATE_HZ,
                mount: match name.as_str() {
                    "left_wrist" => CameraMount::Wrist(ArmSide::Left),
                    "right_wrist" => CameraMount::Wrist(ArmSide::Right),
                    _ => CameraMount::BirdsEye,
                },
            })
            .collect();
        RigDescription {
            name: format!("sim:{}", task.key()),
            arms: PerArm {
                left: ArmGeometry::standard(ArmSide::Left).description(),
                right: ArmGeometry::standard(ArmSide::Right).description(),
            },
            cameras,
            control_rate_hz: options.control_rate_hz,
        }
    }

    pub fn task(&self) -> &Task {
        &self.task
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn options(&self) -> &SimOptions {
        &self.options
    }

    /// The cloth as it is now.
    pub fn cloth(&self) -> &Cloth {
        &self.cloth
    }

    /// An arm as it is now.
    pub fn arm(&self, side: ArmSide) -> &Arm {
        &self.arms[side.index()]
    }

    /// Whether the gripper of `side` holds cloth.
    pub fn holding(&self, side: ArmSide) -> bool {
        self.holding[side.index()]
    }

    /// The scorer (landmark particles, targets, progress).
    pub fn scorer(&self) -> &Scorer {
        &self.scorer
    }

    /// The score so far, with per-step results and, once ended, the end reason.
    pub fn score(&self) -> ScoreReport {
        self.scorer.report().clone()
    }

    /// Why the episode ended, if it has.
    pub fn end_reason(&self) -> Option<EndReason> {
        self.end
    }

    /// The garment's landmarks where they are now, in the garment file's (name) order: a
    /// low-dimensional observation of the cloth.
    pub fn landmarks(&self) -> Vec<(String, [f64; 3])> {
        self.task
            .garment
            .landmarks
            .iter()
            .enumerate()
            .map(|(l, (name, _))| {
                (
                    name.clone(),
                    self.cloth.pos[self.scorer.landmark_particle(l)].map(f64::from),
                )
            })
            .collect()
    }

    pub fn is_done(&self) -> bool {
        self.end.is_some()
    }

    /// Calls of [`SimRig::advance`] since the start (control ticks, when driven by a loop).
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Simulated time since the start, nanoseconds.
    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// Simulated time since the start, seconds.
    pub fn time_s(&self) -> f64 {
        self.time_ns as f64 * 1e-9
    }

    /// The measured state of both arms.
    pub fn state(&self) -> RigState {
        let arm = |a: &Arm| ArmState {
            pose: a.pose,
            gripper: a.gripper,
        };
        RigState {
            time_ns: self.time_ns(),
            arms: PerArm {
                left: arm(&self.arms[0]),
                right: arm(&self.arms[1]),
            },
        }
    }

    /// One control period, seconds (1 / [`SimOptions::control_rate_hz`]).
    pub fn control_period_s(&self) -> f64 {
        1.0 / self.options.control_rate_hz
    }

    /// One control tick for the simulator's own tests, which need no arbitration: filters
    /// `proposal` through `filter`, sends the safe command and advances one control period.
    /// Returns what was sent. Everything else drives the rig through the control loop.
    #[cfg(test)]
    pub(crate) fn drive(
        &mut self,
        filter: &mut rig::SafetyFilter,
        proposal: &RigCommand,
    ) -> SafeCommand {
        let state = self.state();
        let out = filter.filter(self.time_ns(), Some(proposal), &state);
        self.set_targets(out.command.command());
        self.advance(self.control_period_s());
        out.command
    }

    fn set_targets(&mut self, command: &RigCommand) {
        for side in ArmSide::BOTH {
            self.arms[side.index()].begin_tick(*command.arms.get(side));
        }
    }

    /// Runs the physics for `dt_s` seconds towards the last targets sent: the arms interpolate
    /// to them over the interval, the cloth takes substeps of about [`SUBSTEP_S`], then grasps,
    /// the score and the end conditions are updated. Nothing moves once the episode has ended.
    pub fn advance(&mut self, dt_s: f64) {
        if self.end.is_some() || dt_s.is_nan() || dt_s <= 0.0 {
            return;
        }
        let period = dt_s;
        let substeps = ((dt_s / SUBSTEP_S).round() as u32).max(1);
        let dt = period / substeps as f64;
        let start_velocity = self.arms.each_ref().map(|arm| arm.velocity);
        for s in 0..substeps {
            let mut grips = [None, None];
            let alpha = (s + 1) as f64 / substeps as f64;
            for (k, arm) in self.arms.iter_mut().enumerate() {
                arm.advance(dt, alpha, period);
                if self.holding[k] {
                    grips[k] = Some(grip_frame(&arm.pose));
                }
            }
            self.cloth.substep(dt as f32, grips);
        }
        for (arm, start) in self.arms.iter_mut().zip(start_velocity) {
            arm.end_tick(period, start);
        }
        self.tick += 1;
        self.time_ns += (dt_s * 1e9).round() as u64;
        self.grasp_model(dt_s / GRASP_PERIOD_S);
        let events = std::mem::take(&mut self.events);
        self.scorer.update(&self.cloth, &events, self.time_ns);
        self.events = events;
        self.events.clear();
        self.check_end();
    }

    /// Grasps, misses, releases and slips since the last update, `periods` grasp periods ago.
    fn grasp_model(&mut self, periods: f64) {
        let chances = self.grasp_chances;
        for side in ArmSide::BOTH {
            let k = side.index();
            let arm = &self.arms[k];
            if self.holding[k] {
                let released = arm.gripper > OPEN_THRESHOLD;
                let count = self.cloth.held_particles(k).count();
                let mut p = chances.slip;
                if count <= 1 {
                    p += chances.slip_few;
                }
                if arm.peak_acceleration > chances.slip_acceleration {
                    p += chances.slip_jerk;
                }
                let slipped = !released && self.rng.chance(1.0 - (1.0 - p.min(1.0)).powf(periods));
                if released || slipped {
                    self.cloth.release(k);
                    self.holding[k] = false;
                    if slipped {
                        self.stats.slips += 1;
                    }
                    self.events
                        .push(GraspEvent::Released { arm: side, slipped });
                }
            } else if arm.gripper < CLOSE_THRESHOLD
                && arm.target.gripper < arm.gripper + 1e-9
                && self.was_open(k)
            {
                // A closing gripper: pinch what lies under the fingers.
                let tip = arm.pose.position;
                self.grasp_buf.clear();
                for (i, p) in self.cloth.pos.iter().enumerate() {
                    let (dx, dy) = (p[0] - tip[0] as f32, p[1] - tip[1] as f32);
                    if dx * dx + dy * dy <= GRASP_RADIUS * GRASP_RADIUS
                        && p[2] <= tip[2] as f32 + GRASP_ABOVE
                        && p[2] >= tip[2] as f32 - 0.05
                    {
                        self.grasp_buf.push(i as u32);
                    }
                }
                self.closed_once[k] = true;
                if self.grasp_buf.is_empty() || self.rng.chance(chances.miss) {
                    self.stats.misses += 1;
                    self.events.push(GraspEvent::Missed(side));
                } else {
                    let frame = grip_frame(&arm.pose);
                    let buf = std::mem::take(&mut self.grasp_buf);
                    self.cloth.grasp(k, frame, &buf);
                    self.grasp_buf = buf;
                    self.holding[k] = true;
                    self.stats.grasps += 1;
                    self.events.push(GraspEvent::Grasped(side));
                }
            }
            if self.arms[k].gripper > OPEN_THRESHOLD {
                self.closed_once[k] = false;
            }
        }
    }

    fn was_open(&self, k: usize) -> bool {
        !self.closed_once[k]
    }

    fn check_end(&mut self) {
        if let Some(r) = self.scorer.report().end {
            self.end = Some(r);
            return;
        }
        let reason = (|| {
            if !self.cloth.is_finite() {
                return Some((
                    EndReason::Unrecoverable,
                    "the physics became non-finite".to_string(),
                ));
            }
            for side in ArmSide::BOTH {
                let arm = &self.arms[side.index()];
                let z = arm.pose.position[2];
                if z < TABLE_COLLISION_Z {
                    return Some((
                        EndReason::TableCollision { arm: side },
                        format!("{side} gripper pushed into the table (z = {z:.3} m)"),
                    ));
                }
                if let Some(detail) = arm.geometry.singularity(arm.pose.position) {
                    return Some((
                        EndReason::Singularity { arm: side },
                        format!("{side} arm entered a singularity: {detail}"),
                    ));
                }
            }
            let off = self
                .cloth
                .pos
                .iter()
                .filter(|p| p[0].abs() > TABLE_HALF_SIZE[0] || p[1].abs() > TABLE_HALF_SIZE[1])
                .count();
            if off * 4 > self.cloth.len() {
                return Some((
                    EndReason::Unrecoverable,
                    "the garment is off the table".to_string(),
                ));
            }
            if self.time_s() >= self.task.garment.time_limit_s {
                return Some((
                    EndReason::Timeout,
                    format!("time limit of {} s", self.task.garment.time_limit_s),
                ));
            }
            None
        })();
        if let Some((reason, detail)) = reason {
            self.scorer.flush(&self.cloth);
            self.scorer.end(reason, detail);
            self.end = self.scorer.report().end;
        }
    }

    /// Ends the episode now (an operator's stop, a controller that is done): pending place
    /// checks are made first; an incomplete task ends as [`EndReason::Timeout`].
    pub fn finish(&mut self) {
        if self.end.is_none() {
            self.scorer.flush(&self.cloth);
            self.scorer.end(
                EndReason::Timeout,
                "stopped before the task was complete".into(),
            );
            self.end = self.scorer.report().end;
        }
    }

    /// The scene as the renderer sees it.
    fn scene_grippers(&self) -> [render::Gripper; 2] {
        [0, 1].map(|k| render::Gripper {
            pose: self.arms[k].pose,
            opening: self.arms[k].gripper,
        })
    }

    /// Renders camera `name` (`birdseye`, `left_wrist`, `right_wrist`) at `width` x `height`:
    /// RGB8, row-major, top row first.
    pub fn render(
        &self,
        name: &str,
        width: u32,
        height: u32,
    ) -> Result<Vec<u8>, render::RenderError> {
        let grippers = self.scene_grippers();
        let table = render::Table {
            half_size_m: TABLE_HALF_SIZE,
            ..render::Table::default()
        };
        let scene = render::Scene {
            cloth: render::ClothMesh {
                positions: &self.cloth.pos,
                triangles: &self.cloth.triangles,
                uvs: Some(&self.cloth.rest),
            },
            look: render::ClothLook::default(),
            grippers: &grippers,
            table,
        };
        let camera = match name {
            "birdseye" => render::CameraModel::birds_eye(&table, width, height)?,
            "left_wrist" => render::CameraModel::wrist(&self.arms[0].pose, width, height)?,
            "right_wrist" => render::CameraModel::wrist(&self.arms[1].pose, width, height)?,
            other => {
                return Err(render::RenderError::Camera(format!(
                    "no camera `{other}` (birdseye, left_wrist, right_wrist)"
                )));
            }
        };
        Ok(self.renderer.borrow_mut().render(&scene, &camera)?.to_vec())
    }

    /// One frame from every camera of the task, at the options' image size, stamped with the sim
    /// time; a camera that cannot render is a fault of that camera.
    pub fn render_all(&self) -> Result<Vec<CameraFrame>, rig::RigFault> {
        let (w, h) = (self.options.image_width, self.options.image_height);
        let now = self.time_ns();
        (self.task.garment.cameras.iter())
            .map(|name| match self.render(name, w, h) {
                Ok(rgb) => Ok(CameraFrame::rgb(name.clone(), now, w, h, rgb)),
                Err(error) => Err(rig::RigFault {
                    device: format!("{name} camera"),
                    detail: format!("the simulator cannot render it: {error}"),
                }),
            })
            .collect()
    }
}

fn grip_frame(pose: &EePose) -> GripFrame {
    GripFrame {
        position: pose.position.map(|v| v as f32),
        yaw: pose.yaw as f32,
    }
}

impl rig::Robot for SimRig {
    fn description(&self) -> &RigDescription {
        &self.description
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        Ok(self.state())
    }

    /// Takes the targets; [`SimRig::advance`] moves the arms towards them.
    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        self.set_targets(command.command());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assets::{TaskLibrary, parse_garment};
    use crate::expert::Expert;
    use crate::expert::tests::run_expert_episode;
    use rig::{Robot, SafetyFilter};

    /// A square cloth whose every preference folds one corner onto the opposite one (a little
    /// inside it, so the corner lands on cloth rather than just past its edge).
    fn square_task() -> Task {
        let pref = |n: &str| {
            format!(
                "[preferences.{n}]\ndescription = \"corner to corner\"\n[[preferences.{n}.steps]]\nright = {{ pick = \"corner_a\", place = {{ on = \"near_c\" }} }}\n"
            )
        };
        let text = format!(
            r#"name = "square"
arms = ["right"]
cameras = ["birdseye", "right_wrist"]
outline = [[-0.14, -0.14], [0.14, -0.14], [0.14, 0.14], [-0.14, 0.14]]
[landmarks]
corner_a = [-0.13, -0.13]
corner_c = [0.13, 0.13]
near_c = [0.09, 0.09]
[cloth]
spacing = 0.02
mass_per_area = 0.2
stretch_compliance = 0.0
shear_compliance = 1e-4
bend_compliance = 20.0
friction = 0.9
thickness = 0.015
damping = 0.5
{}{}{}"#,
            pref("pref_1"),
            pref("pref_2"),
            pref("pref_3")
        );
        let garment = parse_garment(&text, std::path::Path::new("square.toml")).unwrap();
        Task {
            garment,
            preference: 0,
        }
    }

    #[test]
    fn a_corner_folded_onto_the_opposite_corner_is_a_fold_the_scorer_recognises() {
        let task = square_task();
        let mut rig = SimRig::new(&task, 3, SimOptions::default());
        let mut expert = Expert::new(&task, 3);
        let mut filter = SafetyFilter::new(rig.description());
        while !rig.is_done() {
            let c = expert.act(&rig);
            rig.drive(&mut filter, &c);
        }
        let score = rig.score();
        assert_eq!(score.end, Some(EndReason::Completed), "{score:#?}");
        assert!((score.score - 1.0).abs() < 1e-9);
        // The flap is turned over: the triangles near the picked corner show their back upwards.
        let cloth = rig.cloth();
        let (mut near, mut flipped) = (0, 0);
        for t in &cloth.triangles {
            let [a, b, c] = t.map(|i| cloth.pos[i as usize]);
            let r = cloth.rest[t[0] as usize];
            if r[0] + r[1] < -0.12 {
                near += 1;
                let n_z = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
                flipped += (n_z < 0.0) as usize;
            }
        }
        assert!(
            near > 10 && flipped * 10 >= near * 8,
            "{flipped} of {near} flap triangles face down"
        );
    }

    #[test]
    fn a_folded_layer_stays_on_the_layer_below() {
        // The t-shirt folded bottom up: its lower half now lies on its upper half. Pooled over
        // a few seeds, since one fold can leave a few particles of its edge tucked under.
        let task = TaskLibrary::builtin().task("tshirt", "pref_2").unwrap();
        let (mut over, mut above) = (0, 0);
        for seed in 0..3 {
            let mut rig = run_expert_episode(&task, seed, SimOptions::default(), &mut |_, _| {});
            assert_eq!(rig.end_reason(), Some(EndReason::Completed), "seed {seed}");
            // Let it rest for two more seconds (the episode has ended, so step the cloth directly).
            for _ in 0..200 {
                rig.cloth.substep(SUBSTEP_S as f32, [None, None]);
            }
            let cloth = rig.cloth();
            let h = cloth.params().thickness as f32;
            for i in (0..cloth.len()).filter(|&i| cloth.rest[i][1] < -0.08) {
                let p = cloth.pos[i];
                for j in (0..cloth.len()).filter(|&j| cloth.rest[j][1] > 0.0) {
                    let q = cloth.pos[j];
                    if (p[0] - q[0]).hypot(p[1] - q[1]) < 0.01 {
                        over += 1;
                        above += (p[2] > q[2] + 0.4 * h) as usize;
                    }
                }
            }
        }
        assert!(
            over > 45,
            "only {over} particles of the folded halves lie over the other halves"
        );
        assert!(
            above as f64 >= 0.85 * over as f64,
            "{above} of {over} folded particles lie above the layer below"
        );
    }

    #[test]
    fn one_seed_gives_one_episode_bit_for_bit() {
        let task = TaskLibrary::builtin().task("tshirt", "pref_3").unwrap();
        let run = |seed| {
            let mut last = Vec::new();
            let r = run_expert_episode(&task, seed, SimOptions::default(), &mut |rig, _| {
                last = rig.cloth().pos.clone()
            });
            (r.score(), r.tick(), last)
        };
        let (a, b) = (run(11), run(11));
        assert_eq!(a, b);
        let c = run(12);
        assert_ne!(a.2, c.2);
        assert_ne!(
            SimRig::new(&task, 1, SimOptions::default()).cloth().pos,
            SimRig::new(&task, 2, SimOptions::default()).cloth().pos
        );
    }

    /// Drives the right arm straight to `to` with the gripper open until the episode ends or
    /// `seconds` pass.
    /// Drives the right arm towards `to` through a safety filter made from `description`
    /// (the rig's own, or a looser one).
    fn push_right_arm_with(
        to: [f64; 3],
        seconds: f64,
        description: impl FnOnce(&RigDescription) -> RigDescription,
    ) -> SimRig {
        let task = TaskLibrary::builtin().task("trousers", "pref_1").unwrap();
        let mut rig = SimRig::new(&task, 0, SimOptions::default());
        let mut filter = SafetyFilter::new(&description(rig.description()));
        let mut command = RigCommand::hold(&rig.state());
        command.arms.right.target = EePose::new(to[0], to[1], to[2], std::f64::consts::PI);
        while !rig.is_done() && rig.time_s() < seconds {
            rig.drive(&mut filter, &command);
        }
        rig
    }

    fn push_right_arm(to: [f64; 3], seconds: f64) -> SimRig {
        push_right_arm_with(to, seconds, RigDescription::clone)
    }

    #[test]
    fn the_workspace_floor_keeps_a_filtered_gripper_out_of_the_table() {
        let rig = push_right_arm([0.3, 0.3, -0.05], 3.0);
        assert_eq!(rig.end_reason(), None);
        let z = rig.state().arms.right.pose.position[2];
        assert!((z - crate::arm::WORKSPACE_FLOOR_Z).abs() < 1e-6, "z = {z}");
    }

    #[test]
    fn pushing_a_gripper_into_the_table_ends_the_episode() {
        // Only a filter with a floor below the table lets it happen (a misconfigured rig).
        let rig = push_right_arm_with([0.3, 0.3, -0.015], 5.0, |d| {
            let mut loose = d.clone();
            loose.arms.right.workspace.min[2] = -0.05;
            loose
        });
        assert_eq!(
            rig.end_reason(),
            Some(EndReason::TableCollision {
                arm: ArmSide::Right
            })
        );
        assert!(rig.score().end_detail.unwrap().contains("table"));
    }

    #[test]
    fn the_far_corner_of_the_workspace_is_singular_and_its_centre_is_not() {
        let rig = push_right_arm([-0.28, 0.32, 0.30], 5.0);
        assert_eq!(
            rig.end_reason(),
            Some(EndReason::Singularity {
                arm: ArmSide::Right
            })
        );
        let rig = push_right_arm([0.1, 0.0, 0.15], 3.0);
        assert_eq!(rig.end_reason(), None);
        assert!((rig.state().arms.right.pose.position[0] - 0.1).abs() < 1e-3);
    }

    #[test]
    fn arms_respect_their_speed_limit_and_honest_boxes_stay_in_reach() {
        for side in ArmSide::BOTH {
            let g = ArmGeometry::standard(side);
            let (lo, hi) = (g.workspace.min, g.workspace.max);
            for corner in 0..8 {
                let p = [0, 1, 2].map(|k| if corner >> k & 1 == 1 { hi[k] } else { lo[k] });
                let d = [0, 1, 2].map(|k| p[k] - g.base[k]);
                assert!(
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() <= g.reach,
                    "{side} corner {p:?} out of reach"
                );
            }
        }
        let task = TaskLibrary::builtin().task("trousers", "pref_1").unwrap();
        let mut rig = SimRig::new(&task, 0, SimOptions::default());
        let mut command = RigCommand::hold(&rig.state());
        let mut filter = SafetyFilter::new(rig.description());
        command.arms.right.target.position = [-0.1, 0.2, 0.15];
        let mut last = rig.state().arms.right.pose.position;
        for _ in 0..20 {
            rig.drive(&mut filter, &command);
            let p = rig.state().arms.right.pose.position;
            let v = [0, 1, 2].map(|k| p[k] - last[k]);
            assert!((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() / 0.1 <= 0.6 + 1e-6);
            last = p;
        }
    }

    #[test]
    fn closing_over_nothing_misses_and_closing_on_cloth_grasps_until_opened() {
        let task = TaskLibrary::builtin().task("trousers", "pref_1").unwrap();
        let mut rig = SimRig::new(&task, 0, SimOptions::default());
        rig.set_grasp_chances(GraspChances {
            miss: 0.0,
            slip: 0.0,
            slip_few: 0.0,
            slip_jerk: 0.0,
            slip_acceleration: 1e9,
        });
        let mut filter = SafetyFilter::new(rig.description());
        let mut go = |rig: &mut SimRig, p: [f64; 3], gripper: f64, seconds: f64| {
            let mut c = RigCommand::hold(&rig.state());
            c.arms.right.target = EePose::new(p[0], p[1], p[2], std::f64::consts::PI);
            c.arms.right.gripper = gripper;
            for _ in 0..(seconds / rig.control_period_s()).round() as usize {
                rig.drive(&mut filter, &c);
            }
        };
        // Above the table, far from the garment.
        go(&mut rig, [0.38, 0.28, 0.002], 1.0, 2.5);
        go(&mut rig, [0.38, 0.28, 0.002], 0.0, 0.5);
        assert!(
            !rig.holding(ArmSide::Right),
            "{:?} {:?}",
            rig.state(),
            rig.score().events
        );
        assert_eq!(
            rig.stats.misses,
            1,
            "{:?} {:?} {:?}",
            rig.state(),
            rig.end_reason(),
            rig.score().events
        );
        let missed = rig.score().events.last().cloned().unwrap();
        assert_eq!(
            missed.kind,
            crate::ScoreEventKind::Missed {
                arm: ArmSide::Right
            }
        );
        assert!(
            missed.to_string().ends_with("s right grasp missed"),
            "{missed}"
        );
        let json = serde_json::to_value(&missed).unwrap();
        assert_eq!(json["event"], "missed");
        assert_eq!(
            serde_json::from_value::<crate::ScoreEvent>(json).unwrap(),
            missed
        );
        go(&mut rig, [0.38, 0.28, 0.05], 1.0, 0.5);
        // On the right hem.
        let hem = rig
            .landmarks()
            .iter()
            .find(|(n, _)| n == "hem_right")
            .unwrap()
            .1;
        go(&mut rig, [hem[0], hem[1], 0.05], 1.0, 1.5);
        go(&mut rig, [hem[0], hem[1], 0.0], 1.0, 0.8);
        go(&mut rig, [hem[0], hem[1], 0.0], 0.0, 0.5);
        assert!(rig.holding(ArmSide::Right));
        go(&mut rig, [hem[0], hem[1], 0.1], 0.0, 1.0);
        let lifted = rig
            .landmarks()
            .iter()
            .find(|(n, _)| n == "hem_right")
            .unwrap()
            .1;
        assert!(lifted[2] > 0.06, "{lifted:?}");
        go(&mut rig, [hem[0], hem[1], 0.1], 1.0, 0.5);
        assert!(!rig.holding(ArmSide::Right));
    }

    #[test]
    fn frames_have_the_task_cameras_and_size() {
        let task = TaskLibrary::builtin().task("sleeves", "pref_1").unwrap();
        let rig = SimRig::new(
            &task,
            0,
            SimOptions {
                image_width: 40,
                image_height: 30,
                ..SimOptions::default()
            },
        );
        let frames = rig.render_all().unwrap();
        let names: Vec<&str> = frames.iter().map(|f| f.camera.as_str()).collect();
        assert_eq!(names, ["birdseye", "left_wrist", "right_wrist"]);
        assert!(
            frames
                .iter()
                .all(|f| f.width == 40 && f.height == 30 && f.capture_ns == 0)
        );
        assert_eq!(rig.description().cameras.len(), 3);
        assert!(rig.render("nose", 8, 8).is_err());
    }
}
