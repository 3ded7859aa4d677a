//! A dataset directory: `DIR/catalog.sqlite` and `DIR/episodes/<id>.mcap`. Opening one recovers
//! the episodes a crash left unfinished.

use std::fs::{File, TryLockError};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::catalog::{Catalog, EpisodeRow, EpisodeStatus};
use crate::episode::{EpisodeMeta, EpisodeSummary, EpisodeWriter, WriterOptions};
use crate::error::{RecorderError, Result, io_at};
use crate::reader::EpisodeReader;
use crate::recover::{FileCondition, recover_file};

/// The catalog's file name in a dataset directory.
pub const CATALOG_FILE: &str = "catalog.sqlite";
/// The folder of episode files in a dataset directory.
pub const EPISODES_DIR: &str = "episodes";

/// An open dataset.
pub struct Dataset {
    root: PathBuf,
    catalog: Catalog,
    recovered: Vec<RecoveryReport>,
}

/// What recovery did with one episode.
#[derive(Debug, Clone, Serialize)]
pub struct RecoveryReport {
    pub id: String,
    pub file: PathBuf,
    #[serde(flatten)]
    pub action: RecoveryAction,
}

/// The outcome of checking one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "action")]
pub enum RecoveryAction {
    /// The file was complete; the catalog now says so.
    Complete { duration_s: f64 },
    /// Salvaged up to its last complete chunk.
    Recovered {
        duration_s: f64,
        messages: u64,
        original_bytes: u64,
        salvaged_bytes: u64,
    },
    /// Nothing could be read; the file and the row are kept, the row marked corrupt.
    Corrupt { reason: String },
    /// Another process is still recording it.
    StillRecording,
}

impl Dataset {
    /// Opens the dataset at `dir`, creating it if it does not exist yet, and recovers unfinished
    /// episodes.
    pub fn create_or_open(dir: impl AsRef<Path>) -> Result<Self> {
        let root = dir.as_ref().to_path_buf();
        let episodes = root.join(EPISODES_DIR);
        std::fs::create_dir_all(&episodes).map_err(io_at(&episodes))?;
        Self::open_at(root)
    }

