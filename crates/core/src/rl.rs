//! Reinforcement-learning pieces any controller can reuse: running mean/variance normalizers
//! (rl-games' `RunningMeanStd`, clamped to +-5 after normalizing), generalized advantage
//! estimation with timeout bootstrapping, and the clipped PPO surrogate on tensors.

use serde::{Deserialize, Serialize};

use crate::backend::Tensor;

/// Running mean and variance of vectors (Chan's parallel update, `f64`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningNorm {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

/// Normalized values are clamped to this.
pub const NORM_CLAMP: f32 = 5.0;

impl RunningNorm {
    pub fn new(dim: usize) -> RunningNorm {
        RunningNorm { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Fold in a batch of rows (`rows.len()` a multiple of the dimension).
    pub fn update(&mut self, rows: &[f32]) {
        let d = self.dim();
        let n = rows.len() / d;
        if n == 0 {
            return;
        }
        let mut bm = vec![0.0f64; d];
        for r in rows.chunks(d) {
            for k in 0..d {
                bm[k] += r[k] as f64;
            }
        }
        bm.iter_mut().for_each(|m| *m /= n as f64);
        let mut bv = vec![0.0f64; d];
        for r in rows.chunks(d) {
            for k in 0..d {
                bv[k] += (r[k] as f64 - bm[k]).powi(2);
            }
        }
        bv.iter_mut().for_each(|v| *v /= n as f64);
        let (na, nb) = (self.count, n as f64);
        let total = na + nb;
        for k in 0..d {
            let delta = bm[k] - self.mean[k];
            let m2 = self.var[k] * na + bv[k] * nb + delta * delta * na * nb / total;
            self.mean[k] += delta * nb / total;
            self.var[k] = m2 / total;
        }
        self.count = total;
    }

    /// Normalize rows in place: `(x - mean) / sqrt(var + 1e-5)`, clamped to `+-NORM_CLAMP`.
    pub fn normalize(&self, rows: &mut [f32]) {
        let d = self.dim();
        let scale: Vec<f64> = self.var.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
        for r in rows.chunks_mut(d) {
            for k in 0..d {
                r[k] = (((r[k] as f64 - self.mean[k]) * scale[k]) as f32)
                    .clamp(-NORM_CLAMP, NORM_CLAMP);
            }
        }
    }

    /// Undo the normalization of one-dimensional values (no clamp).
    pub fn denormalize_scalar(&self, x: f32) -> f32 {
        (x as f64 * (self.var[0] + 1e-5).sqrt() + self.mean[0]) as f32
    }

    /// Normalize one-dimensional values (no clamp).
    pub fn normalize_scalar(&self, x: f32) -> f32 {
        ((x as f64 - self.mean[0]) / (self.var[0] + 1e-5).sqrt()) as f32
    }
}

/// How a step ended for advantage estimation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StepEnd {
    /// The episode goes on.
    Running,
    /// The episode hit its time limit: the next state's value is bootstrapped.
    Timeout,
    /// The episode failed: nothing follows.
    Terminated,
}

/// Generalized advantage estimates and returns for `steps x envs` rewards (row-major by step),
/// with `values[t]` the value of the state acted in, `next_values[t]` the value of the state
/// reached (the reset state's successor is not used), and `ends[t]` how step `t` ended.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    ends: &[StepEnd],
    envs: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let steps = rewards.len() / envs;
    let mut adv = vec![0.0f32; rewards.len()];
    for e in 0..envs {
        let mut running = 0.0f32;
        for t in (0..steps).rev() {
            let i = t * envs + e;
            let (bootstrap, carry) = match ends[i] {
                StepEnd::Running => (1.0, 1.0),
                StepEnd::Timeout => (1.0, 0.0),
                StepEnd::Terminated => (0.0, 0.0),
            };
            let delta = rewards[i] + gamma * bootstrap * next_values[i] - values[i];
            running = delta + gamma * lambda * carry * running;
            adv[i] = running;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Normalize advantages to zero mean and unit variance.
pub fn normalize_advantages(adv: &mut [f32]) {
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / n;
    let s = 1.0 / (var.sqrt() + 1e-8);
    adv.iter_mut().for_each(|a| *a = ((*a as f64 - mean) * s) as f32);
}

/// Log-density of a diagonal Gaussian with a fixed standard deviation `sigma`, summed over the
/// action dimensions: `actions`, `mean` `[B, A]` -> `[B]`.
pub fn gaussian_log_prob(actions: Tensor<2>, mean: Tensor<2>, sigma: f32) -> Tensor<1> {
    let [b, a] = mean.dims();
    let z = (actions - mean) / sigma;
    let c = a as f32 * (sigma.ln() + 0.5 * (2.0 * std::f32::consts::PI).ln());
    (z.powi_scalar(2).sum_dim(1) * -0.5 - c).reshape([b])
}

/// PPO's clipped surrogate loss (to minimize) of log-probability ratios and advantages `[B]`.
pub fn ppo_clip_loss(
    log_prob: Tensor<1>,
    old_log_prob: Tensor<1>,
    advantages: Tensor<1>,
    clip: f32,
) -> Tensor<1> {
    let ratio = (log_prob - old_log_prob).exp();
    let unclipped = ratio.clone() * advantages.clone();
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages;
    -unclipped.min_pair(clipped).mean()
}

/// rl-games' bounds loss: the squared excess of action means beyond `+-bound`, summed over the
/// action dimensions and averaged over the batch.
pub fn bounds_loss(mean: Tensor<2>, bound: f32) -> Tensor<1> {
    let high = (mean.clone() - bound).clamp_min(0.0).powi_scalar(2);
    let low = (mean + bound).clamp_max(0.0).powi_scalar(2);
    (high + low).sum_dim(1).mean()
}

/// What a rollout collected, row `t * envs + e` for step `t` of environment `e`.
#[derive(Clone, Debug, Default)]
pub struct RolloutBuffer {
    pub envs: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Normalized observations the policy acted on.
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    /// Values of the states acted in and of the states reached (before any reset).
    pub values: Vec<f32>,
    pub next_values: Vec<f32>,
    pub rewards: Vec<f32>,
    pub ends: Vec<StepEnd>,
}

impl RolloutBuffer {
    pub fn new(envs: usize, obs_dim: usize, action_dim: usize) -> RolloutBuffer {
        RolloutBuffer { envs, obs_dim, action_dim, ..Default::default() }
    }

    pub fn rows(&self) -> usize {
        self.log_probs.len()
    }

    /// Advantages (normalized) and returns by [`gae`].
    pub fn advantages(&self, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
        let (mut adv, ret) = gae(
            &self.rewards,
            &self.values,
            &self.next_values,
            &self.ends,
            self.envs,
            gamma,
            lambda,
        );
        normalize_advantages(&mut adv);
        (adv, ret)
    }

    /// Rows `rows` of a per-row array of width `dim`.
    pub fn gather(values: &[f32], dim: usize, rows: &[usize]) -> Vec<f32> {
        rows.iter().flat_map(|&i| values[i * dim..(i + 1) * dim].iter().copied()).collect()
    }
}

/// The PPO terms of one minibatch.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    pub clip: f32,
    pub critic_coef: f32,
    pub bounds_coef: f32,
    /// Action means beyond `+-bound` are penalized.
    pub bound: f32,
    pub sigma: f32,
}

/// `actor + critic_coef * critic + bounds_coef * bounds` for action means `[B, A]` and values
/// `[B]` of a minibatch with its stored actions, log-probabilities, advantages and value
/// targets; returns the total and the actor and critic parts.
pub fn ppo_loss(
    config: &PpoConfig,
    mean: Tensor<2>,
    value: Tensor<1>,
    actions: Tensor<2>,
    old_log_prob: Tensor<1>,
    advantages: Tensor<1>,
    targets: Tensor<1>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let lp = gaussian_log_prob(actions, mean.clone(), config.sigma);
    let actor = ppo_clip_loss(lp, old_log_prob, advantages, config.clip);
    let critic = (value - targets).powi_scalar(2).mean();
    let bounds = bounds_loss(mean, config.bound);
    let total = actor.clone() + critic.clone() * config.critic_coef + bounds * config.bounds_coef;
    (total, actor, critic)
}

/// Log-probability of `action = mean + sigma * eps` under the fixed-sigma Gaussian, from `eps`.
pub fn log_prob_of_noise(eps: &[f32], sigma: f32) -> f32 {
    let c = eps.len() as f32 * (sigma.ln() + 0.5 * (2.0 * std::f32::consts::PI).ln());
    -0.5 * eps.iter().map(|e| e * e).sum::<f32>() - c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_norm_matches_the_whole_batch_statistics() {
        let rows: Vec<f32> = (0..200).map(|i| ((i * 37) % 23) as f32 * 0.5 - 3.0).collect();
        let mut n = RunningNorm::new(2);
        n.update(&rows[..60]);
        n.update(&rows[60..]);
        for k in 0..2 {
            let col: Vec<f64> = rows.iter().skip(k).step_by(2).map(|&x| x as f64).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64;
            assert!((n.mean[k] - m).abs() < 1e-4, "{} vs {m}", n.mean[k]);
            assert!((n.var[k] - v).abs() < 1e-3, "{} vs {v}", n.var[k]);
        }
    }

    #[test]
    fn gae_bootstraps_timeouts_and_stops_at_failures() {
        // One env, three steps: running, timeout, terminated.
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 0.25, 0.125];
        let nv = [0.25, 4.0, 8.0];
        let ends = [StepEnd::Running, StepEnd::Timeout, StepEnd::Terminated];
        let (g, l) = (0.9f32, 0.8f32);
        let (adv, ret) = gae(&r, &v, &nv, &ends, 1, g, l);
        let a2 = 3.0 - 0.125;
        let a1 = 2.0 + g * 4.0 - 0.25;
        let a0 = (1.0 + g * 0.25 - 0.5) + g * l * a1;
        for (got, want) in adv.iter().zip([a0, a1, a2]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert!((ret[0] - (a0 + 0.5)).abs() < 1e-6);
    }
}
