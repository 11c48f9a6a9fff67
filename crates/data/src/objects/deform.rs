//! Deforming sequences in the manner of Warping Cars (Occupancy Flow's set; thesis Table
//! 3.4): a mesh already in NOCS is bent over time by a smooth random deformation field, and
//! each frame is the *full* point cloud of the same surface samples, so point `i` of every
//! frame is the same material point (correspondences by index).
//!
//! The field is a sum of Gaussian bumps, `d(p, t) = sum_k exp(-|p - c_k|^2 / (2 w^2)) s_k(t)
//! a_k`, with random centres `c_k` in the unit cube, random directions `a_k` of length
//! `amplitude` and smooth profiles `s_k(t) = sin(pi f_k t + phi_k) - sin(phi_k)`, zero at
//! `t = 0` so the first frame is the undeformed mesh. Sequences are aligned and scaled already
//! (no sensor): `points` are NOCS - 0.5 (the world frame), `nocs` the deformed NOCS.

use motionkit_base::{Error, Result, Rng};
use serde::{Deserialize, Serialize};

use super::render::RenderConfig;
use super::sequence::ObjectSequence;
use crate::mesh::TriangleMesh;

/// The deformation fields drawn for each sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeformConfig {
    /// Gaussian bumps per field.
    pub kernels: usize,
    /// Their width `w` in NOCS units.
    pub width: f64,
    /// The length of each bump's displacement at its peak.
    pub amplitude: f64,
}

impl Default for DeformConfig {
    fn default() -> Self {
        DeformConfig { kernels: 6, width: 0.2, amplitude: 0.1 }
    }
}

impl DeformConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if self.kernels == 0 || !positive(self.width) || !self.amplitude.is_finite() {
            return Err("deform: kernels >= 1, a positive width and a finite amplitude".into());
        }
        Ok(())
    }
}

/// One sequence's deformation field.
#[derive(Clone, Debug, PartialEq)]
pub struct DeformationField {
    pub centres: Vec<[f64; 3]>,
    pub directions: Vec<[f64; 3]>,
    pub frequencies: Vec<f64>,
    pub phases: Vec<f64>,
    pub width: f64,
}

impl DeformationField {
    pub fn random(config: &DeformConfig, rng: &mut Rng) -> DeformationField {
        let k = config.kernels;
        let mut field = DeformationField {
            centres: Vec::with_capacity(k),
            directions: Vec::with_capacity(k),
            frequencies: Vec::with_capacity(k),
            phases: Vec::with_capacity(k),
            width: config.width,
        };
        for _ in 0..k {
            field.centres.push(std::array::from_fn(|_| rng.uniform(0.0, 1.0)));
            let d: [f64; 3] = std::array::from_fn(|_| rng.normal());
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
            field.directions.push(d.map(|x| config.amplitude * x / norm));
            field.frequencies.push(rng.uniform(0.5, 1.5));
            field.phases.push(rng.uniform(0.0, std::f64::consts::TAU));
        }
        field
    }

    /// The displacement of the NOCS point `p` at canonical time `t` (0..1).
    pub fn displacement(&self, p: [f64; 3], t: f64) -> [f64; 3] {
        let mut d = [0.0; 3];
        for k in 0..self.centres.len() {
            let c = self.centres[k];
            let r2 = (0..3).map(|i| (p[i] - c[i]).powi(2)).sum::<f64>();
            let bump = (-r2 / (2.0 * self.width * self.width)).exp();
            let phase = self.phases[k];
            let profile =
                (std::f64::consts::PI * self.frequencies[k] * t + phase).sin() - phase.sin();
            for (i, di) in d.iter_mut().enumerate() {
                *di += bump * profile * self.directions[k][i];
            }
        }
        d
    }
}

/// `count` points on the surface, area-weighted: (triangle, point) pairs.
pub fn sample_surface(mesh: &TriangleMesh, count: usize, rng: &mut Rng) -> Vec<(usize, [f64; 3])> {
    let vertex = |i: u32| mesh.vertices[i as usize].map(f64::from);
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in &mesh.triangles {
        let (a, b, c) = (vertex(t[0]), vertex(t[1]), vertex(t[2]));
        let u: [f64; 3] = std::array::from_fn(|i| b[i] - a[i]);
        let v: [f64; 3] = std::array::from_fn(|i| c[i] - a[i]);
        let cross =
            [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        total += 0.5 * (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2]).sqrt();
        cumulative.push(total);
    }
    (0..count)
        .map(|_| {
            let x = rng.uniform(0.0, total);
            let t = cumulative.partition_point(|&c| c < x).min(mesh.triangles.len() - 1);
            let tri = mesh.triangles[t];
            let (a, b, c) = (vertex(tri[0]), vertex(tri[1]), vertex(tri[2]));
            let (r1, r2) = (rng.uniform(0.0, 1.0).sqrt(), rng.uniform(0.0, 1.0));
            let p = std::array::from_fn(|i| {
                (1.0 - r1) * a[i] + r1 * (1.0 - r2) * b[i] + r1 * r2 * c[i]
            });
            (t, p)
        })
        .collect()
}

