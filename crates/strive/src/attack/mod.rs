//! Adversarial scenario generation (Sec. 4.3.2) and solution optimization (Sec. 4.4.1), on
//! batches of scenes optimized together:
//!
//! 1. [`feasibility`]: prior samples decide which scenes can be attacked at all.
//! 2. [`fit`]: posterior latents, refined by fitting the recorded futures (75 Adam iterations,
//!    lr 0.1, match weight 10) and, for a closed-loop planner, the ego's latent to the
//!    planner's rollout in the unmodified scene (100 more, lr 0.05).
//! 3. [`adversarial`]: every latent is optimized to make the real planner collide.
//! 4. [`fit::solve`] on colliding scenes: the ego latent restarts from the prior mean and
//!    minimizes its collisions (weight 10, buffer 0.5 m), environment collisions (10) and
//!    `0.005` prior NLL while the others are held to their adversarial futures (match 10).
//!    A solution exists if the decoded ego neither collides nor leaves the road.
//!
//! The real planner is only ever called through [`planning`] (`planner::run`), which shows it
//! the other vehicles' past, never their future. Results become [`Scenario`]s through the one
//! assembly of [`crate::scenario`].

pub mod adversarial;
pub mod feasibility;
pub mod fit;
pub mod planning;
pub mod setup;

use std::time::Instant;

use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use serde::{Deserialize, Serialize};

use self::adversarial::PlannerSet;
use self::feasibility::{FILTERED_REASON, feasible};
use self::fit::{FitConfig, Solved, fit, solution_ok, solve};
use self::setup::{SceneSubset, Setup};
use crate::batch::Batch;
use crate::config::StriveConfig;
use crate::model::TrafficModel;
use crate::planner::{EgoLimits, PlannerSpec, State};
use crate::scenario::{Halted, Scenario, SceneResult, Solution};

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
    /// A planner's answers beyond these fail its scene.
    #[serde(default)]
    pub ego_limits: EgoLimits,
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
            ego_limits: EgoLimits::default(),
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

impl AttackConfig {
    /// Fitting recorded futures in the initialization (step 2).
    pub fn init_fit(&self) -> FitConfig {
        FitConfig { iters: self.init_iters, lr: self.init_lr, w_match: self.w_match, w_prior: 0.0 }
    }

    /// Fitting the ego's latent to the planner's rollout (step 2, closed-loop planners).
    pub fn init_planner_fit(&self) -> FitConfig {
        FitConfig {
            iters: self.init_planner_iters,
            lr: self.init_planner_lr,
            w_match: self.w_match,
            w_prior: 0.0,
        }
    }
}

/// What an attack run works with: the traffic model, the settings, the data and the planner.
#[derive(Clone, Copy)]
pub struct Job<'a> {
    pub model: &'a TrafficModel,
    pub cfg: &'a StriveConfig,
    pub attack_cfg: &'a AttackConfig,
    pub ds: &'a TrafficDataset,
    pub spec: &'a PlannerSpec,
    pub device: &'a Device,
}

impl Job<'_> {
    /// One planner per scene of a batch.
    pub fn planners<'s>(&'s self, scenes: &'s [&'s TrafficScene]) -> PlannerSet<'s> {
        let planners: Vec<_> = scenes.iter().map(|_| self.spec.build()).collect();
        let closed_loop = planners.first().is_some_and(|p| p.closed_loop());
        PlannerSet {
            planners,
            closed_loop,
            scenes,
            dataset: self.ds,
            limits: self.attack_cfg.ego_limits,
        }
    }
}

pub struct AttackOutcome {
    pub scenarios: Vec<Scenario>,
}

/// Step 1 on `scenes` as one batch: the frozen setup (map encodings, prior) and whether each
/// scene passes the feasibility test. A scene's answer depends on the scene and `seed` only.
pub fn test_feasibility<'a>(
    job: &Job<'a>,
    scenes: &[&TrafficScene],
    seed: u64,
) -> crate::Result<(Setup<'a>, Vec<bool>)> {
    let batch = Batch::new(scenes, job.ds, job.cfg)?;
    let setup = Setup::new(job.model, job.cfg, batch, &job.device.clone().autodiff());
    let radius = job.attack_cfg.feasibility_radius;
    let passed = feasible(&setup, seed, job.attack_cfg.feasibility_samples, radius);
    Ok((setup, passed))
}

