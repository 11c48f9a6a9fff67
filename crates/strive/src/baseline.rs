//! The Bicycle baseline of Table 4.2 (in the spirit of AdvSim): one pre-chosen adversary's
//! control profile (acceleration and steering rate per step) is optimized directly through the
//! kinematic bicycle model, without the learned traffic model, under collision penalties with
//! the other (recorded) vehicles and the map and an acceleration regularizer. Open-loop
//! planners give exact gradients; a closed-loop planner is re-rolled for central finite
//! differences of every control (two rollouts per parameter per iteration).
//!
//! The adversary is the vehicle that passes the feasibility test and comes closest to the
//! planner's initial rollout. For usefulness and plausibility the finished scenario is then
//! fitted with the traffic model (its NLL) and given to the same solution optimization as STRIVE.

use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec};
use motionkit_core::optim::HostAdam;
use motionkit_core::progress::Progress;
use motionkit_data::roadnet::MapRaster;
use motionkit_data::traffic::TrafficScene;

use crate::attack::adversarial::PlannerSet;
use crate::attack::feasibility::{attack_mask, feasible};
use crate::attack::fit::{fit, solution_ok, solve};
use crate::attack::planning::{Rollout, collision_of};
use crate::attack::setup::Setup;
use crate::attack::{AttackConfig, Job};
use crate::batch::Batch;
use crate::collision::{env_penalty, env_targets, vehicle_penalty};
use crate::losses::{softmin_weights, upsample_poses};
use crate::planner::State;
use crate::scenario::{Collision, Halted, Scenario, SceneResult, Solution};
use motionkit_core::bicycle::{BikeTensor, bicycle_states};

/// Weight of the acceleration regularizer (mean squared control).
pub const W_ACCEL: f64 = 0.1;
/// Finite-difference step for closed-loop planners.
pub const FD_STEP: f64 = 0.05;

/// The optimization problem of a batch: each scene's adversary slot and the fixed rest.
struct Problem {
    b: usize,
    n: usize,
    t: usize,
    adversary: Vec<usize>,
    /// `[B, N, T, 4]` others' recorded futures (scene frame) as `(x, y, cos, sin)`.
    others: Vec<f32>,
    /// `[B, N, 1, 1]` one-hot adversary slot.
    onehot: Vec<f32>,
    /// The adversaries' bicycle states at the last past frame: x, y, h, s, k.
    init: [Vec<f32>; 5],
    length: Vec<f32>,
}

impl Problem {
    fn new(batch: &Batch, recorded: &[Vec<Vec<State>>], adversary: Vec<usize>) -> Problem {
        let (b, n, t) = (batch.b, batch.n, batch.future);
        let mut others = vec![0.0f32; b * n * t * 4];
        let mut onehot = vec![0.0f32; b * n];
        let mut init: [Vec<f32>; 5] = Default::default();
        let mut length = vec![];
        for bi in 0..b {
            for i in 0..n {
                for k in 0..t {
                    let s = recorded[bi][i][k];
                    let o = ((bi * n + i) * t + k) * 4;
                    others[o..o + 4].copy_from_slice(&[
                        s[0] as f32,
                        s[1] as f32,
                        s[2].cos() as f32,
                        s[2].sin() as f32,
                    ]);
                }
            }
            onehot[bi * n + adversary[bi]] = 1.0;
            let s0 = batch.init_state(bi, adversary[bi]);
            for (k, v) in [s0.x, s0.y, s0.h, s0.s, s0.k].into_iter().enumerate() {
                init[k].push(v as f32);
            }
            length.push(batch.length(bi, adversary[bi]).max(1.0) as f32);
        }
        Problem { b, n, t, adversary, others, onehot, init, length }
    }

