//! The data table's columns: each one's LeRobot feature (dtype, shape, names), its Arrow type,
//! and its values for one episode. Features and columns come from this one list, so they agree.

use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, types::Float32Type,
};
use arrow_schema::{DataType, Field};
use recorder::LabelOutcome;
use serde_json::{Value, json};

use crate::frames::EpisodeFrames;
use crate::{ExportError, Result};

/// What every episode of an export shares, fixed by the first one.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
    /// Names of the flattened landmark coordinates, when the episodes have landmarks.
    pub environment_names: Option<Vec<String>>,
}

/// A column of the data table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Column {
    Action,
    Label,
    Losing,
    EpisodeIndex,
    FrameIndex,
    Index,
    Intervention,
    Environment,
    State,
    TaskIndex,
    Timestamp,
}

/// One episode's place in the export, which the index columns need.
#[derive(Debug, Clone, Copy)]
pub struct EpisodePlace {
    pub episode_index: i64,
    /// Global index of its first frame.
    pub first_index: i64,
    pub task_index: i64,
    pub label: Option<LabelOutcome>,
    /// A loss's lose-from mark, nanoseconds from the episode's start.
    pub lose_from_ns: Option<u64>,
    pub fps: u32,
}

/// One column's values for one episode.
pub enum Values {
    Vectors { width: usize, values: Vec<f32> },
    Floats(Vec<f32>),
    Ints(Vec<i64>),
    Bools(Vec<bool>),
}

impl Layout {
    /// The layout of an episode's frames. H.264 in 4:2:0 needs even image sides, and OpenH264
    /// pictures of at least 16x16.
    pub fn of(frames: &EpisodeFrames, environment_names: Option<Vec<String>>) -> Result<Layout> {
        let first = frames.images.first().and_then(|c| c.first());
        let (width, height) = first.map_or((0, 0), |i| (i.width, i.height));
        let problem = match (width, height) {
            (w, h) if w % 2 == 1 || h % 2 == 1 => Some("needs even sides"),
            (w, h) if w < 16 || h < 16 => Some("needs at least 16x16"),
            _ => None,
        };
        if let Some(problem) = problem {
            return Err(ExportError::Invalid {
                what: "image size".into(),
                detail: format!(
                    "{width}x{height}: H.264 video {problem}; export at another image size"
                ),
            });
        }
        Ok(Layout {
            cameras: frames.cameras.clone(),
            width,
            height,
            environment_names,
        })
    }

    /// The data table's columns, sorted by key: the order of `info.json`'s features too.
    pub fn columns(&self) -> Vec<Column> {
        let mut columns = vec![
            Column::Action,
            Column::Label,
            Column::Losing,
            Column::EpisodeIndex,
            Column::FrameIndex,
            Column::Index,
            Column::Intervention,
            Column::State,
            Column::TaskIndex,
            Column::Timestamp,
        ];
        if self.environment_names.is_some() {
            columns.push(Column::Environment);
        }
        columns.sort_by_key(|c| c.key());
        columns
    }

    /// The video features' keys, in camera order.
    pub fn video_keys(&self) -> Vec<String> {
        self.cameras.iter().map(|c| video_key(c)).collect()
    }
}

/// The feature key of a camera's video.
pub fn video_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

