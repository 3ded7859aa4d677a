//! The paper's step-wise score, computed online from grasp events and the cloth state.
//!
//! A preference is a sequence of steps; every step shares the total of 1 equally, and inside a
//! step each arm's action counts equally (bimanual actions are split between the arms). An
//! action's share goes [`PICK_SHARE`] to its pick and the rest to its place. A pick counts only
//! when the arm lifts a grasp that holds the action's landmark, while that step is the current
//! one; the place counts when, after the release and a short settling time, the landmark lies
//! within the action's tolerance (horizontally) of its target. Steps count in the preference's
//! order: the next step opens when every arm of the current one has placed, or (moving on from an
//! imperfect place) when every arm of it has picked and let go. Re-grasping after a miss or a
//! failed place is allowed without penalty. Lifting a landmark that is not the current step's and
//! putting it down elsewhere breaks the sequence: the episode ends, later steps score nothing.
#![allow(clippy::needless_range_loop)] // 3-vector arithmetic reads best with axis indices.

use rig::ArmSide;
use rig::task::WrongLift;
use serde::{Deserialize, Serialize};

use crate::assets::{Target, Task};
use crate::cloth::Cloth;

/// Fraction of an action's share earned by its pick (the place earns the rest).
pub const PICK_SHARE: f64 = 0.55;
/// A grasp holds a landmark when it holds a particle this close to it on the flat garment, metres.
pub const LANDMARK_RADIUS: f64 = 0.03;
/// A grasp counts as lifted once its particles rose this far above where they were grasped.
pub const LIFT_HEIGHT: f64 = 0.03;
/// Time between a release and the check of where the landmark came to rest, nanoseconds.
pub const SETTLE_NS: u64 = 500_000_000;
/// A wrongly lifted landmark put down farther than this from where it was lifted breaks the
/// sequence, metres.
pub const DISTURB_TOLERANCE: f64 = 0.05;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum EndReason {
    /// Every step of the preference was picked and placed.
    Completed,
    /// An arm pushed its gripper into the table.
    TableCollision { arm: ArmSide },
    /// An arm entered a singular region (stretched out, or over its base).
    Singularity { arm: ArmSide },
    /// A state from which the preference cannot be completed: a landmark of another step folded
    /// out of order, the garment off the table, or (a bug) non-finite physics.
    /// [`ScoreReport::end_detail`] says which.
    Unrecoverable,
    /// The garment's time limit passed.
    Timeout,
}

impl std::fmt::Display for EndReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EndReason::Completed => write!(f, "completed"),
            EndReason::TableCollision { arm } => write!(f, "{arm} gripper hit the table"),
            EndReason::Singularity { arm } => write!(f, "{arm} arm entered a singularity"),
            EndReason::Unrecoverable => write!(f, "unrecoverable"),
            EndReason::Timeout => write!(f, "time limit"),
        }
    }
}

/// One arm's part of one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmStepResult {
    pub arm: ArmSide,
    /// The landmark to pick.
    pub pick: String,
    /// The place target, in words.
    pub target: String,
    pub picked: bool,
    pub placed: bool,
    /// Why the pick did or did not count.
    pub pick_reason: String,
    /// Why the place did or did not count.
    pub place_reason: String,
    /// Horizontal distance of the landmark from its target at the last place check, metres.
    pub place_error_m: Option<f64>,
    /// How many times this arm lifted the landmark.
    pub lifts: u32,
    /// What this action earned, and could earn.
    pub score: f64,
    pub max_score: f64,
}

/// One step's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    pub index: usize,
    pub arms: Vec<ArmStepResult>,
    pub score: f64,
    pub max_score: f64,
}

/// The score of an episode so far.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoreReport {
    pub task: rig::task::TaskKey,
    /// 0..1; 1 for a complete, correct sequence.
    pub score: f64,
    pub steps: Vec<StepResult>,
    /// The step being worked on (0-based); equals the number of steps once complete.
    pub current_step: usize,
    /// Lifts of a landmark the current step does not pick (the sequence going wrong).
    pub wrong_lifts: usize,
    /// The newest of them.
    #[serde(default)]
    pub last_wrong_lift: Option<WrongLift>,
    /// Why the episode ended, once it has.
    pub end: Option<EndReason>,
    /// The end, in words with its details (which arm, how far, what went wrong).
    pub end_detail: Option<String>,
    /// What the scorer saw, in order (each displays as `t=3.2s right lifted hem_left: ...`).
    pub events: Vec<ScoreEvent>,
}

