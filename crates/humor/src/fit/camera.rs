//! Cameras and 2D observations: a pinhole camera from TOML (intrinsics plus one extrinsic or
//! one per frame, so a moving camera works), and OpenPose JSON directories (BODY_25 or
//! COCO-18) mapped onto the body model's 23 keypoints.
//!
//! Camera TOML (OpenCV convention: x right, y down, z forward; extrinsics map the fit's world,
//! Z up with the floor at z = 0, into the camera):
//! ```toml
//! [intrinsics]
//! fx = 1060.0
//! fy = 1060.0
//! cx = 960.0
//! cy = 540.0
//! [extrinsics]            # or one [[frames]] table per frame with the same two keys
//! rotation = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
//! translation = [0, 1.2, 4.0]
//! ```

use std::path::Path;

use motionkit_geometry::rot3::{self, Mat3, V3};
use serde::Deserialize;

use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extrinsic {
    /// World -> camera rotation (rows).
    pub rotation: Mat3,
    pub translation: V3,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    intrinsics: Intrinsics,
    extrinsics: Option<Extrinsic>,
    frames: Option<Vec<Extrinsic>>,
}

/// A camera over a sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    /// One per frame (`moving`), or a single one for every frame.
    pub extrinsics: Vec<Extrinsic>,
    pub moving: bool,
}

impl Camera {
    pub fn read(path: &Path) -> Result<Camera> {
        let at = path.display().to_string();
        let raw: CameraFile = toml::from_str(&motionkit_base::fs::read_text(path)?)
            .map_err(|e| Error::invalid(&at, format!("not a camera file: {e}")))?;
        let moving = raw.frames.is_some();
        let extrinsics = match (raw.extrinsics, raw.frames) {
            (Some(e), None) => vec![e],
            (None, Some(f)) if !f.is_empty() => f,
            (Some(_), Some(_)) => {
                return Err(Error::invalid(&at, "give [extrinsics] or [[frames]], not both"));
            }
            _ => {
                return Err(Error::invalid(
                    &at,
                    "missing [extrinsics] (or one [[frames]] per frame): the camera pose in the Z-up world",
                ));
            }
        };
        let i = raw.intrinsics;
        if ![i.fx, i.fy].iter().all(|f| *f > 0.0 && f.is_finite()) {
            return Err(Error::invalid(&at, "field 'intrinsics': fx and fy must be positive"));
        }
        for (k, e) in extrinsics.iter().enumerate() {
            let r = &e.rotation;
            let rrt = rot3::mul(r, &rot3::transpose(r));
            if rot3::max_abs_diff(&rrt, &rot3::IDENTITY) > 1e-3 {
                return Err(Error::invalid(
                    &at,
                    format!("extrinsic {k}: 'rotation' is not a rotation matrix"),
                ));
            }
        }
        Ok(Camera { intrinsics: i, extrinsics, moving })
    }

    /// The extrinsic of frame `t`.
    pub fn at(&self, t: usize) -> &Extrinsic {
        &self.extrinsics[if self.moving { t } else { 0 }]
    }

    /// Check that the camera covers `frames` frames.
    pub fn check_frames(&self, frames: usize, at: &str) -> Result<()> {
        if self.moving && self.extrinsics.len() != frames {
            return Err(Error::invalid(
                at,
                format!(
                    "{} per-frame extrinsics for {frames} frames of observations",
                    self.extrinsics.len()
                ),
            ));
        }
        Ok(())
    }

    /// Pixel coordinates of a world point at frame `t` (None behind the camera).
    pub fn project(&self, t: usize, p: V3) -> Option<[f64; 2]> {
        let e = self.at(t);
        let c = rot3::add(rot3::apply(&e.rotation, p), e.translation);
        (c[2] > 1e-6).then(|| {
            let i = &self.intrinsics;
            [i.fx * c[0] / c[2] + i.cx, i.fy * c[1] / c[2] + i.cy]
        })
    }

    /// The world point at depth `depth` (along the optical axis) under pixel `uv` at frame `t`.
    pub fn back_project(&self, t: usize, uv: [f64; 2], depth: f64) -> V3 {
        let i = &self.intrinsics;
        let c = [(uv[0] - i.cx) / i.fx * depth, (uv[1] - i.cy) / i.fy * depth, depth];
        let e = self.at(t);
        rot3::apply(&rot3::transpose(&e.rotation), rot3::sub(c, e.translation))
    }
}

