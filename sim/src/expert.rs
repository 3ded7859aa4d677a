//! Scripted experts: for any garment and preference, a closed-loop pick-and-place expert that
//! reads the current cloth state and the scorer's progress every tick, so it can also finish a fold
//! from whatever state a policy left behind (takeover demonstrations).
//!
//! Every pick-and-place is a human-like sequence, timed in seconds: approach above the landmark, descend,
//! grasp, lift, carry over the fold, lower, release, retract. Segments follow minimum-jerk
//! profiles with a seeded sideways bow; durations, heights, yaw and the exact pick and place
//! points vary with the seed (an episode-wide style plus per-action noise), so demonstrations of
//! one preference are varied but consistent. A missed or slipped grasp, or a place that landed
//! outside the tolerance, is simply tried again.

use rig::{ArmSide, EePose, RigCommand};

use crate::assets::Task;
use crate::rng::Rng;
use crate::simrig::SimRig;

/// The shortest phase, seconds (one step of the paper's 10 Hz demonstrations).
const MIN_PHASE_S: f64 = 0.1;
/// The pause a person sometimes makes after a motion, seconds.
const PAUSE_S: f64 = 0.1;

/// How many times the expert retries one step before giving up.
pub const MAX_ATTEMPTS: u32 = 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Decide,
    Approach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Release,
    Retract,
    Wait,
    Home,
    Done,
}

/// An episode-wide demonstration style, drawn from the seed.
#[derive(Debug, Clone, Copy)]
struct Style {
    /// Multiplies every duration.
    tempo: f64,
    hover: f64,
    carry_gain: f64,
    yaw: [f64; 2],
}

/// One arm's part of the current action.
#[derive(Debug, Clone, Copy)]
struct ArmPlan {
    side: ArmSide,
    /// Index of the action in the step.
    action: usize,
    pick_noise: [f64; 2],
    place_noise: [f64; 2],
    yaw: f64,
    carry_z: f64,
    /// Height of the cloth surface at the place target, measured when the carry starts.
    place_z: f64,
    /// The place target as seen when the lift started (x, y): the carry aims there rather than
    /// chasing a target that the moving cloth drags along.
    place_xy: Option<[f64; 2]>,
}

/// A segment's motion for one arm: from `from` towards a (possibly moving) goal.
#[derive(Debug, Clone, Copy)]
struct Segment {
    from: [f64; 4],
    bow: f64,
}

/// The scripted expert of one task.
#[derive(Debug, Clone)]
pub struct Expert {
    rng: Rng,
    style: Style,
    phase: Phase,
    /// When the phase began (sim time), how long its motion takes and the pause after it.
    phase_start_s: f64,
    duration_s: f64,
    pause_s: f64,
    plans: Vec<ArmPlan>,
    segments: [Segment; 2],
    step: usize,
    attempts: u32,
    command: Option<RigCommand>,
    /// Where the last segment was going, per arm (x, y, z, yaw).
    goal: [[f64; 4]; 2],
    /// Per arm, an aim correction for the current step learnt from places that landed off target.
    correction: [[f64; 2]; 2],
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl Expert {
    /// An expert for `task` whose style and noise come from `seed`.
    pub fn new(task: &Task, seed: u64) -> Self {
        let _ = task;
        let mut rng = Rng::new(seed, 2);
        let style = Style {
            tempo: rng.range(0.85, 1.2),
            hover: rng.range(0.06, 0.09),
            carry_gain: rng.range(0.9, 1.15),
            yaw: [rng.sym(0.25), std::f64::consts::PI + rng.sym(0.25)],
        };
        Expert {
            rng,
            style,
            phase: Phase::Decide,
            phase_start_s: 0.0,
            duration_s: 0.0,
            pause_s: 0.0,
            plans: Vec::new(),
            segments: [Segment {
                from: [0.0; 4],
                bow: 0.0,
            }; 2],
            step: 0,
            attempts: 0,
            command: None,
            goal: [[0.0; 4]; 2],
            correction: [[0.0; 2]; 2],
        }
    }

    /// The phase the expert is in, in words (`approach`, `carry`, ...), for displays and logs.
    pub fn phase_name(&self) -> &'static str {
        match self.phase {
            Phase::Decide => "decide",
            Phase::Approach => "approach",
            Phase::Descend => "descend",
            Phase::Close => "close",
            Phase::Lift => "lift",
            Phase::Carry => "carry",
            Phase::Lower => "lower",
            Phase::Release => "release",
            Phase::Retract => "retract",
            Phase::Wait => "wait",
            Phase::Home => "home",
            Phase::Done => "done",
        }
    }

