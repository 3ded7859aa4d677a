//! Every live or recorded episode's metadata, built one way (the window, `crease teleop`,
//! `crease rollout`, expert recordings and simulated rollouts): what is on the table, who drove,
//! on which rig, with which headset calibration. The episode's preference is registered in the
//! catalog on the way, so an annotator can label the episode whoever recorded it.

use anyhow::{Context as _, Result};
use drivers::TaskInfo;
use recorder::{Catalog, EpisodeMeta, EpisodeSource, Preference};
use rig::RigDescription;
use rig::task::TaskKey;
use teleop::calibration::Calibration;

/// Who records an episode of what, on which rig.
#[derive(Debug, Clone)]
pub struct EpisodeOrigin<'a> {
    pub task: &'a TaskInfo,
    /// Who drove (`expert`, `policy`, `headset`, the operator's name).
    pub operator: &'a str,
    pub source: EpisodeSource,
    pub rig: RigDescription,
    /// The controller-to-robot mapping a headset drove with, if one did.
    pub calibration: Option<&'a Calibration>,
}

impl EpisodeOrigin<'_> {
    /// The episode's metadata, starting now, with its preference registered in `catalog`.
    pub fn meta(&self, catalog: &Catalog) -> Result<EpisodeMeta> {
        let task = self.task;
        catalog
            .upsert_preference(&Preference {
                garment: task.garment.clone(),
                name: task.preference.clone(),
                description: task.preference_description.clone(),
            })
            .context("registering the episode's preference in the catalog")?;
        let mut meta = EpisodeMeta::new(
            TaskKey::new(&task.garment, &task.preference),
            self.operator,
            self.source,
            self.rig.clone(),
        );
        meta.preference = Some(task.preference.clone());
        meta.seed = task.seed;
        if let Some(calibration) = self.calibration {
            meta.calibration = serde_json::json!({ "teleop": calibration });
        }
        Ok(meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_metadata_names_the_task_and_the_catalog_learns_its_preference() {
        let dir = tempfile::tempdir().unwrap();
        let dataset = recorder::Dataset::create_or_open(dir.path()).unwrap();
        let library = sim::TaskLibrary::load_default().unwrap();
        let chosen = library.task("tshirt", "pref_2").unwrap();
        let task = TaskInfo::of(&chosen, Some(7));
        let calibration = Calibration::default();
        let origin = EpisodeOrigin {
            task: &task,
            operator: "headset",
            source: EpisodeSource::Demonstration,
            rig: sim::SimRig::describe(&chosen, Default::default()),
            calibration: Some(&calibration),
        };
        let meta = origin.meta(dataset.catalog()).unwrap();
        assert_eq!(meta.task, "tshirt/pref_2");
        assert_eq!(meta.preference.as_deref(), Some("pref_2"));
        assert_eq!((meta.seed, meta.operator.as_str()), (Some(7), "headset"));
        assert!(meta.calibration.get("teleop").is_some());
        let known = dataset.catalog().preferences("tshirt").unwrap();
        assert_eq!(known.len(), 1);
        assert_eq!(known[0].description, task.preference_description);
    }
}
