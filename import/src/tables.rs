//! The parquet tables of a LeRobot dataset: the episodes table (one row per episode, read by
//! position, as LeRobot reads it) and the data files (one row per frame).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rig::ACTION_DIM;

use crate::mapping::Layout;
use crate::{ImportError, Result, invalid, io_at};

/// One row of the episodes table.
#[derive(Debug, Clone)]
pub struct EpisodeEntry {
    pub index: i64,
    /// The first of its tasks.
    pub task: Option<String>,
    pub length: usize,
    pub data: FileIndex,
    /// Its rows' global `index` range, `to` exclusive.
    pub from_index: i64,
    pub to_index: i64,
    /// Per video key, where its frames are.
    pub videos: BTreeMap<String, VideoSpan>,
    pub crease: CreaseColumns,
}

/// `chunk-CCC/file-FFF` of a data or video file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FileIndex {
    pub chunk: i64,
    pub file: i64,
}

/// An episode's frames in a video file: frame k at `from_s + k / fps`.
#[derive(Debug, Clone, Copy)]
pub struct VideoSpan {
    pub file: FileIndex,
    pub from_s: f64,
}

/// The `crease/` columns of a crease export; all `None` in other datasets.
#[derive(Debug, Clone, Default)]
pub struct CreaseColumns {
    pub id: Option<String>,
    pub task: Option<String>,
    pub source: Option<String>,
    pub operator: Option<String>,
    pub started_at: Option<String>,
    pub seed: Option<i64>,
    pub preference: Option<String>,
    pub label: Option<String>,
    pub lose_from_ns: Option<i64>,
}

/// One episode's frames from the data table, in frame order.
#[derive(Debug, Clone, Default)]
pub struct EpisodeRows {
    /// Per frame, crease's arms' state (`rig::ACTION_DIM` numbers) or another robot's.
    pub states: Vec<Vec<f64>>,
    /// Per frame, the action, in the state's layout.
    pub actions: Vec<Vec<f64>>,
    /// Per frame, each landmark's x, y, z.
    pub landmarks: Option<Vec<Vec<[f64; 3]>>>,
    /// Per frame, whether a person had control.
    pub intervention: Option<Vec<bool>>,
}

/// The data files, each read once while episodes come from it.
pub struct DataFiles {
    root: PathBuf,
    layout: Layout,
    open: Option<(FileIndex, PathBuf, Vec<RecordBatch>)>,
}

impl FileIndex {
    /// LeRobot's path template: `FOLDER/chunk-{chunk:03}/file-{file:03}.EXT`.
    pub fn path_in(self, folder: &Path, extension: &str) -> PathBuf {
        (folder.join(format!("chunk-{:03}", self.chunk)))
            .join(format!("file-{:03}.{extension}", self.file))
    }
}

impl EpisodeRows {
    pub fn len(&self) -> usize {
        self.states.len()
    }
}

/// Every episode of the dataset at `root`, in the episodes table's order.
pub fn read_episodes(root: &Path, layout: &Layout) -> Result<Vec<EpisodeEntry>> {
    let folder = root.join("meta").join("episodes");
    let mut entries = Vec::new();
    for path in files_under(&folder, "parquet")? {
        for batch in read_batches(&path)? {
            entries.extend(episode_rows(&Table::new(&path, &batch), layout)?);
        }
    }
    if entries.is_empty() {
        return Err(invalid(&folder, "holds no episode"));
    }
    Ok(entries)
}

