//! `crease record bench`: records synthetic raw-RGB cameras and arm state in real time and
//! measures whether the recorder keeps up.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;

use rig::{
    ArmDescription, ArmSide, ArmState, CameraDescription, CameraFrame, CameraMount, EePose,
    MotionLimits, PerArm, RigCommand, RigDescription, RigState, WorkspaceBox,
};

use crate::dataset::Dataset;
use crate::episode::{ControlSource, EpisodeMeta, EpisodeSource, WriterOptions};
use crate::error::{Result, io_at};

/// What to record.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub seconds: f64,
    pub cameras: usize,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub state_hz: f64,
    /// Record into this dataset; a temporary one (removed afterwards) when `None`.
    pub dataset: Option<PathBuf>,
    pub writer: WriterOptions,
}

impl Default for BenchOptions {
    /// Three 640x480 cameras at 30 fps and arm state at 100 Hz for 60 s.
    fn default() -> Self {
        BenchOptions {
            seconds: 60.0,
            cameras: 3,
            width: 640,
            height: 480,
            fps: 30.0,
            state_hz: 100.0,
            dataset: None,
            writer: WriterOptions::default(),
        }
    }
}

/// Measured figures of one bench run.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub seconds: f64,
    pub frames_offered: u64,
    pub frames_written: u64,
    pub frames_dropped: u64,
    /// Episode file size over wall time.
    pub write_mb_s: f64,
    /// Process CPU time (all threads) over wall time.
    pub cpu_seconds_per_wall_second: f64,
    pub max_flush_ms: f64,
    pub file_bytes: u64,
}

