//! The CPU rasteriser behind the simulated cameras: a z-buffered, perspective-correct triangle
//! renderer for the cloth, the grippers and the table, with Lambert plus ambient shading.
//!
//! - [`CameraModel`]: a pinhole camera ([`CameraModel::look_at`]), the bird's-eye camera that
//!   frames the table ([`CameraModel::birds_eye`]) and the wrist camera that rides on a gripper
//!   ([`CameraModel::wrist`]).
//! - [`Scene`]: what is drawn, borrowed for one frame: the cloth mesh ([`ClothMesh`], coloured by
//!   [`ClothLook`]), the grippers ([`Gripper`]) and the table ([`Table`]).
//! - [`Renderer::render`]: the image, RGB8, row-major, top row first. One renderer keeps its
//!   buffers between frames (any camera, any size), so a frame allocates nothing once its size
//!   has been seen. The same input gives the same bytes.
//! - [`DemoScene`]: a folded sheet and two grippers, for benchmarks and demonstrations.
//!
//! The cloth's front (the side from which its triangles run counter-clockwise) shows a check
//! pattern and its back a darker, different hue, so a fold is visible in every view. Shading is
//! deferred: rasterising keeps the nearest primitive per pixel and each pixel is shaded once,
//! so layers of folded cloth cost depth tests, not shading.

mod camera;
mod demo;
mod gripper;
mod math;
mod raster;
mod scene;

pub use camera::{
    BIRDS_EYE_FOV_DEG, CameraModel, NEAR_PLANE_M, WRIST_CAMERA_AIM, WRIST_CAMERA_MOUNT,
    WRIST_FOV_DEG,
};
pub use demo::DemoScene;
pub use gripper::{FINGER_LENGTH_M, MAX_JAW_GAP_M};
pub use scene::{ClothLook, ClothMesh, Gripper, Scene, Table};

use gripper::GripperFrame;
use math::{Vec3, add, cross, dot, floor_is_odd, normalize, round_to_u8, sub};
use raster::{Affine, FrameBuffer, Material, Source, ViewVertex, row_span};

/// Why a scene or camera could not be rendered.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RenderError {
    #[error("invalid camera: {0}")]
    Camera(String),
    #[error(
        "cloth triangle {triangle} refers to vertex {vertex}, but the cloth has {vertices} vertices"
    )]
    TriangleIndex {
        triangle: usize,
        vertex: u32,
        vertices: usize,
    },
    #[error("cloth has {uvs} texture coordinates for {vertices} vertices")]
    UvCount { uvs: usize, vertices: usize },
    #[error("cloth vertex {vertex} is not finite: {position:?}")]
    NonFiniteVertex { vertex: usize, position: [f32; 3] },
    #[error("gripper {gripper} has a non-finite pose or opening")]
    NonFiniteGripper { gripper: usize },
    #[error("{what} must be positive and finite, got {value}")]
    NotPositive { what: &'static str, value: f32 },
}

/// Direction towards the light (above the table, a little to the right and towards the
/// operator, so that tilted cloth and the sides of the grippers shade differently).
const LIGHT_TOWARDS: Vec3 = [0.2236, -0.3130, 0.9231];
const AMBIENT: f32 = 0.35;
const DIFFUSE: f32 = 0.65;

/// The table's depth is pushed back this far (metres along the view axis) so that cloth resting
/// on it never loses the depth test to the surface it lies on.
const TABLE_DEPTH_BIAS_M: f32 = 0.003;
/// Width of the table's dark rim, metres.
const TABLE_RIM_M: f32 = 0.02;
const TABLE_LIGHT: [f32; 3] = [205.0, 178.0, 128.0];
const TABLE_DARK: [f32; 3] = [182.0, 152.0, 102.0];
const TABLE_RIM: [f32; 3] = [92.0, 62.0, 38.0];
/// What lies beyond the table's edge (the floor, far below), unlit.
const BACKGROUND: [u8; 3] = [38, 40, 46];

/// Renders scenes, keeping its buffers between frames.
#[derive(Debug, Default)]
pub struct Renderer {
    frame: FrameBuffer,
    /// Per cloth vertex: its position in view space, its area-weighted normal, and
    /// `normal . light` for the front side.
    view_positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    light_dots: Vec<f32>,
}

