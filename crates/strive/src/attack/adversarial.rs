//! Step 3, adversarial optimization of every latent (non-ego vehicles and the planner's internal
//! one). Each iteration decodes the scene, re-rolls the real planner against the decoded
//! non-ego futures (closed-loop planners every iteration, open-loop ones once), and minimizes
//! `10 L_match + 2 L_adv + L_prior + L_init + 20 L_coll + 20 L_env` where
//! `L_adv = sum_{i,t} delta_it d_it^2` with `delta` the softmin over non-ego vehicles (those
//! starting behind the ego excluded) and time of the distance to the planner approximation,
//! `gamma_i = 1 - sum_t delta_it` weighting prior (`gamma + 0.005 (1 - gamma)`) and init
//! (`0.5 gamma + 0.05 (1 - gamma)`) losses and the penalty for colliding with the planner;
//! non-ego vehicles are kept from colliding with each other (buffer 0.1 m) and the
//! environment. A scene stops as soon as the real planner collides (box IoU > 0.02).

use motionkit_core::backend::{Tensor, tensor, to_vec};
use motionkit_core::optim::HostAdam;
use motionkit_core::progress::Progress;
use motionkit_data::traffic::{TrafficDataset, TrafficScene};

use super::AttackConfig;
use super::feasibility::attack_mask;
use super::planning::{Rollout, collision_of, episode, roll_planners};
use super::setup::{SceneSubset, Setup};
use crate::collision::vehicle_penalty;
use crate::losses::{collision_traj, env_loss, softmin_weights};
use crate::model::Decoded;
use crate::planner::{EgoLimits, Episode, Planner, State};
use crate::scenario::{Collision, Halted};

/// The planners of a batch (one per scene) and the data their episodes come from.
pub struct PlannerSet<'a> {
    pub planners: Vec<Box<dyn Planner>>,
    pub closed_loop: bool,
    pub scenes: &'a [&'a TrafficScene],
    pub dataset: &'a TrafficDataset,
    pub limits: EgoLimits,
}

impl PlannerSet<'_> {
    /// Roll the planner of every scene where `futures` is given (the others' decoded futures).
    pub fn roll(
        &mut self,
        setup: &Setup,
        futures: Vec<Option<&Vec<Vec<State>>>>,
    ) -> Vec<Option<Rollout>> {
        let episodes: Vec<Option<Episode>> = futures
            .into_iter()
            .enumerate()
            .map(|(b, f)| {
                f.map(|f| {
                    let mut ep = episode(setup, self.scenes, self.dataset, b, f);
                    ep.start.limits = self.limits;
                    ep
                })
            })
            .collect();
        roll_planners(&mut self.planners, episodes, setup)
    }
}

/// Per-scene results of adversarial optimization.
pub struct Adversarial {
    pub halted: Vec<Option<Halted>>,
    /// The real planner's latest rollout (scene frame).
    pub plan: Vec<Option<Vec<State>>>,
    pub collision: Vec<Option<Collision>>,
    pub iters_used: Vec<usize>,
    /// Decoded futures at the last iteration each scene was optimized in.
    pub last_states: Vec<Vec<Vec<State>>>,
    /// Latents at the collision; the final ones for scenes that never collided.
    pub z: Vec<f32>,
}

/// Masks of a batch that do not change during the optimization.
struct Masks {
    /// `[B * N]` 1 on slots that can attack.
    attack: Vec<f32>,
    attack_t: Tensor<2>,
    nonego_t: Tensor<2>,
    /// `[B, N, N]` 1 on pairs of valid non-ego vehicles.
    pair_nonego_t: Tensor<3>,
    /// `[B]` valid vehicles per scene.
    vehicles: Tensor<1>,
}

impl Masks {
    fn new(setup: &Setup) -> Masks {
        let batch = &setup.batch;
        let (b, n) = (batch.b, batch.n);
        let attack = attack_mask(batch);
        let nonego: Vec<f32> =
            (0..b * n).map(|r| if r % n != 0 { batch.valid[r] } else { 0.0 }).collect();
        let mut pairs = vec![0.0; b * n * n];
        for bi in 0..b {
            for i in 1..n {
                for j in
                    (1..n).filter(|&j| j != i && batch.is_valid(bi, i) && batch.is_valid(bi, j))
                {
                    pairs[(bi * n + i) * n + j] = 1.0;
                }
            }
        }
        Masks {
            attack_t: setup.row_tensor(attack.clone()),
            attack,
            nonego_t: setup.row_tensor(nonego),
            pair_nonego_t: tensor(pairs, [b, n, n], &setup.dev),
            vehicles: setup.inp.valid.clone().sum_dim(1).reshape([b]),
        }
    }
}

