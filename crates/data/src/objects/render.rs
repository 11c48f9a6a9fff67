//! Rendering partial point cloud sequences of a static object seen by a moving camera.
//!
//! World frame: the object's NOCS frame shifted so the bounding-box centre is the origin
//! (`world = nocs - 0.5`; +Y up). The camera orbits it on a random smooth path: azimuth sweeps
//! 45-135 degrees at a varying (never reversing) speed, elevation and distance move smoothly
//! between random start and end values, and the look-at target drifts a little around the
//! centre. Each frame is a software z-buffer depth image (OpenCV pinhole, `geometry::depth`);
//! every covered pixel back-projects to one point, and `points_per_frame` of them are drawn
//! (without replacement, or with replacement when fewer pixels are covered: then
//! `unique_points` says how many are distinct). Each point carries its NOCS coordinate (the
//! surface point it sees, exactly) and the part (mesh group) of the triangle it sees.

use motionkit_base::{Error, Result, Rng};
use motionkit_geometry::depth::{NO_TRIANGLE, Pinhole, render_depth};
use serde::{Deserialize, Serialize};

use super::sequence::ObjectSequence;
use crate::mesh::TriangleMesh;

/// The frame the stored points are expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PointFrame {
    /// Each frame in its own camera's frame (OpenCV axes), as a depth sensor delivers them and
    /// as the reference's `depth_data`: the object appears to move.
    #[default]
    Camera,
    /// All frames in the fixed world frame (the object is still; the sensor pose is known).
    World,
}

/// Which way the camera turns around the object (seen from above, +Y up).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// Either way, at random per sequence (time-reversed sequences look like real ones).
    #[default]
    Either,
    /// Always counter-clockwise (the thesis's arrow-of-time set).
    Counterclockwise,
    Clockwise,
}

/// How sequences are rendered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderConfig {
    /// Frames per sequence (the thesis: 10).
    pub frames: usize,
    /// Points stored per frame (the reference stores 4096; training draws 1024 of them).
    pub points_per_frame: usize,
    pub width: usize,
    pub height: usize,
    /// Focal length in pixels (principal point at the image centre).
    pub focal: f64,
    /// Camera distance from the object centre, in units of the object's bounding diagonal.
    pub distance: [f64; 2],
    /// Camera elevation above the object's horizontal plane (degrees).
    pub elevation_degrees: [f64; 2],
    /// Total azimuth swept over the sequence (degrees).
    pub sweep_degrees: [f64; 2],
    pub direction: Direction,
    /// World timestamps run from 0 to this (seconds; the thesis: 5).
    pub duration: f64,
    pub frame: PointFrame,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            frames: 10,
            points_per_frame: 4096,
            width: 320,
            height: 240,
            focal: 320.0,
            distance: [1.5, 2.5],
            elevation_degrees: [5.0, 50.0],
            sweep_degrees: [45.0, 135.0],
            direction: Direction::Either,
            duration: 5.0,
            frame: PointFrame::Camera,
        }
    }
}

impl RenderConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let ordered = |r: [f64; 2]| r[0] <= r[1] && r.iter().all(|x| x.is_finite());
        if self.frames < 2 {
            return Err("frames must be at least 2".into());
        }
        if self.points_per_frame == 0 || self.width < 8 || self.height < 8 || self.focal <= 0.0 {
            return Err("points_per_frame, width/height (>= 8) and focal must be positive".into());
        }
        if !ordered(self.distance) || self.distance[0] <= 0.8 {
            return Err(
                "distance must be an ordered range above 0.8 (the camera stays outside the object)"
                    .into(),
            );
        }
        if !ordered(self.elevation_degrees)
            || self.elevation_degrees.iter().any(|e| e.abs() >= 89.0)
        {
            return Err("elevation_degrees must be an ordered range inside (-89, 89)".into());
        }
        if !ordered(self.sweep_degrees) || self.duration.is_nan() || self.duration <= 0.0 {
            return Err("sweep_degrees must be ordered and duration positive".into());
        }
        Ok(())
    }

    fn pinhole(&self) -> Pinhole {
        Pinhole {
            fx: self.focal,
            fy: self.focal,
            cx: self.width as f64 / 2.0,
            cy: self.height as f64 / 2.0,
            width: self.width,
            height: self.height,
        }
    }
}

