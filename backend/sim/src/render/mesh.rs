//! Triangles of the scene, rebuilt from the world every frame: the organ bed (static), the bowel
//! as a tube swept along a Catmull-Rom spline through the chain, both instruments (shaft and
//! two jaws), and fat deposits.

use nalgebra::Vector3;

use crate::scene::{BOWEL_RADIUS_M, FatBlob, SCENE_CENTRE};
use crate::world::{JAW_LENGTH_M, TOOL_RADIUS_M, World};

/// Material slots of the shader's material table.
pub const MATERIAL_BED: u32 = 0;
pub const MATERIAL_BOWEL: u32 = 1;
pub const MATERIAL_SHAFT: u32 = 2;
pub const MATERIAL_JAW: u32 = 3;
pub const MATERIAL_FAT: u32 = 4;

/// Object ids written to the ID buffer: the low 8 bits name the object; bowel pixels carry the
/// nearest chain particle in the bits above (id = OBJECT_BOWEL | particle << 8).
pub const OBJECT_NONE: u32 = 0;
pub const OBJECT_BED: u32 = 1;
pub const OBJECT_BOWEL: u32 = 2;
pub const OBJECT_ROBOT: u32 = 3;
pub const OBJECT_SURGEON: u32 = 4;
pub const OBJECT_FAT: u32 = 5;

/// One vertex as the shader reads it (40 bytes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
    /// Surface coordinates for the tissue pattern, metres.
    pub uv: [f32; 2],
    pub material: u32,
    pub object_id: u32,
}

pub const VERTEX_BYTES: usize = 40;

impl Vertex {
    fn new(
        p: Vector3<f64>,
        n: Vector3<f64>,
        uv: [f64; 2],
        material: u32,
        object_id: u32,
    ) -> Vertex {
        Vertex {
            position: [p.x as f32, p.y as f32, p.z as f32],
            normal: [n.x as f32, n.y as f32, n.z as f32],
            uv: [uv[0] as f32, uv[1] as f32],
            material,
            object_id,
        }
    }

    pub fn write(&self, out: &mut Vec<u8>) {
        for v in self.position.iter().chain(&self.normal).chain(&self.uv) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.material.to_le_bytes());
        out.extend_from_slice(&self.object_id.to_le_bytes());
    }
}

/// Tessellation. A software rasteriser pays per triangle as much as per pixel, so small images
/// get coarser meshes (at 128 px across a finer tube is invisible anyway).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Detail {
    pub bed_cells: usize,
    pub bowel_subdivisions: usize,
    pub bowel_sides: usize,
}

impl Detail {
    pub fn for_width(width: u32) -> Detail {
        if width <= 200 {
            Detail {
                bed_cells: 8,
                bowel_subdivisions: 1,
                bowel_sides: 10,
            }
        } else {
            Detail {
                bed_cells: 16,
                bowel_subdivisions: 2,
                bowel_sides: 16,
            }
        }
    }
}

#[derive(Debug, Default, Clone)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
}

impl Mesh {
    fn base(&self) -> u32 {
        self.vertices.len() as u32
    }

    /// A grid of `rows` x `cols` vertices, connected into quads.
    fn grid(
        &mut self,
        rows: usize,
        cols: usize,
        wrap: bool,
        mut vertex: impl FnMut(usize, usize) -> Vertex,
    ) {
        let base = self.base();
        for r in 0..rows {
            for c in 0..cols {
                self.vertices.push(vertex(r, c));
            }
        }
        let quads_c = if wrap { cols } else { cols - 1 };
        for r in 0..rows - 1 {
            for c in 0..quads_c {
                let c1 = (c + 1) % cols;
                let i = |rr: usize, cc: usize| base + (rr * cols + cc) as u32;
                self.indices.extend_from_slice(&[
                    i(r, c),
                    i(r + 1, c),
                    i(r, c1),
                    i(r, c1),
                    i(r + 1, c),
                    i(r + 1, c1),
                ]);
            }
        }
    }