/// Softmin weights `delta` `[B, N, T]` over attackers and time of the distance to the planner
/// approximation (decoded ego), and `gamma_i = 1 - sum_t delta_it` `[B * N]`.
fn attack_weights(
    setup: &Setup,
    attack: &[f32],
    states: &[Vec<Vec<State>>],
) -> (Vec<f32>, Vec<f32>) {
    let batch = &setup.batch;
    let (b, n, t_len) = (batch.b, batch.n, batch.future);
    let mut delta = vec![0.0f32; b * n * t_len];
    let mut gamma = vec![1.0f32; b * n];
    for (bi, scene) in states.iter().enumerate().take(b) {
        let pairs: Vec<(usize, usize)> = (1..n)
            .filter(|&i| attack[bi * n + i] != 0.0)
            .flat_map(|i| (0..t_len).map(move |t| (i, t)))
            .collect();
        let distances: Vec<f64> = pairs
            .iter()
            .map(|&(i, t)| (scene[0][t][0] - scene[i][t][0]).hypot(scene[0][t][1] - scene[i][t][1]))
            .collect();
        for (&(i, t), w) in pairs.iter().zip(softmin_weights(&distances)) {
            delta[(bi * n + i) * t_len + t] = w as f32;
            gamma[bi * n + i] -= w as f32;
        }
    }
    (delta, gamma)
}

/// The adversarial objective of a batch.
struct Objective<'a> {
    setup: &'a Setup<'a>,
    attack_cfg: &'a AttackConfig,
    masks: Masks,
    z_init: Tensor<2>,
}

impl Objective<'_> {
    /// The loss summed over the scenes where `running` holds.
    fn loss(
        &self,
        zt: &Tensor<2>,
        d: &Decoded,
        states: &[Vec<Vec<State>>],
        plan: &[Option<Vec<State>>],
        running: &[bool],
    ) -> Tensor<1> {
        let (setup, attack_cfg, masks) = (self.setup, self.attack_cfg, &self.masks);
        let batch = &setup.batch;
        let (b, n, t_len) = (batch.b, batch.n, batch.future);
        let mut plan_host: Vec<Vec<Vec<State>>> = states.to_vec();
        for (bi, p) in plan.iter().enumerate() {
            if let Some(p) = p {
                plan_host[bi][0] = p.clone();
            }
        }
        let plan_t = setup.target_tensor(&plan_host);
        let ego_t = setup.row_tensor(
            (0..b * n).map(|r| if r % n == 0 && running[r / n] { 1.0 } else { 0.0 }).collect(),
        );
        let nll = setup.prior_nll(zt);
        let l_match = (setup.match_err(d, &plan_t) * attack_cfg.w_match
            + nll.clone() * attack_cfg.w_match_prior)
            * ego_t;
        let (delta, gamma) = attack_weights(setup, &masks.attack, states);
        let pos = d.states.clone().narrow(3, 0, 2);
        let ego_pos = pos.clone().narrow(1, 0, 1);
        let d2 = (pos - ego_pos).powi_scalar(2).sum_dim(3).reshape([b, n, t_len]);
        let l_adv = (d2 * tensor(delta, [b, n, t_len], &setup.dev)).sum_dim(2).reshape([b, n])
            * masks.attack_t.clone()
            * attack_cfg.w_adv;
        let gamma_t = setup.row_tensor(gamma.clone()).clamp(0.0, 1.0);
        let w_prior = gamma_t.clone() + (-gamma_t.clone() + 1.0) * 0.005;
        let w_init = gamma_t.clone() * 0.5 + (-gamma_t + 1.0) * 0.05;
        let dz = (zt.clone() - self.z_init.clone()).powi_scalar(2).sum_dim(1).reshape([b, n]);
        let nonego_count = masks.nonego_t.clone().sum_dim(1).clamp_min(1.0); // [B, 1]
        let l_prior = (nll * w_prior + dz * w_init) * masks.nonego_t.clone() / nonego_count.clone();
        let traj = collision_traj(d, &setup.inp);
        let (tpos, tdir) = (traj.clone().narrow(3, 0, 2), traj.clone().narrow(3, 2, 2));
        let lw = setup.inp.lw.clone();
        let l_coll = vehicle_penalty(
            tpos.clone(),
            tdir.clone(),
            lw.clone(),
            masks.pair_nonego_t.clone(),
            masks.vehicles.clone(),
            attack_cfg.coll_buffer,
        ) * attack_cfg.w_coll;
        // non-adversaries (gamma near 1) should not hit the planner approximation
        let mut ego_pairs = vec![0.0f32; b * n * n];
        for bi in 0..b {
            for i in (1..n).filter(|&i| batch.is_valid(bi, i)) {
                let g = gamma[bi * n + i].clamp(0.0, 1.0);
                ego_pairs[(bi * n) * n + i] = g;
                ego_pairs[(bi * n + i) * n] = g;
            }
        }
        let l_ego = vehicle_penalty(
            tpos,
            tdir,
            lw,
            tensor(ego_pairs, [b, n, n], &setup.dev),
            masks.vehicles.clone(),
            attack_cfg.coll_buffer,
        ) * attack_cfg.w_coll;
        let l_env = env_loss(&traj, &setup.inp, batch) * masks.nonego_t.clone() / nonego_count
            * attack_cfg.w_env;
        let per_scene =
            (l_match + l_adv + l_prior + l_env).sum_dim(1).reshape([b]) + l_coll + l_ego;
        let running_t =
            tensor(running.iter().map(|&r| if r { 1.0 } else { 0.0 }).collect(), [b], &setup.dev);
        (per_scene * running_t).sum()
    }
}

