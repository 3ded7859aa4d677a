//! The dataset catalog: an SQLite database (WAL mode) at `DIR/catalog.sqlite`, next to
//! `DIR/episodes/`.
//!
//! Episodes are keyed by id, never by position. Labels are appended, never updated, so
//! relabelling keeps history; the current label of an episode for a preference is its newest.
//! Commits are synchronous (`synchronous = FULL`): a label acknowledged to the annotator survives
//! a crash or power loss. The GUI and the CLI may write at once; a writer waits up to
//! [`BUSY_TIMEOUT`] for the other. Nothing here ever deletes a row. Trained checkpoints and
//! their evaluations are recorded too (`crate::checkpoints`).

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use rusqlite::{Connection, params};
use serde::Serialize;

use rig::task::TaskKey;
use rig::{TakeoverEnd, TakeoverStart};

use crate::episode::{EpisodeMeta, EpisodeSource, TakeoverSegment, rfc3339};
use crate::error::{RecorderError, Result};

/// How long a write waits for another process's write to finish.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// The schema migrations, in order: `MIGRATIONS[i]` takes the catalog from version `i` to `i + 1`.
/// New tables append a step here; never edit a released one.
const MIGRATIONS: &[&str] = &[
    // 1: episodes, their segments, preferences and labels.
    "CREATE TABLE episodes (
        id TEXT PRIMARY KEY,
        file TEXT NOT NULL UNIQUE,
        garment TEXT NOT NULL,
        task TEXT NOT NULL,
        preference TEXT,
        operator TEXT NOT NULL,
        source TEXT NOT NULL CHECK (source IN ('demonstration', 'rollout')),
        status TEXT NOT NULL CHECK (status IN ('recording', 'complete', 'recovered', 'corrupt')),
        started_at TEXT NOT NULL,
        duration_s REAL,
        takeovers INTEGER NOT NULL DEFAULT 0,
        seed INTEGER,
        problem TEXT
    );
    CREATE TABLE segments (
        episode_id TEXT NOT NULL REFERENCES episodes(id),
        idx INTEGER NOT NULL,
        kind TEXT NOT NULL CHECK (kind IN ('takeover')),
        start_ns INTEGER NOT NULL,
        end_ns INTEGER,
        start_reason TEXT NOT NULL,
        end_reason TEXT,
        PRIMARY KEY (episode_id, idx)
    );
    CREATE TABLE preferences (
        garment TEXT NOT NULL,
        name TEXT NOT NULL,
        description TEXT NOT NULL,
        PRIMARY KEY (garment, name)
    );
    CREATE TABLE labels (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        episode_id TEXT NOT NULL REFERENCES episodes(id),
        garment TEXT NOT NULL,
        preference TEXT NOT NULL,
        outcome TEXT NOT NULL CHECK (outcome IN ('win', 'lose')),
        annotator TEXT NOT NULL,
        labelled_at TEXT NOT NULL,
        FOREIGN KEY (garment, preference) REFERENCES preferences(garment, name)
    );
    CREATE INDEX labels_by_episode ON labels(episode_id, preference, id);",
    // 2: trained checkpoints, the episodes they learnt from, their simulator evaluations.
    "CREATE TABLE checkpoints (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        path TEXT NOT NULL,
        method TEXT NOT NULL,
        garment TEXT,
        preference TEXT,
        preset TEXT NOT NULL,
        step INTEGER NOT NULL,
        validation_loss REAL,
        validation_reward_margin REAL,
        registered_at TEXT NOT NULL
    );
    CREATE INDEX checkpoints_by_path ON checkpoints(path, id);
    CREATE TABLE checkpoint_data (
        checkpoint_id INTEGER NOT NULL REFERENCES checkpoints(id),
        episode_id TEXT NOT NULL REFERENCES episodes(id),
        takeover_segment INTEGER,
        role TEXT NOT NULL CHECK (role IN ('training', 'validation'))
    );
    CREATE INDEX checkpoint_data_by_checkpoint ON checkpoint_data(checkpoint_id);
    CREATE TABLE evaluations (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        checkpoint_id INTEGER NOT NULL REFERENCES checkpoints(id),
        task TEXT NOT NULL,
        runs INTEGER NOT NULL,
        score_mean REAL NOT NULL,
        score_std REAL NOT NULL,
        success_rate REAL NOT NULL,
        precision TEXT NOT NULL,
        evaluated_at TEXT NOT NULL
    );",
    // 3: a discarded take is `discarded`, not `corrupt`. SQLite cannot change a CHECK in place,
    // so the table is rebuilt (with foreign keys off, see `migrate`); the takes earlier crease
    // marked corrupt with its discard note are re-marked.
    "CREATE TABLE episodes_v3 (
        id TEXT PRIMARY KEY,
        file TEXT NOT NULL UNIQUE,
        garment TEXT NOT NULL,
        task TEXT NOT NULL,
        preference TEXT,
        operator TEXT NOT NULL,
        source TEXT NOT NULL CHECK (source IN ('demonstration', 'rollout')),
        status TEXT NOT NULL
            CHECK (status IN ('recording', 'complete', 'recovered', 'corrupt', 'discarded')),
        started_at TEXT NOT NULL,
        duration_s REAL,
        takeovers INTEGER NOT NULL DEFAULT 0,
        seed INTEGER,
        problem TEXT
    );
    INSERT INTO episodes_v3 SELECT * FROM episodes;
    DROP TABLE episodes;
    ALTER TABLE episodes_v3 RENAME TO episodes;
    UPDATE episodes SET status = 'discarded'
        WHERE status = 'corrupt' AND problem = 'discarded by the demonstrator; file deleted';",
    // 4: a label can be retracted; the retraction is a row of the history like any label.
    "CREATE TABLE labels_v4 (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        episode_id TEXT NOT NULL REFERENCES episodes(id),
        garment TEXT NOT NULL,
        preference TEXT NOT NULL,
        outcome TEXT NOT NULL CHECK (outcome IN ('win', 'lose', 'retracted')),
        annotator TEXT NOT NULL,
        labelled_at TEXT NOT NULL,
        FOREIGN KEY (garment, preference) REFERENCES preferences(garment, name)
    );
    INSERT INTO labels_v4 SELECT * FROM labels;
    DROP TABLE labels;
    ALTER TABLE labels_v4 RENAME TO labels;
    CREATE INDEX labels_by_episode ON labels(episode_id, preference, id);",
    // 5: the simulator's step-wise score of an episode, for the browser to show and sort by.
    "ALTER TABLE episodes ADD COLUMN score REAL;",
    // 6: a checkpoint can learn from a rollout's policy segments (a losing rollout's own part).
    "ALTER TABLE checkpoint_data ADD COLUMN policy_segment INTEGER;",
    // 7: a losing label can say where the episode went wrong: nanoseconds from its start, before
    // which it is neither win nor lose (NULL: the whole episode loses, as before).
    "ALTER TABLE labels ADD COLUMN lose_from_ns INTEGER;",
    // 8: every episode's task is a task key, GARMENT/PREFERENCE (`recorder::task_key`): a task
    // that is not (`crease recorder bench`'s `bench`) becomes its garment's, its slashes made
    // underscores.
    "UPDATE episodes SET task = garment || '/' || replace(task, '/', '_')
        WHERE NOT (instr(task, '/') > 1 AND instr(task, '/') < length(task)
            AND instr(substr(task, instr(task, '/') + 1), '/') = 0);",
    // 9: a checkpoint can be of a robot crease does not drive (an imported dataset's own arm
    // layout), by its robot type; NULL: crease's arms, as every checkpoint before.
    "ALTER TABLE checkpoints ADD COLUMN robot TEXT;",
    // 10: the network evaluations a checkpoint takes per action chunk (a distilled student's 1
    // to 3, a diffusion policy's DDIM steps); NULL: registered before it was kept.
    "ALTER TABLE checkpoints ADD COLUMN network_evaluations INTEGER;",
    // 11: the weight a policy guided away from its preference's losers samples at (`crease
    // policy guide`); NULL: unguided, as every checkpoint before.
    "ALTER TABLE checkpoints ADD COLUMN loser_guidance REAL;",
];

