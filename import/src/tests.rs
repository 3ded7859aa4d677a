//! Imports of real exports: a crease dataset (SQLite catalog, MCAP episodes) exported with
//! crease's LeRobot writer, imported back, and read with crease's own reader.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use export::{ExportRequest, export_lerobot};
use recorder::bench::labelled_synthetic_dataset;
use recorder::{Dataset, EpisodeSource};

use super::*;

const DESCRIPTION: &str = "legs first, then in half";

/// Two 2-camera 32x24 episodes at 10 Hz: a 12-tick demonstration labelled win and a 20-tick
/// rollout taken over at ticks 5 to 9, lost from 1.2 s on, both for pref_1.
fn recorded_dataset(dir: &Path) -> PathBuf {
    let root = dir.join("recorded");
    labelled_synthetic_dataset(&root, DESCRIPTION).unwrap();
    root
}

fn export(dataset: &Path, out: &Path) {
    export_lerobot(&ExportRequest::new(dataset, out), &mut |_, _| {}).unwrap();
}

fn import(source: &Path, dataset: &Path) -> Result<ImportSummary> {
    let request = ImportRequest {
        source: source.to_path_buf(),
        dataset: dataset.to_path_buf(),
        mapping: None,
        task: None,
    };
    import_lerobot(&request, &mut |_, _| {})
}

/// Every batch of every parquet file under `folder`, in path order.
fn tables(folder: &Path) -> Vec<arrow_array::RecordBatch> {
    let files = tables::files_under(folder, "parquet").unwrap();
    (files.iter())
        .flat_map(|path| tables::read_batches(path).unwrap())
        .collect()
}

#[test]
fn an_export_imported_gives_back_the_same_episodes_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_dataset(dir.path());
    export(&recorded, &dir.path().join("lerobot"));
    let imported = dir.path().join("imported");
    let summary = import(&dir.path().join("lerobot"), &imported).unwrap();
    assert_eq!((summary.imported.len(), summary.labels), (2, 2));
    assert_eq!(summary.cameras, ["cam0", "cam1"]);

    let (before, after) = (
        Dataset::open(&recorded).unwrap(),
        Dataset::open(&imported).unwrap(),
    );
    let rows = |d: &Dataset| d.catalog().episodes().unwrap();
    for (a, b) in rows(&before).iter().zip(rows(&after)) {
        assert_eq!((&a.id, &a.task, a.source), (&b.id, &b.task, b.source));
        assert_eq!((&a.operator, a.seed), (&b.operator, b.seed));
        assert_eq!(
            recorder::rfc3339(a.started_at),
            recorder::rfc3339(b.started_at)
        );
    }
    assert_eq!(
        summary.imported,
        rows(&before)
            .iter()
            .map(|r| r.id.clone())
            .collect::<Vec<_>>()
    );
    let labels = |d: &Dataset| {
        (d.catalog().current_labels().unwrap().into_iter())
            .map(|l| (l.episode_id, l.preference, l.outcome, l.lose_from_ns))
            .collect::<Vec<_>>()
    };
    assert_eq!(labels(&before), labels(&after));
    let described = after.catalog().preferences("trousers").unwrap();
    assert_eq!(described[0].description, DESCRIPTION);
    // The rollout's takeover (ticks 5 to 9) is a takeover segment again.
    let rollout = after.open_episode(&summary.imported[1]).unwrap();
    let segments: Vec<_> = rollout
        .takeovers()
        .iter()
        .map(|s| (s.start_ns, s.end_ns))
        .collect();
    assert_eq!(segments, [(500_000_000, Some(1_000_000_000))]);

    // Exported again, the import holds what the first export held, frame by frame.
    export(&imported, &dir.path().join("again"));
    let (first, second) = (dir.path().join("lerobot"), dir.path().join("again"));
    assert_eq!(tables(&first.join("data")), tables(&second.join("data")));
    let episodes = |root: &Path| {
        let batch = tables(&root.join("meta/episodes")).remove(0);
        let crease: Vec<_> = (batch.schema().fields().iter())
            .map(|f| f.name().clone())
            .filter(|name| name.starts_with("crease/") || name == "length")
            .collect();
        batch
            .project(
                &(crease
                    .iter()
                    .map(|n| batch.schema().index_of(n).unwrap())
                    .collect::<Vec<_>>()),
            )
            .unwrap()
    };
    assert_eq!(episodes(&first), episodes(&second));

    // Images come back through H.264 and JPEG within a few levels of the recording.
    let original = before.open_episode(&summary.imported[1]).unwrap();
    let (a, b) = (
        original.training_steps(10.0, None, 0).unwrap(),
        rollout.training_steps(10.0, None, 0).unwrap(),
    );
    assert_eq!(a.steps.len(), b.steps.len());
    for (x, y) in a.steps.iter().zip(&b.steps) {
        for (p, q) in x.images.iter().zip(&y.images) {
            let error = (p.data.iter().zip(&q.data))
                .map(|(&u, &v)| (u as i32 - v as i32).abs())
                .sum::<i32>() as f64
                / p.data.len() as f64;
            assert!(error < 4.0, "an image differs by {error} on average");
        }
        assert_eq!(x.landmarks, y.landmarks);
    }
}