/// Run step 3 from latents `z_init`, the planner's first rollouts `plan0` and the scenes already
/// halted (their planner failed).
pub fn optimize(
    setup: &Setup,
    attack_cfg: &AttackConfig,
    planners: &mut PlannerSet,
    z_init: &[f32],
    plan0: Vec<Option<Vec<State>>>,
    halted: Vec<Option<Halted>>,
    progress: &mut dyn Progress,
) -> Adversarial {
    let batch = &setup.batch;
    let (b, n, l) = (batch.b, batch.n, setup.cfg.latent);
    let iters =
        if planners.closed_loop { attack_cfg.adv_iters_closed } else { attack_cfg.adv_iters_open };
    let mut z = z_init.to_vec();
    let mut run = Adversarial {
        halted,
        plan: plan0,
        collision: vec![None; b],
        iters_used: vec![0; b],
        last_states: batch.future_states.clone(),
        z: z.clone(),
    };
    let mut adam = HostAdam::new(z.len(), attack_cfg.adv_lr);
    // decoding and the loss run on the scenes still being optimized only: once a scene stops
    // (collided or its planner failed) it leaves the batch (a setup built on the rest)
    let mut active =
        if run.halted.iter().all(Option::is_none) || run.halted.iter().all(Option::is_some) {
            SceneSubset::full(setup)
        } else {
            SceneSubset::of(
                setup,
                planners.scenes,
                (0..b).filter(|&bi| run.halted[bi].is_none()).collect(),
            )
        };
    progress.start("adversarial", iters as u64);
    for it in 0..=iters {
        let cur = active.setup(setup);
        let (zt, d) = cur.decode(&active.gather(&z, n, l));
        let states = active.spread(cur.host_states(&d), b);
        let need: Vec<bool> =
            (0..b).map(|bi| run.halted[bi].is_none() && run.collision[bi].is_none()).collect();
        if planners.closed_loop && it > 0 {
            let futures = (0..b).map(|bi| states[bi].as_ref().filter(|_| need[bi])).collect();
            for (bi, result) in planners.roll(setup, futures).into_iter().enumerate() {
                match result {
                    Some(Ok(p)) => run.plan[bi] = Some(p),
                    Some(Err(e)) => run.halted[bi] = Some(Halted::failed(e)),
                    None => {}
                }
            }
        }
        for bi in (0..b).filter(|&bi| need[bi] && run.halted[bi].is_none()) {
            let decoded = states[bi].as_ref().expect("a running scene is active");
            for (slot, s) in decoded.iter().enumerate() {
                run.last_states[bi][slot].clone_from(s);
            }
            run.iters_used[bi] = it;
            if let Some(c) = run.plan[bi].as_ref().and_then(|p| collision_of(setup, bi, p, decoded))
            {
                run.collision[bi] = Some(c);
                run.z[bi * n * l..(bi + 1) * n * l]
                    .copy_from_slice(&z[bi * n * l..(bi + 1) * n * l]);
            }
        }
        let running: Vec<bool> =
            (0..b).map(|bi| run.halted[bi].is_none() && run.collision[bi].is_none()).collect();
        if it == iters || !running.iter().any(|&r| r) {
            break;
        }
        let cur_states: Vec<Vec<Vec<State>>> =
            active.scenes.iter().map(|&bi| states[bi].clone().expect("active")).collect();
        let cur_plan: Vec<Option<Vec<State>>> =
            active.scenes.iter().map(|&bi| run.plan[bi].clone()).collect();
        let cur_running: Vec<bool> = active.scenes.iter().map(|&bi| running[bi]).collect();
        let objective = Objective {
            setup: cur,
            attack_cfg,
            masks: Masks::new(cur),
            z_init: tensor(active.gather(z_init, n, l), [cur.rows(), l], &setup.dev),
        };
        let loss = objective.loss(&zt, &d, &cur_states, &cur_plan, &cur_running);
        let g =
            active.scatter(&to_vec(zt.grad(&loss.backward()).expect("z has a gradient")), b, n, l);
        let mask: Vec<f32> = (0..b * n * l)
            .map(|k| if running[k / (n * l)] { batch.valid[k / l] } else { 0.0 })
            .collect();
        adam.step(&mut z, &g, &mask);
        if cur_running.iter().any(|r| !r) {
            active =
                SceneSubset::of(setup, planners.scenes, (0..b).filter(|&bi| running[bi]).collect());
        }
        progress.inc(1);
    }
    progress.finish();
    for bi in (0..b).filter(|&bi| run.collision[bi].is_none()) {
        run.z[bi * n * l..(bi + 1) * n * l].copy_from_slice(&z[bi * n * l..(bi + 1) * n * l]);
    }
    run
}
