//! Pinhole cameras: where a simulated camera sits, where it looks, and which pixel a point of the
//! scene lands on.

use rig::EePose;

use super::RenderError;
use super::gripper::GripperFrame;
use super::math::{Vec3, cross, dot, normalize, sub};
use super::scene::Table;

/// Geometry nearer to a camera than this (metres, along its view axis) is clipped away, so cloth
/// brushing past a wrist camera cannot project through it.
pub const NEAR_PLANE_M: f32 = 0.01;

/// Vertical field of view of the bird's-eye camera, degrees.
pub const BIRDS_EYE_FOV_DEG: f32 = 60.0;

/// Vertical field of view of a wrist camera, degrees (a RealSense D435 colour sensor sees about
/// 69 x 42; a little wider here so the fingers and the grasp point fit a square image).
pub const WRIST_FOV_DEG: f32 = 75.0;

/// Where a wrist camera sits in its gripper's frame (metres; x forward along the yaw, y left, z up,
/// origin at the tool centre point between the fingertips): behind and above the fingers.
pub const WRIST_CAMERA_MOUNT: [f32; 3] = [-0.07, 0.0, 0.08];

/// The point in the gripper's frame that a wrist camera looks at: below the tool centre point, so
/// the grasp point is near the image centre on approach and the fingertips show at the bottom.
pub const WRIST_CAMERA_AIM: [f32; 3] = [0.0, 0.0, -0.10];

/// Empty space left around the table in the bird's-eye view, as a fraction of the table size.
const BIRDS_EYE_MARGIN: f32 = 0.04;

/// A pinhole camera: a pose, a vertical field of view and an image size. Pixel `(0, 0)` is the
/// top-left corner of the image; pixel centres lie at half-integer coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    eye: Vec3,
    /// The view basis in world coordinates: image right, image down, viewing direction. It is
    /// right-handed, so triangle windings keep their sense in view space.
    right: Vec3,
    down: Vec3,
    forward: Vec3,
    /// Focal length in pixels.
    focal_px: f32,
    width: u32,
    height: u32,
}

impl CameraModel {
    /// A camera at `eye` looking at `target`, with `up` pointing to the top of the image (it need
    /// not be perpendicular to the viewing direction, only not parallel to it).
    pub fn look_at(
        eye: [f32; 3],
        target: [f32; 3],
        up: [f32; 3],
        fov_y_deg: f32,
        width: u32,
        height: u32,
    ) -> Result<Self, RenderError> {
        let invalid = |reason: String| Err(RenderError::Camera(reason));
        if width == 0 || height == 0 {
            return invalid(format!("image size {width}x{height} has no pixels"));
        }
        if !(fov_y_deg > 0.0 && fov_y_deg < 180.0) {
            return invalid(format!(
                "vertical field of view {fov_y_deg} degrees is outside (0, 180)"
            ));
        }
        if !eye.iter().chain(&target).chain(&up).all(|v| v.is_finite()) {
            return invalid(format!(
                "eye {eye:?}, target {target:?} or up {up:?} is not finite"
            ));
        }
        let Some(forward) = normalize(sub(target, eye)) else {
            return invalid(format!("eye and target coincide at {eye:?}"));
        };
        let Some(right) = normalize(cross(forward, up)) else {
            return invalid(format!(
                "up {up:?} is parallel to the viewing direction {forward:?}"
            ));
        };
        let down = cross(forward, right);
        let focal_px = 0.5 * height as f32 / (0.5 * fov_y_deg.to_radians()).tan();
        Ok(CameraModel {
            eye,
            right,
            down,
            forward,
            focal_px,
            width,
            height,
        })
    }

