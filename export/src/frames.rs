//! One episode resampled at the export's frame rate: states, actions, landmarks, who had
//! control, and every camera's image, frame by frame.

use recorder::{ControlSource, EpisodeReader, EpisodeSource, RgbImage};
use rig::ACTION_DIM;

use crate::select::ChosenEpisode;
use crate::{ExportError, ImageSize, Result};

/// An episode's frames, in time order.
#[derive(Debug, Clone)]
pub struct EpisodeFrames {
    pub states: Vec<[f32; ACTION_DIM]>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// Cloth landmarks, flattened x, y, z per landmark; `None` when the episode has none.
    pub environment: Option<Vec<Vec<f32>>>,
    /// The landmarks' names, in the order they were recorded.
    pub landmark_names: Vec<String>,
    /// A person (or the simulated expert) had control.
    pub intervention: Vec<bool>,
    /// Camera names, in the order of `images`.
    pub cameras: Vec<String>,
    /// Per camera, one image per frame.
    pub images: Vec<Vec<RgbImage>>,
}

impl EpisodeFrames {
    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// Names of the flattened landmark coordinates (`waist_x`, ...), when there are landmarks.
    pub fn environment_names(&self) -> Option<Vec<String>> {
        self.environment.as_ref()?;
        let axes = |name: &String| ["x", "y", "z"].map(|axis| format!("{name}_{axis}"));
        Some(self.landmark_names.iter().flat_map(axes).collect())
    }
}

/// Reads an episode at `fps`, resizing every image to `size` when given.
pub fn read(
    reader: &EpisodeReader,
    episode: &ChosenEpisode,
    fps: u32,
    size: Option<ImageSize>,
) -> Result<EpisodeFrames> {
    if let Some(robot) = &reader.meta().foreign_robot {
        return Err(ExportError::Episode {
            id: episode.row.id.clone(),
            detail: format!(
                "is of a robot crease does not drive ({}, {} state values); the export writes \
                 crease's arm layout only: leave it out with --episodes",
                robot.robot_type,
                robot.state_names.len()
            ),
        });
    }
    let mut steps = reader.training_steps(fps as f64, None, 0)?;
    if steps.steps.is_empty() {
        return Err(ExportError::Episode {
            id: episode.row.id.clone(),
            detail: "has no moment with every camera's image, a state and a command; \
                     leave it out with --episodes"
                .into(),
        });
    }
    // Before the first control tick: whoever records demonstrations is a person.
    let before_first_tick = match reader.meta().source {
        EpisodeSource::Demonstration => ControlSource::Operator,
        _ => ControlSource::Policy,
    };
    let environment = (steps.steps.iter())
        .map(|s| (s.landmarks.as_ref()).map(|l| l.iter().flatten().copied().collect()))
        .collect::<Option<Vec<Vec<f32>>>>();
    let mut images = vec![Vec::with_capacity(steps.steps.len()); steps.cameras.len()];
    // The decoded images move into the frames (a copy would double an episode's memory).
    for step in &mut steps.steps {
        for (camera, image) in images.iter_mut().zip(std::mem::take(&mut step.images)) {
            camera.push(match size {
                Some(size) => resize(&image, size),
                None => image,
            });
        }
    }
    Ok(EpisodeFrames {
        states: steps.steps.iter().map(|s| arm_vector(&s.state)).collect(),
        actions: steps.steps.iter().map(|s| arm_vector(&s.action)).collect(),
        environment,
        landmark_names: steps.landmark_names,
        intervention: (steps.steps.iter())
            .map(|s| reader.control_at(s.time_ns).unwrap_or(before_first_tick))
            .map(|source| source == ControlSource::Operator)
            .collect(),
        cameras: steps.cameras,
        images,
    })
}

/// The numbers of crease's arms (the only layout read above) as a fixed-width vector.
fn arm_vector(values: &[f32]) -> [f32; ACTION_DIM] {
    values
        .try_into()
        .expect("an episode of crease's rig has per arm x, y, z, yaw, gripper")
}

/// Bilinear resampling, pixel centres aligned (as OpenCV's `INTER_LINEAR`).
pub fn resize(image: &RgbImage, size: ImageSize) -> RgbImage {
    if (image.width, image.height) == (size.width, size.height) {
        return image.clone();
    }
    let (w, h) = (image.width as usize, image.height as usize);
    let source = |x: usize, y: usize, c: usize| image.data[(y * w + x) * 3 + c] as f32;
    let axis = |out: usize, into: u32, len: usize| {
        let scale = len as f32 / into as f32;
        let at = ((out as f32 + 0.5) * scale - 0.5).clamp(0.0, (len - 1) as f32);
        let low = at.floor() as usize;
        (low, (low + 1).min(len - 1), at - low as f32)
    };
    let mut data = Vec::with_capacity(size.width as usize * size.height as usize * 3);
    for y in 0..size.height as usize {
        let (y0, y1, fy) = axis(y, size.height, h);
        for x in 0..size.width as usize {
            let (x0, x1, fx) = axis(x, size.width, w);
            for c in 0..3 {
                let top = source(x0, y0, c) * (1.0 - fx) + source(x1, y0, c) * fx;
                let bottom = source(x0, y1, c) * (1.0 - fx) + source(x1, y1, c) * fx;
                data.push((top * (1.0 - fy) + bottom * fy).round() as u8);
            }
        }
    }
    RgbImage {
        width: size.width,
        height: size.height,
        data,
    }
}