    /// Whether the expert has nothing more to do on `rig`: the episode ended, or the task is
    /// complete and the arms are home, or it gave up after [`MAX_ATTEMPTS`] tries of one step.
    pub fn is_done(&self, rig: &SimRig) -> bool {
        rig.is_done() || self.phase == Phase::Done
    }

    /// How long a motion of `seconds` takes in this expert's tempo, with a little jitter.
    fn duration(&mut self, seconds: f64) -> f64 {
        let jitter = self.rng.range(0.9, 1.1);
        (seconds * self.style.tempo * jitter).max(MIN_PHASE_S)
    }

    fn enter(&mut self, rig: &SimRig, phase: Phase, seconds: f64) {
        self.phase = phase;
        self.phase_start_s = rig.time_s();
        self.duration_s = self.duration(seconds);
        self.pause_s = if self.rng.chance(0.3) { PAUSE_S } else { 0.0 };
        let cmd = self.current_command(rig);
        for side in ArmSide::BOTH {
            let a = cmd.arms.get(side);
            self.segments[side.index()] = Segment {
                from: [
                    a.target.position[0],
                    a.target.position[1],
                    a.target.position[2],
                    a.target.yaw,
                ],
                bow: if matches!(phase, Phase::Approach | Phase::Carry | Phase::Home) {
                    self.rng.normal() * 0.015
                } else {
                    0.0
                },
            };
        }
    }

    fn current_command(&self, rig: &SimRig) -> RigCommand {
        self.command
            .unwrap_or_else(|| RigCommand::hold(&rig.state()))
    }