fn episode_rows(table: &Table, layout: &Layout) -> Result<Vec<EpisodeEntry>> {
    let index = table.ints("episode_index")?;
    let lengths = table.ints("length")?;
    let (chunks, files) = (
        table.ints("data/chunk_index")?,
        table.ints("data/file_index")?,
    );
    let (from, to) = (
        table.ints("dataset_from_index")?,
        table.ints("dataset_to_index")?,
    );
    let tasks = table.first_texts("tasks")?;
    let mut videos = Vec::new();
    for camera in &layout.cameras {
        let column = |part: &str| format!("videos/{}/{part}", camera.key);
        videos.push((
            camera.key.clone(),
            table.ints(&column("chunk_index"))?,
            table.ints(&column("file_index"))?,
            table.floats(&column("from_timestamp"))?,
        ));
    }
    let text = |name| table.optional_texts(name);
    let int = |name| table.optional_ints(name);
    let (ids, crease_tasks, sources) = (
        text("crease/episode_id")?,
        text("crease/task")?,
        text("crease/source")?,
    );
    let (operators, started, preferences, labels) = (
        text("crease/operator")?,
        text("crease/started_at")?,
        text("crease/preference")?,
        text("crease/label")?,
    );
    let (seeds, lose_from) = (int("crease/seed")?, int("crease/lose_from_ns")?);
    let at = |column: &[Option<String>], row: usize| column.get(row).cloned().flatten();
    let mut entries = Vec::with_capacity(index.len());
    for row in 0..index.len() {
        let length = usize::try_from(lengths[row]).map_err(|_| {
            table.error(format!(
                "episode {} has length {}",
                index[row], lengths[row]
            ))
        })?;
        entries.push(EpisodeEntry {
            index: index[row],
            task: tasks[row].clone(),
            length,
            data: FileIndex {
                chunk: chunks[row],
                file: files[row],
            },
            from_index: from[row],
            to_index: to[row],
            videos: (videos.iter())
                .map(|(key, chunk, file, from_s)| {
                    let file = FileIndex {
                        chunk: chunk[row],
                        file: file[row],
                    };
                    let span = VideoSpan {
                        file,
                        from_s: from_s[row],
                    };
                    (key.clone(), span)
                })
                .collect(),
            crease: CreaseColumns {
                id: at(&ids, row),
                task: at(&crease_tasks, row),
                source: at(&sources, row),
                operator: at(&operators, row),
                started_at: at(&started, row),
                seed: seeds.get(row).copied().flatten(),
                preference: at(&preferences, row),
                label: at(&labels, row),
                lose_from_ns: lose_from.get(row).copied().flatten(),
            },
        });
    }
    Ok(entries)
}

impl DataFiles {
    pub fn new(root: &Path, layout: &Layout) -> DataFiles {
        DataFiles {
            root: root.to_path_buf(),
            layout: layout.clone(),
            open: None,
        }
    }

    /// The episode's rows, checked against its length.
    pub fn episode(&mut self, entry: &EpisodeEntry) -> Result<EpisodeRows> {
        if self
            .open
            .as_ref()
            .is_none_or(|(file, ..)| *file != entry.data)
        {
            let path = entry.data.path_in(&self.root.join("data"), "parquet");
            let batches = read_batches(&path)?;
            self.open = Some((entry.data, path, batches));
        }
        let (_, path, batches) = self.open.as_ref().expect("opened above");
        let mut frames: Vec<(i64, EpisodeRows)> = Vec::new();
        for batch in batches {
            let table = Table::new(path, batch);
            let global = table.ints("index")?;
            let rows: Vec<usize> = (0..global.len())
                .filter(|&r| (entry.from_index..entry.to_index).contains(&global[r]))
                .collect();
            if !rows.is_empty() {
                frames.push((global[rows[0]], self.rows(&table, &rows)?));
            }
        }
        frames.sort_by_key(|(first, _)| *first);
        let mut episode = EpisodeRows::default();
        for (_, part) in frames {
            episode.append(part);
        }
        if episode.len() != entry.length {
            return Err(invalid(
                path,
                format!(
                    "episode {} has {} rows here (index {}..{}) but length {} in the episodes table",
                    entry.index,
                    episode.len(),
                    entry.from_index,
                    entry.to_index,
                    entry.length
                ),
            ));
        }
        Ok(episode)
    }

