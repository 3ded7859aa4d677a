//! `meta/info.json`: the dataset's version, frame rate, totals, path templates and features.

use serde_json::{Map, Value, json};

use crate::columns::{Layout, video_key};
use crate::tables::{CHUNK_SIZE, DATA_FILE_MB};
use crate::video::{KEYFRAME_EVERY, VIDEO_FILE_MB};

/// The counts `info.json` states.
#[derive(Debug, Clone, Copy)]
pub struct Totals {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
}

/// The whole `info.json` of an export.
pub fn info_json(layout: &Layout, fps: u32, totals: &Totals) -> Value {
    json!({
        "codebase_version": "v3.0",
        // The rig crease drives; the simulator stands in for the same two arms.
        "robot_type": "bimanual_lite6",
        "total_episodes": totals.episodes,
        "total_frames": totals.frames,
        "total_tasks": totals.tasks,
        "chunks_size": CHUNK_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": format!("0:{}", totals.episodes)},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(layout, fps),
    })
}

/// Every feature: the data table's columns, then one video per camera.
fn features(layout: &Layout, fps: u32) -> Value {
    let mut features = Map::new();
    for column in layout.columns() {
        features.insert(column.key().into(), column.feature(layout));
    }
    for camera in &layout.cameras {
        let (h, w) = (layout.height, layout.width);
        let video = json!({
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": false,
                "video.fps": fps,
                "video.channels": 3,
                "video.g": KEYFRAME_EVERY,
                "has_audio": false,
            },
        });
        features.insert(video_key(camera), video);
    }
    Value::Object(features)
}
