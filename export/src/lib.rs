//! Export of a crease dataset to LeRobotDataset v3, so that LeRobot's trainer (and ACT, pi0, its
//! diffusion policy, the Hugging Face Hub) reads crease's episodes without a script of its own.
//!
//! # What an export holds
//! ```text
//! OUT/meta/info.json                       codebase v3.0, fps, features, totals
//! OUT/meta/stats.json                      min, max, mean, std, count, q01..q99 per feature
//! OUT/meta/tasks.parquet                   task_index, task (the preference's description)
//! OUT/meta/episodes/chunk-000/file-000.parquet   one row per episode: lengths, file indices,
//!                                          video time ranges, crease's episode id and label
//! OUT/data/chunk-000/file-000.parquet      one row per frame, one row group per episode
//! OUT/videos/observation.images.CAM/chunk-000/file-000.mp4   H.264, frame k at k / fps
//! ```
//! Every episode is resampled at the export's frame rate with crease's own training reader
//! ([`recorder::EpisodeReader::training_steps`]): each frame holds the latest state and camera
//! image at or before its time and the command issued at or before it as its action, so the
//! exported data is what `crease train` sees.
//!
//! # Columns beyond LeRobot's defaults
//! - `intervention` (bool): a person, or in simulation the scripted expert, had control at that
//!   frame (LeRobot's DAgger flag; every frame of a demonstration, the takeovers of a rollout).
//! - `crease.label` (int64): the episode's label for the exported preference, 1 win, 0 lose,
//!   -1 none. Outside the `observation.` and `action` prefixes, so no policy takes it as input.
//! - `crease.losing` (bool): the frame is in the losing part of a lose-labelled episode: from
//!   its lose-from mark on (where the annotator said it went wrong), or every frame without one.
//! - `observation.environment_state`: the cloth landmarks, flattened, when every episode has them
//!   (the simulator's), the input of crease's low-dimensional preset.
//!
//! # An interrupted export
//! Everything is written into `OUT.crease-export-partial` next to `OUT` and renamed to `OUT` only
//! when complete, so a folder named `OUT` is always a whole export; a partial folder left by a
//! killed export is cleared by the next one.

mod columns;
mod frames;
mod info;
mod select;
mod stats;
mod tables;
mod video;

use std::path::{Path, PathBuf};
use std::str::FromStr;

use recorder::{Dataset, RecorderError};

pub use select::{LabelFilter, Selection};

/// What to export, and how.
#[derive(Debug, Clone)]
pub struct ExportRequest {
    /// The crease dataset folder.
    pub dataset: PathBuf,
    /// The LeRobot dataset folder to create; must not exist.
    pub out: PathBuf,
    pub selection: Selection,
    /// Frames per second of the export (LeRobot's `fps`; an integer there).
    pub fps: u32,
    /// Size of every exported image; `None` keeps the recorded size.
    pub image_size: Option<ImageSize>,
    /// Export the simulator's cloth landmarks (`observation.environment_state`) where every
    /// episode has them. Without them a LeRobot policy trains on what a real rig sees.
    pub landmarks: bool,
}

impl ExportRequest {
    /// Every episode of `dataset` into `out` at the policy's 10 fps, images and landmarks as
    /// recorded.
    pub fn new(dataset: &Path, out: &Path) -> ExportRequest {
        ExportRequest {
            dataset: dataset.to_path_buf(),
            out: out.to_path_buf(),
            selection: Selection::default(),
            fps: 10,
            image_size: None,
            landmarks: true,
        }
    }
}

/// An image size, written `WxH`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub cameras: Vec<String>,
    pub tasks: Vec<String>,
}

/// Everything that can stop an export, each naming what was wrong and where.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error("{path} already exists; export to a new folder, or remove it first")]
    Exists { path: PathBuf },
    #[error("nothing to export: {0}")]
    Empty(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("episode {id}: {detail}")]
    Episode { id: String, detail: String },
    #[error("{path}: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {detail}")]
    Video { path: PathBuf, detail: String },
    #[error("invalid {what}: {detail}")]
    Invalid { what: String, detail: String },
}

/// An export's result.
pub type Result<T, E = ExportError> = std::result::Result<T, E>;

/// Where a killed export of `out` left its work.
pub fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".crease-export-partial");
    out.with_file_name(name)
}

/// Exports the chosen episodes of a dataset as a LeRobotDataset v3 folder; `progress` is called
/// with (episodes done, episodes chosen) after each episode.
pub fn export_lerobot(
    request: &ExportRequest,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ExportSummary> {
    if request.out.exists() {
        return Err(ExportError::Exists {
            path: request.out.clone(),
        });
    }
    if request.fps == 0 {
        return Err(ExportError::Invalid {
            what: "frame rate".into(),
            detail: "0 frames per second".into(),
        });
    }
    let dataset = Dataset::open(&request.dataset)?;
    let chosen = select::choose(&dataset, &request.selection)?;
    let partial = partial_path(&request.out);
    if partial.exists() {
        // Only an export names a folder so: what is there is a killed export's, never data.
        std::fs::remove_dir_all(&partial).map_err(io_at(&partial))?;
    }
    let mut writer = tables::LeRobotWriter::new(&partial, request.fps, request.landmarks);
    for (done, episode) in chosen.iter().enumerate() {
        let reader = dataset.open_episode(&episode.row.id)?;
        let frames = frames::read(&reader, episode, request.fps, request.image_size)?;
        writer.append(episode, frames)?;
        progress(done + 1, chosen.len());
    }
    let summary = writer.finish()?;
    std::fs::rename(&partial, &request.out).map_err(io_at(&request.out))?;
    Ok(ExportSummary {
        out: request.out.clone(),
        ..summary
    })
}

impl FromStr for ImageSize {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let parse = |part: Option<&str>| part.and_then(|p| p.trim().parse::<u32>().ok());
        let mut parts = text.split(['x', 'X']);
        match (parse(parts.next()), parse(parts.next()), parts.next()) {
            (Some(width), Some(height), None) if width > 0 && height > 0 => {
                Ok(ImageSize { width, height })
            }
            _ => Err(format!("`{text}` is not a size: write WxH, e.g. 96x96")),
        }
    }
}

/// Wraps an I/O error with the path it happened at.
pub(crate) fn io_at(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests;
