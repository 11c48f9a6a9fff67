//! Training the controller: PPO with GAE on the vectorized environment, the AMP discriminator
//! trained in the same joint loss (pacer.md §5, §6), checkpoints and exact resume.
//!
//! One iteration: `horizon` steps of every environment with the frozen policy (actions
//! `mean + sigma * eps`, `eps` from `Rng::for_item(seed, "env{i}/iteration{k}")`), the reward
//! `0.5 * task + 0.5 * style`, GAE with timeout bootstrapping, then `mini_epochs` passes over
//! shuffled minibatches of the joint loss `actor + critic_coef * critic + bounds_coef * bounds +
//! disc_coef * disc + sym_coef * sym`. The discriminator loss is the binary cross-entropy of
//! agent windows (this iteration's and a replay of earlier ones) against demonstration windows,
//! with the gradient penalty on the demonstrations and logit and weight regularization; `sym` is
//! eq. 5.9, `50 * mean (mirror(mu(s)) - mu(mirror(s)))^2`.
//!
//! Resume: a checkpoint is written every `checkpoint_every` iterations, and at those iterations
//! every environment starts a new episode and the replay is emptied, so a resumed run draws
//! exactly what the uninterrupted one draws (the test runs both).

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::activation::softplus;
use motionkit_base::Rng;
use motionkit_base::fs::write_atomic;
use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec, with_seed};
use motionkit_core::checkpoint::{self, ModelConfig};
use motionkit_core::rl::{self, RolloutBuffer, RunningNorm, StepEnd};
use motionkit_core::train::{AdamConfig, Stepper};
use serde::{Deserialize, Serialize};

use crate::env::{Outcome, VecEnv};
use crate::humanoid::HINGE_COUNT;
use crate::policy::{PolicyConfig, PolicyNet, style_reward};
use crate::{Error, Result};

/// PPO and AMP settings (the reference's unless said).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    pub envs: usize,
    pub horizon: usize,
    pub iterations: usize,
    pub mini_epochs: usize,
    pub minibatch: usize,
    pub lr: f64,
    pub gamma: f32,
    pub lambda: f32,
    pub clip: f32,
    pub critic_coef: f32,
    pub bounds_coef: f32,
    pub disc_coef: f32,
    /// Rows of each of agent, replay and demonstration windows per PPO minibatch.
    pub amp_minibatch: usize,
    pub disc_grad_penalty: f32,
    /// Weight of the symmetry loss (eq. 5.9; the reference scales its mean square by 50).
    pub sym_coef: f32,
    pub disc_logit_reg: f32,
    pub disc_weight_decay: f32,
    pub disc_reward_scale: f32,
    pub task_reward_weight: f32,
    pub style_reward_weight: f32,
    pub grad_norm: f64,
    pub replay_size: usize,
    pub checkpoint_every: usize,
    pub seed: u64,
}

impl TrainOptions {
    pub fn small(envs: usize) -> TrainOptions {
        TrainOptions {
            envs,
            horizon: 32,
            iterations: 1_000_000,
            mini_epochs: 4,
            minibatch: 1024,
            lr: 2e-4,
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            critic_coef: 5.0,
            bounds_coef: 10.0,
            disc_coef: 5.0,
            amp_minibatch: 256,
            disc_grad_penalty: 5.0,
            sym_coef: 1.0,
            disc_logit_reg: 0.01,
            disc_weight_decay: 1e-4,
            disc_reward_scale: 2.0,
            task_reward_weight: 0.5,
            style_reward_weight: 0.5,
            grad_norm: 50.0,
            replay_size: 16_384,
            checkpoint_every: 25,
            seed: 0,
        }
    }

    pub fn check(&self) -> Result<()> {
        let bad = |f: &str, m: &str| Err(Error::invalid(format!("--{f}"), m));
        if self.envs == 0 {
            return bad("envs", "expected at least one environment");
        }
        if self.horizon == 0 || self.mini_epochs == 0 || self.minibatch == 0 {
            return bad("horizon", "horizon, mini_epochs and minibatch must be positive");
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint-every", "expected a positive number of iterations");
        }
        Ok(())
    }
}

