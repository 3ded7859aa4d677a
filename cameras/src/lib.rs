//! Camera capture for crease's real rig, written directly against the Linux V4L2 ioctl API
//! (no bindgen, no system libraries): UVC cameras and a RealSense D435's colour node.
//!
//! - [`v4l2`]: the kernel's structs and ioctls, and a safe [`Device`] / [`Stream`]
//!   (memory-mapped buffers, poll, driver timestamps).
//! - [`convert`]: YUYV and MJPEG to RGB8, and an area-average resize.
//! - [`select`]: which node is which camera (`/dev/video4`, `name:...`, `serial:...`).
//! - [`camera`]: [`V4l2Camera`], a `rig::Camera` capturing on its own thread, with health and
//!   faults, over any [`FrameSource`].
//! - [`config`]: the `[[cameras]]` tables of a rig file, validated, and opening each camera.
//! - [`replay`]: a recorded episode's camera as a frame source, for running the pipeline
//!   without hardware.
//!
//! ```text
//! let info = cameras::select::find(&"serial:843112071234".parse()?)?;
//! let mode = CaptureMode { width: 640, height: 480, format: PixelFormat::Yuyv, fps: 30 };
//! let camera = V4l2Camera::open(description, &info.path, &mode, CameraOptions::new(rig_epoch))?;
//! camera.capture()?;           // the newest frame, RGB at the description's size, never waits
//! camera.fault(); camera.health();
//! ```

pub mod camera;
pub mod config;
pub mod convert;
pub mod replay;
pub mod select;
pub mod v4l2;

pub use camera::{
    CameraFault, CameraHealth, CameraOptions, CaptureError, FrameSource, RawFrame, V4l2Camera,
};
pub use config::{CameraConfig, CameraConfigError, CameraOpenError, CameraSource};
pub use replay::{ReplayCamera, ReplayError};
pub use select::{DeviceInfo, DeviceSpec, SelectError};
pub use v4l2::{CaptureMode, Device, FourCc, PixelFormat, Stream, V4l2Error};