    /// The bird's-eye camera: straight above the table centre, looking down, high enough that the
    /// whole table fits the image. Image right is +x and image up is +y (away from the operator),
    /// as the rig frame defines them.
    pub fn birds_eye(table: &Table, width: u32, height: u32) -> Result<Self, RenderError> {
        let half_tan_y = (0.5 * BIRDS_EYE_FOV_DEG.to_radians()).tan();
        let half_tan_x = half_tan_y * width as f32 / height.max(1) as f32;
        let [half_x, half_y] = table.half_size_m.map(|h| h * (1.0 + BIRDS_EYE_MARGIN));
        let elevation = (half_x / half_tan_x).max(half_y / half_tan_y);
        Self::look_at(
            [0.0, 0.0, elevation],
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            BIRDS_EYE_FOV_DEG,
            width,
            height,
        )
    }

    /// The camera on the wrist of a gripper at `pose`: mounted at [`WRIST_CAMERA_MOUNT`] and aimed
    /// at [`WRIST_CAMERA_AIM`] in the gripper's frame, with the gripper's back at the top of the
    /// image, so the fingers show at the bottom and the view turns with the yaw.
    pub fn wrist(pose: &EePose, width: u32, height: u32) -> Result<Self, RenderError> {
        let frame = GripperFrame::new(pose);
        Self::look_at(
            frame.world_point(WRIST_CAMERA_MOUNT),
            frame.world_point(WRIST_CAMERA_AIM),
            frame.world_direction([-1.0, 0.0, 0.0]),
            WRIST_FOV_DEG,
            width,
            height,
        )
    }

    /// Image width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Where the camera is, in the rig frame.
    pub fn eye(&self) -> [f32; 3] {
        self.eye
    }

    /// The continuous pixel coordinates `[column, row]` a world point projects to, or `None` when
    /// it lies behind the near plane. Points outside the image still project (off the image).
    pub fn project(&self, point: [f32; 3]) -> Option<[f32; 2]> {
        let v = self.view_point(point);
        (v[2] >= NEAR_PLANE_M).then(|| self.view_to_pixel(v))
    }

    /// A world point in view coordinates: `[right, down, depth along the viewing direction]`.
    pub(crate) fn view_point(&self, point: Vec3) -> Vec3 {
        let d = sub(point, self.eye);
        [dot(d, self.right), dot(d, self.down), dot(d, self.forward)]
    }

    /// A world direction in view coordinates.
    pub(crate) fn view_direction(&self, direction: Vec3) -> Vec3 {
        [
            dot(direction, self.right),
            dot(direction, self.down),
            dot(direction, self.forward),
        ]
    }

    /// Pixel coordinates of a view-space point in front of the camera.
    pub(crate) fn view_to_pixel(&self, v: Vec3) -> [f32; 2] {
        let inv_depth = 1.0 / v[2];
        [
            0.5 * self.width as f32 + self.focal_px * v[0] * inv_depth,
            0.5 * self.height as f32 + self.focal_px * v[1] * inv_depth,
        ]
    }

