//! Guided diffusion sampling shared by TRACE and CTG: a strided DDPM or deterministic DDIM loop
//! over a model that predicts the clean sample, with classifier-free weighting and guidance by
//! the gradient of a differentiable objective, either on the clean prediction (TRACE's clean
//! guidance, Eq. 5.8: the gradient is taken through the network) or on the noisy posterior mean
//! (Eq. 5.7, scaled by the posterior variance).
//!
//! The caller owns everything method-specific: the network and its context (`predict`), the
//! objective on clean samples (normalized model space, `[B, ...]` -> per-item loss `[B]`) and the
//! initial noise shape. The noise is drawn from `seed` alone, so a batch's samples are
//! reproducible.

use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor};
use crate::diffusion::Schedule;
use crate::rng::{NormalTensor, Rng};

/// How each denoising step moves from `x_k` to `x_{k-1}` given the (guided) clean prediction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// Ancestral DDPM: the posterior mean plus fresh noise (the thesis's sampler).
    #[default]
    Ddpm,
    /// Deterministic DDIM (eta = 0): what distilled few-step models are trained for.
    Ddim,
}

/// How guidance enters denoising.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GuideMode {
    /// Perturb the predicted clean sample with the gradient taken through the network (TRACE,
    /// CTG).
    Clean,
    /// Perturb the noisy posterior mean, scaled by the posterior variance (prior work).
    Noisy,
    /// CTG's guidance: `steps` Adam steps on the clean prediction itself (the gradient of the
    /// objective with respect to the clean sample, not through the network), each of at most
    /// `scale * sigma_k` per entry, the whole perturbation clipped to the same bound (`sigma_k`
    /// the posterior standard deviation of the step). Robust to the scale of the objective and
    /// to a network whose Jacobian is far from the identity.
    CleanAdam { steps: usize, scale: f64 },
    /// No guidance during denoising (filtering only).
    Off,
}

/// The loop's settings.
#[derive(Clone, Debug)]
pub struct GuidedSampling {
    /// The schedule's K (the model was trained on `Schedule::cosine_default(K)`).
    pub schedule_steps: usize,
    /// Denoising steps (evenly spread over `0..K`; K = full DDPM).
    pub steps: usize,
    pub sampler: Sampler,
    /// Classifier-free weight: `eps = (1 + w) eps_cond - w eps_uncond` (0: conditional only).
    pub cfg_weight: f64,
    pub mode: GuideMode,
    /// Scale of noisy guidance: `mean -= alpha * Sigma_k * grad`. `None`: the summed step sizes
    /// over the schedule equal those of clean guidance (`alpha = K / sum_k Sigma_k`).
    pub noisy_alpha: Option<f64>,
    pub seed: u64,
}

/// Which context the network is conditioned on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Conditioning {
    Full,
    /// The classifier-free "unconditional" context (dropped map and neighbours).
    Dropped,
}

/// Run the loop from noise of `shape` on the autodiff device `device`. `predict(x_k, k, c)`
/// returns the clean prediction for original schedule steps `k` (one per batch row);
/// `objective(x0)` the per-row guidance loss (`None`: unguided). Returns the final clean
/// sample, detached.
pub fn sample<const D: usize>(
    settings: &GuidedSampling,
    shape: [usize; D],
    predict: &dyn Fn(Tensor<D>, &[usize], Conditioning) -> Tensor<D>,
    objective: Option<&dyn Fn(Tensor<D>) -> Tensor<1>>,
    device: &Device,
) -> Tensor<D> {
    let b = shape[0];
    let full = Schedule::cosine_default(settings.schedule_steps);
    let keep = full.even_steps(settings.steps);
    let sched = full.respaced(&keep);
    let mut rng = Rng::new(settings.seed);
    let mut x: Tensor<D> = rng.normal_tensor(shape, device);
    let objective = objective.filter(|_| settings.mode != GuideMode::Off);
    let alpha_noisy = settings.noisy_alpha.unwrap_or_else(|| {
        sched.steps() as f64 / sched.posterior_variance.iter().sum::<f64>().max(1e-12)
    });
    let w = settings.cfg_weight;
    let denoise = |xk: Tensor<D>, k: usize, i: usize| -> Tensor<D> {
        let ks = vec![k; b];
        let x0c = predict(xk.clone(), &ks, Conditioning::Full);
        if w == 0.0 {
            return x0c;
        }
        let x0u = predict(xk.clone(), &ks, Conditioning::Dropped);
        let is = vec![i; b];
        let ec = sched.eps_from_x0(xk.clone(), &is, x0c);
        let eu = sched.eps_from_x0(xk.clone(), &is, x0u);
        sched.x0_from_eps(xk, &is, ec * (1.0 + w) - eu * w)
    };
    let step = |x0: Tensor<D>, xk: Tensor<D>, is: &[usize]| match settings.sampler {
        Sampler::Ddpm => sched.posterior_mean(x0, xk, is),
        Sampler::Ddim => sched.ddim_step(x0, xk, is),
    };
    for i in (0..keep.len()).rev() {
        let is = vec![i; b];
        let mean = match (objective, settings.mode) {
            (Some(obj), GuideMode::Clean) => {
                let xin = x.clone().detach().require_grad();
                let x0 = denoise(xin.clone(), keep[i], i);
                let g = guidance_gradient(&xin, obj(x0.clone()).sum());
                step(x0.detach() - g, x.clone().detach(), &is)
            }
            (Some(obj), GuideMode::CleanAdam { steps, scale }) => {
                let x0 = denoise(x.clone().detach(), keep[i], i).detach();
                let bound = scale * (0.5 * sched.posterior_log_variance_clipped[i]).exp();
                step(adam_perturb(x0, obj, steps, bound), x.clone().detach(), &is)
            }
            (Some(obj), _) => {
                let x0 = denoise(x.clone().detach(), keep[i], i).detach();
                let m = step(x0, x.clone().detach(), &is).require_grad();
                let g = guidance_gradient(&m, obj(m.clone()).sum());
                m.detach() - g * (alpha_noisy * sched.posterior_variance[i])
            }
            (None, _) => {
                let x0 = denoise(x.clone().detach(), keep[i], i).detach();
                step(x0, x.clone().detach(), &is)
            }
        };
        x = if i > 0 && settings.sampler == Sampler::Ddpm {
            let z: Tensor<D> = rng.normal_tensor(shape, device);
            mean + z * (0.5 * sched.posterior_log_variance_clipped[i]).exp()
        } else {
            mean
        }
        .detach();
    }
    x
}

