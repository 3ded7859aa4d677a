//! What a lab runs first on a rig file: `crease rig check` (every controller read without
//! changing anything, optionally a 1 cm jog of each arm and back) and `crease rig bench` (both
//! arms streamed on the control loop: reply latency, report rate, commands per second, largest
//! commanded step). Every motion goes through the control loop and its safety filter.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use drivers::hardware::open_arms;
use drivers::{ArmProbe, RigFile};

use crate::png_file;
use cameras::CameraConfig;
use rig::{ArmPair, ArmSide, Camera as _, FramePixels, PerArm, RigCommand, Robot};
use serde::Serialize;
use teleop::arbiter::{Operator, OperatorInput, TickContext};
use teleop::control::{ControlLoop, LoopConfig, Pacing};
use teleop::takeover::{EngageSignal, TakeoverReason};

/// What `crease rig check` found.
#[derive(Debug, Clone, Serialize)]
pub struct RigCheck {
    pub rig: String,
    pub arms: Vec<ArmCheck>,
    pub cameras: Vec<CameraCheck>,
}

impl RigCheck {
    /// Whether every device answered without an error or a warning.
    pub fn healthy(&self) -> bool {
        self.arms.iter().all(|arm| arm.problem.is_none())
            && self.cameras.iter().all(|camera| camera.problem.is_none())
    }
}

/// One camera, as the check found it.
#[derive(Debug, Clone, Serialize)]
pub struct CameraCheck {
    pub camera: String,
    /// Why it delivers no frames: not found, a mode the device refused, a stall.
    pub problem: Option<String>,
    /// Frames per second over the check.
    pub frame_rate_hz: Option<f64>,
    /// The frame saved, at the size the rig records.
    pub frame: Option<PathBuf>,
}

/// One arm's controller, as the check found it.
#[derive(Debug, Clone, Serialize)]
pub struct ArmCheck {
    pub arm: String,
    /// Where the arm is reached (a controller's command port).
    pub controller: String,
    /// What the arm says it is (a Lite6 controller's version answer: axes, arm type, model,
    /// box, firmware).
    pub version: Option<String>,
    /// Why the arm cannot be driven now: unreachable, not a Lite6, an error or warning present.
    pub problem: Option<String>,
    /// The measured end-effector position, table frame, metres.
    pub position: Option<[f64; 3]>,
    pub reply_ms_p50: Option<f64>,
    pub reply_ms_p99: Option<f64>,
    pub report_rate_hz: Option<f64>,
    /// The jog, when asked for and the arm was healthy.
    pub jog: Option<Jog>,
}

/// A 1 cm jog up and back, measured by the arm's own report.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Jog {
    /// Furthest the arm got from where it started, metres.
    pub out_m: f64,
    /// How far from its start the arm ended, metres.
    pub back_m: f64,
}

/// What `crease rig bench` measured on one arm.
#[derive(Debug, Clone, Serialize)]
pub struct ArmBench {
    pub arm: String,
    pub reply_ms_p50: f64,
    pub reply_ms_p99: f64,
    pub report_rate_hz: Option<f64>,
    pub commands_per_s: f64,
    pub largest_step_m: f64,
    /// The most one servo step may move at the rig file's speed limit.
    pub step_limit_m: f64,
}

/// What `crease rig bench` measured.
#[derive(Debug, Clone, Serialize)]
pub struct RigBench {
    pub rig: String,
    pub duration_s: f64,
    /// Control ticks per second the loop kept.
    pub control_rate_hz: f64,
    pub arms: Vec<ArmBench>,
}

/// How far the check's jog lifts each arm, and how fast.
const JOG_LIFT_M: f64 = 0.01;
const JOG_SPEED_M_S: f64 = 0.02;
/// How long the check listens to each camera.
const CAMERA_LISTEN: Duration = Duration::from_millis(1500);
/// Read-only calls timed per controller.
const PROBE_CALLS: usize = 50;
/// Radius and speed of the bench's circles.
const BENCH_RADIUS_M: f64 = 0.02;
const BENCH_SPEED_M_S: f64 = 0.05;

