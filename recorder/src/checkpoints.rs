//! Trained checkpoints in the catalog: which weights were trained from this dataset, on which
//! episodes, and how they scored in the simulator.
//!
//! Like labels, rows are appended and never updated: a `best` folder that training overwrites
//! with better weights gets a new row, and the newest row of a path describes the weights on disk.
//! The same holds for evaluations: the newest one of a checkpoint row is its current score.

use rig::EpisodePart;
use rusqlite::{OptionalExtension, params};
use serde::Serialize;

use crate::catalog::Catalog;
use crate::error::{RecorderError, Result};

/// A checkpoint as `crease train` registers it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckpointEntry {
    /// Absolute path of the checkpoint folder.
    pub path: String,
    /// Training method (`ddpm`, `dpo`, ... ).
    pub method: String,
    /// The garment the data was filtered to, if it was.
    pub garment: Option<String>,
    /// The preference the data was labelled for.
    pub preference: Option<String>,
    /// Model preset.
    pub preset: String,
    /// Optimiser steps taken.
    pub step: i64,
    pub validation_loss: Option<f64>,
    pub validation_reward_margin: Option<f64>,
    /// The robot crease does not drive that the policy learnt (its dataset's robot type);
    /// `None`: crease's arms.
    pub robot: Option<String>,
    /// Network evaluations per action chunk: a distilled student's few, a diffusion policy's
    /// DDIM steps (both networks' of a guided policy); `None`: registered before the catalog
    /// kept them.
    pub network_evaluations: Option<i64>,
    /// The weight of a policy guided away from its preference's losers; `None`: unguided.
    pub loser_guidance: Option<f64>,
}

/// One episode, or one segment of a rollout, used by a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrainingData {
    pub episode_id: String,
    pub part: EpisodePart,
    pub role: DataRole,
}

/// Whether an episode was trained on or held out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DataRole {
    Training,
    Validation,
}

impl DataRole {
    fn name(self) -> &'static str {
        match self {
            DataRole::Training => "training",
            DataRole::Validation => "validation",
        }
    }
}

/// A simulator evaluation of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvaluationRecord {
    /// `garment/preference`.
    pub task: String,
    pub runs: i64,
    pub score_mean: f64,
    pub score_std: f64,
    pub success_rate: f64,
    /// The number format inference ran in (`f32`, `bf16`).
    pub precision: String,
}

/// A checkpoint as the catalog lists it: its newest registration, with its newest evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckpointRow {
    pub id: i64,
    #[serde(flatten)]
    pub checkpoint: CheckpointEntry,
    pub registered_at: String,
    /// Episodes and takeover segments trained on.
    pub training_items: i64,
    pub evaluation: Option<EvaluationRecord>,
}

