//! PACER's humanoid built from the body model: 24 bodies in SMPL's tree (DFS order, as the
//! reference's `smpl_humanoid.xml`), three hinges per non-root joint (69), geoms fitted to the
//! skinned rest mesh of the given betas, masses from geom volume, PD gains scaled by mass, and
//! the MJCF text MuJoCo (or any MJCF reader) loads.
//!
//! Frames: the body model's (metres, +Z up, facing -Y, left = +X). Every body frame is
//! world-aligned in the rest pose (anny's A-pose, arms about 45 degrees down), so the hinge
//! angles of a joint are the `x, y, z` angles of its `local-ref` rotation `D` with
//! `D = Rx Ry Rz` ([`motionkit_geometry::rot3::euler_xyz`]).
//!
//! Geoms (after the reference's `get_geom_dict`; the differences are written here): each mesh
//! vertex belongs to the body of the bone with its largest skinning weight (bones between two
//! bodies, such as `LHipJoint`, give theirs to the nearest body above). Capsules run from the
//! joint to the mean of the child joints, each end pulled in by 0.2 of the length (0.45 for
//! the torso, spine and chest); their radius is the mean distance of the body's vertices to
//! that segment (the reference solves for the convex hull's volume instead), shrunk by 0.7
//! (torso, spine, chest, hips) or 0.9 (knees) with the density raised by the shrink squared so
//! the mass stays that of the unshrunk capsule. Spheres (pelvis x0.6, head, hands) are centred
//! on the vertices' mean with their mean distance as radius. Feet and toes are the axis-aligned
//! boxes of their vertices, both standing on the foot's lowest vertex. Density 1000 kg/m^3.
//!
//! Collisions: every geom touches the ground; bodies do not collide with each other (the
//! reference keeps a filtered self-collision; here the summed contact force of the non-foot
//! bodies with the ground is the fall test, see [`crate::env`]).

use motionkit_body::BodyModel;
use motionkit_geometry::rot3::{self, V3};

use crate::{Error, Result};

/// Bodies of the humanoid.
pub const BODY_COUNT: usize = 24;
/// Hinges (three per body but the root).
pub const HINGE_COUNT: usize = 3 * (BODY_COUNT - 1);
/// The reference's mass for unit gain scale (`default_humanoid_mass` with real weights).
pub const REFERENCE_MASS: f64 = 77.0;
/// Largest `|beta|` accepted (the betas are unit variance over anny's phenotypes).
pub const MAX_ABS_BETA: f64 = 5.0;

/// The shape of a body's geom.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GeomKind {
    Capsule,
    Sphere,
    Box,
}

/// One body of PACER's tree and the body-model bone it follows.
#[derive(Clone, Copy, Debug)]
pub struct BodyDef {
    pub name: &'static str,
    /// The cmu_mb bone whose head is this body's joint.
    pub bone: &'static str,
    /// Index of the parent body (`usize::MAX` for the pelvis).
    pub parent: usize,
    pub geom: GeomKind,
    /// Radius shrink (capsules and spheres); 1 for none.
    pub shrink: f64,
    /// Proportional and derivative gains at the reference mass.
    pub kp: f64,
    pub kd: f64,
    /// The mirrored body (left <-> right).
    pub mirror: usize,
}

const ROOT: usize = usize::MAX;

macro_rules! body {
    ($name:literal, $bone:literal, $parent:expr, $geom:ident, $shrink:literal, $kp:literal, $mirror:literal) => {
        BodyDef {
            name: $name,
            bone: $bone,
            parent: $parent,
            geom: GeomKind::$geom,
            shrink: $shrink,
            kp: $kp,
            kd: $kp / 10.0,
            mirror: $mirror,
        }
    };
}