/// Reads every controller of `file` without changing anything and saves a frame of every
/// camera into `frames`; with `jog`, then lifts each healthy arm 1 cm and lowers it again, one
/// arm at a time.
pub fn check(file: &RigFile, frames: &Path, jog: bool) -> Result<RigCheck> {
    let cameras = cameras::config::parse(&file.file, &file.cameras)?;
    if !cameras.is_empty() {
        std::fs::create_dir_all(frames)
            .with_context(|| format!("creating {}", frames.display()))?;
    }
    let cameras = cameras
        .iter()
        .map(|camera| camera_check(camera, frames))
        .collect();
    let mut arms: Vec<ArmCheck> = ArmSide::BOTH
        .into_iter()
        .map(|side| arm_check(file, side))
        .collect();
    let healthy = arms.iter().all(|arm| arm.problem.is_none());
    if jog && healthy {
        let jogs = jog_both(file)?;
        for (arm, side) in arms.iter_mut().zip(ArmSide::BOTH) {
            arm.jog = Some(*jogs.get(side));
        }
    }
    Ok(RigCheck {
        rig: file.description.name.clone(),
        arms,
        cameras,
    })
}

/// Starts one camera, listens to it for [`CAMERA_LISTEN`] and saves its newest frame.
fn camera_check(config: &CameraConfig, frames: &Path) -> CameraCheck {
    let name = config.description.name.clone();
    let mut report = CameraCheck {
        camera: name.clone(),
        problem: None,
        frame_rate_hz: None,
        frame: None,
    };
    let mut camera = match config.open(Instant::now()) {
        Ok(camera) => camera,
        Err(error) => {
            report.problem = Some(error.to_string());
            return report;
        }
    };
    std::thread::sleep(CAMERA_LISTEN);
    report.frame_rate_hz = camera.health().frame_rate_hz;
    match camera.capture() {
        Ok(frame) => {
            let path = frames.join(format!("{name}.png"));
            let saved = match &frame.pixels {
                FramePixels::Rgb8(rgb) => {
                    png_file::write_rgb(&path, frame.width, frame.height, rgb)
                }
                FramePixels::Jpeg(_) => Err(anyhow::anyhow!("the camera delivered JPEG")),
            };
            match saved {
                Ok(()) => report.frame = Some(path),
                Err(error) => report.problem = Some(format!("{error:#}")),
            }
        }
        Err(error) => report.problem = Some(error.to_string()),
    }
    report
}

fn arm_check(file: &RigFile, side: ArmSide) -> ArmCheck {
    let config = file.arms.get(side);
    let mut report = ArmCheck {
        arm: format!("{side} arm"),
        controller: config.controller(),
        version: None,
        problem: None,
        position: None,
        reply_ms_p50: None,
        reply_ms_p99: None,
        report_rate_hz: None,
        jog: None,
    };
    match config.probe(PROBE_CALLS) {
        Ok(probe) => {
            describe_probe(&mut report, probe);
            let workspace = &file.description.arms.get(side).workspace;
            if report.problem.is_none() && !workspace.contains(report.position.unwrap_or_default())
            {
                // The first command would carry the arm into the box: make that a person's move.
                report.problem = Some(format!(
                    "the arm is outside its workspace box ({:?} .. {:?} m): move it inside by \
                     hand, or widen the box, before driving it",
                    workspace.min, workspace.max
                ));
            }
        }
        Err(error) => report.problem = Some(error.to_string()),
    }
    report
}

fn describe_probe(report: &mut ArmCheck, probe: ArmProbe) {
    report.reply_ms_p50 = Some(percentile_ms(&probe.reply_latencies, 0.5));
    report.reply_ms_p99 = Some(percentile_ms(&probe.reply_latencies, 0.99));
    report.version = Some(probe.version);
    report.position = Some(probe.position);
    report.report_rate_hz = probe.report_rate_hz;
    report.problem = probe.problem;
}

