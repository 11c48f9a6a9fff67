//! Adversarial scenario generation (Sec. 4.3.2) and solution optimization (Sec. 4.4.1).
//!
//! For a batch of scenes optimized together:
//! 1. Feasibility: 20 prior samples; a scene is kept if some non-ego vehicle that starts in
//!    front of the ego and moves (faster than 1 m/s at some future step of the sample) comes
//!    within 10 m of it in the future with drivable ground between.
//! 2. Initialization: posterior latents, refined by fitting the recorded futures (75 Adam
//!    iterations, lr 0.1, match weight 10) and, for a closed-loop planner, the ego's latent to
//!    the planner's rollout in the unmodified scene (100 more, lr 0.05).
//! 3. Adversarial optimization of every latent (non-ego vehicles and the planner's internal
//!    one): each iteration decodes the scene, re-rolls the real planner against the decoded
//!    non-ego futures (closed-loop planners every iteration, open-loop ones once), and
//!    minimizes `10 L_match + 2 L_adv + L_prior + L_init + 20 L_coll + 20 L_env` where
//!    `L_adv = sum_{i,t} delta_it d_it^2` with `delta` the softmin over non-ego vehicles (those
//!    starting behind the ego excluded) and time of the distance to the planner approximation,
//!    `gamma_i = 1 - sum_t delta_it` weighting prior (`gamma + 0.005 (1 - gamma)`) and init
//!    (`0.5 gamma + 0.05 (1 - gamma)`) losses and the penalty for colliding with the planner;
//!    non-ego vehicles are kept from colliding with each other (buffer 0.1 m) and the
//!    environment. A scene stops as soon as the real planner collides (box IoU > 0.02).
//! 4. Solution optimization on colliding scenes: the ego latent restarts from the prior mean
//!    and minimizes its collisions (weight 10, buffer 0.5 m), environment collisions (10) and
//!    `0.005` prior NLL while the others are held to their adversarial futures (match 10).
//!    A solution exists if the decoded ego neither collides nor leaves the road.

use std::path::PathBuf;
use std::time::Instant;

use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::collision::{env_collision, first_collision, vehicle_penalty};
use crate::model::{Decoded, Inputs, StriveConfig, TrafficModel};
use crate::planner::{Episode, EpisodeStart, Planner, PlannerSpec, State, Track};
use crate::train::{collision_traj, env_loss};

/// Iterations, learning rates and loss weights (defaults: the reference implementation's).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AttackConfig {
    pub feasibility_samples: usize,
    pub feasibility_radius: f64,
    pub init_iters: usize,
    pub init_lr: f64,
    pub init_planner_iters: usize,
    pub init_planner_lr: f64,
    /// Adversarial iterations for open-loop and closed-loop planners.
    pub adv_iters_open: usize,
    pub adv_iters_closed: usize,
    pub adv_lr: f64,
    pub sol_iters: usize,
    pub sol_lr: f64,
    /// Bicycle baseline against a closed-loop planner: finite-difference iterations.
    pub fd_iters: usize,
    pub w_match: f64,
    pub w_match_prior: f64,
    pub w_adv: f64,
    pub w_coll: f64,
    pub w_env: f64,
    pub coll_buffer: f64,
    pub sol_w_coll: f64,
    pub sol_w_env: f64,
    pub sol_w_prior: f64,
    pub sol_buffer: f64,
}

impl Default for AttackConfig {
    fn default() -> Self {
        AttackConfig {
            feasibility_samples: 20,
            feasibility_radius: 10.0,
            init_iters: 75,
            init_lr: 0.1,
            init_planner_iters: 100,
            init_planner_lr: 0.05,
            adv_iters_open: 300,
            adv_iters_closed: 200,
            adv_lr: 0.05,
            sol_iters: 200,
            sol_lr: 0.05,
            fd_iters: 20,
            w_match: 10.0,
            w_match_prior: 0.1,
            w_adv: 2.0,
            w_coll: 20.0,
            w_env: 20.0,
            coll_buffer: 0.1,
            sol_w_coll: 10.0,
            sol_w_env: 10.0,
            sol_w_prior: 0.005,
            sol_buffer: 0.5,
        }
    }
}

impl AttackConfig {
    /// Fewer optimization iterations (tests, quick looks): `frac` of each count, at least 2.
    /// The feasibility test keeps its 20 samples.
    pub fn scaled(frac: f64) -> AttackConfig {
        let d = AttackConfig::default();
        let s = |n: usize| ((n as f64 * frac).round() as usize).max(2);
        AttackConfig {
            init_iters: s(d.init_iters),
            init_planner_iters: s(d.init_planner_iters),
            adv_iters_open: s(d.adv_iters_open),
            adv_iters_closed: s(d.adv_iters_closed),
            sol_iters: s(d.sol_iters),
            fd_iters: s(d.fd_iters),
            ..d
        }
    }
}