impl Renderer {
    /// A renderer with empty buffers; they grow to fit the first frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// Draws `scene` as `camera` sees it and returns the image: `width * height * 3` bytes of
    /// RGB, row-major, top row first. The slice is valid until the next render.
    pub fn render(&mut self, scene: &Scene, camera: &CameraModel) -> Result<&[u8], RenderError> {
        validate(scene)?;
        self.frame.start(camera.width(), camera.height());
        let table = TablePlanes::new(camera);
        self.draw_table(&table, &scene.table, camera);
        self.draw_cloth(&scene.cloth, camera);
        for gripper in scene.grippers {
            self.draw_gripper(gripper, camera);
        }
        self.shade(&table, scene, camera);
        Ok(&self.frame.colour)
    }

    /// Writes every pixel's depth and source once: the table where a pixel's ray meets it, the
    /// background elsewhere.
    fn draw_table(&mut self, planes: &TablePlanes, table: &Table, camera: &CameraModel) {
        let (width, height) = (camera.width() as usize, camera.height() as usize);
        let inside = planes.inside(table);
        for y in 0..height {
            let row = y * width..(y + 1) * width;
            let depth_row = &mut self.frame.inv_depth[row.clone()];
            let source_row = &mut self.frame.source[row];
            depth_row.fill(0.0);
            source_row.fill(Source::Background);
            let py = y as f32 + 0.5;
            let Some((first, last)) = row_span(&inside, py, 0.0, 0.5, width as f32 - 0.5) else {
                continue;
            };
            let iz = planes.0[0];
            let iz_row = iz.at_row(py);
            let mut px = first as f32 + 0.5;
            for (depth, source) in depth_row[first..=last]
                .iter_mut()
                .zip(&mut source_row[first..=last])
            {
                let iz = iz_row + iz.dx * px;
                // 1 / (1 / iz + bias): the table a little further away than it is.
                *depth = iz / (1.0 + TABLE_DEPTH_BIAS_M * iz);
                *source = Source::Table;
                px += 1.0;
            }
        }
    }

    /// The cloth's triangles; which side of a triangle faces the camera decides between the
    /// patterned front and the plain back. Per-vertex normals give smooth shading.
    fn draw_cloth(&mut self, cloth: &ClothMesh, camera: &CameraModel) {
        self.normals.clear();
        self.normals.resize(cloth.positions.len(), [0.0; 3]);
        for triangle in cloth.triangles {
            let [a, b, c] = triangle.map(|i| cloth.positions[i as usize]);
            // Unnormalised, so larger triangles weigh more in their corners' normals.
            let face = cross(sub(b, a), sub(c, a));
            for &i in triangle {
                self.normals[i as usize] = add(self.normals[i as usize], face);
            }
        }
        self.light_dots.clear();
        self.light_dots.extend(
            self.normals
                .iter()
                .map(|&n| normalize(n).map_or(0.0, |n| dot(n, LIGHT_TOWARDS))),
        );
        self.view_positions.clear();
        self.view_positions
            .extend(cloth.positions.iter().map(|&p| camera.view_point(p)));

        for triangle in cloth.triangles {
            let corners = triangle.map(|i| {
                let i = i as usize;
                let [u, v] = cloth.uvs.map_or([0.0; 2], |uvs| uvs[i]);
                ViewVertex {
                    position: self.view_positions[i],
                    attributes: [u, v, self.light_dots[i]],
                }
            });
            let [a, b, c] = corners.map(|c| c.position);
            // The camera sits at the view-space origin: the front faces it when the right-hand
            // normal points back towards the origin.
            let material = if dot(cross(sub(b, a), sub(c, a)), a) < 0.0 {
                Material::ClothFront
            } else {
                Material::ClothBack
            };
            self.frame.draw_triangle(camera, corners, material);
        }
    }