/// What the run keeps between iterations besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainState {
    pub options: TrainOptions,
    pub env: crate::env::EnvConfig,
    pub iteration: usize,
    pub samples: u64,
    pub seconds: f64,
    pub obs_norm: RunningNorm,
    pub amp_norm: RunningNorm,
    pub value_norm: RunningNorm,
    pub episodes: Vec<u64>,
}

/// One row of `loss.csv`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct IterationRecord {
    pub iteration: usize,
    pub samples: u64,
    pub mean_task_reward: f64,
    pub mean_style_reward: f64,
    pub episode_return: f64,
    pub episode_length: f64,
    pub fail_rate: f64,
    pub following_error_m: f64,
    pub bad_numbers: u64,
    pub actor_loss: f64,
    pub critic_loss: f64,
    pub disc_loss: f64,
    pub samples_per_s: f64,
    pub update_fraction: f64,
}

const CSV_HEADER: &str = "iteration,samples,mean_task_reward,mean_style_reward,episode_return,episode_length,fail_rate,following_error_m,bad_numbers,actor_loss,critic_loss,disc_loss,samples_per_s,update_fraction";

impl IterationRecord {
    fn csv(&self) -> String {
        format!(
            "{},{},{:.5},{:.5},{:.4},{:.2},{:.4},{:.4},{},{:.5},{:.5},{:.5},{:.1},{:.3}\n",
            self.iteration,
            self.samples,
            self.mean_task_reward,
            self.mean_style_reward,
            self.episode_return,
            self.episode_length,
            self.fail_rate,
            self.following_error_m,
            self.bad_numbers,
            self.actor_loss,
            self.critic_loss,
            self.disc_loss,
            self.samples_per_s,
            self.update_fraction
        )
    }
}

/// A training run in a directory: `config.toml` + `model.safetensors` (the latest weights),
/// `loss.csv`, `train/state.json` and `train/optim.bin`.
pub struct Trainer {
    pub out: PathBuf,
    pub config: PolicyConfig,
    pub state: TrainState,
    pub stepper: Stepper<PolicyNet>,
    pub env: VecEnv,
    /// Training tensors (autodiff) and inference tensors (the plain backend).
    device: Device,
    infer: Device,
    replay: Vec<f32>,
    replay_rows: usize,
    history: Vec<IterationRecord>,
    /// Per environment, the return and length of its episode so far (reset with the
    /// environments at checkpoints).
    running: Vec<(f64, usize)>,
}

fn state_path(out: &Path) -> PathBuf {
    out.join("train").join("state.json")
}