/// 2D keypoints per frame on the body model's 23 keypoints: pixels and confidences.
#[derive(Clone, Debug, PartialEq)]
pub struct Keypoints2d {
    pub fps: f64,
    /// `[T][23]`.
    pub points: Vec<Vec<[f64; 2]>>,
    pub confidence: Vec<Vec<f64>>,
    /// Frames with no person detected (all confidences 0).
    pub empty_frames: usize,
}

impl Keypoints2d {
    pub fn frames(&self) -> usize {
        self.points.len()
    }
}

/// Our 23 keypoints from OpenPose's BODY_25 indices (COCO order, then big toe, small toe,
/// heel for the left and the right foot).
const FROM_BODY25: [Option<usize>; 23] = [
    Some(0),
    Some(16),
    Some(15),
    Some(18),
    Some(17),
    Some(5),
    Some(2),
    Some(6),
    Some(3),
    Some(7),
    Some(4),
    Some(12),
    Some(9),
    Some(13),
    Some(10),
    Some(14),
    Some(11),
    Some(19),
    Some(22),
    Some(20),
    Some(23),
    Some(21),
    Some(24),
];

/// The same from COCO-18 (no feet).
const FROM_COCO18: [Option<usize>; 23] = [
    Some(0),
    Some(15),
    Some(14),
    Some(17),
    Some(16),
    Some(5),
    Some(2),
    Some(6),
    Some(3),
    Some(7),
    Some(4),
    Some(11),
    Some(8),
    Some(12),
    Some(9),
    Some(13),
    Some(10),
    None,
    None,
    None,
    None,
    None,
    None,
];

#[derive(Deserialize)]
struct OpenPoseFrame {
    people: Vec<OpenPosePerson>,
}

#[derive(Deserialize)]
struct OpenPosePerson {
    pose_keypoints_2d: Vec<f64>,
}

/// Read an OpenPose output directory (`*_keypoints.json`, one per frame, in name order); per
/// frame the person with the highest total confidence is taken.
pub fn read_openpose(dir: &Path, fps: f64) -> Result<Keypoints2d> {
    let at = dir.display().to_string();
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, "read", e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::invalid(&at, "no OpenPose JSON files (*_keypoints.json)"));
    }
    let mut out = Keypoints2d { fps, points: vec![], confidence: vec![], empty_frames: 0 };
    let mut layout: Option<&[Option<usize>; 23]> = None;
    for f in &files {
        let name = f.display().to_string();
        let frame: OpenPoseFrame = serde_json::from_str(&motionkit_base::fs::read_text(f)?)
            .map_err(|e| Error::invalid(&name, format!("not an OpenPose frame: {e}")))?;
        let best = frame.people.iter().max_by(|a, b| {
            let score =
                |p: &OpenPosePerson| p.pose_keypoints_2d.iter().skip(2).step_by(3).sum::<f64>();
            score(a).total_cmp(&score(b))
        });
        let Some(person) = best else {
            out.empty_frames += 1;
            out.points.push(vec![[0.0; 2]; 23]);
            out.confidence.push(vec![0.0; 23]);
            continue;
        };
        let v = &person.pose_keypoints_2d;
        let map = match v.len() {
            75 => &FROM_BODY25,
            54 => &FROM_COCO18,
            n => {
                return Err(Error::invalid(
                    &name,
                    format!(
                        "field 'pose_keypoints_2d': {n} numbers, expected 75 (BODY_25) or 54 (COCO-18)"
                    ),
                ));
            }
        };
        if layout.is_some_and(|l| !std::ptr::eq(l, map)) {
            return Err(Error::invalid(&name, "mixes BODY_25 and COCO-18 frames"));
        }
        layout = Some(map);
        let mut p = Vec::with_capacity(23);
        let mut c = Vec::with_capacity(23);
        for src in map {
            match src {
                Some(k)
                    if v[3 * k + 2].is_finite()
                        && v[3 * k].is_finite()
                        && v[3 * k + 1].is_finite() =>
                {
                    p.push([v[3 * k], v[3 * k + 1]]);
                    c.push(v[3 * k + 2].clamp(0.0, 1.0));
                }
                _ => {
                    p.push([0.0; 2]);
                    c.push(0.0);
                }
            }
        }
        out.points.push(p);
        out.confidence.push(c);
    }
    if out.confidence.iter().flatten().all(|c| *c == 0.0) {
        return Err(Error::invalid(&at, "no keypoint is detected in any frame"));
    }
    Ok(out)
}

