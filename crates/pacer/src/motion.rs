//! Reference motion on the humanoid: processed 30 fps clips (`motionkit_body::clip`, the
//! DeepMimic and CMU clips HuMoR trains on) retargeted onto a humanoid of any shape.
//!
//! Retargeting keeps every joint's rotation (the `local-ref` rotation `D` of the SMPL-22 bone a
//! body follows becomes its three hinge angles, `D = Rx Ry Rz`; the hands stay at rest) and the
//! root's path, and sets the root height so that the clip's lowest geom point over all frames
//! touches the ground (the reference sets the clip's lowest mesh vertex at z = 0 per body).
//! Velocities are central differences at 30 fps (one-sided at the ends): root linear velocity in
//! world axes and angular velocity in the root's frame, as MuJoCo's free joint holds them.

use std::path::Path;
use std::sync::Arc;

use motionkit_body::clip::{Clip, FPS};
use motionkit_geometry::rot3::{self, Mat3, V3};

use crate::humanoid::{BODY_COUNT, Geom, HINGE_COUNT, Humanoid};
use crate::sim::{Data, Model};
use crate::{Error, Result};

/// `qpos` length: root position, root quaternion (w, x, y, z), 69 hinge angles.
pub const QPOS: usize = 7 + HINGE_COUNT;
/// `qvel` length: root linear (world) and angular (root frame) velocity, 69 hinge rates.
pub const QVEL: usize = 6 + HINGE_COUNT;

/// For each humanoid body, the SMPL-22 joint whose rotation it takes (`None`: the hands).
pub const SMPL22_OF_BODY: [Option<usize>; BODY_COUNT] = [
    Some(0),
    Some(1),
    Some(4),
    Some(7),
    Some(10),
    Some(2),
    Some(5),
    Some(8),
    Some(11),
    Some(3),
    Some(6),
    Some(9),
    Some(12),
    Some(15),
    Some(13),
    Some(16),
    Some(18),
    Some(20),
    None,
    Some(14),
    Some(17),
    Some(19),
    Some(21),
    None,
];

/// One clip on one humanoid: per frame `qpos` and `qvel`.
#[derive(Clone, Debug)]
pub struct ReferenceClip {
    pub name: String,
    pub qpos: Vec<[f64; QPOS]>,
    pub qvel: Vec<[f64; QVEL]>,
}

impl ReferenceClip {
    pub fn frames(&self) -> usize {
        self.qpos.len()
    }
    pub fn seconds(&self) -> f64 {
        (self.frames().max(1) - 1) as f64 / FPS
    }
}

/// The joint rotations of one clip frame as `qpos`, before the height is set.
pub fn frame_qpos(clip: &Clip, t: usize) -> [f64; QPOS] {
    let mut q = [0.0; QPOS];
    q[..3].copy_from_slice(&clip.trans[t]);
    q[3..7].copy_from_slice(&rot3::matrix_to_quaternion(&clip.root_orient[t]));
    for (b, joint) in SMPL22_OF_BODY.iter().enumerate().skip(1) {
        if let Some(j) = joint {
            let d: &Mat3 = &clip.pose_body[t][j - 1];
            let angles = rot3::euler_xyz(d);
            q[7 + 3 * (b - 1)..7 + 3 * b].copy_from_slice(&angles);
        }
    }
    q
}

/// The lowest point of the humanoid's geoms at the pose in `data` (after kinematics).
pub fn lowest_point(h: &Humanoid, data: &Data) -> f64 {
    let (xpos, xquat) = (data.xpos(), data.xquat());
    let mut low = f64::INFINITY;
    for (i, b) in h.bodies.iter().enumerate() {
        let origin: V3 = std::array::from_fn(|a| xpos[(i + 1) * 3 + a]);
        let q = [
            xquat[(i + 1) * 4],
            xquat[(i + 1) * 4 + 1],
            xquat[(i + 1) * 4 + 2],
            xquat[(i + 1) * 4 + 3],
        ];
        let r = rot3::quaternion_to_matrix(q);
        let world = |p: V3| rot3::add(origin, rot3::apply(&r, rot3::sub(p, b.joint)));
        let z = match b.geom {
            Geom::Capsule { from, to, radius } => world(from)[2].min(world(to)[2]) - radius,
            Geom::Sphere { centre, radius } => world(centre)[2] - radius,
            Geom::Box { centre, half } => {
                let mut z = f64::INFINITY;
                for corner in 0..8 {
                    let s = |k: usize| if corner >> k & 1 == 1 { 1.0 } else { -1.0 };
                    let p = [
                        centre[0] + s(0) * half[0],
                        centre[1] + s(1) * half[1],
                        centre[2] + s(2) * half[2],
                    ];
                    z = z.min(world(p)[2]);
                }
                z
            }
        };
        low = low.min(z);
    }
    low
}

