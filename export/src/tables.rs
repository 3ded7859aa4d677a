//! The writer that puts an export together, episode by episode: the data table with one row
//! group per episode, the camera videos, and at the end the episodes and tasks tables, the
//! statistics and `info.json`.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use recorder::LabelOutcome;
use serde_json::json;

use crate::columns::{Column, EpisodePlace, Layout, Values, video_key};
use crate::frames::EpisodeFrames;
use crate::select::ChosenEpisode;
use crate::stats::{FeatureStats, ImageStats};
use crate::video::{CameraVideo, VideoSpan};
use crate::{ExportError, ExportSummary, Result, info, io_at};

/// A new data file is started past this size (LeRobot's `data_files_size_in_mb`).
pub const DATA_FILE_MB: u64 = 100;

/// Files per chunk folder (LeRobot's `chunks_size`).
pub const CHUNK_SIZE: usize = 1000;

/// A file's place among its kind's files: `chunk-CCC/file-FFF`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FileIndex(usize);

/// Puts an export together under `root`.
pub struct LeRobotWriter {
    root: PathBuf,
    fps: u32,
    landmarks: bool,
    /// Fixed by the first episode.
    layout: Option<Layout>,
    data: Option<DataFile>,
    data_index: FileIndex,
    videos: Vec<CameraVideo>,
    episodes: Vec<EpisodeEntry>,
    tasks: Vec<String>,
    stats: BTreeMap<&'static str, FeatureStats>,
    image_stats: Vec<ImageStats>,
    frames: usize,
}

struct DataFile {
    path: PathBuf,
    schema: SchemaRef,
    writer: ArrowWriter<File>,
}

/// What the episodes table records of one episode.
struct EpisodeEntry {
    /// The catalog's row, whose metadata the `crease/` columns carry for an import.
    row: recorder::EpisodeRow,
    task_index: usize,
    length: usize,
    first_index: usize,
    preference: Option<String>,
    label: Option<LabelOutcome>,
    lose_from_ns: Option<u64>,
    data: FileIndex,
    videos: Vec<VideoSpan>,
}

impl FileIndex {
    pub fn chunk(self) -> usize {
        self.0 / CHUNK_SIZE
    }

    pub fn file(self) -> usize {
        self.0 % CHUNK_SIZE
    }

    pub fn next(self) -> FileIndex {
        FileIndex(self.0 + 1)
    }

    /// LeRobot's path template: `FOLDER/chunk-{chunk:03}/file-{file:03}.EXT`.
    pub fn path_in(self, folder: &Path, extension: &str) -> PathBuf {
        (folder.join(format!("chunk-{:03}", self.chunk())))
            .join(format!("file-{:03}.{extension}", self.file()))
    }
}

impl LeRobotWriter {
    pub fn new(root: &Path, fps: u32, landmarks: bool) -> LeRobotWriter {
        LeRobotWriter {
            root: root.to_path_buf(),
            fps,
            landmarks,
            layout: None,
            data: None,
            data_index: FileIndex::default(),
            videos: Vec::new(),
            episodes: Vec::new(),
            tasks: Vec::new(),
            stats: BTreeMap::new(),
            image_stats: Vec::new(),
            frames: 0,
        }
    }

    /// Writes one episode's rows and video frames.
    pub fn append(&mut self, episode: &ChosenEpisode, frames: EpisodeFrames) -> Result<()> {
        let layout = self.layout_for(&episode.row.id, &frames)?;
        let task_index = match self.tasks.iter().position(|t| *t == episode.task) {
            Some(index) => index,
            None => {
                self.tasks.push(episode.task.clone());
                self.tasks.len() - 1
            }
        };
        let place = EpisodePlace {
            episode_index: self.episodes.len() as i64,
            first_index: self.frames as i64,
            task_index: task_index as i64,
            label: episode.label,
            lose_from_ns: episode.lose_from_ns,
            fps: self.fps,
        };
        let columns = layout.columns();
        let values: Vec<Values> = columns.iter().map(|c| c.values(&frames, &place)).collect();
        for (column, values) in columns.iter().zip(&values) {
            let stats = self.stats.entry(column.key()).or_default();
            values.rows().for_each(|row| stats.push(&row));
        }
        self.write_rows(&layout, &columns, &values)?;
        let mut videos = Vec::with_capacity(layout.cameras.len());
        for (camera, images) in frames.images.iter().enumerate() {
            self.image_stats[camera].push_episode(images);
            videos.push(self.videos[camera].append(images)?);
        }
        self.episodes.push(EpisodeEntry {
            row: episode.row.clone(),
            task_index,
            length: frames.len(),
            first_index: self.frames,
            preference: episode.preference.clone(),
            label: episode.label,
            lose_from_ns: episode.lose_from_ns,
            data: self.data_index,
            videos,
        });
        self.frames += frames.len();
        Ok(())
    }