/// The 24 bodies in DFS order with the reference's gains (pacer.md §1).
pub const BODIES: [BodyDef; BODY_COUNT] = [
    body!("Pelvis", "Hips", ROOT, Sphere, 0.6, 800.0, 0),
    body!("L_Hip", "LeftUpLeg", 0, Capsule, 0.7, 800.0, 5),
    body!("L_Knee", "LeftLeg", 1, Capsule, 0.9, 800.0, 6),
    body!("L_Ankle", "LeftFoot", 2, Box, 1.0, 800.0, 7),
    body!("L_Toe", "LeftToeBase", 3, Box, 1.0, 500.0, 8),
    body!("R_Hip", "RightUpLeg", 0, Capsule, 0.7, 800.0, 1),
    body!("R_Knee", "RightLeg", 5, Capsule, 0.9, 800.0, 2),
    body!("R_Ankle", "RightFoot", 6, Box, 1.0, 800.0, 3),
    body!("R_Toe", "RightToeBase", 7, Box, 1.0, 500.0, 4),
    body!("Torso", "LowerBack", 0, Capsule, 0.7, 1000.0, 9),
    body!("Spine", "Spine", 9, Capsule, 0.7, 1000.0, 10),
    body!("Chest", "Spine1", 10, Capsule, 0.7, 1000.0, 11),
    body!("Neck", "Neck", 11, Capsule, 1.0, 500.0, 12),
    body!("Head", "Head", 12, Sphere, 1.0, 500.0, 13),
    body!("L_Thorax", "LeftShoulder", 11, Capsule, 1.0, 500.0, 19),
    body!("L_Shoulder", "LeftArm", 14, Capsule, 1.0, 500.0, 20),
    body!("L_Elbow", "LeftForeArm", 15, Capsule, 1.0, 500.0, 21),
    body!("L_Wrist", "LeftHand", 16, Capsule, 1.0, 300.0, 22),
    body!("L_Hand", "LeftFingerBase", 17, Sphere, 1.0, 300.0, 23),
    body!("R_Thorax", "RightShoulder", 11, Capsule, 1.0, 500.0, 14),
    body!("R_Shoulder", "RightArm", 19, Capsule, 1.0, 500.0, 15),
    body!("R_Elbow", "RightForeArm", 20, Capsule, 1.0, 500.0, 16),
    body!("R_Wrist", "RightHand", 21, Capsule, 1.0, 300.0, 17),
    body!("R_Hand", "RightFingerBase", 22, Sphere, 1.0, 300.0, 18),
];

/// Feet and toes: the bodies whose ground contact is walking, not falling.
pub const FOOT_BODIES: [usize; 4] = [3, 4, 7, 8];

/// A fitted geom in world coordinates of the rest pose.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Geom {
    Capsule { from: V3, to: V3, radius: f64 },
    Sphere { centre: V3, radius: f64 },
    Box { centre: V3, half: V3 },
}

impl Geom {
    pub fn volume(&self) -> f64 {
        use std::f64::consts::PI;
        match *self {
            Geom::Capsule { from, to, radius } => {
                PI * radius * radius * rot3::norm(rot3::sub(to, from))
                    + 4.0 / 3.0 * PI * radius.powi(3)
            }
            Geom::Sphere { radius, .. } => 4.0 / 3.0 * PI * radius.powi(3),
            Geom::Box { half, .. } => 8.0 * half[0] * half[1] * half[2],
        }
    }
}

/// One body of a built humanoid.
#[derive(Clone, Debug)]
pub struct Body {
    pub def: BodyDef,
    /// The joint (body frame origin) in the rest pose, world coordinates.
    pub joint: V3,
    pub geom: Geom,
    /// Geom density (kg/m^3): 1000 divided by the shrink's square (capsules) or cube (spheres).
    pub density: f64,
    pub mass: f64,
}

/// A humanoid of one body shape.
#[derive(Clone, Debug)]
pub struct Humanoid {
    pub betas: Vec<f64>,
    pub bodies: Vec<Body>,
    pub total_mass: f64,
    /// PD gains are the table's times this (`total_mass / REFERENCE_MASS`).
    pub gain_scale: f64,
    /// Height of the pelvis joint above the lowest rest vertex.
    pub pelvis_height: f64,
}