    /// A gripper's boxes, flat shaded; faces turned away from the camera are skipped.
    fn draw_gripper(&mut self, gripper: &Gripper, camera: &CameraModel) {
        let frame = GripperFrame::new(&gripper.pose);
        for part in gripper::parts(gripper.opening as f32) {
            let corner = |bits: usize| {
                let local = [0, 1, 2].map(|axis| {
                    if bits >> axis & 1 == 1 {
                        part.max[axis]
                    } else {
                        part.min[axis]
                    }
                });
                camera.view_point(frame.world_point(local))
            };
            for axis in 0..3 {
                let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
                for side in [0, 1] {
                    let fixed = side << axis;
                    let quad =
                        [0, 1 << b, 1 << b | 1 << c, 1 << c].map(|bits| corner(fixed | bits));
                    let mut outward = [0.0; 3];
                    outward[axis] = if side == 1 { 1.0 } else { -1.0 };
                    let normal = frame.world_direction(outward);
                    if dot(camera.view_direction(normal), quad[0]) >= 0.0 {
                        continue;
                    }
                    let lit = AMBIENT + DIFFUSE * dot(normal, LIGHT_TOWARDS).max(0.0);
                    let material = Material::Flat(shaded(part.colour, lit));
                    let vertex = |position| ViewVertex {
                        position,
                        attributes: [0.0; 3],
                    };
                    for [i, j, k] in [[0, 1, 2], [0, 2, 3]] {
                        let corners = [vertex(quad[i]), vertex(quad[j]), vertex(quad[k])];
                        self.frame.draw_triangle(camera, corners, material);
                    }
                }
            }
        }
    }

    /// Colours every pixel once from what the rasteriser kept there.
    fn shade(&mut self, planes: &TablePlanes, scene: &Scene, camera: &CameraModel) {
        let width = camera.width() as usize;
        let look = &scene.look;
        let [half_x, half_y] = scene.table.half_size_m;
        let table_lit = AMBIENT + DIFFUSE * LIGHT_TOWARDS[2];
        let [table_light, table_dark, table_rim] =
            [TABLE_LIGHT, TABLE_DARK, TABLE_RIM].map(|c| shaded(c, table_lit));
        let inv_table_check = 1.0 / scene.table.check_m;
        let inv_cloth_check = 1.0 / look.check_m;
        let [front, front_check, back] =
            [look.front, look.front_check, look.back].map(|c| c.map(f32::from));
        // Out of the frame while it is written, so the frame can be read for fragments.
        let mut colour = std::mem::take(&mut self.frame.colour);
        let frame = &self.frame;
        for (y, colour_row) in colour.chunks_exact_mut(width * 3).enumerate() {
            let py = y as f32 + 0.5;
            let [iz, nx, ny] = planes.0;
            let (iz_row, nx_row, ny_row) = (iz.at_row(py), nx.at_row(py), ny.at_row(py));
            let mut px = 0.5f32;
            for (x, pixel) in colour_row.chunks_exact_mut(3).enumerate() {
                let index = y * width + x;
                let shaded_pixel = match frame.source[index] {
                    Source::Background => BACKGROUND,
                    Source::Table => {
                        let to_point = 1.0 / (iz_row + iz.dx * px);
                        let hx = (nx_row + nx.dx * px) * to_point;
                        let hy = (ny_row + ny.dx * px) * to_point;
                        if half_x - hx.abs() < TABLE_RIM_M || half_y - hy.abs() < TABLE_RIM_M {
                            table_rim
                        } else if checker(hx * inv_table_check, hy * inv_table_check) {
                            table_dark
                        } else {
                            table_light
                        }
                    }
                    Source::Primitive(id) => {
                        match frame.fragment(id, px, py, frame.inv_depth[index]) {
                            (Material::Flat(colour), _) => colour,
                            (Material::ClothFront, [u, v, light]) => {
                                let base = if checker(u * inv_cloth_check, v * inv_cloth_check) {
                                    front_check
                                } else {
                                    front
                                };
                                shaded(base, AMBIENT + DIFFUSE * light.max(0.0))
                            }
                            // The back is lit from its own side.
                            (Material::ClothBack, [_, _, light]) => {
                                shaded(back, AMBIENT + DIFFUSE * (-light).max(0.0))
                            }
                        }
                    }
                };
                pixel.copy_from_slice(&shaded_pixel);
                px += 1.0;
            }
        }
        self.frame.colour = colour;
    }
}

/// Where each pixel's ray meets the table plane z = 0, as affine functions of the pixel: the
/// inverse view depth and the hit point's x and y times it (divide to get the point).
struct TablePlanes([Affine; 3]);

