//! The `[[cameras]]` tables of a rig file: each camera's name, mount, where its frames come from
//! (a V4L2 device, or a recorded episode's camera replayed), the mode it is captured in, and the
//! size its frames are recorded at and shown to the policy and the live view. Validated with
//! errors that name the file, the camera and the field, like the arms' tables.
//!
//! ```toml
//! [[cameras]]
//! name = "birdseye"
//! mount = "birds_eye"                 # or "left_wrist", "right_wrist"
//! device = "serial:843112071234"      # or "/dev/video4", "name:camera 435"
//! capture = { width = 640, height = 480, format = "yuyv", fps = 30 }   # or format = "mjpeg"
//! size = [224, 224]
//!
//! [[cameras]]
//! name = "left_wrist"
//! mount = "left_wrist"
//! replay = { episode = "demo/episodes/ep.mcap", camera = "left_wrist" }   # instead of device
//! size = [96, 96]
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use rig::{ArmSide, CameraDescription, CameraMount};
use serde::Deserialize;

use crate::camera::{CameraOptions, V4l2Camera};
use crate::replay::{ReplayCamera, ReplayError};
use crate::select::{self, DeviceSpec, SelectError};
use crate::v4l2::{CaptureMode, PixelFormat, V4l2Error};

/// One camera of a rig file.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Name, mount, the size frames are delivered at, and the frame rate.
    pub description: CameraDescription,
    pub source: CameraSource,
}

/// Where a camera's frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSource {
    /// A V4L2 node, captured in `mode`.
    Device { spec: DeviceSpec, mode: CaptureMode },
    /// One camera of a recorded episode, at its recorded pace.
    Replay { episode: PathBuf, camera: String },
}

/// Why a `[[cameras]]` table cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CameraConfigError {
    #[error("{file}: cameras[{index}]: {detail}")]
    Invalid {
        file: PathBuf,
        index: usize,
        detail: String,
    },
    #[error("{file}: camera {camera}: {field}: {detail}")]
    Field {
        file: PathBuf,
        camera: String,
        field: &'static str,
        detail: String,
    },
}

