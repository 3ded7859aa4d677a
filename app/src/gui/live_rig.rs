//! The rig the window drives: the simulated rig now, hardware once drivers exist. The rig service
//! owns it on its own thread; nothing here runs on the GUI thread.

use anyhow::{Context as _, bail};
use rig::{CameraFrame, RigCommand, RigDescription, Robot};
use serde::{Deserialize, Serialize};

/// Size of the large scene view rendered next to the policy-sized cameras, pixels.
pub const SCENE_VIEW_SIZE: u32 = 288;

/// Which rig to open, as stored in the settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RigChoice {
    /// The built-in simulated rig on one task.
    Simulated {
        garment: String,
        preference: String,
        seed: u64,
    },
    /// Real arms and cameras described by a rig configuration file.
    Hardware { config: std::path::PathBuf },
}

impl Default for RigChoice {
    fn default() -> Self {
        RigChoice::Simulated {
            garment: "trousers".into(),
            preference: "pref_1".into(),
            seed: 0,
        }
    }
}

/// What the rig service needs from a rig, beyond [`Robot`].
pub trait LiveRig: Send {
    /// The arms and cameras.
    fn robot(&mut self) -> &mut dyn Robot;
    /// What this rig is.
    fn description(&self) -> &RigDescription;
    /// Lets `dt_s` seconds pass: physics on the simulated rig, nothing on hardware.
    fn advance(&mut self, dt_s: f64);
    /// One frame from every camera, stamped with the rig clock.
    fn capture(&mut self) -> anyhow::Result<Vec<CameraFrame>>;
    /// The large overview image (square RGB, [`SCENE_VIEW_SIZE`]), if the rig can make one
    /// apart from its cameras.
    fn scene_view(&mut self) -> Option<CameraFrame>;
    /// Where a point of the rig frame lands in the scene view, pixels from its top-left corner.
    fn project_to_scene(&self, point: [f64; 3]) -> Option<[f32; 2]>;
    /// The scripted demonstrator's proposal for this tick; `None` where there is none (hardware).
    fn scripted_command(&mut self) -> Option<RigCommand>;
    /// Named garment landmarks in the rig frame (simulated rigs; empty on hardware), for
    /// low-dimensional policies.
    fn landmarks(&self) -> Vec<(String, [f64; 3])>;
    /// Garment, preference and seed of the episode on the table, for labels and metadata.
    fn task(&self) -> TaskInfo;
    /// The simulator's score of the episode so far, in 0..1; `None` on hardware.
    fn score(&self) -> Option<f64>;
    /// Lays out a fresh garment for the next episode.
    fn reset(&mut self, seed: u64);
}

/// What is on the table.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInfo {
    pub garment: String,
    pub preference: String,
    /// A human-readable description of the preference, e.g. "legs first, then in half".
    pub preference_description: String,
    pub seed: Option<u64>,
    pub bimanual: bool,
}

/// Opens the chosen rig.
pub fn open(choice: &RigChoice) -> anyhow::Result<Box<dyn LiveRig>> {
    match choice {
        RigChoice::Simulated {
            garment,
            preference,
            seed,
        } => Ok(Box::new(SimulatedRig::new(garment, preference, *seed)?)),
        RigChoice::Hardware { config } => bail!(
            "cannot open the rig described by {}: this build has no Lite6 or UVC camera \
             driver yet. Choose \"Simulated rig\" in the connection panel.",
            config.display()
        ),
    }
}

/// A garment and its preferences as `(name, description)`, for the selectors.
pub type GarmentChoice = (String, Vec<(String, String)>);

/// The garments and preferences the simulator offers, for the selectors.
pub fn simulated_tasks() -> anyhow::Result<Vec<GarmentChoice>> {
    let assets = load_assets()?;
    Ok(assets
        .garments
        .iter()
        .map(|g| {
            let prefs = g
                .preferences
                .iter()
                .map(|p| (p.name.clone(), p.description.clone()))
                .collect();
            (g.name.clone(), prefs)
        })
        .collect())
}