/// Something the scorer saw, at a sim time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoreEvent {
    pub time_ns: u64,
    #[serde(flatten)]
    pub kind: ScoreEventKind,
}

/// What the scorer saw. Landmarks are named in words, `+` between several.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum ScoreEventKind {
    /// A closing gripper pinched cloth.
    Grasped {
        arm: ArmSide,
        particles: usize,
        landmarks: String,
    },
    /// A closing gripper pinched nothing, or the cloth slid out.
    Missed { arm: ArmSide },
    /// The cloth left a gripper, opened or slipped, and what the scorer will check.
    Released {
        arm: ArmSide,
        slipped: bool,
        check: AfterRelease,
    },
    /// A step's places were left incomplete for the next step's pick.
    MovedOn { from_step: usize },
    /// A lift of the pick the step wants; `first` when it counts (not a lift again).
    Lifted {
        arm: ArmSide,
        landmarks: String,
        step: usize,
        pick: String,
        first: bool,
    },
    /// A landmark lifted out of the preference's order.
    WrongLift(WrongLift),
    /// A place check: how far the pick landed from its target, and whether that counts.
    Placed {
        arm: ArmSide,
        pick: String,
        step: usize,
        error_m: f64,
        counts: bool,
    },
    /// Every place of a step counted (the last step's ends the episode instead).
    StepComplete { step: usize },
    /// Wrongly lifted landmarks were put back close enough to where they were.
    PutBack { landmarks: String, moved_m: f64 },
    /// A lift of cloth with no landmark in the grasp.
    LiftedNothing { arm: ArmSide },
    /// The episode ended.
    Ended { detail: String },
}

/// What a release leads to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AfterRelease {
    /// Nothing: the cloth was never lifted.
    BeforeAnyLift,
    /// The place check of this step, once the cloth settles.
    PlaceCheck { step: usize },
    /// A check that a wrongly lifted landmark was put back.
    PutBackCheck,
    /// Nothing: the lift held no landmark.
    Nothing,
}

impl std::fmt::Display for ScoreEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "t={:.1}s {}", self.time_ns as f64 * 1e-9, self.kind)
    }
}

impl std::fmt::Display for ScoreEventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ScoreEventKind::Grasped {
                arm,
                particles,
                landmarks,
            } if landmarks.is_empty() => write!(f, "{arm} grasped {particles} particle(s)"),
            ScoreEventKind::Grasped {
                arm,
                particles,
                landmarks,
            } => write!(f, "{arm} grasped {particles} particle(s) at {landmarks}"),
            ScoreEventKind::Missed { arm } => write!(f, "{arm} grasp missed"),
            ScoreEventKind::Released {
                arm,
                slipped,
                check,
            } => {
                let how = if *slipped {
                    "slipped out of"
                } else {
                    "released by"
                };
                write!(f, "cloth {how} {arm} gripper")?;
                match check {
                    AfterRelease::BeforeAnyLift => write!(f, " before any lift"),
                    AfterRelease::PlaceCheck { step } => {
                        write!(f, "; place check of step {} after settling", step + 1)
                    }
                    AfterRelease::PutBackCheck => {
                        write!(f, " after a wrong lift; checking it was put back")
                    }
                    AfterRelease::Nothing => Ok(()),
                }
            }
            ScoreEventKind::MovedOn { from_step } => write!(
                f,
                "moving on from step {} with its places incomplete",
                from_step + 1
            ),
            ScoreEventKind::Lifted {
                arm,
                landmarks,
                step,
                pick,
                first,
            } => write!(
                f,
                "{arm} lifted {landmarks}: step {} pick of {pick} {}",
                step + 1,
                if *first { "counts" } else { "again" }
            ),
            ScoreEventKind::WrongLift(wrong) => write!(f, "{wrong}"),
            ScoreEventKind::Placed {
                arm,
                pick,
                step,
                error_m,
                counts,
            } => write!(
                f,
                "{arm} place of {pick} in step {}: {:.1} cm from target, {}",
                step + 1,
                error_m * 100.0,
                if *counts { "counts" } else { "does not count" }
            ),
            ScoreEventKind::StepComplete { step } => write!(f, "step {} complete", step + 1),
            ScoreEventKind::PutBack { landmarks, moved_m } => write!(
                f,
                "{landmarks} put back within {:.1} cm: no harm",
                moved_m * 100.0
            ),
            ScoreEventKind::LiftedNothing { arm } => {
                write!(f, "{arm} lifted cloth without a landmark")
            }
            ScoreEventKind::Ended { detail } => write!(f, "episode ended: {detail}"),
        }
    }
}

