//! Resumable stages. Each stage's output is a JSON file under `OUT/stages/`; a stage whose file
//! exists is never run again. A stage made of items (episodes, runs) also keeps every finished
//! item, so a killed run loses at most the item it was in.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// What a running experiment tells its caller.
pub trait ExperimentObserver {
    /// A stage starts (or resumes with `done` of `total` units already kept).
    fn stage_started(&mut self, name: &str, done: usize, total: usize);
    /// `done` of the stage's `total` units are finished.
    fn stage_progress(&mut self, name: &str, done: usize, total: usize);
    /// A stage ended: run now for `seconds`, or kept from an earlier run.
    fn stage_finished(&mut self, name: &str, seconds: f64, kept: bool);
    /// A line for the log.
    fn line(&mut self, line: &str);
}

/// A finished stage's file: what it made and how long it took (over all the runs it took).
#[derive(Debug, Serialize, serde::Deserialize)]
pub struct StageRecord<T> {
    pub seconds: f64,
    pub output: T,
}

/// The stage files of one experiment folder.
#[derive(Debug, Clone)]
pub struct Stages {
    dir: PathBuf,
}

impl Stages {
    /// The stages kept under `out/stages`.
    pub fn new(out: &Path) -> Result<Self> {
        let dir = out.join("stages");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Stages { dir })
    }

    /// The kept output of stage `name`, if it finished.
    pub fn kept<T: DeserializeOwned>(&self, name: &str) -> Result<Option<StageRecord<T>>> {
        read_json(&self.path(name))
    }

    /// Runs `work` as stage `name` unless it finished before; either way returns its output.
    pub fn once<T: Serialize + DeserializeOwned>(
        &self,
        name: &str,
        observer: &mut dyn ExperimentObserver,
        work: impl FnOnce(&mut dyn ExperimentObserver) -> Result<T>,
    ) -> Result<T> {
        if let Some(record) = self.kept::<T>(name)? {
            observer.stage_finished(name, record.seconds, true);
            return Ok(record.output);
        }
        observer.stage_started(name, 0, 1);
        let started = Instant::now();
        let output = work(observer).with_context(|| format!("stage {name}"))?;
        let seconds = started.elapsed().as_secs_f64();
        write_json(
            &self.path(name),
            &StageRecord {
                seconds,
                output: &output,
            },
        )?;
        observer.stage_finished(name, seconds, false);
        Ok(output)
    }

    /// Runs stage `name` as `total` items, `item(k)` making item k, keeping each as it ends;
    /// a resumed stage starts at the first item not kept. A finished stage with fewer items
    /// than `total` (a plan that now needs more, e.g. a sweep added) is extended, never redone.
    pub fn items<T: Serialize + DeserializeOwned>(
        &self,
        name: &str,
        total: usize,
        observer: &mut dyn ExperimentObserver,
        mut item: impl FnMut(usize) -> Result<T>,
    ) -> Result<Vec<T>> {
        let kept = match self.kept::<Vec<T>>(name)? {
            Some(record) if record.output.len() >= total => {
                observer.stage_finished(name, record.seconds, true);
                return Ok(record.output);
            }
            kept => kept,
        };
        let partial = self.dir.join(format!("{name}.partial.json"));
        let in_progress: Option<StageRecord<Vec<T>>> = read_json(&partial)?;
        let mut record = [kept, in_progress]
            .into_iter()
            .flatten()
            .max_by_key(|r| r.output.len())
            .unwrap_or(StageRecord {
                seconds: 0.0,
                output: Vec::new(),
            });
        observer.stage_started(name, record.output.len(), total);
        while record.output.len() < total {
            let started = Instant::now();
            let k = record.output.len();
            record
                .output
                .push(item(k).with_context(|| format!("stage {name}, item {}", k + 1))?);
            record.seconds += started.elapsed().as_secs_f64();
            write_json(&partial, &record)?;
            observer.stage_progress(name, record.output.len(), total);
        }
        write_json(&self.path(name), &record)?;
        // The finished file now holds everything; the partial one (none for no items) only
        // repeats it.
        match std::fs::remove_file(&partial) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("removing {}", partial.display()));
            }
            _ => {}
        }
        observer.stage_finished(name, record.seconds, false);
        Ok(record.output)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.json"))
    }
}