    fn rows(&self, table: &Table, rows: &[usize]) -> Result<EpisodeRows> {
        let robot = self.layout.foreign_robot.as_ref();
        let widths = robot.map_or((ACTION_DIM, ACTION_DIM), |r| {
            (r.state_names.len(), r.action_names.len())
        });
        let vectors = |key: &str, width: usize| -> Result<Vec<Vec<f64>>> {
            let vectors = table.vectors(key, rows)?;
            match vectors.iter().find(|v| v.len() != width) {
                Some(v) => Err(table.error(format!(
                    "`{key}` has {} values in a row, not {width}",
                    v.len()
                ))),
                None => Ok(vectors),
            }
        };
        let landmarks = match &self.layout.environment {
            Some(environment) => Some(
                (table.vectors(&environment.key, rows)?.into_iter())
                    .map(|v| v.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
                    .collect(),
            ),
            None => None,
        };
        let intervention = match &self.layout.intervention {
            Some(flag) => Some(table.flags(&flag.key, flag.is_bool, rows)?),
            None => None,
        };
        Ok(EpisodeRows {
            states: vectors(&self.layout.state, widths.0)?,
            actions: vectors(&self.layout.action, widths.1)?,
            landmarks,
            intervention,
        })
    }
}

impl EpisodeRows {
    fn append(&mut self, part: EpisodeRows) {
        self.states.extend(part.states);
        self.actions.extend(part.actions);
        if let Some(landmarks) = part.landmarks {
            self.landmarks.get_or_insert_default().extend(landmarks);
        }
        if let Some(flags) = part.intervention {
            self.intervention.get_or_insert_default().extend(flags);
        }
    }
}

/// A parquet batch with its file, whose columns are read by name with errors naming both.
struct Table<'a> {
    path: &'a Path,
    batch: &'a RecordBatch,
}

impl<'a> Table<'a> {
    fn new(path: &'a Path, batch: &'a RecordBatch) -> Self {
        Table { path, batch }
    }

    fn error(&self, detail: String) -> ImportError {
        invalid(self.path, detail)
    }

