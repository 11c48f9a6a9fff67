//! PPO from `core::rl` learns a tiny control task: a point mass on a line pushed toward the
//! origin. The mean return of the last iterations must beat the first ones by a wide margin,
//! and the same seed gives the same bits.

use burn::module::Module;
use motionkit_base::Rng;
use motionkit_core::backend::{cpu, scalar, tensor, to_vec, with_seed};
use motionkit_core::nn::mlp::{Mlp, MlpConfig};
use motionkit_core::rl::{self, PpoConfig, RolloutBuffer, StepEnd};
use motionkit_core::train::{AdamConfig, Stepper};

#[derive(Module, Debug)]
struct Net {
    actor: Mlp,
    critic: Mlp,
}

const ENVS: usize = 16;
const HORIZON: usize = 40;
const DT: f32 = 0.1;

/// Mean reward per step of each iteration.
fn train(seed: u64, iterations: usize) -> Vec<f64> {
    let device = cpu().autodiff();
    let net = with_seed(&device, seed, || Net {
        actor: MlpConfig::new(vec![2, 32, 1]).init(&device),
        critic: MlpConfig::new(vec![2, 32, 1]).init(&device),
    });
    let mut stepper = Stepper::new(net, AdamConfig::new().init(), 3e-3, Some(10.0));
    let cfg = PpoConfig { clip: 0.2, critic_coef: 1.0, bounds_coef: 1.0, bound: 2.0, sigma: 0.3 };
    let mut curve = Vec::new();
    for it in 0..iterations {
        // Each iteration starts fresh episodes: x ~ U(-1, 1), v = 0.
        let mut rng = Rng::for_item(seed, &format!("iteration{it}"));
        let mut state: Vec<[f32; 2]> =
            (0..ENVS).map(|_| [rng.uniform(-1.0, 1.0) as f32, 0.0]).collect();
        let frozen = stepper.model().valid();
        let plain = cpu();
        let mut buf = RolloutBuffer::new(ENVS, 2, 1);
        let mut reached = Vec::new();
        for t in 0..HORIZON {
            let obs: Vec<f32> = state.iter().flat_map(|s| s.iter().copied()).collect();
            let x = tensor(obs.clone(), [ENVS, 2], &plain);
            let mean = to_vec(frozen.actor.forward(x.clone()));
            let value = to_vec(frozen.critic.forward(x));
            for e in 0..ENVS {
                let eps = rng.normal() as f32;
                let a = mean[e] + cfg.sigma * eps;
                let [p, v] = state[e];
                let v = v + a.clamp(-2.0, 2.0) * DT;
                let p = p + v * DT;
                state[e] = [p, v];
                buf.actions.push(a);
                buf.log_probs.push(rl::log_prob_of_noise(&[eps], cfg.sigma));
                buf.rewards.push(-p * p);
                buf.ends.push(if t + 1 == HORIZON { StepEnd::Timeout } else { StepEnd::Running });
                reached.extend_from_slice(&state[e]);
            }
            buf.obs.extend_from_slice(&obs);
            buf.values.extend(value);
        }
        buf.next_values =
            to_vec(frozen.critic.forward(tensor(reached, [ENVS * HORIZON, 2], &plain)));
        curve.push(buf.rewards.iter().map(|&r| r as f64).sum::<f64>() / buf.rows() as f64);
        let (adv, returns) = buf.advantages(0.95, 0.9);
        let mut order: Vec<usize> = (0..buf.rows()).collect();
        for _ in 0..4 {
            rng.shuffle(&mut order);
            for chunk in order.chunks(160) {
                let b = chunk.len();
                let g = RolloutBuffer::gather;
                let net = stepper.model();
                let x = tensor(g(&buf.obs, 2, chunk), [b, 2], &device);
                let (loss, _, _) = rl::ppo_loss(
                    &cfg,
                    net.actor.forward(x.clone()),
                    net.critic.forward(x).reshape([b]),
                    tensor(g(&buf.actions, 1, chunk), [b, 1], &device),
                    tensor(g(&buf.log_probs, 1, chunk), [b], &device),
                    tensor(g(&adv, 1, chunk), [b], &device),
                    tensor(g(&returns, 1, chunk), [b], &device),
                );
                assert!(scalar(loss.clone()).is_finite());
                stepper.step(loss);
            }
        }
    }
    curve
}

#[test]
fn ppo_learns_to_push_a_point_mass_to_the_origin() {
    let curve = train(7, 40);
    let first = curve[..3].iter().sum::<f64>() / 3.0;
    let last = curve[curve.len() - 5..].iter().sum::<f64>() / 5.0;
    // Doing nothing leaves the mean cost at E[x0^2] = 1/3; the learned push cuts it well down.
    assert!(last > first * 0.5, "mean reward per step {first:.4} -> {last:.4}: {curve:?}");
    assert!(last > -0.12, "mean reward per step ends at {last:.4}: {curve:?}");
    assert_eq!(train(7, 3), curve[..3].to_vec(), "the same seed gives the same rollouts");
}
