//! Everything that can go wrong in the recorder, each naming the file or item concerned.

use std::path::PathBuf;

/// A recorder, catalog or reader error.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("episode file {path}: {detail}")]
    Mcap { path: PathBuf, detail: String },
    #[error(
        "episode file {path} is truncated or corrupt ({detail}); run `crease dataset recover` on its dataset to salvage it"
    )]
    Unfinished { path: PathBuf, detail: String },
    #[error("episode file {path} is missing")]
    MissingFile { path: PathBuf },
    #[error(
        "the recording to {path} stopped: {reason}; everything up to the last flushed chunk is kept"
    )]
    RecordingStopped { path: PathBuf, reason: String },
    #[error("camera {camera:?} is not in the rig description of episode {path}")]
    UnknownCamera { camera: String, path: PathBuf },
    #[error("catalog {path}: {source}")]
    Sql {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error(
        "catalog {path} has schema version {found}, newer than this crease understands ({supported}); upgrade crease"
    )]
    CatalogTooNew {
        path: PathBuf,
        found: i64,
        supported: i64,
    },
    #[error("catalog {path}: {detail}; nothing was changed")]
    CatalogBroken { path: PathBuf, detail: String },
    #[error("{path} is not a crease dataset: it has no catalog.sqlite")]
    NotADataset { path: PathBuf },
    #[error("no episode {id:?} in the catalog {path}")]
    UnknownEpisode { id: String, path: PathBuf },
    #[error("unknown preference {name:?} for garment {garment:?} (known: {known})")]
    UnknownPreference {
        name: String,
        garment: String,
        known: String,
    },
    #[error("episode {id:?} has no label for {preference:?} to retract")]
    NoLabel { id: String, preference: String },
    #[error("episode {path}: {detail}")]
    Decode { path: PathBuf, detail: String },
    #[error("invalid {what}: {detail}")]
    Invalid { what: String, detail: String },
    #[error("no checkpoint {path:?} in the catalog {catalog}")]
    UnknownCheckpoint { path: String, catalog: PathBuf },
}

/// Shorthand for recorder results.
pub type Result<T, E = RecorderError> = std::result::Result<T, E>;

/// Attaches a path to an I/O error.
pub(crate) fn io_at(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> RecorderError {
    let path = path.into();
    move |source| RecorderError::Io { path, source }
}

/// Attaches a path to an MCAP error.
pub(crate) fn mcap_at(path: impl Into<PathBuf>) -> impl FnOnce(mcap::McapError) -> RecorderError {
    let path = path.into();
    move |error| RecorderError::Mcap {
        path,
        detail: error.to_string(),
    }
}
