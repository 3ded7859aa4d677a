//! Exports of real datasets (SQLite catalog, MCAP episodes), read back with the parquet reader
//! and the MP4 files demuxed and decoded with OpenH264, against crease's own reader.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use recorder::bench::{labelled_synthetic_dataset, record_synthetic_episode};
use recorder::{Dataset, EpisodeSource};
use serde_json::Value;

use super::*;

const DESCRIPTION: &str = "legs first, then in half";

/// [`labelled_synthetic_dataset`] in `DIR/dataset`: a demonstration labelled win and a
/// rollout taken over at ticks 5 to 9, lost from 1.2 s on.
fn two_episode_dataset(dir: &Path) -> (PathBuf, Vec<String>) {
    let root = dir.join("dataset");
    let ids = labelled_synthetic_dataset(&root, DESCRIPTION).unwrap();
    (root, ids)
}

/// Records an episode of `ticks` ticks; `takeover` ticks are the operator's.
fn record(
    dataset: &mut Dataset,
    source: EpisodeSource,
    ticks: u64,
    cameras: usize,
    takeover: Option<std::ops::Range<u64>>,
) -> String {
    record_synthetic_episode(dataset, source, ticks, cameras, takeover).unwrap()
}

fn request(dataset: &Path, out: &Path) -> ExportRequest {
    ExportRequest::new(dataset, out)
}

fn read_table(path: &Path) -> RecordBatch {
    let file = File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(Result::unwrap).collect();
    arrow_select::concat::concat_batches(&batches[0].schema(), &batches).unwrap()
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> &'a T {
    let column = batch
        .column_by_name(name)
        .unwrap_or_else(|| panic!("no column {name}"));
    column.as_any().downcast_ref::<T>().unwrap()
}

