//! One camera's frames from a recorded crease episode, delivered again at their recorded pace
//! (or faster): a [`FrameSource`], so the whole camera pipeline (conversion, resizing, health,
//! faults) runs without hardware; [`ReplayCamera::into_camera`] makes it a `rig::Camera`.

use std::path::{Path, PathBuf};
use std::thread;
use std::time::{Duration, Instant};

use recorder::{EpisodeReader, RecorderError, StoredFrame};
use rig::CameraDescription;

use crate::camera::{CameraOptions, CaptureError, FrameSource, RawFrame, V4l2Camera};
use crate::v4l2::PixelFormat;

/// A recorded camera, replayed.
pub struct ReplayCamera {
    path: PathBuf,
    description: CameraDescription,
    frames: Vec<StoredFrame>,
    speed: f64,
    next: usize,
    /// When the first frame was delivered.
    start: Option<Instant>,
}

/// Why an episode's camera cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] RecorderError),
    #[error("{} has no camera {camera}; it has: {available}", path.display())]
    NoCamera {
        path: PathBuf,
        camera: String,
        available: String,
    },
    #[error("{} has no frames of camera {camera}", path.display())]
    NoFrames { path: PathBuf, camera: String },
    #[error("a replay speed must be above 0, got {0}")]
    BadSpeed(f64),
}

impl ReplayCamera {
    /// Loads `camera`'s frames from the episode at `path`, to be delivered `speed` times as fast
    /// as recorded (1.0: the recorded pace; `f64::INFINITY`: as fast as they are asked for).
    pub fn open(path: impl AsRef<Path>, camera: &str, speed: f64) -> Result<Self, ReplayError> {
        if speed.is_nan() || speed <= 0.0 {
            return Err(ReplayError::BadSpeed(speed));
        }
        let path = path.as_ref().to_path_buf();
        let reader = EpisodeReader::open(&path)?;
        let Some(description) = reader.meta().rig.camera(camera).cloned() else {
            return Err(ReplayError::NoCamera {
                path,
                camera: camera.to_string(),
                available: reader.cameras().join(", "),
            });
        };
        let frames = reader.frames(camera).to_vec();
        if frames.is_empty() {
            return Err(ReplayError::NoFrames {
                path,
                camera: camera.to_string(),
            });
        }
        Ok(ReplayCamera {
            path,
            description,
            frames,
            speed,
            next: 0,
            start: None,
        })
    }

    /// The camera as the episode's rig description recorded it.
    pub fn description(&self) -> &CameraDescription {
        &self.description
    }

    /// The replay as a camera of the recorded description, its device named after the file.
    pub fn into_camera(self, options: CameraOptions) -> V4l2Camera {
        let description = self.description.clone();
        let device = format!("replay of {}", self.path.display());
        V4l2Camera::from_source(description, device, Box::new(self), options)
    }

    /// When frame `index` is due: as long after the first delivery as it was recorded after
    /// the first frame, divided by the speed. The end (`index` past the last) comes one mean
    /// frame interval after the last frame, so the last frame is the newest as long as others.
    fn due(&mut self, index: usize) -> Instant {
        let start = *self.start.get_or_insert_with(Instant::now);
        let since_first = |frame: &StoredFrame| frame.capture_ns - self.frames[0].capture_ns;
        let recorded_ns = match self.frames.get(index) {
            Some(frame) => since_first(frame),
            None => {
                let last = since_first(&self.frames[self.frames.len() - 1]);
                last + last / (self.frames.len() as u64 - 1).max(1)
            }
        };
        start + Duration::from_nanos(recorded_ns).div_f64(self.speed)
    }
}

impl FrameSource for ReplayCamera {
    fn next_frame(&mut self, timeout: Duration) -> Result<RawFrame, CaptureError> {
        let due = self.due(self.next);
        let wait = due.saturating_duration_since(Instant::now());
        if wait > timeout {
            thread::sleep(timeout);
            return Err(CaptureError::Timeout(timeout));
        }
        thread::sleep(wait);
        let Some(frame) = self.frames.get(self.next).cloned() else {
            return Err(CaptureError::ReplayEnded {
                path: self.path.display().to_string(),
                camera: self.description.name.clone(),
                frames: self.frames.len(),
            });
        };
        self.next += 1;
        Ok(RawFrame {
            data: frame.jpeg,
            format: PixelFormat::Mjpeg,
            width: self.description.width,
            height: self.description.height,
            captured: due,
            sequence: (self.next - 1) as u32,
        })
    }
}

#[cfg(test)]
mod tests {
    use rig::{Camera, CameraFrame, FramePixels};

    use super::*;

    /// An episode with one 32x24 camera (`cam0`) and `count` flat frames 100 ms apart, frame
    /// `i` of grey level `40 * i`.
    fn episode(dir: &Path, count: u64) -> PathBuf {
        let path = dir.join("episode.mcap");
        let rig = recorder::bench::synthetic_rig(1, 32, 24, 10.0, 10.0);
        let meta = recorder::EpisodeMeta::new(
            rig::task::TaskKey::new("shirt", "pref_1"),
            "tester",
            recorder::EpisodeSource::Demonstration,
            rig,
        );
        let options = recorder::WriterOptions {
            block_when_full: true,
            ..recorder::WriterOptions::default()
        };
        let mut writer = recorder::EpisodeWriter::create(&path, meta, options).unwrap();
        for i in 0..count {
            let grey = vec![(40 * i) as u8; 32 * 24 * 3];
            let frame = CameraFrame::rgb("cam0", 1_000_000_000 + i * 100_000_000, 32, 24, grey);
            writer.record_frame(&frame).unwrap();
        }
        writer.finish().unwrap();
        path
    }