/// Check betas for a humanoid: the model's count (missing trailing ones are 0) and range.
pub fn check_betas(model: &BodyModel, betas: &[f64], at: &str) -> Result<Vec<f64>> {
    let s = model.beta_count();
    if betas.len() > s {
        return Err(Error::invalid(
            at,
            format!("{} betas given, the body model has {s}", betas.len()),
        ));
    }
    for (i, b) in betas.iter().enumerate() {
        if !b.is_finite() || b.abs() > MAX_ABS_BETA {
            return Err(Error::invalid(
                at,
                format!("beta {i} is {b}, expected a finite value within +-{MAX_ABS_BETA}"),
            ));
        }
    }
    let mut full = betas.to_vec();
    full.resize(s, 0.0);
    Ok(full)
}

/// Rest vertices `[V]` at `betas` (host, `f64`).
pub fn rest_vertices(model: &BodyModel, betas: &[f64]) -> Vec<V3> {
    let v = model.vertex_count();
    let mut out: Vec<V3> =
        (0..v).map(|i| std::array::from_fn(|a| model.vertices[i * 3 + a] as f64)).collect();
    for (k, &bk) in betas.iter().enumerate() {
        if bk == 0.0 {
            continue;
        }
        let basis = &model.vertex_basis[k * v * 3..(k + 1) * v * 3];
        for (i, p) in out.iter_mut().enumerate() {
            for a in 0..3 {
                p[a] += bk * basis[i * 3 + a] as f64;
            }
        }
    }
    out
}

/// For each body-model bone, the humanoid body it belongs to.
fn bone_bodies(model: &BodyModel) -> Result<Vec<usize>> {
    let mut owner = vec![usize::MAX; model.bone_count()];
    for (i, def) in BODIES.iter().enumerate() {
        let b = model
            .bone(def.bone)
            .ok_or_else(|| Error::invalid("body model", format!("no bone '{}'", def.bone)))?;
        owner[b] = i;
    }
    for b in 0..owner.len() {
        let mut a = b;
        while owner[a] == usize::MAX {
            let p = model.meta.bone_parents[a];
            if p < 0 {
                return Err(Error::invalid("body model", "a bone has no humanoid body above it"));
            }
            a = p as usize;
        }
        owner[b] = owner[a];
    }
    Ok(owner)
}

fn mean(points: &[V3]) -> V3 {
    let n = points.len().max(1) as f64;
    let s = points.iter().fold([0.0; 3], |acc, p| rot3::add(acc, *p));
    rot3::scale(s, 1.0 / n)
}

fn segment_distance(p: V3, a: V3, b: V3) -> f64 {
    let ab = rot3::sub(b, a);
    let t = (rot3::dot(rot3::sub(p, a), ab) / rot3::dot(ab, ab).max(1e-12)).clamp(0.0, 1.0);
    rot3::norm(rot3::sub(p, rot3::add(a, rot3::scale(ab, t))))
}

