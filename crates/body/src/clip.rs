//! Processed motion clips (HuMoR's training data, PACER's reference motion): per frame the root translation and orientation,
//! the 21 body rotations of the SMPL-22 bones, the 22 joint positions from the body model and
//! the 9 contact labels; at 30 fps with the floor at z = 0. Stored as one NPZ per clip with
//! AMASS-like field names.

use std::path::Path;

use motionkit_core::backend::{Device, to_vec_f64};
use motionkit_data::npz::{Npy, NpyData, Npz, read_npz, write_npz};
use motionkit_geometry::rot3::{self, Mat3, V3};

use crate::io::Motion;
use crate::{BodyModel, BodyTensors, Error, Result};

/// Frame rate of every processed clip.
pub const FPS: f64 = 30.0;

/// The 9 contact joints (indices into SMPL-22): pelvis, knees, ankles (heels), feet (toes),
/// wrists (hands).
pub const CONTACT_JOINTS: [usize; 9] = [0, 4, 5, 7, 8, 10, 11, 20, 21];
pub const CONTACT_NAMES: [&str; 9] = [
    "pelvis",
    "left_knee",
    "right_knee",
    "left_heel",
    "right_heel",
    "left_toe",
    "right_toe",
    "left_hand",
    "right_hand",
];
/// Contact thresholds of the reference: still (< 0.005 m per frame) and low (toes < 0.04 m,
/// the others < 0.08 m above the floor).
pub const STILL_PER_FRAME: f64 = 0.005;
pub const TOE_HEIGHT: f64 = 0.04;
pub const OTHER_HEIGHT: f64 = 0.08;

/// A processed clip.
#[derive(Clone, Debug, PartialEq)]
pub struct Clip {
    pub name: String,
    pub source: String,
    pub betas: Vec<f64>,
    pub trans: Vec<V3>,
    pub root_orient: Vec<Mat3>,
    /// `[T][21]`.
    pub pose_body: Vec<Vec<Mat3>>,
    /// `[T][22]`.
    pub joints: Vec<Vec<V3>>,
    /// `[T][9]`, 0 or 1.
    pub contacts: Vec<[f64; 9]>,
}

impl Clip {
    pub fn frames(&self) -> usize {
        self.trans.len()
    }

    /// Build from a body motion at 30 fps: joints through the body model, the floor found from
    /// still toes (and moved to z = 0), contacts labelled.
    pub fn from_motion(
        name: &str,
        source: &str,
        motion: &Motion,
        model: &BodyModel,
        body: &BodyTensors,
        device: &Device,
    ) -> Result<Clip> {
        if (motion.fps - FPS).abs() > 1e-9 {
            return Err(Error::invalid(
                name,
                format!("motion at {} fps, expected {FPS}", motion.fps),
            ));
        }
        let t = motion.frames();
        let smpl = &model.meta.smpl22_bones;
        let mut joints = Vec::with_capacity(t);
        let mut start = 0;
        while start < t {
            let end = (start + 128).min(t);
            let k = body.kinematics(
                motion.betas_tensor(end - start, device),
                &motion.pose(start..end, device),
            );
            let j = to_vec_f64(body.smpl22_joints(k.joints));
            joints.extend(
                j.chunks_exact(66)
                    .map(|f| f.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect::<Vec<V3>>()),
            );
            start = end;
        }
        let mut clip = Clip {
            name: name.to_string(),
            source: source.to_string(),
            betas: motion.betas.clone(),
            trans: motion.translation.clone(),
            root_orient: motion.rotations.iter().map(|r| r[smpl[0]]).collect(),
            pose_body: motion
                .rotations
                .iter()
                .map(|r| smpl[1..].iter().map(|&b| r[b]).collect())
                .collect(),
            joints,
            contacts: vec![],
        };
        let floor = floor_height(&clip.joints);
        for f in 0..t {
            clip.trans[f][2] -= floor;
            for j in clip.joints[f].iter_mut() {
                j[2] -= floor;
            }
        }
        clip.contacts = label_contacts(&clip.joints);
        Ok(clip)
    }

