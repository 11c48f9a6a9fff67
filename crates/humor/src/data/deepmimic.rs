//! DeepMimic clips (`humanoid3d_*.txt`, `walker/*.txt` in the pybullet wheel): reading, the
//! humanoid's forward kinematics, resampling, looping, and retargeting onto the cmu_mb rig.
//!
//! Format: JSON `{"Loop": "wrap"|"none", "Frames": [[44 floats], ...]}`; a frame is its
//! duration, the root position (world, Y up, metres), then local joint rotations: quaternions
//! `w, x, y, z` (root, chest, neck, hips, ankles, shoulders) and single angles about local +Z
//! (knees, elbows). Identity faces +X with the limbs hanging down, right = +Z.

use std::path::Path;

use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_geometry::rot3::{self, Mat3, V3};
use serde::Deserialize;

use super::retarget::{Aim, BoneSource, LimbTargets, Retargeting, SourceFrame};
use crate::{Error, Result};

/// The humanoid's links: name, parent, offset from the parent (URDF origins x 0.25, metres),
/// first column in a frame, and whether it is a 1-DoF (about +Z) joint.
pub const LINKS: [(&str, Option<usize>, V3, usize, bool); 13] = [
    ("root", None, [0.0, 0.0, 0.0], 4, false),
    ("chest", Some(0), [0.0, 0.236151, 0.0], 8, false),
    ("neck", Some(1), [0.0, 0.223894, 0.0], 12, false),
    ("right_hip", Some(0), [0.0, 0.0, 0.084887], 16, false),
    ("right_knee", Some(3), [0.0, -0.421546, 0.0], 20, true),
    ("right_ankle", Some(4), [0.0, -0.40987, 0.0], 21, false),
    ("right_shoulder", Some(1), [-0.02405, 0.2435, 0.18311], 25, false),
    ("right_elbow", Some(6), [0.0, -0.274788, 0.0], 29, true),
    ("left_hip", Some(0), [0.0, 0.0, -0.084887], 30, false),
    ("left_knee", Some(8), [0.0, -0.421546, 0.0], 34, true),
    ("left_ankle", Some(9), [0.0, -0.40987, 0.0], 35, false),
    ("left_shoulder", Some(1), [-0.02405, 0.2435, -0.18311], 39, false),
    ("left_elbow", Some(11), [0.0, -0.274788, 0.0], 43, true),
];
/// Wrist offset from the elbow, and the toe tip in the ankle frame (from the foot box).
pub const WRIST: V3 = [0.0, -0.258947, 0.0];
pub const TOE_TIP: V3 = [0.1335, -0.05, 0.0];
/// Height of the root above the floor at rest: hip to ankle plus ankle to sole.
pub const REST_ROOT_HEIGHT: f64 = 0.421546 + 0.40987 + 0.05;

fn link(name: &str) -> usize {
    LINKS.iter().position(|l| l.0 == name).expect("DeepMimic link")
}

/// A DeepMimic clip: per frame the root position and every link's local rotation.
#[derive(Clone, Debug)]
pub struct DeepMimicClip {
    pub name: String,
    pub looping: bool,
    /// Start time of each frame (s).
    pub times: Vec<f64>,
    pub root: Vec<V3>,
    /// `[T][13]` local rotations.
    pub local: Vec<Vec<Mat3>>,
}

#[derive(Deserialize)]
struct Raw {
    #[serde(rename = "Loop", default)]
    looping: Option<String>,
    #[serde(rename = "Frames")]
    frames: Vec<Vec<f64>>,
}