impl Catalog {
    /// Records a checkpoint and the data it learnt from and held out, in one transaction;
    /// returns its row id. Every episode must be in this catalog.
    pub fn register_checkpoint(
        &self,
        record: &CheckpointEntry,
        data: &[TrainingData],
    ) -> Result<i64> {
        let (sql, sql_commit, sql_begin) = (self.sql(), self.sql(), self.sql());
        let tx = self.db.unchecked_transaction().map_err(sql_begin)?;
        let id = (|| {
            tx.execute(
                "INSERT INTO checkpoints (path, method, garment, preference, preset, step,
                     validation_loss, validation_reward_margin, registered_at, robot,
                     network_evaluations, loser_guidance)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)",
                params![
                    record.path,
                    record.method,
                    record.garment,
                    record.preference,
                    record.preset,
                    record.step,
                    record.validation_loss,
                    record.validation_reward_margin,
                    now(),
                    record.robot,
                    record.network_evaluations,
                    record.loser_guidance,
                ],
            )?;
            let id = tx.last_insert_rowid();
            let mut insert = tx.prepare(
                "INSERT INTO checkpoint_data
                     (checkpoint_id, episode_id, takeover_segment, policy_segment, role)
                 VALUES (?1, ?2, ?3, ?4, ?5)",
            )?;
            for item in data {
                let (takeover, policy) = match item.part {
                    EpisodePart::Whole => (None, None),
                    EpisodePart::Takeover(k) => (Some(k as i64), None),
                    EpisodePart::Policy(k) => (None, Some(k as i64)),
                };
                insert.execute(params![
                    id,
                    item.episode_id,
                    takeover,
                    policy,
                    item.role.name()
                ])?;
            }
            Ok(id)
        })()
        .map_err(sql)?;
        tx.commit().map_err(sql_commit)?;
        Ok(id)
    }

    /// Records an evaluation of the checkpoint now at `path`. Fails, naming the path, when the
    /// catalog has no checkpoint there.
    pub fn record_evaluation(&self, path: &str, evaluation: &EvaluationRecord) -> Result<()> {
        let Some(checkpoint_id) = self.newest_checkpoint_id(path)? else {
            return Err(RecorderError::UnknownCheckpoint {
                path: path.into(),
                catalog: self.path().to_path_buf(),
            });
        };
        self.db
            .execute(
                "INSERT INTO evaluations (checkpoint_id, task, runs, score_mean, score_std,
                     success_rate, precision, evaluated_at)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![
                    checkpoint_id,
                    evaluation.task,
                    evaluation.runs,
                    evaluation.score_mean,
                    evaluation.score_std,
                    evaluation.success_rate,
                    evaluation.precision,
                    now(),
                ],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// Every checkpoint path's newest registration, oldest path first.
    pub fn checkpoints(&self) -> Result<Vec<CheckpointRow>> {
        let mut statement = self
            .db
            .prepare(
                "SELECT c.*,
                     (SELECT COUNT(*) FROM checkpoint_data d
                      WHERE d.checkpoint_id = c.id AND d.role = 'training') AS training_items
                 FROM checkpoints c
                 WHERE c.id IN (SELECT MAX(id) FROM checkpoints GROUP BY path)
                 ORDER BY c.id",
            )
            .map_err(self.sql())?;
        let rows = statement
            .query_map([], |r| {
                Ok(CheckpointRow {
                    id: r.get("id")?,
                    checkpoint: CheckpointEntry {
                        path: r.get("path")?,
                        method: r.get("method")?,
                        garment: r.get("garment")?,
                        preference: r.get("preference")?,
                        preset: r.get("preset")?,
                        step: r.get("step")?,
                        validation_loss: r.get("validation_loss")?,
                        validation_reward_margin: r.get("validation_reward_margin")?,
                        robot: r.get("robot")?,
                        network_evaluations: r.get("network_evaluations")?,
                        loser_guidance: r.get("loser_guidance")?,
                    },
                    registered_at: r.get("registered_at")?,
                    training_items: r.get("training_items")?,
                    evaluation: None,
                })
            })
            .map_err(self.sql())?;
        let mut rows: Vec<CheckpointRow> =
            rows.collect::<rusqlite::Result<_>>().map_err(self.sql())?;
        for row in &mut rows {
            row.evaluation = self.newest_evaluation(row.id)?;
        }
        Ok(rows)
    }

    /// The data a checkpoint row learnt from and held out.
    pub fn checkpoint_data(&self, checkpoint_id: i64) -> Result<Vec<TrainingData>> {
        let mut statement = self
            .db
            .prepare(
                "SELECT episode_id, takeover_segment, policy_segment, role FROM checkpoint_data
                 WHERE checkpoint_id = ?1 ORDER BY rowid",
            )
            .map_err(self.sql())?;
        let rows = statement
            .query_map([checkpoint_id], |r| {
                let part = match (r.get::<_, Option<i64>>(1)?, r.get::<_, Option<i64>>(2)?) {
                    (Some(k), _) => EpisodePart::Takeover(k as usize),
                    (None, Some(k)) => EpisodePart::Policy(k as usize),
                    (None, None) => EpisodePart::Whole,
                };
                Ok(TrainingData {
                    episode_id: r.get(0)?,
                    part,
                    role: if r.get::<_, String>(3)? == "training" {
                        DataRole::Training
                    } else {
                        DataRole::Validation
                    },
                })
            })
            .map_err(self.sql())?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.sql())
    }

    fn newest_checkpoint_id(&self, path: &str) -> Result<Option<i64>> {
        self.db
            .query_row(
                "SELECT MAX(id) FROM checkpoints WHERE path = ?1",
                [path],
                |r| r.get(0),
            )
            .map_err(self.sql())
    }

    fn newest_evaluation(&self, checkpoint_id: i64) -> Result<Option<EvaluationRecord>> {
        self.db
            .query_row(
                "SELECT task, runs, score_mean, score_std, success_rate, precision
                 FROM evaluations WHERE checkpoint_id = ?1 ORDER BY id DESC LIMIT 1",
                [checkpoint_id],
                |r| {
                    Ok(EvaluationRecord {
                        task: r.get(0)?,
                        runs: r.get(1)?,
                        score_mean: r.get(2)?,
                        score_std: r.get(3)?,
                        success_rate: r.get(4)?,
                        precision: r.get(5)?,
                    })
                },
            )
            .optional()
            .map_err(self.sql())
    }
}

