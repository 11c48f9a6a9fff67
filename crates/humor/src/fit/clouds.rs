//! Point-cloud observations: one PLY per frame (ascii or binary), subsampled, and depth clouds
//! of a posed body rendered through a camera by a software z-buffer (the RGB-D synthesis of
//! `humor synth` and `humor eval-fit`).

use std::path::Path;

use motionkit_body::io::Motion;
use motionkit_body::{BodyModel, BodyTensors, VertexSubset};
use motionkit_core::backend::{Device, to_vec_f64};
use motionkit_core::rng::Rng;
use motionkit_geometry::depth::{Pinhole, render_depth};
use motionkit_geometry::rot3::{self, V3};

use super::camera::Camera;
use crate::{Error, Result};

/// Point clouds over a sequence, one per frame (metres, the fit's world).
#[derive(Clone, Debug, PartialEq)]
pub struct PointClouds {
    pub fps: f64,
    pub frames: Vec<Vec<V3>>,
}

/// Keep at most `max` points of `points`, chosen uniformly without replacement by `rng`
/// (the order of those kept is preserved).
pub fn subsample(points: Vec<V3>, max: usize, rng: &mut Rng) -> Vec<V3> {
    if points.len() <= max {
        return points;
    }
    let mut index: Vec<usize> = (0..points.len()).collect();
    rng.shuffle(&mut index);
    let mut keep = index[..max].to_vec();
    keep.sort_unstable();
    keep.into_iter().map(|i| points[i]).collect()
}

impl PointClouds {
    /// The `.ply` files of `dir` in name order, one frame each, at `fps`; each subsampled to
    /// at most `max_points` (seeded by `seed` and the file name); non-finite points dropped.
    pub fn read_dir(dir: &Path, fps: f64, max_points: usize, seed: u64) -> Result<PointClouds> {
        let at = dir.display().to_string();
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| Error::io(dir, "read", e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("ply")))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(Error::invalid(at, "no .ply files (expected one point cloud per frame)"));
        }
        let mut frames = Vec::with_capacity(files.len());
        for f in &files {
            let mesh = motionkit_data::mesh::read_ply(f)?;
            let points: Vec<V3> = mesh
                .vertices
                .iter()
                .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
                .filter(|p| p.iter().all(|c| c.is_finite()))
                .collect();
            if points.is_empty() {
                return Err(Error::invalid(f.display(), "no points (every frame needs some)"));
            }
            let name = f.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            frames.push(subsample(points, max_points, &mut Rng::for_item(seed, &name)));
        }
        Ok(PointClouds { fps, frames })
    }

    pub fn frames(&self) -> usize {
        self.frames.len()
    }

    /// The first `n` frames.
    pub fn truncated(&self, n: usize) -> PointClouds {
        PointClouds { fps: self.fps, frames: self.frames.iter().take(n).cloned().collect() }
    }

    /// Every frame padded to the largest (repeating its first point), with which are real.
    pub fn padded(&self) -> (Vec<Vec<V3>>, Vec<Vec<bool>>) {
        let n = self.frames.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let mut points = Vec::with_capacity(self.frames.len());
        let mut valid = Vec::with_capacity(self.frames.len());
        for f in &self.frames {
            let fill = f.first().copied().unwrap_or([0.0; 3]);
            let mut p = f.clone();
            p.resize(n, fill);
            points.push(p);
            valid.push((0..n).map(|k| k < f.len()).collect());
        }
        (points, valid)
    }

    /// Initial pelvis (each frame's centroid) and heading (0: facing -Y) without 2D keypoints.
    pub fn initial_root(&self) -> (Vec<V3>, Vec<V3>) {
        let trans = self
            .frames
            .iter()
            .map(|f| {
                let s = f.iter().fold([0.0; 3], |a, p| rot3::add(a, *p));
                rot3::scale(s, 1.0 / f.len().max(1) as f64)
            })
            .collect();
        (trans, vec![[0.0; 3]; self.frames.len()])
    }

    /// Mean distance of every observed point to its nearest point of `vertices` (per frame).
    pub fn mean_distance(&self, vertices: &[Vec<V3>]) -> f64 {
        let (mut sum, mut n) = (0.0, 0.0);
        for (points, v) in self.frames.iter().zip(vertices) {
            let tree = motionkit_geometry::kdtree::KdTree::new(v);
            for p in points {
                sum += tree.nearest(*p).map_or(f64::INFINITY, |(_, d2)| d2.sqrt());
                n += 1.0;
            }
        }
        sum / f64::max(n, 1.0)
    }
}