    /// The world direction of the ray through pixel coordinates `[column, row]`, scaled so that
    /// its component along the viewing direction is 1 (a ray parameter is then a view depth).
    pub(crate) fn ray(&self, pixel: [f32; 2]) -> Vec3 {
        let x = (pixel[0] - 0.5 * self.width as f32) / self.focal_px;
        let y = (pixel[1] - 0.5 * self.height as f32) / self.focal_px;
        [0, 1, 2].map(|i| self.forward[i] + self.right[i] * x + self.down[i] * y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn overhead(width: u32, height: u32) -> CameraModel {
        CameraModel::look_at(
            [0.0, 0.0, 1.0],
            [0.0; 3],
            [0.0, 1.0, 0.0],
            60.0,
            width,
            height,
        )
        .unwrap()
    }

    #[test]
    fn the_target_lands_at_the_image_centre_and_axes_point_the_right_way() {
        let camera = overhead(96, 64);
        assert_eq!(camera.project([0.0; 3]), Some([48.0, 32.0]));
        let right = camera.project([0.1, 0.0, 0.0]).unwrap();
        let away = camera.project([0.0, 0.1, 0.0]).unwrap();
        assert!(
            right[0] > 48.0 && (right[1] - 32.0).abs() < 1e-4,
            "{right:?}"
        );
        assert!(away[1] < 32.0 && (away[0] - 48.0).abs() < 1e-4, "{away:?}");
        // 30 degrees off axis is the top edge of a 60 degree field of view.
        let edge = camera
            .project([0.0, 30f32.to_radians().tan(), 0.0])
            .unwrap();
        assert!(edge[1].abs() < 1e-3, "{edge:?}");
    }

    #[test]
    fn points_behind_the_near_plane_do_not_project() {
        let camera = overhead(32, 32);
        assert_eq!(camera.project([0.0, 0.0, 1.5]), None);
        assert_eq!(camera.project([0.0, 0.0, 1.0 - NEAR_PLANE_M * 0.5]), None);
    }

    #[test]
    fn rays_pass_through_the_points_that_project_to_their_pixel() {
        let camera = overhead(40, 30);
        let point = [0.12, -0.05, 0.03];
        let pixel = camera.project(point).unwrap();
        let ray = camera.ray(pixel);
        let depth = camera.view_point(point)[2];
        let along = [0, 1, 2].map(|i| camera.eye()[i] + ray[i] * depth);
        for i in 0..3 {
            assert!((along[i] - point[i]).abs() < 1e-5, "{along:?} vs {point:?}");
        }
    }

    #[test]
    fn bad_cameras_are_refused_with_the_reason() {
        let err = |r: Result<CameraModel, RenderError>| r.unwrap_err().to_string();
        let up = [0.0, 1.0, 0.0];
        assert!(err(CameraModel::look_at([0.0; 3], [0.0; 3], up, 60.0, 8, 8)).contains("coincide"));
        assert!(
            err(CameraModel::look_at(
                [0.0, 0.0, 1.0],
                [0.0; 3],
                [0.0, 0.0, 1.0],
                60.0,
                8,
                8
            ))
            .contains("parallel")
        );
        assert!(
            err(CameraModel::look_at(
                [0.0, 0.0, 1.0],
                [0.0; 3],
                up,
                60.0,
                0,
                8
            ))
            .contains("0x8")
        );
        assert!(
            err(CameraModel::look_at(
                [0.0, 0.0, 1.0],
                [0.0; 3],
                up,
                180.0,
                8,
                8
            ))
            .contains("field of view")
        );
        assert!(
            err(CameraModel::look_at(
                [f32::NAN, 0.0, 1.0],
                [0.0; 3],
                up,
                60.0,
                8,
                8
            ))
            .contains("not finite")
        );
    }

    #[test]
    fn the_birds_eye_camera_sees_the_whole_table() {
        let table = Table::default();
        let camera = CameraModel::birds_eye(&table, 96, 96).unwrap();
        let [hx, hy] = table.half_size_m;
        for corner in [
            [hx, hy, 0.0],
            [-hx, hy, 0.0],
            [hx, -hy, 0.0],
            [-hx, -hy, 0.0],
        ] {
            let [c, r] = camera.project(corner).unwrap();
            assert!(
                (0.0..96.0).contains(&c) && (0.0..96.0).contains(&r),
                "{corner:?} -> {c},{r}"
            );
        }
        // The table's longer side nearly fills the image: the margin is small.
        let [c, _] = camera.project([hx, 0.0, 0.0]).unwrap();
        assert!(c > 90.0, "{c}");
    }

    #[test]
    fn the_wrist_camera_sees_below_the_gripper_and_turns_with_its_yaw() {
        let pose = EePose::new(0.1, 0.2, 0.15, 0.7);
        let camera = CameraModel::wrist(&pose, 96, 96).unwrap();
        let below = [0.1, 0.2, 0.05];
        let [c, r] = camera.project(below).unwrap();
        assert!((c - 48.0).abs() < 1.0 && (r - 48.0).abs() < 1.0, "{c},{r}");
        // A point ahead of the gripper (along its yaw) shows towards the bottom of the image.
        let ahead = [0.1 + 0.05 * 0.7f32.cos(), 0.2 + 0.05 * 0.7f32.sin(), 0.05];
        let [c, r] = camera.project(ahead).unwrap();
        assert!((c - 48.0).abs() < 1.0 && r > 60.0, "{c},{r}");
    }
}
