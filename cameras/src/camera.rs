//! One camera of the real rig as a `rig::Camera`. Capture runs on a thread of the camera's own,
//! so the control loop never waits on a camera: the thread converts each frame to RGB and
//! resizes it once, to the description's size (what the policy and the live view use), and
//! keeps only the newest. A camera that stops delivering is a fault like an arm's: no frame for
//! [`CameraOptions::stall_after`] and [`V4l2Camera::fault`] says so, naming camera and device.
//!
//! The thread reads any [`FrameSource`]: a V4L2 [`Stream`], a
//! [`ReplayCamera`](crate::replay::ReplayCamera), or a test's fake.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rig::{CameraDescription, CameraFrame, DeviceStatus, RigError, RigFault};

use crate::convert::{ConvertError, downscale, mjpeg_to_rgb, yuyv_to_rgb};
use crate::v4l2::{CaptureMode, Device, PixelFormat, Stream, V4l2Error, monotonic_now};

/// One frame as a source delivers it, before conversion.
#[derive(Debug, Clone, PartialEq)]
pub struct RawFrame {
    /// Packed YUYV rows, or one JPEG.
    pub data: Vec<u8>,
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// When the exposure happened.
    pub captured: Instant,
    /// The source's frame counter; gaps are counted as dropped frames.
    pub sequence: u32,
}

/// Where a camera's frames come from.
pub trait FrameSource: Send {
    /// The next frame, waiting at most `timeout` for it.
    fn next_frame(&mut self, timeout: Duration) -> Result<RawFrame, CaptureError>;
}

/// Why a source delivered no frame.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// None arrived in time; the source may still deliver later.
    #[error("no frame within {} ms", .0.as_millis())]
    Timeout(Duration),
    #[error(transparent)]
    Device(V4l2Error),
    /// A replay has delivered all its frames.
    #[error("the replay of camera {camera} from {path} ended after {frames} frames")]
    ReplayEnded {
        path: String,
        camera: String,
        frames: usize,
    },
}

/// How a camera's health is judged and its frames timed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraOptions {
    /// The rig clock's zero: frames' `capture_ns` count from it, as the arms' states do.
    pub epoch: Instant,
    /// No frame for this long is a fault; `None`: 5 frame periods of the description's rate,
    /// at least 0.5 s (a USB camera's exposure can stretch a frame or two, not five).
    pub stall_after: Option<Duration>,
}

/// A camera's fault, naming it and its device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraFault {
    /// The camera's name in the rig description.
    pub camera: String,
    /// Its device (`/dev/video4`, `replay of ep.mcap`).
    pub device: String,
    pub detail: String,
}

/// How a camera is doing, for the window's device list (as `lite6::ArmHealth` for an arm).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraHealth {
    pub fault: Option<CameraFault>,
    /// Age of the newest frame, from its capture.
    pub frame_age: Option<Duration>,
    /// Frames per second, as they are captured (smoothed).
    pub frame_rate_hz: Option<f64>,
    /// Frames that never became the newest, from the gaps in the source's sequence numbers:
    /// lost by the driver, or rejected here (damaged, undecodable).
    pub dropped_frames: u64,
}

/// A camera capturing on its own thread; see the module docs.
pub struct V4l2Camera {
    description: CameraDescription,
    device: String,
    stall_after: Duration,
    started: Instant,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

/// Buffers the driver fills while one is being converted: a few frame periods of slack.
const BUFFERS: u32 = 4;
/// Longest wait for a frame before the thread looks at its quit flag again.
const POLL_INTERVAL: Duration = Duration::from_millis(100);
/// Weight of the newest interval in the frame rate, as for the arms' reports.
const RATE_SMOOTHING: f64 = 0.1;

impl std::fmt::Display for CameraFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", label(&self.camera, &self.device), self.detail)
    }
}

impl From<CameraFault> for RigFault {
    fn from(fault: CameraFault) -> RigFault {
        RigFault {
            device: label(&fault.camera, &fault.device),
            detail: fault.detail,
        }
    }
}

impl CameraOptions {
    /// Frames timed from `epoch`, the stall time from the frame rate.
    pub fn new(epoch: Instant) -> CameraOptions {
        CameraOptions {
            epoch,
            stall_after: None,
        }
    }
}