/// What happened to a gripper during one control tick, as the scorer needs to know it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraspEvent {
    /// The gripper closed on cloth and now holds it.
    Grasped(ArmSide),
    /// The gripper closed on nothing (or the cloth slid out as it closed).
    Missed(ArmSide),
    /// The gripper let go: opened, or the cloth slipped out (`slipped`).
    Released { arm: ArmSide, slipped: bool },
}

#[derive(Debug, Clone)]
enum Role {
    /// Holds the landmark of this arm's action in the current step.
    Action(usize),
    /// Holds landmarks, none of them this arm's current one.
    Wrong,
    /// Holds no landmark.
    Neutral,
}

#[derive(Debug, Clone)]
struct Grasp {
    landmarks: Vec<usize>,
    /// Landmark positions when grasped.
    start: Vec<[f32; 3]>,
    start_z: f64,
    lifted: bool,
    role: Role,
}

#[derive(Debug, Clone)]
enum Pending {
    Place {
        step: usize,
        arm: ArmSide,
        due_ns: u64,
    },
    Disturb {
        landmarks: Vec<usize>,
        start: Vec<[f32; 3]>,
        arm: ArmSide,
        due_ns: u64,
    },
}

/// The online scorer of one episode.
#[derive(Debug, Clone)]
pub struct Scorer {
    task: Task,
    /// Particle of each landmark.
    landmark_particle: Vec<usize>,
    /// Particles within [`LANDMARK_RADIUS`] of each landmark on the flat garment.
    landmark_zone: Vec<Vec<usize>>,
    report: ScoreReport,
    grasps: [Option<Grasp>; 2],
    pending: Vec<Pending>,
    now_ns: u64,
}

impl Scorer {
    /// A scorer for `task` on `cloth` (used for the landmark particles).
    pub fn new(task: &Task, cloth: &Cloth) -> Self {
        let g = &task.garment;
        let landmark_particle: Vec<usize> = g
            .landmarks
            .iter()
            .map(|(_, q)| cloth.nearest_rest(*q).0)
            .collect();
        let landmark_zone = landmark_particle
            .iter()
            .map(|&lp| {
                let r = cloth.rest[lp];
                (0..cloth.len())
                    .filter(|&i| {
                        let q = cloth.rest[i];
                        (((q[0] - r[0]).powi(2) + (q[1] - r[1]).powi(2)) as f64).sqrt()
                            <= LANDMARK_RADIUS
                    })
                    .collect()
            })
            .collect();
        let pref = task.pref();
        let n = pref.steps.len() as f64;
        let steps = pref
            .steps
            .iter()
            .enumerate()
            .map(|(index, step)| {
                let share = 1.0 / n / step.actions.len() as f64;
                StepResult {
                    index,
                    arms: step
                        .actions
                        .iter()
                        .map(|a| ArmStepResult {
                            arm: a.arm,
                            pick: g.landmarks[a.pick].0.clone(),
                            target: describe_target(task, &a.place),
                            picked: false,
                            placed: false,
                            pick_reason: "not lifted".into(),
                            place_reason: "not placed".into(),
                            place_error_m: None,
                            lifts: 0,
                            score: 0.0,
                            max_score: share,
                        })
                        .collect(),
                    score: 0.0,
                    max_score: 1.0 / n,
                }
            })
            .collect();
        Scorer {
            task: task.clone(),
            landmark_particle,
            landmark_zone,
            report: ScoreReport {
                task: task.key(),
                score: 0.0,
                steps,
                current_step: 0,
                wrong_lifts: 0,
                last_wrong_lift: None,
                end: None,
                end_detail: None,
                events: Vec::new(),
            },
            grasps: [None, None],
            pending: Vec::new(),
            now_ns: 0,
        }
    }

