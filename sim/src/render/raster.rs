//! The z-buffered triangle rasteriser: near-plane clipping, perspective-correct depth and
//! attributes, one sample per pixel centre.
//!
//! Shading is deferred: rasterising only keeps, per pixel, the nearest inverse depth and which
//! primitive it came from; [`FrameBuffer::fragment`] then recovers that primitive's interpolated
//! attributes for the one shading pass, so overdraw (folded layers, table under cloth) costs a
//! depth test, not a shade.

use super::camera::{CameraModel, NEAR_PLANE_M};
use super::math::{Vec3, ceil_i32, floor_i32, lerp};

/// What a pixel shows, as kept by the rasteriser.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Source {
    /// Nothing was drawn: the background, infinitely far.
    Background,
    /// The table, written by the table pass.
    Table,
    /// A drawn triangle, by its index in [`FrameBuffer::primitives`].
    Primitive(u32),
}

/// How a drawn triangle is coloured in the shading pass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Material {
    /// The cloth's front, seen from the front.
    ClothFront,
    /// The cloth's back.
    ClothBack,
    /// One colour, already lit.
    Flat([u8; 3]),
}

/// A triangle corner in view space (`[right, down, depth]`) with three attributes that are
/// interpolated perspective-correctly across the triangle.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ViewVertex {
    pub(crate) position: Vec3,
    pub(crate) attributes: Vec3,
}

/// A drawn triangle: its material and its depth-weighted attributes as functions of the pixel.
#[derive(Debug, Clone, Copy)]
struct Primitive {
    material: Material,
    weighted_attributes: [Affine; 3],
}

/// Inverse depth (0 = infinitely far, larger is nearer: it is what interpolates linearly across
/// a projected triangle) and source per pixel, plus the colour image the shading pass fills.
#[derive(Debug, Default)]
pub(crate) struct FrameBuffer {
    width: usize,
    height: usize,
    pub(crate) inv_depth: Vec<f32>,
    pub(crate) source: Vec<Source>,
    pub(crate) colour: Vec<u8>,
    primitives: Vec<Primitive>,
}

/// Barycentric slack on triangle edges: neighbours overlap by a hair instead of leaving cracks
/// where rounding puts a pixel centre just outside both.
const EDGE_SLACK: f32 = 1e-5;

impl FrameBuffer {
    /// Makes the buffers `width x height`, reusing their memory, and forgets drawn primitives.
    /// Depth and source are left to the caller to overwrite (the table pass writes every pixel).
    pub(crate) fn start(&mut self, width: u32, height: u32) {
        self.width = width as usize;
        self.height = height as usize;
        let pixels = self.width * self.height;
        self.inv_depth.resize(pixels, 0.0);
        self.source.resize(pixels, Source::Background);
        self.colour.resize(pixels * 3, 0);
        self.primitives.clear();
    }

    /// The material and interpolated attributes of primitive `id` at the pixel centred on
    /// `(px, py)`, whose stored inverse depth is `inv_depth`.
    pub(crate) fn fragment(&self, id: u32, px: f32, py: f32, inv_depth: f32) -> (Material, Vec3) {
        let primitive = &self.primitives[id as usize];
        let to_value = 1.0 / inv_depth;
        let [a0, a1, a2] = primitive.weighted_attributes;
        let at = |a: Affine| (a.at_row(py) + a.dx * px) * to_value;
        (primitive.material, [at(a0), at(a1), at(a2)])
    }

    /// Draws one triangle, clipped at the near plane, where it is nearer than what is there.
    pub(crate) fn draw_triangle(
        &mut self,
        camera: &CameraModel,
        corners: [ViewVertex; 3],
        material: Material,
    ) {
        let inside = [0, 1, 2].map(|i| corners[i].position[2] >= NEAR_PLANE_M);
        if inside == [true; 3] {
            self.fill(camera, corners, material);
            return;
        }
        if inside == [false; 3] {
            return;
        }
        // Sutherland-Hodgman against the near plane keeps the corner order, so at most a quad.
        let mut polygon = [corners[0]; 4];
        let mut n = 0;
        for i in 0..3 {
            let (a, b) = (corners[i], corners[(i + 1) % 3]);
            if inside[i] {
                polygon[n] = a;
                n += 1;
            }
            if inside[i] != inside[(i + 1) % 3] {
                let t = (NEAR_PLANE_M - a.position[2]) / (b.position[2] - a.position[2]);
                polygon[n] = ViewVertex {
                    position: lerp(a.position, b.position, t),
                    attributes: lerp(a.attributes, b.attributes, t),
                };
                n += 1;
            }
        }
        for i in 1..n - 1 {
            self.fill(camera, [polygon[0], polygon[i], polygon[i + 1]], material);
        }
    }