impl Column {
    pub fn key(self) -> &'static str {
        match self {
            Column::Action => "action",
            Column::Label => "crease.label",
            Column::Losing => "crease.losing",
            Column::EpisodeIndex => "episode_index",
            Column::FrameIndex => "frame_index",
            Column::Index => "index",
            Column::Intervention => "intervention",
            Column::Environment => "observation.environment_state",
            Column::State => "observation.state",
            Column::TaskIndex => "task_index",
            Column::Timestamp => "timestamp",
        }
    }

    /// Per-frame values: a vector's length, 1 for a scalar.
    fn width(self, layout: &Layout) -> usize {
        match self {
            Column::Action | Column::State => rig::ACTION_DIM,
            Column::Environment => layout.environment_names.as_ref().map_or(0, Vec::len),
            _ => 1,
        }
    }

    /// The column's entry in `info.json`'s features.
    pub fn feature(self, layout: &Layout) -> Value {
        let names = match self {
            Column::Action | Column::State => json!(rig::VECTOR_NAMES),
            Column::Environment => json!(layout.environment_names),
            _ => Value::Null,
        };
        let dtype = match self.arrow_type(layout) {
            DataType::Boolean => "bool",
            DataType::Int64 => "int64",
            _ => "float32",
        };
        json!({"dtype": dtype, "shape": [self.width(layout)], "names": names})
    }

    /// A scalar feature is a plain column, a vector one a fixed-size list.
    pub fn arrow_type(self, layout: &Layout) -> DataType {
        match self {
            Column::Action | Column::State | Column::Environment => DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, true)),
                self.width(layout) as i32,
            ),
            Column::Timestamp => DataType::Float32,
            Column::Intervention | Column::Losing => DataType::Boolean,
            _ => DataType::Int64,
        }
    }

    /// The column's values for one episode.
    pub fn values(self, frames: &EpisodeFrames, place: &EpisodePlace) -> Values {
        let n = frames.len() as i64;
        let flat = |vectors: &[[f32; rig::ACTION_DIM]]| Values::Vectors {
            width: rig::ACTION_DIM,
            values: vectors.iter().flatten().copied().collect(),
        };
        let repeat = |value: i64| Values::Ints(vec![value; frames.len()]);
        match self {
            Column::Action => flat(&frames.actions),
            Column::State => flat(&frames.states),
            Column::Environment => {
                let rows = frames.environment.as_deref().unwrap_or_default();
                Values::Vectors {
                    width: rows.first().map_or(0, Vec::len),
                    values: rows.iter().flatten().copied().collect(),
                }
            }
            Column::Timestamp => {
                Values::Floats((0..n).map(|k| k as f32 / place.fps as f32).collect())
            }
            Column::FrameIndex => Values::Ints((0..n).collect()),
            Column::Index => Values::Ints((0..n).map(|k| place.first_index + k).collect()),
            Column::EpisodeIndex => repeat(place.episode_index),
            Column::TaskIndex => repeat(place.task_index),
            Column::Label => repeat(match place.label {
                Some(LabelOutcome::Win) => 1,
                Some(LabelOutcome::Lose) => 0,
                None => -1,
            }),
            Column::Intervention => Values::Bools(frames.intervention.clone()),
            Column::Losing => Values::Bools(
                (0..n)
                    .map(|k| {
                        let t_ns = k as u64 * 1_000_000_000 / place.fps as u64;
                        place.label == Some(LabelOutcome::Lose)
                            && place.lose_from_ns.is_none_or(|from| t_ns >= from)
                    })
                    .collect(),
            ),
        }
    }
}

impl Values {
    /// The values as the Arrow array of the column's type.
    pub fn to_array(&self) -> ArrayRef {
        match self {
            Values::Vectors { width, values } => {
                let rows = values
                    .chunks(*width.max(&1))
                    .map(|row| Some(row.iter().map(|&v| Some(v))));
                Arc::new(
                    FixedSizeListArray::from_iter_primitive::<Float32Type, _, _>(
                        rows,
                        *width as i32,
                    ),
                )
            }
            Values::Floats(values) => Arc::new(Float32Array::from(values.clone())),
            Values::Ints(values) => Arc::new(Int64Array::from(values.clone())),
            Values::Bools(values) => Arc::new(BooleanArray::from(values.clone())),
        }
    }

    /// Frame by frame, each frame's values as numbers (for the statistics).
    pub fn rows(&self) -> Box<dyn Iterator<Item = Vec<f64>> + '_> {
        match self {
            Values::Vectors { width, values } => Box::new(
                (values.chunks(*width.max(&1))).map(|row| row.iter().map(|&v| v as f64).collect()),
            ),
            Values::Floats(values) => Box::new(values.iter().map(|&v| vec![v as f64])),
            Values::Ints(values) => Box::new(values.iter().map(|&v| vec![v as f64])),
            Values::Bools(values) => Box::new(values.iter().map(|&v| vec![v as u8 as f64])),
        }
    }
}
