//! 3D rotations on the host (`f64`): matrices, axis-angle, quaternions, Euler angles.
//!
//! Conventions: a [`Mat3`] is row-major (`m[row][col]`) and acts on column vectors (`v' = m v`).
//! Quaternions are `[w, x, y, z]`. Axis-angle vectors have the angle (radians) as their length.
//! The conversions stay exact near the identity and near half turns (no division by `sin θ`).

/// A 3D vector.
pub type V3 = [f64; 3];
/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// `a b`.
pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// `m v`.
pub fn apply(m: &Mat3, v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

pub fn transpose(m: &Mat3) -> Mat3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = m[j][i];
        }
    }
    t
}

/// Largest absolute entry of `a - b`.
pub fn max_abs_diff(a: &Mat3, b: &Mat3) -> f64 {
    let mut d: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            d = d.max((a[i][j] - b[i][j]).abs());
        }
    }
    d
}

/// Rodrigues' formula, with Taylor coefficients below 1e-4 rad.
pub fn axis_angle_to_matrix(r: V3) -> Mat3 {
    let t2 = dot(r, r);
    let (a, b) = if t2 < 1e-8 {
        (1.0 - t2 / 6.0, 0.5 - t2 / 24.0)
    } else {
        let t = t2.sqrt();
        (t.sin() / t, (1.0 - t.cos()) / t2)
    };
    let k = [[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]];
    let mut m = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] += a * k[i][j] + b * (r[i] * r[j] - if i == j { t2 } else { 0.0 });
        }
    }
    m
}

/// Unit quaternion `[w, x, y, z]` of a rotation matrix (Shepperd's method: the largest of the
/// four candidate components is computed from the diagonal, the others from it), `w >= 0`.
pub fn matrix_to_quaternion(m: &Mat3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr >= m[0][0] && tr >= m[1][1] && tr >= m[2][2] {
        let s = (1.0 + tr).max(0.0).sqrt() * 2.0;
        [s / 4.0, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] >= m[1][1] && m[0][0] >= m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).max(0.0).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, s / 4.0, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] >= m[2][2] {
        let s = (1.0 - m[0][0] + m[1][1] - m[2][2]).max(0.0).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, s / 4.0, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 - m[0][0] - m[1][1] + m[2][2]).max(0.0).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, s / 4.0]
    };
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    [sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n]
}