    /// Opens an existing dataset and recovers unfinished episodes.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let root = dir.as_ref().to_path_buf();
        if !root.join(CATALOG_FILE).is_file() {
            return Err(RecorderError::NotADataset { path: root });
        }
        Self::open_at(root)
    }

    fn open_at(root: PathBuf) -> Result<Self> {
        let catalog = Catalog::open(root.join(CATALOG_FILE))?;
        let mut dataset = Dataset {
            root,
            catalog,
            recovered: Vec::new(),
        };
        // Unfinished: still `recording` (a killed recorder, unless it is alive), or a finished
        // episode whose file no longer ends like an MCAP file (cheap: its last 8 bytes).
        let rows = dataset.catalog.episodes()?;
        let unfinished = rows
            .into_iter()
            .filter(|row| match row.status {
                EpisodeStatus::Recording => true,
                EpisodeStatus::Complete | EpisodeStatus::Recovered => {
                    !ends_with_magic(&dataset.episode_path(row))
                }
                EpisodeStatus::Corrupt | EpisodeStatus::Discarded => false,
            })
            .collect();
        dataset.recovered = dataset.recover_rows(unfinished)?;
        Ok(dataset)
    }

    /// The dataset directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The catalog.
    pub fn catalog(&self) -> &Catalog {
        &self.catalog
    }

    /// What opening the dataset recovered.
    pub fn recovered_on_open(&self) -> &[RecoveryReport] {
        &self.recovered
    }

    /// The absolute path of an episode's file.
    pub fn episode_path(&self, row: &EpisodeRow) -> PathBuf {
        self.root.join(&row.file)
    }

    /// Opens an episode for reading, by id.
    pub fn open_episode(&self, id: &str) -> Result<EpisodeReader> {
        EpisodeReader::open(self.episode_path(&self.catalog.episode(id)?))
    }

    /// Registers a new episode in the catalog and starts writing its file.
    pub fn begin_episode(
        &self,
        meta: EpisodeMeta,
        options: WriterOptions,
    ) -> Result<EpisodeWriter> {
        let file = format!("{EPISODES_DIR}/{}.mcap", meta.id);
        self.catalog.insert_recording(&meta, &file)?;
        EpisodeWriter::create(self.root.join(&file), meta, options)
    }

    /// Finishes an episode and marks it complete. When the recording had stopped on a write
    /// error, what was written is salvaged, the episode marked recovered, and the error returned.
    pub fn finish_episode(&mut self, writer: EpisodeWriter) -> Result<EpisodeSummary> {
        let id = writer.meta().id.0.clone();
        match writer.finish() {
            Ok(summary) => {
                self.catalog.mark_finished(
                    &id,
                    EpisodeStatus::Complete,
                    summary.duration_s(),
                    &summary.takeovers,
                    None,
                )?;
                if let Some(score) = summary.score {
                    self.catalog.set_score(&id, score)?;
                }
                Ok(summary)
            }
            Err(error) => {
                let row = self.catalog.episode(&id)?;
                self.recover_row(&row)?;
                Err(error)
            }
        }
    }

    /// Checks every episode's file, salvages unfinished ones, marks unreadable or missing ones
    /// corrupt (never deleting anything), and restores corrupt ones whose file reads again.
    /// Returns what opening the dataset recovered followed by what this check found.
    pub fn recover_all(&mut self) -> Result<Vec<RecoveryReport>> {
        let rows = self.catalog.episodes()?;
        let mut reports = self.recovered.clone();
        for row in rows {
            if self.recovered.iter().any(|r| r.id == row.id) {
                continue;
            }
            let path = self.episode_path(&row);
            if row.status == EpisodeStatus::Discarded {
                continue; // deleted on purpose: nothing to salvage
            }
            let readable = row.status != EpisodeStatus::Corrupt
                && row.status != EpisodeStatus::Recording
                && EpisodeReader::open(&path).is_ok();
            if !readable {
                reports.extend(self.recover_row(&row)?);
            }
        }
        Ok(reports)
    }

    fn recover_rows(&mut self, rows: Vec<EpisodeRow>) -> Result<Vec<RecoveryReport>> {
        let mut reports = Vec::new();
        for row in rows {
            reports.extend(self.recover_row(&row)?);
        }
        Ok(reports)
    }

    /// Recovers one episode; `None` when there was nothing to report.
    fn recover_row(&mut self, row: &EpisodeRow) -> Result<Option<RecoveryReport>> {
        let path = self.episode_path(row);
        let report = |action| {
            Some(RecoveryReport {
                id: row.id.clone(),
                file: path.clone(),
                action,
            })
        };
        let lock = match File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let reason = RecorderError::MissingFile { path: path.clone() }.to_string();
                self.catalog.mark_corrupt(&row.id, &reason)?;
                return Ok(report(RecoveryAction::Corrupt { reason }));
            }
            Err(e) => return Err(RecorderError::Io { path, source: e }),
        };
        match lock.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => return Ok(report(RecoveryAction::StillRecording)),
            Err(TryLockError::Error(e)) => return Err(RecorderError::Io { path, source: e }),
        }
        let action = match recover_file(&path)? {
            FileCondition::Intact => match EpisodeReader::open(&path) {
                Ok(reader) => {
                    let duration_s = reader.duration_s();
                    let status = if reader.recovery().is_some() {
                        EpisodeStatus::Recovered
                    } else {
                        EpisodeStatus::Complete
                    };
                    self.catalog.mark_finished(
                        &row.id,
                        status,
                        duration_s,
                        reader.takeovers(),
                        None,
                    )?;
                    if row.status == status {
                        return Ok(None);
                    }
                    RecoveryAction::Complete { duration_s }
                }
                Err(e) => {
                    let reason = e.to_string();
                    self.catalog.mark_corrupt(&row.id, &reason)?;
                    RecoveryAction::Corrupt { reason }
                }
            },
            FileCondition::Recovered(salvage) => {
                let takeovers = EpisodeReader::open(&path)
                    .map(|r| r.takeovers().to_vec())
                    .unwrap_or_default();
                let problem = format!(
                    "recovered after an unfinished recording ({})",
                    salvage.stopped_at
                );
                self.catalog.mark_finished(
                    &row.id,
                    EpisodeStatus::Recovered,
                    salvage.duration_s(),
                    &takeovers,
                    Some(&problem),
                )?;
                RecoveryAction::Recovered {
                    duration_s: salvage.duration_s(),
                    messages: salvage.messages,
                    original_bytes: salvage.original_bytes,
                    salvaged_bytes: salvage.salvaged_bytes,
                }
            }
            FileCondition::Unsalvageable { reason } => {
                let reason = format!("{}: {reason}", path.display());
                self.catalog.mark_corrupt(&row.id, &reason)?;
                RecoveryAction::Corrupt { reason }
            }
        };
        Ok(report(action))
    }
}

