//! The particle cloth: a grid clipped to a garment outline, solved with small-step XPBD.
//!
//! Each substep: integrate gravity and damping, move grasped particles with their gripper, then
//! one Gauss-Seidel pass over the distance constraints (stretch: grid edges; shear: cell
//! diagonals; bending: skip-one links), long-range tethers from each grasp (so a lifted garment
//! does not stretch), self-collision (particles closer than the cloth thickness push apart, found
//! through a spatial hash, with friction between layers), and table contact with friction.
//! Everything is `f32` in flat arrays sized at construction; a step allocates nothing.
#![allow(clippy::needless_range_loop)] // 3-vector arithmetic reads best with axis indices.

use crate::assets::{ClothParams, Garment};
use crate::geometry;
use crate::rng::Rng;

/// Gravity, m/s^2.
pub const GRAVITY: f32 = 9.81;
/// Height of a particle's centre above the table when it rests on it (half the cloth's own
/// thickness), metres.
pub const PARTICLE_RADIUS: f32 = 0.002;

/// A gripper as the cloth sees it during one substep: where its pinch point is and its yaw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripFrame {
    pub position: [f32; 3],
    pub yaw: f32,
}

/// The cloth of one garment.
#[derive(Debug, Clone)]
pub struct Cloth {
    /// Current particle positions, table frame, metres.
    pub pos: Vec<[f32; 3]>,
    prev: Vec<[f32; 3]>,
    vel: Vec<[f32; 3]>,
    inv_mass: Vec<f32>,
    /// Particle positions in the flat garment frame, metres.
    pub rest: Vec<[f32; 2]>,
    /// Triangles, counter-clockwise seen from the front (the side facing up when laid out).
    pub triangles: Vec<[u32; 3]>,
    /// Distance constraints: particle pairs, rest lengths, compliance.
    con_a: Vec<u32>,
    con_b: Vec<u32>,
    con_len: Vec<f32>,
    con_compliance: Vec<f32>,
    /// Which arm holds each particle: 0 none, 1 left, 2 right.
    held_by: Vec<u8>,
    /// Offset of each held particle from its gripper, in the gripper's yaw frame.
    held_offset: Vec<[f32; 3]>,
    /// Per arm: whether it holds anything, and for every particle the nearest held particle along
    /// the cloth (the tether's anchor) and the rest geodesic distance to it.
    tethered: [bool; 2],
    tether_src: [Vec<u32>; 2],
    tether_len: [Vec<f32>; 2],
    /// Neighbours by rest adjacency, for Dijkstra: CSR.
    adj_start: Vec<u32>,
    adj: Vec<(u32, f32)>,
    dijkstra_heap: std::collections::BinaryHeap<HeapItem>,
    hash: SpatialHash,
    params: ClothParams,
    mass: f32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct HeapItem(f32, u32);
impl Eq for HeapItem {}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for HeapItem {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        // Min-heap on distance.
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl Cloth {
    /// The cloth of `garment`, flat in its own frame at the table origin (no pose applied).
    pub fn new(garment: &Garment) -> Self {
        let p = garment.cloth;
        let outline = &garment.outline;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for q in outline {
            for k in 0..2 {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        // A grid whose first and last rows and columns land exactly on the bounding box.
        let cells = [0, 1].map(|k| ((hi[k] - lo[k]) / p.spacing).round().max(1.0) as usize);
        let step = [0, 1].map(|k| (hi[k] - lo[k]) / cells[k] as f64);
        let (nx, ny) = (cells[0] + 1, cells[1] + 1);
        let inside = |q: [f64; 2]| {
            geometry::contains(outline, q) || geometry::boundary_distance(outline, q) < 1e-6
        };
        let mut grid_index = vec![u32::MAX; nx * ny];
        let mut present = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                present[j * nx + i] =
                    inside([lo[0] + i as f64 * step[0], lo[1] + j as f64 * step[1]]);
            }
        }
        // Keep only grid points that belong to at least one triangle.
        let at = |i: usize, j: usize| present[j * nx + i];
        let mut cell_tris: Vec<[(usize, usize); 3]> = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let (a, b, c, d) = ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1));
                let count = [a, b, c, d].iter().filter(|&&(x, y)| at(x, y)).count();
                if count == 4 {
                    // Alternate the diagonal in a checkerboard so the mesh has no preferred shear.
                    if (i + j) % 2 == 0 {
                        cell_tris.push([a, b, c]);
                        cell_tris.push([a, c, d]);
                    } else {
                        cell_tris.push([a, b, d]);
                        cell_tris.push([b, c, d]);
                    }
                } else if count == 3 {
                    let tri: Vec<(usize, usize)> = [a, b, c, d]
                        .into_iter()
                        .filter(|&(x, y)| at(x, y))
                        .collect();
                    cell_tris.push([tri[0], tri[1], tri[2]]);
                }
            }
        }
        let mut rest = Vec::new();
        for t in &cell_tris {
            for &(i, j) in t {
                if grid_index[j * nx + i] == u32::MAX {
                    grid_index[j * nx + i] = rest.len() as u32;
                    rest.push([
                        (lo[0] + i as f64 * step[0]) as f32,
                        (lo[1] + j as f64 * step[1]) as f32,
                    ]);
                }
            }
        }
        let idx = |(i, j): (usize, usize)| grid_index[j * nx + i];
        let triangles: Vec<[u32; 3]> = cell_tris
            .iter()
            .map(|t| [idx(t[0]), idx(t[1]), idx(t[2])])
            .collect();
        let n = rest.len();
        let has = |i: usize, j: usize| i < nx && j < ny && grid_index[j * nx + i] != u32::MAX;

        let (mut con_a, mut con_b, mut con_len, mut con_compliance) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut push = |a: u32, b: u32, compliance: f64| {
            let (ra, rb) = (rest[a as usize], rest[b as usize]);
            con_a.push(a);
            con_b.push(b);
            con_len.push(((ra[0] - rb[0]).powi(2) + (ra[1] - rb[1]).powi(2)).sqrt());
            con_compliance.push(compliance as f32);
        };
        // Stretch: grid edges that belong to a triangle.
        let mut edge_seen = std::collections::HashSet::new();
        for t in &triangles {
            for k in 0..3 {
                let (a, b) = (t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3]));
                edge_seen.insert((a, b));
            }
        }
        let mut edges: Vec<(u32, u32)> = edge_seen.into_iter().collect();
        edges.sort();
        let mut adjacency: Vec<Vec<(u32, f32)>> = vec![Vec::new(); n];
        for &(a, b) in &edges {
            let (ra, rb) = (rest[a as usize], rest[b as usize]);
            let diagonal = ra[0] != rb[0] && ra[1] != rb[1];
            push(
                a,
                b,
                if diagonal {
                    p.shear_compliance
                } else {
                    p.stretch_compliance
                },
            );
            let len = ((ra[0] - rb[0]).powi(2) + (ra[1] - rb[1]).powi(2)).sqrt();
            adjacency[a as usize].push((b, len));
            adjacency[b as usize].push((a, len));
        }
        // Shear: the other diagonal of full cells.
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                if has(i, j) && has(i + 1, j) && has(i + 1, j + 1) && has(i, j + 1) {
                    if (i + j) % 2 == 0 {
                        push(idx((i + 1, j)), idx((i, j + 1)), p.shear_compliance);
                    } else {
                        push(idx((i, j)), idx((i + 1, j + 1)), p.shear_compliance);
                    }
                }
            }
        }
        // Bending: skip-one links along rows and columns, through a present middle particle.
        for j in 0..ny {
            for i in 0..nx {
                if !has(i, j) {
                    continue;
                }
                if has(i + 1, j) && has(i + 2, j) {
                    push(idx((i, j)), idx((i + 2, j)), p.bend_compliance);
                }
                if has(i, j + 1) && has(i, j + 2) {
                    push(idx((i, j)), idx((i, j + 2)), p.bend_compliance);
                }
            }
        }
        // Particle masses from the triangle areas around them.
        let mut mass = vec![0.0f32; n];
        for t in &triangles {
            let (a, b, c) = (
                rest[t[0] as usize],
                rest[t[1] as usize],
                rest[t[2] as usize],
            );
            let area = 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])).abs();
            for &v in t {
                mass[v as usize] += area * p.mass_per_area as f32 / 3.0;
            }
        }
        let total_mass = mass.iter().sum();
        let inv_mass = mass.iter().map(|m| 1.0 / m.max(1e-6)).collect();
        let mut adj_start = Vec::with_capacity(n + 1);
        let mut adj = Vec::new();
        for list in &adjacency {
            adj_start.push(adj.len() as u32);
            adj.extend_from_slice(list);
        }
        adj_start.push(adj.len() as u32);

        let pos: Vec<[f32; 3]> = rest.iter().map(|r| [r[0], r[1], PARTICLE_RADIUS]).collect();
        Cloth {
            prev: pos.clone(),
            vel: vec![[0.0; 3]; n],
            pos,
            inv_mass,
            rest,
            triangles,
            con_a,
            con_b,
            con_len,
            con_compliance,
            held_by: vec![0; n],
            held_offset: vec![[0.0; 3]; n],
            tethered: [false, false],
            tether_src: [vec![0; n], vec![0; n]],
            tether_len: [vec![f32::INFINITY; n], vec![f32::INFINITY; n]],
            adj_start,
            adj,
            dijkstra_heap: std::collections::BinaryHeap::with_capacity(8 * n),
            hash: SpatialHash::new(n, 2.0 * p.thickness as f32),
            params: p,
            mass: total_mass,
        }
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// Whether the cloth has no particles (never, for a validated garment).
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Total mass, kg.
    pub fn mass(&self) -> f32 {
        self.mass
    }

    /// The cloth's parameters.
    pub fn params(&self) -> &ClothParams {
        &self.params
    }

    /// Number of distance constraints (stretch, shear and bending together).
    pub fn constraint_count(&self) -> usize {
        self.con_a.len()
    }

    /// The particle whose rest position is nearest to `q` (garment frame), and its distance.
    pub fn nearest_rest(&self, q: [f64; 2]) -> (usize, f64) {
        let mut best = (0, f64::INFINITY);
        for (i, r) in self.rest.iter().enumerate() {
            let d = ((r[0] as f64 - q[0]).powi(2) + (r[1] as f64 - q[1]).powi(2)).sqrt();
            if d < best.1 {
                best = (i, d);
            }
        }
        best
    }

    /// Lays the cloth on the table: rotation `yaw` about z and translation `centre`, with small
    /// wrinkles from `rng` (height `wrinkle`), at rest.
    pub fn place(&mut self, centre: [f64; 2], yaw: f64, wrinkle: f64, rng: &mut Rng) {
        let (s, c) = (yaw.sin() as f32, yaw.cos() as f32);
        // A few random waves make the wrinkles; a slight in-plane compression lets them buckle.
        let waves: Vec<(f32, f32, f32, f32)> = (0..4)
            .map(|_| {
                let dir = rng.range(0.0, std::f64::consts::TAU) as f32;
                let k = rng.range(8.0, 25.0) as f32;
                let phase = rng.range(0.0, std::f64::consts::TAU) as f32;
                let amp = rng.range(0.3, 1.0) as f32;
                (dir, k, phase, amp)
            })
            .collect();
        let squeeze_dir = rng.range(0.0, std::f64::consts::PI) as f32;
        let squeeze = rng.range(0.0, 0.03) as f32;
        let (sd, cd) = (squeeze_dir.sin(), squeeze_dir.cos());
        let amp_total: f32 = waves.iter().map(|w| w.3).sum();
        for i in 0..self.len() {
            let r = self.rest[i];
            let along = r[0] * cd + r[1] * sd;
            let q = [r[0] - squeeze * along * cd, r[1] - squeeze * along * sd];
            let h: f32 = waves
                .iter()
                .map(|&(dir, k, phase, amp)| {
                    amp * (k * (r[0] * dir.cos() + r[1] * dir.sin()) + phase).sin()
                })
                .sum::<f32>()
                / amp_total;
            let z = PARTICLE_RADIUS + wrinkle as f32 * (0.5 + 0.5 * h);
            let p = [
                centre[0] as f32 + c * q[0] - s * q[1],
                centre[1] as f32 + s * q[0] + c * q[1],
                z,
            ];
            self.pos[i] = p;
            self.prev[i] = p;
            self.vel[i] = [0.0; 3];
        }
        self.release_all();
    }

    /// Which arm holds particle `i` (0 none, 1 left, 2 right).
    pub fn held_by(&self, i: usize) -> u8 {
        self.held_by[i]
    }

    /// Attaches the particles in `particles` to gripper `arm` (0 left, 1 right) at `frame`, and
    /// tethers every other particle to its nearest held one.
    pub fn grasp(&mut self, arm: usize, frame: GripFrame, particles: &[u32]) {
        let (s, c) = (frame.yaw.sin(), frame.yaw.cos());
        for &p in particles {
            let i = p as usize;
            let d = sub(self.pos[i], frame.position);
            // Into the gripper's yaw frame.
            self.held_offset[i] = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            self.held_by[i] = arm as u8 + 1;
        }
        self.tethered[arm] = !particles.is_empty();
        if !particles.is_empty() {
            self.geodesic_from(particles, arm);
        }
    }

    /// Releases whatever gripper `arm` (0 left, 1 right) holds.
    pub fn release(&mut self, arm: usize) {
        let tag = arm as u8 + 1;
        for h in self.held_by.iter_mut() {
            if *h == tag {
                *h = 0;
            }
        }
        self.tethered[arm] = false;
    }

    fn release_all(&mut self) {
        self.release(0);
        self.release(1);
    }

    /// The particles gripper `arm` holds.
    pub fn held_particles(&self, arm: usize) -> impl Iterator<Item = usize> + '_ {
        let tag = arm as u8 + 1;
        self.held_by
            .iter()
            .enumerate()
            .filter(move |(_, h)| **h == tag)
            .map(|(i, _)| i)
    }

    /// Rest geodesic distances (along the cloth) from the nearest of `sources`, and which source
    /// that is, into `tether_len[arm]` and `tether_src[arm]` (multi-source Dijkstra).
    fn geodesic_from(&mut self, sources: &[u32], arm: usize) {
        let dist = &mut self.tether_len[arm];
        let src = &mut self.tether_src[arm];
        dist.fill(f32::INFINITY);
        let heap = &mut self.dijkstra_heap;
        heap.clear();
        for &a in sources {
            dist[a as usize] = 0.0;
            src[a as usize] = a;
            heap.push(HeapItem(0.0, a));
        }
        while let Some(HeapItem(d, u)) = heap.pop() {
            if d > dist[u as usize] {
                continue;
            }
            let (s, e) = (
                self.adj_start[u as usize] as usize,
                self.adj_start[u as usize + 1] as usize,
            );
            for &(v, len) in &self.adj[s..e] {
                let nd = d + len;
                if nd < dist[v as usize] {
                    dist[v as usize] = nd;
                    src[v as usize] = src[u as usize];
                    heap.push(HeapItem(nd, v));
                }
            }
        }
    }

    /// Advances the cloth by `dt` seconds. `grips[arm]` is where each gripper is at the end of
    /// the substep (grasped particles follow it rigidly).
    pub fn substep(&mut self, dt: f32, grips: [Option<GripFrame>; 2]) {
        let n = self.len();
        let damping = (1.0 - self.params.damping as f32 * dt).max(0.0);
        // Integrate.
        for i in 0..n {
            self.prev[i] = self.pos[i];
            let h = self.held_by[i];
            if h != 0 {
                if let Some(g) = grips[h as usize - 1] {
                    let o = self.held_offset[i];
                    let (s, c) = (g.yaw.sin(), g.yaw.cos());
                    self.pos[i] = [
                        g.position[0] + c * o[0] - s * o[1],
                        g.position[1] + s * o[0] + c * o[1],
                        g.position[2] + o[2],
                    ];
                }
                continue;
            }
            let v = &mut self.vel[i];
            v[2] -= GRAVITY * dt;
            for k in 0..3 {
                v[k] *= damping;
                self.pos[i][k] += v[k] * dt;
            }
        }
        // Table contact with Coulomb friction on the predicted motion, before the constraints,
        // so friction resists sliding but never the cloth's own stretch constraints: the sliding
        // a particle may lose is bounded by the coefficient times how far the table pushed it up.
        let mu = self.params.friction as f32;
        for i in 0..n {
            if self.held_by[i] != 0 {
                continue;
            }
            let p = &mut self.pos[i];
            if p[2] < PARTICLE_RADIUS {
                let depth = PARTICLE_RADIUS - p[2];
                p[2] = PARTICLE_RADIUS;
                let q = self.prev[i];
                let slide = [p[0] - q[0], p[1] - q[1]];
                let len = slide[0].hypot(slide[1]);
                let stop = mu * depth;
                let keep = if len <= stop { 0.0 } else { (len - stop) / len };
                p[0] = q[0] + slide[0] * keep;
                p[1] = q[1] + slide[1] * keep;
            }
        }
        // Distance constraints, one Gauss-Seidel pass (small steps: many substeps, one pass each).
        let inv_dt2 = 1.0 / (dt * dt);
        for c in 0..self.con_a.len() {
            let (a, b) = (self.con_a[c] as usize, self.con_b[c] as usize);
            let wa = if self.held_by[a] != 0 {
                0.0
            } else {
                self.inv_mass[a]
            };
            let wb = if self.held_by[b] != 0 {
                0.0
            } else {
                self.inv_mass[b]
            };
            let alpha = self.con_compliance[c] * inv_dt2;
            let w = wa + wb + alpha;
            if w <= 0.0 {
                continue;
            }
            let d = sub(self.pos[a], self.pos[b]);
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if len < 1e-9 {
                continue;
            }
            let lambda = -(len - self.con_len[c]) / w;
            let g = [
                d[0] / len * lambda,
                d[1] / len * lambda,
                d[2] / len * lambda,
            ];
            for k in 0..3 {
                self.pos[a][k] += wa * g[k];
                self.pos[b][k] -= wb * g[k];
            }
        }
        // Long-range tethers from each grasp: nothing may be farther from its nearest held
        // particle than their rest distance along the cloth (so a lifted garment hangs without
        // the stretch that one Gauss-Seidel pass per substep would leave).
        for arm in 0..2 {
            if self.tethered[arm] {
                let lens = &self.tether_len[arm];
                let srcs = &self.tether_src[arm];
                for i in 0..n {
                    if self.held_by[i] != 0 || !lens[i].is_finite() {
                        continue;
                    }
                    let d = sub(self.pos[i], self.pos[srcs[i] as usize]);
                    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    let max = lens[i] * 1.02;
                    if len > max {
                        let f = (len - max) / len;
                        for k in 0..3 {
                            self.pos[i][k] -= d[k] * f;
                        }
                    }
                }
            }
        }
        self.self_collide();
        // The constraints may have pushed particles into the table again: out, without friction.
        for i in 0..n {
            if self.held_by[i] == 0 && self.pos[i][2] < PARTICLE_RADIUS {
                self.pos[i][2] = PARTICLE_RADIUS;
            }
        }
        let inv_dt = 1.0 / dt;
        for i in 0..n {
            let (p, q) = (self.pos[i], self.prev[i]);
            self.vel[i] = [
                (p[0] - q[0]) * inv_dt,
                (p[1] - q[1]) * inv_dt,
                (p[2] - q[2]) * inv_dt,
            ];
        }
    }

    /// Pushes apart particles closer than the thickness, with friction between the layers.
    fn self_collide(&mut self) {
        let h = self.params.thickness as f32;
        let h2 = h * h;
        let fric = self.params.layer_friction as f32;
        self.hash.build(&self.pos);
        let n = self.len();
        let inv_cell = 1.0 / self.hash.cell;
        for i in 0..n {
            let pi = self.pos[i];
            // Cells are twice the thickness wide, so the 2x2x2 block on the particle's side of
            // its cell holds every particle within the thickness.
            let mut base = [0i32; 3];
            let mut side = [0i32; 3];
            for k in 0..3 {
                let g = pi[k] * inv_cell + HASH_OFFSET;
                let c = g as i32;
                base[k] = c;
                side[k] = if g - (c as f32) < 0.5 { -1 } else { 1 };
            }
            for corner in 0..8 {
                let cell = [
                    base[0] + if corner & 1 != 0 { side[0] } else { 0 },
                    base[1] + if corner & 2 != 0 { side[1] } else { 0 },
                    base[2] + if corner & 4 != 0 { side[2] } else { 0 },
                ];
                let bucket = self.hash.bucket(cell);
                let (s, e) = (
                    self.hash.start[bucket] as usize,
                    self.hash.start[bucket + 1] as usize,
                );
                for k in s..e {
                    let j = self.hash.entries[k] as usize;
                    if j <= i {
                        continue;
                    }
                    let d = sub(self.pos[i], self.pos[j]);
                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    if d2 >= h2 || d2 < 1e-12 {
                        continue;
                    }
                    let wi = if self.held_by[i] != 0 {
                        0.0
                    } else {
                        self.inv_mass[i]
                    };
                    let wj = if self.held_by[j] != 0 {
                        0.0
                    } else {
                        self.inv_mass[j]
                    };
                    let w = wi + wj;
                    if w <= 0.0 {
                        continue;
                    }
                    let len = d2.sqrt();
                    let mut nrm = [d[0] / len, d[1] / len, d[2] / len];
                    let mut corr = (h - len) / w;
                    // Layers lying on the table meet nearly side by side when one slides onto the
                    // other; pushing them apart sideways would let the upper one sink between
                    // the lower one's particles, so stack them instead: the one that was higher
                    // goes up until the pair is a thickness apart. (Two particles both on the
                    // table are just compressed cloth and part sideways.)
                    if pi[2] < STACK_HEIGHT
                        && self.pos[j][2] < STACK_HEIGHT
                        && pi[2].max(self.pos[j][2]) > PARTICLE_RADIUS + 0.3 * h
                        && d[2].abs() < 0.5 * len
                    {
                        let dxy2 = d[0] * d[0] + d[1] * d[1];
                        let want = (h2 - dxy2).max(0.0).sqrt();
                        let up = if self.prev[i][2] >= self.prev[j][2] {
                            1.0
                        } else {
                            -1.0
                        };
                        nrm = [0.0, 0.0, up];
                        corr = (want - d[2] * up) / w;
                    }
                    // Relative motion this substep, tangential part, for friction.
                    let rel = [0, 1, 2].map(|k| {
                        (self.pos[i][k] - self.prev[i][k]) - (self.pos[j][k] - self.prev[j][k])
                    });
                    let rn = rel[0] * nrm[0] + rel[1] * nrm[1] + rel[2] * nrm[2];
                    let tan = [
                        rel[0] - rn * nrm[0],
                        rel[1] - rn * nrm[1],
                        rel[2] - rn * nrm[2],
                    ];
                    for k in 0..3 {
                        let push = nrm[k] * corr;
                        let f = tan[k] * fric / w;
                        self.pos[i][k] += wi * (push - f);
                        self.pos[j][k] -= wj * (push - f);
                    }
                }
            }
        }
    }

    /// Kinetic energy, J.
    pub fn kinetic_energy(&self) -> f32 {
        (0..self.len())
            .map(|i| {
                let v = self.vel[i];
                0.5 / self.inv_mass[i] * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            })
            .sum()
    }

    /// Gravitational potential energy above the resting height, J.
    pub fn potential_energy(&self) -> f32 {
        (0..self.len())
            .map(|i| GRAVITY / self.inv_mass[i] * (self.pos[i][2] - PARTICLE_RADIUS))
            .sum()
    }

    /// Whether every position and velocity is finite.
    pub fn is_finite(&self) -> bool {
        self.pos
            .iter()
            .chain(self.vel.iter())
            .all(|p| p.iter().all(|v| v.is_finite()))
    }

    /// The largest relative stretch, (length - rest) / rest, of any stretch or shear constraint
    /// whose particles both lie higher than `min_z`.
    pub fn max_strain(&self, min_z: f32) -> f32 {
        (0..self.con_a.len())
            .filter(|&c| self.con_compliance[c] < self.params.bend_compliance as f32)
            .filter(|&c| {
                self.pos[self.con_a[c] as usize][2] > min_z
                    && self.pos[self.con_b[c] as usize][2] > min_z
            })
            .map(|c| {
                let d = sub(
                    self.pos[self.con_a[c] as usize],
                    self.pos[self.con_b[c] as usize],
                );
                ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - self.con_len[c])
                    / self.con_len[c]
            })
            .fold(0.0, f32::max)
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Below this height (metres) colliding particles are treated as layers lying on the table.
const STACK_HEIGHT: f32 = 0.06;