/// The vertices `indices` of a motion's posed body, per frame.
pub fn subset_vertices_of(
    motion: &Motion,
    model: &BodyModel,
    indices: &[usize],
    device: &Device,
) -> Vec<Vec<V3>> {
    let body = BodyTensors::new(model, device);
    let subset = VertexSubset::new(model, indices, device);
    let t = motion.frames();
    let b = motion.betas_tensor(t, device);
    let k = body.kinematics(b.clone(), &motion.pose(0..t, device));
    let v = to_vec_f64(body.subset_vertices(&subset, b, &k));
    v.chunks_exact(indices.len() * 3)
        .map(|f| f.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
        .collect()
}

/// A depth sensor beside a colour camera: its image size (the camera's intrinsics scaled to
/// it), its noise and how many points a frame keeps.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthSensor {
    pub width: usize,
    pub height: usize,
    /// Standard deviation of the depth noise at 1 m (m); it grows with the square of the
    /// depth, as a structured-light or time-of-flight sensor's does.
    pub noise_at_1m: f64,
    pub max_points: usize,
}

impl DepthSensor {
    /// A Kinect-like sensor: 320 x 180 pixels, depth noise 4 mm at 1 m growing with the
    /// square of the depth up to 2 cm, 512 points per frame.
    pub const KINECT_LIKE: DepthSensor =
        DepthSensor { width: 320, height: 180, noise_at_1m: 0.004, max_points: 512 };

    fn pinhole(&self, camera: &Camera) -> Pinhole {
        let i = &camera.intrinsics;
        let s = self.width as f64 / (2.0 * i.cx).max(1.0);
        Pinhole {
            fx: i.fx * s,
            fy: i.fy * s,
            cx: i.cx * s,
            cy: i.cy * s,
            width: self.width,
            height: self.height,
        }
    }

    fn noise(&self, depth: f64) -> f64 {
        (self.noise_at_1m * depth * depth).min(0.02)
    }
}

/// Depth point clouds (world frame) of a posed body seen by `camera`'s depth twin `sensor`,
/// one per frame: rendered by a z-buffer, back-projected, noised along each ray, subsampled;
/// every draw from `seed` and `id` with the frame number.
pub fn render_body_clouds(
    motion: &Motion,
    model: &BodyModel,
    camera: &Camera,
    sensor: &DepthSensor,
    (seed, id): (u64, &str),
    device: &Device,
) -> Result<PointClouds> {
    let body = BodyTensors::new(model, device);
    let vertices = motionkit_body::io::posed_vertices(model, &body, motion, device)?;
    let triangles: Vec<[u32; 3]> =
        model.faces.chunks_exact(3).map(|f| [f[0], f[1], f[2]]).collect();
    let pinhole = sensor.pinhole(camera);
    let mut frames = Vec::with_capacity(vertices.len());
    for (f, v) in vertices.iter().enumerate() {
        let e = camera.at(f);
        let in_camera: Vec<V3> = v
            .chunks_exact(3)
            .map(|p| {
                let p = [p[0] as f64, p[1] as f64, p[2] as f64];
                rot3::add(rot3::apply(&e.rotation, p), e.translation)
            })
            .collect();
        let image = render_depth(&in_camera, &triangles, &pinhole);
        let mut rng = Rng::for_item(seed, &format!("depth:{id}:{f}"));
        let points = subsample(image.back_project(&pinhole), sensor.max_points, &mut rng);
        let back = rot3::transpose(&e.rotation);
        frames.push(
            points
                .into_iter()
                .map(|c| {
                    let noisy = rot3::scale(c, 1.0 + sensor.noise(c[2]) * rng.normal() / c[2]);
                    rot3::apply(&back, rot3::sub(noisy, e.translation))
                })
                .collect(),
        );
    }
    Ok(PointClouds { fps: motion.fps, frames })
}
