//! The rig a session drives, opened one way for the window, `crease teleop` and `crease rollout`:
//! the simulated rig on a task, or a rig file's Lite6 arms and cameras with the task the
//! operator chose for them. The control loop drives it on its own thread; nothing here runs on
//! the GUI thread.

use anyhow::Context as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use cameras::V4l2Camera;
use lite6::{ArmPair, Lite6RigFile};
use rig::Camera as _;
use rig::task::TaskKey;
use rig::{
    CameraFrame, DeviceStatus, EStopLine, Rig, RigDescription, RigError, RigFault, RigState, Robot,
    SafeCommand,
};
use serde::{Deserialize, Serialize};
use sim::driver::SimDriver;

use crate::rig_spec::RigSpec;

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
    /// Real arms and cameras described by a rig file, and the garment and preference being
    /// demonstrated on them (a real rig has no task of its own).
    Hardware {
        config: PathBuf,
        #[serde(default = "default_task")]
        task: TaskKey,
    },
}

fn default_task() -> TaskKey {
    TaskKey::new("trousers", "pref_1")
}

impl RigChoice {
    /// The garment and preference on the table.
    pub fn task(&self) -> TaskKey {
        match self {
            RigChoice::Simulated {
                garment,
                preference,
                ..
            } => TaskKey::new(garment, preference),
            RigChoice::Hardware { task, .. } => task.clone(),
        }
    }

    /// The same rig on another task.
    pub fn with_task(&self, task: TaskKey) -> RigChoice {
        match self {
            RigChoice::Simulated { seed, .. } => RigChoice::Simulated {
                garment: task.garment,
                preference: task.preference,
                seed: *seed,
            },
            RigChoice::Hardware { config, .. } => RigChoice::Hardware {
                config: config.clone(),
                task,
            },
        }
    }
}

impl From<RigSpec> for RigChoice {
    /// The rig `--rig` names; a simulated one with its first garment layout.
    fn from(spec: RigSpec) -> Self {
        match spec {
            RigSpec::Simulated(task) => RigChoice::Simulated {
                garment: task.garment,
                preference: task.preference,
                seed: 0,
            },
            RigSpec::File(config) => RigChoice::Hardware {
                config,
                task: default_task(),
            },
        }
    }
}

impl Default for RigChoice {
    fn default() -> Self {
        RigChoice::Simulated {
            garment: default_task().garment,
            preference: default_task().preference,
            seed: 0,
        }
    }
}

/// What the window shows of a rig beyond what the control loop drives ([`Rig`]): the scene view,
/// the simulator's task and score. Hardware answers with nothing for the simulator's parts.
pub trait LiveRig: Rig {
    /// The large overview image (square RGB, [`SCENE_VIEW_SIZE`]), if the rig can make one
    /// apart from its cameras.
    fn scene_view(&mut self) -> Option<CameraFrame>;
    /// Where a point of the rig frame lands in the scene view, pixels from its top-left corner.
    fn project_to_scene(&self, point: [f64; 3]) -> Option<[f32; 2]>;
    /// The simulated rig, for its scripted expert; `None` on hardware.
    fn sim(&self) -> Option<&SimDriver>;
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

impl TaskInfo {
    /// A garment and preference of the library, laid out with `seed` (none on a real rig).
    fn of(task: &sim::Task, seed: Option<u64>) -> TaskInfo {
        TaskInfo {
            garment: task.garment.name.clone(),
            preference: task.pref().name.clone(),
            preference_description: task.pref().description.clone(),
            seed,
            bimanual: task.garment.is_bimanual(),
        }
    }
}

/// Opens the chosen rig, its garments from `assets` (default: the built-in ones or
/// `CREASE_ASSETS`).
pub fn open(choice: &RigChoice, assets: Option<&Path>) -> anyhow::Result<Box<dyn LiveRig>> {
    let library = sim::TaskLibrary::load(assets).context("loading the garments")?;
    match choice {
        RigChoice::Simulated {
            garment,
            preference,
            seed,
        } => Ok(Box::new(open_simulated(
            &library, garment, preference, *seed,
        )?)),
        RigChoice::Hardware { config, task } => {
            Ok(Box::new(HardwareRig::open(config, &library, task)?))
        }
    }
}

/// A garment and its preferences as `(name, description)`, for the selectors.
pub type GarmentChoice = (String, Vec<(String, String)>);

/// The garments and preferences the simulator offers, for the selectors.
pub fn simulated_tasks() -> anyhow::Result<Vec<GarmentChoice>> {
    let assets = sim::TaskLibrary::load_default().context("loading the garments")?;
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

/// Opens the simulated rig on one task.
fn open_simulated(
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

/// A rig file's Lite6 arms and cameras, with the task the operator chose for them.
pub struct HardwareRig {
    arms: ArmPair,
    cameras: Vec<V4l2Camera>,
    /// The newest frame handed on from each camera, so none is handed on twice.
    last_frame_ns: Vec<Option<u64>>,
    description: RigDescription,
    task: TaskInfo,
}

impl HardwareRig {
    /// Validates the rig file and the task, runs both arms' start-up sequences and starts the
    /// cameras, their frames on the arms' clock.
    pub fn open(
        config: &Path,
        library: &sim::TaskLibrary,
        task: &TaskKey,
    ) -> anyhow::Result<HardwareRig> {
        let file = Lite6RigFile::load(config)?;
        let camera_configs = cameras::config::parse(config, &file.cameras)?;
        let chosen = library
            .task(&task.garment, &task.preference)
            .with_context(|| format!("choosing the task {task} for {}", config.display()))?;
        let task = TaskInfo::of(&chosen, None);
        let arms = ArmPair::open(&file)
            .with_context(|| format!("{}: starting the arms", config.display()))?;
        let cameras = camera_configs
            .iter()
            .map(|camera| camera.open(arms.epoch()))
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("{}: starting the cameras", config.display()))?;
        let description = RigDescription {
            cameras: cameras.iter().map(|c| c.description().clone()).collect(),
            ..file.description.clone()
        };
        Ok(HardwareRig {
            last_frame_ns: vec![None; cameras.len()],
            arms,
            cameras,
            description,
            task,
        })
    }
}

impl Robot for HardwareRig {
    fn description(&self) -> &RigDescription {
        &self.description
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        self.arms.read_state()
    }

    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        self.arms.send(command)
    }
}

impl Rig for HardwareRig {
    fn advance(&mut self, dt_s: f64) {
        self.arms.advance(dt_s)
    }