/// A random smooth camera path around the world origin.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraPath {
    azimuth: [f64; 2],
    speed_wobble: f64,
    elevation: [f64; 2],
    distance: [f64; 2],
    target: [[f64; 3]; 2],
}

fn smoothstep(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

impl CameraPath {
    pub fn random(config: &RenderConfig, rng: &mut Rng) -> CameraPath {
        let a0 = rng.uniform(0.0, std::f64::consts::TAU);
        let sweep = rng.uniform(config.sweep_degrees[0], config.sweep_degrees[1]).to_radians();
        // the draw is made whatever the direction, so the rest of a path does not depend on it;
        // increasing azimuth turns the eye from +Z towards +X: counter-clockwise from above
        let either = if rng.bernoulli(0.5) { 1.0 } else { -1.0 };
        let sign = match config.direction {
            Direction::Either => either,
            Direction::Counterclockwise => 1.0,
            Direction::Clockwise => -1.0,
        };
        let range = |r: [f64; 2], rng: &mut Rng| rng.uniform(r[0], r[1]);
        let e = config.elevation_degrees.map(f64::to_radians);
        let jitter = |rng: &mut Rng| [0; 3].map(|_| rng.uniform(-0.05, 0.05));
        CameraPath {
            azimuth: [a0, a0 + sign * sweep],
            speed_wobble: rng.uniform(-0.8, 0.8),
            elevation: [range(e, rng), range(e, rng)],
            distance: [range(config.distance, rng), range(config.distance, rng)],
            target: [jitter(rng), jitter(rng)],
        }
    }

    /// Camera-to-world `[R | c]` at normalized time `t` in [0, 1]: the columns of `R` are the
    /// camera's x (right), y (down) and z (viewing) axes in world coordinates.
    pub fn camera_to_world(&self, t: f64) -> [[f64; 4]; 4] {
        let u = t + self.speed_wobble * (std::f64::consts::TAU * t).sin() / std::f64::consts::TAU;
        let s = smoothstep(t);
        let lerp = |r: [f64; 2], s: f64| r[0] + (r[1] - r[0]) * s;
        let azimuth = lerp(self.azimuth, u);
        let elevation = lerp(self.elevation, s);
        let distance = lerp(self.distance, s);
        let target: [f64; 3] =
            std::array::from_fn(|k| lerp([self.target[0][k], self.target[1][k]], s));
        let eye = [
            target[0] + distance * elevation.cos() * azimuth.sin(),
            target[1] + distance * elevation.sin(),
            target[2] + distance * elevation.cos() * azimuth.cos(),
        ];
        look_at(eye, target)
    }
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / n)
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// OpenCV camera at `eye` looking at `target` with world +Y up.
fn look_at(eye: [f64; 3], target: [f64; 3]) -> [[f64; 4]; 4] {
    let z = normalize([target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]]);
    let x = normalize(cross(z, [0.0, 1.0, 0.0]));
    let y = cross(z, x);
    let mut m = [[0.0; 4]; 4];
    for r in 0..3 {
        m[r] = [x[r], y[r], z[r], eye[r]];
    }
    m[3][3] = 1.0;
    m
}

/// Apply a rigid 4x4 to a point.
pub fn transform(m: &[[f64; 4]; 4], p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
}

/// The inverse of a rigid 4x4 `[R | c]`.
pub fn rigid_inverse(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = m[c][r];
        }
        out[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    out
}