    /// The report so far.
    pub fn report(&self) -> &ScoreReport {
        &self.report
    }

    /// The particle that stands for landmark `l`.
    pub fn landmark_particle(&self, l: usize) -> usize {
        self.landmark_particle[l]
    }

    /// Whether the gripper `arm` holds landmark `l` (a particle within [`LANDMARK_RADIUS`] of it).
    pub fn holds_landmark(&self, cloth: &Cloth, arm: ArmSide, l: usize) -> bool {
        self.landmark_zone[l]
            .iter()
            .any(|&i| cloth.held_by(i) == arm.index() as u8 + 1)
    }

    /// The current position of target `t`.
    pub fn target_position(&self, cloth: &Cloth, t: &Target) -> [f32; 3] {
        match *t {
            Target::On(l) => cloth.pos[self.landmark_particle[l]],
            Target::Between(a, b, f) => {
                let (pa, pb) = (
                    cloth.pos[self.landmark_particle[a]],
                    cloth.pos[self.landmark_particle[b]],
                );
                let f = f as f32;
                [0, 1, 2].map(|k| pa[k] * (1.0 - f) + pb[k] * f)
            }
            Target::Point(q) => cloth.pos[cloth.nearest_rest(q).0],
        }
    }

    /// Whether a place check is waiting for the cloth to settle.
    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// Whether arm `arm` has placed its action of step `step`.
    pub fn placed(&self, step: usize, arm: ArmSide) -> bool {
        self.report
            .steps
            .get(step)
            .is_some_and(|s| s.arms.iter().any(|a| a.arm == arm && a.placed))
    }

    fn note(&mut self, kind: ScoreEventKind) {
        self.report.events.push(ScoreEvent {
            time_ns: self.now_ns,
            kind,
        });
    }

    /// Ends scoring (`detail` says why, in words); later events are ignored.
    pub fn end(&mut self, reason: EndReason, detail: String) {
        if self.report.end.is_none() {
            self.note(ScoreEventKind::Ended {
                detail: detail.clone(),
            });
            self.report.end = Some(reason);
            self.report.end_detail = Some(detail);
        }
    }

    /// One update at sim time `now_ns`: the grasp events since the last, then lifts and due
    /// place checks.
    pub fn update(&mut self, cloth: &Cloth, events: &[GraspEvent], now_ns: u64) {
        self.now_ns = now_ns;
        if self.report.end.is_some() {
            return;
        }
        for &e in events {
            match e {
                GraspEvent::Grasped(arm) => {
                    let landmarks: Vec<usize> = (0..self.landmark_particle.len())
                        .filter(|&l| self.holds_landmark(cloth, arm, l))
                        .collect();
                    let start = landmarks
                        .iter()
                        .map(|&l| cloth.pos[self.landmark_particle[l]])
                        .collect();
                    let held: Vec<usize> = cloth.held_particles(arm.index()).collect();
                    let start_z = held.iter().map(|&i| cloth.pos[i][2] as f64).sum::<f64>()
                        / held.len().max(1) as f64;
                    self.note(ScoreEventKind::Grasped {
                        arm,
                        particles: held.len(),
                        landmarks: self.names(&landmarks),
                    });
                    self.grasps[arm.index()] = Some(Grasp {
                        landmarks,
                        start,
                        start_z,
                        lifted: false,
                        role: Role::Neutral,
                    });
                }
                GraspEvent::Missed(arm) => self.note(ScoreEventKind::Missed { arm }),
                GraspEvent::Released { arm, slipped } => {
                    let Some(g) = self.grasps[arm.index()].take() else {
                        continue;
                    };
                    let released = |check| ScoreEventKind::Released {
                        arm,
                        slipped,
                        check,
                    };
                    if !g.lifted {
                        self.note(released(AfterRelease::BeforeAnyLift));
                        continue;
                    }
                    let due_ns = now_ns + SETTLE_NS;
                    match g.role {
                        Role::Action(step) => {
                            self.note(released(AfterRelease::PlaceCheck { step }));
                            self.pending.push(Pending::Place { step, arm, due_ns });
                        }
                        Role::Wrong => {
                            self.note(released(AfterRelease::PutBackCheck));
                            self.pending.push(Pending::Disturb {
                                landmarks: g.landmarks,
                                start: g.start,
                                arm,
                                due_ns,
                            });
                        }
                        Role::Neutral => self.note(released(AfterRelease::Nothing)),
                    }
                }
            }
        }
        // Lifts.
        for arm in ArmSide::BOTH {
            let Some(g) = &self.grasps[arm.index()] else {
                continue;
            };
            if g.lifted {
                continue;
            }
            let held: Vec<usize> = cloth.held_particles(arm.index()).collect();
            if held.is_empty() {
                continue;
            }
            let z = held.iter().map(|&i| cloth.pos[i][2] as f64).sum::<f64>() / held.len() as f64;
            if z - g.start_z >= LIFT_HEIGHT {
                self.on_lift(arm);
            }
        }
        // Due checks.
        let mut i = 0;
        while i < self.pending.len() {
            let due = match &self.pending[i] {
                Pending::Place { due_ns, .. } | Pending::Disturb { due_ns, .. } => *due_ns,
            };
            if due <= now_ns {
                let p = self.pending.remove(i);
                self.check(cloth, p);
                if self.report.end.is_some() {
                    return;
                }
            } else {
                i += 1;
            }
        }
    }