impl V4l2Camera {
    /// Opens the node at `path`, streams `mode` from it and starts the capture thread.
    pub fn open(
        description: CameraDescription,
        path: &std::path::Path,
        mode: &CaptureMode,
        options: CameraOptions,
    ) -> Result<V4l2Camera, V4l2Error> {
        let stream = Device::open(path)?.start(mode, BUFFERS)?;
        let device = path.display().to_string();
        Ok(V4l2Camera::from_source(
            description,
            device,
            Box::new(stream),
            options,
        ))
    }

    /// Starts the capture thread on any source; `device` names it in faults.
    pub fn from_source(
        description: CameraDescription,
        device: String,
        source: Box<dyn FrameSource>,
        options: CameraOptions,
    ) -> V4l2Camera {
        let period = Duration::from_secs_f64(1.0 / description.fps.max(0.1));
        let stall_after = options
            .stall_after
            .unwrap_or((period * 5).max(Duration::from_millis(500)));
        let shared = Arc::new(Shared::default());
        let pipeline = Pipeline {
            camera: description.name.clone(),
            width: description.width,
            height: description.height,
            epoch: options.epoch,
        };
        let thread = {
            let shared = shared.clone();
            std::thread::spawn(move || pipeline.run(source, &shared))
        };
        V4l2Camera {
            description,
            device,
            stall_after,
            started: Instant::now(),
            shared,
            thread: Some(thread),
        }
    }

    /// Why the camera is not delivering: the source failed (it stays failed), or no frame came
    /// for the stall time (until frames come again). `None` while frames arrive.
    pub fn fault(&self) -> Option<CameraFault> {
        let status = lock(&self.shared.status);
        let detail = if let Some(failure) = &status.failure {
            failure.clone()
        } else {
            let since = status.newest.as_ref().map_or(self.started, |n| n.captured);
            let silent = since.elapsed();
            if silent <= self.stall_after {
                return None;
            }
            // Worded the same however long the silence, so the loop sees one fault, not a new
            // one every tick.
            let mut detail = format!("no frame for over {:.2} s", self.stall_after.as_secs_f64());
            if let Some(rejected) = &status.rejected {
                detail += &format!("; the last frame was rejected: {rejected}");
            }
            detail
        };
        Some(CameraFault {
            camera: self.description.name.clone(),
            device: self.device.clone(),
            detail,
        })
    }

    /// The fault, the newest frame's age, the frame rate and the frames dropped.
    pub fn health(&self) -> CameraHealth {
        let fault = self.fault();
        let status = lock(&self.shared.status);
        CameraHealth {
            fault,
            frame_age: status.newest.as_ref().map(|n| n.captured.elapsed()),
            frame_rate_hz: status.rate_hz,
            dropped_frames: status.dropped_frames,
        }
    }

    /// The camera as the connection panel lists it.
    pub fn status(&self) -> DeviceStatus {
        let health = self.health();
        DeviceStatus {
            device: label(&self.description.name, &self.device),
            fault: health.fault.map(|f| f.detail),
            rate_hz: health.frame_rate_hz,
            last_heard: health.frame_age,
            reply_latency: None,
        }
    }
}

impl rig::Camera for V4l2Camera {
    fn description(&self) -> &CameraDescription {
        &self.description
    }

