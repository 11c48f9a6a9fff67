//! What the policy and the discriminator see, computed from body states the same way for the
//! simulation and for the reference clips (pacer.md §2, §5), and their left-right mirrors.
//!
//! Heading frame: rotation about +Z that takes the root's horizontal forward direction (the
//! rest body faces -Y) to +x; +y is then the character's left. Mirroring reflects the body
//! model's lateral axis (+X, the left): in the heading frame that negates `y` of positions and
//! linear velocities and `x, z` of angular velocities; a hinge triple `(x, y, z)` becomes
//! `(x, -y, -z)`; left and right bodies swap.

use motionkit_geometry::rot3::{self, Mat3, V3};

use crate::humanoid::{BODIES, BODY_COUNT, HINGE_COUNT};
use crate::motion::{QPOS, QVEL};
use crate::sim::Data;

/// Body-state observation of the policy, before the shape: 23 root-relative positions, 24
/// rotations as two columns, 24 linear and 24 angular velocities, root height.
pub const SELF_OBS: usize = 23 * 3 + 24 * 6 + 24 * 3 + 24 * 3 + 1;
/// Future path points the policy sees and their spacing (s).
pub const PATH_POINTS: usize = 10;
pub const PATH_SPACING: f64 = 0.5;
pub const TASK_OBS: usize = 2 * PATH_POINTS;
/// Bodies whose joint rotations the discriminator sees (all but toes and hands).
pub const AMP_BODIES: [usize; 19] =
    [1, 2, 3, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 19, 20, 21, 22];
/// Key bodies whose root-relative positions the discriminator sees (ankles, wrists).
pub const KEY_BODIES: [usize; 4] = [7, 3, 22, 17];
/// One frame of discriminator features: root rotation (6), root velocities (6), 19 joint
/// rotations (114), 57 joint rates, 4 key positions (12), root height.
pub const AMP_FRAME: usize = 6 + 6 + 19 * 6 + 19 * 3 + 12 + 1;

/// World state of the 24 bodies and the generalized coordinates.
#[derive(Clone, Debug)]
pub struct BodyState {
    pub pos: [V3; BODY_COUNT],
    pub rot: [Mat3; BODY_COUNT],
    pub lin_vel: [V3; BODY_COUNT],
    pub ang_vel: [V3; BODY_COUNT],
    pub qpos: [f64; QPOS],
    pub qvel: [f64; QVEL],
}

impl BodyState {
    /// Read from simulation data whose kinematics are current ([`Data::kinematics`]).
    pub fn from_data(d: &Data) -> BodyState {
        let (xpos, xquat) = (d.xpos(), d.xquat());
        let mut s = BodyState {
            pos: [[0.0; 3]; BODY_COUNT],
            rot: [rot3::IDENTITY; BODY_COUNT],
            lin_vel: [[0.0; 3]; BODY_COUNT],
            ang_vel: [[0.0; 3]; BODY_COUNT],
            qpos: [0.0; QPOS],
            qvel: [0.0; QVEL],
        };
        for b in 0..BODY_COUNT {
            let k = b + 1;
            s.pos[b] = [xpos[k * 3], xpos[k * 3 + 1], xpos[k * 3 + 2]];
            s.rot[b] = rot3::quaternion_to_matrix([
                xquat[k * 4],
                xquat[k * 4 + 1],
                xquat[k * 4 + 2],
                xquat[k * 4 + 3],
            ]);
            let v = d.body_velocity(k);
            s.ang_vel[b] = [v[0], v[1], v[2]];
            s.lin_vel[b] = [v[3], v[4], v[5]];
        }
        s.qpos.copy_from_slice(d.qpos());
        s.qvel.copy_from_slice(d.qvel());
        s
    }

    /// Yaw of the root's forward direction (`R (0, -1, 0)`), radians about +Z from +X.
    pub fn heading(&self) -> f64 {
        let f = rot3::apply(&self.rot[0], [0.0, -1.0, 0.0]);
        f[1].atan2(f[0])
    }
}

/// World -> heading frame (rows: forward, left, up).
pub fn heading_frame(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]
}

fn push3(out: &mut Vec<f32>, v: V3) {
    out.extend(v.iter().map(|&x| x as f32));
}

/// Two columns (x and z axes) of a rotation: the tan-norm 6D of the reference.
fn push_tan_norm(out: &mut Vec<f32>, r: &Mat3) {
    push3(out, [r[0][0], r[1][0], r[2][0]]);
    push3(out, [r[0][2], r[1][2], r[2][2]]);
}

/// The policy's body observation ([`SELF_OBS`] values).
pub fn self_obs(s: &BodyState, out: &mut Vec<f32>) {
    let h = heading_frame(s.heading());
    let root = s.pos[0];
    for b in 1..BODY_COUNT {
        push3(out, rot3::apply(&h, rot3::sub(s.pos[b], root)));
    }
    for b in 0..BODY_COUNT {
        push_tan_norm(out, &rot3::mul(&h, &s.rot[b]));
    }
    for b in 0..BODY_COUNT {
        push3(out, rot3::apply(&h, s.lin_vel[b]));
    }
    for b in 0..BODY_COUNT {
        push3(out, rot3::apply(&h, s.ang_vel[b]));
    }
    out.push(root[2] as f32);
}