    /// `[B, T, 4]` adversary states of `controls` `[B, T, 2]`.
    fn roll(&self, controls: Tensor<3>, dt: f64, dev: &Device) -> Tensor<3> {
        let t1 = |v: &Vec<f32>| tensor(v.clone(), [self.b], dev);
        let init = BikeTensor {
            x: t1(&self.init[0]),
            y: t1(&self.init[1]),
            h: t1(&self.init[2]),
            s: t1(&self.init[3]),
            k: t1(&self.init[4]),
        };
        bicycle_states(&init, controls, &t1(&self.length), dt)
    }

    fn loss(
        &self,
        controls: Tensor<3>,
        plan: &[Vec<State>],
        batch: &Batch,
        attack_cfg: &AttackConfig,
        dev: &Device,
    ) -> Tensor<1> {
        let (b, n, t) = (self.b, self.n, self.t);
        let st = self.roll(controls.clone(), batch.dt, dev);
        let pos = st.clone().narrow(2, 0, 2);
        let h = st.narrow(2, 2, 1);
        let adv = Tensor::cat(vec![pos.clone(), h.clone().cos(), h.sin()], 2).reshape([b, 1, t, 4]);
        let oh = tensor(self.onehot.clone(), [b, n, 1, 1], dev);
        let others = tensor(self.others.clone(), [b, n, t, 4], dev);
        let full = others * (-oh.clone() + 1.0) + adv * oh.clone();
        let l_adv = self.adversarial_term(pos, plan, dev) * attack_cfg.w_adv;
        let l_coll = self.collision_term(&full, batch, attack_cfg, dev) * attack_cfg.w_coll;
        let lw = tensor(batch.lw.clone(), [b, n, 2], dev);
        let maps: Vec<&MapRaster> = batch.maps.iter().map(|m| &m.raster).collect();
        let targets = env_targets(
            &to_vec(full.clone()),
            [b, n, t],
            &batch.frames,
            &maps,
            &batch.lw,
            &batch.valid,
        );
        let env = env_penalty(full.narrow(3, 0, 2), lw, &targets, dev); // [B, N]
        let l_env = (env * oh.reshape([b, n])).sum_dim(1).reshape([b]) * attack_cfg.w_env;
        let l_acc = controls.powi_scalar(2).mean_dim(2).mean_dim(1).reshape([b]) * W_ACCEL;
        (l_adv + l_coll + l_env + l_acc).sum()
    }

    /// `[B]` softmin-over-time squared distance of the adversary to the planner's rollout.
    fn adversarial_term(&self, pos: Tensor<3>, plan: &[Vec<State>], dev: &Device) -> Tensor<1> {
        let (b, t) = (self.b, self.t);
        let plan_v: Vec<f32> = plan
            .iter()
            .take(b)
            .flat_map(|p| p.iter().flat_map(|s| [s[0] as f32, s[1] as f32]))
            .collect();
        let d2 = (pos - tensor(plan_v, [b, t, 2], dev)).powi_scalar(2).sum_dim(2).reshape([b, t]);
        let host = to_vec(d2.clone());
        let weights: Vec<f32> = host
            .chunks(t)
            .flat_map(|row| {
                softmin_weights(&row.iter().map(|&x| (x as f64).sqrt()).collect::<Vec<_>>())
            })
            .map(|w| w as f32)
            .collect();
        (d2 * tensor(weights, [b, t], dev)).sum_dim(1).reshape([b])
    }

    /// `[B]` collisions of the adversary with the other non-ego vehicles, on 3x upsampled futures.
    fn collision_term(
        &self,
        full: &Tensor<4>,
        batch: &Batch,
        attack_cfg: &AttackConfig,
        dev: &Device,
    ) -> Tensor<1> {
        let (b, n) = (self.b, self.n);
        let mut pairs = vec![0.0f32; b * n * n];
        for bi in 0..b {
            let a = self.adversary[bi];
            for j in (1..n).filter(|&j| j != a && batch.is_valid(bi, j)) {
                pairs[(bi * n + a) * n + j] = 1.0;
                pairs[(bi * n + j) * n + a] = 1.0;
            }
        }
        let up = upsample_poses(full.clone());
        let vehicles =
            tensor(batch.valid.chunks(n).map(|c| c.iter().sum::<f32>()).collect(), [b], dev);
        let lw = tensor(batch.lw.clone(), [b, n, 2], dev);
        vehicle_penalty(
            up.clone().narrow(3, 0, 2),
            up.narrow(3, 2, 2),
            lw,
            tensor(pairs, [b, n, n], dev),
            vehicles,
            attack_cfg.coll_buffer,
        )
    }