    /// Closes every file and writes the metadata; the export is then complete.
    pub fn finish(mut self) -> Result<ExportSummary> {
        let layout = self
            .layout
            .clone()
            .expect("at least one episode was appended");
        if let Some(data) = self.data.take() {
            data.close()?;
        }
        for video in &mut self.videos {
            video.close()?;
        }
        let meta = self.root.join("meta");
        self.write_episodes(
            &layout,
            &FileIndex::default().path_in(&meta.join("episodes"), "parquet"),
        )?;
        self.write_tasks(&meta.join("tasks.parquet"))?;
        let mut stats = serde_json::Map::new();
        for (key, feature) in &self.stats {
            stats.insert(key.to_string(), feature.to_json());
        }
        for (camera, image) in layout.cameras.iter().zip(&self.image_stats) {
            stats.insert(video_key(camera), image.to_json());
        }
        write_json(&meta.join("stats.json"), &serde_json::Value::Object(stats))?;
        let totals = info::Totals {
            episodes: self.episodes.len(),
            frames: self.frames,
            tasks: self.tasks.len(),
        };
        write_json(
            &meta.join("info.json"),
            &info::info_json(&layout, self.fps, &totals),
        )?;
        Ok(ExportSummary {
            out: self.root.clone(),
            episodes: self.episodes.len(),
            frames: self.frames,
            cameras: layout.cameras.clone(),
            tasks: self.tasks.clone(),
        })
    }

    /// The first episode fixes the layout; every later one must share it.
    fn layout_for(&mut self, id: &str, frames: &EpisodeFrames) -> Result<Layout> {
        let environment = frames.environment_names().filter(|_| self.landmarks);
        let layout = Layout::of(frames, environment)?;
        match &self.layout {
            Some(first) if *first != layout => Err(ExportError::Episode {
                id: id.to_string(),
                detail: format!(
                    "has {} while the export's first episode has {}; export them separately \
                     with --episodes",
                    describe(&layout),
                    describe(first)
                ),
            }),
            Some(_) => Ok(layout),
            None => {
                let videos = self.root.join("videos");
                self.videos = (layout.video_keys().iter())
                    .map(|key| CameraVideo::new(videos.join(key), self.fps))
                    .collect();
                self.image_stats = vec![ImageStats::default(); layout.cameras.len()];
                self.layout = Some(layout.clone());
                Ok(layout)
            }
        }
    }

    fn write_rows(&mut self, layout: &Layout, columns: &[Column], values: &[Values]) -> Result<()> {
        if self
            .data
            .as_ref()
            .is_some_and(|d| d.writer.bytes_written() as u64 > DATA_FILE_MB << 20)
        {
            self.data.take().expect("checked").close()?;
            self.data_index = self.data_index.next();
        }
        let data = match &mut self.data {
            Some(data) => data,
            None => {
                let path = self.data_index.path_in(&self.root.join("data"), "parquet");
                let fields = (columns.iter())
                    .map(|c| Field::new(c.key(), c.arrow_type(layout), false))
                    .collect::<Vec<_>>();
                self.data
                    .insert(DataFile::create(path, Arc::new(Schema::new(fields)))?)
            }
        };
        let arrays = values.iter().map(Values::to_array).collect();
        let batch = RecordBatch::try_new(data.schema.clone(), arrays)
            .expect("the columns' arrays have the columns' types and the episode's length");
        // One row group per episode, as LeRobot writes them.
        let parquet = |source| ExportError::Parquet {
            path: data.path.clone(),
            source,
        };
        data.writer.write(&batch).map_err(parquet)?;
        data.writer.flush().map_err(parquet)
    }