/// Rotation matrix of a quaternion `[w, x, y, z]` (normalized first).
pub fn quaternion_to_matrix(q: [f64; 4]) -> Mat3 {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [w, x, y, z] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Axis-angle of a rotation matrix, angle in `[0, π]`; exact near 0 and π (through the
/// quaternion and `atan2`).
pub fn matrix_to_axis_angle(m: &Mat3) -> V3 {
    let q = matrix_to_quaternion(m);
    let v = [q[1], q[2], q[3]];
    let s = norm(v);
    let angle = 2.0 * s.atan2(q[0]);
    // angle / s -> 2 / w as s -> 0
    let k = if s < 1e-12 { 2.0 / q[0] } else { angle / s };
    scale(v, k)
}

/// The rotation `m^t` (same axis, angle scaled by `t`).
pub fn power(m: &Mat3, t: f64) -> Mat3 {
    axis_angle_to_matrix(scale(matrix_to_axis_angle(m), t))
}

/// The smallest rotation taking direction `a` onto direction `b`.
pub fn rotation_between(a: V3, b: V3) -> Mat3 {
    let (a, b) = (scale(a, 1.0 / norm(a)), scale(b, 1.0 / norm(b)));
    let axis = cross(a, b);
    let s = norm(axis);
    let angle = s.atan2(dot(a, b));
    if s < 1e-12 && dot(a, b) < 0.0 {
        // half turn about any axis perpendicular to a
        let helper = if a[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
        let p = cross(a, helper);
        return axis_angle_to_matrix(scale(p, std::f64::consts::PI / norm(p)));
    }
    if s < 1e-15 {
        return IDENTITY;
    }
    axis_angle_to_matrix(scale(axis, angle / s))
}

/// Rotation about the x, y or z axis.
pub fn rot_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
pub fn rot_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
pub fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Angles `(z, x, y)` in radians with `m = Rz(z) Rx(x) Ry(y)` (BVH's "Zrotation Xrotation
/// Yrotation" channel order). At `x = ±π/2` (gimbal lock) `y` is set to 0.
pub fn euler_zxy(m: &Mat3) -> [f64; 3] {
    // m[2][1] = sin x; m[2][0] = -cos x sin y; m[2][2] = cos x cos y;
    // m[0][1] = -sin z cos x; m[1][1] = cos z cos x
    let sx = m[2][1].clamp(-1.0, 1.0);
    let x = sx.asin();
    if sx.abs() < 1.0 - 1e-12 {
        let y = (-m[2][0]).atan2(m[2][2]);
        let z = (-m[0][1]).atan2(m[1][1]);
        [z, x, y]
    } else {
        // cos x = 0: m = Rz(z ± y) Rx(±π/2); take y = 0
        let z = m[1][0].atan2(m[0][0]);
        [z, x, 0.0]
    }
}

/// Angles `(x, y, z)` in radians with `m = Rx(x) Ry(y) Rz(z)`: three hinges about x, then the
/// turned y, then the turned z, as a MuJoCo body with hinges x, y, z composes them. At
/// `y = ±π/2` (gimbal lock) `z` is set to 0.
pub fn euler_xyz(m: &Mat3) -> [f64; 3] {
    // m[0][2] = sin y; m[1][2] = -sin x cos y; m[2][2] = cos x cos y;
    // m[0][1] = -cos y sin z; m[0][0] = cos y cos z
    let sy = m[0][2].clamp(-1.0, 1.0);
    let y = sy.asin();
    if sy.abs() < 1.0 - 1e-12 {
        [(-m[1][2]).atan2(m[2][2]), y, (-m[0][1]).atan2(m[0][0])]
    } else {
        // cos y = 0: m = Rx(x ± z) Ry(±π/2); take z = 0
        [m[2][1].atan2(m[1][1]), y, 0.0]
    }
}

/// The projection of a 3x3 matrix onto the nearest rotation along the columns (Gram-Schmidt of
/// the first two columns, third = cross product), as 6D rotation representations do.
pub fn orthonormalize(m: &Mat3) -> Mat3 {
    let c0 = [m[0][0], m[1][0], m[2][0]];
    let c1 = [m[0][1], m[1][1], m[2][1]];
    let b0 = scale(c0, 1.0 / norm(c0));
    let u = sub(c1, scale(b0, dot(b0, c1)));
    let b1 = scale(u, 1.0 / norm(u));
    let b2 = cross(b0, b1);
    [[b0[0], b1[0], b2[0]], [b0[1], b1[1], b2[1]], [b0[2], b1[2], b2[2]]]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> Vec<V3> {
        let pi = std::f64::consts::PI;
        vec![
            [0.0, 0.0, 0.0],
            [1e-9, -2e-9, 3e-10],
            [0.3, -0.2, 0.9],
            [pi, 0.0, 0.0],
            [0.0, (pi - 1e-9) / 2f64.sqrt(), (pi - 1e-9) / 2f64.sqrt()],
            [-1.2, 2.1, 0.4],
        ]
    }

    #[test]
    fn axis_angle_round_trips_near_zero_and_half_turns() {
        for r in samples() {
            let m = axis_angle_to_matrix(r);
            // orthonormal with det 1
            let mtm = mul(&transpose(&m), &m);
            assert!(max_abs_diff(&mtm, &IDENTITY) < 1e-12, "{r:?}");
            let back = axis_angle_to_matrix(matrix_to_axis_angle(&m));
            assert!(max_abs_diff(&back, &m) < 1e-9, "{r:?}: {back:?} vs {m:?}");
        }
        // small angles keep their magnitude exactly (no sqrt of a cancelled difference)
        let r = matrix_to_axis_angle(&axis_angle_to_matrix([1e-9, -2e-9, 3e-10]));
        assert!((r[1] + 2e-9).abs() < 1e-18, "{r:?}");
    }

    #[test]
    fn quaternion_and_euler_agree_with_the_matrix() {
        for r in samples() {
            let m = axis_angle_to_matrix(r);
            assert!(max_abs_diff(&quaternion_to_matrix(matrix_to_quaternion(&m)), &m) < 1e-12);
            let [z, x, y] = euler_zxy(&m);
            let back = mul(&mul(&rot_z(z), &rot_x(x)), &rot_y(y));
            assert!(max_abs_diff(&back, &m) < 1e-9, "{r:?}");
        }
        let lock = mul(&rot_z(0.4), &rot_x(std::f64::consts::FRAC_PI_2));
        let [z, x, y] = euler_zxy(&lock);
        assert!(max_abs_diff(&mul(&mul(&rot_z(z), &rot_x(x)), &rot_y(y)), &lock) < 1e-9);
    }

    #[test]
    fn xyz_angles_rebuild_the_matrix_including_gimbal_lock() {
        for r in samples() {
            let m = axis_angle_to_matrix(r);
            let [x, y, z] = euler_xyz(&m);
            let back = mul(&mul(&rot_x(x), &rot_y(y)), &rot_z(z));
            assert!(max_abs_diff(&back, &m) < 1e-9, "{r:?}");
        }
        let lock = mul(&rot_x(-0.7), &rot_y(-std::f64::consts::FRAC_PI_2));
        let [x, y, z] = euler_xyz(&lock);
        assert!(max_abs_diff(&mul(&mul(&rot_x(x), &rot_y(y)), &rot_z(z)), &lock) < 1e-9);
    }

    #[test]
    fn rotation_between_maps_directions_including_opposite_ones() {
        let pairs = [([1.0, 0.0, 0.0], [0.0, 2.0, 0.0]), ([0.0, 0.0, 1.0], [0.0, 0.0, -3.0])];
        for (a, b) in pairs {
            let m = rotation_between(a, b);
            let got = apply(&m, scale(a, 1.0 / norm(a)));
            let want = scale(b, 1.0 / norm(b));
            assert!(norm(sub(got, want)) < 1e-12, "{got:?} vs {want:?}");
        }
        let half = power(&rot_z(1.0), 0.5);
        assert!(max_abs_diff(&half, &rot_z(0.5)) < 1e-12);
    }
}