    /// The next command for the rig as it is now.
    pub fn act(&mut self, rig: &SimRig) -> RigCommand {
        if self.command.is_none() {
            self.command = Some(RigCommand::hold(&rig.state()));
            for side in ArmSide::BOTH {
                let a = rig.arm(side).pose;
                self.goal[side.index()] = [a.position[0], a.position[1], a.position[2], a.yaw];
            }
        }
        let elapsed_s = rig.time_s() - self.phase_start_s;
        // A hair of slack so that float sums of control periods end a phase on time.
        let finished = elapsed_s >= self.duration_s + self.pause_s - 1e-6;
        let task = rig.task();
        let steps = task.pref().steps.len();
        let scorer = rig.scorer();
        let slipped = self.plans.iter().any(|p| !rig.holding(p.side));
        match self.phase {
            Phase::Decide => {
                let k = scorer.report().current_step;
                if rig.is_done() || k >= steps {
                    self.enter(rig, Phase::Home, 1.5);
                } else if scorer.has_pending() {
                    // Wait for the scorer to see where the cloth settled.
                } else {
                    if k != self.step || self.attempts == 0 {
                        self.step = k;
                        self.attempts = 0;
                        self.correction = [[0.0; 2]; 2];
                    } else {
                        self.learn_from_miss(rig);
                    }
                    self.attempts += 1;
                    if self.attempts > MAX_ATTEMPTS {
                        self.enter(rig, Phase::Home, 1.5);
                    } else {
                        self.plan(rig, k);
                        self.enter(rig, Phase::Approach, 0.0);
                        let d = self.max_distance_to_pick(rig);
                        self.duration_s = self.duration(0.5 + d / 0.3);
                    }
                }
            }
            Phase::Approach if finished => self.enter(rig, Phase::Descend, 0.6),
            Phase::Descend if finished => self.enter(rig, Phase::Close, 0.4),
            Phase::Close if finished => {
                let ok = self.plans.iter().all(|p| {
                    let pick = task.pref().steps[self.step].actions[p.action].pick;
                    rig.holding(p.side) && scorer.holds_landmark(rig.cloth(), p.side, pick)
                });
                if ok {
                    self.measure_place_heights(rig);
                    let z = self.plans.iter().map(|p| p.carry_z).fold(0.0, f64::max);
                    self.enter(rig, Phase::Lift, 0.5 + z / 0.25);
                } else {
                    self.enter(rig, Phase::Release, 0.35);
                }
            }
            Phase::Lift | Phase::Carry | Phase::Lower if slipped => {
                self.enter(rig, Phase::Release, 0.3)
            }
            Phase::Lift if finished => {
                let d = self.max_carry_distance(rig);
                self.enter(rig, Phase::Carry, 0.5 + d / 0.25);
            }
            Phase::Carry if finished => self.enter(rig, Phase::Lower, 0.5),
            Phase::Lower if finished => self.enter(rig, Phase::Release, 0.35),
            Phase::Release if finished => self.enter(rig, Phase::Retract, 0.6),
            Phase::Retract if finished => {
                self.plans.clear();
                self.enter(rig, Phase::Wait, 0.0);
            }
            Phase::Wait if !scorer.has_pending() => self.phase = Phase::Decide,
            Phase::Home if finished => self.phase = Phase::Done,
            _ => {}
        }
        let command = self.motion(rig);
        self.command = Some(command);
        command
    }

    /// After a place that did not count, aims the next one short by most of the miss, as a
    /// person would after seeing the corner spring past its mark.
    fn learn_from_miss(&mut self, rig: &SimRig) {
        let task = rig.task();
        for a in &task.pref().steps[self.step].actions {
            if rig.scorer().placed(self.step, a.arm) {
                continue;
            }
            let lp = rig.cloth().pos[rig.scorer().landmark_particle(a.pick)];
            let tp = rig.scorer().target_position(rig.cloth(), &a.place);
            let err = [(lp[0] - tp[0]) as f64, (lp[1] - tp[1]) as f64];
            // Only a miss that looks like overshoot from a landed place, not a dropped grasp.
            if err[0].hypot(err[1]) < 0.12 {
                let c = &mut self.correction[a.arm.index()];
                c[0] = (c[0] - 0.8 * err[0]).clamp(-0.08, 0.08);
                c[1] = (c[1] - 0.8 * err[1]).clamp(-0.08, 0.08);
            }
        }
    }

    fn plan(&mut self, rig: &SimRig, k: usize) {
        let task = rig.task();
        let step = &task.pref().steps[k];
        self.plans.clear();
        for (i, a) in step.actions.iter().enumerate() {
            if rig.scorer().placed(k, a.arm) {
                continue;
            }
            let noise = |rng: &mut Rng, s: f64| [rng.normal() * s, rng.normal() * s];
            let pick_noise = noise(&mut self.rng, 0.003);
            let mut place_noise = noise(&mut self.rng, 0.006);
            let c = self.correction[a.arm.index()];
            place_noise[0] += c[0];
            place_noise[1] += c[1];
            let yaw = self.style.yaw[a.arm.index()] + self.rng.sym(0.15);
            let from = rig.cloth().pos[rig.scorer().landmark_particle(a.pick)];
            let to = rig.scorer().target_position(rig.cloth(), &a.place);
            let d = (((from[0] - to[0]).powi(2) + (from[1] - to[1]).powi(2)) as f64).sqrt();
            let carry_z = ((0.45 * d + 0.03) * self.style.carry_gain).clamp(0.06, 0.22);
            self.plans.push(ArmPlan {
                side: a.arm,
                action: i,
                pick_noise,
                place_noise,
                yaw,
                carry_z,
                place_z: 0.0,
                place_xy: None,
            });
        }
    }

