//! Import of LeRobotDataset v3 folders into crease datasets, so that episodes recorded with
//! LeRobot (a lab's own, or the Hub's) can be labelled and trained on in crease, and an export
//! followed by an import gives back the same episodes and labels.
//!
//! # What an import reads
//! - `meta/info.json`: the version (v3.x), the frame rate and the features;
//! - `meta/episodes/*/*.parquet`: each episode's length, task, data rows and video time ranges,
//!   and, in a crease export, its `crease/` columns (id, task key, source, operator, start time,
//!   label, lose-from mark);
//! - `data/*/*.parquet`: state, action, landmarks and who had control, frame by frame;
//! - `videos/<key>/*/*.mp4`: demuxed with `re_mp4`; H.264 decoded with OpenH264, AV1 (LeRobot's
//!   default encoder) with rav1d. HEVC is refused with what to do instead.
//!
//! # What an import writes
//! One MCAP episode per LeRobot episode through crease's own [`recorder::EpisodeWriter`]: frame k
//! at k / fps with each camera's image, the state, the action as the command and, where the
//! dataset says who had control, the control source, whose runs of operator control in a rollout
//! become takeover segments. Labels go into the catalog. An episode whose id is already in the
//! dataset is skipped (an episode without a crease id gets one from the folder it comes from and
//! its index), so an interrupted import run again finishes the rest.
//!
//! # A dataset whose keys are not crease's
//! A [`Mapping`] (a small TOML file) names which features are the cameras, the state, the action,
//! the landmarks and the intervention flag; a key the dataset does not have is refused with the
//! list of the keys it has.
//!
//! # Another robot
//! A state and action not named as crease's arms are another robot's: imported as its own
//! numbers ([`recorder::ForeignRobot`]), for labelling and training, never for driving.

mod episodes;
mod info;
mod mapping;
mod tables;
mod video;

use std::path::{Path, PathBuf};

use recorder::{Dataset, RecorderError};
use rig::task::TaskKey;

pub use mapping::Mapping;

/// What to import, and how.
#[derive(Debug, Clone)]
pub struct ImportRequest {
    /// The LeRobot dataset folder (the one holding `meta/info.json`).
    pub source: PathBuf,
    /// The crease dataset folder, created when missing.
    pub dataset: PathBuf,
    /// Which features are which; `None`: crease's own names.
    pub mapping: Option<PathBuf>,
    /// The task of episodes without a `crease/task` column (those not exported by crease).
    pub task: Option<TaskKey>,
}

/// What an import did.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportSummary {
    /// Ids of the episodes written, in the source's episode order.
    pub imported: Vec<String>,
    /// Ids already in the dataset, left as they were.
    pub skipped: Vec<String>,
    pub frames: usize,
    /// Labels written into the catalog.
    pub labels: usize,
    pub cameras: Vec<String>,
}

/// Everything that can stop an import, each naming what was wrong and where.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// The folder is not what a LeRobotDataset v3 holds.
    #[error("{path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
    #[error("{path}: {detail}")]
    Video { path: PathBuf, detail: String },
    /// The mapping names something the dataset does not have, or cannot be read.
    #[error("mapping: {0}")]
    Mapping(String),
}

/// An import's result.
pub type Result<T, E = ImportError> = std::result::Result<T, E>;

/// Imports every episode of a LeRobotDataset v3 folder into a crease dataset; `progress` is
/// called with (episodes done, episodes in the source) after each episode.
pub fn import_lerobot(
    request: &ImportRequest,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ImportSummary> {
    let info = info::DatasetInfo::read(&request.source)?;
    let mapping = match &request.mapping {
        Some(path) => Mapping::read(path)?,
        None => Mapping::default(),
    };
    let layout = mapping.resolve(&info)?;
    let entries = tables::read_episodes(&request.source, &layout)?;
    let mut dataset = Dataset::create_or_open(&request.dataset)?;
    let mut data = tables::DataFiles::new(&request.source, &layout);
    let mut videos = video::VideoFiles::new(&request.source, info.fps);
    let provenance = episodes::Provenance::of(&request.source, &info)?;
    let mut summary = ImportSummary {
        imported: Vec::new(),
        skipped: Vec::new(),
        frames: 0,
        labels: 0,
        cameras: layout.cameras.iter().map(|c| c.name.clone()).collect(),
    };
    for (done, entry) in entries.iter().enumerate() {
        let source = episodes::SourceEpisode::of(entry, request.task.as_ref(), &provenance)?;
        if dataset.catalog().episode(&source.id).is_ok() {
            summary.skipped.push(source.id.clone());
        } else {
            let rows = data.episode(entry)?;
            let images = (layout.cameras.iter())
                .map(|camera| videos.frames(&camera.key, entry, rows.len()))
                .collect::<Result<Vec<_>>>()?;
            let written = episodes::write(&mut dataset, &source, &layout, &rows, images, &info)?;
            summary.frames += rows.len();
            summary.labels += written.labels;
            summary.imported.push(written.id);
        }
        progress(done + 1, entries.len());
    }
    Ok(summary)
}

/// Wraps an I/O error with the path it happened at.
pub(crate) fn io_at(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
    move |source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// An [`ImportError::Invalid`] at `path`.
pub(crate) fn invalid(path: &Path, detail: impl Into<String>) -> ImportError {
    ImportError::Invalid {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

#[cfg(test)]
mod tests;
