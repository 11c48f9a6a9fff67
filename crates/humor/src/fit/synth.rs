//! Synthetic RGB and RGB-D observations of a motion (there is no i3DB or PROX here): a
//! virtual camera (static or moving), 2D keypoint detections with noise, confidences and
//! dropped low-confidence points, an occluder hiding the legs for part of the window, a depth
//! cloud from the same camera, and a floor known only roughly, as a PlaneRCNN estimate is.
//! Every draw comes from the seed and the window's id.

use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_core::backend::Device;
use motionkit_core::rng::Rng;
use motionkit_geometry::rot3::{self, V3};
use serde::{Deserialize, Serialize};

use super::Floor;
use super::camera::{Camera, Extrinsic, Intrinsics, Keypoints2d};
use super::clouds::{DepthSensor, PointClouds, render_body_clouds};
use crate::Result;

/// How the synthetic observations are made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// Detection noise of a keypoint of confidence 1 (px); a keypoint of confidence `c` gets
    /// `pixel_noise / c`.
    pub pixel_noise: f64,
    /// Confidences are uniform in `[min_confidence, 1]`.
    pub min_confidence: f64,
    /// Detections below this confidence are dropped (confidence 0), as OpenPose's are.
    pub drop_below: f64,
    /// Fraction of the frames (one run, seeded) during which an occluder hides everything
    /// below `occluder_height`.
    pub occluded_fraction: f64,
    pub occluder_height: f64,
    /// Standard deviations of the error of the floor the fit is given: tilt (degrees) and
    /// height (m).
    pub floor_tilt_deg: f64,
    pub floor_height: f64,
    /// Camera distance range from the person (m) and height range (m).
    pub distance: [f64; 2],
    pub camera_height: [f64; 2],
    /// A moving camera orbits this far (degrees) over the window, tracking the person.
    pub orbit_deg: f64,
}

impl Default for SynthConfig {
    fn default() -> SynthConfig {
        SynthConfig {
            pixel_noise: 3.0,
            min_confidence: 0.3,
            drop_below: 0.4,
            occluded_fraction: 0.5,
            occluder_height: 0.65,
            floor_tilt_deg: 2.0,
            floor_height: 0.05,
            distance: [3.5, 4.5],
            camera_height: [1.0, 1.6],
            orbit_deg: 30.0,
        }
    }
}

/// The 1280 x 720 colour camera's intrinsics.
pub const INTRINSICS: Intrinsics = Intrinsics { fx: 1000.0, fy: 1000.0, cx: 640.0, cy: 360.0 };

/// One window's synthetic observations.
#[derive(Clone, Debug)]
pub struct Synthetic {
    /// The camera in the rough world the fit is given.
    pub camera: Camera,
    /// The same camera in the true world.
    pub true_camera: Camera,
    /// The frames the occluder covers.
    pub occluded_frames: std::ops::Range<usize>,
    pub keypoints: Keypoints2d,
    /// `[T][22]`: SMPL-22 joints hidden by the occluder (the Occ column).
    pub occluded: Vec<Vec<bool>>,
    /// The rough world: the true world (floor z = 0) maps into it by this floor, so the
    /// ideal floor estimate is this one.
    pub rough_floor: Floor,
}

/// A camera at `eye` looking at `target` (OpenCV axes, world Z up), as an extrinsic.
pub fn look_at(eye: V3, target: V3) -> Extrinsic {
    let unit = |v: V3| rot3::scale(v, 1.0 / rot3::norm(v).max(1e-12));
    let z = unit(rot3::sub(target, eye));
    let x = unit(rot3::cross(z, [0.0, 0.0, 1.0]));
    let y = rot3::cross(z, x);
    let rotation = [x, y, z];
    Extrinsic { rotation, translation: rot3::scale(rot3::apply(&rotation, eye), -1.0) }
}

/// The true-world camera of a window: static, or orbiting `orbit_deg` while tracking the
/// pelvis.
fn true_camera(motion: &Motion, moving: bool, cfg: &SynthConfig, rng: &mut Rng) -> Camera {
    let t = motion.frames();
    let centre = rot3::scale(
        motion.translation.iter().fold([0.0; 3], |a, p| rot3::add(a, *p)),
        1.0 / t as f64,
    );
    let distance = rng.uniform(cfg.distance[0], cfg.distance[1]);
    let height = rng.uniform(cfg.camera_height[0], cfg.camera_height[1]);
    let azimuth = rng.uniform(0.0, std::f64::consts::TAU);
    let orbit = cfg.orbit_deg.to_radians();
    let at = |f: usize| {
        let s = if moving { f as f64 / (t - 1).max(1) as f64 } else { 0.0 };
        let a = azimuth + orbit * s;
        let target = if moving { motion.translation[f] } else { centre };
        let eye = [target[0] + distance * a.cos(), target[1] + distance * a.sin(), height];
        look_at(eye, [target[0], target[1], 0.9])
    };
    let extrinsics = if moving { (0..t).map(at).collect() } else { vec![at(0)] };
    Camera { intrinsics: INTRINSICS, extrinsics, moving }
}