/// The gradient of `loss` at the tracked leaf `x`: zero where the loss does not depend on it (an
/// objective with nothing to act on, such as agent avoidance with one agent).
fn guidance_gradient<const D: usize>(x: &Tensor<D>, loss: Tensor<1>) -> Tensor<D> {
    // `+ 0 * sum(x)` keeps the loss in the graph of `x` when it does not depend on it
    let tracked = loss + x.clone().sum() * 0.0;
    x.grad(&tracked.backward()).unwrap_or_else(|| x.zeros_like().detach())
}

/// `steps` Adam steps (beta 0.9, 0.999) of learning rate `bound` on `x0` under `objective`,
/// the perturbation clipped to `[-bound, bound]` per entry.
fn adam_perturb<const D: usize>(
    x0: Tensor<D>,
    objective: &dyn Fn(Tensor<D>) -> Tensor<1>,
    steps: usize,
    bound: f64,
) -> Tensor<D> {
    let (b1, b2) = (0.9f64, 0.999f64);
    let mut x = x0.clone();
    let mut m = x0.zeros_like();
    let mut v = x0.zeros_like();
    for s in 1..=steps as i32 {
        let xg = x.clone().detach().require_grad();
        let g = guidance_gradient(&xg, objective(xg.clone()).sum());
        m = m * b1 + g.clone() * (1.0 - b1);
        v = v * b2 + g.powi_scalar(2) * (1.0 - b2);
        let m_hat = m.clone() / (1.0 - b1.powi(s));
        let v_hat = v.clone() / (1.0 - b2.powi(s));
        let moved = x - m_hat / (v_hat.sqrt() + 1e-8) * bound;
        x = x0.clone() + (moved - x0.clone()).clamp(-bound, bound);
    }
    x.detach()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, to_vec};

    /// DDIM must land on a constant prediction, and clean guidance toward another point must
    /// move the result there.
    #[test]
    fn ddim_lands_on_the_prediction_and_guidance_moves_it() {
        let dev = cpu().autodiff();
        let target = 0.7f32;
        let predict = |x: Tensor<2>, _: &[usize], _: Conditioning| x * 0.0 + target as f64;
        let mut s = GuidedSampling {
            schedule_steps: 20,
            steps: 5,
            sampler: Sampler::Ddim,
            cfg_weight: 0.0,
            mode: GuideMode::Clean,
            noisy_alpha: None,
            seed: 3,
        };
        let plain = to_vec(sample(&s, [4, 3], &predict, None, &dev));
        assert!(plain.iter().all(|v| (v - target).abs() < 1e-5), "{plain:?}");
        // identity network: the gradient through it of 0.5 (x0 - 2)^2 is x0 - 2, so the
        // guided clean sample of the last step is exactly 2
        let identity = |x: Tensor<2>, _: &[usize], _: Conditioning| x;
        let toward = |x: Tensor<2>| (x - 2.0).powi_scalar(2).sum_dim(1).reshape([4]) * 0.5;
        let guided = to_vec(sample(&s, [4, 3], &identity, Some(&toward), &dev));
        assert!(guided.iter().all(|v| (v - 2.0).abs() < 1e-4), "{guided:?}");
        // CTG's Adam steps on the clean prediction move a constant prediction toward 2, each
        // step by at most the bound: 3 steps of scale 0.1 sigma stay below 0.7 + 0.3 sigma_max
        s.mode = GuideMode::CleanAdam { steps: 3, scale: 0.1 };
        let adam = to_vec(sample(&s, [4, 3], &predict, Some(&toward), &dev));
        assert!(adam.iter().all(|v| *v > target + 1e-3 && *v < 2.0), "{adam:?}");
        // off: guidance is ignored; DDPM with the same seed is reproducible
        s.mode = GuideMode::Off;
        let off = to_vec(sample(&s, [4, 3], &predict, Some(&toward), &dev));
        assert_eq!(off, plain);
        s.sampler = Sampler::Ddpm;
        let a = to_vec(sample(&s, [4, 3], &predict, None, &dev));
        let b = to_vec(sample(&s, [4, 3], &predict, None, &dev));
        assert_eq!(a, b);
        // an objective that does not depend on the sample (agent avoidance with one agent)
        // guides nothing, in every mode, instead of failing
        s.sampler = Sampler::Ddim;
        let constant = |x: Tensor<2>| Tensor::<1>::zeros([4], &x.device());
        for mode in
            [GuideMode::Clean, GuideMode::Noisy, GuideMode::CleanAdam { steps: 2, scale: 0.1 }]
        {
            s.mode = mode;
            let same = to_vec(sample(&s, [4, 3], &predict, Some(&constant), &dev));
            assert_eq!(same, plain, "{mode:?}");
        }
    }
}