/// The path points at `t + k * PATH_SPACING` relative to the root, in the heading frame.
pub fn task_obs(s: &BodyState, points: &[[f64; 2]; PATH_POINTS], out: &mut Vec<f32>) {
    let h = heading_frame(s.heading());
    for p in points {
        let d = rot3::apply(&h, [p[0] - s.pos[0][0], p[1] - s.pos[0][1], 0.0]);
        out.push(d[0] as f32);
        out.push(d[1] as f32);
    }
}

fn hinge_rotation(q: &[f64]) -> Mat3 {
    rot3::mul(&rot3::mul(&rot3::rot_x(q[0]), &rot3::rot_y(q[1])), &rot3::rot_z(q[2]))
}

/// One frame of discriminator features ([`AMP_FRAME`] values).
pub fn amp_frame(s: &BodyState, out: &mut Vec<f32>) {
    let h = heading_frame(s.heading());
    push_tan_norm(out, &rot3::mul(&h, &s.rot[0]));
    push3(out, rot3::apply(&h, s.lin_vel[0]));
    push3(out, rot3::apply(&h, s.ang_vel[0]));
    for &b in &AMP_BODIES {
        let k = 7 + 3 * (b - 1);
        push_tan_norm(out, &hinge_rotation(&s.qpos[k..k + 3]));
    }
    for &b in &AMP_BODIES {
        let k = 6 + 3 * (b - 1);
        out.extend(s.qvel[k..k + 3].iter().map(|&x| x as f32));
    }
    for &b in &KEY_BODIES {
        push3(out, rot3::apply(&h, rot3::sub(s.pos[b], s.pos[0])));
    }
    out.push(s.pos[0][2] as f32);
}

/// The mirror of a body state (see the module docs): the same motion with left and right
/// exchanged, reflected through the body's sagittal plane (world `x -> -x`).
pub fn mirror_state(s: &BodyState) -> BodyState {
    let m = |v: V3| [-v[0], v[1], v[2]];
    let w = |v: V3| [v[0], -v[1], -v[2]];
    let r = |r: &Mat3| {
        let f = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        rot3::mul(&rot3::mul(&f, r), &f)
    };
    let mut out = s.clone();
    for b in 0..BODY_COUNT {
        let src = BODIES[b].mirror;
        out.pos[b] = m(s.pos[src]);
        out.rot[b] = r(&s.rot[src]);
        out.lin_vel[b] = m(s.lin_vel[src]);
        out.ang_vel[b] = w(s.ang_vel[src]);
    }
    out.qpos[..3].copy_from_slice(&m([s.qpos[0], s.qpos[1], s.qpos[2]]));
    let root = rot3::matrix_to_quaternion(&out.rot[0]);
    out.qpos[3..7].copy_from_slice(&root);
    out.qvel[..3].copy_from_slice(&m([s.qvel[0], s.qvel[1], s.qvel[2]]));
    out.qvel[3..6].copy_from_slice(&w([s.qvel[3], s.qvel[4], s.qvel[5]]));
    mirror_hinges(&s.qpos[7..], &mut out.qpos[7..]);
    mirror_hinges(&s.qvel[6..], &mut out.qvel[6..]);
    out
}

/// The hinge mirror as a map: mirrored hinge `k` is `sign[k]` times hinge `source[k]` (sides
/// swapped, the y and z hinges negated). The one definition behind [`mirror_hinges`],
/// [`mirror_actions`] and the symmetry loss's tensor form.
pub fn hinge_mirror() -> ([usize; HINGE_COUNT], [f64; HINGE_COUNT]) {
    let mut source = [0; HINGE_COUNT];
    let mut sign = [0.0; HINGE_COUNT];
    for b in 1..BODY_COUNT {
        for a in 0..3 {
            source[3 * (b - 1) + a] = 3 * (BODIES[b].mirror - 1) + a;
            sign[3 * (b - 1) + a] = if a == 0 { 1.0 } else { -1.0 };
        }
    }
    (source, sign)
}

/// Mirror 69 hinge values (angles, rates or actions): swap sides, negate the y and z hinges.
pub fn mirror_hinges(src: &[f64], dst: &mut [f64]) {
    let (source, sign) = hinge_mirror();
    for k in 0..HINGE_COUNT {
        dst[k] = sign[k] * src[source[k]];
    }
}

/// [`mirror_hinges`] on `f32` action rows.
pub fn mirror_actions(src: &[f32], dst: &mut [f32]) {
    let (source, sign) = hinge_mirror();
    for (s_row, d_row) in src.chunks(HINGE_COUNT).zip(dst.chunks_mut(HINGE_COUNT)) {
        for k in 0..HINGE_COUNT {
            d_row[k] = sign[k] as f32 * s_row[source[k]];
        }
    }
}

/// Mirror of task features: the path's lateral offsets negate.
pub fn mirror_task(src: &[f32], dst: &mut [f32]) {
    for (i, (d, s)) in dst.iter_mut().zip(src).enumerate() {
        *d = if i % 2 == 1 { -s } else { *s };
    }
}