/// The camera as the fit sees it: in the rough world, `p_rough = floor.to_world(p_true)`.
pub fn camera_in_rough_world(camera: &Camera, floor: &Floor) -> Camera {
    let r = floor.rotation();
    let o = [0.0, 0.0, floor.height];
    let extrinsics = camera
        .extrinsics
        .iter()
        .map(|e| {
            // camera = E (R^T (p' - o)) + t
            let rotation = rot3::mul(&e.rotation, &rot3::transpose(&r));
            let translation = rot3::sub(e.translation, rot3::apply(&rotation, o));
            Extrinsic { rotation, translation }
        })
        .collect();
    Camera { extrinsics, ..camera.clone() }
}

/// Synthesize a window's 2D observations (and the data to score them), `id` naming it.
pub fn synthesize(
    motion: &Motion,
    keypoints: &[Vec<V3>],
    joints: &[Vec<V3>],
    moving: bool,
    cfg: &SynthConfig,
    (seed, id): (u64, &str),
) -> Synthetic {
    let t = motion.frames();
    let mut rng = Rng::for_item(seed, &format!("synth2d:{id}"));
    let camera = true_camera(motion, moving, cfg, &mut rng);
    let run = ((t as f64) * cfg.occluded_fraction).round() as usize;
    let start = rng.int(0, (t - run.min(t)) as i64) as usize;
    let hidden = |f: usize, p: V3| f >= start && f < start + run && p[2] < cfg.occluder_height;
    let (w, h) = (2.0 * INTRINSICS.cx, 2.0 * INTRINSICS.cy);
    let mut points = Vec::with_capacity(t);
    let mut confidence = Vec::with_capacity(t);
    for (f, frame) in keypoints.iter().enumerate() {
        let mut uv = Vec::with_capacity(frame.len());
        let mut conf = Vec::with_capacity(frame.len());
        for p in frame {
            let c = rng.uniform(cfg.min_confidence, 1.0);
            let (nu, nv) = (rng.normal(), rng.normal());
            match camera.project(f, *p) {
                Some(q) if !hidden(f, *p) && c >= cfg.drop_below => {
                    let q = [q[0] + cfg.pixel_noise / c * nu, q[1] + cfg.pixel_noise / c * nv];
                    let inside = q[0] >= 0.0 && q[0] < w && q[1] >= 0.0 && q[1] < h;
                    uv.push(q);
                    conf.push(if inside { c } else { 0.0 });
                }
                _ => {
                    uv.push([0.0, 0.0]);
                    conf.push(0.0);
                }
            }
        }
        points.push(uv);
        confidence.push(conf);
    }
    let empty_frames = confidence.iter().filter(|c| c.iter().all(|v| *v == 0.0)).count();
    let occluded =
        joints.iter().enumerate().map(|(f, j)| j.iter().map(|p| hidden(f, *p)).collect()).collect();
    let rough_floor = Floor {
        tilt: [
            cfg.floor_tilt_deg.to_radians() * rng.normal(),
            cfg.floor_tilt_deg.to_radians() * rng.normal(),
        ],
        height: cfg.floor_height * rng.normal(),
    };
    Synthetic {
        camera: camera_in_rough_world(&camera, &rough_floor),
        true_camera: camera,
        occluded_frames: start..start + run,
        keypoints: Keypoints2d { fps: motion.fps, points, confidence, empty_frames },
        occluded,
        rough_floor,
    }
}

/// The depth clouds of a window (in the rough world), rendered from the true camera; the
/// occluder hides the same frames' points below its height.
pub fn depth_clouds(
    motion: &Motion,
    model: &BodyModel,
    synthetic: &Synthetic,
    sensor: &DepthSensor,
    cfg: &SynthConfig,
    (seed, id): (u64, &str),
    device: &Device,
) -> Result<PointClouds> {
    let mut clouds =
        render_body_clouds(motion, model, &synthetic.true_camera, sensor, (seed, id), device)?;
    for (f, frame) in clouds.frames.iter_mut().enumerate() {
        if synthetic.occluded_frames.contains(&f) {
            frame.retain(|p| p[2] >= cfg.occluder_height);
        }
        for p in frame.iter_mut() {
            *p = synthetic.rough_floor.to_world(*p);
        }
    }
    Ok(clouds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rough_world_camera_sees_moved_points_where_the_true_one_sees_them() {
        let camera = Camera {
            intrinsics: INTRINSICS,
            extrinsics: vec![look_at([0.0, -4.0, 1.3], [0.2, 0.0, 0.9])],
            moving: false,
        };
        // looking at the target puts it on the optical axis
        let c = camera.project(0, [0.2, 0.0, 0.9]).unwrap();
        assert!((c[0] - INTRINSICS.cx).abs() < 1e-9 && (c[1] - INTRINSICS.cy).abs() < 1e-9);
        // world up is image up
        assert!(camera.project(0, [0.2, 0.0, 1.5]).unwrap()[1] < c[1]);
        let floor = Floor { tilt: [0.04, -0.03], height: 0.07 };
        let rough = camera_in_rough_world(&camera, &floor);
        for p in [[0.0, 0.0, 0.0], [0.3, 0.2, 1.7], [-0.5, 0.4, 0.9]] {
            let a = camera.project(0, p).unwrap();
            let b = rough.project(0, floor.to_world(p)).unwrap();
            assert!((a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9);
            let back = floor.to_floor(floor.to_world(p));
            assert!((0..3).all(|k| (back[k] - p[k]).abs() < 1e-12));
        }
    }
}