    /// Rasterises a triangle that lies wholly in front of the near plane, one row span at a
    /// time: barycentrics and inverse depth are affine in pixel coordinates, so each pixel costs
    /// a multiply-add and a depth test, and only covered pixels are visited.
    fn fill(&mut self, camera: &CameraModel, corners: [ViewVertex; 3], material: Material) {
        let p0 = camera.view_to_pixel(corners[0].position);
        let p1 = camera.view_to_pixel(corners[1].position);
        let p2 = camera.view_to_pixel(corners[2].position);
        let area = edge(p0, p1, p2);
        if area.abs() < 1e-12 || !area.is_finite() {
            return;
        }
        // Pixel centres (index + 0.5) within the bounding box and the image.
        let lo = |axis: usize| p0[axis].min(p1[axis]).min(p2[axis]);
        let hi = |axis: usize| p0[axis].max(p1[axis]).max(p2[axis]);
        let (x_from, x_to) = (lo(0).max(0.5), hi(0).min(self.width as f32 - 0.5));
        let y_first = ceil_i32((lo(1) - 0.5).max(0.0));
        let y_last = floor_i32((hi(1) - 0.5).min(self.height as f32 - 1.0));
        // Most triangles of a distant cloth are smaller than a pixel: drop those whose box holds
        // no pixel centre before any set-up.
        if ceil_i32(x_from - 0.5) > floor_i32(x_to - 0.5) || y_first > y_last {
            return;
        }

        let b0 = Affine::edge(p1, p2).scaled(1.0 / area);
        let b1 = Affine::edge(p2, p0).scaled(1.0 / area);
        let b2 = Affine::ONE.minus(b0).minus(b1);
        let barycentrics = [b0, b1, b2];
        // A corner value v interpolates perspective-correctly as
        // (sum b_i v_i / z_i) / (sum b_i / z_i). Written out: array maps do not inline here.
        let [c0, c1, c2] = corners;
        let w = [
            1.0 / c0.position[2],
            1.0 / c1.position[2],
            1.0 / c2.position[2],
        ];
        let depth = Affine::weighted(barycentrics, w);
        let attribute = |k: usize| {
            let values = [
                c0.attributes[k] * w[0],
                c1.attributes[k] * w[1],
                c2.attributes[k] * w[2],
            ];
            Affine::weighted(barycentrics, values)
        };
        let id = self.primitives.len() as u32;
        self.primitives.push(Primitive {
            material,
            weighted_attributes: [attribute(0), attribute(1), attribute(2)],
        });

        for y in y_first as usize..=y_last as usize {
            let py = y as f32 + 0.5;
            let Some((first, last)) = row_span(&barycentrics, py, -EDGE_SLACK, x_from, x_to) else {
                continue;
            };
            let row = y * self.width;
            let depth_row = depth.at_row(py);
            let (first, last) = (row + first, row + last);
            let mut px = first as f32 - row as f32 + 0.5;
            for (z_stored, source) in self.inv_depth[first..=last]
                .iter_mut()
                .zip(&mut self.source[first..=last])
            {
                let z = depth_row + depth.dx * px;
                if z > *z_stored {
                    *z_stored = z;
                    *source = Source::Primitive(id);
                }
                px += 1.0;
            }
        }
    }
}

/// The pixel indices along row `y` (pixel-centre coordinate) whose centres lie in `[from, to]`
/// and where every function is at least `at_least`; `None` when there are none.
pub(crate) fn row_span(
    functions: &[Affine],
    y: f32,
    at_least: f32,
    from: f32,
    to: f32,
) -> Option<(usize, usize)> {
    let (mut from, mut to) = (from, to);
    for f in functions {
        let at_row = f.at_row(y);
        if f.dx > 0.0 {
            from = from.max((at_least - at_row) / f.dx);
        } else if f.dx < 0.0 {
            to = to.min((at_least - at_row) / f.dx);
        } else if at_row < at_least {
            return None;
        }
    }
    let (first, last) = (ceil_i32(from - 0.5).max(0), floor_i32(to - 0.5));
    (first <= last).then_some((first as usize, last as usize))
}

/// A function `constant + dx * x + dy * y` over pixel coordinates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Affine {
    pub(crate) constant: f32,
    pub(crate) dx: f32,
    pub(crate) dy: f32,
}

impl Affine {
    const ONE: Affine = Affine {
        constant: 1.0,
        dx: 0.0,
        dy: 0.0,
    };

    /// The edge function of `a -> b` (see [`edge`]) as an affine function of the third point.
    fn edge(a: [f32; 2], b: [f32; 2]) -> Self {
        let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
        Affine {
            constant: ey * a[0] - ex * a[1],
            dx: -ey,
            dy: ex,
        }
    }

    pub(crate) const ZERO: Affine = Affine {
        constant: 0.0,
        dx: 0.0,
        dy: 0.0,
    };

    pub(crate) fn plus(self, other: Affine) -> Self {
        Affine {
            constant: self.constant + other.constant,
            dx: self.dx + other.dx,
            dy: self.dy + other.dy,
        }
    }

    pub(crate) fn scaled(self, s: f32) -> Self {
        Affine {
            constant: self.constant * s,
            dx: self.dx * s,
            dy: self.dy * s,
        }
    }

    pub(crate) fn constant(value: f32) -> Self {
        Affine {
            constant: value,
            dx: 0.0,
            dy: 0.0,
        }
    }

    pub(crate) fn minus(self, other: Affine) -> Self {
        Affine {
            constant: self.constant - other.constant,
            dx: self.dx - other.dx,
            dy: self.dy - other.dy,
        }
    }

    /// `sum w_i f_i`.
    fn weighted(f: [Affine; 3], w: [f32; 3]) -> Self {
        Affine {
            constant: f[0].constant * w[0] + f[1].constant * w[1] + f[2].constant * w[2],
            dx: f[0].dx * w[0] + f[1].dx * w[1] + f[2].dx * w[2],
            dy: f[0].dy * w[0] + f[1].dy * w[1] + f[2].dy * w[2],
        }
    }

    /// The part that is constant along row `y`.
    pub(crate) fn at_row(self, y: f32) -> f32 {
        self.constant + self.dy * y
    }
}

/// Twice the signed area of the triangle `a, b, p` in pixel coordinates.
fn edge(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}
