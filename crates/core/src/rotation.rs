//! Differentiable 3D rotations on tensors, batched over the first dimension.
//!
//! Shapes: axis-angle `[N, 3]` (angle = length, radians), matrices `[N, 3, 3]` acting on column
//! vectors, 6D `[N, 6]` = the first two matrix columns. Both directions stay finite (values and
//! gradients) at the identity and at half turns: Rodrigues switches to its Taylor series below
//! 1e-4 rad, and matrix -> axis-angle goes through the best-conditioned quaternion candidate and
//! `atan2`. Host `f64` twins live in `motionkit_geometry::rot3`.

use crate::backend::{Device, Tensor};

/// Components `[N, 1]` of a `[N, 3]` tensor.
fn xyz(v: Tensor<2>) -> [Tensor<2>; 3] {
    [v.clone().narrow(1, 0, 1), v.clone().narrow(1, 1, 1), v.narrow(1, 2, 1)]
}

/// `a x b` row by row, `[N, 3]`.
pub fn cross(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    let [ax, ay, az] = xyz(a);
    let [bx, by, bz] = xyz(b);
    Tensor::cat(
        vec![
            ay.clone() * bz.clone() - az.clone() * by.clone(),
            az * bx.clone() - ax.clone() * bz,
            ax * by - ay * bx,
        ],
        1,
    )
}

/// The products `a b` of batches of small matrices, `[N, r, k] x [N, k, c] -> [N, r, c]`, as
/// one broadcast product and a sum over `k`. For 3 x 3 rotations this is far cheaper than
/// `matmul`, which runs one gemm call per matrix of the batch.
pub fn small_matmul(a: Tensor<3>, b: Tensor<3>) -> Tensor<3> {
    let ([n, r, k], [nb, kb, c]) = (a.dims(), b.dims());
    assert!(nb == n && kb == k, "small_matmul: [{n}, {r}, {k}] times [{nb}, {kb}, {c}]");
    (a.reshape([n, r, k, 1]) * b.reshape([n, 1, k, c])).sum_dim(2).reshape([n, r, c])
}

/// Rotation matrices `[N, 3, 3]` of axis-angle vectors `[N, 3]` (Rodrigues).
pub fn axis_angle_to_matrix(r: Tensor<2>) -> Tensor<3> {
    let [n, _] = r.dims();
    let device: Device = r.device();
    let t2 = r.clone().powi_scalar(2).sum_dim(1); // [N, 1]
    let small = t2.clone().lower_elem(1e-8);
    let t2_safe = t2.clone().mask_fill(small.clone(), 1.0);
    let t = t2_safe.clone().sqrt();
    let a =
        (t.clone().sin() / t.clone()).mask_where(small.clone(), t2.clone() * (-1.0 / 6.0) + 1.0);
    let b = ((t.cos().neg() + 1.0) / t2_safe).mask_where(small, t2.clone() * (-1.0 / 24.0) + 0.5);
    let [x, y, z] = xyz(r.clone());
    let zero = x.zeros_like();
    let k = Tensor::cat(
        vec![
            zero.clone(),
            z.clone().neg(),
            y.clone(),
            z,
            zero.clone(),
            x.clone().neg(),
            y.neg(),
            x,
            zero,
        ],
        1,
    )
    .reshape([n, 3, 3]);
    // the outer products r r^T, elementwise (a batched `matmul` is one gemm call per matrix)
    let rr = r.clone().reshape([n, 3, 1]) * r.reshape([n, 1, 3]);
    let eye = Tensor::<2>::eye(3, &device).reshape([1, 3, 3]);
    let diag = (b.clone() * t2).neg() + 1.0;
    eye * diag.reshape([n, 1, 1]) + rr * b.reshape([n, 1, 1]) + k * a.reshape([n, 1, 1])
}

