//! The controller's networks: actor (action means), critic (normalized value) and AMP
//! discriminator, each an MLP with ReLU, held in one module so that one optimizer steps the
//! joint loss (pacer.md §6). The action distribution is Gaussian with a fixed `sigma`.

use burn::module::Module;

use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::nn::mlp::{Mlp, MlpConfig};
use serde::{Deserialize, Serialize};

use crate::humanoid::HINGE_COUNT;

/// Sizes of the networks and the action noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    pub obs_dim: usize,
    pub amp_dim: usize,
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub disc_hidden: Vec<usize>,
    /// Fixed standard deviation of the actions (the reference's log-std -2.9).
    pub action_sigma: f32,
}

impl PolicyConfig {
    /// The reference's sizes ([2048, 1024] actor and critic, [1024, 512] discriminator).
    pub fn paper(obs_dim: usize, amp_dim: usize) -> PolicyConfig {
        PolicyConfig {
            obs_dim,
            amp_dim,
            actor_hidden: vec![2048, 1024],
            critic_hidden: vec![2048, 1024],
            disc_hidden: vec![1024, 512],
            action_sigma: (-2.9f32).exp(),
        }
    }

    /// Sized for 2 CPU cores.
    pub fn small(obs_dim: usize, amp_dim: usize) -> PolicyConfig {
        PolicyConfig {
            actor_hidden: vec![256, 128],
            critic_hidden: vec![256, 128],
            disc_hidden: vec![256, 128],
            ..PolicyConfig::paper(obs_dim, amp_dim)
        }
    }

    /// A tiny one for tests.
    pub fn tiny(obs_dim: usize, amp_dim: usize) -> PolicyConfig {
        PolicyConfig {
            actor_hidden: vec![32],
            critic_hidden: vec![32],
            disc_hidden: vec![32],
            ..PolicyConfig::paper(obs_dim, amp_dim)
        }
    }

    fn widths(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
        std::iter::once(input)
            .chain(hidden.iter().copied())
            .chain(std::iter::once(output))
            .collect()
    }

    /// The networks; the actor's last layer starts at a hundredth of its usual scale, so that the
    /// first actions sit near 0 (the rest pose) as in Andrychowicz et al. 2021, "What matters in
    /// on-policy reinforcement learning".
    pub fn init(&self, device: &Device) -> PolicyNet {
        let mut actor = MlpConfig::new(Self::widths(self.obs_dim, &self.actor_hidden, HINGE_COUNT))
            .init(device);
        let last = actor.layers.last_mut().expect("an MLP has layers");
        last.weight = last.weight.clone().map(|w| {
            let (dims, device) = (w.dims(), w.device());
            let scaled = to_vec(w).into_iter().map(|x| x * 0.01).collect();
            burn::module::Parameter::set_require_grad(tensor(scaled, dims, &device), true)
        });
        PolicyNet {
            actor,
            critic: MlpConfig::new(Self::widths(self.obs_dim, &self.critic_hidden, 1)).init(device),
            disc: MlpConfig::new(Self::widths(self.amp_dim, &self.disc_hidden, 1)).init(device),
        }
    }
}

impl ModelConfig for PolicyConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        if self.obs_dim == 0 || self.amp_dim == 0 {
            return Err("obs_dim, amp_dim: expected positive sizes".into());
        }
        for (name, h) in [
            ("actor_hidden", &self.actor_hidden),
            ("critic_hidden", &self.critic_hidden),
            ("disc_hidden", &self.disc_hidden),
        ] {
            if h.is_empty() || h.contains(&0) {
                return Err(format!("{name}: expected at least one positive width, found {h:?}"));
            }
        }
        if !(self.action_sigma > 0.0 && self.action_sigma.is_finite()) {
            return Err(format!(
                "action_sigma: expected a positive number, found {}",
                self.action_sigma
            ));
        }
        Ok(())
    }
}

/// Actor, critic and discriminator.
#[derive(Module, Debug)]
pub struct PolicyNet {
    pub actor: Mlp,
    pub critic: Mlp,
    pub disc: Mlp,
}

impl PolicyNet {
    /// Action means `[B, 69]` of normalized observations `[B, obs_dim]`.
    pub fn act(&self, obs: Tensor<2>) -> Tensor<2> {
        self.actor.forward(obs)
    }
    /// Normalized values `[B]`.
    pub fn value(&self, obs: Tensor<2>) -> Tensor<1> {
        let b = obs.dims()[0];
        self.critic.forward(obs).reshape([b])
    }
    /// Discriminator logits `[B]` of normalized windows `[B, amp_dim]`.
    pub fn logit(&self, amp: Tensor<2>) -> Tensor<1> {
        let b = amp.dims()[0];
        self.disc.forward(amp).reshape([b])
    }
}

impl PolicyNet {
    /// Discriminator logits `[B]` and the gradient penalty `mean_b ||d logit / d x_b||^2`
    /// (a scalar `[1]`), differentiable in the weights by first-order autodiff: for a ReLU MLP
    /// the input gradient is `W_1 (m_1 . W_2 (m_2 . w_3))` with the activation masks `m_i`
    /// constant (exact almost everywhere), so no second derivative is needed.
    pub fn logit_and_gradient_penalty(&self, x: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
        let layers = &self.disc.layers;
        let b = x.dims()[0];
        let mut h = x;
        let mut masks = Vec::with_capacity(layers.len());
        for (i, layer) in layers.iter().enumerate() {
            let z = motionkit_core::kernels::linear(layer, h);
            if i + 1 < layers.len() {
                masks.push(z.clone().detach().greater_elem(0.0).float());
                h = burn::tensor::activation::relu(z);
            } else {
                h = z;
            }
        }
        let last = layers.last().expect("an MLP has layers").weight.val(); // [width, 1]
        let width = last.dims()[0];
        let mut g = last.reshape([1, width]).repeat_dim(0, b);
        for i in (0..layers.len() - 1).rev() {
            g = (g * masks[i].clone()).matmul(layers[i].weight.val().transpose());
        }
        let penalty = g.powi_scalar(2).sum_dim(1).mean();
        (h.reshape([b]), penalty)
    }
}

/// The style reward of discriminator logits: `-log(max(1 - sigmoid(D), 1e-4)) * scale`.
pub fn style_reward(logit: f32, scale: f32) -> f32 {
    let p = 1.0 / (1.0 + (-logit).exp());
    -(1.0 - p).max(1e-4).ln() * scale
}