impl DeepMimicClip {
    pub fn read(path: &Path) -> Result<DeepMimicClip> {
        let at = path.display().to_string();
        let raw: Raw =
            serde_json::from_str(&motionkit_base::fs::read_text(path)?).map_err(|e| {
                Error::invalid(&at, format!("not a DeepMimic clip (JSON with 'Frames'): {e}"))
            })?;
        if raw.frames.len() < 2 {
            return Err(Error::invalid(
                &at,
                format!("field 'Frames': {} frames, expected at least 2", raw.frames.len()),
            ));
        }
        let (mut times, mut root, mut local) = (Vec::new(), Vec::new(), Vec::new());
        let mut t = 0.0;
        for (i, f) in raw.frames.iter().enumerate() {
            if f.len() != 44 {
                return Err(Error::invalid(
                    &at,
                    format!("field 'Frames'[{i}]: {} values, expected 44", f.len()),
                ));
            }
            if let Some(k) = f.iter().position(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    &at,
                    format!("field 'Frames'[{i}][{k}]: not a finite number"),
                ));
            }
            if i + 1 < raw.frames.len() && f[0] <= 0.0 {
                return Err(Error::invalid(
                    &at,
                    format!("field 'Frames'[{i}][0]: duration {}, expected > 0 s", f[0]),
                ));
            }
            times.push(t);
            t += f[0];
            root.push([f[1], f[2], f[3]]);
            local.push(
                LINKS
                    .iter()
                    .map(|&(_, _, _, col, hinge)| {
                        if hinge {
                            Ok(rot3::rot_z(f[col]))
                        } else {
                            let q = [f[col], f[col + 1], f[col + 2], f[col + 3]];
                            if q.iter().map(|x| x * x).sum::<f64>() < 1e-12 {
                                return Err(Error::invalid(
                                    &at,
                                    format!(
                                        "field 'Frames'[{i}][{col}..{}]: zero quaternion",
                                        col + 4
                                    ),
                                ));
                            }
                            Ok(rot3::quaternion_to_matrix(q))
                        }
                    })
                    .collect::<Result<Vec<Mat3>>>()?,
            );
        }
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().replace("humanoid3d_", ""))
            .unwrap_or_default();
        Ok(DeepMimicClip {
            name,
            looping: raw.looping.as_deref() == Some("wrap"),
            times,
            root,
            local,
        })
    }

    pub fn duration(&self) -> f64 {
        *self.times.last().unwrap()
    }

    /// Global link rotations of frame `t`.
    pub fn global(&self, t: usize) -> Vec<Mat3> {
        let mut g: Vec<Mat3> = Vec::with_capacity(LINKS.len());
        for (i, l) in LINKS.iter().enumerate() {
            g.push(match l.1 {
                None => self.local[t][i],
                Some(p) => rot3::mul(&g[p], &self.local[t][i]),
            });
        }
        g
    }

    /// Repeat a looping clip until it lasts at least `seconds`: each cycle starts where the
    /// previous one ended, turned about the vertical by the clip's heading change.
    pub fn looped(&self, seconds: f64) -> DeepMimicClip {
        if !self.looping || self.duration() >= seconds {
            return self.clone();
        }
        let n = self.times.len();
        let heading = |r: &Mat3| {
            let f = rot3::apply(r, [1.0, 0.0, 0.0]);
            (-f[2]).atan2(f[0]) // about +Y
        };
        let turn = rot3::rot_y(heading(&self.local[n - 1][0]) - heading(&self.local[0][0]));
        let mut out = self.clone();
        let (mut base_rot, mut base_pos) = (rot3::IDENTITY, [0.0; 3]);
        let start = self.root[0];
        while out.duration() < seconds {
            // transform of the next cycle: end of this one
            let end =
                rot3::add(base_pos, rot3::apply(&base_rot, rot3::sub(self.root[n - 1], start)));
            base_rot = rot3::mul(&turn, &base_rot);
            base_pos = [end[0], 0.0, end[2]];
            let t0 = out.duration();
            for i in 1..n {
                let rel = rot3::sub(self.root[i], start);
                let p = rot3::add(base_pos, rot3::apply(&base_rot, rel));
                out.root.push([p[0] + start[0], self.root[i][1], p[2] + start[2]]);
                out.times.push(t0 + self.times[i]);
                let mut l = self.local[i].clone();
                l[0] = rot3::mul(&base_rot, &l[0]);
                out.local.push(l);
            }
        }
        out
    }

    /// Resample at `fps` (rotations interpolated on the sphere, positions linearly).
    pub fn resampled(&self, fps: f64) -> DeepMimicClip {
        let n_out = (self.duration() * fps + 1e-9).floor() as usize + 1;
        let mut out = DeepMimicClip {
            name: self.name.clone(),
            looping: self.looping,
            times: vec![],
            root: vec![],
            local: vec![],
        };
        let mut i = 0;
        for k in 0..n_out {
            let t = k as f64 / fps;
            while i + 2 < self.times.len() && self.times[i + 1] <= t {
                i += 1;
            }
            let alpha = ((t - self.times[i]) / (self.times[i + 1] - self.times[i])).clamp(0.0, 1.0);
            out.times.push(t);
            let (a, b) = (self.root[i], self.root[i + 1]);
            out.root.push(rot3::add(a, rot3::scale(rot3::sub(b, a), alpha)));
            out.local.push(
                (0..LINKS.len())
                    .map(|j| {
                        let (ra, rb) = (&self.local[i][j], &self.local[i + 1][j]);
                        rot3::mul(ra, &rot3::power(&rot3::mul(&rot3::transpose(ra), rb), alpha))
                    })
                    .collect(),
            );
        }
        out
    }
}