/// Unit quaternions `[N, 4]` (`w, x, y, z`, `w >= 0`) of rotation matrices `[N, 3, 3]`.
pub fn matrix_to_quaternion(m: Tensor<3>) -> Tensor<2> {
    let [n, _, _] = m.dims();
    let e = |i: usize, j: usize| m.clone().narrow(1, i, 1).narrow(2, j, 1).reshape([n, 1]);
    let (m00, m11, m22) = (e(0, 0), e(1, 1), e(2, 2));
    let (m01, m02, m10, m12, m20, m21) = (e(0, 1), e(0, 2), e(1, 0), e(1, 2), e(2, 0), e(2, 1));
    let q_abs = Tensor::cat(
        vec![
            m00.clone() + m11.clone() + m22.clone() + 1.0,
            m00.clone() - m11.clone() - m22.clone() + 1.0,
            m11.clone() - m00.clone() - m22.clone() + 1.0,
            m22 - m00 - m11 + 1.0,
        ],
        1,
    )
    .clamp_min(1e-12) // no infinite sqrt gradient at 0
    .sqrt(); // [N, 4] = 2 |q_i|
    let q2 = |i: usize| q_abs.clone().narrow(1, i, 1).powi_scalar(2);
    let candidate = |row: Vec<Tensor<2>>, i: usize| {
        let denom = q_abs.clone().narrow(1, i, 1).clamp_min(0.1) * 2.0;
        Tensor::cat(row, 1) / denom
    };
    let c0 = candidate(
        vec![
            q2(0),
            m21.clone() - m12.clone(),
            m02.clone() - m20.clone(),
            m10.clone() - m01.clone(),
        ],
        0,
    );
    let c1 = candidate(
        vec![
            m21.clone() - m12.clone(),
            q2(1),
            m10.clone() + m01.clone(),
            m02.clone() + m20.clone(),
        ],
        1,
    );
    let c2 = candidate(
        vec![
            m02.clone() - m20.clone(),
            m10.clone() + m01.clone(),
            q2(2),
            m12.clone() + m21.clone(),
        ],
        2,
    );
    let c3 = candidate(vec![m10 - m01, m20 + m02, m21 + m12, q2(3)], 3);
    let choice = q_abs.detach().argmax(1).reshape([n]).one_hot::<2>(4).float(); // [N, 4]
    let q = c0 * choice.clone().narrow(1, 0, 1)
        + c1 * choice.clone().narrow(1, 1, 1)
        + c2 * choice.clone().narrow(1, 2, 1)
        + c3 * choice.narrow(1, 3, 1);
    let q = q.clone() / q.powi_scalar(2).sum_dim(1).sqrt();
    let flip = q.clone().narrow(1, 0, 1).lower_elem(0.0);
    q.clone().mask_where(flip, q.neg())
}

/// Axis-angle `[N, 3]` (angle in `[0, π]`) of rotation matrices `[N, 3, 3]`.
pub fn matrix_to_axis_angle(m: Tensor<3>) -> Tensor<2> {
    let q = matrix_to_quaternion(m);
    let w = q.clone().narrow(1, 0, 1);
    let v = q.narrow(1, 1, 3);
    let s2 = v.clone().powi_scalar(2).sum_dim(1);
    let small = s2.clone().lower_elem(1e-12);
    let s = s2.mask_fill(small.clone(), 1.0).sqrt();
    let angle = s.clone().atan2(w.clone()) * 2.0;
    // angle / sin(angle / 2) -> 2 / w near the identity
    // (w is near 1 where that branch is taken; clamped so the other branch's gradient is finite)
    let k = (angle / s).mask_where(small, w.clamp_min(1e-6).recip() * 2.0);
    v * k
}

/// Rotation matrices `[N, 3, 3]` of 6D representations `[N, 6]` (two columns, Gram-Schmidt).
pub fn rot6d_to_matrix(x: Tensor<2>) -> Tensor<3> {
    let [n, _] = x.dims();
    let normalize = |v: Tensor<2>| v.clone() / v.powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12);
    let b1 = normalize(x.clone().narrow(1, 0, 3));
    let a2 = x.narrow(1, 3, 3);
    let b2 = normalize(a2.clone() - b1.clone() * (b1.clone() * a2).sum_dim(1));
    let b3 = cross(b1.clone(), b2.clone());
    Tensor::stack::<3>(vec![b1, b2, b3], 2).reshape([n, 3, 3])
}