impl Trainer {
    /// Start a run in `out` (refused if one is there) or, with `resume`, continue it.
    pub fn open(
        out: &Path,
        resume: bool,
        config: PolicyConfig,
        options: TrainOptions,
        mut env: VecEnv,
        device: &Device,
    ) -> Result<Trainer> {
        options.check()?;
        let infer = device.clone();
        let device = &device.clone().autodiff();
        config.validate().map_err(|e| Error::invalid("policy config", e))?;
        let exists = state_path(out).exists();
        let adam = AdamConfig::new().with_epsilon(1e-8).init();
        let (config, state, stepper, history) = if resume && exists {
            let text = motionkit_base::fs::read_text(&state_path(out))?;
            let state: TrainState = serde_json::from_str(&text).map_err(|e| {
                Error::invalid(state_path(out).display(), format!("not a training state: {e}"))
            })?;
            let config: PolicyConfig = checkpoint::load_config(out)?;
            let net = checkpoint::load_weights(out, config.init(device))?;
            let mut stepper =
                Stepper::new(net, adam, state.options.lr, Some(state.options.grad_norm));
            let optim = out.join("train").join("optim.bin");
            let bytes = std::fs::read(&optim).map_err(|e| Error::io(&optim, "read", e))?;
            stepper.load_optim_bytes(bytes, &optim.display().to_string())?;
            let history = read_history(&out.join("loss.csv"), state.iteration);
            (config, state, stepper, history)
        } else {
            if exists {
                return Err(Error::invalid(
                    out.display(),
                    "holds a training run; pass --resume to continue it",
                ));
            }
            let net = with_seed(device, options.seed, || config.init(device));
            let state = TrainState {
                obs_norm: RunningNorm::new(config.obs_dim),
                amp_norm: RunningNorm::new(config.amp_dim),
                value_norm: RunningNorm::new(1),
                options: options.clone(),
                env: env.world.config.clone(),
                iteration: 0,
                samples: 0,
                seconds: 0.0,
                episodes: vec![0; options.envs],
            };
            let stepper = Stepper::new(net, adam, options.lr, Some(options.grad_norm));
            (config, state, stepper, Vec::new())
        };
        if env.world.config != state.env {
            return Err(Error::invalid(
                "--config",
                "the run was trained with other environment settings (train/state.json `env`)",
            ));
        }
        if env.envs.len() != state.options.envs {
            return Err(Error::invalid(
                "--envs",
                format!("the run has {} environments", state.options.envs),
            ));
        }
        env.seed = state.options.seed;
        for (e, &k) in env.envs.iter_mut().zip(&state.episodes) {
            e.episodes = k;
        }
        env.reset_all();
        let n_envs = env.envs.len();
        Ok(Trainer {
            out: out.to_path_buf(),
            config,
            state,
            stepper,
            env,
            device: device.clone(),
            infer,
            replay: Vec::new(),
            replay_rows: 0,
            history,
            running: vec![(0.0, 0); n_envs],
        })
    }

    fn t2(&self, rows: Vec<f32>, dim: usize) -> Tensor<2> {
        let n = rows.len() / dim;
        tensor(rows, [n, dim], &self.device)
    }

    fn t2_infer(&self, rows: Vec<f32>, dim: usize) -> Tensor<2> {
        let n = rows.len() / dim;
        tensor(rows, [n, dim], &self.infer)
    }

    /// One iteration: rollout, update, record.
    pub fn iterate(&mut self) -> Result<IterationRecord> {
        let started = std::time::Instant::now();
        let rollout = self.rollout();
        let update_started = std::time::Instant::now();
        let losses = self.update(&rollout);
        let update_s = update_started.elapsed().as_secs_f64();
        let checkpoint_every = self.state.options.checkpoint_every;
        let rows = rollout.buffer.rows();
        self.state.obs_norm.update(&rollout.raw_obs);
        self.state.amp_norm.update(&rollout.amp_raw);
        self.state.iteration += 1;
        self.state.samples += rows as u64;
        let total_s = started.elapsed().as_secs_f64();
        self.state.seconds += total_s;
        let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
        let (ended_returns, ended_lengths) = self.finish_episodes(&rollout.buffer);
        let mean64 = |v: &[f64]| {
            if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
        };
        let t = &rollout.tally;
        let record = IterationRecord {
            iteration: self.state.iteration,
            samples: self.state.samples,
            mean_task_reward: mean(&rollout.task),
            mean_style_reward: mean(&rollout.style),
            episode_return: mean64(&ended_returns),
            episode_length: mean64(&ended_lengths),
            fail_rate: if t.finished > 0 { t.failed as f64 / t.finished as f64 } else { 0.0 },
            following_error_m: t.following_error / rows.max(1) as f64,
            bad_numbers: t.bad_numbers,
            actor_loss: losses[0],
            critic_loss: losses[1],
            disc_loss: losses[2],
            samples_per_s: rows as f64 / total_s,
            update_fraction: update_s / total_s,
        };
        self.history.push(record.clone());
        if self.state.iteration.is_multiple_of(checkpoint_every) {
            self.save()?;
            self.env.reset_all();
            self.replay.clear();
            self.replay_rows = 0;
            self.running.iter_mut().for_each(|r| *r = (0.0, 0));
        }
        Ok(record)
    }