#[test]
fn an_import_run_again_skips_the_episodes_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_dataset(dir.path());
    export(&recorded, &dir.path().join("lerobot"));
    let imported = dir.path().join("imported");
    let first = import(&dir.path().join("lerobot"), &imported).unwrap();
    let second = import(&dir.path().join("lerobot"), &imported).unwrap();
    assert!(second.imported.is_empty());
    assert_eq!(second.skipped, first.imported);
    assert_eq!(
        Dataset::open(&imported)
            .unwrap()
            .catalog()
            .episodes()
            .unwrap()
            .len(),
        2
    );
}

/// Rewrites `info.json` of the export at `root` with `change`.
fn edit_info(root: &Path, change: impl FnOnce(&mut serde_json::Value)) {
    let path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    change(&mut info);
    std::fs::write(&path, info.to_string()).unwrap();
}

#[test]
fn what_crease_cannot_import_is_refused_saying_why() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_dataset(dir.path());
    let source = dir.path().join("lerobot");
    export(&recorded, &source);
    let error = |root: &Path, mapping: Option<&str>| {
        let mapping_path = dir.path().join("mapping.toml");
        if let Some(text) = mapping {
            std::fs::write(&mapping_path, text).unwrap();
        }
        let request = ImportRequest {
            source: root.to_path_buf(),
            dataset: dir.path().join("refused"),
            mapping: mapping.map(|_| mapping_path),
            task: None,
        };
        import_lerobot(&request, &mut |_, _| {})
            .unwrap_err()
            .to_string()
    };

    let missing = error(&source, Some("state = \"observation.joints\""));
    assert!(
        missing.contains("the state is `observation.joints`"),
        "{missing}"
    );
    assert!(
        missing.contains("its features are action, crease.label"),
        "{missing}"
    );
    let unknown = error(&source, Some("stat = \"observation.state\""));
    assert!(unknown.contains("unknown field `stat`"), "{unknown}");

    edit_info(&source, |info| {
        info["features"]["observation.images.cam0"]["info"]["video.codec"] = "hevc".into();
    });
    let hevc = error(&source, None);
    assert!(
        hevc.contains("camera cam0 (`observation.images.cam0`) is hevc video"),
        "{hevc}"
    );
    edit_info(&source, |info| {
        info["features"]["observation.state"]["shape"] = serde_json::json!([14])
    });
    let arms = error(&source, None);
    assert!(arms.contains("has 14 values"), "{arms}");
    edit_info(&source, |info| info["codebase_version"] = "v2.1".into());
    let old = error(&source, None);
    assert!(old.contains("is a LeRobotDataset v2.1"), "{old}");
    assert!(!dir.path().join("refused").exists(), "nothing was created");
}

#[test]
fn a_dataset_without_crease_columns_takes_the_task_it_is_given() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_dataset(dir.path());
    let source = dir.path().join("lerobot");
    export(&recorded, &source);
    strip_crease_columns(&source.join("meta/episodes/chunk-000/file-000.parquet"));
    let imported = dir.path().join("imported");
    let untold = import(&source, &imported).unwrap_err().to_string();
    assert!(
        untold.contains("give the task of its episodes with --task"),
        "{untold}"
    );

    let request = ImportRequest {
        source: source.clone(),
        dataset: imported.clone(),
        mapping: None,
        task: Some("towel/corners".parse().unwrap()),
    };
    let summary = import_lerobot(&request, &mut |_, _| {}).unwrap();
    assert_eq!(summary.labels, 0);
    let dataset = Dataset::open(&imported).unwrap();
    let rows = dataset.catalog().episodes().unwrap();
    // Who had control says which episode was a rollout.
    let sources: Vec<_> = rows.iter().map(|r| r.source).collect();
    assert_eq!(
        sources,
        [EpisodeSource::Demonstration, EpisodeSource::Rollout]
    );
    assert_eq!(rows[0].task.to_string(), "towel/corners");
    let preferences = dataset.catalog().preferences("towel").unwrap();
    assert_eq!(
        preferences[0].description, DESCRIPTION,
        "the LeRobot task describes it"
    );
    // Run again, the same folder's episodes have the same ids: nothing is imported twice.
    let again = import_lerobot(&request, &mut |_, _| {}).unwrap();
    assert_eq!(again.skipped, summary.imported);
    assert!(again.imported.is_empty());
}