/// Brings both arms up and jogs each in turn; how far each got and came back.
fn jog_both(file: &RigFile) -> Result<PerArm<Jog>> {
    let pair = open_arms(file).context("starting the arms for the jog")?;
    let mut control = ControlLoop::new(pair, loop_config(file));
    let mut jog = |side: ArmSide| -> Result<Jog> {
        let start = control.rig_mut().read_state()?.arms.get(side).pose;
        let leg_s = JOG_LIFT_M / JOG_SPEED_M_S;
        let path = move |t: f64| {
            // Up at the jog speed, hold, down, hold: each leg `leg_s`.
            let lift = JOG_LIFT_M * (t / leg_s).min(1.0).min((3.0 - t / leg_s).max(0.0));
            let mut offsets = PerArm::<[f64; 3]>::default();
            offsets.get_mut(side)[2] = lift;
            offsets
        };
        control.set_sources(vec![Box::new(PathOperator::new(path))], None);
        let mut furthest: f64 = 0.0;
        run_for(&mut control, 4.0 * leg_s, |state| {
            furthest = furthest.max(state.arms.get(side).pose.distance(&start));
        })?;
        let end = control.rig_mut().read_state()?.arms.get(side).pose;
        Ok(Jog {
            out_m: furthest,
            back_m: end.distance(&start),
        })
    };
    let left = jog(ArmSide::Left)?;
    let right = jog(ArmSide::Right)?;
    Ok(PerArm { left, right })
}

/// Streams both arms round small circles for `duration` and measures the streaming.
pub fn bench(file: &RigFile, duration: Duration) -> Result<RigBench> {
    let pair = open_arms(file).context("starting the arms for the bench")?;
    let mut control = ControlLoop::new(pair, loop_config(file));
    let omega = BENCH_SPEED_M_S / BENCH_RADIUS_M;
    let circle = move |t: f64| {
        let offset = [
            BENCH_RADIUS_M * ((omega * t).cos() - 1.0),
            BENCH_RADIUS_M * (omega * t).sin(),
            0.0,
        ];
        PerArm {
            left: offset,
            right: offset,
        }
    };
    control.set_sources(vec![Box::new(PathOperator::new(circle))], None);
    let stats = |control: &ControlLoop<ArmPair>, side| {
        let arm = control.rig().arm(side);
        arm.stream_stats()
            .with_context(|| format!("{}: its driver keeps no streaming figures", arm.device()))
    };
    let before = [
        stats(&control, ArmSide::Left)?,
        stats(&control, ArmSide::Right)?,
    ];
    let ticks = run_for(&mut control, duration.as_secs_f64(), |_| {})?;
    let seconds = duration.as_secs_f64();
    let mut arms = Vec::new();
    for (side, before) in ArmSide::BOTH.into_iter().zip(before) {
        let after = stats(&control, side)?;
        let latencies: Vec<Duration> = after.reply_latencies.iter().copied().collect();
        let arm = control.rig().arm(side);
        arms.push(ArmBench {
            arm: arm.device(),
            reply_ms_p50: percentile_ms(&latencies, 0.5),
            reply_ms_p99: percentile_ms(&latencies, 0.99),
            report_rate_hz: arm.status().rate_hz,
            commands_per_s: (after.commands - before.commands) as f64 / seconds,
            largest_step_m: after.largest_step_m,
            step_limit_m: after.step_limit_m,
        });
    }
    Ok(RigBench {
        rig: file.description.name.clone(),
        duration_s: seconds,
        control_rate_hz: ticks as f64 / seconds,
        arms,
    })
}

fn loop_config(file: &RigFile) -> LoopConfig {
    LoopConfig {
        rate_hz: file.description.control_rate_hz,
        pacing: Pacing::RealTime,
        wake_on_input: false,
        ..LoopConfig::default()
    }
}