/// The schema version this crease writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// Where an episode stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeStatus {
    /// Being written, or killed while being written (recovery will tell).
    Recording,
    Complete,
    /// Salvaged after a crash; its duration is what was salvaged.
    Recovered,
    /// Its file could not be read or is missing; the row stays, with the problem.
    Corrupt,
    /// The demonstrator discarded the take: its file is deleted, the row stays, with why.
    Discarded,
}

impl EpisodeStatus {
    /// Every status, in the order an episode can go through them.
    pub const ALL: [EpisodeStatus; 5] = [
        EpisodeStatus::Recording,
        EpisodeStatus::Complete,
        EpisodeStatus::Recovered,
        EpisodeStatus::Corrupt,
        EpisodeStatus::Discarded,
    ];

    /// The status as the catalog and `crease dataset ls` write it.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeStatus::Recording => "recording",
            EpisodeStatus::Complete => "complete",
            EpisodeStatus::Recovered => "recovered",
            EpisodeStatus::Corrupt => "corrupt",
            EpisodeStatus::Discarded => "discarded",
        }
    }

    fn parse(name: &str) -> Self {
        match name {
            "recording" => EpisodeStatus::Recording,
            "complete" => EpisodeStatus::Complete,
            "recovered" => EpisodeStatus::Recovered,
            "discarded" => EpisodeStatus::Discarded,
            // The CHECK constraint admits nothing else.
            _ => EpisodeStatus::Corrupt,
        }
    }
}

impl std::str::FromStr for EpisodeStatus {
    type Err = String;

    /// A status by its name, or what the names are.
    fn from_str(name: &str) -> std::result::Result<Self, Self::Err> {
        EpisodeStatus::ALL
            .into_iter()
            .find(|status| status.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = EpisodeStatus::ALL.iter().map(|s| s.name()).collect();
                format!("`{name}`: a status is one of {}", names.join(", "))
            })
    }
}

/// Win or lose, for one preference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelOutcome {
    Win,
    Lose,
}

impl LabelOutcome {
    /// The label as the catalog writes it: `win` or `lose`.
    pub fn name(self) -> &'static str {
        match self {
            LabelOutcome::Win => "win",
            LabelOutcome::Lose => "lose",
        }
    }
}

/// One change of an episode's label for a preference, as the label history keeps it (and
/// JSON writes it: `win`, `lose` or `retracted`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(into = "&'static str")]
pub enum LabelChange {
    Labelled(LabelOutcome),
    /// The label was taken back: the episode has none for the preference until labelled again.
    Retracted,
}