fn read_json<T: DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .with_context(|| format!("{}: not a stage file of this crease", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Writes through a temporary file and a rename, so a killed run never leaves half a file.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Records what the stages report.
    #[derive(Default)]
    pub(crate) struct Log(pub Vec<String>);

    impl ExperimentObserver for Log {
        fn stage_started(&mut self, name: &str, done: usize, total: usize) {
            self.0.push(format!("start {name} {done}/{total}"));
        }
        fn stage_progress(&mut self, name: &str, done: usize, total: usize) {
            self.0.push(format!("{name} {done}/{total}"));
        }
        fn stage_finished(&mut self, name: &str, _: f64, kept: bool) {
            self.0
                .push(format!("{} {name}", if kept { "kept" } else { "done" }));
        }
        fn line(&mut self, _: &str) {}
    }

    #[test]
    fn a_finished_stage_is_not_run_again() {
        let dir = tempfile::tempdir().unwrap();
        let stages = Stages::new(dir.path()).unwrap();
        let mut log = Log::default();
        let mut runs = 0;
        for _ in 0..2 {
            let out: u32 = stages
                .once("train", &mut log, |_| {
                    runs += 1;
                    Ok(7)
                })
                .unwrap();
            assert_eq!(out, 7);
        }
        assert_eq!(runs, 1);
        assert_eq!(log.0, ["start train 0/1", "done train", "kept train"]);
    }

    #[test]
    fn a_failed_item_stage_resumes_after_its_last_kept_item() {
        let dir = tempfile::tempdir().unwrap();
        let stages = Stages::new(dir.path()).unwrap();
        let mut log = Log::default();
        let mut made = Vec::new();
        let error = stages
            .items("demos", 4, &mut log, |k| {
                if k == 2 {
                    anyhow::bail!("the simulator stopped");
                }
                made.push(k);
                Ok(k * 10)
            })
            .unwrap_err();
        assert!(format!("{error:#}").contains("stage demos, item 3: the simulator stopped"));
        assert!(stages.kept::<Vec<usize>>("demos").unwrap().is_none());

        let out = stages
            .items("demos", 4, &mut log, |k| {
                made.push(k);
                Ok(k * 10)
            })
            .unwrap();
        assert_eq!(out, [0, 10, 20, 30]);
        assert_eq!(
            made,
            [0, 1, 2, 3],
            "items 0 and 1 were kept, not made again"
        );
        assert!(log.0.contains(&"start demos 2/4".to_string()));
        assert!(!dir.path().join("stages/demos.partial.json").exists());

        // A plan that needs more items extends the finished stage from where it ended.
        let more = stages
            .items("demos", 6, &mut log, |k| {
                made.push(k);
                Ok(k * 10)
            })
            .unwrap();
        assert_eq!(more, [0, 10, 20, 30, 40, 50]);
        assert_eq!(made, [0, 1, 2, 3, 4, 5]);
        assert!(log.0.contains(&"start demos 4/6".to_string()));
        let fewer: Vec<usize> = stages
            .items("demos", 2, &mut log, |_| unreachable!())
            .unwrap();
        assert_eq!(fewer.len(), 6, "a finished stage keeps every item it made");

        // A stage of no items (a plan that asks for no takeovers) finishes at once.
        let none: Vec<usize> = stages.items("none", 0, &mut log, |_| Ok(1)).unwrap();
        assert!(none.is_empty());
        assert!(stages.kept::<Vec<usize>>("none").unwrap().is_some());
    }
}
