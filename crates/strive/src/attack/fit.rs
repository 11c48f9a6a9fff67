//! Latent fitting: step 2 (initialization, fitting recorded futures and the planner's rollout)
//! and step 4 (solution optimization: the ego's latent avoids the collision while the others are
//! held to their adversarial futures).

use motionkit_core::backend::{tensor, to_vec};
use motionkit_core::optim::HostAdam;
use motionkit_core::progress::Progress;

use super::AttackConfig;
use super::setup::Setup;
use crate::batch::Batch;
use crate::collision::{env_collision, first_collision, vehicle_penalty};
use crate::losses::{collision_traj, env_loss};
use crate::planner::State;

/// How latents are fitted to target trajectories.
pub struct FitConfig {
    pub iters: usize,
    pub lr: f64,
    /// Weight of the squared trajectory error.
    pub w_match: f64,
    /// Weight of the prior negative log-likelihood.
    pub w_prior: f64,
}

/// Fit latents `z` to `targets` (scene frame) for `fit.iters` Adam steps on the rows where
/// `row_mask` is 1.
pub fn fit(
    setup: &Setup,
    z: &mut [f32],
    targets: &[Vec<Vec<State>>],
    row_mask: &[f32],
    fit: &FitConfig,
) {
    let target = setup.target_tensor(targets);
    let mask = setup.per_latent(row_mask);
    let valid = setup.inp.valid.clone() * setup.row_tensor(row_mask.to_vec());
    let mut adam = HostAdam::new(z.len(), fit.lr);
    for _ in 0..fit.iters {
        let (zt, d) = setup.decode(z);
        let err = setup.match_err(&d, &target) * fit.w_match + setup.prior_nll(&zt) * fit.w_prior;
        let loss = (err * valid.clone()).sum();
        let g = to_vec(zt.grad(&loss.backward()).expect("z has a gradient"));
        adam.step(z, &g, &mask);
    }
}

/// Latents and decoded futures of solution optimization.
pub struct Solved {
    pub z: Vec<f32>,
    /// `[b][slot][t]` scene-frame states.
    pub states: Vec<Vec<Vec<State>>>,
}

/// Solution optimization for the scenes flagged in `colliding`: the ego latent restarts from
/// the prior mean, the others are held to `targets`.
pub fn solve(
    setup: &Setup,
    attack_cfg: &AttackConfig,
    z_start: &[f32],
    targets: &[Vec<Vec<State>>],
    colliding: &[bool],
    progress: &mut dyn Progress,
) -> Solved {
    let batch = &setup.batch;
    let (b, n, l) = (batch.b, batch.n, setup.cfg.latent);
    let rows: Vec<f32> = (0..b * n)
        .map(|r| if colliding[r / n] && batch.valid[r] > 0.0 { 1.0 } else { 0.0 })
        .collect();
    let mut z = z_start.to_vec();
    for bi in (0..b).filter(|&bi| colliding[bi]) {
        z[bi * n * l..bi * n * l + l]
            .copy_from_slice(&setup.prior_mean_host[bi * n * l..bi * n * l + l]);
    }
    if !rows.iter().any(|&v| v > 0.0) {
        return Solved { z, states: targets.to_vec() };
    }
    let target = setup.target_tensor(targets);
    let ego =
        setup.row_tensor((0..b * n).map(|r| if r % n == 0 { rows[r] } else { 0.0 }).collect());
    let others =
        setup.row_tensor((0..b * n).map(|r| if r % n != 0 { rows[r] } else { 0.0 }).collect());
    let mut pairs = vec![0.0f32; b * n * n];
    for bi in 0..b {
        for i in (1..n).filter(|&i| rows[bi * n + i] > 0.0) {
            pairs[(bi * n) * n + i] = 1.0;
            pairs[(bi * n + i) * n] = 1.0;
        }
    }
    let pairs = tensor(pairs, [b, n, n], &setup.dev);
    let scene_mask =
        tensor(colliding.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect(), [b], &setup.dev);
    let vehicles = setup.inp.valid.clone().sum_dim(1).reshape([b]);
    let mask = setup.per_latent(&rows);
    let mut adam = HostAdam::new(z.len(), attack_cfg.sol_lr);
    progress.start("solution", attack_cfg.sol_iters as u64);
    for _ in 0..attack_cfg.sol_iters {
        let (zt, d) = setup.decode(&z);
        let traj = collision_traj(&d, &setup.inp);
        let (pos, dir) = (traj.clone().narrow(3, 0, 2), traj.clone().narrow(3, 2, 2));
        let coll = vehicle_penalty(
            pos,
            dir,
            setup.inp.lw.clone(),
            pairs.clone(),
            vehicles.clone(),
            attack_cfg.sol_buffer,
        ) * attack_cfg.sol_w_coll;
        let env = env_loss(&traj, &setup.inp, batch) * ego.clone() * attack_cfg.sol_w_env;
        let prior = setup.prior_nll(&zt) * ego.clone() * attack_cfg.sol_w_prior;
        let keep = setup.match_err(&d, &target) * others.clone() * attack_cfg.w_match;
        let loss = (env + prior + keep).sum() + (coll * scene_mask.clone()).sum();
        let g = to_vec(zt.grad(&loss.backward()).expect("z has a gradient"));
        adam.step(&mut z, &g, &mask);
        progress.inc(1);
    }
    progress.finish();
    let (_, d) = setup.decode(&z);
    Solved { states: setup.host_states(&d), z }
}

/// Whether a decoded solution avoids every other vehicle and stays on the road.
pub fn solution_ok(batch: &Batch, b: usize, sol: &[Vec<State>]) -> bool {
    let ego = &sol[0];
    let ego_size = (batch.length(b, 0), batch.width(b, 0));
    let others_ok = (1..batch.n).filter(|&i| batch.is_valid(b, i)).all(|i| {
        first_collision(ego, ego_size, &sol[i], (batch.length(b, i), batch.width(b, i))).is_none()
    });
    others_ok && !env_collision(&batch.to_world(b, ego), ego_size, &batch.maps[b].raster)
}