impl LabelChange {
    fn name(self) -> &'static str {
        match self {
            LabelChange::Labelled(outcome) => outcome.name(),
            LabelChange::Retracted => "retracted",
        }
    }

    fn parse(name: &str) -> Option<LabelChange> {
        match name {
            "win" => Some(LabelChange::Labelled(LabelOutcome::Win)),
            "lose" => Some(LabelChange::Labelled(LabelOutcome::Lose)),
            "retracted" => Some(LabelChange::Retracted),
            _ => None,
        }
    }
}

impl From<LabelChange> for &'static str {
    fn from(change: LabelChange) -> Self {
        change.name()
    }
}

impl std::fmt::Display for LabelChange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One episode as the catalog lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRow {
    pub id: String,
    /// Path of the file relative to the dataset root.
    pub file: String,
    pub garment: String,
    pub task: TaskKey,
    pub preference: Option<String>,
    pub operator: String,
    pub source: EpisodeSource,
    pub status: EpisodeStatus,
    /// When recording began (written as RFC 3339, UTC).
    #[serde(serialize_with = "as_rfc3339")]
    pub started_at: SystemTime,
    pub duration_s: Option<f64>,
    pub takeovers: i64,
    pub seed: Option<i64>,
    /// The simulator's step-wise score, for simulated episodes that recorded one.
    pub score: Option<f64>,
    /// What is wrong with the episode, if anything.
    pub problem: Option<String>,
}

/// One label given to an episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Label {
    pub episode_id: String,
    pub garment: String,
    pub preference: String,
    pub outcome: LabelOutcome,
    /// For a loss, where the episode went wrong (nanoseconds from its start); `None`: all of it.
    pub lose_from_ns: Option<u64>,
    pub annotator: String,
    pub labelled_at: String,
}

/// One row of an episode's label history.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelEntry {
    pub episode_id: String,
    pub garment: String,
    pub preference: String,
    pub change: LabelChange,
    /// The loss's start, for a `lose` row that marks one.
    pub lose_from_ns: Option<u64>,
    pub annotator: String,
    pub labelled_at: String,
}

impl LabelEntry {
    /// The label this history row gives; `None` for a retraction.
    fn into_label(self) -> Option<Label> {
        let LabelChange::Labelled(outcome) = self.change else {
            return None;
        };
        Some(Label {
            episode_id: self.episode_id,
            garment: self.garment,
            preference: self.preference,
            outcome,
            lose_from_ns: self.lose_from_ns,
            annotator: self.annotator,
            labelled_at: self.labelled_at,
        })
    }
}

/// A named folding style for a garment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Preference {
    pub garment: String,
    pub name: String,
    pub description: String,
}

/// An open catalog.
pub struct Catalog {
    path: PathBuf,
    pub(crate) db: Connection,
}