/// Run the whole pipeline on `scenes` (one optimization batch): feasibility on the whole batch,
/// then steps 2-4 on the scenes that pass, optimized together.
pub fn attack_batch(
    job: Job,
    scenes: &[&TrafficScene],
    seed: u64,
    progress: &mut dyn Progress,
) -> crate::Result<AttackOutcome> {
    let Job { model, cfg, ds, .. } = job;
    let started = Instant::now();
    let (setup, feas) = test_feasibility(&job, scenes, seed)?;
    let kept: Vec<&TrafficScene> =
        scenes.iter().zip(&feas).filter(|(_, f)| **f).map(|(s, _)| *s).collect();
    let feas_secs = started.elapsed().as_secs_f64() / scenes.len() as f64;
    let mut optimized = if kept.len() == scenes.len() {
        // every scene goes on: optimize with the setup (map encodings, prior) already built
        optimize_feasible(job, &kept, &setup, progress)?
    } else if kept.is_empty() {
        vec![]
    } else {
        optimize_feasible(
            job,
            &kept,
            &Setup::new(model, cfg, Batch::new(&kept, ds, cfg)?, &setup.dev),
            progress,
        )?
    }
    .into_iter();
    let batch = &setup.batch;
    let halted = Halted::filtered(FILTERED_REASON);
    let mut out = Vec::with_capacity(scenes.len());
    for (bi, &passed) in feas.iter().enumerate() {
        let mut s = if passed {
            optimized.next().expect("one result per kept scene")
        } else {
            let result = SceneResult {
                halted: Some(&halted),
                collision: None,
                fut_init: batch.future_states[bi].clone(),
                fut_adv: None,
                fut_internal_ego: None,
                solution: None,
                z_adv: None,
                z_prior: &setup.prior_mean_host,
                latent: cfg.latent,
                nll_attacker: None,
                adv_iters: 0,
                seconds: 0.0,
            };
            Scenario::assemble(scenes[bi], batch, bi, job.spec.name(), result)
        };
        s.seconds += feas_secs;
        out.push(s);
    }
    Ok(AttackOutcome { scenarios: out })
}

