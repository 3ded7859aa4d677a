//! What a live session needs of a rig beyond what the control loop drives ([`Rig`]): what is on
//! the table and a fresh garment for the next episode, and what only some rigs can do, each a
//! trait a rig may implement and a session asks for by capability: a scene view
//! ([`SceneView`]), a score of the episode ([`EpisodeScore`]) and a scripted demonstrator
//! ([`ScriptedDemonstrator`]). The simulated rig has all three; hardware has none.

use rig::task::Demonstrator;
use rig::{CameraFrame, Rig, RigCommand};

/// A rig as a live session drives it: the window, `crease teleop`, `crease rollout`.
pub trait LiveRig: Rig {
    /// Garment, preference and seed of the episode on the table, for labels and metadata.
    fn task(&self) -> TaskInfo;

    /// Lays out a fresh garment for the next episode (on hardware the operator does).
    fn reset(&mut self, seed: u64);

    /// The overview of the scene, where the rig can render one apart from its cameras.
    fn scene_view(&self) -> Option<&dyn SceneView> {
        None
    }

    /// The score of the episode, where the rig keeps one.
    fn episode_score(&self) -> Option<&dyn EpisodeScore> {
        None
    }

    /// A demonstrator that can do the task on the table by itself.
    fn scripted_demonstrator(&self) -> Option<&dyn ScriptedDemonstrator> {
        None
    }

    /// Whether every command advances the rig's own clock by one fixed control period (a
    /// simulator's), so that a loop must tick on schedule, never early on operator input.
    fn advances_fixed_periods(&self) -> bool {
        false
    }
}

/// What is on the table.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInfo {
    pub garment: String,
    pub preference: String,
    /// A human-readable description of the preference, e.g. "legs first, then in half".
    pub preference_description: String,
    /// The garment's layout, where the rig laid it out (none on a real rig).
    pub seed: Option<u64>,
    pub bimanual: bool,
}

impl TaskInfo {
    /// A garment and preference of the library, laid out with `seed`.
    pub fn of(task: &sim::Task, seed: Option<u64>) -> TaskInfo {
        TaskInfo {
            garment: task.garment.name.clone(),
            preference: task.pref().name.clone(),
            preference_description: task.pref().description.clone(),
            seed,
            bimanual: task.garment.is_bimanual(),
        }
    }
}

/// A large overview image of the scene, and where rig-frame points land in it.
pub trait SceneView {
    /// The overview now (square RGB).
    fn render_scene(&self) -> Option<CameraFrame>;

    /// Where a point of the rig frame lands in the overview, pixels from its top-left corner.
    fn project_to_scene(&self, point: [f64; 3]) -> Option<[f32; 2]>;
}

/// A score the rig keeps of the episode on its table.
pub trait EpisodeScore {
    /// The score so far, 0..1.
    fn score(&self) -> f64;

    /// Why the episode ended, with its details, once it has.
    fn end(&self) -> Option<(sim::EndReason, String)>;
}

/// A demonstrator of the task on the table that the rig carries (the simulator's scripted
/// expert). Its plan lives with the rig, so it is asked through the rig each tick.
pub trait ScriptedDemonstrator {
    /// Plans a fresh demonstration from the scene as it is now.
    fn restart_demonstration(&self);

    /// What the demonstration commands now; `None` before a restart.
    fn demonstrate(&self) -> Option<RigCommand>;

    /// Whether the demonstration has nothing left to do.
    fn demonstration_done(&self) -> bool;
}

/// The scripted demonstrator of whichever rig it is asked on, as a control loop's operator
/// drives it (`teleop::supervisor::ScriptedOperator`).
pub struct RigDemonstrator(());

impl RigDemonstrator {
    /// A fresh demonstration on `rig`; `None` where the rig has no demonstrator.
    pub fn start(rig: &dyn LiveRig) -> Option<RigDemonstrator> {
        rig.scripted_demonstrator()?.restart_demonstration();
        Some(RigDemonstrator(()))
    }
}

impl<R: LiveRig + ?Sized> Demonstrator<Box<R>> for RigDemonstrator {
    fn act(&mut self, rig: &Box<R>) -> Option<RigCommand> {
        rig.scripted_demonstrator()?.demonstrate()
    }

    fn is_done(&self, rig: &Box<R>) -> bool {
        rig.scripted_demonstrator()
            .is_none_or(ScriptedDemonstrator::demonstration_done)
    }
}
