//! Which rig a session opens, and opening it one way for the window, `crease teleop` and
//! `crease rollout`: the simulated rig on a task, or a rig file's arms and cameras with the task
//! the operator chose for them. The control loop drives the opened rig on its own thread.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use rig::task::TaskKey;
use serde::{Deserialize, Serialize};

use crate::hardware::HardwareRig;
use crate::live::{LiveRig, TaskInfo};
use crate::rig_file::RigFile;
use crate::simulated;
use crate::spec::RigSpec;

/// Which rig to open, as the window's settings store it.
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
    /// The rig a spec names; a simulated one with its first garment layout.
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

/// Opens the chosen rig, its garments from `assets` (default: the built-in ones or
/// `CREASE_ASSETS`).
pub fn open(choice: &RigChoice, assets: Option<&Path>) -> anyhow::Result<Box<dyn LiveRig>> {
    let library = sim::TaskLibrary::load(assets).context("loading the garments")?;
    match choice {
        RigChoice::Simulated {
            garment,
            preference,
            seed,
        } => Ok(Box::new(simulated::open(
            &library, garment, preference, *seed,
        )?)),
        RigChoice::Hardware { config, task } => {
            let file = RigFile::load(config)?;
            let chosen = library
                .task(&task.garment, &task.preference)
                .with_context(|| format!("choosing the task {task} for {}", config.display()))?;
            Ok(Box::new(HardwareRig::open(
                &file,
                TaskInfo::of(&chosen, None),
            )?))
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
