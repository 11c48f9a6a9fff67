//! AMASS-style NPZ (`poses`, `trans`, `betas`, `mocap_framerate`): SMPL-22 rotations mapped
//! onto the cmu_mb rig, so that a user who holds AMASS can train on it.
//!
//! `poses` holds per frame the axis-angle rotations of SMPL's joints, root first (SMPL 72,
//! SMPL-H 156 or SMPL-X 165 numbers; the first 22 joints are read), local to the parent in
//! SMPL's body axes (Y up, Z forward, X the body's left) relative to SMPL's T-pose; `trans`
//! the root position in the world, which for AMASS is Z up. The rest-pose correction: anny's
//! reference pose has the arms about 45 degrees down where SMPL's T-pose holds them level, so
//! the shoulders and elbows are aimed along SMPL's level arms (idealised: +-X); the other
//! SMPL segments point like anny's at rest and map directly. The nine cmu_mb bones SMPL
//! lacks (hip joints, Neck1, fingers) copy their parent. SMPL's `betas` do not transfer to
//! anny's shape space: the mean body is used and the root keeps SMPL's metres.

use std::path::Path;

use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_data::npz::read_npz;
use motionkit_geometry::rot3::{self, Mat3, V3};

use super::bvh::UpAxis;
use super::retarget::{Aim, BoneSource, Retargeting, SourceFrame};
use crate::{Error, Result};

/// Parents of SMPL's first 22 joints.
pub const SMPL22_PARENTS: [i64; 22] =
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19];

/// SMPL's body axes (Y up, Z forward, X left) -> anny's (Z up, -Y forward, X left).
pub const SMPL_TO_ANNY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]];

/// Options of the AMASS import.
#[derive(Clone, Debug)]
pub struct AmassImport {
    /// The world's up axis (AMASS: Z).
    pub world_up: UpAxis,
    /// Multiplies `trans` (1 keeps SMPL's metres).
    pub root_scale: f64,
}

impl Default for AmassImport {
    fn default() -> Self {
        AmassImport { world_up: UpAxis::Z, root_scale: 1.0 }
    }
}

/// A parsed AMASS-style file.
#[derive(Clone, Debug)]
pub struct SmplMotion {
    pub fps: f64,
    /// `[T][22]` local axis-angle rotations.
    pub poses: Vec<Vec<V3>>,
    pub trans: Vec<V3>,
}

impl SmplMotion {
    pub fn read(path: &Path) -> Result<SmplMotion> {
        let z = read_npz(path)?;
        let at = |f: &str| format!("{}: field '{f}'", path.display());
        let numbers = |name: &str| -> Result<(Vec<usize>, Vec<f64>)> {
            let a = z.get(name).ok_or_else(|| Error::invalid(at(name), "missing"))?;
            let v = a.as_f64().ok_or_else(|| Error::invalid(at(name), "expected numbers"))?;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::invalid(at(name), format!("NaN or infinity at flat index {i}")));
            }
            Ok((a.shape.clone(), v))
        };
        let (shape, poses) = numbers("poses")?;
        if shape.len() != 2 || shape[1] < 66 || shape[1] % 3 != 0 {
            return Err(Error::invalid(
                at("poses"),
                format!("shape {shape:?}, expected [T, 3 x joints] with at least 22 joints (66)"),
            ));
        }
        let (t, width) = (shape[0], shape[1]);
        if t < 2 {
            return Err(Error::invalid(at("poses"), format!("{t} frames, expected at least 2")));
        }
        let (tshape, trans) = numbers("trans")?;
        if tshape != [t, 3] {
            return Err(Error::invalid(
                at("trans"),
                format!("shape {tshape:?}, expected [{t}, 3] (one position per pose)"),
            ));
        }
        let rate_name =
            ["mocap_framerate", "mocap_frame_rate"].into_iter().find(|n| z.contains_key(*n));
        let Some(rate_name) = rate_name else {
            return Err(Error::invalid(at("mocap_framerate"), "missing (frames per second)"));
        };
        let (_, rate) = numbers(rate_name)?;
        let fps = match rate.as_slice() {
            [f] if *f > 0.0 => *f,
            _ => {
                return Err(Error::invalid(
                    at(rate_name),
                    format!("{rate:?}, expected one positive frame rate"),
                ));
            }
        };
        Ok(SmplMotion {
            fps,
            poses: poses
                .chunks_exact(width)
                .map(|f| f[..66].chunks_exact(3).map(|r| [r[0], r[1], r[2]]).collect())
                .collect(),
            trans: trans.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
        })
    }

    /// World rotations of the 22 joints at frame `t`.
    pub fn global(&self, t: usize) -> Vec<Mat3> {
        let mut g: Vec<Mat3> = Vec::with_capacity(22);
        for (j, &p) in SMPL22_PARENTS.iter().enumerate() {
            let local = rot3::axis_angle_to_matrix(self.poses[t][j]);
            g.push(if p < 0 { local } else { rot3::mul(&g[p as usize], &local) });
        }
        g
    }
}

/// The mapping of SMPL-22 onto the rig.
pub fn mapping(model: &BodyModel, opts: &AmassImport) -> Retargeting {
    let smpl = &model.meta.smpl22_bones;
    let level = |sign: f64| [sign, 0.0, 0.0];
    // shoulder -> elbow and elbow -> wrist: SMPL joints 16..=19, children 18..=21
    let aim = |j: usize| match j {
        16 | 18 => Some(level(1.0)),
        17 | 19 => Some(level(-1.0)),
        _ => None,
    };
    let bones = (0..model.bone_count())
        .map(|c| match smpl.iter().position(|&b| b == c) {
            None => BoneSource::Parent,
            Some(j) => BoneSource::Joint {
                joint: j,
                aim: aim(j).map(|d| Aim { anny_child: smpl[j + 2], source_direction: d }),
            },
        })
        .collect();
    Retargeting {
        world_axes: match opts.world_up {
            UpAxis::Z => rot3::IDENTITY,
            UpAxis::Y => SMPL_TO_ANNY,
        },
        body_axes: SMPL_TO_ANNY,
        bones,
        root_scale: opts.root_scale,
        root_offset: [0.0; 3],
    }
}

/// Read an AMASS-style NPZ and retarget it onto the mean body (at the file's frame rate).
pub fn import(path: &Path, model: &BodyModel, opts: &AmassImport) -> Result<Motion> {
    if !(opts.root_scale > 0.0 && opts.root_scale.is_finite()) {
        return Err(Error::invalid(
            path.display(),
            format!("root scale {}, expected > 0", opts.root_scale),
        ));
    }
    let smpl = SmplMotion::read(path)?;
    let frames: Vec<SourceFrame> = (0..smpl.trans.len())
        .map(|t| SourceFrame { root: smpl.trans[t], global: smpl.global(t) })
        .collect();
    let betas = vec![0.0; model.beta_count()];
    Ok(mapping(model, opts).apply(&frames, model, &betas, smpl.fps))
}