    /// The recorded futures with each scene's adversary replaced by the rollout of `controls`.
    fn scene_states(
        &self,
        controls: &[f32],
        recorded: &[Vec<Vec<State>>],
        dt: f64,
        dev: &Device,
    ) -> Vec<Vec<Vec<State>>> {
        let (b, t) = (self.b, self.t);
        let st = to_vec(self.roll(tensor(controls.to_vec(), [b, t, 2], dev), dt, dev));
        let mut states = recorded.to_vec();
        for bi in 0..b {
            states[bi][self.adversary[bi]] = (0..t)
                .map(|k| {
                    let o = (bi * t + k) * 4;
                    [st[o] as f64, st[o + 1] as f64, st[o + 2] as f64, st[o + 3] as f64]
                })
                .collect();
        }
        states
    }
}

/// The adversary of each scene: the attacker slot whose recorded future comes closest to the
/// planner's initial rollout.
fn choose_adversaries(
    batch: &Batch,
    recorded: &[Vec<Vec<State>>],
    plan: &[Vec<State>],
) -> Vec<usize> {
    let (n, t) = (batch.n, batch.future);
    let mask = attack_mask(batch);
    (0..batch.b)
        .map(|bi| {
            let closest = |a: usize| {
                (0..t)
                    .map(|k| {
                        (recorded[bi][a][k][0] - plan[bi][k][0])
                            .hypot(recorded[bi][a][k][1] - plan[bi][k][1])
                    })
                    .fold(f64::INFINITY, f64::min)
            };
            (1..n)
                .filter(|&i| mask[bi * n + i] > 0.0)
                .min_by(|&i, &j| closest(i).total_cmp(&closest(j)))
                .unwrap_or(1.min(n - 1))
        })
        .collect()
}

/// The optimization state of a batch.
struct Search<'a> {
    problem: Problem,
    setup: &'a Setup<'a>,
    attack_cfg: &'a AttackConfig,
    recorded: Vec<Vec<Vec<State>>>,
    /// The planner's rollout in the unmodified scene.
    initial_plan: Vec<Option<Rollout>>,
    started: std::time::Instant,
    halted: Vec<Option<Halted>>,
    plan: Vec<Vec<State>>,
    collision: Vec<Option<Collision>>,
    iters_used: Vec<usize>,
}

