//! The HuMoR CVAE (thesis 2.3): a learned conditional prior `p(z | x_{t-1})`, a posterior
//! `q(z | x_{t-1}, x_t)` and a decoder `(x_{t-1}, z) -> (Δx, contact logits)` whose output is
//! composed with the input (rotations `R_t = exp(Δ) R_{t-1}`, the rest added).
//!
//! Every MLP is `Linear -> [GroupNorm -> ReLU -> Linear]*`; the decoder feeds `z` into every
//! layer. Shapes: states `[N, 339]` in the canonical frame of `x_{t-1}` ([`crate::state`]),
//! latents `[N, latent]`, decoder output `[N, 207 (+9 contacts)]`.

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::dist::DiagGaussian;
use motionkit_core::nn::mlp::{Mlp, MlpConfig, NormKind, RolledMlp};
pub use motionkit_core::preset::Preset;
use motionkit_core::rotation::{axis_angle_to_matrix, small_matmul};
use serde::{Deserialize, Serialize};

use crate::state::{BODY_ROTATIONS, JOINT_COUNT, STATE};

/// Decoder outputs before the contacts: Δtrans 3, Δtrans_vel 3, Δroot 3 (axis-angle),
/// Δroot_vel 3, Δpose 63 (axis-angle), Δjoints 66, Δjoints_vel 66.
pub const DELTA: usize = 207;
pub const CONTACTS: usize = 9;

/// The thesis ablations (Table 2.1); MVAE is all four.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ablations {
    /// Predict the next state itself instead of its change.
    #[serde(default)]
    pub no_delta: bool,
    /// No contact outputs or contact losses.
    #[serde(default)]
    pub no_contacts: bool,
    /// No body-model joint and consistency losses.
    #[serde(default)]
    pub no_body_loss: bool,
    /// A standard normal prior instead of the learned conditional one.
    #[serde(default)]
    pub standard_prior: bool,
}

impl Ablations {
    pub const MVAE: Ablations =
        Ablations { no_delta: true, no_contacts: true, no_body_loss: true, standard_prior: true };
}

/// Loss weights of the reference (`configs/train_humor.cfg`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    pub reconstruction: f64,
    /// KL weight, reached linearly over `kl_anneal_steps`.
    pub kl: f64,
    pub kl_anneal_steps: usize,
    /// Body-model joints (from the decoded rotations) against the data's joints.
    pub body_joints: f64,
    /// Body-model joints against the decoded joints.
    pub consistency: f64,
    pub contact_bce: f64,
    /// `sigmoid(logit) |v|^2` on the contact joints' decoded velocities.
    pub contact_velocity: f64,
}

/// The model (saved as the checkpoint's `config.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HumorConfig {
    pub preset: Preset,
    pub latent: usize,
    /// Widths of the prior and posterior hidden layers.
    pub encoder_hidden: Vec<usize>,
    /// Widths of the decoder hidden layers.
    pub decoder_hidden: Vec<usize>,
    pub groups: usize,
    pub ablations: Ablations,
    pub losses: LossWeights,
    /// Frames rolled out per training window.
    pub window: usize,
    /// Scheduled sampling: ground-truth inputs until this step, then the chance of a
    /// ground-truth input falls linearly to 0.1 until `autoregressive_from`, after which every
    /// input is the model's own (detached) prediction.
    pub ground_truth_until: usize,
    pub autoregressive_from: usize,
}

