//! Camera frames as they come off a camera, with the time they were captured.

use serde::{Deserialize, Serialize};

/// The pixels of one frame, in the form the camera delivered them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum FramePixels {
    /// Row-major RGB, 3 bytes a pixel, no padding.
    Rgb8(Vec<u8>),
    /// A complete JPEG image, as UVC cameras often deliver it.
    Jpeg(Vec<u8>),
}

/// One image from one camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFrame {
    /// The camera's name in the rig description (e.g. `birdseye`, `left_wrist`).
    pub camera: String,
    /// Capture time in nanoseconds on the rig's clock: when the exposure happened, not when the
    /// frame arrived, so observations can be aligned across cameras and robot state.
    pub capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: FramePixels,
}

impl CameraFrame {
    /// An RGB frame; panics if the buffer does not hold `width * height * 3` bytes, which would be
    /// a bug in the camera driver, not bad input.
    pub fn rgb(
        camera: impl Into<String>,
        capture_ns: u64,
        width: u32,
        height: u32,
        rgb: Vec<u8>,
    ) -> Self {
        assert_eq!(
            rgb.len(),
            width as usize * height as usize * 3,
            "RGB buffer does not match {width}x{height}"
        );
        CameraFrame {
            camera: camera.into(),
            capture_ns,
            width,
            height,
            pixels: FramePixels::Rgb8(rgb),
        }
    }
}
