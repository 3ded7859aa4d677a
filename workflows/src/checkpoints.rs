//! The checkpoint index. The dataset's catalog is the one index of trained checkpoints and their
//! evaluations (one record, [`CheckpointRow`]; the checkpoint folder's own `config.json` keeps
//! how its weights were trained, for a folder copied away from its dataset). The window lists
//! the catalog's rows; `checkpoints.json` in a training run's output folder is an export of
//! them, for tools that read a folder without opening a dataset.

use std::path::Path;

use anyhow::{Context, Result};
use policy::checkpoint;
use recorder::{Catalog, CheckpointEntry, CheckpointRow, EvaluationRecord, TrainingData};

/// The file the catalog's checkpoints of one output folder are exported to.
pub const CHECKPOINT_INDEX: &str = "checkpoints.json";

/// The checkpoints `catalog` lists whose folders lie under `folder` and are on disk, in path
/// order: what the window offers to roll out or deploy.
pub fn listed_under(catalog: &Catalog, folder: &Path) -> Result<Vec<CheckpointRow>> {
    let Ok(folder) = std::fs::canonicalize(folder) else {
        return Ok(Vec::new());
    };
    let mut rows: Vec<CheckpointRow> = catalog
        .checkpoints()
        .with_context(|| format!("listing the checkpoints of {}", catalog.path().display()))?
        .into_iter()
        .filter(|row| {
            let path = Path::new(&row.checkpoint.path);
            path.starts_with(&folder) && path.is_dir()
        })
        .collect();
    rows.sort_by(|a, b| a.checkpoint.path.cmp(&b.checkpoint.path));
    Ok(rows)
}

/// Records checkpoint `dir` in `catalog` with the data it learnt from and held out (new
/// weights: no evaluation yet), then rewrites the index of `dir`'s folder from the catalog.
pub fn register(
    catalog: &Catalog,
    dir: &Path,
    garment: Option<&str>,
    data: &[TrainingData],
) -> Result<()> {
    let info = checkpoint::read_info(dir)?;
    let path =
        std::fs::canonicalize(dir).with_context(|| format!("resolving {}", dir.display()))?;
    let training = &info.training;
    let entry = CheckpointEntry {
        path: path.display().to_string(),
        method: training.method.name().into(),
        garment: garment.map(str::to_string),
        preference: training.preference.clone(),
        preset: info.policy.preset.clone(),
        step: training.step as i64,
        validation_loss: training.validation_loss,
        validation_reward_margin: training.validation_reward_margin,
        robot: info.policy.robot.clone(),
        network_evaluations: Some(info.policy.diffusion.network_evaluations() as i64),
        loser_guidance: info.policy.diffusion.loser_guidance,
    };
    catalog
        .register_checkpoint(&entry, data)
        .with_context(|| format!("registering {} in the catalog", path.display()))?;
    export_index(catalog, &path)
}

/// Keeps `evaluation` of `checkpoint` in the catalog of the dataset it was trained on, and in
/// the index written from it. Returns `false`, keeping nothing, when that dataset is gone or
/// its catalog does not list the checkpoint (trained before checkpoints were catalogued).
pub fn record_evaluation(checkpoint: &Path, evaluation: &EvaluationRecord) -> Result<bool> {
    let dir = std::fs::canonicalize(checkpoint)
        .with_context(|| format!("resolving {}", checkpoint.display()))?;
    let info = checkpoint::read_info(&dir)?;
    let Some(file) = (info.training.dataset.as_ref())
        .map(|d| Path::new(d).join(recorder::dataset::CATALOG_FILE))
        .filter(|f| f.is_file())
    else {
        return Ok(false);
    };
    let catalog =
        Catalog::open(&file).with_context(|| format!("opening the catalog {}", file.display()))?;
    match catalog.record_evaluation(&dir.display().to_string(), evaluation) {
        Ok(()) => {}
        Err(recorder::RecorderError::UnknownCheckpoint { .. }) => return Ok(false),
        Err(e) => {
            return Err(e)
                .with_context(|| format!("recording the evaluation in {}", file.display()));
        }
    }
    export_index(&catalog, &dir)?;
    Ok(true)
}

/// Rewrites `checkpoints.json` of the folder holding `checkpoint` from the catalog's rows of
/// that folder (as `crease dataset checkpoints --json` lists them), atomically.
fn export_index(catalog: &Catalog, checkpoint: &Path) -> Result<()> {
    let Some(folder) = checkpoint.parent() else {
        return Ok(());
    };
    let rows: Vec<CheckpointRow> = catalog
        .checkpoints()?
        .into_iter()
        .filter(|row| Path::new(&row.checkpoint.path).parent() == Some(folder))
        .collect();
    let staging = folder.join(format!(".{CHECKPOINT_INDEX}.tmp"));
    let written = serde_json::to_string_pretty(&rows)?;
    std::fs::write(&staging, written).with_context(|| format!("writing {}", staging.display()))?;
    std::fs::rename(&staging, folder.join(CHECKPOINT_INDEX))
        .with_context(|| format!("replacing {}", folder.join(CHECKPOINT_INDEX).display()))
}
