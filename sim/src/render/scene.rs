//! What a simulated camera sees: the cloth, the grippers and the table, borrowed from the sim for
//! the duration of one render.

use rig::EePose;

/// Everything drawn in one image.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub cloth: ClothMesh<'a>,
    pub look: ClothLook,
    pub grippers: &'a [Gripper],
    pub table: Table,
}

/// A triangle mesh of cloth particles. A triangle's front is the side from which its vertices
/// run counter-clockwise (the right-hand normal); a garment laid out front up winds its
/// triangles counter-clockwise seen from +z.
#[derive(Debug, Clone, Copy)]
pub struct ClothMesh<'a> {
    /// Particle positions in the rig frame, metres.
    pub positions: &'a [[f32; 3]],
    /// Vertex indices into `positions`.
    pub triangles: &'a [[u32; 3]],
    /// Texture coordinates per particle, metres on the flat garment (its rest positions do), for
    /// the front's check pattern; `None` draws the front in one colour.
    pub uvs: Option<&'a [[f32; 2]]>,
}

/// The colours of the cloth, before shading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClothLook {
    /// The front's base colour.
    pub front: [u8; 3],
    /// The front's second check colour.
    pub front_check: [u8; 3],
    /// Side of one check square, metres of texture coordinate.
    pub check_m: f32,
    /// The back: darker and of another hue than the front, so a fold shows.
    pub back: [u8; 3],
}

impl Default for ClothLook {
    fn default() -> Self {
        ClothLook {
            front: [60, 110, 200],
            front_check: [150, 185, 240],
            check_m: 0.03,
            back: [150, 70, 35],
        }
    }
}

/// One gripper: where its tool centre point (between the fingertips) is, and how far it is open.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    pub pose: EePose,
    /// 0 closed .. 1 fully open.
    pub opening: f64,
}

/// The table: a rectangle in the plane z = 0, centred on the origin, with a check pattern so that
/// camera motion shows, and a dark rim.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    /// Half its extent along x and y, metres.
    pub half_size_m: [f32; 2],
    /// Side of one check square of its surface, metres.
    pub check_m: f32,
}

impl Default for Table {
    fn default() -> Self {
        Table {
            half_size_m: [0.6, 0.4],
            check_m: 0.1,
        }
    }
}