impl Search<'_> {
    fn running(&self) -> Vec<bool> {
        (0..self.problem.b)
            .map(|bi| self.halted[bi].is_none() && self.collision[bi].is_none())
            .collect()
    }

    /// Exact gradient of the loss through the bicycle model (open-loop planners).
    fn gradient(&self, u: &[f32], dev: &Device) -> Vec<f32> {
        let (b, t) = (self.problem.b, self.problem.t);
        let ut = tensor(u.to_vec(), [b, t, 2], dev).require_grad();
        let loss =
            self.problem.loss(ut.clone(), &self.plan, &self.setup.batch, self.attack_cfg, dev);
        to_vec(ut.grad(&loss.backward()).expect("controls have a gradient"))
    }

    /// Central differences through the closed-loop planner, re-rolled for every perturbed
    /// control. The loss is a sum over scenes and control `k` moves every scene's: each
    /// scene's own term dominates its derivative, which is what the batch shares.
    fn fd_gradient(
        &self,
        u: &[f32],
        planners: &mut PlannerSet,
        running: &[bool],
        device: &Device,
    ) -> Vec<f32> {
        let (b, t) = (self.problem.b, self.problem.t);
        let batch = &self.setup.batch;
        let mut g = vec![0.0f32; u.len()];
        for k in 0..t * 2 {
            let mut values = [0.0f64; 2];
            for (si, sign) in [1.0f32, -1.0].iter().enumerate() {
                let mut up = u.to_vec();
                for bi in 0..b {
                    up[bi * t * 2 + k] += sign * FD_STEP as f32;
                }
                let states = self.problem.scene_states(&up, &self.recorded, batch.dt, device);
                let mut plan = self.plan.clone();
                let futures = (0..b).map(|bi| running[bi].then_some(&states[bi])).collect();
                for (bi, r) in planners.roll(self.setup, futures).into_iter().enumerate() {
                    if let Some(Ok(p)) = r {
                        plan[bi] = p;
                    }
                }
                values[si] = scalar(self.problem.loss(
                    tensor(up, [b, t, 2], device),
                    &plan,
                    batch,
                    self.attack_cfg,
                    device,
                ));
            }
            let d = ((values[0] - values[1]) / (2.0 * FD_STEP)) as f32;
            for bi in 0..b {
                g[bi * t * 2 + k] = d;
            }
        }
        g
    }

    /// Re-roll the closed-loop planner against the current adversaries and test for collisions.
    fn observe(&mut self, u: &[f32], planners: &mut PlannerSet, iteration: usize, dev: &Device) {
        let b = self.problem.b;
        let states = self.problem.scene_states(u, &self.recorded, self.setup.batch.dt, dev);
        if planners.closed_loop && iteration > 0 {
            let futures = self
                .running()
                .into_iter()
                .enumerate()
                .map(|(bi, r)| r.then_some(&states[bi]))
                .collect();
            for (bi, r) in planners.roll(self.setup, futures).into_iter().enumerate() {
                match r {
                    Some(Ok(p)) => self.plan[bi] = p,
                    Some(Err(e)) => self.halted[bi] = Some(Halted::failed(e)),
                    None => {}
                }
            }
        }
        for bi in 0..b {
            if self.halted[bi].is_some() || self.collision[bi].is_some() {
                continue;
            }
            self.iters_used[bi] = iteration;
            self.collision[bi] = collision_of(self.setup, bi, &self.plan[bi], &states[bi]);
        }
    }
}