/// Whether the file ends with the MCAP magic, as every finished episode does.
fn ends_with_magic(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    let mut tail = [0u8; 8];
    File::open(path)
        .and_then(|mut f| {
            f.seek(SeekFrom::End(-8))?;
            f.read_exact(&mut tail)
        })
        .is_ok()
        && tail[..] == *mcap::MAGIC
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{offline, record_ticks, small_meta};

    #[test]
    fn opening_a_dataset_recovers_a_killed_recording_and_leaves_a_live_one_alone() {
        let dir = tempfile::tempdir().unwrap();
        let mut dataset = Dataset::create_or_open(dir.path()).unwrap();
        let mut finished = dataset.begin_episode(small_meta(), offline()).unwrap();
        record_ticks(&mut finished, 0..20);
        let finished_id = finished.meta().id.0.clone();
        let summary = dataset.finish_episode(finished).unwrap();
        // A "killed" episode: its file cut mid-way, its row still `recording`.
        let killed = small_meta();
        let killed_file = format!("{EPISODES_DIR}/{}.mcap", killed.id);
        dataset
            .catalog()
            .insert_recording(&killed, &killed_file)
            .unwrap();
        let bytes = std::fs::read(&summary.path).unwrap();
        std::fs::write(dir.path().join(&killed_file), &bytes[..bytes.len() * 2 / 3]).unwrap();
        // A live one, being written right now.
        let mut live = dataset.begin_episode(small_meta(), offline()).unwrap();
        record_ticks(&mut live, 0..3);

        let reopened = Dataset::open(dir.path()).unwrap();
        let reports = reopened.recovered_on_open();
        assert_eq!(reports.len(), 2, "{reports:?}");
        let killed_report = reports.iter().find(|r| r.id == killed.id.0).unwrap();
        assert!(
            matches!(killed_report.action, RecoveryAction::Recovered { .. }),
            "{killed_report:?}"
        );
        let live_report = reports.iter().find(|r| r.id == live.meta().id.0).unwrap();
        assert_eq!(live_report.action, RecoveryAction::StillRecording);
        let row = reopened.catalog().episode(&killed.id.0).unwrap();
        assert_eq!(row.status, EpisodeStatus::Recovered);
        assert!(row.duration_s.unwrap() > 0.5, "{row:?}");
        reopened.open_episode(&killed.id.0).unwrap();
        assert_eq!(
            reopened.catalog().episode(&finished_id).unwrap().status,
            EpisodeStatus::Complete
        );
        assert_eq!(reopened.catalog().segments(&finished_id).unwrap().len(), 1);
        dataset.finish_episode(live).unwrap();
    }

    #[test]
    fn the_outcome_score_is_kept_in_the_catalog() {
        let dir = tempfile::tempdir().unwrap();
        let mut dataset = Dataset::create_or_open(dir.path()).unwrap();
        let mut scored = dataset.begin_episode(small_meta(), offline()).unwrap();
        record_ticks(&mut scored, 0..5);
        let outcome = crate::Outcome {
            score: Some(0.775),
            end_reason: Some("completed".into()),
            ..Default::default()
        };
        scored.record_outcome(&outcome).unwrap();
        let id = scored.meta().id.0.clone();
        dataset.finish_episode(scored).unwrap();
        let mut plain = dataset.begin_episode(small_meta(), offline()).unwrap();
        record_ticks(&mut plain, 0..5);
        let plain_id = plain.meta().id.0.clone();
        dataset.finish_episode(plain).unwrap();
        assert_eq!(dataset.catalog().episode(&id).unwrap().score, Some(0.775));
        assert_eq!(dataset.catalog().episode(&plain_id).unwrap().score, None);
    }

    #[test]
    fn missing_and_corrupt_files_are_marked_never_deleted() {
        let dir = tempfile::tempdir().unwrap();
        let mut dataset = Dataset::create_or_open(dir.path()).unwrap();
        let mut ids = Vec::new();
        for _ in 0..2 {
            let mut writer = dataset.begin_episode(small_meta(), offline()).unwrap();
            record_ticks(&mut writer, 0..5);
            ids.push(writer.meta().id.0.clone());
            dataset.finish_episode(writer).unwrap();
        }
        let rows = dataset.catalog().episodes().unwrap();
        std::fs::remove_file(dataset.episode_path(&rows[0])).unwrap();
        std::fs::write(dataset.episode_path(&rows[1]), b"scrambled").unwrap();
        let error = dataset.open_episode(&ids[0]).err().unwrap().to_string();
        assert!(
            error.contains(&rows[0].file) && error.contains("missing"),
            "{error}"
        );

        let reports = dataset.recover_all().unwrap();
        assert_eq!(reports.len(), 2);
        assert!(
            reports
                .iter()
                .all(|r| matches!(r.action, RecoveryAction::Corrupt { .. })),
            "{reports:?}"
        );
        let rows = dataset.catalog().episodes().unwrap();
        assert_eq!(rows.len(), 2, "rows are kept");
        assert!(
            rows.iter()
                .all(|r| r.status == EpisodeStatus::Corrupt && r.problem.is_some())
        );
        assert_eq!(
            std::fs::read(dataset.episode_path(&rows[1])).unwrap(),
            b"scrambled"
        );
        let error = Dataset::open(dir.path().join("nowhere"))
            .err()
            .unwrap()
            .to_string();
        assert!(
            error.contains("nowhere") && error.contains("not a crease dataset"),
            "{error}"
        );
    }
}