    /// Checks due at the end of the episode are made at once.
    pub fn flush(&mut self, cloth: &Cloth) {
        let pending = std::mem::take(&mut self.pending);
        for p in pending {
            if self.report.end.is_none() {
                self.check(cloth, p);
            }
        }
    }

    fn names(&self, ls: &[usize]) -> String {
        ls.iter()
            .map(|&l| self.task.garment.landmarks[l].0.as_str())
            .collect::<Vec<_>>()
            .join("+")
    }

    fn action_index(&self, step: usize, arm: ArmSide) -> Option<usize> {
        self.task.pref().steps[step]
            .actions
            .iter()
            .position(|a| a.arm == arm)
    }

    fn on_lift(&mut self, arm: ArmSide) {
        let landmarks = self.grasps[arm.index()]
            .as_ref()
            .map(|g| g.landmarks.clone())
            .unwrap_or_default();
        let k = self.report.current_step;
        let steps = self.task.pref().steps.len();
        let holds = |step: usize, s: &Self| {
            s.action_index(step, arm)
                .map(|a| s.task.pref().steps[step].actions[a].pick)
                .filter(|l| landmarks.contains(l))
        };
        let mut role = if landmarks.is_empty() {
            Role::Neutral
        } else {
            Role::Wrong
        };
        if k < steps {
            if holds(k, self).is_some() {
                role = Role::Action(k);
            } else if k + 1 < steps && holds(k + 1, self).is_some() && self.may_move_on(k, arm) {
                self.note(ScoreEventKind::MovedOn { from_step: k });
                self.report.current_step = k + 1;
                role = Role::Action(k + 1);
            }
        }
        let names = self.names(&landmarks);
        match &role {
            Role::Action(step) => {
                let a = self.action_index(*step, arm).expect("arm has an action");
                let r = &mut self.report.steps[*step].arms[a];
                r.lifts += 1;
                let first = !r.picked;
                r.picked = true;
                r.pick_reason = format!("lifted {} ({} lift(s))", r.pick, r.lifts);
                let pick = r.pick.clone();
                self.note(ScoreEventKind::Lifted {
                    arm,
                    landmarks: names,
                    step: *step,
                    pick,
                    first,
                });
                self.rescore();
            }
            Role::Wrong => {
                self.report.wrong_lifts += 1;
                let expected = if k < steps {
                    self.action_index(k, arm)
                        .map(|a| {
                            self.task.garment.landmarks[self.task.pref().steps[k].actions[a].pick]
                                .0
                                .clone()
                        })
                        .unwrap_or_else(|| "nothing".into())
                } else {
                    "nothing (task complete)".into()
                };
                if let Some(a) = (k < steps).then(|| self.action_index(k, arm)).flatten() {
                    let r = &mut self.report.steps[k].arms[a];
                    if !r.picked {
                        r.pick_reason = format!("lifted {names} instead of {expected}");
                    }
                }
                let wrong = WrongLift {
                    arm,
                    lifted: names,
                    step: k,
                    expected,
                };
                self.note(ScoreEventKind::WrongLift(wrong.clone()));
                self.report.last_wrong_lift = Some(wrong);
            }
            Role::Neutral => self.note(ScoreEventKind::LiftedNothing { arm }),
        }
        if let Some(g) = &mut self.grasps[arm.index()] {
            g.lifted = true;
            g.role = role;
        }
    }