/// The 6D representation `[N, 6]` (first two columns) of matrices `[N, 3, 3]`.
pub fn matrix_to_rot6d(m: Tensor<3>) -> Tensor<2> {
    let [n, _, _] = m.dims();
    let c0 = m.clone().narrow(2, 0, 1).reshape([n, 3]);
    let c1 = m.narrow(2, 1, 1).reshape([n, 3]);
    Tensor::cat(vec![c0, c1], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{tensor_f64, to_vec_f64};
    use motionkit_geometry_free::*;

    /// `small_matmul` gives `matmul`'s values and gradients (to f32 rounding), for square and
    /// rectangular batches.
    #[test]
    fn small_matmul_equals_matmul() {
        let device = crate::backend::cpu().autodiff();
        for (n, r, k, c) in [(5, 3, 3, 3), (4, 22, 3, 3), (3, 2, 4, 5)] {
            let values = |len: usize, seed: usize| -> Vec<f64> {
                (0..len).map(|i| (((i + seed) * 37) % 19) as f64 / 7.0 - 1.3).collect()
            };
            let run = |small: bool| {
                let a = tensor_f64(values(n * r * k, 1), [n, r, k], &device).require_grad();
                let b = tensor_f64(values(n * k * c, 5), [n, k, c], &device).require_grad();
                let y = if small {
                    small_matmul(a.clone(), b.clone())
                } else {
                    a.clone().matmul(b.clone())
                };
                let probe = tensor_f64(values(n * r * c, 3), [n, r, c], &device);
                let grads = (y.clone() * probe).sum().backward();
                [y, a.grad(&grads).unwrap(), b.grad(&grads).unwrap()].map(to_vec_f64)
            };
            for (fast, reference) in run(true).iter().zip(run(false)) {
                assert_eq!(fast.len(), reference.len());
                for (x, y) in fast.iter().zip(&reference) {
                    // f32 sums: gemm's fused multiply-adds round differently
                    let tolerance = 1e-6 * y.abs().max(1.0);
                    assert!((x - y).abs() < tolerance, "[{n}, {r}, {k}] x [{c}]: {x} vs {y}");
                }
            }
        }
    }

    /// Host Rodrigues for comparison (kept here: core does not depend on geometry).
    mod motionkit_geometry_free {
        pub fn rodrigues(r: [f64; 3]) -> [f64; 9] {
            let t = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            if t < 1e-12 {
                return [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
            }
            let k = [r[0] / t, r[1] / t, r[2] / t];
            let (s, c) = t.sin_cos();
            let mut m = [0.0; 9];
            let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
            for i in 0..3 {
                for j in 0..3 {
                    let kk: f64 = (0..3).map(|l| kx[i][l] * kx[l][j]).sum();
                    m[i * 3 + j] = if i == j { 1.0 } else { 0.0 } + s * kx[i][j] + (1.0 - c) * kk;
                }
            }
            m
        }
    }

    fn cases() -> Vec<[f64; 3]> {
        let pi = std::f64::consts::PI;
        vec![
            [0.0; 3],
            [1e-6, 0.0, -2e-6],
            [0.4, -0.3, 1.1],
            [pi - 1e-4, 0.0, 0.0],
            [0.0, -2.0, 1.5],
        ]
    }

    #[test]
    fn rodrigues_matches_the_host_formula_and_round_trips() {
        let device = Device::flex();
        let rs = cases();
        let n = rs.len();
        let r = tensor_f64(rs.iter().flatten().copied().collect(), [n, 3], &device);
        let m = axis_angle_to_matrix(r.clone());
        let got = to_vec_f64(m.clone());
        for (i, rv) in rs.iter().enumerate() {
            let want = rodrigues(*rv);
            for k in 0..9 {
                assert!((got[i * 9 + k] - want[k]).abs() < 1e-5, "case {i}");
            }
        }
        let back = to_vec_f64(axis_angle_to_matrix(matrix_to_axis_angle(m.clone())));
        for (a, b) in back.iter().zip(&got) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        let six = to_vec_f64(rot6d_to_matrix(matrix_to_rot6d(m)));
        for (a, b) in six.iter().zip(&got) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn gradients_stay_finite_at_the_identity_and_half_turns() {
        type Ad = burn::tensor::Tensor<2>;
        let device = Device::flex().autodiff();
        let pi = std::f64::consts::PI;
        let r: Ad = tensor_f64(vec![0.0, 0.0, 0.0, pi, 0.0, 0.0], [2, 3], &device).require_grad();
        let m = axis_angle_to_matrix(r.clone());
        let back = matrix_to_axis_angle(m.clone());
        let loss = m.sum() + back.powi_scalar(2).sum();
        let grads = loss.backward();
        let g = to_vec_f64(r.grad(&grads).expect("gradient"));
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
    }
}
