//! Diffusion schedules (cosine betas) and the closed-form quantities of DDPM: q_sample, posterior
//! mean/variance, eps <-> x0.

use crate::backend::{Device, Tensor, tensor_f64};

/// A discrete DDPM schedule of `K` steps, step `k` in `0..K` (k = 0 is the least noisy).
#[derive(Clone, Debug)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    pub posterior_log_variance_clipped: Vec<f64>,
    pub posterior_mean_coef1: Vec<f64>,
    pub posterior_mean_coef2: Vec<f64>,
}

impl Schedule {
    /// Cosine schedule of Nichol & Dhariwal: `abar(t) = cos^2(((t/K)+s)/(1+s) * pi/2)`, betas
    /// clipped at `max_beta`.
    pub fn cosine(k: usize, s: f64, max_beta: f64) -> Self {
        let f =
            |t: f64| (((t / k as f64) + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let betas = (0..k).map(|i| (1.0 - f(i as f64 + 1.0) / f(i as f64)).min(max_beta)).collect();
        Self::from_betas(betas)
    }

    /// Default used by TRACE/Diffuser: cosine, s = 0.008, clip 0.999.
    pub fn cosine_default(k: usize) -> Self {
        Self::cosine(k, 0.008, 0.999)
    }

    pub fn from_betas(betas: Vec<f64>) -> Self {
        let k = betas.len();
        let mut ac = Vec::with_capacity(k);
        let mut p = 1.0;
        for b in &betas {
            p *= 1.0 - b;
            ac.push(p);
        }
        let mut acp = vec![1.0];
        acp.extend_from_slice(&ac[..k - 1]);
        let pv: Vec<f64> = (0..k).map(|i| betas[i] * (1.0 - acp[i]) / (1.0 - ac[i])).collect();
        let plv = (0..k)
            .map(|i| {
                if i == 0 { pv.get(1).copied().unwrap_or(pv[0]) } else { pv[i] }.max(1e-20).ln()
            })
            .collect();
        let c1 = (0..k).map(|i| betas[i] * acp[i].sqrt() / (1.0 - ac[i])).collect();
        let c2 = (0..k).map(|i| (1.0 - acp[i]) * (1.0 - betas[i]).sqrt() / (1.0 - ac[i])).collect();
        Self {
            betas,
            alphas_cumprod: ac,
            alphas_cumprod_prev: acp,
            posterior_variance: pv,
            posterior_log_variance_clipped: plv,
            posterior_mean_coef1: c1,
            posterior_mean_coef2: c2,
        }
    }

    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// A strided sub-schedule over the given increasing original steps (DDPM respacing):
    /// the betas are recomputed so that the cumulative alphas match at the kept steps.
    pub fn respaced(&self, keep: &[usize]) -> Self {
        let mut last = 1.0;
        let betas = keep
            .iter()
            .map(|&k| {
                let b = 1.0 - self.alphas_cumprod[k] / last;
                last = self.alphas_cumprod[k];
                b
            })
            .collect();
        Self::from_betas(betas)
    }

    /// `n` evenly spaced steps of `0..K`, always including 0 and K-1.
    pub fn even_steps(&self, n: usize) -> Vec<usize> {
        let k = self.steps();
        let n = n.clamp(1, k);
        if n == 1 {
            return vec![k - 1];
        }
        let mut v: Vec<usize> = (0..n)
            .map(|i| ((i as f64) * (k - 1) as f64 / (n - 1) as f64).round() as usize)
            .collect();
        v.dedup();
        v
    }

    /// Per-batch coefficient `table[k_b]` shaped `[B, 1, ..., 1]` to broadcast against a rank-D
    /// tensor.
    pub fn coef<const D: usize>(table: &[f64], ks: &[usize], device: &Device) -> Tensor<D> {
        let mut shape = [1usize; D];
        shape[0] = ks.len();
        tensor_f64(ks.iter().map(|&k| table[k]).collect(), shape, device)
    }

    /// `x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps`.
    pub fn q_sample<const D: usize>(
        &self,
        x0: Tensor<D>,
        ks: &[usize],
        noise: Tensor<D>,
    ) -> Tensor<D> {
        let dev = x0.device();
        let a: Vec<f64> = self.alphas_cumprod.iter().map(|a| a.sqrt()).collect();
        let b: Vec<f64> = self.alphas_cumprod.iter().map(|a| (1.0 - a).sqrt()).collect();
        x0 * Self::coef::<D>(&a, ks, &dev) + noise * Self::coef::<D>(&b, ks, &dev)
    }

    /// Mean of `q(x_{k-1} | x_k, x0)`.
    pub fn posterior_mean<const D: usize>(
        &self,
        x0: Tensor<D>,
        xk: Tensor<D>,
        ks: &[usize],
    ) -> Tensor<D> {
        let dev = x0.device();
        x0 * Self::coef::<D>(&self.posterior_mean_coef1, ks, &dev)
            + xk * Self::coef::<D>(&self.posterior_mean_coef2, ks, &dev)
    }

    /// `eps = (x_k - sqrt(abar) x0) / sqrt(1 - abar)`.
    pub fn eps_from_x0<const D: usize>(
        &self,
        xk: Tensor<D>,
        ks: &[usize],
        x0: Tensor<D>,
    ) -> Tensor<D> {
        let dev = xk.device();
        let a: Vec<f64> = self.alphas_cumprod.iter().map(|a| (1.0 / a).sqrt()).collect();
        let b: Vec<f64> = self.alphas_cumprod.iter().map(|a| (1.0 / a - 1.0).sqrt()).collect();
        (xk * Self::coef::<D>(&a, ks, &dev) - x0) / Self::coef::<D>(&b, ks, &dev)
    }

    /// Coefficients of the deterministic DDIM step (eta = 0) at `k`:
    /// `x_{k-1} = c_x0 x0 + c_xk x_k` with `c_xk = sqrt((1 - abar_{k-1}) / (1 - abar_k))` and
    /// `c_x0 = sqrt(abar_{k-1}) - c_xk sqrt(abar_k)` (the noise direction of `x_k` is kept).
    fn ddim_coefficients(&self) -> (Vec<f64>, Vec<f64>) {
        let r: Vec<f64> = (0..self.steps())
            .map(|i| ((1.0 - self.alphas_cumprod_prev[i]) / (1.0 - self.alphas_cumprod[i])).sqrt())
            .collect();
        let c0 = (0..self.steps())
            .map(|i| self.alphas_cumprod_prev[i].sqrt() - r[i] * self.alphas_cumprod[i].sqrt())
            .collect();
        (c0, r)
    }

    /// One deterministic DDIM step from `x_k` to `x_{k-1}` given the predicted clean `x0`
    /// (at `k = 0` it returns `x0`).
    pub fn ddim_step<const D: usize>(
        &self,
        x0: Tensor<D>,
        xk: Tensor<D>,
        ks: &[usize],
    ) -> Tensor<D> {
        let dev = x0.device();
        let (c0, r) = self.ddim_coefficients();
        x0 * Self::coef::<D>(&c0, ks, &dev) + xk * Self::coef::<D>(&r, ks, &dev)
    }

    /// The `x0` whose DDIM step from `x_k` lands exactly on `x_prev`: the target a distilled
    /// student learns from its teacher's several steps.
    pub fn ddim_x0_target<const D: usize>(
        &self,
        xk: Tensor<D>,
        x_prev: Tensor<D>,
        ks: &[usize],
    ) -> Tensor<D> {
        let dev = xk.device();
        let (c0, r) = self.ddim_coefficients();
        (x_prev - xk * Self::coef::<D>(&r, ks, &dev)) / Self::coef::<D>(&c0, ks, &dev)
    }

    /// `x0 = (x_k - sqrt(1 - abar) eps) / sqrt(abar)`.
    pub fn x0_from_eps<const D: usize>(
        &self,
        xk: Tensor<D>,
        ks: &[usize],
        eps: Tensor<D>,
    ) -> Tensor<D> {
        let dev = xk.device();
        let a: Vec<f64> = self.alphas_cumprod.iter().map(|a| (1.0 / a).sqrt()).collect();
        let b: Vec<f64> = self.alphas_cumprod.iter().map(|a| (1.0 / a - 1.0).sqrt()).collect();
        xk * Self::coef::<D>(&a, ks, &dev) - eps * Self::coef::<D>(&b, ks, &dev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    #[test]
    fn cosine_schedule_matches_closed_form() {
        let s = Schedule::cosine_default(100);
        assert_eq!(s.steps(), 100);
        // abar_k = f(k+1)/f(0) for the unclipped part
        let f =
            |t: f64| (((t / 100.0) + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        for k in [0usize, 10, 50, 98] {
            let want = f(k as f64 + 1.0) / f(0.0);
            assert!(
                (s.alphas_cumprod[k] - want).abs() < 1e-9,
                "k={k}: {} vs {want}",
                s.alphas_cumprod[k]
            );
        }
        assert!((s.betas[99] - 0.999).abs() < 1e-12, "last beta is clipped");
        assert!(s.betas.windows(2).all(|w| w[1] >= w[0]), "betas increase");
        // posterior variance formula
        let k = 40;
        let want = s.betas[k] * (1.0 - s.alphas_cumprod[k - 1]) / (1.0 - s.alphas_cumprod[k]);
        assert!((s.posterior_variance[k] - want).abs() < 1e-12);
    }

    #[test]
    fn q_sample_posterior_and_eps_roundtrip() {
        let dev = cpu();
        let s = Schedule::cosine_default(100);
        let x0 = tensor(vec![1.0, -2.0, 0.5, 3.0], [2, 1, 2], &dev);
        let eps = tensor(vec![0.3, 0.1, -1.0, 2.0], [2, 1, 2], &dev);
        let ks = [10usize, 70];
        let xk = s.q_sample(x0.clone(), &ks, eps.clone());
        let got = to_vec(xk.clone());
        let x0v = [1.0, -2.0, 0.5, 3.0];
        let ev = [0.3, 0.1, -1.0, 2.0];
        for i in 0..4 {
            let a = s.alphas_cumprod[ks[i / 2]];
            let want = a.sqrt() * x0v[i] + (1.0 - a).sqrt() * ev[i];
            assert!((got[i] as f64 - want).abs() < 1e-5);
        }
        let eps_back = to_vec(s.eps_from_x0(xk.clone(), &ks, x0.clone()));
        for i in 0..4 {
            assert!((eps_back[i] as f64 - ev[i]).abs() < 1e-3, "eps roundtrip {i}");
        }
        let x0_back = to_vec(s.x0_from_eps(xk.clone(), &ks, eps));
        for i in 0..4 {
            assert!((x0_back[i] as f64 - x0v[i]).abs() < 1e-3, "x0 roundtrip {i}");
        }
        // posterior mean closed form: coef1 x0 + coef2 xk
        let pm = to_vec(s.posterior_mean(x0, xk, &ks));
        for i in 0..4 {
            let k = ks[i / 2];
            let want =
                s.posterior_mean_coef1[k] * x0v[i] + s.posterior_mean_coef2[k] * got[i] as f64;
            assert!((pm[i] as f64 - want).abs() < 1e-5);
        }
    }

    #[test]
    fn respacing_keeps_cumulative_alphas() {
        let s = Schedule::cosine_default(100);
        let keep = s.even_steps(10);
        assert_eq!(keep.first(), Some(&0));
        assert_eq!(keep.last(), Some(&99));
        let r = s.respaced(&keep);
        for (i, &k) in keep.iter().enumerate() {
            assert!((r.alphas_cumprod[i] - s.alphas_cumprod[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn ddim_keeps_the_noise_direction_and_its_target_inverts_it() {
        let dev = cpu();
        let full = Schedule::cosine_default(100);
        let sched = full.respaced(&full.even_steps(8));
        let x0 = tensor(vec![0.3f32, -1.2, 0.7, 2.0], [2, 2], &dev);
        let eps = tensor(vec![-0.5f32, 0.9, 1.4, -0.2], [2, 2], &dev);
        let ks = [5usize, 0];
        let xk = sched.q_sample(x0.clone(), &ks, eps.clone());
        let prev = sched.ddim_step(x0.clone(), xk.clone(), &ks);
        // row 0 lands on q_sample at step 4 with the same noise; row 1 (k = 0) on x0 itself
        let want4 = to_vec(sched.q_sample(x0.clone(), &[4, 4], eps.clone()));
        let got = to_vec(prev.clone());
        let x0v = to_vec(x0.clone());
        for j in 0..2 {
            assert!((got[j] - want4[j]).abs() < 1e-5, "{got:?} vs {want4:?}");
            assert!((got[2 + j] - x0v[2 + j]).abs() < 1e-5, "{got:?}");
        }
        let back = to_vec(sched.ddim_x0_target(xk, prev, &ks));
        for (a, b) in back.iter().zip(&x0v) {
            assert!((a - b).abs() < 1e-4, "{back:?} vs {x0v:?}");
        }
    }
}
