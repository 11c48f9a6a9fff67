//! The model-side state of a batch under optimization: inputs, context and prior encoded once,
//! decoding of host latents, and the per-vehicle quantities every loss is built from.

use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::rng::Rng;

use burn::module::Module;

use crate::batch::{Batch, Inputs};
use crate::config::StriveConfig;
use crate::model::{Decoded, TrafficModel};
use crate::planner::State;
use motionkit_data::traffic::TrafficScene;

/// A batch of scenes with its encodings (map context, prior and posterior), built once.
pub struct Setup<'a> {
    /// The traffic model with its parameters frozen: the attack differentiates only the
    /// latents, so no backward computes (or keeps a graph for) weight gradients.
    pub model: TrafficModel,
    pub cfg: &'a StriveConfig,
    pub batch: Batch,
    pub inp: Inputs,
    pub ctx: Tensor<3>,
    pub prior_mean: Tensor<2>,
    pub prior_logvar: Tensor<2>,
    pub prior_mean_host: Vec<f32>,
    /// Prior standard deviations, host rows (read once: prior sampling runs many times).
    pub prior_std_host: Vec<f32>,
    pub post_mean_host: Vec<f32>,
    pub dev: Device,
}

impl<'a> Setup<'a> {
    pub fn new(
        model: &TrafficModel,
        cfg: &'a StriveConfig,
        batch: Batch,
        dev: &Device,
    ) -> Setup<'a> {
        let model = model.clone().no_grad();
        let inp = Inputs::new(&batch, cfg, dev, None);
        let ctx = model.context(&inp).detach();
        let prior = model.prior(&ctx, &inp, cfg);
        let posterior = model.posterior(&ctx, &inp, cfg);
        let prior_mean = prior.mean.detach();
        let prior_logvar = prior.logvar.detach();
        Setup {
            prior_mean_host: to_vec(prior_mean.clone()),
            prior_std_host: to_vec((prior_logvar.clone() * 0.5).exp()),
            post_mean_host: to_vec(posterior.mean.detach()),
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

    /// Latent rows: `B * N`.
    pub fn rows(&self) -> usize {
        self.batch.b * self.batch.n
    }

    /// Decode host latents into a differentiable z and trajectories.
    pub fn decode(&self, z: &[f32]) -> (Tensor<2>, Decoded) {
        let zt = tensor(z.to_vec(), [self.rows(), self.cfg.latent], &self.dev).require_grad();
        let decoded =
            self.model.decode(&self.ctx, zt.clone(), &self.inp, self.cfg, self.batch.future);
        (zt, decoded)
    }

    /// One stream per scene of the batch, from the seed and the scene's id: what a scene draws
    /// does not depend on the other scenes of its batch.
    pub fn scene_streams(&self, seed: u64) -> Vec<Rng> {
        self.batch.ids.iter().map(|id| Rng::for_item(seed, id)).collect()
    }

    /// One draw of every vehicle's latent from the prior (host rows), each scene's from its own
    /// stream; padding rows (which depend on the batch) take the mean and draw nothing.
    pub fn sample_prior(&self, streams: &mut [Rng]) -> Vec<f32> {
        let std = &self.prior_std_host;
        let (n, l) = (self.batch.n, self.cfg.latent);
        let mut z = self.prior_mean_host.clone();
        for (b, rng) in streams.iter_mut().enumerate() {
            for i in (0..n).filter(|&i| self.batch.is_valid(b, i)) {
                for k in (b * n + i) * l..(b * n + i + 1) * l {
                    z[k] += std[k] * rng.normal() as f32;
                }
            }
        }
        z
    }

    /// Host scene-frame states `[b][slot][t]` decoded from host latents, without gradients.
    pub fn decode_states(&self, z: Vec<f32>) -> Vec<Vec<Vec<State>>> {
        let zt = tensor(z, [self.rows(), self.cfg.latent], &self.dev);
        self.host_states(&self.model.decode(&self.ctx, zt, &self.inp, self.cfg, self.batch.future))
    }

    /// Decoded states `[B, N, T, 4]` `(x, y, h, s)` moved from each scene's frame into its map's
    /// (world) frame, differentiably.
    pub fn world_states(&self, d: &Decoded) -> Tensor<4> {
        let b = d.states.dims()[0];
        let per_scene = |f: &dyn Fn(&motionkit_geometry::Se2) -> f64| {
            tensor(self.batch.frames.iter().map(|p| f(p) as f32).collect(), [b, 1, 1, 1], &self.dev)
        };
        let (px, py, th) = (per_scene(&|p| p.x), per_scene(&|p| p.y), per_scene(&|p| p.theta));
        let (c, sn) = (th.clone().cos(), th.clone().sin());
        let x = d.states.clone().narrow(3, 0, 1);
        let y = d.states.clone().narrow(3, 1, 1);
        let wx = x.clone() * c.clone() - y.clone() * sn.clone() + px;
        let wy = x * sn + y * c + py;
        let h = d.states.clone().narrow(3, 2, 1) + th;
        Tensor::cat(vec![wx, wy, h, d.states.clone().narrow(3, 3, 1)], 3)
    }

    /// `-log p(z_i)` per vehicle, `[B, N]`.
    pub fn prior_nll(&self, z: &Tensor<2>) -> Tensor<2> {
        let prior = DiagGaussian::new(self.prior_mean.clone(), self.prior_logvar.clone());
        (-prior.log_prob(z.clone())).reshape([self.batch.b, self.batch.n])
    }

    /// `-log p(z_i)` per vehicle of host latents, `[B * N]`.
    pub fn prior_nll_host(&self, z: &[f32]) -> Vec<f32> {
        to_vec(self.prior_nll(&tensor(z.to_vec(), [self.rows(), self.cfg.latent], &self.dev)))
    }

    /// Host trajectories `[b][i][t]` of decoded states (scene frame).
    pub fn host_states(&self, d: &Decoded) -> Vec<Vec<Vec<State>>> {
        let v = to_vec(d.states.clone());
        let (b, n, t) = (self.batch.b, self.batch.n, self.batch.future);
        let state = |o: usize| [v[o] as f64, v[o + 1] as f64, v[o + 2] as f64, v[o + 3] as f64];
        (0..b)
            .map(|bi| {
                (0..n)
                    .map(|i| (0..t).map(|k| state(((bi * n + i) * t + k) * 4)).collect())
                    .collect()
            })
            .collect()
    }

    /// `[B, N, T, 4]` tensor of host scene-frame targets `(x, y, cos h, sin h)`.
    pub fn target_tensor(&self, traj: &[Vec<Vec<State>>]) -> Tensor<4> {
        let (b, n, t) = (self.batch.b, self.batch.n, self.batch.future);
        let mut v = Vec::with_capacity(b * n * t * 4);
        for scene in &traj[..b] {
            for vehicle in &scene[..n] {
                for s in &vehicle[..t] {
                    v.extend_from_slice(&[
                        s[0] as f32,
                        s[1] as f32,
                        s[2].cos() as f32,
                        s[2].sin() as f32,
                    ]);
                }
            }
        }
        tensor(v, [b, n, t, 4], &self.dev)
    }

    /// Per-vehicle squared error `[B, N]` of decoded trajectories to targets (positions in m,
    /// heading vectors), mean over time.
    pub fn match_err(&self, d: &Decoded, target: &Tensor<4>) -> Tensor<2> {
        let (b, n) = (self.batch.b, self.batch.n);
        (d.xycs() - target.clone()).powi_scalar(2).sum_dim(3).mean_dim(2).reshape([b, n])
    }

    /// A `[B, N]` mask tensor from per-row values.
    pub fn row_tensor(&self, values: Vec<f32>) -> Tensor<2> {
        tensor(values, [self.batch.b, self.batch.n], &self.dev)
    }

    /// Per-row values (length `B * N`) repeated for every latent dimension.
    pub fn per_latent(&self, rows: &[f32]) -> Vec<f32> {
        rows.iter().flat_map(|&m| std::iter::repeat_n(m, self.cfg.latent)).collect()
    }
}

/// Some scenes of a batch, and the setup built on exactly them (`None` while they are the
/// whole batch): optimization loops decode only the scenes still being optimized. A scene's slots keep their order in both, so its latent
/// rows move between the two layouts by copying.
pub struct SceneSubset<'s> {
    pub scenes: Vec<usize>,
    own: Option<Setup<'s>>,
    /// Slots per scene of the active setup.
    n: usize,
}