/// One generated scenario, written as `scenarios/ID.json`.
///
/// Trajectories are `[vehicle][frame] = [x, y, heading, speed]` in the map frame (vehicle 0
/// is the ego, then the others nearest first); futures have 12 frames at 2 Hz after the
/// 4-frame past. Fields:
/// * `status`: `"collision"` (the planner collided), `"no_collision"`, `"filtered"` (failed
///   the feasibility test; not optimized) or `"failed"` (the planner failed; see `reason`);
/// * `fut_init`: recorded futures, the ego's being the planner's rollout in the unmodified scene;
/// * `fut_adv`: decoded adversarial futures of the others, and the real planner's rollout
///   against them for the ego; `fut_internal_ego`: the traffic model's approximation of the
///   planner (`Y-hat plan`);
/// * `fut_sol`: the solution (decoded ego future avoiding the collision, others held), or
///   null; `solution_found`;
/// * `attack_agt`: index of the vehicle the planner collided with; `attack_t`: future frame of
///   the first collision;
/// * `z_adv`, `z_sol`, `z_prior`: latents (`[vehicle][latent]`) after adversarial and solution
///   optimization and the prior means;
/// * `lw`, `sem` (`"car"`/`"truck"`), `vehicle_ids`; `seconds`: optimization time of its batch
///   divided by the batch size.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Scenario {
    pub id: String,
    pub map: String,
    pub planner: String,
    pub status: String,
    pub reason: Option<String>,
    pub dt: f64,
    #[serde(rename = "N")]
    pub n: usize,
    pub vehicle_ids: Vec<String>,
    pub lw: Vec<[f64; 2]>,
    pub sem: Vec<String>,
    pub past: Vec<Vec<State>>,
    pub fut_init: Vec<Vec<State>>,
    pub fut_adv: Option<Vec<Vec<State>>>,
    pub fut_internal_ego: Option<Vec<State>>,
    pub fut_sol: Option<Vec<Vec<State>>>,
    pub attack_agt: Option<usize>,
    pub attack_t: Option<usize>,
    pub solution_found: Option<bool>,
    pub z_adv: Option<Vec<Vec<f32>>>,
    pub z_sol: Option<Vec<Vec<f32>>>,
    pub z_prior: Vec<Vec<f32>>,
    /// `-log p(z)` of the attacker's latent under the learned prior (adversarial latents for
    /// STRIVE, latents fitted to the scenario for the Bicycle baseline).
    pub nll_attacker: Option<f64>,
    pub adv_iters: usize,
    pub seconds: f64,
}

impl Scenario {
    /// The vehicle metadata and past of scene slot `b` of a batch; optimization results unset.
    pub fn skeleton(sc: &TrafficScene, bt: &Batch, b: usize, planner: String, status: (String, Option<String>), fut_init: Vec<Vec<State>>, z_prior: Vec<Vec<f32>>) -> Scenario {
        let slots: Vec<usize> = bt.slots[b].iter().copied().filter(|&s| s != usize::MAX).collect();
        Scenario {
            id: sc.id.clone(),
            map: sc.map.clone(),
            planner,
            status: status.0,
            reason: status.1,
            dt: sc.dt,
            n: slots.len(),
            vehicle_ids: slots.iter().map(|&s| sc.vehicles[s].id.clone()).collect(),
            lw: slots.iter().map(|&s| [sc.vehicles[s].length, sc.vehicles[s].width]).collect(),
            sem: slots.iter().map(|&s| format!("{:?}", sc.vehicles[s].class).to_lowercase()).collect(),
            past: slots.iter().map(|&s| sc.vehicles[s].states[..sc.past].to_vec()).collect(),
            fut_init,
            fut_adv: None,
            fut_internal_ego: None,
            fut_sol: None,
            attack_agt: None,
            attack_t: None,
            solution_found: None,
            z_adv: None,
            z_sol: None,
            z_prior,
            nll_attacker: None,
            adv_iters: 0,
            seconds: 0.0,
        }
    }
}

/// Adam on host vectors (the latents are small).
pub(crate) struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    lr: f64,
}