    fn pick_point(&self, rig: &SimRig, p: &ArmPlan) -> [f64; 3] {
        let a = &rig.task().pref().steps[self.step].actions[p.action];
        let lp = rig.cloth().pos[rig.scorer().landmark_particle(a.pick)];
        let xy = [
            lp[0] as f64 + p.pick_noise[0],
            lp[1] as f64 + p.pick_noise[1],
        ];
        let top = surface_height(rig, xy, false);
        [xy[0], xy[1], (top - 0.003).max(-0.004)]
    }

    fn place_point(&self, rig: &SimRig, p: &ArmPlan) -> [f64; 3] {
        let xy = match p.place_xy {
            Some(xy) => xy,
            None => {
                let a = &rig.task().pref().steps[self.step].actions[p.action];
                let tp = rig.scorer().target_position(rig.cloth(), &a.place);
                [tp[0] as f64, tp[1] as f64]
            }
        };
        [
            xy[0] + p.place_noise[0],
            xy[1] + p.place_noise[1],
            p.place_z + 0.012,
        ]
    }

    /// The resting cloth's surface height at each plan's target, frozen for the carry so the
    /// hanging flap under the gripper does not make the goal jump.
    fn measure_place_heights(&mut self, rig: &SimRig) {
        for i in 0..self.plans.len() {
            let p = self.plans[i];
            let a = &rig.task().pref().steps[self.step].actions[p.action];
            let tp = rig.scorer().target_position(rig.cloth(), &a.place);
            let limit = tp[2] as f64 + 0.035;
            let cloth = rig.cloth();
            let mut top = tp[2] as f64;
            for (j, q) in cloth.pos.iter().enumerate() {
                if cloth.held_by(j) != 0 {
                    continue;
                }
                let (dx, dy) = (q[0] - tp[0], q[1] - tp[1]);
                if dx * dx + dy * dy < 0.02 * 0.02 && (q[2] as f64) <= limit {
                    top = top.max(q[2] as f64);
                }
            }
            self.plans[i].place_z = top;
            self.plans[i].place_xy = Some([tp[0] as f64, tp[1] as f64]);
        }
    }

    fn max_distance_to_pick(&self, rig: &SimRig) -> f64 {
        self.plans
            .iter()
            .map(|p| {
                let q = self.pick_point(rig, p);
                let f = self.segments[p.side.index()].from;
                ((q[0] - f[0]).powi(2) + (q[1] - f[1]).powi(2) + (self.style.hover - f[2]).powi(2))
                    .sqrt()
            })
            .fold(0.0, f64::max)
    }