impl TablePlanes {
    fn new(camera: &CameraModel) -> Self {
        // Ray directions are affine in the pixel; their forward component is 1, so a ray
        // parameter is a view depth, and the hit at depth t = -eye_z / ray_z.
        let origin = camera.ray([0.0, 0.0]);
        let dx = sub(camera.ray([1.0, 0.0]), origin);
        let dy = sub(camera.ray([0.0, 1.0]), origin);
        let ray = |axis: usize| Affine {
            constant: origin[axis],
            dx: dx[axis],
            dy: dy[axis],
        };
        let eye = camera.eye();
        // 1/t = -ray_z / eye_z; x / t = eye_x / t + ray_x. A camera at or below the table
        // never sees its top: inverse depth 0 everywhere.
        let inv_depth = if eye[2] > 0.0 {
            ray(2).scaled(-1.0 / eye[2])
        } else {
            Affine::ZERO
        };
        let times_inv_depth = |axis: usize| ray(axis).plus(inv_depth.scaled(eye[axis]));
        TablePlanes([inv_depth, times_inv_depth(0), times_inv_depth(1)])
    }

    /// Functions that are all non-negative exactly where a pixel sees the top of `table`:
    /// in front of the camera, and |x| <= half_x, |y| <= half_y at the hit (times inverse depth).
    fn inside(&self, table: &Table) -> [Affine; 5] {
        let [iz, nx, ny] = self.0;
        let [half_x, half_y] = table.half_size_m;
        [
            iz.plus(Affine::constant(-1e-9)),
            iz.scaled(half_x).minus(nx),
            iz.scaled(half_x).plus(nx),
            iz.scaled(half_y).minus(ny),
            iz.scaled(half_y).plus(ny),
        ]
    }
}

/// Checks indices, counts and finiteness, so the rasteriser can index without further checks.
fn validate(scene: &Scene) -> Result<(), RenderError> {
    for (what, value) in [
        ("table half size along x", scene.table.half_size_m[0]),
        ("table half size along y", scene.table.half_size_m[1]),
        ("table check size", scene.table.check_m),
        ("cloth check size", scene.look.check_m),
    ] {
        if !(value > 0.0 && value.is_finite()) {
            return Err(RenderError::NotPositive { what, value });
        }
    }
    let cloth = &scene.cloth;
    let vertices = cloth.positions.len();
    if let Some(uvs) = cloth.uvs
        && uvs.len() != vertices
    {
        return Err(RenderError::UvCount {
            uvs: uvs.len(),
            vertices,
        });
    }
    for (triangle, corners) in cloth.triangles.iter().enumerate() {
        if let Some(&vertex) = corners.iter().find(|&&i| i as usize >= vertices) {
            return Err(RenderError::TriangleIndex {
                triangle,
                vertex,
                vertices,
            });
        }
    }
    if let Some((vertex, &position)) = cloth
        .positions
        .iter()
        .enumerate()
        .find(|(_, p)| !p.iter().all(|v| v.is_finite()))
    {
        return Err(RenderError::NonFiniteVertex { vertex, position });
    }
    if let Some(gripper) = scene
        .grippers
        .iter()
        .position(|g| !g.pose.is_finite() || !g.opening.is_finite())
    {
        return Err(RenderError::NonFiniteGripper { gripper });
    }
    Ok(())
}

/// Whether the point falls on a "dark" square of a unit check pattern.
fn checker(u: f32, v: f32) -> bool {
    floor_is_odd(u) != floor_is_odd(v)
}

/// A colour times a light intensity, rounded and saturated to bytes.
fn shaded(colour: [f32; 3], intensity: f32) -> [u8; 3] {
    [
        round_to_u8(colour[0] * intensity),
        round_to_u8(colour[1] * intensity),
        round_to_u8(colour[2] * intensity),
    ]
}

#[cfg(test)]
mod tests {
    use rig::EePose;

    use super::*;

    const FLAT_LIT: f32 = AMBIENT + DIFFUSE * LIGHT_TOWARDS[2];

    fn overhead(eye_height: f32, width: u32, height: u32) -> CameraModel {
        CameraModel::look_at(
            [0.0, 0.0, eye_height],
            [0.0; 3],
            [0.0, 1.0, 0.0],
            60.0,
            width,
            height,
        )
        .unwrap()
    }