/// Runs the loop in real time for `seconds`, showing `each` every measured state; the ticks
/// run. A fault or e-stop ends it with the reason.
fn run_for(
    control: &mut ControlLoop<ArmPair>,
    seconds: f64,
    mut each: impl FnMut(&rig::RigState),
) -> Result<u64> {
    let ticks = (seconds * control.rate_hz()).ceil() as u64;
    let period = Duration::from_secs_f64(1.0 / control.rate_hz());
    let mut next = Instant::now();
    for _ in 0..ticks {
        let summary = control.tick()?;
        each(&summary.state);
        if let Some(reason) = control.estop_reason() {
            bail!("stopped: {reason}");
        }
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    Ok(ticks)
}

/// The `q`-quantile of `samples`, milliseconds; 0 for none.
fn percentile_ms(samples: &[Duration], q: f64) -> f64 {
    let mut sorted: Vec<f64> = samples.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    sorted.sort_by(f64::total_cmp);
    match sorted.len() {
        0 => 0.0,
        n => sorted[((n - 1) as f64 * q).round() as usize],
    }
}

/// An always-engaged operator that moves each arm along `path` (an offset from where it was
/// commanded when the path began, per arm, as a function of seconds since then).
struct PathOperator<P> {
    path: P,
    start: Option<(RigCommand, u64)>,
}

impl<P> PathOperator<P> {
    fn new(path: P) -> Self {
        PathOperator { path, start: None }
    }
}

impl<R, P: Fn(f64) -> PerArm<[f64; 3]> + Send> Operator<R> for PathOperator<P> {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        let (start, started_ns) = *self
            .start
            .get_or_insert((*context.commanded, context.now_ns));
        let offsets = (self.path)((context.now_ns - started_ns) as f64 * 1e-9);
        let mut command = start;
        for side in ArmSide::BOTH {
            let target = &mut command.arms.get_mut(side).target.position;
            for (k, offset) in offsets.get(side).iter().enumerate() {
                target[k] += offset;
            }
        }
        OperatorInput {
            signal: EngageSignal {
                engaged: true,
                reason: TakeoverReason::Key,
                by: "rig check".into(),
                detail: String::new(),
            },
            proposal: Some(command),
            received_at: None,
            safety: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lite6::fake::{FakeController, loopback_pair};

    fn fakes_and_file() -> (PerArm<FakeController>, RigFile) {
        let (fakes, text) = loopback_pair(Duration::from_millis(300)).unwrap();
        let file = RigFile::parse(std::path::Path::new("loopback.toml"), &text).unwrap();
        (fakes, file)
    }

    #[test]
    fn the_check_reads_both_controllers_and_moves_nothing_without_jog() {
        let (fakes, file) = fakes_and_file();
        let report = check(&file, tempfile::tempdir().unwrap().path(), false).unwrap();
        assert!(report.healthy(), "{report:?}");
        for arm in &report.arms {
            assert!(arm.version.as_deref().unwrap().contains("v2.0.0"));
            assert!(arm.reply_ms_p99.unwrap() >= arm.reply_ms_p50.unwrap());
            assert!(arm.report_rate_hz.unwrap() > 50.0, "{arm:?}");
            assert!(arm.jog.is_none());
        }
        for side in ArmSide::BOTH {
            let fake = fakes.get(side);
            assert!(
                fake.servo_log().is_empty(),
                "{side}: a servo command was sent"
            );
            assert!(!fake.arm().enabled, "{side}: the motors were enabled");
        }
    }

    #[test]
    fn the_jog_lifts_each_arm_a_centimetre_and_brings_it_back_through_the_filter() {
        let (fakes, file) = fakes_and_file();
        let report = check(&file, tempfile::tempdir().unwrap().path(), true).unwrap();
        for arm in &report.arms {
            let jog = arm.jog.expect("jogged");
            assert!((jog.out_m - JOG_LIFT_M).abs() < 0.002, "{arm:?}");
            assert!(jog.back_m < 0.001, "{arm:?}");
        }
        // Streamed in steps no longer than the rig file's speed limit allows per servo period.
        for side in ArmSide::BOTH {
            let log = fakes.get(side).servo_log();
            let max_speed = file.description.arms.get(side).limits.max_speed;
            let limit_mm = 1e3 * max_speed / drivers::lite6_arm::SERVO_RATE_HZ;
            let largest = log
                .windows(2)
                .map(|w| {
                    (0..3)
                        .map(|k| (w[1].pose[k] - w[0].pose[k]).powi(2))
                        .sum::<f32>()
                })
                .fold(0.0f32, f32::max)
                .sqrt();
            assert!(
                f64::from(largest) <= limit_mm + 1e-3,
                "{side}: {largest} mm"
            );
        }
    }

    #[test]
    fn an_arm_with_an_error_is_reported_with_its_code_and_not_jogged() {
        let (fakes, file) = fakes_and_file();
        fakes.right.raise_error(31);
        let report = check(&file, tempfile::tempdir().unwrap().path(), true).unwrap();
        assert!(!report.healthy());
        let problem = report.arms[1].problem.as_deref().unwrap();
        assert!(problem.contains("C31"), "{problem}");
        assert!(report.arms.iter().all(|arm| arm.jog.is_none()));
        assert_eq!(
            fakes.right.arm().error,
            31,
            "the error is left for the operator"
        );
    }

    #[test]
    fn an_arm_outside_its_workspace_is_a_problem_and_nothing_is_jogged() {
        let (fakes, mut file) = fakes_and_file();
        // The left fake starts at x = -0.463; a box that ends at -0.45 leaves it outside.
        file.description.arms.left.workspace.min[0] = -0.45;
        let report = check(&file, tempfile::tempdir().unwrap().path(), true).unwrap();
        let problem = report.arms[0].problem.as_deref().unwrap();
        assert!(problem.contains("outside its workspace box"), "{problem}");
        assert!(report.arms[1].problem.is_none());
        assert!(fakes.left.servo_log().is_empty() && fakes.right.servo_log().is_empty());
    }

    #[test]
    fn every_camera_gives_a_frame_saved_as_png_or_the_reason_it_cannot() {
        let dir = tempfile::tempdir().unwrap();
        let episode = crate::record::record_sample_episode(&dir.path().join("source")).unwrap();
        let (_fakes, mut file) = fakes_and_file();
        file.file = dir.path().join("rig.toml");
        let tables = format!(
            "[[cameras]]\nname = \"birdseye\"\nmount = \"birds_eye\"\nsize = [48, 32]\n\
             replay = {{ episode = \"{}\", camera = \"birdseye\" }}\n\
             [[cameras]]\nname = \"wrist\"\nmount = \"left_wrist\"\nsize = [48, 32]\n\
             device = \"/dev/crease-no-such-camera\"\n\
             capture = {{ width = 640, height = 480, format = \"yuyv\", fps = 30 }}\n",
            episode.display()
        );
        let table: toml::Table = toml::from_str(&tables).unwrap();
        file.cameras = table["cameras"].as_array().unwrap().clone();
        let frames = dir.path().join("frames");
        let report = check(&file, &frames, false).unwrap();
        let replayed = &report.cameras[0];
        assert_eq!(replayed.problem, None, "{replayed:?}");
        assert!(
            replayed
                .frame_rate_hz
                .is_some_and(|hz| (hz - 10.0).abs() < 1.0)
        );
        let png = png::Decoder::new(std::io::BufReader::new(
            std::fs::File::open(replayed.frame.as_ref().unwrap()).unwrap(),
        ));
        let info = png.read_info().unwrap().info().clone();
        assert_eq!(
            (info.width, info.height),
            (48, 32),
            "at the size the rig records"
        );
        let missing = report.cameras[1].problem.as_deref().unwrap();
        assert!(
            missing.contains("camera wrist") && missing.contains("crease-no-such-camera"),
            "{missing}"
        );
        assert!(!report.healthy());
    }

    #[test]
    fn the_bench_streams_both_arms_within_the_step_limit() {
        let (_fakes, file) = fakes_and_file();
        let bench = bench(&file, Duration::from_secs(1)).unwrap();
        assert!(bench.control_rate_hz > 40.0, "{bench:?}");
        for arm in &bench.arms {
            assert!(arm.commands_per_s > 60.0, "{arm:?}");
            assert!(arm.largest_step_m > 0.0 && arm.largest_step_m <= arm.step_limit_m + 1e-9);
            assert!(arm.reply_ms_p50 > 0.0 && arm.reply_ms_p99 >= arm.reply_ms_p50);
        }
    }
}