/// Unwrap hinge angles so that consecutive frames differ by less than pi.
fn unwrap_angles(qpos: &mut [[f64; QPOS]]) {
    use std::f64::consts::{PI, TAU};
    for t in 1..qpos.len() {
        for k in 7..QPOS {
            let mut d = qpos[t][k] - qpos[t - 1][k];
            while d > PI {
                qpos[t][k] -= TAU;
                d -= TAU;
            }
            while d < -PI {
                qpos[t][k] += TAU;
                d += TAU;
            }
        }
    }
}

/// Velocities of a `qpos` sequence at `fps` (see the module docs).
pub fn velocities(qpos: &[[f64; QPOS]], fps: f64) -> Vec<[f64; QVEL]> {
    let n = qpos.len();
    let rot =
        |t: usize| rot3::quaternion_to_matrix([qpos[t][3], qpos[t][4], qpos[t][5], qpos[t][6]]);
    (0..n)
        .map(|t| {
            let (a, b) = if n < 2 {
                (0, 0)
            } else if t == 0 {
                (0, 1)
            } else if t == n - 1 {
                (n - 2, n - 1)
            } else {
                (t - 1, t + 1)
            };
            let dt = (b - a).max(1) as f64 / fps;
            let mut v = [0.0; QVEL];
            if a == b {
                return v;
            }
            for k in 0..3 {
                v[k] = (qpos[b][k] - qpos[a][k]) / dt;
            }
            let rel = rot3::mul(&rot3::transpose(&rot(a)), &rot(b));
            let w = rot3::scale(rot3::matrix_to_axis_angle(&rel), 1.0 / dt);
            v[3..6].copy_from_slice(&w);
            for k in 0..HINGE_COUNT {
                v[6 + k] = (qpos[b][7 + k] - qpos[a][7 + k]) / dt;
            }
            v
        })
        .collect()
}

/// Retarget `clip` onto the humanoid of `model` (its compiled MJCF).
pub fn retarget(clip: &Clip, h: &Humanoid, model: &Arc<Model>) -> Result<ReferenceClip> {
    if clip.frames() < 2 {
        return Err(Error::invalid(&clip.name, "a reference clip needs at least 2 frames"));
    }
    let mut qpos: Vec<[f64; QPOS]> = (0..clip.frames()).map(|t| frame_qpos(clip, t)).collect();
    unwrap_angles(&mut qpos);
    let mut data = Data::new(model)?;
    let mut low = f64::INFINITY;
    for q in &qpos {
        data.qpos_mut().copy_from_slice(q);
        data.kinematics();
        low = low.min(lowest_point(h, &data));
    }
    for q in &mut qpos {
        q[2] -= low;
    }
    let qvel = velocities(&qpos, FPS);
    Ok(ReferenceClip { name: clip.name.clone(), qpos, qvel })
}

/// The processed clips of a dataset directory (`clips/*.npz`, in name order), optionally only
/// those whose names contain one of `filters`.
pub fn read_clips(dir: &Path, filters: &[String]) -> Result<Vec<Clip>> {
    let clips = dir.join("clips");
    let mut paths: Vec<_> = std::fs::read_dir(&clips)
        .map_err(|e| Error::io(&clips, "read", e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "npz"))
        .filter(|p| {
            let name = p.file_stem().unwrap_or_default().to_string_lossy();
            filters.is_empty() || filters.iter().any(|f| name.contains(f.as_str()))
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(Error::invalid(clips.display(), "no clip (clips/*.npz) matches"));
    }
    paths.iter().map(|p| Clip::read(p)).collect()
}