    /// Add a rollout's rewards to each environment's episode so far; the returns and lengths
    /// of the episodes that ended in it.
    fn finish_episodes(&mut self, buffer: &RolloutBuffer) -> (Vec<f64>, Vec<f64>) {
        let n = buffer.envs;
        let (mut returns, mut lengths) = (Vec::new(), Vec::new());
        for (i, (&r, &end)) in buffer.rewards.iter().zip(&buffer.ends).enumerate() {
            let run = &mut self.running[i % n];
            run.0 += r as f64;
            run.1 += 1;
            if end != StepEnd::Running {
                returns.push(run.0);
                lengths.push(run.1 as f64);
                *run = (0.0, 0);
            }
        }
        (returns, lengths)
    }

    /// `horizon` steps of every environment with the current policy, frozen.
    fn rollout(&mut self) -> Rollout {
        let o = self.state.options.clone();
        let (n, od, ad) = (o.envs, self.config.obs_dim, self.config.amp_dim);
        let frozen = self.stepper.model().valid();
        let sigma = self.config.action_sigma;
        let mut buffer = RolloutBuffer::new(n, od, HINGE_COUNT);
        let mut r = Rollout { buffer: RolloutBuffer::default(), ..Default::default() };
        let mut final_obs = Vec::with_capacity(o.horizon * n * od);
        let mut rngs: Vec<Rng> = (0..n)
            .map(|i| Rng::for_item(o.seed, &format!("env{i}/iteration{}", self.state.iteration)))
            .collect();
        for _ in 0..o.horizon {
            let raw = self.env.observe();
            let mut x = raw.clone();
            self.state.obs_norm.normalize(&mut x);
            let mut xm = self.env.observe_mirrored();
            self.state.obs_norm.normalize(&mut xm);
            let xt = self.t2_infer(x.clone(), od);
            let mean = to_vec(frozen.act(xt.clone()));
            let values = to_vec(frozen.value(xt));
            let mut actions = vec![0.0f32; n * HINGE_COUNT];
            for (i, rng) in rngs.iter_mut().enumerate() {
                let eps: Vec<f32> = (0..HINGE_COUNT).map(|_| rng.normal() as f32).collect();
                for k in 0..HINGE_COUNT {
                    actions[i * HINGE_COUNT + k] = mean[i * HINGE_COUNT + k] + sigma * eps[k];
                }
                buffer.log_probs.push(rl::log_prob_of_noise(&eps, sigma));
            }
            for step in self.env.step(&actions) {
                r.task.push(step.task_reward);
                r.tally.following_error += step.following_error;
                let end = match step.outcome {
                    Outcome::Running => StepEnd::Running,
                    Outcome::Timeout => StepEnd::Timeout,
                    _ => StepEnd::Terminated,
                };
                if step.outcome != Outcome::Running {
                    r.tally.finished += 1;
                    r.tally.failed += (end == StepEnd::Terminated) as u64;
                    r.tally.bad_numbers += (step.outcome == Outcome::BadNumber) as u64;
                }
                buffer.ends.push(end);
                r.amp_raw.extend_from_slice(&step.amp);
                final_obs.extend_from_slice(&step.final_obs);
            }
            buffer
                .values
                .extend(values.into_iter().map(|v| self.state.value_norm.denormalize_scalar(v)));
            r.raw_obs.extend_from_slice(&raw);
            buffer.obs.extend_from_slice(&x);
            r.mirrored_obs.extend_from_slice(&xm);
            buffer.actions.extend_from_slice(&actions);
        }
        // Style rewards of the windows reached, and the values of the states reached.
        r.amp = r.amp_raw.clone();
        self.state.amp_norm.normalize(&mut r.amp);
        let logits = to_vec(frozen.logit(self.t2_infer(r.amp.clone(), ad)));
        r.style = logits.iter().map(|&l| style_reward(l, o.disc_reward_scale)).collect();
        self.state.obs_norm.normalize(&mut final_obs);
        buffer.next_values = to_vec(frozen.value(self.t2_infer(final_obs, od)))
            .into_iter()
            .map(|v| self.state.value_norm.denormalize_scalar(v))
            .collect();
        buffer.rewards = r
            .task
            .iter()
            .zip(&r.style)
            .map(|(t, s)| o.task_reward_weight * t + o.style_reward_weight * s)
            .collect();
        r.buffer = buffer;
        r
    }