    /// The newest frame, at once (it may be one already returned: its `capture_ns` tells); the
    /// fault instead if there is one.
    fn capture(&mut self) -> Result<CameraFrame, RigError> {
        if let Some(fault) = self.fault() {
            let fault = RigFault::from(fault);
            return Err(RigError::Fault {
                device: fault.device,
                detail: fault.detail,
            });
        }
        match &lock(&self.shared.status).newest {
            Some(newest) => Ok(newest.frame.clone()),
            None => Err(RigError::Disconnected {
                device: label(&self.description.name, &self.device),
                detail: "no frame yet".to_string(),
            }),
        }
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        self.shared.quit.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl FrameSource for Stream {
    fn next_frame(&mut self, timeout: Duration) -> Result<RawFrame, CaptureError> {
        let mode = *self.mode();
        let frame = Stream::next_frame(self, timeout).map_err(|e| match e {
            V4l2Error::Timeout { timeout, .. } => CaptureError::Timeout(timeout),
            other => CaptureError::Device(other),
        })?;
        Ok(RawFrame {
            data: frame.data,
            format: mode.format,
            width: mode.width,
            height: mode.height,
            captured: monotonic_to_instant(frame.timestamp_ns),
            sequence: frame.sequence,
        })
    }
}

/// A CLOCK_MONOTONIC time as an `Instant` (the same clock on Linux, but std does not say so,
/// hence the offset from now rather than a cast).
fn monotonic_to_instant(ns: u64) -> Instant {
    let age = monotonic_now().saturating_sub(Duration::from_nanos(ns));
    let now = Instant::now();
    now.checked_sub(age).unwrap_or(now)
}

/// A camera as messages name it: `birdseye camera (/dev/video4)`.
fn label(camera: &str, device: &str) -> String {
    format!("{camera} camera ({device})")
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

#[derive(Default)]
struct Shared {
    status: Mutex<Status>,
    quit: AtomicBool,
}

#[derive(Default)]
struct Status {
    newest: Option<Newest>,
    rate_hz: Option<f64>,
    dropped_frames: u64,
    /// Why the source stopped for good.
    failure: Option<String>,
    /// Why a frame that arrived after the newest one was thrown away.
    rejected: Option<String>,
}

struct Newest {
    frame: CameraFrame,
    captured: Instant,
    sequence: u32,
}

/// What the capture thread turns raw frames into.
struct Pipeline {
    camera: String,
    width: u32,
    height: u32,
    epoch: Instant,
}

impl Pipeline {
    fn run(&self, mut source: Box<dyn FrameSource>, shared: &Shared) {
        while !shared.quit.load(Ordering::SeqCst) {
            // Convert before taking the lock: the control loop reads the newest frame meanwhile.
            let outcome = source
                .next_frame(POLL_INTERVAL)
                .map(|raw| (self.convert(&raw), raw));
            let mut status = lock(&shared.status);
            match outcome {
                Ok((Ok(frame), raw)) => status.publish(frame, &raw),
                Ok((Err(e), _)) => status.reject(e.to_string()),
                Err(CaptureError::Timeout(_)) => {}
                Err(e @ CaptureError::Device(V4l2Error::DamagedFrame { .. })) => {
                    status.reject(e.to_string())
                }
                Err(e) => {
                    status.failure = Some(e.to_string());
                    return;
                }
            }
        }
    }

    /// To RGB, then to the description's size.
    fn convert(&self, raw: &RawFrame) -> Result<CameraFrame, ConvertError> {
        let rgb = match raw.format {
            PixelFormat::Yuyv => yuyv_to_rgb(&raw.data, raw.width, raw.height)?,
            PixelFormat::Mjpeg => {
                let image = mjpeg_to_rgb(&raw.data)?;
                if (image.width, image.height) != (raw.width, raw.height) {
                    return Err(ConvertError::RgbSize {
                        width: raw.width,
                        height: raw.height,
                        expected: raw.width as usize * raw.height as usize * 3,
                        got: image.data.len(),
                    });
                }
                image.data
            }
        };
        let rgb = if (raw.width, raw.height) == (self.width, self.height) {
            rgb
        } else {
            downscale(&rgb, raw.width, raw.height, self.width, self.height)?
        };
        let capture_ns = raw
            .captured
            .saturating_duration_since(self.epoch)
            .as_nanos() as u64;
        Ok(CameraFrame::rgb(
            self.camera.clone(),
            capture_ns,
            self.width,
            self.height,
            rgb,
        ))
    }
}

impl Status {
    fn publish(&mut self, frame: CameraFrame, raw: &RawFrame) {
        if let Some(previous) = &self.newest {
            let interval = raw.captured.saturating_duration_since(previous.captured);
            let interval_hz = 1.0 / interval.as_secs_f64().max(1e-6);
            self.rate_hz = Some(match self.rate_hz {
                Some(rate) => rate + RATE_SMOOTHING * (interval_hz - rate),
                None => interval_hz,
            });
            // A counter that went backwards (a restarted stream) loses nothing.
            let gap = raw.sequence.wrapping_sub(previous.sequence);
            if (1..u32::MAX / 2).contains(&gap) {
                self.dropped_frames += u64::from(gap - 1);
            }
        }
        self.rejected = None;
        self.newest = Some(Newest {
            frame,
            captured: raw.captured,
            sequence: raw.sequence,
        });
    }

    /// A frame arrived but is unusable; its sequence gap counts it as dropped later.
    fn reject(&mut self, why: String) {
        self.rejected = Some(why);
    }
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc::{Receiver, Sender, channel};

    use rig::{Camera, CameraMount, FramePixels};

    use super::*;

    /// A source that delivers what the test sends, and times out while nothing is sent.
    struct FakeSource(Receiver<Result<RawFrame, CaptureError>>);

    impl FrameSource for FakeSource {
        fn next_frame(&mut self, timeout: Duration) -> Result<RawFrame, CaptureError> {
            self.0
                .recv_timeout(timeout)
                .unwrap_or(Err(CaptureError::Timeout(timeout)))
        }
    }

    fn description() -> CameraDescription {
        CameraDescription {
            name: "birdseye".into(),
            width: 2,
            height: 1,
            fps: 30.0,
            mount: CameraMount::BirdsEye,
        }
    }

    fn fake_camera(
        stall_after: Duration,
    ) -> (V4l2Camera, Sender<Result<RawFrame, CaptureError>>, Instant) {
        let (send, receive) = channel();
        let epoch = Instant::now();
        let options = CameraOptions {
            epoch,
            stall_after: Some(stall_after),
        };
        let source = Box::new(FakeSource(receive));
        let camera = V4l2Camera::from_source(description(), "/dev/video4".into(), source, options);
        (camera, send, epoch)
    }

    /// A 4x2 YUYV frame: the left half black, the right half white.
    fn yuyv_frame(captured: Instant, sequence: u32) -> RawFrame {
        let row = [16, 128, 16, 128, 235, 128, 235, 128];
        RawFrame {
            data: row.repeat(2),
            format: PixelFormat::Yuyv,
            width: 4,
            height: 2,
            captured,
            sequence,
        }
    }

    fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !done() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn frames_are_converted_and_resized_once_and_timed_on_the_rig_clock() {
        let (mut camera, send, epoch) = fake_camera(Duration::from_secs(2));
        let now = Instant::now();
        for sequence in 0..3 {
            let captured = now + Duration::from_millis(100) * sequence;
            send.send(Ok(yuyv_frame(captured, sequence))).unwrap();
        }
        wait_until("the third frame", || {
            camera.capture().is_ok_and(|f| {
                f.capture_ns >= (now - epoch + Duration::from_millis(200)).as_nanos() as u64
            })
        });
        let frame = camera.capture().unwrap();
        assert_eq!(
            (frame.camera.as_str(), frame.width, frame.height),
            ("birdseye", 2, 1)
        );
        assert_eq!(
            frame.pixels,
            FramePixels::Rgb8(vec![0, 0, 0, 255, 255, 255])
        );
        assert_eq!(
            frame.capture_ns,
            (now - epoch).as_nanos() as u64 + 200_000_000
        );
        let health = camera.health();
        assert_eq!(health.fault, None);
        let rate = health.frame_rate_hz.unwrap();
        assert!((rate - 10.0).abs() < 1e-6, "{rate}");
        assert_eq!(health.dropped_frames, 0);
    }

    #[test]
    fn a_camera_that_stops_delivering_faults_and_recovers_when_frames_return() {
        let (mut camera, send, _) = fake_camera(Duration::from_millis(300));
        send.send(Ok(yuyv_frame(Instant::now(), 7))).unwrap();
        wait_until("the first frame", || camera.capture().is_ok());
        wait_until("the stall fault", || camera.fault().is_some());
        let fault = camera.fault().unwrap();
        assert_eq!(
            (fault.camera.as_str(), fault.device.as_str()),
            ("birdseye", "/dev/video4")
        );
        assert!(fault.detail.starts_with("no frame for"), "{fault}");
        let error = camera.capture().unwrap_err().to_string();
        assert!(error.contains("birdseye camera (/dev/video4)"), "{error}");
        assert!(camera.status().fault.is_some());

        // Frames 8 and 9 were lost; 10 ends the stall.
        send.send(Ok(yuyv_frame(Instant::now(), 10))).unwrap();
        wait_until("the recovery", || camera.fault().is_none());
        assert_eq!(camera.health().dropped_frames, 2);
    }

    #[test]
    fn a_camera_that_never_delivers_faults_too() {
        let (mut camera, _send, _) = fake_camera(Duration::from_millis(200));
        let error = camera.capture().unwrap_err().to_string();
        assert!(error.contains("no frame yet"), "{error}");
        wait_until("the stall fault", || camera.fault().is_some());
        assert_eq!(camera.health().frame_age, None);
    }

    #[test]
    fn a_source_error_is_a_lasting_fault_that_carries_it() {
        let (camera, send, _) = fake_camera(Duration::from_secs(60));
        let unplugged = V4l2Error::Call {
            path: "/dev/video4".into(),
            call: "VIDIOC_DQBUF",
            source: std::io::Error::from_raw_os_error(libc::ENODEV),
        };
        send.send(Err(CaptureError::Device(unplugged))).unwrap();
        wait_until("the fault", || camera.fault().is_some());
        let detail = camera.fault().unwrap().detail;
        assert!(
            detail.contains("VIDIOC_DQBUF failed: No such device"),
            "{detail}"
        );
        // The thread has stopped: later frames change nothing.
        let _ = send.send(Ok(yuyv_frame(Instant::now(), 1)));
        std::thread::sleep(Duration::from_millis(50));
        assert!(camera.fault().is_some());
    }

    #[test]
    fn unusable_frames_are_skipped_and_named_in_the_stall_fault() {
        let (camera, send, _) = fake_camera(Duration::from_millis(300));
        let mut bad = yuyv_frame(Instant::now(), 0);
        bad.data.truncate(6);
        send.send(Ok(bad)).unwrap();
        let damaged = V4l2Error::DamagedFrame {
            path: "/dev/video4".into(),
            sequence: 1,
        };
        send.send(Err(CaptureError::Device(damaged))).unwrap();
        wait_until("the stall fault", || camera.fault().is_some());
        let detail = camera.fault().unwrap().detail;
        assert!(
            detail.contains("rejected: /dev/video4: frame 1 arrived damaged"),
            "{detail}"
        );
        let mut bad_jpeg = yuyv_frame(Instant::now(), 2);
        bad_jpeg.format = PixelFormat::Mjpeg;
        send.send(Ok(bad_jpeg)).unwrap();
        wait_until("the JPEG rejection", || {
            camera
                .fault()
                .is_some_and(|f| f.detail.contains("MJPEG frame of 16 bytes"))
        });
    }

    #[test]
    fn the_default_stall_time_is_five_frame_periods_but_half_a_second_at_least() {
        let stall = |fps: f64| {
            let (_send, receive) = channel();
            let description = CameraDescription {
                fps,
                ..description()
            };
            let options = CameraOptions::new(Instant::now());
            let camera = V4l2Camera::from_source(
                description,
                "x".into(),
                Box::new(FakeSource(receive)),
                options,
            );
            camera.stall_after
        };
        assert_eq!(stall(30.0), Duration::from_millis(500));
        assert_eq!(stall(5.0), Duration::from_secs(1));
    }

    #[test]
    fn faults_become_rig_faults_naming_the_camera() {
        let fault = CameraFault {
            camera: "left_wrist".into(),
            device: "/dev/video10".into(),
            detail: "no frame for 0.60 s".into(),
        };
        assert_eq!(
            fault.to_string(),
            "left_wrist camera (/dev/video10): no frame for 0.60 s"
        );
        let rig_fault = RigFault::from(fault);
        assert_eq!(rig_fault.device, "left_wrist camera (/dev/video10)");
    }

    #[test]
    fn monotonic_times_map_to_instants() {
        let ten_ms_ago = monotonic_now() - Duration::from_millis(10);
        let age = monotonic_to_instant(ten_ms_ago.as_nanos() as u64).elapsed();
        assert!(
            age >= Duration::from_millis(10) && age < Duration::from_secs(1),
            "{age:?}"
        );
    }
}
