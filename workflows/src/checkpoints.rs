//! The checkpoint index. The dataset's catalog is the one index of trained checkpoints and their
//! evaluations; `checkpoints.json` in a training run's output folder is written from it, for the
//! window's checkpoint list and for tools that read a folder without opening a dataset.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use policy::checkpoint;
use recorder::{Catalog, CheckpointEntry, CheckpointRow, EvaluationRecord, TrainingData};
use serde::{Deserialize, Serialize};

/// The file the catalog's checkpoints of one output folder are exported to.
pub const CHECKPOINT_INDEX: &str = "checkpoints.json";

/// One line of `checkpoints.json`: a catalog row of a checkpoint in that folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IndexEntry {
    /// Absolute path of the checkpoint folder.
    pub path: PathBuf,
    pub method: String,
    pub preference: Option<String>,
    pub step: usize,
    pub validation_loss: Option<f64>,
    pub validation_reward_margin: Option<f64>,
    /// The dataset whose catalog this came from.
    pub dataset: Option<String>,
    /// Episodes and takeover segments trained on.
    pub episodes: usize,
    /// The latest simulator evaluation of these weights (`crease eval`, or the window).
    #[serde(default)]
    pub evaluation: Option<EvaluationEntry>,
}

/// A checkpoint's score in the simulator.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluationEntry {
    pub task: String,
    pub runs: usize,
    pub score_mean: f64,
    pub score_std: f64,
    /// Inference number format; indexes written before it existed were f32.
    #[serde(default)]
    pub precision: policy::Precision,
}

/// The entries of `folder`'s checkpoint index; none if there is no index yet.
pub fn read_index(folder: &Path) -> Result<Vec<IndexEntry>> {
    let path = folder.join(CHECKPOINT_INDEX);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .with_context(|| format!("{}: not a checkpoint index", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// The checkpoints indexed in `folder` and in its immediate subfolders (one per training run,
/// as the window makes them), in path order.
pub fn read_indexes_under(folder: &Path) -> Result<Vec<IndexEntry>> {
    let mut entries = read_index(folder)?;
    if let Ok(children) = std::fs::read_dir(folder) {
        for child in children.flatten() {
            if child.path().join(CHECKPOINT_INDEX).is_file() {
                entries.extend(read_index(&child.path())?);
            }
        }
    }
    entries.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(entries)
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
/// that folder, atomically.
fn export_index(catalog: &Catalog, checkpoint: &Path) -> Result<()> {
    let Some(folder) = checkpoint.parent() else {
        return Ok(());
    };
    let dataset = catalog.path().parent().map(|d| d.display().to_string());
    let entries: Vec<IndexEntry> = catalog
        .checkpoints()?
        .into_iter()
        .filter(|row| Path::new(&row.checkpoint.path).parent() == Some(folder))
        .map(|row| index_entry(row, dataset.clone()))
        .collect();
    let staging = folder.join(format!(".{CHECKPOINT_INDEX}.tmp"));
    let written = serde_json::to_string_pretty(&entries)?;
    std::fs::write(&staging, written).with_context(|| format!("writing {}", staging.display()))?;
    std::fs::rename(&staging, folder.join(CHECKPOINT_INDEX))
        .with_context(|| format!("replacing {}", folder.join(CHECKPOINT_INDEX).display()))
}

/// A catalog row as an index line.
fn index_entry(row: CheckpointRow, dataset: Option<String>) -> IndexEntry {
    let checkpoint = row.checkpoint;
    IndexEntry {
        path: PathBuf::from(checkpoint.path),
        method: checkpoint.method,
        preference: checkpoint.preference,
        step: checkpoint.step.max(0) as usize,
        validation_loss: checkpoint.validation_loss,
        validation_reward_margin: checkpoint.validation_reward_margin,
        dataset,
        episodes: row.training_items.max(0) as usize,
        evaluation: row.evaluation.map(|e| EvaluationEntry {
            task: e.task,
            runs: e.runs.max(0) as usize,
            score_mean: e.score_mean,
            score_std: e.score_std,
            precision: policy::Precision::parse(&e.precision).unwrap_or_default(),
        }),
    }
}