/// Writes the episodes table back without its `crease/` columns, as another program's.
fn strip_crease_columns(path: &Path) {
    let batch = tables::read_batches(path).unwrap().remove(0);
    let keep: Vec<usize> = (0..batch.num_columns())
        .filter(|&i| !batch.schema().field(i).name().starts_with("crease/"))
        .collect();
    let batch = batch.project(&keep).unwrap();
    let file = std::fs::File::create(path).unwrap();
    let mut writer = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).unwrap();
    writer.write(&batch).unwrap();
    writer.close().unwrap();
}

/// `cam1` of [`recorded_dataset`]'s export re-encoded by FFmpeg's libx264 as LeRobot's `h264`
/// encoder writes it, Main profile with B-frames in the order I B B P B B P P (`ffmpeg -c:v
/// libx264 -profile:v main -bf 2 -x264-params keyint=8:min-keyint=8:b-adapt=0:scenecut=0`),
/// 32 frames.
const X264_WITH_B_FRAMES: &[u8] = include_bytes!("../tests/fixtures/cam1-x264-bframes.mp4");

/// The same 32 frames encoded by FFmpeg's libaom as AV1 (`ffmpeg -i cam1-x264-bframes.mp4
/// -c:v libaom-av1 -cpu-used 8 -g 8 -crf 20 -pix_fmt yuv420p`): LeRobot's default codec.
const AV1: &[u8] = include_bytes!("../tests/fixtures/cam1-av1.mp4");

#[test]
fn h264_with_b_frames_imports_each_frame_in_its_place() {
    let mp4 = re_mp4::Mp4::read_bytes(X264_WITH_B_FRAMES).unwrap();
    let samples = &mp4.tracks().values().next().unwrap().samples;
    let reordered = samples
        .iter()
        .any(|s| s.composition_timestamp != s.decode_timestamp);
    assert!(reordered, "the fixture shows frames out of decode order");
    imports_cam1_as_recorded(X264_WITH_B_FRAMES, "h264");
}

#[test]
fn av1_imports_each_frame_in_its_place() {
    imports_cam1_as_recorded(AV1, "av1");
}

/// An export of [`recorded_dataset`] with `video` (of `codec`) as camera cam1 imports each
/// frame at the level recorded at its tick.
fn imports_cam1_as_recorded(video: &[u8], codec: &str) {
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("lerobot");
    export(&recorded_dataset(dir.path()), &source);
    let path = source.join("videos/observation.images.cam1/chunk-000/file-000.mp4");
    std::fs::write(&path, video).unwrap();
    edit_info(&source, |info| {
        info["features"]["observation.images.cam1"]["info"]["video.codec"] = codec.into();
    });

    let imported = dir.path().join("imported");
    let summary = import(&source, &imported).unwrap();
    let dataset = Dataset::open(&imported).unwrap();
    for id in &summary.imported {
        let steps = dataset
            .open_episode(id)
            .unwrap()
            .training_steps(10.0, None, 0)
            .unwrap();
        let camera = steps.cameras.iter().position(|c| c == "cam1").unwrap();
        for (tick, step) in steps.steps.iter().enumerate() {
            // The recording's flat level at that tick (record_synthetic_episode's).
            let level = ((tick as i32 * 12 + 100) % 250) as f64;
            let pixels = &step.images[camera].data;
            let mean = pixels.iter().map(|&p| p as f64).sum::<f64>() / pixels.len() as f64;
            assert!(
                (mean - level).abs() < 4.0,
                "episode {id} tick {tick}: {mean} for {level}"
            );
        }
    }
}

/// Joint names of [`as_fourteen_joints`]' robot.
fn joint_names() -> Vec<String> {
    (0..14).map(|i| format!("joint_{i}")).collect()
}