    fn write_episodes(&self, layout: &Layout, path: &Path) -> Result<()> {
        let ints = |f: &dyn Fn(&EpisodeEntry) -> usize| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(
                self.episodes.iter().map(|e| f(e) as i64),
            ))
        };
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for episode in &self.episodes {
            tasks.append_value([Some(&self.tasks[episode.task_index])]);
        }
        let mut columns: Vec<(String, ArrayRef)> = vec![
            (
                "episode_index".into(),
                Arc::new(Int64Array::from_iter_values(0..self.episodes.len() as i64)),
            ),
            ("tasks".into(), Arc::new(tasks.finish())),
            ("length".into(), ints(&|e| e.length)),
            ("data/chunk_index".into(), ints(&|e| e.data.chunk())),
            ("data/file_index".into(), ints(&|e| e.data.file())),
            ("dataset_from_index".into(), ints(&|e| e.first_index)),
            (
                "dataset_to_index".into(),
                ints(&|e| e.first_index + e.length),
            ),
        ];
        for (camera, key) in layout.video_keys().iter().enumerate() {
            let seconds = |f: &dyn Fn(&VideoSpan) -> f64| -> ArrayRef {
                Arc::new(Float64Array::from_iter_values(
                    self.episodes.iter().map(|e| f(&e.videos[camera])),
                ))
            };
            columns.push((
                format!("videos/{key}/chunk_index"),
                ints(&|e| e.videos[camera].file.chunk()),
            ));
            columns.push((
                format!("videos/{key}/file_index"),
                ints(&|e| e.videos[camera].file.file()),
            ));
            columns.push((
                format!("videos/{key}/from_timestamp"),
                seconds(&|v| v.from_s),
            ));
            columns.push((format!("videos/{key}/to_timestamp"), seconds(&|v| v.to_s)));
        }
        columns.push(("meta/episodes/chunk_index".into(), ints(&|_| 0)));
        columns.push(("meta/episodes/file_index".into(), ints(&|_| 0)));
        columns.extend(self.crease_columns());
        write_table(path, columns, HashMap::new())
    }

    /// What `crease dataset import` needs to give back the same episodes and labels.
    fn crease_columns(&self) -> Vec<(String, ArrayRef)> {
        let texts = |f: &dyn Fn(&EpisodeEntry) -> Option<String>| -> ArrayRef {
            Arc::new(StringArray::from_iter(self.episodes.iter().map(f)))
        };
        let numbers = |f: &dyn Fn(&EpisodeEntry) -> Option<i64>| -> ArrayRef {
            Arc::new(Int64Array::from_iter(self.episodes.iter().map(f)))
        };
        vec![
            (
                "crease/episode_id".into(),
                texts(&|e| Some(e.row.id.clone())),
            ),
            (
                "crease/task".into(),
                texts(&|e| Some(e.row.task.to_string())),
            ),
            (
                "crease/source".into(),
                texts(&|e| Some(e.row.source.name().into())),
            ),
            (
                "crease/operator".into(),
                texts(&|e| Some(e.row.operator.clone())),
            ),
            (
                "crease/started_at".into(),
                texts(&|e| Some(recorder::rfc3339(e.row.started_at))),
            ),
            ("crease/seed".into(), numbers(&|e| e.row.seed)),
            ("crease/preference".into(), texts(&|e| e.preference.clone())),
            (
                "crease/label".into(),
                texts(&|e| e.label.map(|l| l.name().into())),
            ),
            (
                "crease/lose_from_ns".into(),
                numbers(&|e| e.lose_from_ns.map(|ns| ns as i64)),
            ),
        ]
    }

    fn write_tasks(&self, path: &Path) -> Result<()> {
        let columns: Vec<(String, ArrayRef)> = vec![
            (
                "task_index".into(),
                Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
            ),
            (
                "task".into(),
                Arc::new(StringArray::from_iter_values(&self.tasks)),
            ),
        ];
        // LeRobot reads the task as the row's pandas index: without this the task is a number.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null},
            ],
            "creator": {"library": "crease", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.3.3",
        });
        write_table(
            path,
            columns,
            [("pandas".to_string(), pandas.to_string())].into(),
        )
    }
}

impl DataFile {
    fn create(path: PathBuf, schema: SchemaRef) -> Result<DataFile> {
        let writer = ArrowWriter::try_new(create_file(&path)?, schema.clone(), Some(properties()))
            .map_err(|source| ExportError::Parquet {
                path: path.clone(),
                source,
            })?;
        Ok(DataFile {
            path,
            schema,
            writer,
        })
    }

    fn close(self) -> Result<()> {
        let file = self
            .writer
            .into_inner()
            .map_err(|source| ExportError::Parquet {
                path: self.path.clone(),
                source,
            })?;
        file.sync_all().map_err(|source| ExportError::Io {
            path: self.path,
            source,
        })
    }
}

/// Snappy, as LeRobot writes its tables.
fn properties() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build()
}

/// Writes a small table in one go; `metadata` goes into its schema, where pyarrow reads it.
fn write_table(
    path: &Path,
    columns: Vec<(String, ArrayRef)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let batch = RecordBatch::try_from_iter(columns).expect("columns of one length");
    let schema = Arc::new(batch.schema().as_ref().clone().with_metadata(metadata));
    let batch = batch.with_schema(schema.clone()).expect("the same fields");
    let parquet = |source| ExportError::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let mut writer =
        ArrowWriter::try_new(create_file(path)?, schema, Some(properties())).map_err(parquet)?;
    writer.write(&batch).map_err(parquet)?;
    let file = writer.into_inner().map_err(parquet)?;
    file.sync_all().map_err(io_at(path))
}

fn create_file(path: &Path) -> Result<File> {
    std::fs::create_dir_all(path.parent().expect("a file in a folder")).map_err(io_at(path))?;
    File::create(path).map_err(io_at(path))
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("JSON values serialise");
    std::fs::write(path, text).map_err(io_at(path))
}

fn describe(layout: &Layout) -> String {
    let landmarks = match &layout.environment_names {
        Some(names) => format!("{} landmark coordinates", names.len()),
        None => "no landmarks".into(),
    };
    format!(
        "cameras {} at {}x{} and {landmarks}",
        layout.cameras.join(", "),
        layout.width,
        layout.height
    )
}