    fn grey_level(frame: &RawFrame) -> u8 {
        let image = crate::convert::mjpeg_to_rgb(&frame.data).unwrap();
        assert_eq!((image.width, image.height), (frame.width, frame.height));
        image.data[image.data.len() / 2]
    }

    #[test]
    fn frames_come_back_in_order_at_the_recorded_pace_then_end() {
        let dir = tempfile::tempdir().unwrap();
        let path = episode(dir.path(), 5);
        let mut replay = ReplayCamera::open(&path, "cam0", 1.0).unwrap();
        assert_eq!(replay.description().width, 32);
        let began = Instant::now();
        let mut frames = Vec::new();
        while frames.len() < 5 {
            match replay.next_frame(Duration::from_millis(30)) {
                Ok(frame) => frames.push(frame),
                Err(CaptureError::Timeout(_)) => {}
                Err(other) => panic!("{other}"),
            }
        }
        let took = began.elapsed();
        assert!(
            took >= Duration::from_millis(400) && took < Duration::from_secs(3),
            "{took:?}"
        );
        for (i, frame) in frames.iter().enumerate() {
            assert_eq!(frame.sequence, i as u32);
            assert!(grey_level(frame).abs_diff(40 * i as u8) <= 2);
        }
        let spacing = frames[4].captured - frames[0].captured;
        assert_eq!(spacing, Duration::from_millis(400));
        // The end is due one frame interval after the last frame.
        let end = replay.next_frame(Duration::from_millis(200)).unwrap_err();
        assert!(end.to_string().contains("ended after 5 frames"), "{end}");
    }

    #[test]
    fn faster_replays_wait_less() {
        let dir = tempfile::tempdir().unwrap();
        let path = episode(dir.path(), 5);
        let mut replay = ReplayCamera::open(&path, "cam0", f64::INFINITY).unwrap();
        let began = Instant::now();
        for _ in 0..5 {
            replay.next_frame(Duration::from_millis(10)).unwrap();
        }
        assert!(began.elapsed() < Duration::from_millis(200));
        let mut quadruple = ReplayCamera::open(&path, "cam0", 4.0).unwrap();
        let first = quadruple.next_frame(Duration::from_secs(1)).unwrap();
        let second = quadruple.next_frame(Duration::from_secs(1)).unwrap();
        assert_eq!(second.captured - first.captured, Duration::from_millis(25));
    }

    #[test]
    fn a_missing_camera_names_the_ones_there_are() {
        let dir = tempfile::tempdir().unwrap();
        let path = episode(dir.path(), 1);
        let error = ReplayCamera::open(&path, "birdseye", 1.0).err().unwrap();
        assert!(
            error
                .to_string()
                .ends_with("has no camera birdseye; it has: cam0"),
            "{error}"
        );
        let error = ReplayCamera::open(&path, "cam0", 0.0).err().unwrap();
        assert!(matches!(error, ReplayError::BadSpeed(_)));
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let empty = episode(&dir.path().join("sub"), 0);
        assert!(matches!(
            ReplayCamera::open(empty, "cam0", 1.0),
            Err(ReplayError::NoFrames { .. })
        ));
    }

    #[test]
    fn a_replayed_camera_delivers_rgb_then_faults_when_the_episode_ends() {
        let dir = tempfile::tempdir().unwrap();
        let path = episode(dir.path(), 3);
        let epoch = Instant::now();
        let mut camera = ReplayCamera::open(&path, "cam0", 1.0)
            .unwrap()
            .into_camera(CameraOptions::new(epoch));
        assert_eq!(camera.description().name, "cam0");
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut seen = Vec::new();
        while camera.fault().is_none() {
            assert!(Instant::now() < deadline, "the replay never ended");
            if let Ok(frame) = camera.capture() {
                let FramePixels::Rgb8(rgb) = &frame.pixels else {
                    panic!("not RGB")
                };
                seen.push((frame.capture_ns, rgb[0]));
            }
            thread::sleep(Duration::from_millis(5));
        }
        seen.dedup();
        let levels: Vec<u8> = seen.iter().map(|&(_, level)| level).collect();
        assert_eq!(levels.len(), 3, "{seen:?}");
        assert!(
            levels
                .iter()
                .zip([0u8, 40, 80])
                .all(|(&l, want)| l.abs_diff(want) <= 2)
        );
        assert!(
            camera
                .health()
                .frame_rate_hz
                .is_some_and(|hz| (hz - 10.0).abs() < 0.5)
        );
        let fault = camera.fault().unwrap();
        assert!(fault.device.starts_with("replay of ") && fault.detail.contains("ended after 3"));
    }
}