impl Humanoid {
    /// Build the humanoid of `betas` (checked with [`check_betas`]).
    pub fn new(model: &BodyModel, betas: &[f64]) -> Result<Humanoid> {
        let betas = check_betas(model, betas, "--betas")?;
        let heads = model.rest_heads(&betas);
        let vertices = rest_vertices(model, &betas);
        let owner = bone_bodies(model)?;
        let mut members: Vec<Vec<V3>> = vec![Vec::new(); BODY_COUNT];
        for (i, p) in vertices.iter().enumerate() {
            let row = i * model.influences..(i + 1) * model.influences;
            let (mut best, mut w) = (0usize, -1.0f32);
            for j in row {
                if model.skin_weights[j] > w {
                    w = model.skin_weights[j];
                    best = model.skin_bones[j] as usize;
                }
            }
            members[owner[best]].push(*p);
        }
        let joints: Vec<V3> =
            BODIES.iter().map(|d| heads[model.bone(d.bone).expect("checked")]).collect();
        let floor = vertices.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        let sole = FOOT_BODIES
            .iter()
            .flat_map(|&b| members[b].iter().map(|p| p[2]))
            .fold(f64::INFINITY, f64::min);
        let mut bodies = Vec::with_capacity(BODY_COUNT);
        for (i, def) in BODIES.iter().enumerate() {
            let pts = &members[i];
            if pts.len() < 4 {
                return Err(Error::invalid("body model", format!("body {} has no mesh", def.name)));
            }
            let children: Vec<V3> =
                (0..BODY_COUNT).filter(|&c| BODIES[c].parent == i).map(|c| joints[c]).collect();
            let (geom, density) = match def.geom {
                GeomKind::Capsule => {
                    let (a, b) = (joints[i], mean(&children));
                    let pull =
                        if matches!(def.name, "Torso" | "Spine" | "Chest") { 0.45 } else { 0.2 };
                    let ab = rot3::sub(b, a);
                    let radius = pts.iter().map(|&p| segment_distance(p, a, b)).sum::<f64>()
                        / pts.len() as f64;
                    let geom = Geom::Capsule {
                        from: rot3::add(a, rot3::scale(ab, pull)),
                        to: rot3::sub(b, rot3::scale(ab, pull)),
                        radius: radius * def.shrink,
                    };
                    (geom, 1000.0 / def.shrink.powi(2))
                }
                GeomKind::Sphere => {
                    let c = mean(pts);
                    let radius = pts.iter().map(|&p| rot3::norm(rot3::sub(p, c))).sum::<f64>()
                        / pts.len() as f64;
                    (
                        Geom::Sphere { centre: c, radius: radius * def.shrink },
                        1000.0 / def.shrink.powi(3),
                    )
                }
                GeomKind::Box => {
                    let lo: V3 = std::array::from_fn(|a| {
                        pts.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min)
                    });
                    let hi: V3 = std::array::from_fn(|a| {
                        pts.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max)
                    });
                    let lo = [lo[0], lo[1], sole];
                    let centre = rot3::scale(rot3::add(lo, hi), 0.5);
                    (Geom::Box { centre, half: rot3::scale(rot3::sub(hi, lo), 0.5) }, 1000.0)
                }
            };
            let mass = geom.volume() * density;
            bodies.push(Body { def: *def, joint: joints[i], geom, density, mass });
        }
        let total_mass = bodies.iter().map(|b| b.mass).sum::<f64>();
        Ok(Humanoid {
            betas,
            pelvis_height: joints[0][2] - floor,
            bodies,
            total_mass,
            gain_scale: total_mass / REFERENCE_MASS,
        })
    }

    /// Triangle meshes of the geoms at rest, lifted to stand on the floor (`vertices` `[V, 3]`,
    /// `faces` `[F, 3]`, and the body of each vertex), for pictures.
    pub fn geom_mesh(&self) -> (Vec<f32>, Vec<u32>, Vec<usize>) {
        let lift = self.pelvis_height - self.bodies[0].joint[2];
        let (mut v, mut f, mut owner) = (Vec::new(), Vec::new(), Vec::new());
        for (i, b) in self.bodies.iter().enumerate() {
            let start = (v.len() / 3) as u32;
            let points = geom_points(&b.geom);
            for p in &points {
                v.extend([p[0] as f32, p[1] as f32, (p[2] + lift) as f32]);
                owner.push(i);
            }
            f.extend(hull_faces(&b.geom).into_iter().map(|k| k + start));
        }
        (v, f, owner)
    }

    /// The bodies, geoms, masses and gains as JSON.
    pub fn summary_json(&self) -> String {
        let bodies: Vec<serde_json::Value> = self
            .bodies
            .iter()
            .map(|b| {
                serde_json::json!({
                    "name": b.def.name,
                    "bone": b.def.bone,
                    "joint": b.joint,
                    "geom": b.geom,
                    "density_kg_m3": b.density,
                    "mass_kg": b.mass,
                    "kp": b.def.kp * self.gain_scale,
                    "kd": b.def.kd * self.gain_scale,
                })
            })
            .collect();
        let v = serde_json::json!({
            "betas": self.betas,
            "total_mass_kg": self.total_mass,
            "gain_scale": self.gain_scale,
            "pelvis_height_m": self.pelvis_height,
            "frame": "joints and geoms in the body model's rest frame (metres, +Z up, facing -Y, left +X); the MJCF lifts everything by lift_m to stand on the floor",
            "lift_m": self.pelvis_height - self.bodies[0].joint[2],
            "bodies": bodies,
        });
        serde_json::to_string_pretty(&v).unwrap_or_default()
    }

    /// MJCF text of the humanoid on a ground plane, stepped at `timestep` seconds.
    pub fn mjcf(&self, timestep: f64) -> String {
        let mut x = String::new();
        x.push_str("<mujoco model=\"motionkit-pacer-humanoid\">\n");
        x.push_str(&format!(
            "  <!-- PACER humanoid from the anny body model, betas [{}], {:.2} kg -->\n",
            self.betas.iter().map(|b| format!("{b:.4}")).collect::<Vec<_>>().join(" "),
            self.total_mass
        ));
        x.push_str("  <compiler angle=\"radian\" inertiafromgeom=\"true\"/>\n");
        x.push_str(&format!("  <option timestep=\"{timestep}\" integrator=\"implicitfast\"/>\n"));
        x.push_str(
            "  <default>\n    <joint type=\"hinge\" armature=\"0.02\" limited=\"false\"/>\n",
        );
        x.push_str(
            "    <geom contype=\"2\" conaffinity=\"1\" condim=\"3\" friction=\"1.0 0.05 0.05\"/>\n",
        );
        x.push_str("    <position ctrllimited=\"false\"/>\n  </default>\n");
        x.push_str("  <worldbody>\n");
        x.push_str("    <geom name=\"floor\" type=\"plane\" size=\"0 0 1\" contype=\"1\" conaffinity=\"3\"/>\n");
        self.write_body(&mut x, 0, 2);
        x.push_str("  </worldbody>\n  <actuator>\n");
        for b in &self.bodies[1..] {
            for axis in ["x", "y", "z"] {
                x.push_str(&format!(
                    "    <position name=\"{n}_{axis}\" joint=\"{n}_{axis}\" kp=\"{kp:.3}\" kv=\"{kd:.3}\"/>\n",
                    n = b.def.name,
                    kp = b.def.kp * self.gain_scale,
                    kd = b.def.kd * self.gain_scale,
                ));
            }
        }
        x.push_str("  </actuator>\n</mujoco>\n");
        x
    }

    fn write_body(&self, x: &mut String, i: usize, indent: usize) {
        let b = &self.bodies[i];
        let pad = " ".repeat(indent * 2);
        let parent = if b.def.parent == ROOT { [0.0; 3] } else { self.bodies[b.def.parent].joint };
        // The root stands on the floor in the model's default state (qpos0).
        let pos = if b.def.parent == ROOT {
            [b.joint[0], b.joint[1], self.pelvis_height]
        } else {
            rot3::sub(b.joint, parent)
        };
        x.push_str(&format!("{pad}<body name=\"{}\" pos=\"{}\">\n", b.def.name, v3(pos)));
        if b.def.parent == ROOT {
            x.push_str(&format!("{pad}  <freejoint name=\"root\"/>\n"));
        } else {
            for (axis, dir) in [("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")] {
                x.push_str(&format!(
                    "{pad}  <joint name=\"{}_{axis}\" axis=\"{dir}\" pos=\"0 0 0\"/>\n",
                    b.def.name
                ));
            }
        }
        let local = |p: V3| v3(rot3::sub(p, b.joint));
        let geom = match b.geom {
            Geom::Capsule { from, to, radius } => format!(
                "type=\"capsule\" fromto=\"{} {}\" size=\"{radius:.5}\"",
                local(from),
                local(to)
            ),
            Geom::Sphere { centre, radius } => {
                format!("type=\"sphere\" pos=\"{}\" size=\"{radius:.5}\"", local(centre))
            }
            Geom::Box { centre, half } => {
                format!("type=\"box\" pos=\"{}\" size=\"{}\"", local(centre), v3(half))
            }
        };
        x.push_str(&format!(
            "{pad}  <geom name=\"{}\" {geom} density=\"{:.3}\"/>\n",
            b.def.name, b.density
        ));
        for c in 0..BODY_COUNT {
            if BODIES[c].parent == i {
                self.write_body(x, c, indent + 1);
            }
        }
        x.push_str(&format!("{pad}</body>\n"));
    }
}