/// Shift of hash cell coordinates, so that they are positive and truncation is a floor.
const HASH_OFFSET: f32 = 4096.0;

/// A spatial hash over particle positions, rebuilt by counting sort with no allocation.
#[derive(Debug, Clone)]
struct SpatialHash {
    cell: f32,
    start: Vec<u32>,
    entries: Vec<u32>,
    bucket_of: Vec<u32>,
}

impl SpatialHash {
    fn new(n: usize, cell: f32) -> Self {
        let buckets = (2 * n).next_power_of_two().max(64);
        SpatialHash {
            cell,
            start: vec![0; buckets + 1],
            entries: vec![0; n],
            bucket_of: vec![0; n],
        }
    }

    /// Cell coordinates, shifted by [`HASH_OFFSET`] so truncation floors (positions stay far
    /// inside +-HASH_OFFSET cells).
    fn cell_coords(&self, p: [f32; 3]) -> [i32; 3] {
        let inv = 1.0 / self.cell;
        [0, 1, 2].map(|k| (p[k] * inv + HASH_OFFSET) as i32)
    }

    fn bucket(&self, c: [i32; 3]) -> usize {
        let h = (c[0].wrapping_mul(92_837_111))
            ^ (c[1].wrapping_mul(689_287_499))
            ^ (c[2].wrapping_mul(283_923_481));
        (h as u32 as usize) & (self.start.len() - 2)
    }

