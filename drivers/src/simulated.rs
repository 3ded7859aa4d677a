//! The simulated rig as a live session drives it: the garment on its table, a scene view, the
//! episode's score and the task's scripted expert, all of the simulator's own.

use std::sync::OnceLock;

use anyhow::Context as _;

use rig::{CameraFrame, RigCommand};
use sim::driver::SimDriver;

use crate::live::{EpisodeScore, LiveRig, SceneView, ScriptedDemonstrator, TaskInfo};

/// Size of the large scene view rendered next to the policy-sized cameras, pixels.
pub const SCENE_VIEW_SIZE: u32 = 288;

/// Opens the simulated rig on one task of `library`.
pub fn open(
    library: &sim::TaskLibrary,
    garment: &str,
    preference: &str,
    seed: u64,
) -> anyhow::Result<SimDriver> {
    let task = library
        .task(garment, preference)
        .with_context(|| format!("choosing the simulated task {garment}/{preference}"))?;
    Ok(SimDriver::new(sim::SimRig::new(
        &task,
        seed,
        sim::SimOptions::default(),
    )))
}

impl LiveRig for SimDriver {
    fn task(&self) -> TaskInfo {
        let sim = self.sim();
        TaskInfo::of(sim.task(), Some(sim.seed()))
    }

    fn reset(&mut self, seed: u64) {
        let sim = self.sim();
        let rig = sim::SimRig::new(sim.task(), seed, *sim.options());
        *self = SimDriver::new(rig);
    }

    fn scene_view(&self) -> Option<&dyn SceneView> {
        Some(self)
    }

    fn episode_score(&self) -> Option<&dyn EpisodeScore> {
        Some(self)
    }

    fn scripted_demonstrator(&self) -> Option<&dyn ScriptedDemonstrator> {
        Some(self)
    }

    fn advances_fixed_periods(&self) -> bool {
        true
    }
}

impl SceneView for SimDriver {
    fn render_scene(&self) -> Option<CameraFrame> {
        let sim = self.sim();
        let rgb = sim
            .render("birdseye", SCENE_VIEW_SIZE, SCENE_VIEW_SIZE)
            .ok()?;
        Some(CameraFrame::rgb(
            "scene",
            sim.time_ns(),
            SCENE_VIEW_SIZE,
            SCENE_VIEW_SIZE,
            rgb,
        ))
    }

    fn project_to_scene(&self, point: [f64; 3]) -> Option<[f32; 2]> {
        scene_camera().project(point.map(|v| v as f32))
    }
}

impl EpisodeScore for SimDriver {
    fn score(&self) -> f64 {
        self.sim().score().score
    }

    fn end(&self) -> Option<(sim::EndReason, String)> {
        let report = self.sim().score();
        let detail = report.end_detail.clone().unwrap_or_default();
        report.end.map(|reason| (reason, detail))
    }
}

impl ScriptedDemonstrator for SimDriver {
    fn restart_demonstration(&self) {
        self.restart_expert();
    }

    fn demonstrate(&self) -> Option<RigCommand> {
        self.expert_command()
    }

    fn demonstration_done(&self) -> bool {
        self.expert_done()
    }
}

/// The scene view's camera, for rendering it and drawing rig-frame points over it.
fn scene_camera() -> &'static sim::render::CameraModel {
    static CAMERA: OnceLock<sim::render::CameraModel> = OnceLock::new();
    CAMERA.get_or_init(|| {
        let table = sim::render::Table {
            half_size_m: sim::simrig::TABLE_HALF_SIZE,
            ..sim::render::Table::default()
        };
        sim::render::CameraModel::birds_eye(&table, SCENE_VIEW_SIZE, SCENE_VIEW_SIZE)
            .expect("the scene view's size is valid")
    })
}