/// Render one sequence of `mesh` (already in NOCS). `rng` drives the camera path and the
/// point draws; give it the seed and the item's id so sequences do not depend on batching.
pub fn render_sequence(
    mesh: &TriangleMesh,
    config: &RenderConfig,
    object_id: &str,
    sequence: usize,
    rng: &mut Rng,
) -> Result<ObjectSequence> {
    config.validate().map_err(|m| Error::invalid("render config", m))?;
    let path = CameraPath::random(config, rng);
    let pinhole = config.pinhole();
    let world: Vec<[f64; 3]> = mesh
        .vertices
        .iter()
        .map(|v| [v[0] as f64 - 0.5, v[1] as f64 - 0.5, v[2] as f64 - 0.5])
        .collect();
    let (k, n) = (config.frames, config.points_per_frame);
    let mut seq = ObjectSequence::empty(object_id, sequence, k, n);
    seq.part_names = if mesh.groups.is_empty() { vec![String::new()] } else { mesh.groups.clone() };
    if seq.part_names.len() > 255 {
        seq.part_names.truncate(255); // labels are u8; later groups share the last label
    }
    for f in 0..k {
        let t = f as f64 / (k - 1) as f64;
        let camera_to_world = path.camera_to_world(t);
        let world_to_camera = rigid_inverse(&camera_to_world);
        let in_camera: Vec<[f64; 3]> =
            world.iter().map(|&p| transform(&world_to_camera, p)).collect();
        let image = render_depth(&in_camera, &mesh.triangles, &pinhole);
        let covered = image.covered_pixels();
        if covered.is_empty() {
            return Err(Error::invalid(
                format!("object '{object_id}' sequence {sequence} frame {f}"),
                "the camera sees nothing (is the mesh empty or degenerate?)",
            ));
        }
        let picks = draw_indices(covered.len(), n, rng);
        seq.unique_points[f] = picks.len().min(covered.len()).min(n);
        for (slot, &i) in picks.iter().enumerate() {
            let pixel = covered[i];
            let p_camera = image.point_at(pixel, &pinhole);
            let p_world = transform(&camera_to_world, p_camera);
            let stored = match config.frame {
                PointFrame::Camera => p_camera,
                PointFrame::World => p_world,
            };
            let at = (f * n + slot) * 3;
            for c in 0..3 {
                seq.points[at + c] = stored[c] as f32;
                seq.nocs[at + c] = (p_world[c] + 0.5) as f32;
            }
            let triangle = image.triangle[pixel];
            debug_assert_ne!(triangle, NO_TRIANGLE);
            let group = mesh.triangle_groups.get(triangle as usize).copied().unwrap_or(0);
            seq.parts[f * n + slot] = group.min(254) as u8;
        }
        seq.world_time[f] = config.duration * t;
        seq.canonical_time[f] = t;
        seq.camera_to_world[f] = camera_to_world;
        // NOCS -> stored frame: shift by -0.5 into the world, then into the camera if asked
        let shift = [
            [1.0, 0.0, 0.0, -0.5],
            [0.0, 1.0, 0.0, -0.5],
            [0.0, 0.0, 1.0, -0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        seq.nocs_to_points[f] = match config.frame {
            PointFrame::Camera => matmul4(&world_to_camera, &shift),
            PointFrame::World => shift,
        };
    }
    Ok(seq)
}

fn matmul4(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..4).map(|k| a[r][k] * b[k][c]).sum()))
}