/// Why a configured camera did not start.
#[derive(Debug, thiserror::Error)]
pub enum CameraOpenError {
    #[error("camera {camera}: {source}")]
    Select {
        camera: String,
        #[source]
        source: SelectError,
    },
    #[error("camera {camera}: {source}")]
    Device {
        camera: String,
        #[source]
        source: V4l2Error,
    },
    #[error("camera {camera}: {source}")]
    Replay {
        camera: String,
        #[source]
        source: ReplayError,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    name: String,
    mount: String,
    device: Option<String>,
    capture: Option<RawCapture>,
    replay: Option<RawReplay>,
    size: [u32; 2],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCapture {
    width: u32,
    height: u32,
    format: String,
    fps: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawReplay {
    episode: PathBuf,
    camera: String,
}

/// The cameras of rig file `file`, from its `[[cameras]]` tables; a replayed episode's path is
/// taken relative to the file.
pub fn parse(file: &Path, tables: &[toml::Value]) -> Result<Vec<CameraConfig>, CameraConfigError> {
    let mut cameras: Vec<CameraConfig> = Vec::new();
    for (index, table) in tables.iter().enumerate() {
        let raw: RawCamera =
            table
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| CameraConfigError::Invalid {
                    file: file.into(),
                    index,
                    detail: e.message().to_string(),
                })?;
        let camera = validate(file, raw)?;
        if cameras
            .iter()
            .any(|c| c.description.name == camera.description.name)
        {
            return Err(field_error(
                file,
                &camera.description.name,
                "name",
                "two cameras have this name".into(),
            ));
        }
        cameras.push(camera);
    }
    Ok(cameras)
}

fn validate(file: &Path, raw: RawCamera) -> Result<CameraConfig, CameraConfigError> {
    let error = |field, detail: String| field_error(file, &raw.name, field, detail);
    let mount = match raw.mount.as_str() {
        "birds_eye" => CameraMount::BirdsEye,
        "left_wrist" => CameraMount::Wrist(ArmSide::Left),
        "right_wrist" => CameraMount::Wrist(ArmSide::Right),
        other => {
            return Err(error(
                "mount",
                format!("`{other}`: write birds_eye, left_wrist or right_wrist"),
            ));
        }
    };
    let [width, height] = raw.size;
    if !(8..=4096).contains(&width) || !(8..=4096).contains(&height) {
        return Err(error(
            "size",
            format!("{width}x{height}: 8 to 4096 pixels a side"),
        ));
    }
    let (source, fps) = match (&raw.device, &raw.capture, &raw.replay) {
        (Some(device), Some(capture), None) => {
            let spec = device
                .parse()
                .map_err(|e: SelectError| error("device", e.to_string()))?;
            let mode = capture_mode(capture).map_err(|detail| error("capture", detail))?;
            (CameraSource::Device { spec, mode }, f64::from(mode.fps))
        }
        (Some(_), None, None) => {
            return Err(error("capture", "a device needs its capture mode".into()));
        }
        (None, None, Some(replay)) => {
            let episode = file
                .parent()
                .unwrap_or(Path::new("."))
                .join(&replay.episode);
            let source = CameraSource::Replay {
                episode,
                camera: replay.camera.clone(),
            };
            (source, 0.0)
        }
        _ => {
            return Err(error(
                "device",
                "give either device (with capture) or replay, not both".into(),
            ));
        }
    };
    Ok(CameraConfig {
        description: CameraDescription {
            name: raw.name.clone(),
            width,
            height,
            fps,
            mount,
        },
        source,
    })
}

fn capture_mode(raw: &RawCapture) -> Result<CaptureMode, String> {
    let format = match raw.format.as_str() {
        "yuyv" => PixelFormat::Yuyv,
        "mjpeg" => PixelFormat::Mjpeg,
        other => return Err(format!("format `{other}`: write yuyv or mjpeg")),
    };
    if raw.width == 0 || raw.height == 0 || !(1..=240).contains(&raw.fps) {
        return Err(format!(
            "{}x{} at {} fps: a size above zero and 1 to 240 fps",
            raw.width, raw.height, raw.fps
        ));
    }
    Ok(CaptureMode {
        width: raw.width,
        height: raw.height,
        format,
        fps: raw.fps,
    })
}

fn field_error(
    file: &Path,
    camera: &str,
    field: &'static str,
    detail: String,
) -> CameraConfigError {
    CameraConfigError::Field {
        file: file.into(),
        camera: camera.to_string(),
        field,
        detail,
    }
}

impl CameraConfig {
    /// Starts the camera, its frames timed from `epoch` (the rig clock's zero). A replayed
    /// camera takes its frame rate from the episode.
    pub fn open(&self, epoch: Instant) -> Result<V4l2Camera, CameraOpenError> {
        let camera = || self.description.name.clone();
        let options = CameraOptions::new(epoch);
        match &self.source {
            CameraSource::Device { spec, mode } => {
                let info = select::find(spec).map_err(|source| CameraOpenError::Select {
                    camera: camera(),
                    source,
                })?;
                V4l2Camera::open(self.description.clone(), &info.path, mode, options).map_err(
                    |source| CameraOpenError::Device {
                        camera: camera(),
                        source,
                    },
                )
            }
            CameraSource::Replay {
                episode,
                camera: recorded,
            } => {
                let replay = ReplayCamera::open(episode, recorded, 1.0).map_err(|source| {
                    CameraOpenError::Replay {
                        camera: camera(),
                        source,
                    }
                })?;
                let description = CameraDescription {
                    fps: replay.description().fps,
                    ..self.description.clone()
                };
                let device = format!("replay of {}", episode.display());
                Ok(V4l2Camera::from_source(
                    description,
                    device,
                    Box::new(replay),
                    options,
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cameras(text: &str) -> Result<Vec<CameraConfig>, CameraConfigError> {
        let table: toml::Table = toml::from_str(text).unwrap();
        let tables = table["cameras"].as_array().unwrap().clone();
        parse(Path::new("rigs/lab.toml"), &tables)
    }

    const TWO: &str = r#"
[[cameras]]
name = "birdseye"
mount = "birds_eye"
device = "/dev/video4"
capture = { width = 640, height = 480, format = "yuyv", fps = 30 }
size = [224, 224]

[[cameras]]
name = "left_wrist"
mount = "left_wrist"
replay = { episode = "demo/ep.mcap", camera = "left_wrist" }
size = [96, 96]
"#;

    #[test]
    fn a_device_camera_and_a_replayed_one() {
        let cameras = cameras(TWO).unwrap();
        assert_eq!(cameras[0].description.fps, 30.0);
        assert_eq!(
            (cameras[0].description.width, cameras[0].description.height),
            (224, 224)
        );
        assert!(matches!(
            &cameras[0].source,
            CameraSource::Device { mode, .. } if mode.format == PixelFormat::Yuyv && mode.width == 640
        ));
        assert_eq!(
            cameras[1].description.mount,
            CameraMount::Wrist(ArmSide::Left)
        );
        assert_eq!(
            cameras[1].source,
            CameraSource::Replay {
                episode: "rigs/demo/ep.mcap".into(),
                camera: "left_wrist".into()
            },
            "relative to the rig file"
        );
    }

    #[test]
    fn the_paper_rigs_three_cameras_are_valid() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs/paper-arms.toml");
        let text = std::fs::read_to_string(&file).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let cameras = parse(&file, table["cameras"].as_array().unwrap()).unwrap();
        let names: Vec<&str> = cameras
            .iter()
            .map(|c| c.description.name.as_str())
            .collect();
        assert_eq!(names, ["birdseye", "left_wrist", "right_wrist"]);
        assert!(cameras.iter().all(|c| c.description.fps == 30.0));
    }

    #[test]
    fn errors_name_the_file_the_camera_and_the_field() {
        let cases = [
            (
                TWO.replacen("birds_eye", "ceiling", 1),
                "camera birdseye: mount",
            ),
            (
                TWO.replacen("\"yuyv\"", "\"h264\"", 1),
                "camera birdseye: capture",
            ),
            (
                TWO.replacen("/dev/video4", "video4", 1),
                "camera birdseye: device",
            ),
            (
                TWO.replacen("[96, 96]", "[0, 96]", 1),
                "camera left_wrist: size",
            ),
            (
                TWO.replacen("left_wrist\"\nmount", "birdseye\"\nmount", 1),
                "birdseye: name",
            ),
            (
                TWO.replacen(
                    "size = [96, 96]",
                    "size = [96, 96]\ndevice = \"/dev/video2\"",
                    1,
                ),
                "camera left_wrist: device",
            ),
            (
                TWO.replacen("mount = \"birds_eye\"", "mout = 1", 1),
                "cameras[0]",
            ),
        ];
        for (text, expected) in cases {
            let error = cameras(&text).unwrap_err().to_string();
            assert!(
                error.starts_with("rigs/lab.toml: ") && error.contains(expected),
                "{error} (wanted {expected})"
            );
        }
    }
}