impl Catalog {
    /// Opens (creating if needed) the catalog at `path` and migrates it to [`SCHEMA_VERSION`].
    /// A catalog from a newer crease is refused untouched.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let sql = sql_at(&path);
        let db = Connection::open(&path).map_err(sql)?;
        let mut catalog = Catalog { path, db };
        catalog.configure()?;
        catalog.migrate()?;
        Ok(catalog)
    }

    fn configure(&self) -> Result<()> {
        self.db.busy_timeout(BUSY_TIMEOUT).map_err(self.sql())?;
        self.db
            .execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;")
            .map_err(self.sql())
    }

    /// Migrates with foreign keys off, as SQLite asks for a table rebuilt under the rows that
    /// refer to it, checks them before committing, and turns them on for everything after.
    fn migrate(&mut self) -> Result<()> {
        self.db
            .execute_batch("PRAGMA foreign_keys = OFF;")
            .map_err(self.sql())?;
        self.migrate_steps()?;
        self.db
            .execute_batch("PRAGMA foreign_keys = ON;")
            .map_err(self.sql())
    }

    fn migrate_steps(&mut self) -> Result<()> {
        let path = self.path.clone();
        let tx = self
            .db
            .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)
            .map_err(sql_at(&path))?;
        let version: i64 = tx
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(sql_at(&path))?;
        if version > SCHEMA_VERSION {
            return Err(RecorderError::CatalogTooNew {
                path,
                found: version,
                supported: SCHEMA_VERSION,
            });
        }
        for (step, migration) in MIGRATIONS.iter().enumerate().skip(version as usize) {
            tx.execute_batch(migration).map_err(sql_at(&path))?;
            tx.pragma_update(None, "user_version", step as i64 + 1)
                .map_err(sql_at(&path))?;
        }
        let broken: Option<String> = tx
            .query_row("PRAGMA foreign_key_check", [], |r| r.get(0))
            .ok();
        if let Some(table) = broken {
            return Err(RecorderError::CatalogBroken {
                path,
                detail: format!("after migrating, rows of {table} refer to rows that are gone"),
            });
        }
        tx.commit().map_err(sql_at(&path))
    }

    /// The catalog's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The catalog's schema version.
    pub fn schema_version(&self) -> Result<i64> {
        self.db
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(self.sql())
    }

    /// Registers an episode that starts recording into `file` (relative to the dataset root).
    pub fn insert_recording(&self, meta: &EpisodeMeta, file: &str) -> Result<()> {
        self.db
            .execute(
                "INSERT INTO episodes (id, file, garment, task, preference, operator, source, status, started_at, seed)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, 'recording', ?8, ?9)",
                params![
                    meta.id.0,
                    file,
                    meta.garment,
                    meta.task.to_string(),
                    meta.preference,
                    meta.operator,
                    meta.source.name(),
                    meta.started_at_rfc3339(),
                    meta.seed.map(|s| s as i64),
                ],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// Marks an episode finished (`Complete` or `Recovered`) with its duration and takeover
    /// segments, in one transaction.
    /// Keeps the step-wise score an episode's outcome recorded.
    pub fn set_score(&self, id: &str, score: f64) -> Result<()> {
        self.db
            .execute(
                "UPDATE episodes SET score = ?2 WHERE id = ?1",
                params![id, score],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    pub fn mark_finished(
        &mut self,
        id: &str,
        status: EpisodeStatus,
        duration_s: f64,
        takeovers: &[TakeoverSegment],
        problem: Option<&str>,
    ) -> Result<()> {
        let path = self.path.clone();
        let tx = self.db.transaction().map_err(sql_at(&path))?;
        let updated = tx
            .execute(
                "UPDATE episodes SET status = ?2, duration_s = ?3, takeovers = ?4, problem = ?5 WHERE id = ?1",
                params![id, status.name(), duration_s, takeovers.len() as i64, problem],
            )
            .map_err(sql_at(&path))?;
        if updated == 0 {
            return Err(RecorderError::UnknownEpisode {
                id: id.into(),
                path,
            });
        }
        for (idx, segment) in takeovers.iter().enumerate() {
            tx.execute(
                "INSERT OR REPLACE INTO segments (episode_id, idx, kind, start_ns, end_ns, start_reason, end_reason)
                 VALUES (?1, ?2, 'takeover', ?3, ?4, ?5, ?6)",
                params![
                    id,
                    idx as i64,
                    segment.start_ns as i64,
                    segment.end_ns.map(|t| t as i64),
                    segment.start.to_string(),
                    segment.end.as_ref().map(ToString::to_string),
                ],
            )
            .map_err(sql_at(&path))?;
        }
        tx.commit().map_err(sql_at(&path))
    }

    /// Marks a take the demonstrator discarded (its file deleted), keeping its row, with why.
    pub fn mark_discarded(&self, id: &str, why: &str) -> Result<()> {
        self.mark(id, EpisodeStatus::Discarded, why)
    }

    /// Marks an episode whose file cannot be read, with the problem.
    pub fn mark_corrupt(&self, id: &str, problem: &str) -> Result<()> {
        self.mark(id, EpisodeStatus::Corrupt, problem)
    }

    fn mark(&self, id: &str, status: EpisodeStatus, problem: &str) -> Result<()> {
        self.db
            .execute(
                "UPDATE episodes SET status = ?2, problem = ?3 WHERE id = ?1",
                params![id, status.name(), problem],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// Every episode, oldest first (ids sort by start time).
    pub fn episodes(&self) -> Result<Vec<EpisodeRow>> {
        self.query_episodes("SELECT * FROM episodes ORDER BY id", [])
    }

    /// Episodes with this status.
    pub fn episodes_with_status(&self, status: EpisodeStatus) -> Result<Vec<EpisodeRow>> {
        self.query_episodes(
            "SELECT * FROM episodes WHERE status = ?1 ORDER BY id",
            [status.name()],
        )
    }

    /// One episode by id.
    pub fn episode(&self, id: &str) -> Result<EpisodeRow> {
        self.query_episodes("SELECT * FROM episodes WHERE id = ?1", [id])?
            .pop()
            .ok_or_else(|| RecorderError::UnknownEpisode {
                id: id.into(),
                path: self.path.clone(),
            })
    }

    /// The takeover segments of an episode.
    pub fn segments(&self, id: &str) -> Result<Vec<TakeoverSegment>> {
        let mut statement = self
            .db
            .prepare("SELECT start_ns, end_ns, start_reason, end_reason FROM segments WHERE episode_id = ?1 ORDER BY idx")
            .map_err(self.sql())?;
        let rows = statement
            .query_map([id], |r| {
                Ok(TakeoverSegment {
                    start_ns: r.get::<_, i64>(0)? as u64,
                    end_ns: r.get::<_, Option<i64>>(1)?.map(|t| t as u64),
                    start: TakeoverStart::parse(&r.get::<_, String>(2)?),
                    end: r
                        .get::<_, Option<String>>(3)?
                        .map(|t| TakeoverEnd::parse(&t)),
                })
            })
            .map_err(self.sql())?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.sql())
    }

    /// Adds a preference, or updates its description.
    pub fn upsert_preference(&self, preference: &Preference) -> Result<()> {
        self.db
            .execute(
                "INSERT INTO preferences (garment, name, description) VALUES (?1, ?2, ?3)
                 ON CONFLICT (garment, name) DO UPDATE SET description = excluded.description",
                params![preference.garment, preference.name, preference.description],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// The preferences of a garment.
    pub fn preferences(&self, garment: &str) -> Result<Vec<Preference>> {
        let mut statement = self
            .db
            .prepare("SELECT garment, name, description FROM preferences WHERE garment = ?1 ORDER BY name")
            .map_err(self.sql())?;
        let rows = statement
            .query_map([garment], |r| {
                Ok(Preference {
                    garment: r.get(0)?,
                    name: r.get(1)?,
                    description: r.get(2)?,
                })
            })
            .map_err(self.sql())?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.sql())
    }

    /// Labels episode `id` a win or a loss for `preference` of its garment. Returns once the
    /// label is durable. An unknown episode or preference is refused, naming the known ones.
    pub fn label(
        &self,
        id: &str,
        preference: &str,
        outcome: LabelOutcome,
        annotator: &str,
    ) -> Result<Label> {
        let change = LabelChange::Labelled(outcome);
        let entry = self.change_label(id, preference, change, None, annotator)?;
        Ok(entry.into_label().expect("a labelling row"))
    }

    /// Labels episode `id` a loss for `preference` from `from_ns` (nanoseconds from its start)
    /// on: what came before is neither win nor lose. A time past the episode's end is refused.
    pub fn label_lose_from(
        &self,
        id: &str,
        preference: &str,
        from_ns: u64,
        annotator: &str,
    ) -> Result<Label> {
        let duration_s = self.episode(id)?.duration_s.unwrap_or(0.0);
        if from_ns as f64 * 1e-9 > duration_s {
            return Err(RecorderError::Invalid {
                what: format!("lose-from time of episode {id}"),
                detail: format!(
                    "{:.2} s is past its end at {duration_s:.2} s",
                    from_ns as f64 * 1e-9
                ),
            });
        }
        let change = LabelChange::Labelled(LabelOutcome::Lose);
        let entry = self.change_label(id, preference, change, Some(from_ns), annotator)?;
        Ok(entry.into_label().expect("a labelling row"))
    }

    /// Takes back episode `id`'s label for `preference`: it has none until labelled again, and
    /// the history keeps both. An episode without a label for it is refused.
    pub fn retract_label(&self, id: &str, preference: &str, annotator: &str) -> Result<LabelEntry> {
        let labelled = (self.current_labels()?.iter())
            .any(|l| l.episode_id == id && l.preference == preference);
        if !labelled {
            self.episode(id)?;
            return Err(RecorderError::NoLabel {
                id: id.into(),
                preference: preference.into(),
            });
        }
        self.change_label(id, preference, LabelChange::Retracted, None, annotator)
    }

    /// Appends a change to the label history, once the episode and preference are known.
    fn change_label(
        &self,
        id: &str,
        preference: &str,
        change: LabelChange,
        lose_from_ns: Option<u64>,
        annotator: &str,
    ) -> Result<LabelEntry> {
        let episode = self.episode(id)?;
        let known = self.preferences(&episode.garment)?;
        if !known.iter().any(|p| p.name == preference) {
            let names: Vec<_> = known.iter().map(|p| p.name.as_str()).collect();
            return Err(RecorderError::UnknownPreference {
                name: preference.into(),
                garment: episode.garment,
                known: if names.is_empty() {
                    "none".into()
                } else {
                    names.join(", ")
                },
            });
        }
        let entry = LabelEntry {
            episode_id: id.into(),
            garment: episode.garment,
            preference: preference.into(),
            change,
            lose_from_ns,
            annotator: annotator.into(),
            labelled_at: humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string(),
        };
        self.db
            .execute(
                "INSERT INTO labels
                 (episode_id, garment, preference, outcome, annotator, labelled_at, lose_from_ns)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![
                    entry.episode_id,
                    entry.garment,
                    entry.preference,
                    change.name(),
                    entry.annotator,
                    entry.labelled_at,
                    entry.lose_from_ns.map(|ns| ns as i64),
                ],
            )
            .map_err(self.sql())?;
        Ok(entry)
    }

    /// Every label change of an episode, retractions included, oldest first.
    pub fn label_history(&self, id: &str) -> Result<Vec<LabelEntry>> {
        self.query_labels(
            "SELECT * FROM labels WHERE episode_id = ?1 ORDER BY id",
            [id],
        )
    }

    /// The newest label of every (episode, preference) pair that has one (not retracted).
    pub fn current_labels(&self) -> Result<Vec<Label>> {
        let newest = self.query_labels(
            "SELECT * FROM labels WHERE id IN (SELECT MAX(id) FROM labels GROUP BY episode_id, preference)
             ORDER BY episode_id, preference",
            [],
        )?;
        Ok(newest
            .into_iter()
            .filter_map(LabelEntry::into_label)
            .collect())
    }

    /// SQLite's own consistency check; `Ok(())` when it finds nothing wrong.
    pub fn integrity_check(&self) -> Result<()> {
        let verdict: String = self
            .db
            .query_row("PRAGMA integrity_check", [], |r| r.get(0))
            .map_err(self.sql())?;
        if verdict == "ok" {
            Ok(())
        } else {
            Err(RecorderError::Invalid {
                what: format!("catalog {}", self.path.display()),
                detail: verdict,
            })
        }
    }

    fn query_episodes(&self, sql: &str, params: impl rusqlite::Params) -> Result<Vec<EpisodeRow>> {
        let mut statement = self.db.prepare(sql).map_err(self.sql())?;
        let rows = statement
            .query_map(params, |r| {
                Ok(EpisodeRow {
                    id: r.get("id")?,
                    file: r.get("file")?,
                    garment: r.get("garment")?,
                    task: parsed(r, "task", |text| text.parse::<TaskKey>())?,
                    preference: r.get("preference")?,
                    operator: r.get("operator")?,
                    source: parsed(r, "source", EpisodeSource::parse)?,
                    status: EpisodeStatus::parse(&r.get::<_, String>("status")?),
                    started_at: parsed(r, "started_at", humantime::parse_rfc3339)?,
                    duration_s: r.get("duration_s")?,
                    takeovers: r.get("takeovers")?,
                    seed: r.get("seed")?,
                    score: r.get("score")?,
                    problem: r.get("problem")?,
                })
            })
            .map_err(self.sql())?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.sql())
    }

    fn query_labels(&self, sql: &str, params: impl rusqlite::Params) -> Result<Vec<LabelEntry>> {
        let mut statement = self.db.prepare(sql).map_err(self.sql())?;
        let rows = statement
            .query_map(params, |r| {
                let outcome: String = r.get("outcome")?;
                let change = LabelChange::parse(&outcome).ok_or_else(|| {
                    rusqlite::Error::InvalidColumnType(
                        0,
                        format!("label outcome {outcome:?}"),
                        rusqlite::types::Type::Text,
                    )
                })?;
                let lose_from_ns: Option<i64> = r.get("lose_from_ns")?;
                Ok(LabelEntry {
                    episode_id: r.get("episode_id")?,
                    garment: r.get("garment")?,
                    preference: r.get("preference")?,
                    change,
                    lose_from_ns: lose_from_ns.map(|ns| ns as u64),
                    annotator: r.get("annotator")?,
                    labelled_at: r.get("labelled_at")?,
                })
            })
            .map_err(self.sql())?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.sql())
    }

    pub(crate) fn sql(&self) -> impl FnOnce(rusqlite::Error) -> RecorderError + use<> {
        sql_at(&self.path)
    }
}

fn sql_at(path: &Path) -> impl FnOnce(rusqlite::Error) -> RecorderError + use<> {
    let path = path.to_path_buf();
    move |source| RecorderError::Sql { path, source }
}

/// Column `name` of `row` parsed by `parse`; a value the schema's constraints should have kept
/// out is a conversion error that names the column.
/// Serializes a time as the catalog stores it.
fn as_rfc3339<S: serde::Serializer>(
    time: &SystemTime,
    serializer: S,
) -> std::result::Result<S::Ok, S::Error> {
    serializer.serialize_str(&rfc3339(*time))
}

fn parsed<T, E: std::error::Error + Send + Sync + 'static>(
    row: &rusqlite::Row<'_>,
    name: &str,
    parse: impl FnOnce(&str) -> std::result::Result<T, E>,
) -> rusqlite::Result<T> {
    let text: String = row.get(name)?;
    let index = row.as_ref().column_index(name)?;
    parse(&text).map_err(|error| {
        rusqlite::Error::FromSqlConversionFailure(
            index,
            rusqlite::types::Type::Text,
            Box::new(error),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::small_meta;

    fn catalog_with_episode(dir: &Path) -> (Catalog, String) {
        let catalog = Catalog::open(dir.join("catalog.sqlite")).unwrap();
        let meta = small_meta();
        catalog
            .insert_recording(&meta, &format!("episodes/{}.mcap", meta.id))
            .unwrap();
        for name in ["pref_1", "pref_2"] {
            catalog
                .upsert_preference(&Preference {
                    garment: "trousers".into(),
                    name: name.into(),
                    description: format!("{name}: legs first, then in half"),
                })
                .unwrap();
        }
        (catalog, meta.id.0)
    }

    #[test]
    fn relabelling_keeps_history_and_the_newest_label_counts() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, id) = catalog_with_episode(dir.path());
        catalog
            .label(&id, "pref_1", LabelOutcome::Win, "ann")
            .unwrap();
        catalog
            .label(&id, "pref_1", LabelOutcome::Lose, "bob")
            .unwrap();
        catalog
            .label(&id, "pref_2", LabelOutcome::Win, "ann")
            .unwrap();
        let history = catalog.label_history(&id).unwrap();
        assert_eq!(history.len(), 3);
        let current = catalog.current_labels().unwrap();
        assert_eq!(current.len(), 2);
        assert_eq!(
            (
                current[0].preference.as_str(),
                current[0].outcome,
                current[0].annotator.as_str()
            ),
            ("pref_1", LabelOutcome::Lose, "bob")
        );
        drop(catalog);
        // A reopened catalog (as after a crash) has every acknowledged label.
        let reopened = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
        assert_eq!(reopened.label_history(&id).unwrap(), history);
    }

    #[test]
    fn a_lose_from_mark_is_kept_in_the_label_and_its_history_and_a_plain_label_clears_it() {
        let dir = tempfile::tempdir().unwrap();
        let (mut catalog, id) = catalog_with_episode(dir.path());
        (catalog.mark_finished(&id, EpisodeStatus::Complete, 10.0, &[], None)).unwrap();
        let label = catalog
            .label_lose_from(&id, "pref_1", 4_000_000_000, "ann")
            .unwrap();
        assert_eq!(
            (label.outcome, label.lose_from_ns),
            (LabelOutcome::Lose, Some(4_000_000_000))
        );
        let error = (catalog.label_lose_from(&id, "pref_1", 12_000_000_000, "ann")).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("12.00 s is past its end at 10.00 s"),
            "{error}"
        );
        drop(catalog);
        let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
        let current = catalog.current_labels().unwrap();
        assert_eq!(current[0].lose_from_ns, Some(4_000_000_000));
        catalog
            .label(&id, "pref_1", LabelOutcome::Lose, "bob")
            .unwrap();
        assert_eq!(catalog.current_labels().unwrap()[0].lose_from_ns, None);
        let marks: Vec<_> = (catalog.label_history(&id).unwrap().into_iter())
            .map(|e| e.lose_from_ns)
            .collect();
        assert_eq!(marks, [Some(4_000_000_000), None]);
        catalog.integrity_check().unwrap();
    }

    #[test]
    fn a_retracted_label_leaves_no_label_and_stays_in_the_history() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, id) = catalog_with_episode(dir.path());
        let error = catalog.retract_label(&id, "pref_1", "ann").unwrap_err();
        assert!(
            error.to_string().contains("has no label for \"pref_1\""),
            "{error}"
        );
        catalog
            .label(&id, "pref_1", LabelOutcome::Win, "ann")
            .unwrap();
        catalog
            .label(&id, "pref_2", LabelOutcome::Lose, "ann")
            .unwrap();
        let retraction = catalog.retract_label(&id, "pref_1", "bob").unwrap();
        assert_eq!(retraction.change, LabelChange::Retracted);
        let current = catalog.current_labels().unwrap();
        assert_eq!(current.len(), 1);
        assert_eq!(current[0].preference, "pref_2");
        let changes: Vec<_> = (catalog.label_history(&id).unwrap().into_iter())
            .map(|e| (e.preference, e.change, e.annotator))
            .collect();
        assert_eq!(
            changes,
            [
                (
                    "pref_1".into(),
                    LabelChange::Labelled(LabelOutcome::Win),
                    "ann".into()
                ),
                (
                    "pref_2".into(),
                    LabelChange::Labelled(LabelOutcome::Lose),
                    "ann".into()
                ),
                ("pref_1".into(), LabelChange::Retracted, "bob".into()),
            ]
        );
        // Twice is refused: there is nothing left to take back.
        assert!(catalog.retract_label(&id, "pref_1", "bob").is_err());
        // Labelled again, it counts again.
        catalog
            .label(&id, "pref_1", LabelOutcome::Lose, "ann")
            .unwrap();
        assert_eq!(catalog.current_labels().unwrap().len(), 2);
    }

    #[test]
    fn unknown_preference_and_episode_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, id) = catalog_with_episode(dir.path());
        let error = catalog
            .label(&id, "pref_9", LabelOutcome::Win, "ann")
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("\"pref_9\"") && error.contains("pref_1, pref_2"),
            "{error}"
        );
        let error = catalog
            .label("no-such-id", "pref_1", LabelOutcome::Win, "ann")
            .unwrap_err()
            .to_string();
        assert!(error.contains("\"no-such-id\""), "{error}");
        assert!(catalog.label_history(&id).unwrap().is_empty());
    }

    #[test]
    fn a_version_7_catalog_reads_with_every_task_a_task_key_and_every_source_typed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        // As crease wrote it before migration 8: `crease recorder bench` recorded task `bench`.
        let raw = Connection::open(&path).unwrap();
        for migration in &MIGRATIONS[..7] {
            raw.execute_batch(migration).unwrap();
        }
        raw.pragma_update(None, "user_version", 7).unwrap();
        let row = |id: &str, garment: &str, task: &str, source: &str| {
            format!(
                "INSERT INTO episodes (id, file, garment, task, preference, operator, source,
                     status, started_at, takeovers)
                 VALUES ('{id}', 'episodes/{id}.mcap', '{garment}', '{task}', NULL, 'ann',
                     '{source}', 'complete', '2026-12-01T10:00:00Z', 0);"
            )
        };
        raw.execute_batch(
            &[
                row("a", "trousers", "trousers/pref_1", "demonstration"),
                row("b", "none", "bench", "demonstration"),
                row("c", "tshirt", "a/b/c", "rollout"),
            ]
            .concat(),
        )
        .unwrap();
        drop(raw);
        let catalog = Catalog::open(&path).unwrap();
        assert_eq!(catalog.schema_version().unwrap(), SCHEMA_VERSION);
        let episodes = catalog.episodes().unwrap();
        let written = humantime::parse_rfc3339("2026-12-01T10:00:00Z").unwrap();
        assert!(episodes.iter().all(|row| row.started_at == written));
        let rows: Vec<(String, TaskKey, EpisodeSource)> = episodes
            .into_iter()
            .map(|row| (row.id, row.task, row.source))
            .collect();
        assert_eq!(
            rows,
            [
                (
                    "a".into(),
                    TaskKey::new("trousers", "pref_1"),
                    EpisodeSource::Demonstration
                ),
                (
                    "b".into(),
                    TaskKey::new("none", "bench"),
                    EpisodeSource::Demonstration
                ),
                (
                    "c".into(),
                    TaskKey::new("tshirt", "a_b_c"),
                    EpisodeSource::Rollout
                ),
            ]
        );
        // The episode files keep what they were written with; reading one gives the same key.
        assert_eq!(crate::task_key("none", "bench"), rows[1].1);
        assert_eq!(crate::task_key("tshirt", "a/b/c"), rows[2].1);
    }

    #[test]
    fn a_version_2_catalog_keeps_every_row_and_label_and_its_discards_become_discarded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        // The catalog as crease wrote it before migration 3: a discarded take marked corrupt.
        let raw = Connection::open(&path).unwrap();
        for migration in &MIGRATIONS[..2] {
            raw.execute_batch(migration).unwrap();
        }
        raw.pragma_update(None, "user_version", 2).unwrap();
        raw.execute_batch(
            "INSERT INTO episodes VALUES ('a', 'episodes/a.mcap', 'trousers', 'trousers/pref_1',
                 'pref_1', 'ann', 'demonstration', 'corrupt', '2026-12-01T10:00:00Z', 2.0, 0, 3,
                 'discarded by the demonstrator; file deleted');
             INSERT INTO episodes VALUES ('b', 'episodes/b.mcap', 'trousers', 'trousers/pref_1',
                 'pref_1', 'ann', 'rollout', 'complete', '2026-12-01T10:01:00Z', 9.5, 1, 4, NULL);
             INSERT INTO episodes VALUES ('c', 'episodes/c.mcap', 'trousers', 'trousers/pref_1',
                 'pref_1', 'ann', 'demonstration', 'corrupt', '2026-12-01T10:02:00Z', NULL, 0,
                 NULL, 'file missing');
             INSERT INTO segments VALUES ('b', 0, 'takeover', 10, 20, 'key', 'released');
             INSERT INTO preferences VALUES ('trousers', 'pref_1', 'legs first');
             INSERT INTO labels (episode_id, garment, preference, outcome, annotator, labelled_at)
                 VALUES ('b', 'trousers', 'pref_1', 'win', 'ann', '2026-12-01T11:00:00Z');",
        )
        .unwrap();
        drop(raw);
        let catalog = Catalog::open(&path).unwrap();
        assert_eq!(catalog.schema_version().unwrap(), SCHEMA_VERSION);
        let statuses: Vec<(String, EpisodeStatus)> = catalog
            .episodes()
            .unwrap()
            .into_iter()
            .map(|row| (row.id, row.status))
            .collect();
        assert_eq!(
            statuses,
            [
                ("a".to_string(), EpisodeStatus::Discarded),
                ("b".to_string(), EpisodeStatus::Complete),
                ("c".to_string(), EpisodeStatus::Corrupt),
            ]
        );
        let b = catalog.episode("b").unwrap();
        assert_eq!((b.duration_s, b.takeovers, b.seed), (Some(9.5), 1, Some(4)));
        assert_eq!(catalog.segments("b").unwrap().len(), 1);
        assert_eq!(catalog.label_history("b").unwrap().len(), 1);
        // Foreign keys are on again once migrated.
        let enforced: i64 = catalog
            .db
            .query_row("PRAGMA foreign_keys", [], |r| r.get(0))
            .unwrap();
        assert_eq!(enforced, 1);
        catalog.mark_discarded("c", "discarded by hand").unwrap();
        assert_eq!(
            catalog.episode("c").unwrap().status,
            EpisodeStatus::Discarded
        );
    }

    #[test]
    fn a_status_is_parsed_by_its_name_or_the_names_are_listed() {
        for status in EpisodeStatus::ALL {
            assert_eq!(status.name().parse::<EpisodeStatus>(), Ok(status));
        }
        let error = "deleted".parse::<EpisodeStatus>().unwrap_err();
        assert!(
            error.contains("complete") && error.contains("discarded"),
            "{error}"
        );
    }

    #[test]
    fn a_catalog_from_a_newer_crease_is_refused_untouched() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        let (catalog, _) = catalog_with_episode(dir.path());
        assert_eq!(catalog.schema_version().unwrap(), SCHEMA_VERSION);
        drop(catalog);
        Connection::open(&path)
            .unwrap()
            .pragma_update(None, "user_version", SCHEMA_VERSION + 1)
            .unwrap();
        let error = Catalog::open(&path).err().expect("refused").to_string();
        assert!(
            error.contains("catalog.sqlite") && error.contains("newer"),
            "{error}"
        );
        let raw = Connection::open(&path).unwrap();
        let episodes: i64 = raw
            .query_row("SELECT COUNT(*) FROM episodes", [], |r| r.get(0))
            .unwrap();
        assert_eq!(episodes, 1);
    }

    #[test]
    fn two_writers_at_once_both_land() {
        let dir = tempfile::tempdir().unwrap();
        let (catalog, id) = catalog_with_episode(dir.path());
        let path = catalog.path().to_path_buf();
        let threads: Vec<_> = ["gui", "cli"]
            .into_iter()
            .map(|who| {
                let (path, id) = (path.clone(), id.clone());
                std::thread::spawn(move || {
                    let catalog = Catalog::open(&path).unwrap();
                    for k in 0..25 {
                        let outcome = if k % 2 == 0 {
                            LabelOutcome::Win
                        } else {
                            LabelOutcome::Lose
                        };
                        catalog.label(&id, "pref_1", outcome, who).unwrap();
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(catalog.label_history(&id).unwrap().len(), 50);
        catalog.integrity_check().unwrap();
    }
}