fn vectors(batch: &RecordBatch, name: &str) -> Vec<Vec<f32>> {
    let list = column::<FixedSizeListArray>(batch, name);
    (0..list.len())
        .map(|i| {
            let row = list.value(i);
            row.as_any()
                .downcast_ref::<Float32Array>()
                .unwrap()
                .values()
                .to_vec()
        })
        .collect()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn an_export_holds_what_crease_reads_frame_by_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset_dir, ids) = two_episode_dataset(dir.path());
    let out = dir.path().join("lerobot");
    let mut calls = Vec::new();
    let summary =
        export_lerobot(&request(&dataset_dir, &out), &mut |d, n| calls.push((d, n))).unwrap();
    assert_eq!(calls, [(1, 2), (2, 2)]);
    assert_eq!(summary.episodes, 2);
    assert_eq!(summary.tasks, [DESCRIPTION]);
    assert!(!partial_path(&out).exists());

    let dataset = Dataset::open(&dataset_dir).unwrap();
    let expected: Vec<_> = (ids.iter())
        .map(|id| {
            dataset
                .open_episode(id)
                .unwrap()
                .training_steps(10.0, None, 0)
                .unwrap()
        })
        .collect();
    let data = read_table(&out.join("data/chunk-000/file-000.parquet"));
    let total: usize = expected.iter().map(|e| e.steps.len()).sum();
    assert_eq!(summary.frames, total);
    assert_eq!(data.num_rows(), total);
    let info = json(&out.join("meta/info.json"));
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_frames"], total);
    // The table's columns are exactly the non-video features.
    let features = info["features"].as_object().unwrap();
    let mut non_video: Vec<&str> = (features.iter())
        .filter(|(_, f)| f["dtype"] != "video")
        .map(|(k, _)| k.as_str())
        .collect();
    non_video.sort();
    let schema = data.schema();
    let mut columns: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    columns.sort();
    assert_eq!(columns, non_video);
    assert_eq!(
        features["observation.images.cam0"]["shape"],
        serde_json::json!([24, 32, 3])
    );

    let states = vectors(&data, "observation.state");
    let actions = vectors(&data, "action");
    let index = column::<Int64Array>(&data, "index").values().to_vec();
    assert_eq!(index, (0..total as i64).collect::<Vec<_>>());
    let steps: Vec<_> = expected.iter().flat_map(|e| &e.steps).collect();
    for (k, step) in steps.iter().enumerate() {
        assert_eq!(states[k], step.state, "state of frame {k}");
        assert_eq!(actions[k], step.action, "action of frame {k}");
    }
    let landmarks = vectors(&data, "observation.environment_state");
    assert_eq!(landmarks[3].len(), 3);
    assert!((landmarks[3][2] - 0.03).abs() < 1e-6, "{:?}", landmarks[3]);

    // Demonstration frames are all a person's; the rollout's only during its takeover.
    let intervention = column::<BooleanArray>(&data, "intervention");
    let demo_len = expected[0].steps.len();
    let flags: Vec<bool> = (0..total).map(|k| intervention.value(k)).collect();
    assert!(flags[..demo_len].iter().all(|&f| f));
    let rollout: Vec<usize> = (demo_len..total)
        .filter(|&k| flags[k])
        .map(|k| k - demo_len)
        .collect();
    assert_eq!(rollout, (5..10).collect::<Vec<_>>());
    let labels = column::<Int64Array>(&data, "crease.label")
        .values()
        .to_vec();
    assert_eq!(labels[0], 1);
    assert_eq!(labels[total - 1], 0);
    // Only the rollout's frames from its lose-from mark on are losing.
    let losing = column::<BooleanArray>(&data, "crease.losing");
    let lost: Vec<usize> = (0..total).filter(|&k| losing.value(k)).collect();
    assert_eq!(lost, (demo_len + 12..total).collect::<Vec<_>>());

    let episodes = read_table(&out.join("meta/episodes/chunk-000/file-000.parquet"));
    let to_index = column::<Int64Array>(&episodes, "dataset_to_index")
        .values()
        .to_vec();
    assert_eq!(to_index, [demo_len as i64, total as i64]);
    let from_s = column::<arrow_array::Float64Array>(
        &episodes,
        "videos/observation.images.cam1/from_timestamp",
    );
    assert_eq!(from_s.values().to_vec(), [0.0, demo_len as f64 / 10.0]);

    let tasks = read_table(&out.join("meta/tasks.parquet"));
    assert_eq!(
        column::<arrow_array::StringArray>(&tasks, "task").value(0),
        DESCRIPTION
    );
    assert!(has_pandas_metadata(&out.join("meta/tasks.parquet")));

    // Every frame is in the video at k / fps and decodes to the recorded image.
    let video = mp4::read(&out.join("videos/observation.images.cam1/chunk-000/file-000.mp4"));
    assert_eq!(
        video.durations,
        vec![9000; total],
        "every frame lasts 1/10 s at 90 kHz"
    );
    let decoded = video.decode();
    assert_eq!(decoded.len(), total);
    for (k, step) in steps.iter().enumerate() {
        let recorded = &step.images[1].data;
        let error = mean_abs_difference(&decoded[k], recorded);
        assert!(
            error < 3.0,
            "frame {k} differs from the recording by {error} on average"
        );
    }
    let stats = json(&out.join("meta/stats.json"));
    assert_eq!(
        stats["index"]["max"],
        serde_json::json!([total as f64 - 1.0])
    );
    assert_eq!(
        stats["observation.images.cam0"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
}

fn has_pandas_metadata(path: &Path) -> bool {
    let file = File::open(path).unwrap();
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    builder.schema().metadata().contains_key("pandas")
}

fn mean_abs_difference(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
        .sum();
    sum as f64 / a.len() as f64
}

#[test]
fn labels_and_preferences_choose_the_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, ids) = two_episode_dataset(dir.path());
    let mut wins = request(&dataset, &dir.path().join("wins"));
    wins.selection.label = LabelFilter::Win;
    let summary = export_lerobot(&wins, &mut |_, _| {}).unwrap();
    assert_eq!(summary.episodes, 1);
    let episodes = read_table(
        &dir.path()
            .join("wins/meta/episodes/chunk-000/file-000.parquet"),
    );
    let id = column::<arrow_array::StringArray>(&episodes, "crease/episode_id");
    assert_eq!(id.value(0), ids[0]);

    let mut other = request(&dataset, &dir.path().join("other"));
    other.selection.pref = Some("pref_2".into());
    let error = export_lerobot(&other, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("preference pref_2"), "{error}");
    assert!(!dir.path().join("other").exists());

    let mut wrong = request(&dataset, &dir.path().join("wrong"));
    wrong.selection.pref = Some("pref_2".into());
    wrong.selection.episodes = vec![ids[0].clone()];
    let error = export_lerobot(&wrong, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("trousers, which has no preference pref_2"),
        "{error}"
    );

    let mut listed = request(&dataset, &dir.path().join("listed"));
    listed.selection.episodes = vec![ids[1].clone(), "no-such-episode".into()];
    let error = export_lerobot(&listed, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("no-such-episode"), "{error}");
}