impl HumorConfig {
    /// `paper`: the reference (posterior 678 -> 1024x4 -> 96, decoder 387 -> 1024, 1024, 512 ->
    /// 216, latent 48, GroupNorm 16). `small`: 256-wide, 2 hidden layers, trains on 2 cores.
    /// `tiny`: tests.
    pub fn preset(preset: Preset) -> HumorConfig {
        let losses = LossWeights {
            reconstruction: 1.0,
            kl: 4e-4,
            kl_anneal_steps: 2000,
            body_joints: 1.0,
            consistency: 1.0,
            contact_bce: 0.01,
            contact_velocity: 0.01,
        };
        let small = HumorConfig {
            preset,
            latent: 48,
            encoder_hidden: vec![256, 256],
            decoder_hidden: vec![256, 256],
            groups: 16,
            ablations: Ablations::default(),
            losses,
            window: 10,
            ground_truth_until: 1000,
            autoregressive_from: 2000,
        };
        match preset {
            Preset::Small => small,
            Preset::Paper => HumorConfig {
                encoder_hidden: vec![1024; 4],
                decoder_hidden: vec![1024, 1024, 512],
                ground_truth_until: 10_000,
                autoregressive_from: 20_000,
                losses: LossWeights { kl_anneal_steps: 50_000, ..small.losses.clone() },
                ..small
            },
            Preset::Tiny => HumorConfig {
                latent: 8,
                encoder_hidden: vec![32],
                decoder_hidden: vec![32],
                window: 3,
                ground_truth_until: 2,
                autoregressive_from: 4,
                losses: LossWeights { kl_anneal_steps: 4, ..small.losses.clone() },
                ..small
            },
        }
    }

    pub fn out_dim(&self) -> usize {
        DELTA + if self.ablations.no_contacts { 0 } else { CONTACTS }
    }

    pub fn init(&self, device: &Device) -> Humor {
        let mlp = |input: usize, hidden: &[usize], output: usize, skip: usize| {
            let mut widths = vec![input];
            widths.extend(hidden);
            widths.push(output);
            MlpConfig::new(widths)
                .with_norm(NormKind::Group { groups: self.groups })
                .with_skip(skip)
                .init(device)
        };
        Humor {
            prior: (!self.ablations.standard_prior)
                .then(|| mlp(STATE, &self.encoder_hidden, 2 * self.latent, 0)),
            posterior: mlp(2 * STATE, &self.encoder_hidden, 2 * self.latent, 0),
            decoder: mlp(STATE + self.latent, &self.decoder_hidden, self.out_dim(), self.latent),
            latent: self.latent,
            no_delta: self.ablations.no_delta,
            contacts: !self.ablations.no_contacts,
        }
    }
}

impl ModelConfig for HumorConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        if self.latent == 0 || self.encoder_hidden.is_empty() || self.decoder_hidden.is_empty() {
            return Err(
                "latent, encoder_hidden and decoder_hidden must be non-empty and positive".into()
            );
        }
        if let Some(w) = self
            .encoder_hidden
            .iter()
            .chain(&self.decoder_hidden)
            .find(|w| self.groups == 0 || **w % self.groups != 0)
        {
            return Err(format!("groups: {} groups do not divide hidden width {w}", self.groups));
        }
        if self.window == 0 {
            return Err("window: expected at least one frame".into());
        }
        if self.autoregressive_from < self.ground_truth_until {
            return Err("autoregressive_from must not come before ground_truth_until".into());
        }
        Ok(())
    }
}

/// The CVAE.
#[derive(Module, Debug)]
pub struct Humor {
    pub prior: Option<Mlp>,
    pub posterior: Mlp,
    pub decoder: Mlp,
    #[module(skip)]
    pub latent: usize,
    #[module(skip)]
    pub no_delta: bool,
    #[module(skip)]
    pub contacts: bool,
}

/// A decoded transition.
#[derive(Clone, Debug)]
pub struct Decoded {
    /// The next state `[N, 339]` (canonical frame of the input).
    pub state: Tensor<2>,
    /// Contact logits `[N, 9]`, when the model has contacts.
    pub contacts: Option<Tensor<2>>,
}

impl Humor {
    /// `p(z | x_{t-1})` of canonical states `[N, 339]`.
    pub fn prior(&self, x_prev: Tensor<2>) -> DiagGaussian {
        match &self.prior {
            Some(p) => DiagGaussian::from_params(p.forward(x_prev)),
            None => self.standard_prior(&x_prev),
        }
    }

    /// The standard normal prior of the ablation, one row per input.
    fn standard_prior(&self, x_prev: &Tensor<2>) -> DiagGaussian {
        let n = x_prev.dims()[0];
        let zero = Tensor::<2>::zeros([n, self.latent], &x_prev.device());
        DiagGaussian::new(zero.clone(), zero)
    }