/// One deforming sequence of `mesh` (already in NOCS): `render.frames` frames of
/// `render.points_per_frame` corresponding points over `render.duration` seconds.
pub fn deform_sequence(
    mesh: &TriangleMesh,
    render: &RenderConfig,
    deform: &DeformConfig,
    object_id: &str,
    sequence: usize,
    rng: &mut Rng,
) -> Result<ObjectSequence> {
    deform.validate().map_err(|m| Error::invalid("deform config", m))?;
    if mesh.triangles.is_empty() {
        return Err(Error::invalid(format!("object '{object_id}'"), "the mesh has no faces"));
    }
    let (k, n) = (render.frames, render.points_per_frame);
    let field = DeformationField::random(deform, rng);
    let samples = sample_surface(mesh, n, rng);
    let mut seq = ObjectSequence::empty(object_id, sequence, k, n);
    seq.part_names = if mesh.groups.is_empty() { vec![String::new()] } else { mesh.groups.clone() };
    seq.part_names.truncate(255);
    let identity =
        [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let mut shift = identity;
    for row in shift.iter_mut().take(3) {
        row[3] = -0.5;
    }
    for f in 0..k {
        let t = f as f64 / (k - 1).max(1) as f64;
        for (slot, &(triangle, p)) in samples.iter().enumerate() {
            let d = field.displacement(p, t);
            let at = (f * n + slot) * 3;
            for c in 0..3 {
                let q = p[c] + d[c];
                seq.nocs[at + c] = q as f32;
                seq.points[at + c] = (q - 0.5) as f32;
            }
            let group = mesh.triangle_groups.get(triangle).copied().unwrap_or(0);
            seq.parts[f * n + slot] = group.min(254) as u8;
        }
        seq.unique_points[f] = n;
        seq.world_time[f] = render.duration * t;
        seq.canonical_time[f] = t;
        seq.camera_to_world[f] = identity;
        seq.nocs_to_points[f] = shift;
    }
    Ok(seq)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> TriangleMesh {
        TriangleMesh {
            vertices: vec![[0.0, 0.0, 0.5], [1.0, 0.0, 0.5], [1.0, 1.0, 0.5], [0.0, 1.0, 0.5]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            groups: vec![],
            triangle_groups: vec![],
        }
    }

    #[test]
    fn the_field_is_smooth_zero_at_the_start_and_points_keep_their_identity() {
        let config = DeformConfig::default();
        let render = RenderConfig { frames: 5, points_per_frame: 200, ..RenderConfig::default() };
        let mut rng = Rng::new(4);
        let seq = deform_sequence(&square(), &render, &config, "sq", 0, &mut rng).unwrap();
        // frame 0 is the undeformed square (z = 0.5); later frames move
        assert!((0..200).all(|i| (seq.nocs_of(0, i)[2] - 0.5).abs() < 1e-6));
        let moved = (0..200).map(|i| (seq.nocs_of(4, i)[2] - 0.5).abs()).fold(0.0, f32::max);
        assert!(moved > 1e-3 && moved < 6.0 * config.amplitude as f32, "{moved}");
        // correspondences: a point moves a little between neighbouring frames
        for i in 0..200 {
            let (a, b) = (seq.nocs_of(1, i), seq.nocs_of(2, i));
            let step = (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f32>().sqrt();
            assert!(step < 0.1, "point {i} jumps {step}");
        }
        // points are the world frame: NOCS - 0.5
        assert!((seq.point(3, 7)[0] - (seq.nocs_of(3, 7)[0] - 0.5)).abs() < 1e-6);
        // the same seed gives the same sequence
        let again =
            deform_sequence(&square(), &render, &config, "sq", 0, &mut Rng::new(4)).unwrap();
        assert_eq!(seq, again);
        let field = DeformationField::random(&config, &mut Rng::new(1));
        let (p, q) = ([0.3, 0.4, 0.5], [0.3001, 0.4, 0.5]);
        let (dp, dq) = (field.displacement(p, 0.6), field.displacement(q, 0.6));
        assert!((0..3).all(|c| (dp[c] - dq[c]).abs() < 1e-3), "smooth in space");
    }

    #[test]
    fn surface_samples_are_area_weighted() {
        // a 1 x 1 and a 1 x 3 rectangle (two triangles each): a quarter of the points on the first
        let mesh = TriangleMesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
                [2.0, 0.0, 0.0],
                [3.0, 0.0, 0.0],
                [3.0, 3.0, 0.0],
                [2.0, 3.0, 0.0],
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]],
            groups: vec![],
            triangle_groups: vec![],
        };
        let samples = sample_surface(&mesh, 4000, &mut Rng::new(2));
        let first = samples.iter().filter(|(t, _)| *t < 2).count() as f64 / 4000.0;
        assert!((first - 0.25).abs() < 0.03, "{first}");
        assert!(samples.iter().all(|(t, p)| if *t < 2 { p[0] <= 1.0 } else { p[0] >= 2.0 }));
    }
}