/// Rewrites the export at `root` as a 14-joint robot's (`aloha`): state and action become 14
/// numbers named `joint_0` ... `joint_13`, value j of a row being crease's value j mod 10 plus j.
fn as_fourteen_joints(root: &Path) {
    use arrow_array::types::Float32Type;
    use arrow_array::{Array, FixedSizeListArray, RecordBatch};
    let path = root.join("data/chunk-000/file-000.parquet");
    let batch = tables::read_batches(&path).unwrap().remove(0);
    let widen = |name: &str| -> Arc<dyn Array> {
        let column = batch.column_by_name(name).unwrap();
        let list = column
            .as_any()
            .downcast_ref::<FixedSizeListArray>()
            .unwrap();
        let rows = (0..list.len()).map(|row| {
            let values = list.value(row);
            let values = values
                .as_any()
                .downcast_ref::<arrow_array::Float32Array>()
                .unwrap();
            Some(
                (0..14)
                    .map(|j| Some(values.value(j % 10) + j as f32))
                    .collect::<Vec<_>>(),
            )
        });
        Arc::new(FixedSizeListArray::from_iter_primitive::<Float32Type, _, _>(rows, 14))
    };
    let mut columns = batch.columns().to_vec();
    let mut fields: Vec<arrow_schema::Field> = batch
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    for name in ["observation.state", "action"] {
        let index = batch.schema().index_of(name).unwrap();
        columns[index] = widen(name);
        fields[index] = arrow_schema::Field::new(name, columns[index].data_type().clone(), true);
    }
    let schema = Arc::new(arrow_schema::Schema::new(fields));
    let batch = RecordBatch::try_new(schema, columns).unwrap();
    let file = std::fs::File::create(&path).unwrap();
    let mut writer = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).unwrap();
    writer.write(&batch).unwrap();
    writer.close().unwrap();
    edit_info(root, |info| {
        info["robot_type"] = "aloha".into();
        for name in ["observation.state", "action"] {
            info["features"][name]["shape"] = serde_json::json!([14]);
            info["features"][name]["names"] = serde_json::json!(joint_names());
        }
    });
}

#[test]
fn another_robots_episodes_import_as_its_own_numbers_for_labelling_and_training() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_dataset(dir.path());
    let source = dir.path().join("lerobot");
    export(&recorded, &source);
    as_fourteen_joints(&source);
    let imported = dir.path().join("imported");
    let summary = import(&source, &imported).unwrap();
    assert_eq!((summary.imported.len(), summary.labels), (2, 2));

    let (before, after) = (
        Dataset::open(&recorded).unwrap(),
        Dataset::open(&imported).unwrap(),
    );
    for id in &summary.imported {
        let episode = after.open_episode(id).unwrap();
        let robot = episode.meta().foreign_robot.clone().unwrap();
        assert_eq!(robot.robot_type, "aloha");
        assert_eq!(
            (robot.state_names.clone(), robot.action_names),
            (joint_names(), joint_names())
        );
        assert!(episode.states().is_empty(), "no arm poses are made up");
        let (a, b) = (
            before
                .open_episode(id)
                .unwrap()
                .training_steps(10.0, None, 0)
                .unwrap(),
            episode.training_steps(10.0, None, 0).unwrap(),
        );
        assert_eq!(a.steps.len(), b.steps.len());
        for (x, y) in a.steps.iter().zip(&b.steps) {
            let widened = |v: &[f32]| (0..14).map(|j| v[j % 10] + j as f32).collect::<Vec<_>>();
            assert_eq!(y.state, widened(&x.state));
            assert_eq!(y.action, widened(&x.action));
        }
    }
    // Labels and takeovers come across as for crease's own arms.
    let outcomes: Vec<_> = (after.catalog().current_labels().unwrap().into_iter())
        .map(|l| (l.outcome, l.lose_from_ns))
        .collect();
    let wanted: Vec<_> = (before.catalog().current_labels().unwrap().into_iter())
        .map(|l| (l.outcome, l.lose_from_ns))
        .collect();
    assert_eq!(outcomes, wanted);
    let rollout = after.open_episode(&summary.imported[1]).unwrap();
    assert_eq!(rollout.takeovers().len(), 1);

    // The export writes crease's arms only, and says so.
    let request = ExportRequest::new(&imported, &dir.path().join("again"));
    let refused = export_lerobot(&request, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        refused.contains("is of a robot crease does not drive (aloha, 14 state values)"),
        "{refused}"
    );
}