    fn build(&mut self, pos: &[[f32; 3]]) {
        self.start.fill(0);
        for (i, p) in pos.iter().enumerate() {
            let b = self.bucket(self.cell_coords(*p));
            self.bucket_of[i] = b as u32;
            self.start[b + 1] += 1;
        }
        // Prefix sums: start[b + 1] is now the end of bucket b.
        for b in 1..self.start.len() {
            self.start[b] += self.start[b - 1];
        }
        // Fill from the back so each bucket lists its particles in ascending order; afterwards
        // start[b + 1] is the beginning of bucket b.
        for i in (0..pos.len()).rev() {
            let b = self.bucket_of[i] as usize;
            self.start[b + 1] -= 1;
            self.entries[self.start[b + 1] as usize] = i as u32;
        }
        // Shift so that bucket b spans start[b]..start[b + 1].
        let last = self.start.len() - 1;
        self.start.copy_within(1.., 0);
        self.start[last] = pos.len() as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assets::TaskLibrary;

    #[test]
    fn every_garment_settles_without_nan_or_stretch() {
        for garment in TaskLibrary::builtin().garments {
            let mut cloth = Cloth::new(&garment);
            assert!(
                (200..=800).contains(&cloth.len()),
                "{}: {} particles",
                garment.name,
                cloth.len()
            );
            cloth.place(
                [0.02, -0.01],
                0.1,
                garment.pose.wrinkle,
                &mut Rng::new(7, 0),
            );
            let mut peak = 0.0f32;
            for _ in 0..150 {
                cloth.substep(0.01, [None, None]);
                assert!(cloth.is_finite(), "{}", garment.name);
                peak = peak.max(cloth.kinetic_energy());
            }
            assert!(
                peak < 0.01,
                "{}: kinetic energy peaked at {peak} J while settling",
                garment.name
            );
            assert!(
                cloth.kinetic_energy() < 1e-4,
                "{}: still moving: {} J",
                garment.name,
                cloth.kinetic_energy()
            );
            assert!(
                cloth.max_strain(f32::NEG_INFINITY) < 0.05,
                "{}: strain {}",
                garment.name,
                cloth.max_strain(f32::NEG_INFINITY)
            );
            assert!(
                cloth.pos.iter().all(|p| p[2] >= PARTICLE_RADIUS - 1e-6),
                "{}: below the table",
                garment.name
            );
        }
    }

    #[test]
    fn lifting_a_corner_keeps_energy_bounded_and_the_cloth_in_one_piece() {
        let garment = TaskLibrary::builtin().garment("tshirt").unwrap().clone();
        let mut cloth = Cloth::new(&garment);
        cloth.place([0.0, 0.0], 0.0, 0.0, &mut Rng::new(1, 0));
        let (corner, _) = cloth.nearest_rest([-0.14, -0.19]);
        let start = cloth.pos[corner];
        let pinched: Vec<u32> = (0..cloth.len())
            .filter(|&i| (cloth.pos[i][0] - start[0]).hypot(cloth.pos[i][1] - start[1]) < 0.025)
            .map(|i| i as u32)
            .collect();
        cloth.grasp(
            0,
            GripFrame {
                position: start,
                yaw: 0.0,
            },
            &pinched,
        );
        // Lift 0.25 m in one second, hold for one: the cloth hangs, energy stays bounded.
        for i in 0..200 {
            let z = start[2] + 0.25 * (i.min(100) as f32 / 100.0);
            cloth.substep(
                0.01,
                [
                    Some(GripFrame {
                        position: [start[0], start[1], z],
                        yaw: 0.0,
                    }),
                    None,
                ],
            );
            assert!(cloth.is_finite());
            assert!(
                cloth.kinetic_energy() < 0.05,
                "step {i}: {} J",
                cloth.kinetic_energy()
            );
        }
        let mass = cloth.mass();
        // Lifted cloth gained potential energy, but no more than lifting all of it 0.25 m.
        let pe = cloth.potential_energy();
        assert!(
            pe > 0.0 && pe < mass * GRAVITY * 0.25,
            "potential {pe} J for {mass} kg"
        );
        // Tethers and stretch constraints keep the hanging cloth from stretching much (one
        // Gauss-Seidel pass per substep leaves some local stretch next to the grasp).
        let hanging = cloth.max_strain(0.02);
        assert!(hanging < 0.3, "strain of the hanging cloth {hanging}");
    }
}