fn load_assets() -> anyhow::Result<sim::TaskLibrary> {
    sim::TaskLibrary::load_default().context("loading the simulator's garments")
}

/// The simulated rig with its scripted expert.
struct SimulatedRig {
    task: sim::Task,
    rig: sim::SimRig,
    expert: sim::Expert,
    seed: u64,
    /// The scene view's camera, for drawing rig-frame points over it.
    scene_camera: sim::render::CameraModel,
}

impl SimulatedRig {
    fn new(garment: &str, preference: &str, seed: u64) -> anyhow::Result<Self> {
        let task = load_assets()?
            .task(garment, preference)
            .with_context(|| format!("choosing the simulated task {garment}/{preference}"))?;
        let rig = sim::SimRig::new(&task, seed, sim::SimOptions::default());
        let expert = sim::Expert::new(&task, seed);
        let table = sim::render::Table {
            half_size_m: sim::simrig::TABLE_HALF_SIZE,
            ..sim::render::Table::default()
        };
        let scene_camera =
            sim::render::CameraModel::birds_eye(&table, SCENE_VIEW_SIZE, SCENE_VIEW_SIZE)
                .context("setting up the scene view camera")?;
        Ok(SimulatedRig {
            task,
            rig,
            expert,
            seed,
            scene_camera,
        })
    }
}

impl LiveRig for SimulatedRig {
    fn robot(&mut self) -> &mut dyn Robot {
        &mut self.rig
    }

    fn description(&self) -> &RigDescription {
        Robot::description(&self.rig)
    }

    fn advance(&mut self, dt_s: f64) {
        self.rig.advance(dt_s);
    }

    fn capture(&mut self) -> anyhow::Result<Vec<CameraFrame>> {
        Ok(self.rig.render_all())
    }

    fn scene_view(&mut self) -> Option<CameraFrame> {
        let rgb = self
            .rig
            .render("birdseye", SCENE_VIEW_SIZE, SCENE_VIEW_SIZE)
            .ok()?;
        Some(CameraFrame::rgb(
            "scene",
            self.rig.time_ns(),
            SCENE_VIEW_SIZE,
            SCENE_VIEW_SIZE,
            rgb,
        ))
    }

    fn project_to_scene(&self, point: [f64; 3]) -> Option<[f32; 2]> {
        self.scene_camera.project(point.map(|v| v as f32))
    }

    fn scripted_command(&mut self) -> Option<RigCommand> {
        Some(self.expert.act(&self.rig))
    }

    fn landmarks(&self) -> Vec<(String, [f64; 3])> {
        self.rig.landmarks()
    }

    fn task(&self) -> TaskInfo {
        TaskInfo {
            garment: self.task.garment.name.clone(),
            preference: self.task.pref().name.clone(),
            preference_description: self.task.pref().description.clone(),
            seed: Some(self.seed),
            bimanual: self.task.garment.is_bimanual(),
        }
    }

    fn score(&self) -> Option<f64> {
        Some(self.rig.score().score)
    }

    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.rig = sim::SimRig::new(&self.task, seed, sim::SimOptions::default());
        self.expert = sim::Expert::new(&self.task, seed);
    }
}

/// The controller-to-robot calibration to drive `choice` with: one measured in the window,
/// else the `[calibration]` table of a hardware rig's configuration (as `crease teleop
/// calibrate` writes it), else the default that matches an operator at the table's front edge.
pub fn calibration(
    choice: &RigChoice,
    measured: Option<teleop::calibration::Calibration>,
) -> teleop::calibration::Calibration {
    match (measured, choice) {
        (Some(calibration), _) => calibration,
        (None, RigChoice::Hardware { config }) => {
            teleop::calibration::Calibration::load(config).unwrap_or_default()
        }
        (None, RigChoice::Simulated { .. }) => teleop::calibration::Calibration::default(),
    }
}