fn v3(p: V3) -> String {
    format!("{:.5} {:.5} {:.5}", p[0], p[1], p[2])
}

/// Rings of a unit sphere: `RINGS` latitudes of `SEGMENTS` points, poles excluded.
const RINGS: usize = 8;
const SEGMENTS: usize = 12;

/// Surface points of a geom: spheres and capsules as latitude rings (a capsule's two halves
/// around its ends, aligned with its axis), boxes as their 8 corners.
fn geom_points(g: &Geom) -> Vec<V3> {
    use std::f64::consts::PI;
    let ring = |centre: V3, axis: Mat3Cols, radius: f64, lat: f64| -> Vec<V3> {
        (0..SEGMENTS)
            .map(|k| {
                let a = 2.0 * PI * k as f64 / SEGMENTS as f64;
                let (s, c) = (lat.cos() * a.cos(), lat.cos() * a.sin());
                let dir = rot3::add(
                    rot3::add(rot3::scale(axis.0, s), rot3::scale(axis.1, c)),
                    rot3::scale(axis.2, lat.sin()),
                );
                rot3::add(centre, rot3::scale(dir, radius))
            })
            .collect()
    };
    match *g {
        Geom::Sphere { centre, radius } => {
            let axes = Mat3Cols([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
            let mut pts = vec![rot3::add(centre, [0.0, 0.0, -radius])];
            for r in 0..RINGS {
                let lat = -PI / 2.0 + PI * (r + 1) as f64 / (RINGS + 1) as f64;
                pts.extend(ring(centre, axes, radius, lat));
            }
            pts.push(rot3::add(centre, [0.0, 0.0, radius]));
            pts
        }
        Geom::Capsule { from, to, radius } => {
            let axis = rot3::sub(to, from);
            let z = rot3::scale(axis, 1.0 / rot3::norm(axis).max(1e-12));
            let helper = if z[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
            let x = rot3::cross(z, helper);
            let x = rot3::scale(x, 1.0 / rot3::norm(x));
            let y = rot3::cross(z, x);
            let axes = Mat3Cols(x, y, z);
            let mut pts = vec![rot3::sub(from, rot3::scale(z, radius))];
            for r in 0..RINGS {
                let lat = -PI / 2.0 + PI * (r + 1) as f64 / (RINGS + 1) as f64;
                let centre = if r < RINGS / 2 { from } else { to };
                pts.extend(ring(centre, axes, radius, lat));
            }
            pts.push(rot3::add(to, rot3::scale(z, radius)));
            pts
        }
        Geom::Box { centre, half } => (0..8)
            .map(|c| {
                let s = |k: usize| if c >> k & 1 == 1 { 1.0 } else { -1.0 };
                [centre[0] + s(0) * half[0], centre[1] + s(1) * half[1], centre[2] + s(2) * half[2]]
            })
            .collect(),
    }
}

/// Three orthonormal directions (x, y, z) of a ring's frame.
#[derive(Clone, Copy)]
struct Mat3Cols(V3, V3, V3);

/// Triangles over [`geom_points`]' layout.
fn hull_faces(g: &Geom) -> Vec<u32> {
    let mut f = Vec::new();
    match g {
        Geom::Box { .. } => {
            // corners: bit 0 = +x, bit 1 = +y, bit 2 = +z
            for quad in
                [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
            {
                f.extend([quad[0], quad[1], quad[2], quad[0], quad[2], quad[3]]);
            }
        }
        _ => {
            let s = SEGMENTS as u32;
            let top = 1 + RINGS as u32 * s;
            for k in 0..s {
                f.extend([0, 1 + (k + 1) % s, 1 + k]);
                let last = 1 + (RINGS as u32 - 1) * s;
                f.extend([top, last + k, last + (k + 1) % s]);
            }
            for r in 0..RINGS as u32 - 1 {
                for k in 0..s {
                    let (a, b) = (1 + r * s + k, 1 + r * s + (k + 1) % s);
                    let (c, d) = (a + s, b + s);
                    f.extend([a, b, d, a, d, c]);
                }
            }
        }
    }
    f
}
