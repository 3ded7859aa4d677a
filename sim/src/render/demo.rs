//! A reference scene for render benchmarks, demonstrations and tests: a flat rectangular cloth,
//! front up, with its right part folded over onto its left half, and two grippers above it.

use rig::EePose;

use super::scene::{ClothLook, ClothMesh, Gripper, Scene, Table};

/// Size of the demo cloth, metres (x, y).
const CLOTH_SIZE_M: [f32; 2] = [0.40, 0.30];
/// Height of the bottom layer above the table, metres (a particle radius).
const REST_HEIGHT_M: f32 = 0.003;
/// Where the crease lies, metres along x from the cloth centre: everything to its right is
/// folded over, leaving a strip of the front visible on the left.
const CREASE_X_M: f32 = 0.04;
/// Radius of the rounded crease, metres (half the gap between the two layers).
const CREASE_RADIUS_M: f32 = 0.006;

/// The demo cloth and grippers, owned, to lend out as a [`Scene`].
#[derive(Debug, Clone)]
pub struct DemoScene {
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub uvs: Vec<[f32; 2]>,
    pub grippers: [Gripper; 2],
    pub table: Table,
}

impl DemoScene {
    /// A `columns x rows` grid of quads (two triangles each, so `2 * columns * rows` triangles),
    /// wound counter-clockwise seen from +z so that the front faces up before the fold.
    pub fn new(columns: usize, rows: usize) -> Self {
        let (columns, rows) = (columns.max(1), rows.max(1));
        let mut positions = Vec::with_capacity((columns + 1) * (rows + 1));
        let mut uvs = Vec::with_capacity(positions.capacity());
        for j in 0..=rows {
            for i in 0..=columns {
                let x = CLOTH_SIZE_M[0] * (i as f32 / columns as f32 - 0.5);
                let y = CLOTH_SIZE_M[1] * (j as f32 / rows as f32 - 0.5);
                positions.push(folded(x, y));
                uvs.push([x, y]);
            }
        }
        let index = |i: usize, j: usize| (j * (columns + 1) + i) as u32;
        let mut triangles = Vec::with_capacity(2 * columns * rows);
        for j in 0..rows {
            for i in 0..columns {
                let (a, b, c, d) = (
                    index(i, j),
                    index(i + 1, j),
                    index(i + 1, j + 1),
                    index(i, j + 1),
                );
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
        DemoScene {
            positions,
            triangles,
            uvs,
            grippers: [
                // Left: pinching near the folded edge, almost closed.
                Gripper {
                    pose: EePose::new(-0.09, 0.06, 0.05, 0.0),
                    opening: 0.25,
                },
                // Right: open, higher, turned.
                Gripper {
                    pose: EePose::new(0.18, -0.12, 0.12, 0.6),
                    opening: 1.0,
                },
            ],
            table: Table::default(),
        }
    }

    /// The scene to render.
    pub fn scene(&self) -> Scene<'_> {
        Scene {
            cloth: ClothMesh {
                positions: &self.positions,
                triangles: &self.triangles,
                uvs: Some(&self.uvs),
            },
            look: ClothLook::default(),
            grippers: &self.grippers,
            table: self.table,
        }
    }
}

/// Where the flat cloth's point `(x, y)` lies after the fold: unchanged left of the crease, round
/// the crease's half circle, then flat on top, running back to the left.
fn folded(x: f32, y: f32) -> [f32; 3] {
    let s = x - CREASE_X_M;
    let r = CREASE_RADIUS_M;
    let bend = std::f32::consts::PI * r;
    if s <= 0.0 {
        [x, y, REST_HEIGHT_M]
    } else if s < bend {
        let angle = s / r;
        [
            CREASE_X_M + r * angle.sin(),
            y,
            REST_HEIGHT_M + r * (1.0 - angle.cos()),
        ]
    } else {
        [CREASE_X_M - (s - bend), y, REST_HEIGHT_M + 2.0 * r]
    }
}