    /// `q(z | x_{t-1}, x_t)`.
    pub fn posterior(&self, x_prev: Tensor<2>, x_next: Tensor<2>) -> DiagGaussian {
        DiagGaussian::from_params(self.posterior.forward(Tensor::cat(vec![x_prev, x_next], 1)))
    }

    /// Decode latents `[N, latent]` into the next state.
    pub fn decode(&self, x_prev: Tensor<2>, z: Tensor<2>) -> Decoded {
        let out =
            self.decoder.forward_skip(Tensor::cat(vec![x_prev.clone(), z.clone()], 1), Some(z));
        self.decoded(x_prev, out)
    }

    /// The decoder's output `[N, 207 (+ 9)]` as the next state and contact logits.
    fn decoded(&self, x_prev: Tensor<2>, out: Tensor<2>) -> Decoded {
        let contacts = self.contacts.then(|| out.clone().narrow(1, DELTA, CONTACTS));
        Decoded { state: compose(x_prev, out.narrow(1, 0, DELTA), self.no_delta), contacts }
    }

    /// The model opened for one rollout that applies it at every step (a training window):
    /// the same three networks, with each layer's weight gradient deferred to one product over
    /// all steps ([`Mlp::rolled`]). Open it once per rollout.
    pub fn rolled(&self) -> RolledHumor<'_> {
        RolledHumor {
            model: self,
            prior: self.prior.as_ref().map(Mlp::rolled),
            posterior: self.posterior.rolled(),
            decoder: self.decoder.rolled(),
        }
    }
}

/// [`Humor`] opened for one rollout ([`Humor::rolled`]): the same `prior`, `posterior` and
/// `decode`.
pub struct RolledHumor<'a> {
    pub model: &'a Humor,
    prior: Option<RolledMlp<'a>>,
    posterior: RolledMlp<'a>,
    decoder: RolledMlp<'a>,
}

impl RolledHumor<'_> {
    /// [`Humor::prior`].
    pub fn prior(&self, x_prev: Tensor<2>) -> DiagGaussian {
        match &self.prior {
            Some(p) => DiagGaussian::from_params(p.forward(x_prev)),
            None => self.model.standard_prior(&x_prev),
        }
    }

    /// [`Humor::posterior`].
    pub fn posterior(&self, x_prev: Tensor<2>, x_next: Tensor<2>) -> DiagGaussian {
        DiagGaussian::from_params(self.posterior.forward(Tensor::cat(vec![x_prev, x_next], 1)))
    }

    /// [`Humor::decode`].
    pub fn decode(&self, x_prev: Tensor<2>, z: Tensor<2>) -> Decoded {
        let out =
            self.decoder.forward_skip(Tensor::cat(vec![x_prev.clone(), z.clone()], 1), Some(z));
        self.model.decoded(x_prev, out)
    }
}

/// The next state from the input and the decoder's first 207 outputs.
pub fn compose(x_prev: Tensor<2>, out: Tensor<2>, absolute: bool) -> Tensor<2> {
    let n = x_prev.dims()[0];
    let o = |at: usize, len: usize| out.clone().narrow(1, at, len);
    let x = |at: usize, len: usize| x_prev.clone().narrow(1, at, len);
    let add = |a: Tensor<2>, d: Tensor<2>| if absolute { d } else { a + d };
    let rotate = |aa: Tensor<2>, prev: Tensor<2>, count: usize| {
        let r = axis_angle_to_matrix(aa.reshape([n * count, 3]));
        let r = if absolute { r } else { small_matmul(r, prev.reshape([n * count, 3, 3])) };
        r.reshape([n, count * 9])
    };
    Tensor::cat(
        vec![
            add(x(0, 3), o(0, 3)),
            add(x(3, 3), o(3, 3)),
            rotate(o(6, 3), x(6, 9), 1),
            add(x(15, 3), o(9, 3)),
            rotate(o(12, 63), x(18, BODY_ROTATIONS * 9), BODY_ROTATIONS),
            add(x(207, 66), o(75, JOINT_COUNT * 3)),
            add(x(273, 66), o(141, JOINT_COUNT * 3)),
        ],
        1,
    )
}