    /// Whether the current step may be left for the next: every arm of it picked, none holds it,
    /// no check of it is pending.
    fn may_move_on(&self, k: usize, _arm: ArmSide) -> bool {
        let step = &self.report.steps[k];
        step.arms.iter().all(|a| a.picked)
            && self
                .grasps
                .iter()
                .flatten()
                .all(|g| !matches!(g.role, Role::Action(s) if s == k))
            && !self
                .pending
                .iter()
                .any(|p| matches!(p, Pending::Place { step, .. } if *step == k))
    }

    fn check(&mut self, cloth: &Cloth, p: Pending) {
        match p {
            Pending::Place { step, arm, .. } => {
                let Some(a) = self.action_index(step, arm) else {
                    return;
                };
                let action = self.task.pref().steps[step].actions[a].clone();
                let lp = cloth.pos[self.landmark_particle[action.pick]];
                let tp = self.target_position(cloth, &action.place);
                let err = (((lp[0] - tp[0]).powi(2) + (lp[1] - tp[1]).powi(2)) as f64).sqrt();
                let r = &mut self.report.steps[step].arms[a];
                r.place_error_m = Some(err);
                if err <= action.tolerance {
                    r.placed = true;
                    r.place_reason = format!(
                        "placed {:.1} cm from the target (tolerance {:.1} cm)",
                        err * 100.0,
                        action.tolerance * 100.0
                    );
                } else if !r.placed {
                    r.place_reason = format!(
                        "landed {:.1} cm from the target (tolerance {:.1} cm)",
                        err * 100.0,
                        action.tolerance * 100.0
                    );
                }
                let ok = r.placed;
                let pick = r.pick.clone();
                self.note(ScoreEventKind::Placed {
                    arm,
                    pick,
                    step,
                    error_m: err,
                    counts: ok,
                });
                self.rescore();
                let k = self.report.current_step;
                if step == k && self.report.steps[k].arms.iter().all(|a| a.placed) {
                    self.report.current_step = k + 1;
                    if k + 1 == self.report.steps.len() {
                        self.end(
                            EndReason::Completed,
                            "completed: every step picked and placed".into(),
                        );
                    } else {
                        self.note(ScoreEventKind::StepComplete { step: k });
                    }
                }
            }
            Pending::Disturb {
                landmarks,
                start,
                arm,
                ..
            } => {
                let moved = landmarks
                    .iter()
                    .zip(&start)
                    .map(|(&l, s)| {
                        let p = cloth.pos[self.landmark_particle[l]];
                        (((p[0] - s[0]).powi(2) + (p[1] - s[1]).powi(2)) as f64).sqrt()
                    })
                    .fold(0.0, f64::max);
                let names = self.names(&landmarks);
                if moved > DISTURB_TOLERANCE {
                    self.end(
                        EndReason::Unrecoverable,
                        format!(
                            "wrong step: {arm} arm moved {names} by {:.1} cm out of order",
                            moved * 100.0
                        ),
                    );
                } else {
                    self.note(ScoreEventKind::PutBack {
                        landmarks: names,
                        moved_m: moved,
                    });
                }
            }
        }
    }

    fn rescore(&mut self) {
        let mut total = 0.0;
        for s in &mut self.report.steps {
            s.score = 0.0;
            for a in &mut s.arms {
                a.score = a.max_score
                    * (PICK_SHARE * a.picked as u8 as f64
                        + (1.0 - PICK_SHARE) * (a.picked && a.placed) as u8 as f64);
                s.score += a.score;
            }
            total += s.score;
        }
        self.report.score = total.min(1.0);
    }
}