/// Bones of the 23 keypoints drawn in image-plane pictures (COCO's skeleton plus the feet).
const SKELETON: [(usize, usize); 22] = [
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),
    (5, 6),
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),
    (5, 11),
    (6, 12),
    (11, 12),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
    (15, 17),
    (15, 19),
    (15, 21),
    (16, 18),
    (16, 20),
    (16, 22),
];

/// An animated GIF over the image plane: the fitted keypoints projected through the camera
/// (blue skeleton) and the detections (green, opacity by confidence), 480 px wide.
pub fn write_image_plane_gif(
    path: &Path,
    detections: &Keypoints2d,
    camera: &Camera,
    fitted: &[Vec<V3>],
) -> Result<()> {
    use motionkit_viz::{Canvas, Rgb, View};
    let (w, h) = (2.0 * camera.intrinsics.cx, 2.0 * camera.intrinsics.cy);
    let width = 480usize;
    let height = ((width as f64) * h / w.max(1.0)).round().max(1.0) as usize;
    // image pixel (u, v) -> canvas world (u, h - v): the canvas's y points up
    let at = |uv: [f64; 2]| [uv[0], h - uv[1]];
    let frames: Vec<Canvas> = (0..detections.frames())
        .map(|f| {
            let mut c =
                Canvas::new(View::new([0.0, 0.0], [w, h], width, height), Rgb(250, 250, 248));
            let projected: Vec<Option<[f64; 2]>> =
                fitted[f].iter().map(|p| camera.project(f, *p)).collect();
            for &(a, b) in &SKELETON {
                if let (Some(p), Some(q)) = (projected[a], projected[b]) {
                    c.polyline(&[at(p), at(q)], Rgb(60, 90, 200), 2.0, 0.9);
                }
            }
            for (p, conf) in detections.points[f].iter().zip(&detections.confidence[f]) {
                if *conf > 0.0 {
                    c.circle(at(*p), 0.0, 3.0, Rgb(20, 150, 60), conf.clamp(0.2, 1.0));
                }
            }
            c.text(6, 6, &format!("frame {f}"), Rgb(40, 40, 40), 1);
            c
        })
        .collect();
    motionkit_viz::save_gif(path, &frames, (100.0 / detections.fps).round() as u16)
}

/// BODY_25 rows of OpenPose JSON for 23 keypoints (neck and mid-hip from the shoulders and
/// hips; unobserved points written as 0, 0, 0 as OpenPose does).
pub fn to_body25(points: &[[f64; 2]], confidence: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; 75];
    for (ours, theirs) in FROM_BODY25.iter().enumerate() {
        if let Some(k) = theirs
            && confidence[ours] > 0.0
        {
            out[3 * k..3 * k + 3].copy_from_slice(&[
                points[ours][0],
                points[ours][1],
                confidence[ours],
            ]);
        }
    }
    for (slot, (a, b)) in [(1usize, (5usize, 6usize)), (8, (11, 12))] {
        if confidence[a] > 0.0 && confidence[b] > 0.0 {
            out[3 * slot] = (points[a][0] + points[b][0]) / 2.0;
            out[3 * slot + 1] = (points[a][1] + points[b][1]) / 2.0;
            out[3 * slot + 2] = confidence[a].min(confidence[b]);
        }
    }
    out
}

/// Camera TOML text of a camera (`[extrinsics]`, or one `[[frames]]` table per frame when moving).
pub fn camera_toml(camera: &Camera) -> String {
    let i = &camera.intrinsics;
    let row = |r: &[f64; 3]| format!("[{}, {}, {}]", r[0], r[1], r[2]);
    let mut out =
        format!("[intrinsics]\nfx = {}\nfy = {}\ncx = {}\ncy = {}\n", i.fx, i.fy, i.cx, i.cy);
    let header = if camera.moving { "[[frames]]" } else { "[extrinsics]" };
    for e in &camera.extrinsics {
        out += &format!(
            "\n{header}\nrotation = [{}, {}, {}]\ntranslation = {}\n",
            row(&e.rotation[0]),
            row(&e.rotation[1]),
            row(&e.rotation[2]),
            row(&e.translation)
        );
    }
    out
}