/// Run the Bicycle baseline on one batch of scenes.
pub fn bicycle_batch(
    job: Job,
    scenes: &[&TrafficScene],
    seed: u64,
    progress: &mut dyn Progress,
) -> crate::Result<Vec<Scenario>> {
    let Job { model, cfg, attack_cfg, ds, device, .. } = job;
    let started = std::time::Instant::now();
    let dev = device.clone().autodiff();
    let setup = Setup::new(model, cfg, Batch::new(scenes, ds, cfg)?, &dev);
    let batch = &setup.batch;
    let (b, n, t) = (batch.b, batch.n, batch.future);
    let mut planners = job.planners(scenes);
    let feas =
        feasible(&setup, seed, attack_cfg.feasibility_samples, attack_cfg.feasibility_radius);
    let recorded = batch.future_states.clone();
    let plan0 = planners.roll(&setup, (0..b).map(|bi| feas[bi].then_some(&recorded[bi])).collect());
    let mut halted: Vec<Option<Halted>> = (0..b)
        .map(|bi| match (&plan0[bi], feas[bi]) {
            (_, false) => Some(Halted::filtered(
                "no moving vehicle in front comes within 10 m of the ego in 20 prior samples",
            )),
            (Some(Err(e)), _) => Some(Halted::failed(e.clone())),
            _ => None,
        })
        .collect();
    let plan: Vec<Vec<State>> = (0..b)
        .map(|bi| match &plan0[bi] {
            Some(Ok(p)) => p.clone(),
            _ => recorded[bi][0].clone(),
        })
        .collect();
    let adversary = choose_adversaries(batch, &recorded, &plan);
    let attackers = attack_mask(batch);
    for (bi, h) in halted.iter_mut().enumerate() {
        if h.is_none() && attackers[bi * n + adversary[bi]] == 0.0 {
            *h = Some(Halted::filtered("no vehicle in front of the ego to act as the adversary"));
        }
    }
    let problem = Problem::new(batch, &recorded, adversary);
    let mut search = Search {
        problem,
        setup: &setup,
        attack_cfg,
        recorded,
        initial_plan: plan0,
        started,
        halted,
        plan,
        collision: vec![None; b],
        iters_used: vec![0; b],
    };
    let mut u = vec![0.0f32; b * t * 2];
    let mut adam = HostAdam::new(u.len(), attack_cfg.adv_lr);
    let iters = if planners.closed_loop { attack_cfg.fd_iters } else { attack_cfg.adv_iters_open };
    progress.start("bicycle", iters as u64);
    for it in 0..=iters {
        search.observe(&u, &mut planners, it, &dev);
        let running = search.running();
        if it == iters || !running.iter().any(|&a| a) {
            break;
        }
        let mask: Vec<f32> =
            (0..b * t * 2).map(|k| if running[k / (t * 2)] { 1.0 } else { 0.0 }).collect();
        let g = if planners.closed_loop {
            search.fd_gradient(&u, &mut planners, &running, device)
        } else {
            search.gradient(&u, &dev)
        };
        adam.step(&mut u, &g, &mask);
        progress.inc(1);
    }
    progress.finish();
    let mut states = search.problem.scene_states(&u, &search.recorded, batch.dt, &dev);
    for bi in 0..b {
        states[bi][0] = search.plan[bi].clone();
    }
    Ok(finish(job, scenes, &search, &states, progress))
}

/// Fit the traffic model to the generated scenarios (their NLL, and the solution's starting
/// point), optimize solutions, and assemble the scenarios.
fn finish(
    job: Job,
    scenes: &[&TrafficScene],
    search: &Search,
    states: &[Vec<Vec<State>>],
    progress: &mut dyn Progress,
) -> Vec<Scenario> {
    let setup = search.setup;
    let batch = &setup.batch;
    let (b, n) = (batch.b, batch.n);
    let mut z = setup.post_mean_host.clone();
    let rows: Vec<f32> = (0..b * n)
        .map(|r| if search.collision[r / n].is_some() { batch.valid[r] } else { 0.0 })
        .collect();
    fit(setup, &mut z, states, &rows, &job.attack_cfg.init_fit());
    let nll = setup.prior_nll_host(&z);
    let colliding: Vec<bool> = search.collision.iter().map(|c| c.is_some()).collect();
    let solved = solve(setup, job.attack_cfg, &z, states, &colliding, progress);
    let seconds = search.started.elapsed().as_secs_f64() / b as f64;
    (0..b)
        .map(|bi| {
            let collision = search.collision[bi];
            let mut fut_init = search.recorded[bi].clone();
            if let Some(Ok(p)) = &search.initial_plan[bi] {
                fut_init[0] = p.clone();
            }
            let result = SceneResult {
                halted: search.halted[bi].as_ref(),
                collision,
                fut_init,
                fut_adv: search.halted[bi].is_none().then(|| states[bi].clone()),
                fut_internal_ego: None,
                solution: collision.map(|_| Solution {
                    futures: &solved.states[bi],
                    latents: &solved.z,
                    found: solution_ok(batch, bi, &solved.states[bi]),
                }),
                z_adv: collision.map(|_| z.as_slice()),
                z_prior: &setup.prior_mean_host,
                latent: setup.cfg.latent,
                nll_attacker: collision.map(|c| nll[bi * n + c.agent] as f64),
                adv_iters: search.iters_used[bi],
                seconds,
            };
            Scenario::assemble(scenes[bi], batch, bi, job.spec.name(), result)
        })
        .collect()
}
