//! Differentiable unicycle dynamics: actions (acceleration, yaw rate) -> states (x, y, speed, yaw)
//! by semi-implicit Euler, vectorized with cumulative sums.

use motionkit_core::backend::Tensor;

use crate::config::FeatureConfig;

/// Roll out `actions` (`[B, T, 2]`) from `cur` (`[B, 4]` = x, y, speed, yaw) with
/// `v_{i+1} = v_i + a_i dt`, `yaw_{i+1} = yaw_i + w_i dt`, `p_{i+1} = p_i + v_{i+1} (cos,
/// sin)(yaw_{i+1}) dt`.
/// Accelerations and yaw rates are clamped to the configured limits and speeds to `[0, speed_max]`
/// (after summation, so the rollout stays a fixed number of tensor ops). Returns `[B, T, 4]`.
pub fn unicycle_states(cur: Tensor<2>, actions: Tensor<3>, cfg: &FeatureConfig) -> Tensor<3> {
    let b = actions.dims()[0];
    let dt = cfg.dt;
    let acc = actions.clone().narrow(2, 0, 1).clamp(cfg.limits.acc_min, cfg.limits.acc_max);
    let yr = actions.narrow(2, 1, 1).clamp(-cfg.limits.yaw_rate_max, cfg.limits.yaw_rate_max);
    let v0 = cur.clone().narrow(1, 2, 1).reshape([b, 1, 1]);
    let yaw0 = cur.clone().narrow(1, 3, 1).reshape([b, 1, 1]);
    let v = (v0 + (acc * dt).cumsum(1)).clamp(0.0, cfg.limits.speed_max);
    let yaw = yaw0 + (yr * dt).cumsum(1);
    let dx = (v.clone() * yaw.clone().cos() * dt).cumsum(1);
    let dy = (v.clone() * yaw.clone().sin() * dt).cumsum(1);
    let x = cur.clone().narrow(1, 0, 1).reshape([b, 1, 1]) + dx;
    let y = cur.narrow(1, 1, 1).reshape([b, 1, 1]) + dy;
    Tensor::cat(vec![x, y, v, yaw], 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_core::backend::{cpu, tensor, to_vec};

    #[test]
    fn straight_and_turning_motion() {
        let cfg = crate::config::TraceConfig::tiny().features;
        let dev = cpu();
        // constant speed 1 m/s along +x: no actions
        let s = to_vec(unicycle_states(
            tensor(vec![0.0, 0.0, 1.0, 0.0], [1, 4], &dev),
            tensor(vec![0.0; 20], [1, 10, 2], &dev),
            &cfg,
        ));
        assert!((s[9 * 4] - 1.0).abs() < 1e-5 && s[9 * 4 + 1].abs() < 1e-6);
        // accelerate 1 m/s^2 from rest for 10 steps: v_i = 0.1 i, x = sum 0.1*0.1 i = 0.01 * 55
        let a: Vec<f32> = (0..10).flat_map(|_| [1.0, 0.0]).collect();
        let s = to_vec(unicycle_states(
            tensor(vec![0.0; 4], [1, 4], &dev),
            tensor(a, [1, 10, 2], &dev),
            &cfg,
        ));
        assert!((s[9 * 4 + 2] - 1.0).abs() < 1e-5 && (s[9 * 4] - 0.55).abs() < 1e-5);
        // constant yaw rate pi/2 rad/s for 10 steps at 1 m/s: heading turns by pi/2 and the path is
        // a regular polygon (step 0.1 m, turn pi/40): every vertex on the circle through the first
        // three
        let a: Vec<f32> = (0..10).flat_map(|_| [0.0, std::f32::consts::FRAC_PI_2]).collect();
        let s = to_vec(unicycle_states(
            tensor(vec![0.0, 0.0, 1.0, 0.0], [1, 4], &dev),
            tensor(a, [1, 10, 2], &dev),
            &cfg,
        ));
        assert!((s[9 * 4 + 3] - std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        let p: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain((0..10).map(|i| (s[i * 4] as f64, s[i * 4 + 1] as f64)))
            .collect();
        let ((ax, ay), (bx, by), (cx, cy)) = (p[0], p[1], p[2]);
        let d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by));
        let ux = ((ax * ax + ay * ay) * (by - cy)
            + (bx * bx + by * by) * (cy - ay)
            + (cx * cx + cy * cy) * (ay - by))
            / d;
        let uy = ((ax * ax + ay * ay) * (cx - bx)
            + (bx * bx + by * by) * (ax - cx)
            + (cx * cx + cy * cy) * (bx - ax))
            / d;
        let r = 0.1 / (2.0 * (std::f64::consts::PI / 40.0).sin());
        for (i, &(x, y)) in p.iter().enumerate() {
            let dist = ((x - ux).powi(2) + (y - uy).powi(2)).sqrt();
            assert!((dist - r).abs() < 1e-4, "vertex {i}: {dist} vs {r}");
        }
        // speed never goes negative
        let a: Vec<f32> = (0..10).flat_map(|_| [-5.0, 0.0]).collect();
        let s = to_vec(unicycle_states(
            tensor(vec![0.0, 0.0, 1.0, 0.0], [1, 4], &dev),
            tensor(a, [1, 10, 2], &dev),
            &cfg,
        ));
        assert!((0..10).all(|i| s[i * 4 + 2] >= 0.0));
    }

    #[test]
    fn reproduces_ground_truth_futures_from_extracted_actions() {
        use crate::features::{extract, training_refs};
        let cfg = crate::config::TraceConfig::tiny().features;
        let scenes = vec![motionkit_data::orca::generate_scene(
            &motionkit_data::orca::OrcaConfig::interact(),
            3,
            0,
        )];
        let refs = training_refs(&scenes, &cfg, 7);
        assert!(!refs.is_empty());
        let dev = cpu();
        for r in refs.iter().take(5) {
            let s = extract(&scenes, *r, &cfg);
            let fa = s.fut_actions.clone().unwrap();
            let fs = s.fut_states.clone().unwrap();
            let out = to_vec(unicycle_states(
                tensor(vec![0.0, 0.0, s.speed as f32, 0.0], [1, 4], &dev),
                tensor(fa, [1, cfg.horizon, 2], &dev),
                &cfg,
            ));
            for i in 0..cfg.horizon {
                for c in 0..2 {
                    assert!(
                        (out[i * 4 + c] - fs[i * 4 + c]).abs() < 2e-3,
                        "{r:?} step {i}: {} vs {}",
                        out[i * 4 + c],
                        fs[i * 4 + c]
                    );
                }
            }
        }
    }
}