/// `n` indices into `0..available`: distinct when there are enough, else every index once and
/// the rest drawn with replacement (shared by rendering, training batches and inference).
pub fn draw_indices(available: usize, n: usize, rng: &mut Rng) -> Vec<usize> {
    let mut all: Vec<usize> = (0..available).collect();
    rng.shuffle(&mut all);
    if available >= n {
        all.truncate(n);
        return all;
    }
    while all.len() < n {
        all.push(rng.int(0, available as i64 - 1) as usize);
    }
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> TriangleMesh {
        let mut m = TriangleMesh::default();
        for i in 0..8u32 {
            m.vertices.push([
                (i & 1) as f32 * 0.6 + 0.2,
                ((i >> 1) & 1) as f32 * 0.6 + 0.2,
                ((i >> 2) & 1) as f32 * 0.6 + 0.2,
            ]);
        }
        let quads =
            [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
        for (g, q) in quads.iter().enumerate() {
            m.triangles.push([q[0], q[1], q[2]]);
            m.triangles.push([q[0], q[2], q[3]]);
            m.triangle_groups.extend([g as u32, g as u32]);
        }
        m.groups = (0..6).map(|g| format!("face{g}")).collect();
        m
    }

    #[test]
    fn rendered_points_lie_on_the_surface_their_nocs_names() {
        let config = RenderConfig {
            frames: 4,
            points_per_frame: 500,
            width: 96,
            height: 72,
            focal: 90.0,
            ..Default::default()
        };
        let mesh = cube();
        let seq = render_sequence(&mesh, &config, "cube", 0, &mut Rng::new(3)).unwrap();
        for f in 0..4 {
            assert_eq!(seq.unique_points[f], 500);
            for i in 0..500 {
                let at = (f * 500 + i) * 3;
                let nocs = [0, 1, 2].map(|c| seq.nocs[at + c] as f64);
                // on the cube's surface: one coordinate at 0.2 or 0.8, all inside
                assert!(nocs.iter().all(|&c| (0.2 - 1e-3..=0.8 + 1e-3).contains(&c)));
                let face =
                    (0..3).find(|&c| (nocs[c] - 0.2).abs() < 1e-3 || (nocs[c] - 0.8).abs() < 1e-3);
                assert!(face.is_some(), "{nocs:?} is not on a face");
                // the stored camera point maps to the NOCS point through nocs_to_points
                let p = transform(&seq.nocs_to_points[f], nocs);
                let q = [0, 1, 2].map(|c| seq.points[at + c] as f64);
                assert!((0..3).all(|c| (p[c] - q[c]).abs() < 1e-4), "{p:?} vs {q:?}");
                // the part label is the face the point lies on
                let part = &seq.part_names[seq.parts[f * 500 + i] as usize];
                let axis_of_face = [2, 2, 1, 1, 0, 0][part[4..].parse::<usize>().unwrap()];
                assert!(
                    (nocs[axis_of_face] - 0.2).abs() < 1e-3
                        || (nocs[axis_of_face] - 0.8).abs() < 1e-3
                );
            }
        }
        // the camera moves between frames and the times span 0..5 and 0..1
        assert_ne!(seq.camera_to_world[0], seq.camera_to_world[3]);
        for (f, w) in seq.world_time.iter().enumerate() {
            assert!((w - 5.0 * f as f64 / 3.0).abs() < 1e-12);
        }
        assert_eq!(seq.canonical_time[3], 1.0);
        // same seed, same sequence; another seed, another path
        let again = render_sequence(&mesh, &config, "cube", 0, &mut Rng::new(3)).unwrap();
        assert_eq!(again.points, seq.points);
        let other = render_sequence(&mesh, &config, "cube", 0, &mut Rng::new(4)).unwrap();
        assert_ne!(other.points, seq.points);
    }

    #[test]
    fn the_direction_fixes_which_way_the_camera_turns() {
        // the eye's azimuth about +Y (from +Z towards +X) over the sequence
        let turn = |direction: Direction, seed: u64| {
            let config = RenderConfig { direction, ..Default::default() };
            let path = CameraPath::random(&config, &mut Rng::new(seed));
            let azimuth = |t: f64| {
                let m = path.camera_to_world(t);
                m[0][3].atan2(m[2][3])
            };
            let d = azimuth(0.6) - azimuth(0.4);
            d.sin().signum() // wrap-safe sign of a small step
        };
        for seed in 0..8 {
            assert_eq!(turn(Direction::Counterclockwise, seed), 1.0);
            assert_eq!(turn(Direction::Clockwise, seed), -1.0);
        }
        let either: Vec<f64> = (0..8).map(|s| turn(Direction::Either, s)).collect();
        assert!(either.contains(&1.0) && either.contains(&-1.0), "{either:?}");
    }

    #[test]
    fn too_few_pixels_are_drawn_with_replacement_and_counted() {
        let config = RenderConfig {
            frames: 2,
            points_per_frame: 5000,
            width: 32,
            height: 24,
            focal: 30.0,
            ..Default::default()
        };
        let seq = render_sequence(&cube(), &config, "cube", 0, &mut Rng::new(1)).unwrap();
        assert!(seq.unique_points[0] < 5000 && seq.unique_points[0] > 20);
        assert!(config.validate().is_ok());
        let bad = RenderConfig { distance: [0.3, 0.5], ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("distance"));
    }
}