#[test]
fn an_export_never_overwrites_and_a_killed_one_leaves_no_complete_looking_folder() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = two_episode_dataset(dir.path());
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let error = export_lerobot(&request(&dataset, &out), &mut |_, _| {}).unwrap_err();
    assert!(matches!(error, ExportError::Exists { .. }), "{error}");
    std::fs::remove_dir(&out).unwrap();

    // A killed export's folder is cleared by the next one.
    let partial = partial_path(&out);
    std::fs::create_dir_all(partial.join("meta")).unwrap();
    std::fs::write(partial.join("meta/info.json"), "{half").unwrap();
    export_lerobot(&request(&dataset, &out), &mut |_, _| {}).unwrap();
    assert!(!partial.exists());
    assert_eq!(json(&out.join("meta/info.json"))["total_episodes"], 2);

    // An export that fails half-way (a third episode with another camera set) leaves no OUT.
    let mut reopened = Dataset::open(&dataset).unwrap();
    record(&mut reopened, EpisodeSource::Demonstration, 5, 3, None);
    let failed = dir.path().join("failed");
    let error = export_lerobot(&request(&dataset, &failed), &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("export them separately"), "{error}");
    assert!(!failed.exists());
}

#[test]
fn images_are_resized_and_odd_sizes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = two_episode_dataset(dir.path());
    let mut small = request(&dataset, &dir.path().join("small"));
    small.image_size = Some("16x20".parse().unwrap());
    export_lerobot(&small, &mut |_, _| {}).unwrap();
    let info = json(&dir.path().join("small/meta/info.json"));
    assert_eq!(
        info["features"]["observation.images.cam0"]["shape"],
        serde_json::json!([20, 16, 3])
    );

    for (size, problem) in [("15x16", "even sides"), ("16x12", "at least 16x16")] {
        let mut refused = request(&dataset, &dir.path().join(size));
        refused.image_size = Some(size.parse().unwrap());
        let error = export_lerobot(&refused, &mut |_, _| {})
            .unwrap_err()
            .to_string();
        assert!(error.contains(size) && error.contains(problem), "{error}");
        assert!(!dir.path().join(size).exists());
    }
    assert_eq!(
        "96X64".parse::<ImageSize>(),
        Ok(ImageSize {
            width: 96,
            height: 64
        })
    );
    assert!("96".parse::<ImageSize>().unwrap_err().contains("WxH"));
}

#[test]
fn bilinear_resizing_averages_neighbours() {
    let image = recorder::RgbImage {
        width: 2,
        height: 1,
        data: vec![0, 0, 0, 200, 100, 50],
    };
    let one = frames::resize(
        &image,
        ImageSize {
            width: 1,
            height: 1,
        },
    );
    assert_eq!(one.data, [100, 50, 25]);
    let same = frames::resize(
        &image,
        ImageSize {
            width: 2,
            height: 1,
        },
    );
    assert_eq!(same.data, image.data);
}

/// Just enough MP4 reading to check the files: sample sizes, offsets and durations, and the
/// avcC parameter sets, then OpenH264's decoder on the samples in order.
mod mp4 {
    use std::path::Path;

    use openh264::decoder::Decoder;
    use openh264::formats::YUVSource;

    pub struct Video {
        pub durations: Vec<u32>,
        parameter_sets: Vec<Vec<u8>>,
        samples: Vec<Vec<u8>>,
    }