    /// `mini_epochs` passes of the joint loss over shuffled minibatches; returns the mean actor,
    /// critic and discriminator losses.
    fn update(&mut self, r: &Rollout) -> [f64; 3] {
        let o = self.state.options.clone();
        let (od, ad) = (self.config.obs_dim, self.config.amp_dim);
        let (adv, returns) = r.buffer.advantages(o.gamma, o.lambda);
        self.state.value_norm.update(&returns);
        let targets: Vec<f32> =
            returns.iter().map(|&x| self.state.value_norm.normalize_scalar(x)).collect();
        let ppo = rl::PpoConfig {
            clip: o.clip,
            critic_coef: o.critic_coef,
            bounds_coef: o.bounds_coef,
            bound: 1.0,
            sigma: self.config.action_sigma,
        };
        let rows = r.buffer.rows();
        let mut order: Vec<usize> = (0..rows).collect();
        let mut rng = Rng::for_item(o.seed, &format!("update{}", self.state.iteration));
        let mut sums = [0.0f64; 3];
        let mut count = 0usize;
        let gather = RolloutBuffer::gather;
        for _ in 0..o.mini_epochs {
            rng.shuffle(&mut order);
            for chunk in order.chunks(o.minibatch.min(rows)) {
                let b = chunk.len();
                let x = self.t2(gather(&r.buffer.obs, od, chunk), od);
                let xm = self.t2(gather(&r.mirrored_obs, od, chunk), od);
                let actions = self.t2(gather(&r.buffer.actions, HINGE_COUNT, chunk), HINGE_COUNT);
                let old = tensor(gather(&r.buffer.log_probs, 1, chunk), [b], &self.device);
                let a_t = tensor(gather(&adv, 1, chunk), [b], &self.device);
                let target = tensor(gather(&targets, 1, chunk), [b], &self.device);
                let amp_rows = o.amp_minibatch.min(b);
                let mut fake = gather(&r.amp, ad, &chunk[..amp_rows]);
                fake.extend(self.replay_batch(amp_rows, &mut rng));
                let demo = self.demo_batch(amp_rows, &mut rng);
                let net = self.stepper.model();
                let mean = net.act(x.clone());
                let (ppo_total, actor, critic) =
                    rl::ppo_loss(&ppo, mean.clone(), net.value(x), actions, old, a_t, target);
                let (perm, signs) = action_mirror(&self.device);
                let sym = (mean.select(1, perm) * signs - net.act(xm)).powi_scalar(2).mean() * 50.0;
                let disc = self.disc_loss(net, self.t2(fake, ad), self.t2(demo, ad));
                sums[0] += scalar(actor);
                sums[1] += scalar(critic);
                sums[2] += scalar(disc.clone());
                count += 1;
                self.stepper.step(ppo_total + disc * o.disc_coef + sym * o.sym_coef);
            }
        }
        self.push_replay(&r.amp, ad, &mut rng);
        sums.map(|s| s / count.max(1) as f64)
    }