fn now() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::small_meta;

    fn catalog_with_episode(dir: &std::path::Path) -> (Catalog, String) {
        let catalog = Catalog::open(dir.join("catalog.sqlite")).unwrap();
        let meta = small_meta();
        catalog
            .insert_recording(&meta, &format!("episodes/{}.mcap", meta.id))
            .unwrap();
        (catalog, meta.id.0)
    }

    fn entry(path: &str, step: i64) -> CheckpointEntry {
        CheckpointEntry {
            path: path.into(),
            method: "ddpm".into(),
            garment: Some("trousers".into()),
            preference: Some("pref_1".into()),
            preset: "lite".into(),
            step,
            validation_loss: Some(0.01),
            validation_reward_margin: None,
            robot: None,
            network_evaluations: Some(10),
            loser_guidance: None,
        }
    }

    fn data(episode: &str) -> Vec<TrainingData> {
        vec![
            TrainingData {
                episode_id: episode.into(),
                part: EpisodePart::Whole,
                role: DataRole::Training,
            },
            TrainingData {
                episode_id: episode.into(),
                part: EpisodePart::Takeover(2),
                role: DataRole::Validation,
            },
            TrainingData {
                episode_id: episode.into(),
                part: EpisodePart::Policy(1),
                role: DataRole::Training,
            },
        ]
    }

    fn evaluation(score: f64) -> EvaluationRecord {
        EvaluationRecord {
            task: "trousers/pref_1".into(),
            runs: 10,
            score_mean: score,
            score_std: 0.1,
            success_rate: 0.8,
            precision: "f32".into(),
        }
    }

    #[test]
    fn the_newest_registration_and_evaluation_of_a_path_are_current() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, episode) = catalog_with_episode(dir.path());
        let first = catalog
            .register_checkpoint(&entry("/runs/best", 500), &data(&episode))
            .unwrap();
        catalog
            .record_evaluation("/runs/best", &evaluation(0.4))
            .unwrap();
        catalog
            .register_checkpoint(&entry("/runs/last", 900), &data(&episode))
            .unwrap();
        // Training overwrote `best` with better weights: a new row, not yet evaluated.
        let second = catalog
            .register_checkpoint(&entry("/runs/best", 800), &data(&episode))
            .unwrap();
        let rows = catalog.checkpoints().unwrap();
        let paths: Vec<(&str, i64)> = (rows.iter())
            .map(|r| (r.checkpoint.path.as_str(), r.checkpoint.step))
            .collect();
        assert_eq!(paths, vec![("/runs/last", 900), ("/runs/best", 800)]);
        assert_eq!(rows[1].id, second);
        assert_eq!(rows[1].evaluation, None);
        assert_eq!(
            rows[1].training_items, 2,
            "the episode and its policy segment"
        );
        catalog
            .record_evaluation("/runs/best", &evaluation(0.7))
            .unwrap();
        catalog
            .record_evaluation("/runs/best", &evaluation(0.8))
            .unwrap();
        let best = catalog.checkpoints().unwrap().remove(1);
        assert_eq!(best.evaluation.unwrap().score_mean, 0.8);
        // The first registration keeps its own data and score history.
        assert_eq!(catalog.checkpoint_data(first).unwrap(), data(&episode));
    }

    #[test]
    fn a_checkpoint_of_another_robot_is_listed_with_its_robot() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, episode) = catalog_with_episode(dir.path());
        let aloha = CheckpointEntry {
            robot: Some("aloha".into()),
            ..entry("/runs/aloha", 10)
        };
        catalog
            .register_checkpoint(&aloha, &data(&episode))
            .unwrap();
        (catalog.register_checkpoint(&entry("/runs/own", 10), &data(&episode))).unwrap();
        let robots: Vec<_> = (catalog.checkpoints().unwrap().into_iter())
            .map(|row| row.checkpoint.robot)
            .collect();
        assert_eq!(robots, [Some("aloha".to_string()), None]);
    }

    #[test]
    fn students_and_guided_policies_are_listed_with_how_they_sample() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, episode) = catalog_with_episode(dir.path());
        let student = CheckpointEntry {
            method: "distill".into(),
            network_evaluations: Some(1),
            ..entry("/runs/student", 10)
        };
        let guided = CheckpointEntry {
            network_evaluations: Some(20),
            loser_guidance: Some(1.5),
            ..entry("/runs/guided", 10)
        };
        for listed in [&student, &entry("/runs/teacher", 10), &guided] {
            (catalog.register_checkpoint(listed, &data(&episode))).unwrap();
        }
        let listed: Vec<_> = (catalog.checkpoints().unwrap().into_iter())
            .map(|row| {
                let c = row.checkpoint;
                (c.method, c.network_evaluations, c.loser_guidance)
            })
            .collect();
        assert_eq!(
            listed,
            [
                ("distill".into(), Some(1), None),
                ("ddpm".into(), Some(10), None),
                ("ddpm".into(), Some(20), Some(1.5))
            ]
        );
    }

    #[test]
    fn unknown_episodes_and_checkpoints_are_refused_and_nothing_is_half_written() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, episode) = catalog_with_episode(dir.path());
        let mut broken = data(&episode);
        broken[1].episode_id = "no-such-episode".into();
        assert!(
            catalog
                .register_checkpoint(&entry("/runs/best", 1), &broken)
                .is_err()
        );
        assert!(catalog.checkpoints().unwrap().is_empty());
        let error = catalog
            .record_evaluation("/runs/elsewhere", &evaluation(0.5))
            .unwrap_err()
            .to_string();
        assert!(error.contains("/runs/elsewhere"), "{error}");
    }
}