    /// Each camera's newest frame if it is new; a camera's fault is in [`Rig::faults`].
    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        let mut frames = Vec::new();
        for (camera, last) in self.cameras.iter_mut().zip(&mut self.last_frame_ns) {
            if let Ok(frame) = camera.capture()
                && last.is_none_or(|ns| frame.capture_ns > ns)
            {
                *last = Some(frame.capture_ns);
                frames.push(frame);
            }
        }
        Ok(frames)
    }

    fn faults(&self) -> Vec<RigFault> {
        let cameras = self
            .cameras
            .iter()
            .filter_map(|c| c.fault().map(RigFault::from));
        self.arms.faults().into_iter().chain(cameras).collect()
    }

    fn devices(&self) -> Vec<DeviceStatus> {
        let cameras = self.cameras.iter().map(V4l2Camera::status);
        self.arms.devices().into_iter().chain(cameras).collect()
    }

    fn emergency_stop(&mut self) {
        self.arms.emergency_stop()
    }

    fn estop_line(&self) -> Option<EStopLine> {
        self.arms.estop_line()
    }

    /// The arms' start-up sequences; a camera clears itself when its frames come back.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        self.arms.clear_faults()
    }
}

impl LiveRig for HardwareRig {
    fn scene_view(&mut self) -> Option<CameraFrame> {
        None
    }

    fn project_to_scene(&self, _point: [f64; 3]) -> Option<[f32; 2]> {
        None
    }

    fn sim(&self) -> Option<&SimDriver> {
        None
    }

    fn task(&self) -> TaskInfo {
        self.task.clone()
    }

    fn score(&self) -> Option<f64> {
        None
    }

    /// The operator lays out the next garment by hand.
    fn reset(&mut self, _seed: u64) {}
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

impl LiveRig for SimDriver {
    fn scene_view(&mut self) -> Option<CameraFrame> {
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

    fn sim(&self) -> Option<&SimDriver> {
        Some(self)
    }

    fn task(&self) -> TaskInfo {
        let sim = SimDriver::sim(self);
        TaskInfo::of(sim.task(), Some(sim.seed()))
    }

    fn score(&self) -> Option<f64> {
        Some(SimDriver::sim(self).score().score)
    }

    fn reset(&mut self, seed: u64) {
        let sim = SimDriver::sim(self);
        let rig = sim::SimRig::new(sim.task(), seed, *sim.options());
        *self = SimDriver::new(rig);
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
        (None, RigChoice::Hardware { config, .. }) => {
            teleop::calibration::Calibration::load(config).unwrap_or_default()
        }
        (None, RigChoice::Simulated { .. }) => teleop::calibration::Calibration::default(),
    }
}