    fn scene<'a>(
        positions: &'a [[f32; 3]],
        triangles: &'a [[u32; 3]],
        grippers: &'a [Gripper],
    ) -> Scene<'a> {
        Scene {
            cloth: ClothMesh {
                positions,
                triangles,
                uvs: None,
            },
            look: ClothLook::default(),
            grippers,
            table: Table::default(),
        }
    }

    fn render(scene: &Scene, camera: &CameraModel) -> Vec<u8> {
        Renderer::new().render(scene, camera).unwrap().to_vec()
    }

    fn pixel(image: &[u8], width: u32, [column, row]: [f32; 2]) -> [u8; 3] {
        let i = (row as usize * width as usize + column as usize) * 3;
        [image[i], image[i + 1], image[i + 2]]
    }

    fn front_flat() -> [u8; 3] {
        shaded(ClothLook::default().front.map(f32::from), FLAT_LIT)
    }

    fn back_flat() -> [u8; 3] {
        shaded(ClothLook::default().back.map(f32::from), FLAT_LIT)
    }

    /// A horizontal triangle at height `z`, counter-clockwise from above (front up) or not.
    fn flat_triangle(z: f32, front_up: bool) -> ([[f32; 3]; 3], [[u32; 3]; 1]) {
        let positions = [[-0.1, -0.05, z], [0.1, -0.05, z], [0.0, 0.1, z]];
        let triangle = if front_up { [0, 1, 2] } else { [0, 2, 1] };
        (positions, [triangle])
    }

    #[test]
    fn a_triangle_facing_the_camera_covers_exactly_its_projection() {
        let camera = overhead(1.0, 96, 96);
        let (positions, triangles) = flat_triangle(0.05, true);
        let bare = render(&scene(&[], &[], &[]), &camera);
        let image = render(&scene(&positions, &triangles, &[]), &camera);
        let corners = positions.map(|p| camera.project(p).unwrap());
        let mut covered = 0;
        for row in 0..96 {
            for column in 0..96 {
                let p = [column as f32 + 0.5, row as f32 + 0.5];
                // Signed distances (pixels) to the three edges, positive inside.
                let distances = [0, 1, 2].map(|i| {
                    let (a, b) = (corners[i], corners[(i + 1) % 3]);
                    let length = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
                    -raster_edge(a, b, p) / length
                });
                if distances.iter().any(|d| d.abs() < 0.5) {
                    continue;
                }
                let inside = distances.iter().all(|&d| d > 0.0);
                let changed = pixel(&image, 96, p) != pixel(&bare, 96, p);
                assert_eq!(inside, changed, "pixel {column},{row}");
                if inside {
                    assert_eq!(pixel(&image, 96, p), front_flat(), "pixel {column},{row}");
                    covered += 1;
                }
            }
        }
        assert!(covered > 60, "{covered}");
    }

    /// The edge function the rasteriser uses, for checking its coverage from outside.
    fn raster_edge(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
        (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    }

    #[test]
    fn front_and_back_of_the_cloth_differ_in_colour_and_hue() {
        let camera = overhead(1.0, 64, 64);
        let centre = camera.project([0.0, 0.0, 0.05]).unwrap();
        let (positions, up) = flat_triangle(0.05, true);
        let (_, down) = flat_triangle(0.05, false);
        let front = pixel(&render(&scene(&positions, &up, &[]), &camera), 64, centre);
        let back = pixel(&render(&scene(&positions, &down, &[]), &camera), 64, centre);
        assert_eq!(front, front_flat());
        assert_eq!(back, back_flat());
        assert!(
            front[2] > front[0] && back[0] > back[2],
            "{front:?} {back:?}"
        );
        assert!(
            back.iter().map(|&c| c as u32).sum::<u32>()
                < front.iter().map(|&c| c as u32).sum::<u32>()
        );
    }

    #[test]
    fn the_nearer_triangle_wins_whatever_the_drawing_order() {
        let camera = overhead(1.0, 64, 64);
        let (near, _) = flat_triangle(0.2, true);
        // Twice as wide, so it reaches out beyond the near one's image.
        let (far, _) = flat_triangle(0.1, true);
        let far = far.map(|[x, y, z]| [2.0 * x, 2.0 * y, z]);
        let positions: Vec<[f32; 3]> = near.iter().chain(&far).copied().collect();
        // The near one shows its front, the far one its back.
        let near_first = [[0, 1, 2], [3, 5, 4]];
        let far_first = [[3, 5, 4], [0, 1, 2]];
        let centre = camera.project([0.0, 0.0, 0.2]).unwrap();
        for triangles in [near_first, far_first] {
            let image = render(&scene(&positions, &triangles, &[]), &camera);
            assert_eq!(pixel(&image, 64, centre), front_flat(), "{triangles:?}");
        }
        // The far one still shows where the near one does not reach: just inside its base.
        let edge = camera.project([0.18, -0.09, 0.1]).unwrap();
        let image = render(&scene(&positions, &near_first, &[]), &camera);
        assert_eq!(pixel(&image, 64, edge), back_flat());
    }

    #[test]
    fn depth_is_interpolated_perspective_correctly() {
        // A low camera and a steep triangle crossing a flat one at x = 0.1: the crossing must
        // land on the projection of that line, which affine depth would miss by pixels.
        let camera = overhead(0.3, 128, 128);
        let positions = [
            [-0.3, -0.2, 0.05],
            [0.3, -0.2, 0.05],
            [0.3, 0.2, 0.05],
            [-0.3, 0.2, 0.05],
            [-0.3, -0.2, 0.05 - 0.8 * 0.4],
            [0.3, -0.2, 0.05 + 0.8 * 0.2],
            [0.3, 0.2, 0.05 + 0.8 * 0.2],
            [-0.3, 0.2, 0.05 - 0.8 * 0.4],
        ];
        // The flat quad faces up, the steep one down (so it shows its back).
        let triangles = [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]];
        let image = render(&scene(&positions, &triangles, &[]), &camera);
        let crossing = camera.project([0.1, 0.0, 0.05]).unwrap()[0];
        let row = 64.5;
        for column in 0..128 {
            let c = column as f32 + 0.5;
            let seen = pixel(&image, 128, [c, row]);
            let steep_is_back = seen[0] > seen[2];
            let on_screen = camera.project([-0.3, 0.0, 0.05]).unwrap()[0] < c
                && c < camera.project([0.3, 0.0, 0.05]).unwrap()[0];
            if on_screen && (c - crossing).abs() > 1.0 {
                assert_eq!(
                    steep_is_back,
                    c > crossing,
                    "column {column}, crossing {crossing}"
                );
            }
        }
    }

    #[test]
    fn a_triangle_reaching_behind_the_camera_is_clipped_not_smeared() {
        let camera = overhead(1.0, 64, 64);
        let positions = [[-0.1, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.5, 1.5]];
        let image = render(&scene(&positions, &[[0, 1, 2]], &[]), &camera);
        let bare = render(&scene(&[], &[], &[]), &camera);
        let front_part = camera.project([0.0, 0.05, 0.6]).unwrap();
        assert_ne!(pixel(&image, 64, front_part), pixel(&bare, 64, front_part));
        // Below the near edge (towards the operator) nothing changes.
        let below = camera.project([0.0, -0.1, 0.5]).unwrap()[1] as usize;
        assert_eq!(image[below * 64 * 3..], bare[below * 64 * 3..]);
    }

    #[test]
    fn a_gripper_shows_at_the_bottom_of_its_wrist_camera() {
        let gripper = Gripper {
            pose: EePose::new(0.05, -0.1, 0.15, 0.4),
            opening: 1.0,
        };
        let camera = CameraModel::wrist(&gripper.pose, 96, 96).unwrap();
        let with = render(&scene(&[], &[], &[gripper]), &camera);
        let without = render(&scene(&[], &[], &[]), &camera);
        let changed: Vec<usize> = (0..96 * 96)
            .filter(|&i| with[i * 3..i * 3 + 3] != without[i * 3..i * 3 + 3])
            .collect();
        let in_bottom_half = changed.iter().filter(|&&i| i / 96 >= 48).count();
        assert!(changed.len() > 96 * 96 / 50, "{} pixels", changed.len());
        assert!(
            in_bottom_half * 10 >= changed.len() * 9,
            "{in_bottom_half} of {}",
            changed.len()
        );
        // The fingertips themselves are in view.
        let tip = camera.project([0.05, -0.1, 0.151]).unwrap();
        assert!(
            (0.0..96.0).contains(&tip[0]) && (0.0..96.0).contains(&tip[1]),
            "{tip:?}"
        );
    }

    #[test]
    fn the_fold_of_the_demo_scene_shows_its_back_from_above() {
        let demo = DemoScene::new(25, 20);
        assert_eq!(demo.triangles.len(), 1000);
        let camera = CameraModel::birds_eye(&demo.table, 96, 96).unwrap();
        let image = render(&demo.scene(), &camera);
        let folded_layer = pixel(&image, 96, camera.project([-0.03, -0.02, 0.015]).unwrap());
        let front_strip = pixel(&image, 96, camera.project([-0.17, -0.02, 0.003]).unwrap());
        assert!(folded_layer[0] > folded_layer[2], "{folded_layer:?}");
        assert!(front_strip[2] > front_strip[0], "{front_strip:?}");
    }

    #[test]
    fn images_have_three_bytes_per_pixel_at_any_size() {
        let demo = DemoScene::new(10, 8);
        let mut renderer = Renderer::new();
        for (width, height) in [(96, 96), (64, 48), (1, 1), (512, 512), (96, 96)] {
            let camera = CameraModel::birds_eye(&demo.table, width, height).unwrap();
            let image = renderer.render(&demo.scene(), &camera).unwrap();
            assert_eq!(image.len(), width as usize * height as usize * 3);
        }
    }

    #[test]
    fn the_same_scene_gives_the_same_bytes() {
        let demo = DemoScene::new(25, 20);
        let birds_eye = CameraModel::birds_eye(&demo.table, 96, 96).unwrap();
        let wrist = CameraModel::wrist(&demo.grippers[0].pose, 96, 96).unwrap();
        let mut reused = Renderer::new();
        let first = reused.render(&demo.scene(), &birds_eye).unwrap().to_vec();
        reused.render(&demo.scene(), &wrist).unwrap();
        let again = reused.render(&demo.scene(), &birds_eye).unwrap().to_vec();
        assert_eq!(first, again);
        assert_eq!(first, render(&demo.scene(), &birds_eye));
    }

    #[test]
    fn bad_scenes_are_refused_naming_the_culprit() {
        let (positions, triangles) = flat_triangle(0.05, true);
        let camera = overhead(1.0, 8, 8);
        let refusal = |scene: Scene| Renderer::new().render(&scene, &camera).unwrap_err();
        let check = |scene: Scene, expected: RenderError| assert_eq!(refusal(scene), expected);
        check(
            scene(&positions, &[[0, 1, 2], [0, 3, 1]], &[]),
            RenderError::TriangleIndex {
                triangle: 1,
                vertex: 3,
                vertices: 3,
            },
        );
        let mut with_uvs = scene(&positions, &triangles, &[]);
        with_uvs.cloth.uvs = Some(&[[0.0, 0.0]]);
        check(
            with_uvs,
            RenderError::UvCount {
                uvs: 1,
                vertices: 3,
            },
        );
        let broken = [positions[0], [0.0, f32::NAN, 0.0], positions[2]];
        let error = refusal(scene(&broken, &triangles, &[]));
        assert!(
            matches!(error, RenderError::NonFiniteVertex { vertex: 1, .. }),
            "{error}"
        );
        let grippers = [
            Gripper {
                pose: EePose::default(),
                opening: 0.5,
            },
            Gripper {
                pose: EePose::new(0.0, f64::INFINITY, 0.1, 0.0),
                opening: 0.5,
            },
        ];
        check(
            scene(&positions, &triangles, &grippers),
            RenderError::NonFiniteGripper { gripper: 1 },
        );
        let mut no_table = scene(&positions, &triangles, &[]);
        no_table.table.half_size_m[1] = 0.0;
        check(
            no_table,
            RenderError::NotPositive {
                what: "table half size along y",
                value: 0.0,
            },
        );
        let mut no_checks = scene(&positions, &triangles, &[]);
        no_checks.look.check_m = -0.01;
        check(
            no_checks,
            RenderError::NotPositive {
                what: "cloth check size",
                value: -0.01,
            },
        );
        assert!(
            RenderError::TriangleIndex {
                triangle: 1,
                vertex: 3,
                vertices: 3
            }
            .to_string()
            .contains("triangle 1 refers to vertex 3")
        );
    }
}