    pub fn read(path: &Path) -> Video {
        let file = std::fs::read(path).unwrap();
        let stbl = find(&file, &["moov", "trak", "mdia", "minf", "stbl"]).expect("an stbl box");
        let u32_at = |b: &[u8], i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
        let stsz = find(stbl, &["stsz"]).unwrap();
        let sizes: Vec<u32> = (0..u32_at(stsz, 8) as usize)
            .map(|i| u32_at(stsz, 12 + 4 * i))
            .collect();
        let stco = find(stbl, &["stco"]).unwrap();
        let offsets: Vec<u32> = (0..u32_at(stco, 4) as usize)
            .map(|i| u32_at(stco, 8 + 4 * i))
            .collect();
        let stts = find(stbl, &["stts"]).unwrap();
        let mut durations = Vec::new();
        for entry in 0..u32_at(stts, 4) as usize {
            let (count, delta) = (u32_at(stts, 8 + 8 * entry), u32_at(stts, 12 + 8 * entry));
            durations.extend(std::iter::repeat_n(delta, count as usize));
        }
        // Samples lie back to back from each chunk's offset.
        assert_eq!(offsets.len(), 1, "one chunk");
        let mut at = offsets[0] as usize;
        let samples = (sizes.iter())
            .map(|&size| {
                let sample = file[at..at + size as usize].to_vec();
                at += size as usize;
                sample
            })
            .collect();
        let stsd = find(stbl, &["stsd"]).unwrap();
        let avcc_at = stsd.windows(4).position(|w| w == b"avcC").unwrap() + 4;
        let avcc = &stsd[avcc_at..];
        let sps_len = u16::from_be_bytes([avcc[6], avcc[7]]) as usize;
        let sps = avcc[8..8 + sps_len].to_vec();
        let pps_at = 8 + sps_len + 1;
        let pps_len = u16::from_be_bytes([avcc[pps_at], avcc[pps_at + 1]]) as usize;
        let pps = avcc[pps_at + 2..pps_at + 2 + pps_len].to_vec();
        Video {
            durations,
            parameter_sets: vec![sps, pps],
            samples,
        }
    }

    impl Video {
        /// Every sample decoded to RGB, in order.
        pub fn decode(&self) -> Vec<Vec<u8>> {
            let mut decoder = Decoder::new().unwrap();
            let mut annex_b = Vec::new();
            for set in &self.parameter_sets {
                annex_b.extend([0, 0, 0, 1]);
                annex_b.extend(set);
            }
            decoder.decode(&annex_b).unwrap();
            let mut frames = Vec::new();
            for sample in &self.samples {
                let mut nal_units = Vec::new();
                let mut at = 0;
                while at < sample.len() {
                    let len = u32::from_be_bytes(sample[at..at + 4].try_into().unwrap()) as usize;
                    nal_units.extend([0, 0, 0, 1]);
                    nal_units.extend(&sample[at + 4..at + 4 + len]);
                    at += 4 + len;
                }
                let yuv = decoder
                    .decode(&nal_units)
                    .unwrap()
                    .expect("a picture per sample");
                let (w, h) = yuv.dimensions();
                let mut rgb = vec![0; w * h * 3];
                yuv.write_rgb8(&mut rgb);
                frames.push(rgb);
            }
            frames
        }
    }

    /// The payload of the box at `path` (each name a child of the one before).
    fn find<'a>(mut data: &'a [u8], path: &[&str]) -> Option<&'a [u8]> {
        for name in path {
            data = children(data).find(|(kind, _)| kind == name)?.1;
        }
        Some(data)
    }

    fn children(data: &[u8]) -> impl Iterator<Item = (String, &[u8])> {
        let mut at = 0;
        std::iter::from_fn(move || {
            if at + 8 > data.len() {
                return None;
            }
            let size = u32::from_be_bytes(data[at..at + 4].try_into().unwrap()) as usize;
            let kind = String::from_utf8_lossy(&data[at + 4..at + 8]).to_string();
            let payload = &data[at + 8..at + size];
            at += size;
            Some((kind, payload))
        })
    }
}