    /// Cross-entropy of agent (and replay) windows against demonstrations, with the gradient
    /// penalty on the demonstrations and the logit and weight regularizers.
    fn disc_loss(&self, net: &PolicyNet, fake: Tensor<2>, demo: Tensor<2>) -> Tensor<1> {
        let o = &self.state.options;
        let fake_logit = net.logit(fake);
        let (real_logit, penalty) = net.logit_and_gradient_penalty(demo);
        let bce = (softplus(fake_logit, 1.0).mean() + softplus(-real_logit, 1.0).mean()) * 0.5;
        let layers = &net.disc.layers;
        let logit_reg = layers.last().expect("layers").weight.val().powi_scalar(2).sum();
        let decay = layers
            .iter()
            .map(|l| l.weight.val().powi_scalar(2).sum())
            .reduce(|a, b| a + b)
            .expect("layers");
        bce + penalty * o.disc_grad_penalty
            + logit_reg * o.disc_logit_reg
            + decay * o.disc_weight_decay
    }

    fn demo_batch(&self, rows: usize, rng: &mut Rng) -> Vec<f32> {
        let w = &self.env.world;
        let mut out = Vec::with_capacity(rows * self.config.amp_dim);
        for _ in 0..rows {
            let c = rng.int(0, w.clips.len() as i64 - 1) as usize;
            let t = rng.int(0, w.clips[c].frames() as i64 - 1) as usize;
            w.demo_window(c, t, &mut out);
        }
        self.state.amp_norm.normalize(&mut out);
        out
    }

    fn replay_batch(&self, rows: usize, rng: &mut Rng) -> Vec<f32> {
        let ad = self.config.amp_dim;
        if self.replay_rows == 0 {
            return Vec::new();
        }
        (0..rows)
            .flat_map(|_| {
                let i = rng.int(0, self.replay_rows as i64 - 1) as usize;
                self.replay[i * ad..(i + 1) * ad].to_vec()
            })
            .collect()
    }

    fn push_replay(&mut self, rows: &[f32], ad: usize, rng: &mut Rng) {
        let cap = self.state.options.replay_size;
        for r in rows.chunks(ad) {
            if self.replay_rows < cap {
                self.replay.extend_from_slice(r);
                self.replay_rows += 1;
            } else {
                let i = rng.int(0, cap as i64 - 1) as usize;
                self.replay[i * ad..(i + 1) * ad].copy_from_slice(r);
            }
        }
    }

    /// Write the checkpoint, the state and `loss.csv`.
    pub fn save(&mut self) -> Result<()> {
        self.state.episodes = self.env.envs.iter().map(|e| e.episodes).collect();
        checkpoint::save(&self.out, self.stepper.model(), &self.config)?;
        let train = self.out.join("train");
        std::fs::create_dir_all(&train).map_err(|e| Error::io(&train, "create", e))?;
        write_atomic(&train.join("optim.bin"), &self.stepper.optim_bytes()?)?;
        let state =
            serde_json::to_string_pretty(&self.state).map_err(|e| Error::Encode(e.to_string()))?;
        write_atomic(&state_path(&self.out), state.as_bytes())?;
        let norms = crate::follow::Normalizers {
            obs: self.state.obs_norm.clone(),
            amp: self.state.amp_norm.clone(),
            disc_reward_scale: self.state.options.disc_reward_scale,
        };
        let norms = serde_json::to_string(&norms).map_err(|e| Error::Encode(e.to_string()))?;
        write_atomic(&self.out.join(crate::follow::NORMALIZERS_FILE), norms.as_bytes())?;
        let mut csv = String::from(CSV_HEADER);
        csv.push('\n');
        for r in &self.history {
            csv.push_str(&r.csv());
        }
        write_atomic(&self.out.join("loss.csv"), csv.as_bytes())?;
        let [length, rates] = learning_curves(&self.history);
        length.save_png(&self.out.join("curve_length.png"))?;
        rates.save_png(&self.out.join("curve_rates.png"))
    }
}