    fn max_carry_distance(&self, rig: &SimRig) -> f64 {
        self.plans
            .iter()
            .map(|p| {
                let q = self.place_point(rig, p);
                let f = self.segments[p.side.index()].from;
                ((q[0] - f[0]).powi(2) + (q[1] - f[1]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    }

    /// Where each arm should be at the end of this control period.
    fn motion(&mut self, rig: &SimRig) -> RigCommand {
        let mut command = self.current_command(rig);
        let progress =
            (rig.time_s() + rig.control_period_s() - self.phase_start_s) / self.duration_s;
        let s = min_jerk(progress);
        let bow_s = (std::f64::consts::PI * progress.clamp(0.0, 1.0)).sin();
        let gripper_closed = matches!(
            self.phase,
            Phase::Close | Phase::Lift | Phase::Carry | Phase::Lower
        );
        for side in ArmSide::BOTH {
            let k = side.index();
            let plan = self.plans.iter().find(|p| p.side == side).copied();
            let goal: Option<[f64; 4]> = match (self.phase, plan) {
                (Phase::Approach, Some(p)) => {
                    let q = self.pick_point(rig, &p);
                    Some([q[0], q[1], self.style.hover.max(q[2] + 0.05), p.yaw])
                }
                (Phase::Descend | Phase::Close, Some(p)) => {
                    let q = self.pick_point(rig, &p);
                    Some([q[0], q[1], q[2], p.yaw])
                }
                (Phase::Lift, Some(p)) => {
                    let from = self.segments[k].from;
                    let q = self.place_point(rig, &p);
                    Some([
                        from[0] + 0.25 * (q[0] - from[0]),
                        from[1] + 0.25 * (q[1] - from[1]),
                        p.carry_z,
                        p.yaw,
                    ])
                }
                (Phase::Carry, Some(p)) => {
                    let q = self.place_point(rig, &p);
                    Some([q[0], q[1], q[2] + 0.015 + 0.15 * p.carry_z, p.yaw])
                }
                (Phase::Lower, Some(p)) => {
                    let q = self.place_point(rig, &p);
                    Some([q[0], q[1], q[2], p.yaw])
                }
                (Phase::Retract, Some(p)) => {
                    let from = self.segments[k].from;
                    let home = rig.arm(side).geometry.home.position;
                    Some([
                        from[0] + 0.3 * (home[0] - from[0]),
                        from[1] + 0.3 * (home[1] - from[1]),
                        self.style.hover + 0.03,
                        p.yaw,
                    ])
                }
                (Phase::Home, _) => {
                    let h = rig.arm(side).geometry.home;
                    Some([h.position[0], h.position[1], h.position[2], h.yaw])
                }
                _ => None,
            };
            let arm_cmd = command.arms.get_mut(side);
            if let Some(goal) = goal {
                let seg = self.segments[k];
                let mut p = [0.0; 4];
                for i in 0..4 {
                    p[i] = seg.from[i] + (goal[i] - seg.from[i]) * s;
                }
                // A sideways bow, perpendicular to the horizontal path.
                let (dx, dy) = (goal[0] - seg.from[0], goal[1] - seg.from[1]);
                let len = (dx * dx + dy * dy).sqrt();
                if len > 1e-6 {
                    p[0] += -dy / len * seg.bow * bow_s;
                    p[1] += dx / len * seg.bow * bow_s;
                }
                let p = keep_safe(rig, side, p);
                self.goal[k] = goal;
                arm_cmd.target = EePose::new(p[0], p[1], p[2], p[3]);
            }
            let active = plan.is_some();
            arm_cmd.gripper = if active && gripper_closed { 0.0 } else { 1.0 };
        }
        command
    }
}

/// Keeps a target inside the arm's box, clear of the table and its singular regions.
fn keep_safe(rig: &SimRig, side: ArmSide, p: [f64; 4]) -> [f64; 4] {
    let g = rig.arm(side).geometry;
    let mut q = g.workspace.clamp([p[0], p[1], p[2]]);
    q[2] = q[2].max(-0.004);
    let b = g.base;
    let d = [q[0] - b[0], q[1] - b[1], q[2] - b[2]];
    let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let max = g.singular_reach - 0.02;
    if r > max {
        q = [0, 1, 2].map(|k| b[k] + d[k] * max / r);
    }
    let radius = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let min = g.min_radius + 0.02;
    if radius < min && radius > 1e-9 {
        q[0] = b[0] + d[0] * min / radius;
        q[1] = b[1] + d[1] * min / radius;
    }
    [q[0], q[1], q[2], p[3]]
}

/// The height of the cloth's top surface near `xy` (the table when there is none); held
/// particles are skipped when `skip_held`.
fn surface_height(rig: &SimRig, xy: [f64; 2], skip_held: bool) -> f64 {
    let cloth = rig.cloth();
    let mut top: f64 = 0.0;
    for (i, p) in cloth.pos.iter().enumerate() {
        if skip_held && cloth.held_by(i) != 0 {
            continue;
        }
        let (dx, dy) = (p[0] as f64 - xy[0], p[1] as f64 - xy[1]);
        if dx * dx + dy * dy < 0.02 * 0.02 && p[2] < 0.06 {
            top = top.max(p[2] as f64);
        }
    }
    top
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::SimOptions;
    use crate::assets::Task;
    use crate::assets::TaskLibrary;
    use rig::SafeCommand;

    /// Runs the expert of `task` for one episode from `seed` with the rig's scripted-driver step
    /// ([`SimRig::drive`]), `on_tick` seeing the rig and what was sent after each tick. The
    /// control loop runs it in the workflows crate; these tests need only the simulator.
    pub(crate) fn run_expert_episode(
        task: &Task,
        seed: u64,
        options: SimOptions,
        on_tick: &mut dyn FnMut(&SimRig, &SafeCommand),
    ) -> SimRig {
        let mut rig = SimRig::new(task, seed, options);
        let mut filter = rig::SafetyFilter::new(rig::Robot::description(&rig));
        let mut expert = Expert::new(task, seed);
        while !rig.is_done() {
            let proposal = expert.act(&rig);
            let sent = rig.drive(&mut filter, &proposal);
            on_tick(&rig, &sent);
        }
        rig
    }

    /// `crease sim bench` reports 20 seeds per task; the tests run the first few of every task.
    const SEEDS: u64 = 4;

    #[test]
    fn the_expert_scores_at_least_0_95_on_every_task() {
        for task in TaskLibrary::builtin().tasks() {
            let scores: Vec<f64> = (0..SEEDS)
                .map(|seed| {
                    run_expert_episode(&task, seed, SimOptions::default(), &mut |_, _| {})
                        .score()
                        .score
                })
                .collect();
            let mean = scores.iter().sum::<f64>() / SEEDS as f64;
            assert!(
                mean >= 0.95,
                "{}: mean {mean} over seeds 0..{SEEDS}: {scores:?}",
                task.key()
            );
        }
    }

    #[test]
    fn the_expert_finishes_a_fold_a_policy_left_half_done() {
        let task = TaskLibrary::builtin().task("trousers", "pref_1").unwrap();
        // A first expert does step 1 and is stopped; a second one, with another style, takes over.
        let mut rig = SimRig::new(&task, 2, SimOptions::default());
        let mut filter = rig::SafetyFilter::new(rig::Robot::description(&rig));
        let mut first = Expert::new(&task, 2);
        while rig.score().current_step < 1 && !rig.is_done() {
            let c = first.act(&rig);
            rig.drive(&mut filter, &c);
        }
        let mut second = Expert::new(&task, 99);
        while !rig.is_done() {
            let c = second.act(&rig);
            rig.drive(&mut filter, &c);
        }
        assert_eq!(
            rig.end_reason(),
            Some(crate::EndReason::Completed),
            "{:#?}",
            rig.score()
        );
    }

    #[test]
    fn demonstrations_of_one_preference_vary_with_the_seed() {
        let task = TaskLibrary::builtin().task("sleeves", "pref_2").unwrap();
        let paths: Vec<Vec<[f64; 3]>> = (0..2)
            .map(|seed| {
                let mut path = Vec::new();
                run_expert_episode(&task, seed, SimOptions::default(), &mut |_, sent| {
                    path.push(sent.command().arms.left.target.position)
                });
                path
            })
            .collect();
        assert_ne!(paths[0].len(), paths[1].len().max(1) + 1000);
        let n = paths[0].len().min(paths[1].len());
        let differ = (0..n)
            .filter(|&i| (0..3).any(|k| (paths[0][i][k] - paths[1][i][k]).abs() > 0.005))
            .count();
        assert!(differ > n / 4, "only {differ} of {n} ticks differ");
    }
}