fn describe_target(task: &Task, t: &Target) -> String {
    let name = |l: usize| task.garment.landmarks[l].0.clone();
    match *t {
        Target::On(l) => format!("on {}", name(l)),
        Target::Between(a, b, f) => format!(
            "{:.0}% of the way from {} to {}",
            f * 100.0,
            name(a),
            name(b)
        ),
        Target::Point(q) => format!("garment point ({:.2}, {:.2})", q[0], q[1]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assets::TaskLibrary;
    use crate::cloth::GripFrame;

    /// A scripted scoring scenario on a flat garment, moving particles by hand.
    struct Scene {
        task: Task,
        cloth: Cloth,
        scorer: Scorer,
        now: u64,
    }

    impl Scene {
        fn new(garment: &str, pref: &str) -> Self {
            let task = TaskLibrary::builtin().task(garment, pref).unwrap();
            let cloth = Cloth::new(&task.garment);
            let scorer = Scorer::new(&task, &cloth);
            Scene {
                task,
                cloth,
                scorer,
                now: 0,
            }
        }

        fn landmark(&self, name: &str) -> usize {
            self.task.garment.landmark_index(name).unwrap()
        }

        fn pos(&self, name: &str) -> [f32; 3] {
            self.cloth.pos[self.scorer.landmark_particle(self.landmark(name))]
        }

        fn tick(&mut self, events: &[GraspEvent]) {
            self.now += 100_000_000;
            self.scorer.update(&self.cloth, events, self.now);
        }

        fn grasp(&mut self, arm: ArmSide, name: &str) {
            let at = self.pos(name);
            let held: Vec<u32> = (0..self.cloth.len())
                .filter(|&i| {
                    let p = self.cloth.pos[i];
                    (p[0] - at[0]).hypot(p[1] - at[1]) < 0.025
                })
                .map(|i| i as u32)
                .collect();
            self.cloth.grasp(
                arm.index(),
                GripFrame {
                    position: at,
                    yaw: 0.0,
                },
                &held,
            );
            self.tick(&[GraspEvent::Grasped(arm)]);
        }

        /// Moves what `arm` holds by `d`.
        fn carry(&mut self, arm: ArmSide, d: [f32; 3]) {
            let held: Vec<usize> = self.cloth.held_particles(arm.index()).collect();
            for i in held {
                for k in 0..3 {
                    self.cloth.pos[i][k] += d[k];
                }
            }
            self.tick(&[]);
        }

        fn release(&mut self, arm: ArmSide, slipped: bool) {
            self.cloth.release(arm.index());
            self.tick(&[GraspEvent::Released { arm, slipped }]);
            for _ in 0..6 {
                self.tick(&[]);
            }
        }

        /// Grasp `name`, lift it, carry it onto `onto` (a landmark) and release.
        fn pick_place(&mut self, arm: ArmSide, name: &str, onto: &str) {
            self.grasp(arm, name);
            self.carry(arm, [0.0, 0.0, 0.06]);
            let (from, to) = (self.pos(name), self.pos(onto));
            self.carry(arm, [to[0] - from[0], to[1] - from[1], 0.0]);
            self.carry(arm, [0.0, 0.0, -0.04]);
            self.release(arm, false);
        }

        fn report(&self) -> &ScoreReport {
            self.scorer.report()
        }
    }

    const R: ArmSide = ArmSide::Right;
    const L: ArmSide = ArmSide::Left;

    #[test]
    fn a_complete_correct_sequence_scores_one() {
        let mut s = Scene::new("trousers", "pref_1");
        s.pick_place(R, "hem_left", "hem_right");
        assert!((s.report().score - 0.5).abs() < 1e-9, "{:#?}", s.report());
        assert_eq!(s.report().current_step, 1);
        s.pick_place(R, "hem_right", "waist_right");
        let r = s.report();
        assert!((r.score - 1.0).abs() < 1e-9, "{r:#?}");
        assert_eq!(r.end, Some(EndReason::Completed));
        assert!(
            r.steps
                .iter()
                .all(|st| st.arms.iter().all(|a| a.picked && a.placed))
        );
    }

    #[test]
    fn a_pick_is_worth_more_than_its_place() {
        let mut s = Scene::new("trousers", "pref_1");
        s.grasp(R, "hem_left");
        s.carry(R, [0.0, 0.0, 0.06]);
        assert!((s.report().score - PICK_SHARE * 0.5).abs() < 1e-9);
        const { assert!(PICK_SHARE > 1.0 - PICK_SHARE) };
    }

    #[test]
    fn the_wrong_order_breaks_the_sequence() {
        let mut s = Scene::new("trousers", "pref_1");
        // Step 2's fold first.
        s.pick_place(R, "hem_right", "waist_right");
        let r = s.report();
        assert_eq!(r.score, 0.0, "{r:#?}");
        assert_eq!(r.end, Some(EndReason::Unrecoverable));
        assert!(
            r.end_detail.as_deref().unwrap().contains("out of order"),
            "{r:#?}"
        );
        // Nothing counts after the break.
        s.pick_place(R, "hem_left", "hem_right");
        assert_eq!(s.report().score, 0.0);
    }

    #[test]
    fn the_wrong_landmark_does_not_count_and_harms_only_when_moved() {
        let mut s = Scene::new("trousers", "pref_1");
        // Lifted and put back where it was: no harm.
        s.grasp(R, "waist_left");
        s.carry(R, [0.0, 0.0, 0.06]);
        s.carry(R, [0.0, 0.0, -0.06]);
        s.release(R, false);
        let r = s.report();
        assert_eq!(r.score, 0.0);
        assert_eq!(r.end, None);
        assert!(
            r.steps[0].arms[0]
                .pick_reason
                .contains("waist_left instead of hem_left"),
            "{r:#?}"
        );
        // The right one still counts afterwards (recovery without penalty).
        s.pick_place(R, "hem_left", "hem_right");
        assert!((s.report().score - 0.5).abs() < 1e-9);
        // Folding a wrong landmark elsewhere ends the episode.
        s.pick_place(R, "waist_left", "crotch");
        assert_eq!(s.report().end, Some(EndReason::Unrecoverable));
        assert!((s.report().score - 0.5).abs() < 1e-9);
    }

    #[test]
    fn a_grasp_without_a_lift_does_not_count() {
        let mut s = Scene::new("trousers", "pref_1");
        s.grasp(R, "hem_left");
        s.carry(R, [0.0, 0.0, 0.01]);
        s.release(R, false);
        let r = s.report();
        assert_eq!(r.score, 0.0);
        assert!(!r.steps[0].arms[0].picked);
        assert_eq!(r.steps[0].arms[0].pick_reason, "not lifted");
    }

    #[test]
    fn a_dropped_grasp_keeps_the_pick_and_loses_the_place_until_recovered() {
        let mut s = Scene::new("trousers", "pref_1");
        s.grasp(R, "hem_left");
        s.carry(R, [0.0, 0.0, 0.06]);
        s.carry(R, [0.05, 0.0, 0.0]);
        s.release(R, true);
        let r = s.report();
        assert!((r.score - PICK_SHARE * 0.5).abs() < 1e-9, "{r:#?}");
        assert!(!r.steps[0].arms[0].placed);
        assert!(
            r.steps[0].arms[0].place_reason.contains("from the target"),
            "{r:#?}"
        );
        assert_eq!(r.end, None);
        // A re-grasp and a correct place recover the full share.
        s.pick_place(R, "hem_left", "hem_right");
        assert!((s.report().score - 0.5).abs() < 1e-9, "{:#?}", s.report());
        assert_eq!(s.report().steps[0].arms[0].lifts, 2);
    }

    #[test]
    fn bimanual_steps_split_equally_between_the_arms() {
        let mut s = Scene::new("tshirt", "pref_1");
        s.pick_place(L, "bottom_left", "shoulder_left");
        let r = s.report();
        assert!((r.score - 0.25).abs() < 1e-9, "{r:#?}");
        assert_eq!(r.current_step, 0);
        s.pick_place(R, "bottom_right", "shoulder_right");
        assert!((s.report().score - 0.5).abs() < 1e-9);
        assert_eq!(s.report().current_step, 1);
        // Each arm's action of a step is worth the same.
        let st = &s.report().steps[0];
        assert_eq!(st.arms[0].max_score, st.arms[1].max_score);
    }
}