/// The action mirror as a column permutation and signs (`mirrored = a.select(1, perm) * signs`).
fn action_mirror(
    device: &Device,
) -> (motionkit_core::backend::Tensor<1, motionkit_core::backend::Int>, Tensor<2>) {
    let (source, sign) = crate::features::hinge_mirror();
    (
        motionkit_core::backend::int_tensor(
            source.map(|k| k as i64).to_vec(),
            [HINGE_COUNT],
            device,
        ),
        tensor(sign.map(|x| x as f32).to_vec(), [1, HINGE_COUNT], device),
    )
}

/// Counts over a rollout's steps.
#[derive(Clone, Debug, Default)]
struct Tally {
    finished: u64,
    failed: u64,
    bad_numbers: u64,
    following_error: f64,
}

/// One iteration's rollout.
#[derive(Debug, Default)]
struct Rollout {
    buffer: RolloutBuffer,
    raw_obs: Vec<f32>,
    mirrored_obs: Vec<f32>,
    /// Discriminator windows of the states reached, raw and normalized.
    amp_raw: Vec<f32>,
    amp: Vec<f32>,
    task: Vec<f32>,
    style: Vec<f32>,
    tally: Tally,
}

/// The learning curves of a run's records, smoothed over windows of 50 iterations: episode
/// length, and fail rate, following error and the mean task and style rewards per step, against
/// the samples seen (millions).
pub fn learning_curves(history: &[IterationRecord]) -> [motionkit_viz::Canvas; 2] {
    use motionkit_viz::chart::{ChartLabels, Series, line_chart};
    let window = 50.min(history.len().max(1));
    let smooth = |f: &dyn Fn(&IterationRecord) -> f64| -> Vec<[f64; 2]> {
        history
            .chunks(window)
            .map(|c| {
                let vals: Vec<f64> = c.iter().map(f).filter(|v| v.is_finite()).collect();
                let x = c.last().map_or(0.0, |r| r.samples as f64 / 1e6);
                [x, vals.iter().sum::<f64>() / vals.len().max(1) as f64]
            })
            .collect()
    };
    let series = |name: &str, f: &dyn Fn(&IterationRecord) -> f64| Series {
        name: name.into(),
        points: smooth(f),
        labels: Vec::new(),
    };
    let x = "samples (millions)".to_string();
    let length = line_chart(
        &[series("episode length (s)", &|r| r.episode_length / 30.0)],
        &ChartLabels {
            title: "PACER training: episode length".into(),
            x: x.clone(),
            y: "s".into(),
        },
        640,
        360,
    );
    let rates = line_chart(
        &[
            series("fail rate", &|r| r.fail_rate),
            series("following error (m)", &|r| r.following_error_m),
            series("task reward per step", &|r| r.mean_task_reward),
            series("style reward per step", &|r| r.mean_style_reward),
        ],
        &ChartLabels {
            title: "PACER training: failures, following, rewards".into(),
            x,
            y: "".into(),
        },
        640,
        360,
    );
    [length, rates]
}

/// The rows of an earlier `loss.csv` up to `iteration` (kept as text columns).
fn read_history(path: &Path, iteration: usize) -> Vec<IterationRecord> {
    let Ok(text) = std::fs::read_to_string(path) else { return Vec::new() };
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<f64> = l.split(',').filter_map(|x| x.parse().ok()).collect();
            (f.len() == 14 && (f[0] as usize) <= iteration).then(|| IterationRecord {
                iteration: f[0] as usize,
                samples: f[1] as u64,
                mean_task_reward: f[2],
                mean_style_reward: f[3],
                episode_return: f[4],
                episode_length: f[5],
                fail_rate: f[6],
                following_error_m: f[7],
                bad_numbers: f[8] as u64,
                actor_loss: f[9],
                critic_loss: f[10],
                disc_loss: f[11],
                samples_per_s: f[12],
                update_fraction: f[13],
            })
        })
        .collect()
}