/// Steps 2-4 on scenes that passed the feasibility test; `setup` is built on exactly these scenes.
fn optimize_feasible(
    job: Job,
    scenes: &[&TrafficScene],
    setup: &Setup,
    progress: &mut dyn Progress,
) -> crate::Result<Vec<Scenario>> {
    let attack_cfg = job.attack_cfg;
    let started = Instant::now();
    let batch = &setup.batch;
    let (b, n, l) = (batch.b, batch.n, setup.cfg.latent);
    let mut planners = job.planners(scenes);
    // the planner in the unmodified scene
    let recorded: Vec<Vec<Vec<State>>> = batch.future_states.clone();
    let plan0 = planners.roll(setup, recorded.iter().map(Some).collect());
    let mut halted: Vec<Option<Halted>> = vec![None; b];
    let mut init_targets = recorded.clone();
    let mut plan: Vec<Option<Vec<State>>> = vec![None; b];
    for (bi, result) in plan0.into_iter().enumerate() {
        match result {
            Some(Ok(p)) => {
                init_targets[bi][0] = p.clone();
                plan[bi] = Some(p);
            }
            Some(Err(e)) => halted[bi] = Some(Halted::failed(e)),
            None => {}
        }
    }
    // 2. initialization
    let rows: Vec<f32> = (0..b * n)
        .map(|r| if halted[r / n].is_none() && batch.valid[r] > 0.0 { 1.0 } else { 0.0 })
        .collect();
    let mut z = setup.post_mean_host.clone();
    let closed = planners.closed_loop;
    progress.start(
        "init",
        (attack_cfg.init_iters + if closed { attack_cfg.init_planner_iters } else { 0 }) as u64,
    );
    fit(setup, &mut z, &recorded, &rows, &attack_cfg.init_fit());
    progress.inc(attack_cfg.init_iters as u64);
    if closed {
        let ego_rows: Vec<f32> =
            (0..b * n).map(|r| if r % n == 0 { rows[r] } else { 0.0 }).collect();
        fit(setup, &mut z, &init_targets, &ego_rows, &attack_cfg.init_planner_fit());
        progress.inc(attack_cfg.init_planner_iters as u64);
    }
    progress.finish();
    // 3. adversarial optimization
    let adv = adversarial::optimize(setup, attack_cfg, &mut planners, &z, plan, halted, progress);
    // the planner approximation at the adversarial latents
    let (_, decoded) = setup.decode(&adv.z);
    let adv_states = setup.host_states(&decoded);
    // 4. solution optimization on colliding scenes
    let colliding: Vec<bool> = adv.collision.iter().map(|c| c.is_some()).collect();
    let solved =
        solve_colliding(setup, scenes, attack_cfg, &adv.z, &adv_states, &colliding, progress);
    let nll = setup.prior_nll_host(&adv.z);
    let seconds = started.elapsed().as_secs_f64() / b as f64;
    let scenarios = (0..b)
        .map(|bi| {
            let optimized = adv.halted[bi].is_none();
            let collision = adv.collision[bi];
            let fut_adv = optimized.then(|| {
                let mut futures = adv.last_states[bi].clone();
                if let Some(p) = &adv.plan[bi] {
                    futures[0] = p.clone();
                }
                futures
            });
            let result = SceneResult {
                halted: adv.halted[bi].as_ref(),
                collision,
                fut_init: init_targets[bi].clone(),
                fut_adv,
                fut_internal_ego: optimized.then(|| adv_states[bi][0].clone()),
                solution: collision.map(|_| Solution {
                    futures: &solved.states[bi],
                    latents: &solved.z,
                    found: solution_ok(batch, bi, &solved.states[bi]),
                }),
                z_adv: optimized.then_some(adv.z.as_slice()),
                z_prior: &setup.prior_mean_host,
                latent: l,
                nll_attacker: collision.map(|c| nll[bi * n + c.agent] as f64),
                adv_iters: adv.iters_used[bi],
                seconds,
            };
            Scenario::assemble(scenes[bi], batch, bi, job.spec.name(), result)
        })
        .collect();
    Ok(scenarios)
}

/// Step 4 on the colliding scenes only, in a setup built on exactly them when they are not the
/// whole batch; latents and states of the other scenes stay as the adversarial step left them.
fn solve_colliding(
    setup: &Setup,
    scenes: &[&TrafficScene],
    attack_cfg: &AttackConfig,
    z_adv: &[f32],
    adv_states: &[Vec<Vec<State>>],
    colliding: &[bool],
    progress: &mut dyn Progress,
) -> Solved {
    let (b, n, l) = (setup.batch.b, setup.batch.n, setup.cfg.latent);
    let picked: Vec<usize> = (0..b).filter(|&bi| colliding[bi]).collect();
    if picked.is_empty() || picked.len() == b {
        return solve(setup, attack_cfg, z_adv, adv_states, colliding, progress);
    }
    let subset = SceneSubset::of(setup, scenes, picked);
    let sub = subset.setup(setup);
    let sub_states: Vec<Vec<Vec<State>>> =
        subset.scenes.iter().map(|&bi| adv_states[bi][..sub.batch.n].to_vec()).collect();
    let sub_colliding = vec![true; subset.scenes.len()];
    let solved =
        solve(sub, attack_cfg, &subset.gather(z_adv, n, l), &sub_states, &sub_colliding, progress);
    let mut z = z_adv.to_vec();
    subset.write_into(&solved.z, &mut z, n, l);
    let mut states = adv_states.to_vec();
    for (&bi, solved_states) in subset.scenes.iter().zip(solved.states) {
        for (slot, v) in solved_states.into_iter().enumerate() {
            states[bi][slot] = v;
        }
    }
    Solved { z, states }
}