impl<'s> SceneSubset<'s> {
    pub fn full(setup: &Setup<'s>) -> SceneSubset<'s> {
        SceneSubset { scenes: (0..setup.batch.b).collect(), own: None, n: setup.batch.n }
    }

    /// A setup built on the scenes `keep` of the full batch.
    pub fn of(full: &Setup<'s>, scenes: &[&TrafficScene], keep: Vec<usize>) -> SceneSubset<'s> {
        let picked: Vec<&TrafficScene> = keep.iter().map(|&bi| scenes[bi]).collect();
        let maps = keep.iter().map(|&bi| full.batch.maps[bi].clone()).collect();
        let batch = Batch::with_maps(&picked, maps, full.cfg);
        let own = Setup::new(&full.model, full.cfg, batch, &full.dev);
        SceneSubset { n: own.batch.n, scenes: keep, own: Some(own) }
    }

    pub fn setup<'a>(&'a self, full: &'a Setup<'s>) -> &'a Setup<'s> {
        self.own.as_ref().unwrap_or(full)
    }

    /// The active scenes' rows of full-batch latents `[B * n * l]`.
    pub fn gather(&self, z: &[f32], n: usize, l: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.scenes.len() * self.n * l);
        for &bi in &self.scenes {
            out.extend_from_slice(&z[bi * n * l..(bi * n + self.n) * l]);
        }
        out
    }

    /// Active-layout values back in the full layout, zero elsewhere.
    pub fn scatter(&self, v: &[f32], b: usize, n: usize, l: usize) -> Vec<f32> {
        let mut out = vec![0.0; b * n * l];
        self.write_into(v, &mut out, n, l);
        out
    }

    /// Active-layout values over the active scenes' rows of the full-layout `z`.
    pub fn write_into(&self, v: &[f32], z: &mut [f32], n: usize, l: usize) {
        for (j, &bi) in self.scenes.iter().enumerate() {
            z[bi * n * l..(bi * n + self.n) * l]
                .copy_from_slice(&v[j * self.n * l..(j + 1) * self.n * l]);
        }
    }

    /// Per-scene host states of the active setup, indexed by full-batch scene.
    pub fn spread(&self, states: Vec<Vec<Vec<State>>>, b: usize) -> Vec<Option<Vec<Vec<State>>>> {
        let mut out = vec![None; b];
        for (&bi, s) in self.scenes.iter().zip(states) {
            out[bi] = Some(s);
        }
        out
    }
}