impl Adam {
    pub(crate) fn new(n: usize, lr: f64) -> Adam {
        Adam { m: vec![0.0; n], v: vec![0.0; n], t: 0, lr }
    }
    pub(crate) fn step(&mut self, x: &mut [f32], g: &[f32], mask: &[f32]) {
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..x.len() {
            if mask[i] == 0.0 || !g[i].is_finite() {
                continue;
            }
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
            x[i] -= (self.lr as f32) * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

/// The model-side state of a batch under optimization.
pub struct Setup<'a> {
    pub model: &'a TrafficModel,
    pub cfg: &'a StriveConfig,
    pub batch: Batch,
    pub inp: Inputs,
    pub ctx: Tensor<3>,
    pub prior_mean: Tensor<2>,
    pub prior_logvar: Tensor<2>,
    pub prior_mean_host: Vec<f32>,
    pub post_mean_host: Vec<f32>,
    pub dev: Device,
}

impl<'a> Setup<'a> {
    pub fn new(model: &'a TrafficModel, cfg: &'a StriveConfig, batch: Batch, dev: &Device) -> Setup<'a> {
        let inp = Inputs::new(&batch, cfg, dev, None);
        let ctx = model.context(&inp).detach();
        let p = model.prior(&ctx, &inp, cfg);
        let q = model.posterior(&ctx, &inp, cfg);
        let prior_mean = p.mean.detach();
        let prior_logvar = p.logvar.detach();
        Setup {
            prior_mean_host: to_vec(prior_mean.clone()),
            post_mean_host: to_vec(q.mean.detach()),
            model,
            cfg,
            batch,
            inp,
            ctx,
            prior_mean,
            prior_logvar,
            dev: dev.clone(),
        }
    }

    pub fn rows(&self) -> usize {
        self.batch.b * self.batch.n
    }

    /// Decode host latents into a differentiable z and trajectories.
    pub fn decode(&self, z: &[f32]) -> (Tensor<2>, Decoded) {
        let zt = tensor(z.to_vec(), [self.rows(), self.cfg.latent], &self.dev).require_grad();
        let d = self.model.decode(&self.ctx, zt.clone(), &self.inp, self.cfg, self.batch.future);
        (zt, d)
    }

    /// `-log p(z_i)` per vehicle, `[B, N]`.
    pub fn prior_nll(&self, z: &Tensor<2>) -> Tensor<2> {
        let g = motionkit_core::dist::DiagGaussian::new(self.prior_mean.clone(), self.prior_logvar.clone());
        (-g.log_prob(z.clone())).reshape([self.batch.b, self.batch.n])
    }

    /// Host trajectories `[b][i][t]` of decoded states (scene frame).
    pub fn host_states(&self, d: &Decoded) -> Vec<Vec<Vec<State>>> {
        let v = to_vec(d.states.clone());
        let (b, n, t) = (self.batch.b, self.batch.n, self.batch.future);
        (0..b)
            .map(|bi| {
                (0..n)
                    .map(|i| {
                        (0..t)
                            .map(|k| {
                                let o = ((bi * n + i) * t + k) * 4;
                                [v[o] as f64, v[o + 1] as f64, v[o + 2] as f64, v[o + 3] as f64]
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect()
    }

    /// `[B, N, T, 4]` tensor of host scene-frame targets `(x, y, cos h, sin h)`.
    pub(crate) fn target_tensor(&self, traj: &[Vec<Vec<State>>]) -> Tensor<4> {
        let (b, n, t) = (self.batch.b, self.batch.n, self.batch.future);
        let mut v = Vec::with_capacity(b * n * t * 4);
        for bi in 0..b {
            for i in 0..n {
                for k in 0..t {
                    let s = traj[bi][i][k];
                    v.extend_from_slice(&[s[0] as f32, s[1] as f32, s[2].cos() as f32, s[2].sin() as f32]);
                }
            }
        }
        tensor(v, [b, n, t, 4], &self.dev)
    }

    /// Per-vehicle squared error `[B, N]` of decoded trajectories to targets (positions in m,
    /// heading vectors), mean over time.
    pub(crate) fn match_err(&self, d: &Decoded, target: &Tensor<4>) -> Tensor<2> {
        let (b, n) = (self.batch.b, self.batch.n);
        (d.xycs() - target.clone()).powi_scalar(2).sum_dim(3).mean_dim(2).reshape([b, n])
    }
}

pub(crate) fn mask_tensor(v: Vec<f32>, b: usize, n: usize, dev: &Device) -> Tensor<2> {
    tensor(v, [b, n], dev)
}

/// Build the planner episode of scene `b` with the others' futures `others_future` (scene
/// frame, per slot).
pub(crate) fn episode(setup: &Setup, scenes: &[&TrafficScene], ds: &TrafficDataset, b: usize, others_future: &[Vec<State>]) -> Episode {
    let bt = &setup.batch;
    let sc = scenes[b];
    let mut others = vec![];
    for i in 1..bt.n {
        if !bt.is_valid(b, i) {
            continue;
        }
        let v = &sc.vehicles[bt.slots[b][i]];
        let mut states = v.states[..sc.past].to_vec();
        states.extend(bt.to_world(b, &others_future[i]));
        others.push(Track { id: v.id.clone(), lw: (v.length, v.width), states });
    }
    Episode { start: EpisodeStart::for_scene(sc, bt.maps[b].clone(), &ds.dir.join("maps")), past: sc.past, others }
}

/// Roll every scene's planner (in parallel); results in the scene frame.
pub(crate) fn roll_planners(planners: &mut [Box<dyn Planner>], eps: Vec<Option<Episode>>, setup: &Setup) -> Vec<Option<Result<Vec<State>, String>>> {
    let res: Vec<Option<Result<Vec<State>, String>>> = planners
        .par_iter_mut()
        .zip(eps.into_par_iter())
        .map(|(p, e)| e.map(|e| crate::planner::run(p.as_mut(), &e).map_err(|x| x.to_string())))
        .collect();
    res.into_iter().enumerate().map(|(b, r)| r.map(|r| r.map(|t| setup.batch.to_scene(b, &t)))).collect()
}

/// Which non-ego slots can attack: valid, not starting behind the ego.
pub(crate) fn attack_mask(bt: &Batch) -> Vec<f32> {
    let mut m = vec![0.0; bt.b * bt.n];
    for b in 0..bt.b {
        for i in 1..bt.n {
            if bt.is_valid(b, i) && bt.past_states[b][i][bt.past - 1][0] >= 0.0 {
                m[b * bt.n + i] = 1.0;
            }
        }
    }
    m
}

/// Feasibility test (step 1) for every scene of the batch.
pub(crate) fn feasible(setup: &Setup, rng: &mut Rng, samples: usize, radius: f64) -> Vec<bool> {
    let bt = &setup.batch;
    let (b, n) = (bt.b, bt.n);
    let amask = attack_mask(bt);
    let mut ok = vec![false; b];
    let std: Vec<f32> = to_vec((setup.prior_logvar.clone() * 0.5).exp());
    for _ in 0..samples {
        let z: Vec<f32> = setup.prior_mean_host.iter().zip(&std).map(|(m, s)| m + s * rng.normal() as f32).collect();
        let zt = tensor(z, [setup.rows(), setup.cfg.latent], &setup.dev);
        let d = setup.model.decode(&setup.ctx, zt, &setup.inp, setup.cfg, bt.future);
        let st = setup.host_states(&d);
        for bi in 0..b {
            if ok[bi] {
                continue;
            }
            for i in 1..n {
                // in front of the ego and moving at some point (not parked)
                if amask[bi * n + i] == 0.0 || st[bi][i].iter().all(|s| s[3] < 1.0) {
                    continue;
                }
                for t in 0..bt.future {
                    let (e, a) = (st[bi][0][t], st[bi][i][t]);
                    if (e[0] - a[0]).hypot(e[1] - a[1]) <= radius && drivable_between(bt, bi, e, a) {
                        ok[bi] = true;
                        break;
                    }
                }
                if ok[bi] {
                    break;
                }
            }
        }
    }
    ok
}

pub(crate) fn drivable_between(bt: &Batch, b: usize, p: State, q: State) -> bool {
    let map = &bt.maps[b].raster;
    (0..=10).all(|k| {
        let u = k as f64 / 10.0;
        let w = bt.frames[b].apply([p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]);
        map.drivable(w)
    })
}

/// Fit latents to target trajectories (`w_match` squared error, `w_prior` prior NLL) for
/// `iters` Adam steps on the rows where `mask` is 1.
pub(crate) fn fit(setup: &Setup, z: &mut [f32], targets: &[Vec<Vec<State>>], row_mask: &[f32], iters: usize, lr: f64, w_match: f64, w_prior: f64) {
    let tt = setup.target_tensor(targets);
    let l = setup.cfg.latent;
    let mask: Vec<f32> = row_mask.iter().flat_map(|&m| std::iter::repeat_n(m, l)).collect();
    let valid = setup.inp.valid.clone() * mask_tensor(row_mask.to_vec(), setup.batch.b, setup.batch.n, &setup.dev);
    let mut adam = Adam::new(z.len(), lr);
    for _ in 0..iters {
        let (zt, d) = setup.decode(z);
        let e = setup.match_err(&d, &tt) * w_match + setup.prior_nll(&zt) * w_prior;
        let loss = (e * valid.clone()).sum();
        let g = to_vec(zt.grad(&loss.backward()).expect("z has a gradient"));
        adam.step(z, &g, &mask);
    }
}

/// Planner-side quantities of a finished rollout.
pub(crate) fn collision_of(setup: &Setup, b: usize, plan: &[State], others: &[Vec<State>]) -> Option<(usize, usize)> {
    let bt = &setup.batch;
    let elw = (bt.length(b, 0), bt.width(b, 0));
    let mut best: Option<(usize, usize)> = None;
    for i in 1..bt.n {
        if !bt.is_valid(b, i) {
            continue;
        }
        if let Some(t) = first_collision(plan, elw, &others[i], (bt.length(b, i), bt.width(b, i)))
            && best.is_none_or(|(_, bt_)| t < bt_)
        {
            best = Some((i, t));
        }
    }
    best
}

pub struct AttackOutcome {
    pub scenarios: Vec<Scenario>,
}

/// What an attack run works with: the traffic model, the settings, the data and the planner.
#[derive(Clone, Copy)]
pub struct Job<'a> {
    pub model: &'a TrafficModel,
    pub cfg: &'a StriveConfig,
    pub acfg: &'a AttackConfig,
    pub ds: &'a TrafficDataset,
    pub spec: &'a PlannerSpec,
    pub device: &'a Device,
}

/// Run the whole pipeline on `scenes` (one optimization batch).
pub fn attack_batch(job: Job, scenes: &[&TrafficScene], seed: u64, progress: &mut dyn Progress) -> crate::Result<AttackOutcome> {
    let Job { model, cfg, acfg, ds, spec, device } = job;
    // 1. feasibility on the whole batch; only the scenes that pass are optimized (together)
    let t0 = Instant::now();
    let dev = device.clone().autodiff();
    let setup = Setup::new(model, cfg, Batch::new(scenes, ds, cfg)?, &dev);
    let mut rng = Rng::derive(seed, 4242);
    let feas = feasible(&setup, &mut rng, acfg.feasibility_samples, acfg.feasibility_radius);
    let kept: Vec<&TrafficScene> = scenes.iter().zip(&feas).filter(|(_, f)| **f).map(|(s, _)| *s).collect();
    let feas_secs = t0.elapsed().as_secs_f64() / scenes.len() as f64;
    if kept.len() == scenes.len() {
        // every scene goes on: optimize with the setup (map encodings, prior) already built
        let mut out = attack_feasible(job, scenes, setup, progress)?;
        out.scenarios.iter_mut().for_each(|s| s.seconds += feas_secs);
        return Ok(out);
    }
    let mut inner = if kept.is_empty() { vec![] } else { attack_feasible(job, &kept, Setup::new(model, cfg, Batch::new(&kept, ds, cfg)?, &dev), progress)?.scenarios }.into_iter();
    let mut out = vec![];
    for (bi, f) in feas.iter().enumerate() {
        if *f {
            let mut s = inner.next().expect("one result per kept scene");
            s.seconds += feas_secs;
            out.push(s);
        } else {
            let sc = scenes[bi];
            let bt = &setup.batch;
            let fut_init = (0..bt.slots[bi].iter().filter(|&&s| s != usize::MAX).count()).map(|i| bt.to_world(bi, &bt.future_states[bi][i])).collect();
            let l = cfg.latent;
            let zp = (0..bt.n).filter(|&i| bt.is_valid(bi, i)).map(|i| setup.prior_mean_host[(bi * bt.n + i) * l..(bi * bt.n + i + 1) * l].to_vec()).collect();
            let reason = "no vehicle that starts in front of the ego and moves comes within 10 m of it in the prior samples".to_string();
            let mut s = Scenario::skeleton(sc, bt, bi, spec.name(), ("filtered".into(), Some(reason)), fut_init, zp);
            s.seconds = feas_secs;
            out.push(s);
        }
    }
    Ok(AttackOutcome { scenarios: out })
}

/// Steps 2-4 on scenes that passed the feasibility test, optimized together; `setup` is
/// built on exactly these scenes.
fn attack_feasible(job: Job, scenes: &[&TrafficScene], setup: Setup, progress: &mut dyn Progress) -> crate::Result<AttackOutcome> {
    let Job { cfg, acfg, ds, spec, .. } = job;
    let t0 = Instant::now();
    let dev = setup.dev.clone();
    let bt = &setup.batch;
    let (b, n, l) = (bt.b, bt.n, cfg.latent);
    let mut planners: Vec<Box<dyn Planner>> = (0..b).map(|_| spec.build()).collect();
    let closed = planners[0].closed_loop();
    let mut status: Vec<Option<(String, Option<String>)>> = vec![None; b];
    let recorded: Vec<Vec<Vec<State>>> = bt.future_states.clone();
    // initial planner rollout in the unmodified scene
    let eps: Vec<Option<Episode>> = (0..b).map(|bi| status[bi].is_none().then(|| episode(&setup, scenes, ds, bi, &recorded[bi]))).collect();
    let plan0 = roll_planners(&mut planners, eps, &setup);
    let mut init_targets = recorded.clone();
    for bi in 0..b {
        match &plan0[bi] {
            Some(Ok(p)) => init_targets[bi][0] = p.clone(),
            Some(Err(e)) => status[bi] = Some(("failed".into(), Some(e.clone()))),
            None => {}
        }
    }
    let active = |status: &[Option<(String, Option<String>)>]| -> Vec<f32> {
        (0..b * n).map(|r| if status[r / n].is_none() && bt.valid[r] > 0.0 { 1.0 } else { 0.0 }).collect()
    };
    // 2. initialization
    let mut z = setup.post_mean_host.clone();
    progress.start("init", (acfg.init_iters + if closed { acfg.init_planner_iters } else { 0 }) as u64);
    let rows = active(&status);
    fit(&setup, &mut z, &recorded, &rows, acfg.init_iters, acfg.init_lr, acfg.w_match, 0.0);
    progress.inc(acfg.init_iters as u64);
    if closed {
        let ego_rows: Vec<f32> = (0..b * n).map(|r| if r % n == 0 { rows[r] } else { 0.0 }).collect();
        fit(&setup, &mut z, &init_targets, &ego_rows, acfg.init_planner_iters, acfg.init_planner_lr, acfg.w_match, 0.0);
        progress.inc(acfg.init_planner_iters as u64);
    }
    progress.finish();
    let z_init = z.clone();
    let z_init_t = tensor(z_init.clone(), [b * n, l], &dev);
    // 3. adversarial optimization
    let iters = if closed { acfg.adv_iters_closed } else { acfg.adv_iters_open };
    let amask = attack_mask(bt);
    let amask_t = mask_tensor(amask.clone(), b, n, &dev);
    let nonego: Vec<f32> = (0..b * n).map(|r| if r % n != 0 { bt.valid[r] } else { 0.0 }).collect();
    let nonego_t = mask_tensor(nonego.clone(), b, n, &dev);
    let mut pair_nonego = vec![0.0; b * n * n];
    for bi in 0..b {
        for i in 1..n {
            for j in 1..n {
                if i != j && bt.is_valid(bi, i) && bt.is_valid(bi, j) {
                    pair_nonego[(bi * n + i) * n + j] = 1.0;
                }
            }
        }
    }
    let pair_nonego_t = tensor(pair_nonego, [b, n, n], &dev);
    let nv = setup.inp.valid.clone().sum_dim(1).reshape([b]);
    let mut adam = Adam::new(z.len(), acfg.adv_lr);
    let mut plan: Vec<Option<Vec<State>>> = (0..b).map(|bi| match &plan0[bi] { Some(Ok(p)) => Some(p.clone()), _ => None }).collect();
    let mut done: Vec<Option<(usize, usize)>> = vec![None; b];
    let mut iters_used = vec![0usize; b];
    let mut last_states: Vec<Vec<Vec<State>>> = recorded.clone();
    let mut z_at_done = z.clone();
    progress.start("adversarial", iters as u64);
    for it in 0..=iters {
        let (zt, d) = setup.decode(&z);
        let states = setup.host_states(&d);
        // re-roll the planner against the decoded others (closed loop) and test success
        let need: Vec<bool> = (0..b).map(|bi| status[bi].is_none() && done[bi].is_none()).collect();
        if closed && it > 0 {
            let eps: Vec<Option<Episode>> = (0..b).map(|bi| need[bi].then(|| episode(&setup, scenes, ds, bi, &states[bi]))).collect();
            let res = roll_planners(&mut planners, eps, &setup);
            for bi in 0..b {
                match &res[bi] {
                    Some(Ok(p)) => plan[bi] = Some(p.clone()),
                    Some(Err(e)) => status[bi] = Some(("failed".into(), Some(e.clone()))),
                    None => {}
                }
            }
        }
        for bi in 0..b {
            if need[bi] && status[bi].is_none() {
                last_states[bi] = states[bi].clone();
                iters_used[bi] = it;
                if let Some(p) = &plan[bi]
                    && let Some(c) = collision_of(&setup, bi, p, &states[bi])
                {
                    done[bi] = Some(c);
                    z_at_done[bi * n * l..(bi + 1) * n * l].copy_from_slice(&z[bi * n * l..(bi + 1) * n * l]);
                }
            }
        }
        if it == iters || (0..b).all(|bi| status[bi].is_some() || done[bi].is_some()) {
            break;
        }
        // losses
        let mut plan_host: Vec<Vec<Vec<State>>> = states.clone();
        for bi in 0..b {
            if let Some(p) = &plan[bi] {
                plan_host[bi][0] = p.clone();
            }
        }
        let plan_t = setup.target_tensor(&plan_host);
        let ego_mask: Vec<f32> = (0..b * n).map(|r| if r % n == 0 && need[r / n] && status[r / n].is_none() { 1.0 } else { 0.0 }).collect();
        let run_t = mask_tensor((0..b * n).map(|r| if need[r / n] && status[r / n].is_none() { 1.0 } else { 0.0 }).collect(), b, n, &dev);
        let ego_t = mask_tensor(ego_mask, b, n, &dev);
        let nll = setup.prior_nll(&zt);
        let l_match = (setup.match_err(&d, &plan_t) * acfg.w_match + nll.clone() * acfg.w_match_prior) * ego_t.clone();
        // softmin weights over (non-ego attacker, t) of the distance to the planner approximation (host)
        let t_len = bt.future;
        let mut delta = vec![0.0f32; b * n * t_len];
        let mut gamma = vec![1.0f32; b * n];
        for bi in 0..b {
            let mut ws = vec![];
            for i in 1..n {
                if amask[bi * n + i] == 0.0 {
                    continue;
                }
                for t in 0..t_len {
                    let (e, a) = (states[bi][0][t], states[bi][i][t]);
                    ws.push((i, t, (e[0] - a[0]).hypot(e[1] - a[1])));
                }
            }
            let m = ws.iter().map(|w| w.2).fold(f64::INFINITY, f64::min);
            let tot: f64 = ws.iter().map(|w| (-(w.2 - m)).exp()).sum();
            for (i, t, dd) in ws {
                let w = ((-(dd - m)).exp() / tot) as f32;
                delta[(bi * n + i) * t_len + t] = w;
                gamma[bi * n + i] -= w;
            }
        }
        let delta_t = tensor(delta, [b, n, t_len], &dev);
        let pos = d.states.clone().narrow(3, 0, 2);
        let ego_pos = pos.clone().narrow(1, 0, 1);
        let d2 = (pos - ego_pos).powi_scalar(2).sum_dim(3).reshape([b, n, t_len]);
        let l_adv = (d2 * delta_t).sum_dim(2).reshape([b, n]) * amask_t.clone() * acfg.w_adv;
        let gamma_t = mask_tensor(gamma.clone(), b, n, &dev).clamp(0.0, 1.0);
        let w_prior = gamma_t.clone() + (-gamma_t.clone() + 1.0) * 0.005;
        let w_init = gamma_t.clone() * 0.5 + (-gamma_t.clone() + 1.0) * 0.05;
        let dz = (zt.clone() - z_init_t.clone()).powi_scalar(2).sum_dim(1).reshape([b, n]);
        let nv_nonego = nonego_t.clone().sum_dim(1).clamp_min(1.0); // [B, 1]
        let l_prior = (nll * w_prior + dz * w_init) * nonego_t.clone() / nv_nonego.clone();
        let traj = collision_traj(&d, &setup.inp);
        let tpos = traj.clone().narrow(3, 0, 2);
        let tdir = traj.clone().narrow(3, 2, 2);
        let l_coll = vehicle_penalty(tpos.clone(), tdir.clone(), setup.inp.lw.clone(), pair_nonego_t.clone(), nv.clone(), acfg.coll_buffer) * acfg.w_coll;
        // non-adversaries (gamma near 1) should not hit the planner approximation
        let mut pe = vec![0.0f32; b * n * n];
        for bi in 0..b {
            for i in 1..n {
                if bt.is_valid(bi, i) {
                    let g = gamma[bi * n + i].clamp(0.0, 1.0);
                    pe[(bi * n) * n + i] = g;
                    pe[(bi * n + i) * n] = g;
                }
            }
        }
        let l_ego = vehicle_penalty(tpos, tdir, setup.inp.lw.clone(), tensor(pe, [b, n, n], &dev), nv.clone(), acfg.coll_buffer) * acfg.w_coll;
        let l_env = env_loss(&traj, &setup.inp, bt) * nonego_t.clone() / nv_nonego * acfg.w_env;
        let per_scene = (l_match + l_adv + l_prior + l_env).sum_dim(1).reshape([b]) + l_coll + l_ego;
        let loss = (per_scene * run_t.clone().narrow(1, 0, 1).reshape([b])).sum();
        let g = to_vec(zt.grad(&loss.backward()).expect("z has a gradient"));
        let mask: Vec<f32> = (0..b * n * l).map(|k| if need[k / (n * l)] && status[k / (n * l)].is_none() { bt.valid[k / l] } else { 0.0 }).collect();
        adam.step(&mut z, &g, &mask);
        progress.inc(1);
    }
    progress.finish();
    // scenes that never collided keep their final latents
    for bi in 0..b {
        if done[bi].is_none() {
            z_at_done[bi * n * l..(bi + 1) * n * l].copy_from_slice(&z[bi * n * l..(bi + 1) * n * l]);
        }
    }
    let z_adv = z_at_done.clone();
    // the planner approximation at the adversarial latents
    let (_, d_adv) = setup.decode(&z_adv);
    let adv_states = setup.host_states(&d_adv);
    // 4. solution optimization on colliding scenes
    let colliding: Vec<bool> = done.iter().map(|d| d.is_some()).collect();
    let (z_sol, sol_states) = solve(&setup, acfg, &z_adv, &adv_states, &colliding, progress);
    let nll_adv = {
        let zt = tensor(z_adv.clone(), [b * n, l], &dev);
        to_vec(setup.prior_nll(&zt))
    };
    let secs = t0.elapsed().as_secs_f64() / b as f64;
    // assemble
    let mut out = vec![];
    for bi in 0..b {
        let sc = scenes[bi];
        let slots: Vec<usize> = bt.slots[bi].iter().copied().filter(|&s| s != usize::MAX).collect();
        let nv_b = slots.len();
        let world = |tr: &Vec<Vec<State>>| -> Vec<Vec<State>> { (0..nv_b).map(|i| bt.to_world(bi, &tr[i])).collect() };
        let zrows = |zz: &[f32]| -> Vec<Vec<f32>> { (0..nv_b).map(|i| zz[(bi * n + i) * l..(bi * n + i + 1) * l].to_vec()).collect() };
        let (st, reason) = match &status[bi] {
            Some((s, r)) => (s.clone(), r.clone()),
            None => (if done[bi].is_some() { "collision".to_string() } else { "no_collision".to_string() }, None),
        };
        let optimized = status[bi].is_none();
        let mut fut_init = world(&init_targets[bi]);
        if plan0[bi].is_none() {
            fut_init[0] = sc.vehicles[sc.ego].states[sc.past..].to_vec();
        }
        let fut_adv = optimized.then(|| {
            let mut f = world(&last_states[bi]);
            if let Some(p) = &plan[bi] {
                f[0] = bt.to_world(bi, p);
            }
            f
        });
        let mut s = Scenario::skeleton(sc, bt, bi, spec.name(), (st, reason), fut_init, zrows(&setup.prior_mean_host));
        s.fut_adv = fut_adv;
        s.fut_internal_ego = optimized.then(|| bt.to_world(bi, &adv_states[bi][0]));
        s.fut_sol = done[bi].map(|_| world(&sol_states[bi]));
        s.attack_agt = done[bi].map(|c| c.0);
        s.attack_t = done[bi].map(|c| c.1);
        s.solution_found = done[bi].map(|_| solution_ok(bt, bi, &sol_states[bi]));
        s.z_adv = optimized.then(|| zrows(&z_adv));
        s.z_sol = done[bi].map(|_| zrows(&z_sol));
        s.nll_attacker = done[bi].map(|c| nll_adv[bi * n + c.0] as f64);
        s.adv_iters = iters_used[bi];
        s.seconds = secs;
        out.push(s);
    }
    Ok(AttackOutcome { scenarios: out })
}

/// Solution optimization (step 4) for the scenes flagged in `scenes`: the ego latent restarts
/// from the prior mean, the others are held to `targets`. Returns the latents and decoded
/// states (scene frame).
pub fn solve(setup: &Setup, acfg: &AttackConfig, z_start: &[f32], targets: &[Vec<Vec<State>>], scenes: &[bool], progress: &mut dyn Progress) -> (Vec<f32>, Vec<Vec<Vec<State>>>) {
    let bt = &setup.batch;
    let (b, n, l) = (bt.b, bt.n, setup.cfg.latent);
    let dev = &setup.dev;
    let nv = setup.inp.valid.clone().sum_dim(1).reshape([b]);
    let coll_rows: Vec<f32> = (0..b * n).map(|r| if scenes[r / n] && bt.valid[r] > 0.0 { 1.0 } else { 0.0 }).collect();
    let mut z_sol = z_start.to_vec();
    for bi in 0..b {
        if scenes[bi] {
            z_sol[bi * n * l..bi * n * l + l].copy_from_slice(&setup.prior_mean_host[bi * n * l..bi * n * l + l]);
        }
    }
    if !coll_rows.iter().any(|&v| v > 0.0) {
        return (z_sol, targets.to_vec());
    }
    let tt = setup.target_tensor(targets);
    let ego_t = mask_tensor((0..b * n).map(|r| if r % n == 0 { coll_rows[r] } else { 0.0 }).collect(), b, n, dev);
    let others_t = mask_tensor((0..b * n).map(|r| if r % n != 0 { coll_rows[r] } else { 0.0 }).collect(), b, n, dev);
    let mut pe = vec![0.0f32; b * n * n];
    for bi in 0..b {
        for i in 1..n {
            if coll_rows[bi * n + i] > 0.0 {
                pe[(bi * n) * n + i] = 1.0;
                pe[(bi * n + i) * n] = 1.0;
            }
        }
    }
    let pe_t = tensor(pe, [b, n, n], dev);
    let scene_t = tensor(scenes.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect(), [b], dev);
    let mask: Vec<f32> = coll_rows.iter().flat_map(|&m| std::iter::repeat_n(m, l)).collect();
    let mut adam = Adam::new(z_sol.len(), acfg.sol_lr);
    progress.start("solution", acfg.sol_iters as u64);
    for _ in 0..acfg.sol_iters {
        let (zt, d) = setup.decode(&z_sol);
        let traj = collision_traj(&d, &setup.inp);
        let coll = vehicle_penalty(traj.clone().narrow(3, 0, 2), traj.clone().narrow(3, 2, 2), setup.inp.lw.clone(), pe_t.clone(), nv.clone(), acfg.sol_buffer) * acfg.sol_w_coll;
        let env = env_loss(&traj, &setup.inp, bt) * ego_t.clone() * acfg.sol_w_env;
        let prior = setup.prior_nll(&zt) * ego_t.clone() * acfg.sol_w_prior;
        let keep = setup.match_err(&d, &tt) * others_t.clone() * acfg.w_match;
        let loss = (env + prior + keep).sum() + (coll * scene_t.clone()).sum();
        let g = to_vec(zt.grad(&loss.backward()).expect("z has a gradient"));
        adam.step(&mut z_sol, &g, &mask);
        progress.inc(1);
    }
    progress.finish();
    let (_, d_sol) = setup.decode(&z_sol);
    (z_sol, setup.host_states(&d_sol))
}

/// Whether a decoded solution avoids every other vehicle and stays on the road.
pub fn solution_ok(bt: &Batch, b: usize, sol: &[Vec<State>]) -> bool {
    let ego = &sol[0];
    let elw = (bt.length(b, 0), bt.width(b, 0));
    let others_ok = (1..bt.n).filter(|&i| bt.is_valid(b, i)).all(|i| first_collision(ego, elw, &sol[i], (bt.length(b, i), bt.width(b, i))).is_none());
    others_ok && !env_collision(&bt.to_world(b, ego), elw, &bt.maps[b].raster)
}

/// Where `attack` writes: `OUT/scenarios/ID.json`, `OUT/img/ID.png`, `OUT/index.html`,
/// `OUT/summary.json`.
pub fn scenario_path(out: &std::path::Path, id: &str) -> PathBuf {
    out.join("scenarios").join(format!("{id}.json"))
}