/// DeepMimic world (Y up, +X forward, +Z right) -> anny (Z up, -Y forward, +X left).
pub const TO_ANNY: Mat3 = [[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

/// How each cmu_mb bone gets its world rotation from the DeepMimic humanoid: a link, aimed
/// at `child` along the link's segment; the chest spread over the spine; or the parent's.
fn source(model: &BodyModel, bone: &str) -> BoneSource {
    let seg = |l: &str, child: &str, direction: V3| BoneSource::Joint {
        joint: link(l),
        aim: Some(Aim {
            anny_child: model.bone(child).expect("cmu_mb bone"),
            source_direction: direction,
        }),
    };
    let spine = |fraction| BoneSource::Blend { from: link("root"), to: link("chest"), fraction };
    let down_leg = LINKS[link("left_knee")].2;
    let down_shin = LINKS[link("left_ankle")].2;
    let down_arm = LINKS[link("left_elbow")].2;
    match bone {
        "Hips" => BoneSource::Joint { joint: link("root"), aim: None },
        "LeftUpLeg" => seg("left_hip", "LeftLeg", down_leg),
        "LeftLeg" => seg("left_knee", "LeftFoot", down_shin),
        "LeftFoot" => seg("left_ankle", "LeftToeBase", TOE_TIP),
        "RightUpLeg" => seg("right_hip", "RightLeg", down_leg),
        "RightLeg" => seg("right_knee", "RightFoot", down_shin),
        "RightFoot" => seg("right_ankle", "RightToeBase", TOE_TIP),
        "LeftArm" => seg("left_shoulder", "LeftForeArm", down_arm),
        "LeftForeArm" => seg("left_elbow", "LeftHand", WRIST),
        "RightArm" => seg("right_shoulder", "RightForeArm", down_arm),
        "RightForeArm" => seg("right_elbow", "RightHand", WRIST),
        "Neck" => seg("neck", "Head", [0.0, 0.175, 0.0]),
        "LowerBack" => spine(1.0 / 3.0),
        "Spine" => spine(2.0 / 3.0),
        "Spine1" => spine(1.0),
        // hips joints, collars, toes, hands: DeepMimic lacks them
        _ => BoneSource::Parent,
    }
}

/// Retarget a (resampled) clip onto the body model at shape `betas` (see [`retarget`]), the
/// root position scaled by the ratio of rest pelvis heights.
///
/// [`retarget`]: super::retarget
pub fn retarget(clip: &DeepMimicClip, model: &BodyModel, betas: &[f64], fps: f64) -> Motion {
    let heads = model.rest_heads(betas);
    let sole = rest_sole_height(model, betas);
    let mapping = Retargeting {
        world_axes: TO_ANNY,
        body_axes: TO_ANNY,
        bones: model.meta.bone_names.iter().map(|n| source(model, n)).collect(),
        root_scale: (heads[0][2] - sole) / REST_ROOT_HEIGHT,
        root_offset: [0.0, 0.0, -sole],
    };
    let frames: Vec<SourceFrame> = (0..clip.times.len())
        .map(|t| SourceFrame { root: clip.root[t], global: clip.global(t) })
        .collect();
    mapping.apply(&frames, model, betas, fps)
}

/// Lowest rest vertex height at `betas` (the soles).
pub fn rest_sole_height(model: &BodyModel, betas: &[f64]) -> f64 {
    let (v, s) = (model.vertex_count(), model.beta_count());
    (0..v)
        .map(|i| {
            model.vertices[i * 3 + 2] as f64
                + (0..s.min(betas.len()))
                    .map(|k| betas[k] * model.vertex_basis[(k * v + i) * 3 + 2] as f64)
                    .sum::<f64>()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Segment lengths of the DeepMimic humanoid (thigh, shin, upper arm, forearm) and the cmu_mb
/// bone pairs they correspond to.
const LIMBS: [(&str, &str, f64); 4] = [
    ("LeftUpLeg", "LeftLeg", 0.421546),
    ("LeftLeg", "LeftFoot", 0.40987),
    ("LeftArm", "LeftForeArm", 0.274788),
    ("LeftForeArm", "LeftHand", 0.258947),
];

/// Betas whose limb lengths best match the DeepMimic humanoid: the four limb lengths plus the
/// hip-to-shoulder height.
pub fn fit_betas(model: &BodyModel) -> Vec<f64> {
    let bone = |n: &str| model.bone(n).expect("cmu_mb bone");
    let targets = LimbTargets {
        limbs: LIMBS.iter().map(|&(a, c, l)| (bone(a), bone(c), l)).collect(),
        shoulder_height: Some(LINKS[1].2[1] + LINKS[6].2[1]),
    };
    super::retarget::fit_betas(model, &targets)
}