    /// The clip turned by `angle` radians about the vertical through the world origin (the
    /// rotation a heading augmentation would apply).
    pub fn turned(&self, angle: f64) -> Clip {
        let r = rot3::rot_z(angle);
        Clip {
            trans: self.trans.iter().map(|p| rot3::apply(&r, *p)).collect(),
            root_orient: self.root_orient.iter().map(|m| rot3::mul(&r, m)).collect(),
            joints: self
                .joints
                .iter()
                .map(|f| f.iter().map(|p| rot3::apply(&r, *p)).collect())
                .collect(),
            ..self.clone()
        }
    }

    /// The clip as an NPZ archive (float32 arrays).
    pub fn to_npz(&self) -> Npz {
        let t = self.frames();
        let mut z = Npz::new();
        let flat = |m: &Mat3| m.iter().flatten().copied().collect::<Vec<f64>>();
        let f32 = |shape: Vec<usize>, v: Vec<f64>| Npy::f32(shape, &v);
        z.insert("trans".into(), f32(vec![t, 3], self.trans.iter().flatten().copied().collect()));
        z.insert(
            "root_orient".into(),
            f32(vec![t, 3, 3], self.root_orient.iter().flat_map(flat).collect()),
        );
        z.insert(
            "pose_body".into(),
            f32(vec![t, 21, 3, 3], self.pose_body.iter().flatten().flat_map(flat).collect()),
        );
        z.insert(
            "joints".into(),
            f32(vec![t, 22, 3], self.joints.iter().flatten().flatten().copied().collect()),
        );
        z.insert(
            "contacts".into(),
            f32(vec![t, 9], self.contacts.iter().flatten().copied().collect()),
        );
        z.insert("betas".into(), Npy::f64(vec![self.betas.len()], self.betas.clone()));
        z.insert("mocap_framerate".into(), Npy::f64(vec![], vec![FPS]));
        z.insert(
            "source".into(),
            Npy { shape: vec![], data: NpyData::Str(vec![self.source.clone()]) },
        );
        z
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        write_npz(path, &self.to_npz())
    }

    /// Read a processed clip, checking every field.
    pub fn read(path: &Path) -> Result<Clip> {
        let z = read_npz(path)?;
        let at = |f: &str| format!("{}: field '{f}'", path.display());
        let field = |name: &str, tail: &[usize]| -> Result<(usize, Vec<f64>)> {
            let a = z.get(name).ok_or_else(|| Error::invalid(at(name), "missing"))?;
            if a.shape.len() != tail.len() + 1 || a.shape[1..] != *tail {
                return Err(Error::invalid(
                    at(name),
                    format!("shape {:?}, expected [T, {tail:?}]", a.shape),
                ));
            }
            let v = a.as_f64().ok_or_else(|| Error::invalid(at(name), "expected numbers"))?;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::invalid(at(name), format!("NaN or infinity at flat index {i}")));
            }
            Ok((a.shape[0], v))
        };
        let (t, trans) = field("trans", &[3])?;
        let fps =
            z.get("mocap_framerate").and_then(|a| a.as_f64()).and_then(|v| v.first().copied());
        if fps != Some(FPS) {
            return Err(Error::invalid(
                at("mocap_framerate"),
                format!("{fps:?}, expected {FPS} (process clips with `motionkit humor data`)"),
            ));
        }
        let mats = |v: &[f64]| {
            v.chunks_exact(9)
                .map(|m| [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]])
                .collect::<Vec<Mat3>>()
        };
        let check_t = |name: &str, n: usize| {
            if n == t {
                Ok(())
            } else {
                Err(Error::invalid(at(name), format!("{n} frames, 'trans' has {t}")))
            }
        };
        let (n, ro) = field("root_orient", &[3, 3])?;
        check_t("root_orient", n)?;
        let (n, pb) = field("pose_body", &[21, 3, 3])?;
        check_t("pose_body", n)?;
        let (n, jo) = field("joints", &[22, 3])?;
        check_t("joints", n)?;
        let (n, co) = field("contacts", &[9])?;
        check_t("contacts", n)?;
        let betas = z
            .get("betas")
            .and_then(|a| a.as_f64())
            .ok_or_else(|| Error::invalid(at("betas"), "missing"))?;
        let source = match z.get("source").map(|a| &a.data) {
            Some(NpyData::Str(s)) => s.first().cloned().unwrap_or_default(),
            _ => String::new(),
        };
        Ok(Clip {
            name: path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            source,
            betas,
            trans: trans.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
            root_orient: mats(&ro),
            pose_body: mats(&pb).chunks_exact(21).map(|c| c.to_vec()).collect(),
            joints: jo
                .chunks_exact(66)
                .map(|f| f.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
                .collect(),
            contacts: co.chunks_exact(9).map(|c| c.try_into().unwrap()).collect(),
        })
    }
}