    /// The organ bed: flat under the working area, rising like the abdominal wall beyond it.
    pub fn bed(&mut self, detail: Detail) {
        let (n, half) = (detail.bed_cells.max(2), 0.2);
        let height = |x: f64, y: f64| {
            let r = ((x - SCENE_CENTRE.x).powi(2) + (y - SCENE_CENTRE.y).powi(2)).sqrt();
            2.5 * (r - 0.11).max(0.0).powi(2)
        };
        self.grid(n, n, false, |r, c| {
            let x = SCENE_CENTRE.x - half + 2.0 * half * c as f64 / (n - 1) as f64;
            let y = SCENE_CENTRE.y - half + 2.0 * half * r as f64 / (n - 1) as f64;
            let e = 1e-3;
            let dzdx = (height(x + e, y) - height(x - e, y)) / (2.0 * e);
            let dzdy = (height(x, y + e) - height(x, y - e)) / (2.0 * e);
            let normal = Vector3::new(-dzdx, -dzdy, 1.0).normalize();
            Vertex::new(
                Vector3::new(x, y, height(x, y)),
                normal,
                [x, y],
                MATERIAL_BED,
                OBJECT_BED,
            )
        });
    }

    /// The bowel: a tube of the bowel radius swept along the chain.
    pub fn bowel(&mut self, chain: &[Vector3<f64>], detail: Detail) {
        let subdivisions = detail.bowel_subdivisions.max(1);
        let sides = detail.bowel_sides.max(3);
        let n = chain.len();
        if n < 2 {
            return;
        }
        let at = |i: isize| chain[i.clamp(0, n as isize - 1) as usize];
        let mut centres = Vec::new();
        let mut particle = Vec::new();
        let mut arc = Vec::new();
        let segment = crate::scene::BOWEL_LENGTH_M / (n - 1) as f64;
        for i in 0..n - 1 {
            let (p0, p1, p2, p3) = (
                at(i as isize - 1),
                at(i as isize),
                at(i as isize + 1),
                at(i as isize + 2),
            );
            for s in 0..subdivisions {
                let t = s as f64 / subdivisions as f64;
                let t2 = t * t;
                let t3 = t2 * t;
                let p = 0.5
                    * (2.0 * p1
                        + (p2 - p0) * t
                        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
                        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3);
                centres.push(p);
                particle.push(if t < 0.5 { i } else { i + 1 });
                arc.push((i as f64 + t) * segment);
            }
        }
        centres.push(chain[n - 1]);
        particle.push(n - 1);
        arc.push((n - 1) as f64 * segment);
        // Frames by parallel transport, so the tube never twists.
        let tangent = |k: usize| {
            let a = centres[k.saturating_sub(1)];
            let b = centres[(k + 1).min(centres.len() - 1)];
            (b - a).try_normalize(1e-12).unwrap_or_else(Vector3::x)
        };
        let mut normal = {
            let t = tangent(0);
            let guess = if t.z.abs() < 0.9 {
                Vector3::z()
            } else {
                Vector3::x()
            };
            (guess - t * t.dot(&guess)).normalize()
        };
        let mut frames = Vec::with_capacity(centres.len());
        let mut previous_t = tangent(0);
        for k in 0..centres.len() {
            let t = tangent(k);
            if let Some(rotation) = nalgebra::UnitQuaternion::rotation_between(&previous_t, &t) {
                normal = rotation * normal;
            }
            normal = (normal - t * t.dot(&normal)).normalize();
            frames.push((normal, t.cross(&normal)));
            previous_t = t;
        }
        // `sides + 1` columns: the seam column is doubled so the pattern coordinate runs once around
        // without wrapping back; the seam faces the bed.
        let circumference = std::f64::consts::TAU * BOWEL_RADIUS_M;
        self.grid(centres.len(), sides + 1, false, |r, c| {
            let around = c as f64 / sides as f64;
            let angle = std::f64::consts::PI + around * std::f64::consts::TAU;
            let (u, v) = frames[r];
            let radial = u * angle.cos() + v * angle.sin();
            Vertex::new(
                centres[r] + radial * BOWEL_RADIUS_M,
                radial,
                [arc[r], around * circumference],
                MATERIAL_BOWEL,
                OBJECT_BOWEL | ((particle[r] as u32) << 8),
            )
        });
    }