    fn column(&self, name: &str) -> Result<&ArrayRef> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| self.error(format!("has no column `{name}`")))
    }

    fn wrong_type(&self, name: &str, array: &dyn Array, wanted: &str) -> ImportError {
        self.error(format!(
            "column `{name}` is {}, not {wanted}",
            array.data_type()
        ))
    }

    fn ints(&self, name: &str) -> Result<Vec<i64>> {
        let array = self.column(name)?;
        if let Some(ints) = array.as_primitive_opt::<Int64Type>() {
            return Ok(ints.values().to_vec());
        }
        match array.as_primitive_opt::<Int32Type>() {
            Some(ints) => Ok(ints.values().iter().map(|&v| v as i64).collect()),
            None => Err(self.wrong_type(name, array, "integers")),
        }
    }

    fn floats(&self, name: &str) -> Result<Vec<f64>> {
        let array = self.column(name)?;
        if let Some(floats) = array.as_primitive_opt::<Float64Type>() {
            return Ok(floats.values().to_vec());
        }
        match array.as_primitive_opt::<Float32Type>() {
            Some(floats) => Ok(floats.values().iter().map(|&v| v as f64).collect()),
            None => Err(self.wrong_type(name, array, "numbers")),
        }
    }

    /// A text column that may be missing (the `crease/` columns of other datasets).
    fn optional_texts(&self, name: &str) -> Result<Vec<Option<String>>> {
        let Some(array) = self.batch.column_by_name(name) else {
            return Ok(Vec::new());
        };
        let strings =
            (array.as_string_opt::<i32>()).ok_or_else(|| self.wrong_type(name, array, "text"))?;
        Ok(strings.iter().map(|s| s.map(String::from)).collect())
    }

    fn optional_ints(&self, name: &str) -> Result<Vec<Option<i64>>> {
        let Some(array) = self.batch.column_by_name(name) else {
            return Ok(Vec::new());
        };
        let ints = (array.as_primitive_opt::<Int64Type>())
            .ok_or_else(|| self.wrong_type(name, array, "int64"))?;
        Ok(ints.iter().collect())
    }

    /// The first string of each row of a `list<string>` column.
    fn first_texts(&self, name: &str) -> Result<Vec<Option<String>>> {
        let array = self.column(name)?;
        let lists = (array.as_list_opt::<i32>())
            .ok_or_else(|| self.wrong_type(name, array, "a list of texts"))?;
        (0..lists.len())
            .map(|row| {
                let list = lists.value(row);
                let strings = (list.as_string_opt::<i32>())
                    .ok_or_else(|| self.wrong_type(name, list.as_ref(), "a list of texts"))?;
                Ok((!strings.is_empty() && strings.is_valid(0)).then(|| strings.value(0).into()))
            })
            .collect()
    }

    /// The chosen rows of a vector column (fixed-size or variable lists of floats).
    fn vectors(&self, name: &str, rows: &[usize]) -> Result<Vec<Vec<f64>>> {
        let array = self.column(name)?;
        let row_values = |row: usize| -> Option<ArrayRef> {
            match array.data_type() {
                DataType::FixedSizeList(..) => Some(array.as_fixed_size_list().value(row)),
                DataType::List(_) => Some(array.as_list::<i32>().value(row)),
                _ => None,
            }
        };
        rows.iter()
            .map(|&row| {
                let values = row_values(row)
                    .ok_or_else(|| self.wrong_type(name, array, "a list of floats"))?;
                if let Some(floats) = values.as_primitive_opt::<Float32Type>() {
                    return Ok(floats.values().iter().map(|&v| v as f64).collect());
                }
                (values.as_primitive_opt::<Float64Type>())
                    .map(|floats| floats.values().to_vec())
                    .ok_or_else(|| self.wrong_type(name, values.as_ref(), "a list of floats"))
            })
            .collect()
    }

    /// The chosen rows of a bool column, or of a number column (nonzero is true).
    fn flags(&self, name: &str, is_bool: bool, rows: &[usize]) -> Result<Vec<bool>> {
        if is_bool {
            let array = self.column(name)?;
            let flags =
                (array.as_boolean_opt()).ok_or_else(|| self.wrong_type(name, array, "bool"))?;
            return Ok(rows.iter().map(|&r| flags.value(r)).collect());
        }
        // A scalar may be stored as a one-element list.
        let numbers = match self.column(name)?.data_type() {
            DataType::FixedSizeList(..) | DataType::List(_) => {
                self.vectors(name, rows)?.iter().map(|v| v[0]).collect()
            }
            _ => {
                let all = self.floats(name)?;
                rows.iter().map(|&r| all[r]).collect::<Vec<_>>()
            }
        };
        Ok(numbers.into_iter().map(|v| v != 0.0).collect())
    }
}

/// Every batch of a parquet file.
pub(crate) fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let parquet = |source| ImportError::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_at(path))?;
    let reader = (ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet)?)
        .build()
        .map_err(parquet)?;
    reader
        .map(|batch| batch.map_err(|e| parquet(e.into())))
        .collect()
}

/// `FOLDER/*/*.EXT`, sorted by path, as LeRobot globs its tables.
pub(crate) fn files_under(folder: &Path, extension: &str) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for chunk in std::fs::read_dir(folder).map_err(io_at(folder))? {
        let chunk = chunk.map_err(io_at(folder))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for file in std::fs::read_dir(&chunk).map_err(io_at(&chunk))? {
            let file = file.map_err(io_at(&chunk))?.path();
            if file.extension().is_some_and(|e| e == extension) {
                files.push(file);
            }
        }
    }
    files.sort();
    Ok(files)
}