/// Per-frame speed (m per frame, central differences; one-sided at the ends) of joint `j`.
fn speed(joints: &[Vec<V3>], j: usize, f: usize) -> f64 {
    let t = joints.len();
    let (a, b) = (f.saturating_sub(1), (f + 1).min(t - 1));
    if a == b {
        return 0.0;
    }
    rot3::norm(rot3::sub(joints[b][j], joints[a][j])) / (b - a) as f64
}

/// Floor height: the 5th percentile of the heights of still toes, less 1 cm (the reference's
/// rule); the lowest toe height when no toe is ever still.
pub fn floor_height(joints: &[Vec<V3>]) -> f64 {
    let mut still: Vec<f64> = Vec::new();
    let mut lowest = f64::INFINITY;
    for f in 0..joints.len() {
        for j in [10, 11] {
            lowest = lowest.min(joints[f][j][2]);
            if speed(joints, j, f) < STILL_PER_FRAME {
                still.push(joints[f][j][2]);
            }
        }
    }
    if still.is_empty() {
        return lowest - 0.01;
    }
    still.sort_by(f64::total_cmp);
    still[(still.len() as f64 * 0.05) as usize] - 0.01
}

/// Contact labels: a contact joint is in contact when still and low (floor at z = 0).
pub fn label_contacts(joints: &[Vec<V3>]) -> Vec<[f64; 9]> {
    (0..joints.len())
        .map(|f| {
            let mut c = [0.0; 9];
            for (k, &j) in CONTACT_JOINTS.iter().enumerate() {
                let limit = if j == 10 || j == 11 { TOE_HEIGHT } else { OTHER_HEIGHT };
                if speed(joints, j, f) < STILL_PER_FRAME && joints[f][j][2] < limit {
                    c[k] = 1.0;
                }
            }
            c
        })
        .collect()
}

/// The mirror image of a body motion (left and right swapped, reflected across x = 0).
pub fn mirror_motion(model: &BodyModel, motion: &Motion) -> Motion {
    let names = &model.meta.bone_names;
    let partner: Vec<usize> = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let swapped = if let Some(rest) = n.strip_prefix("Left") {
                format!("Right{rest}")
            } else if let Some(rest) = n.strip_prefix("Right") {
                format!("Left{rest}")
            } else if let Some(rest) =
                n.strip_prefix('L').filter(|r| r.starts_with(char::is_uppercase))
            {
                format!("R{rest}")
            } else if let Some(rest) =
                n.strip_prefix('R').filter(|r| r.starts_with(char::is_uppercase))
            {
                format!("L{rest}")
            } else {
                n.clone()
            };
            model.bone(&swapped).unwrap_or(i)
        })
        .collect();
    let m: Mat3 = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let reflect = |r: &Mat3| rot3::mul(&rot3::mul(&m, r), &m);
    Motion {
        betas: motion.betas.clone(),
        fps: motion.fps,
        translation: motion.translation.iter().map(|p| [-p[0], p[1], p[2]]).collect(),
        rotations: motion
            .rotations
            .iter()
            .map(|r| partner.iter().map(|&p| reflect(&r[p])).collect())
            .collect(),
    }
}