    /// A cylinder from `a` to `b`.
    fn cylinder(
        &mut self,
        a: Vector3<f64>,
        b: Vector3<f64>,
        radius: f64,
        material: u32,
        object_id: u32,
    ) {
        const SIDES: usize = 8;
        let axis = (b - a).try_normalize(1e-12).unwrap_or_else(Vector3::z);
        let guess = if axis.z.abs() < 0.9 {
            Vector3::z()
        } else {
            Vector3::x()
        };
        let u = axis.cross(&guess).normalize();
        let v = axis.cross(&u);
        self.grid(2, SIDES, true, |r, c| {
            let angle = c as f64 / SIDES as f64 * std::f64::consts::TAU;
            let radial = u * angle.cos() + v * angle.sin();
            let end = if r == 0 { a } else { b };
            Vertex::new(
                end + radial * radius,
                radial,
                [0.0, 0.0],
                material,
                object_id,
            )
        });
    }

    /// A box with its long axis from `a` to `b` and the given half widths.
    fn slab(
        &mut self,
        (a, b): (Vector3<f64>, Vector3<f64>),
        side: Vector3<f64>,
        (half_width, half_thickness): (f64, f64),
        material: u32,
        object_id: u32,
    ) {
        let axis = (b - a).try_normalize(1e-12).unwrap_or_else(Vector3::z);
        let w = (side - axis * axis.dot(&side))
            .try_normalize(1e-12)
            .unwrap_or_else(Vector3::x);
        let t = axis.cross(&w);
        for (normal, offset, across) in [
            (t, t * half_thickness, w * half_width),
            (-t, -t * half_thickness, w * half_width),
            (w, w * half_width, t * half_thickness),
            (-w, -w * half_width, t * half_thickness),
        ] {
            let base = self.base();
            for corner in [
                a + offset - across,
                a + offset + across,
                b + offset - across,
                b + offset + across,
            ] {
                self.vertices
                    .push(Vertex::new(corner, normal, [0.0, 0.0], material, object_id));
            }
            self.indices.extend_from_slice(&[
                base,
                base + 2,
                base + 1,
                base + 1,
                base + 2,
                base + 3,
            ]);
        }
    }

    /// A grasper: shaft from its trocar to the jaw base, two jaws opening with `1 - closure`.
    pub fn grasper(
        &mut self,
        trocar: Vector3<f64>,
        tip: Vector3<f64>,
        closure: f64,
        object_id: u32,
    ) {
        let axis = (tip - trocar)
            .try_normalize(1e-12)
            .unwrap_or_else(|| -Vector3::z());
        let base = tip - axis * JAW_LENGTH_M;
        self.cylinder(trocar, base, TOOL_RADIUS_M, MATERIAL_SHAFT, object_id);
        let side = axis
            .cross(&Vector3::z())
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::x);
        let opening = (1.0 - closure.clamp(0.0, 1.0)) * 0.45;
        let normal = axis.cross(&side);
        for sign in [-1.0, 1.0] {
            let direction = axis * opening.cos() + normal * (sign * opening.sin());
            let jaw_tip = base + direction * JAW_LENGTH_M + normal * (sign * 0.0006);
            self.slab(
                (base + normal * (sign * 0.0006), jaw_tip),
                side,
                (0.0018, 0.0006),
                MATERIAL_JAW,
                object_id,
            );
        }
    }

    /// A fat deposit: an ellipsoid.
    pub fn fat(&mut self, blob: &FatBlob) {
        let (rings, sides) = (9, 14);
        self.grid(rings, sides, true, |r, c| {
            let theta = std::f64::consts::PI * r as f64 / (rings - 1) as f64;
            let phi = std::f64::consts::TAU * c as f64 / sides as f64;
            let unit = Vector3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            let p = blob.centre.coords + unit.component_mul(&blob.radii);
            let normal = unit.component_div(&blob.radii).normalize();
            Vertex::new(p, normal, [p.x, p.y], MATERIAL_FAT, OBJECT_FAT)
        });
    }

    /// Everything dynamic in the world this frame (the bed is built once by the renderer).
    pub fn dynamic(world: &World, detail: Detail) -> Mesh {
        let mut mesh = Mesh::default();
        mesh.bowel(&world.chain.positions, detail);
        mesh.grasper(
            crate::scene::robot_trocar().coords,
            world.robot.tip(),
            world.robot.closure,
            OBJECT_ROBOT,
        );
        mesh.grasper(
            crate::scene::surgeon_trocar().coords,
            world.surgeon.tip,
            world.surgeon.closure,
            OBJECT_SURGEON,
        );
        for blob in &world.spec.fat {
            mesh.fat(blob);
        }
        mesh
    }
}
