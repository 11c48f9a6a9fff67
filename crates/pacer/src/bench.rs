//! `motionkit pacer bench`: physics steps per second of the humanoid alone, policy steps per
//! second of the environments with the small policy's inference, and the PPO update's time per
//! 10k samples.

use std::time::Instant;

use burn::module::Module;
use motionkit_core::backend::{Device, tensor, to_vec};
use serde::Serialize;

use crate::Result;
use crate::env::VecEnv;
use crate::humanoid::HINGE_COUNT;
use crate::policy::PolicyConfig;
use crate::sim::Data;

/// Measured rates.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub mujoco_version: String,
    pub threads: usize,
    pub physics_hz: f64,
    /// One humanoid stepped bare on one thread (PD targets held at 0).
    pub physics_steps_per_s: f64,
    /// All environments, simulation plus observations and the small policy's inference.
    pub policy_steps_per_s: f64,
    pub envs: usize,
    /// One PPO + AMP update of the small preset (its minibatches and epochs), per 10k samples.
    pub ppo_update_s_per_10k: f64,
    /// Training throughput of the small preset (rollout and update).
    pub train_samples_per_s: f64,
    /// The update's share of a training iteration's wall time.
    pub update_fraction: f64,
}

/// Measure for about `seconds` each.
pub fn run(
    env: &mut VecEnv,
    mj_version: String,
    device: &Device,
    seconds: f64,
) -> Result<BenchReport> {
    let world = env.world.clone();
    // As bench/pacer/mujoco_bare.py steps it: from the default state (standing on the floor),
    // PD targets held at 0, reset if the pelvis drops below 0.3 m.
    let mut data = Data::new(&world.model)?;
    let start = Instant::now();
    let mut steps = 0usize;
    while start.elapsed().as_secs_f64() < seconds {
        data.step(100);
        steps += 100;
        if data.qpos()[2] < 0.3 {
            data.reset();
        }
    }
    let physics = steps as f64 / start.elapsed().as_secs_f64();
    let cfg = PolicyConfig::small(world.obs_dim(), world.amp_dim());
    let net = motionkit_core::backend::with_seed(device, 0, || cfg.init(device)).no_grad();
    let n = env.envs.len();
    let start = Instant::now();
    let mut policy_steps = 0usize;
    while start.elapsed().as_secs_f64() < seconds {
        let obs = env.observe();
        let mean = to_vec(net.act(tensor(obs, [n, world.obs_dim()], device)));
        let actions: Vec<f32> = mean.iter().map(|m| m.clamp(-1.0, 1.0)).collect();
        debug_assert_eq!(actions.len(), n * HINGE_COUNT);
        env.step(&actions);
        policy_steps += n;
    }
    let policy = policy_steps as f64 / start.elapsed().as_secs_f64();
    let scratch = motionkit_base::fs::ScratchPath::new("pacer-bench");
    let options = crate::train::TrainOptions::small(n);
    let train_env = VecEnv::new(world.clone(), n, 0)?;
    let mut trainer =
        crate::train::Trainer::open(scratch.path(), false, cfg, options, train_env, device)?;
    trainer.iterate()?;
    let r = trainer.iterate()?;
    let rows = r.samples as f64 / 2.0;
    let iteration_s = rows / r.samples_per_s;
    Ok(BenchReport {
        ppo_update_s_per_10k: r.update_fraction * iteration_s * 10_000.0 / rows,
        train_samples_per_s: r.samples_per_s,
        update_fraction: r.update_fraction,
        mujoco_version: mj_version,
        threads: rayon::current_num_threads(),
        physics_hz: world.config.physics_hz,
        physics_steps_per_s: physics,
        policy_steps_per_s: policy,
        envs: n,
    })
}