/// Runs the bench. `on_start` gets the episode file once recording runs (its clock starts then);
/// `on_progress` gets the seconds recorded, about ten times a second.
pub fn run_bench(
    options: &BenchOptions,
    on_start: &mut dyn FnMut(&Path),
    on_progress: &mut dyn FnMut(f64),
) -> Result<BenchReport> {
    let (root, temporary) = match &options.dataset {
        Some(dir) => (dir.clone(), false),
        None => (
            std::env::temp_dir().join(format!("crease-bench-{}", std::process::id())),
            true,
        ),
    };
    let mut dataset = Dataset::create_or_open(&root)?;
    let rig = synthetic_rig(
        options.cameras,
        options.width,
        options.height,
        options.fps,
        options.state_hz,
    );
    let meta = EpisodeMeta::new(
        rig::task::TaskKey::new("none", "bench"),
        "bench",
        EpisodeSource::Demonstration,
        rig.clone(),
    );
    let mut writer = dataset.begin_episode(meta, options.writer.clone())?;
    let mut cameras: Vec<SyntheticCamera> = rig.cameras.iter().map(SyntheticCamera::new).collect();

    let cpu_start = cpu_seconds();
    let start = Instant::now();
    on_start(writer.path());
    let tick = Duration::from_secs_f64(1.0 / options.state_hz);
    let frame_period_ns = (1e9 / options.fps) as u64;
    let end_ns = (options.seconds * 1e9) as u64;
    let mut next_frame_ns = 0u64;
    let mut next_progress_ns = 0u64;
    let mut k = 0u32;
    loop {
        let now_ns = start.elapsed().as_nanos() as u64;
        if now_ns > end_ns {
            break;
        }
        let state = synthetic_state(now_ns);
        writer.record_state(&state)?;
        writer.record_command(now_ns, &RigCommand::hold(&state))?;
        writer.record_control(now_ns, ControlSource::Operator)?;
        if now_ns >= next_frame_ns {
            for camera in &mut cameras {
                writer.record_frame(&camera.capture(now_ns))?;
            }
            next_frame_ns += frame_period_ns;
        }
        if now_ns >= next_progress_ns {
            on_progress(now_ns as f64 * 1e-9);
            next_progress_ns += 100_000_000;
        }
        k += 1;
        if let Some(wait) = (start + tick * k).checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    let summary = dataset.finish_episode(writer)?;
    let wall = start.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu_start;
    let file_bytes = std::fs::metadata(&summary.path)
        .map_err(io_at(&summary.path))?
        .len();
    if temporary {
        std::fs::remove_dir_all(&root).map_err(io_at(&root))?;
    }
    Ok(BenchReport {
        seconds: wall,
        frames_offered: summary.frames_offered,
        frames_written: summary.frames_written,
        frames_dropped: summary.frames_dropped,
        write_mb_s: file_bytes as f64 / 1e6 / wall,
        cpu_seconds_per_wall_second: cpu / wall,
        max_flush_ms: summary.max_flush_ms,
        file_bytes,
    })
}

/// A rig description with `cameras` synthetic cameras (a bird's-eye one, then wrist ones).
pub fn synthetic_rig(
    cameras: usize,
    width: u32,
    height: u32,
    fps: f64,
    control_rate_hz: f64,
) -> RigDescription {
    let arm = |x: f64| ArmDescription {
        model: "synthetic".into(),
        base: [x, -0.3, 0.0],
        workspace: WorkspaceBox {
            min: [-0.5, -0.4, 0.0],
            max: [0.5, 0.4, 0.4],
        },
        limits: MotionLimits {
            max_speed: 0.5,
            max_acceleration: 2.0,
            max_yaw_rate: 2.0,
            max_gripper_rate: 2.0,
        },
    };
    let mounts = [
        CameraMount::BirdsEye,
        CameraMount::Wrist(ArmSide::Left),
        CameraMount::Wrist(ArmSide::Right),
    ];
    RigDescription {
        name: "synthetic".into(),
        arms: PerArm {
            left: arm(-0.3),
            right: arm(0.3),
        },
        cameras: (0..cameras)
            .map(|i| CameraDescription {
                name: format!("cam{i}"),
                width,
                height,
                fps,
                mount: mounts[i % mounts.len()],
            })
            .collect(),
        control_rate_hz,
    }
}

/// Both arms circling slowly, as a function of time.
pub fn synthetic_state(time_ns: u64) -> RigState {
    let t = time_ns as f64 * 1e-9;
    let arm = |phase: f64| ArmState {
        pose: EePose::new(
            0.2 * (t + phase).cos(),
            0.1 * (t + phase).sin(),
            0.1,
            0.3 * t.sin(),
        ),
        gripper: 0.5 + 0.5 * (0.5 * t).sin(),
    };
    RigState {
        time_ns,
        arms: PerArm {
            left: arm(0.0),
            right: arm(std::f64::consts::PI),
        },
    }
}

/// Writer options that never drop a frame: synthetic episodes record faster than real time.
pub(crate) fn offline() -> WriterOptions {
    WriterOptions {
        block_when_full: true,
        ..WriterOptions::default()
    }
}

/// Records a synthetic trousers/pref_1 episode of `ticks` 10 Hz ticks into `dataset`: each tick
/// the state of [`synthetic_state`], a hold command, a flat 32x24 image per camera (a level
/// that changes every tick) and one landmark; `takeover` ticks are the operator's (a rollout
/// records who had control). What the exporters' tests read back. Returns the episode's id.
pub fn record_synthetic_episode(
    dataset: &mut Dataset,
    source: EpisodeSource,
    ticks: u64,
    cameras: usize,
    takeover: Option<std::ops::Range<u64>>,
) -> Result<String> {
    let rig = synthetic_rig(cameras, 32, 24, 10.0, 10.0);
    let task = rig::task::TaskKey::new("trousers", "pref_1");
    let mut meta = EpisodeMeta::new(task, "tester", source, rig);
    meta.preference = Some("pref_1".into());
    meta.seed = Some(7);
    let mut writer = dataset.begin_episode(meta, offline())?;
    for tick in 0..ticks {
        let t = tick * 100_000_000;
        let state = synthetic_state(t);
        writer.record_state(&state)?;
        writer.record_command(t, &RigCommand::hold(&state))?;
        if source == EpisodeSource::Rollout {
            let control = match takeover.as_ref().is_some_and(|r| r.contains(&tick)) {
                true => ControlSource::Operator,
                false => ControlSource::Policy,
            };
            writer.record_control(t, control)?;
        }
        for camera in 0..cameras as u64 {
            let level = ((tick * 12 + camera * 100) % 250) as u8;
            let pixels = vec![level; 32 * 24 * 3];
            writer.record_frame(&CameraFrame::rgb(format!("cam{camera}"), t, 32, 24, pixels))?;
        }
        writer.record_landmarks(t, &[("waist".into(), [0.1, 0.2, tick as f64 * 0.01])])?;
    }
    Ok(dataset.finish_episode(writer)?.id.0)
}

/// Records a `ticks`-tick trousers/pref_1 demonstration of a 14-joint robot crease does not
/// drive (`aloha`, joints `joint_0` ... `joint_13`) into `dataset`: one 32x24 camera `cam0`,
/// the state and action of tick k joint j being (k + j) / 100. Returns the episode's id.
pub fn record_foreign_episode(dataset: &mut Dataset, ticks: u64) -> Result<String> {
    let rig = synthetic_rig(1, 32, 24, 10.0, 10.0);
    let task = rig::task::TaskKey::new("trousers", "pref_1");
    let mut meta = EpisodeMeta::new(task, "tester", EpisodeSource::Demonstration, rig);
    meta.preference = Some("pref_1".into());
    let joints: Vec<String> = (0..14).map(|i| format!("joint_{i}")).collect();
    meta.foreign_robot = Some(crate::ForeignRobot {
        robot_type: "aloha".into(),
        state_names: joints.clone(),
        action_names: joints,
    });
    let mut writer = dataset.begin_episode(meta, offline())?;
    for tick in 0..ticks {
        let t = tick * 100_000_000;
        let joints: Vec<f64> = (0..14).map(|j| (tick + j) as f64 * 0.01).collect();
        writer.record_robot_vectors(t, &joints, &joints)?;
        let pixels = vec![(tick * 20 % 250) as u8; 32 * 24 * 3];
        writer.record_frame(&CameraFrame::rgb("cam0", t, 32, 24, pixels))?;
    }
    Ok(dataset.finish_episode(writer)?.id.0)
}

/// A dataset at `root` of two [`record_synthetic_episode`]s for trousers/pref_1 (described as
/// `description`): a 12-tick demonstration labelled win and a 20-tick rollout taken over at
/// ticks 5 to 9, labelled lose from 1.2 s on. Returns their ids, in that order.
pub fn labelled_synthetic_dataset(root: &Path, description: &str) -> Result<Vec<String>> {
    let mut dataset = Dataset::create_or_open(root)?;
    dataset.catalog().upsert_preference(&crate::Preference {
        garment: "trousers".into(),
        name: "pref_1".into(),
        description: description.into(),
    })?;
    let demo = record_synthetic_episode(&mut dataset, EpisodeSource::Demonstration, 12, 2, None)?;
    let rollout =
        record_synthetic_episode(&mut dataset, EpisodeSource::Rollout, 20, 2, Some(5..10))?;
    let catalog = dataset.catalog();
    catalog.label(&demo, "pref_1", crate::LabelOutcome::Win, "tester")?;
    catalog.label_lose_from(&rollout, "pref_1", 1_200_000_000, "tester")?;
    Ok(vec![demo, rollout])
}

/// A camera that renders a smooth gradient with a moving bar: cheap to make, JPEG-like content.
struct SyntheticCamera {
    name: String,
    width: u32,
    height: u32,
    background: Vec<u8>,
}

impl SyntheticCamera {
    fn new(description: &CameraDescription) -> Self {
        let (w, h) = (description.width as usize, description.height as usize);
        let mut background = Vec::with_capacity(w * h * 3);
        // A gradient with fine texture: real scenes are not flat, and flat frames would make
        // JPEG (and so the bench) unrealistically cheap.
        let mut noise = 0x9e37_79b9u32;
        for y in 0..h {
            for x in 0..w {
                noise ^= noise << 13;
                noise ^= noise >> 17;
                noise ^= noise << 5;
                let grain = (noise % 25) as i32 - 12;
                let shade = |v: usize| (v as i32 + grain).clamp(0, 255) as u8;
                background.extend_from_slice(&[shade(x * 255 / w), shade(y * 255 / h), shade(128)]);
            }
        }
        SyntheticCamera {
            name: description.name.clone(),
            width: description.width,
            height: description.height,
            background,
        }
    }

    fn capture(&mut self, time_ns: u64) -> CameraFrame {
        let mut rgb = self.background.clone();
        let w = self.width as usize;
        let bar = ((time_ns / 10_000_000) as usize) % w;
        for row in rgb.chunks_exact_mut(w * 3) {
            for px in row[bar * 3..(bar + 16).min(w) * 3].chunks_exact_mut(3) {
                px.copy_from_slice(&[255, 255, 255]);
            }
        }
        CameraFrame::rgb(self.name.clone(), time_ns, self.width, self.height, rgb)
    }
}

/// CPU seconds this process used so far, all threads.
fn cpu_seconds() -> f64 {
    // SAFETY: getrusage only writes the struct we pass.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}
