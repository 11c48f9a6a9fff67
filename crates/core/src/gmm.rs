//! Gaussian mixtures with full covariances, fitted by EM from a k-means++ / Lloyd start (the
//! initial-state prior of HuMoR is one with 12 components). Fitting and sampling run on the host
//! in f64; [`Gmm::log_prob_tensor`] evaluates the density on tensors, differentiably, for use as a
//! prior term in optimization.

use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor, tensor_f64};
use crate::kmeans::kmeans;
use crate::linalg::{cholesky, forward_solve, lower_inverse};
use crate::rng::Rng;
use crate::{Error, Result};

/// How a mixture is fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GmmConfig {
    pub components: usize,
    /// EM iterations at most.
    pub max_iters: usize,
    /// Stop when the mean log-likelihood per point improves by less than this.
    pub tol: f64,
    /// Added to every covariance diagonal (keeps components of few points invertible).
    pub reg_covar: f64,
    /// Lloyd iterations of the k-means start.
    pub kmeans_iters: usize,
    pub seed: u64,
}

impl Default for GmmConfig {
    fn default() -> Self {
        GmmConfig {
            components: 12,
            max_iters: 200,
            tol: 1e-4,
            reg_covar: 1e-6,
            kmeans_iters: 20,
            seed: 0,
        }
    }
}

/// One component: weight, mean, covariance, and the lower Cholesky factor `L` of the covariance
/// (`Sigma = L L^T`) with its log-determinant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Component {
    pub weight: f64,
    pub mean: Vec<f64>,
    /// Row-major `d x d`.
    pub covariance: Vec<f64>,
    /// Row-major lower-triangular `d x d`.
    pub cholesky: Vec<f64>,
    /// `L^{-1}` (row-major lower-triangular): the Mahalanobis term is `|L^{-1} (x - mean)|^2`.
    pub whitening: Vec<f64>,
    pub log_det: f64,
}

/// A fitted mixture and the mean log-likelihood per point after each EM iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gmm {
    pub dim: usize,
    pub components: Vec<Component>,
    pub history: Vec<f64>,
}

fn log_sum_exp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !m.is_finite() {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

impl Component {
    fn new(weight: f64, mean: Vec<f64>, covariance: Vec<f64>) -> Option<Component> {
        let d = mean.len();
        let cholesky = cholesky(&covariance, d)?;
        let log_det = 2.0 * (0..d).map(|i| cholesky[i * d + i].ln()).sum::<f64>();
        let whitening = lower_inverse(&cholesky, d);
        Some(Component { weight, mean, covariance, cholesky, whitening, log_det })
    }

    /// `log w + log N(x | mean, covariance)`.
    fn weighted_log_density(&self, x: &[f64]) -> f64 {
        let d = self.mean.len();
        let diff: Vec<f64> = x.iter().zip(&self.mean).map(|(a, b)| a - b).collect();
        let y = forward_solve(&self.cholesky, &diff, d);
        let maha: f64 = y.iter().map(|v| v * v).sum();
        self.weight.ln()
            - 0.5 * (maha + self.log_det + d as f64 * (2.0 * std::f64::consts::PI).ln())
    }
}

impl Gmm {
    /// Fit `cfg.components` components to `points` (each of the same dimension, finite).
    pub fn fit(points: &[Vec<f64>], cfg: &GmmConfig) -> Result<Gmm> {
        let k = cfg.components;
        let dim = points.first().map(|p| p.len()).unwrap_or(0);
        if k == 0 || points.len() < k {
            return Err(Error::Invalid(format!(
                "GMM: {} points cannot fit {k} components",
                points.len()
            )));
        }
        if dim == 0 {
            return Err(Error::Invalid("GMM: points have no dimensions".into()));
        }
        if let Some(i) =
            points.iter().position(|p| p.len() != dim || p.iter().any(|v| !v.is_finite()))
        {
            return Err(Error::Invalid(format!("GMM: point {i} is not {dim} finite numbers")));
        }
        let start = kmeans(points, k, cfg.kmeans_iters, &mut Rng::derive(cfg.seed, 0x6a3d));
        if start.centres.len() < k {
            return Err(Error::Invalid(format!(
                "GMM: the points have {} distinct values, fewer than {k} components",
                start.centres.len()
            )));
        }
        // responsibilities from the hard k-means assignment
        let mut resp: Vec<Vec<f64>> = start
            .assignment
            .iter()
            .map(|&c| (0..k).map(|j| if j == c { 1.0 } else { 0.0 }).collect())
            .collect();
        let mut gmm = Gmm { dim, components: Vec::with_capacity(k), history: Vec::new() };
        for _ in 0..cfg.max_iters.max(1) {
            gmm.components = m_step(points, &resp, cfg.reg_covar)?;
            let (next, mean_ll) = gmm.e_step(points);
            resp = next;
            let improved = gmm.history.last().is_none_or(|prev| mean_ll - prev >= cfg.tol);
            gmm.history.push(mean_ll);
            if !improved {
                break;
            }
        }
        Ok(gmm)
    }

    /// Responsibilities of every point and the mean log-likelihood per point.
    fn e_step(&self, points: &[Vec<f64>]) -> (Vec<Vec<f64>>, f64) {
        let mut total = 0.0;
        let resp = points
            .iter()
            .map(|p| {
                let logs: Vec<f64> =
                    self.components.iter().map(|c| c.weighted_log_density(p)).collect();
                let lse = log_sum_exp(&logs);
                total += lse;
                logs.iter().map(|l| (l - lse).exp()).collect()
            })
            .collect();
        (resp, total / points.len() as f64)
    }

    /// `log p(x)`.
    pub fn log_prob(&self, x: &[f64]) -> f64 {
        let logs: Vec<f64> = self.components.iter().map(|c| c.weighted_log_density(x)).collect();
        log_sum_exp(&logs)
    }

    /// One sample: a component by weight, then `mean + L z`.
    pub fn sample(&self, rng: &mut Rng) -> Vec<f64> {
        let mut u = rng.uniform(0.0, 1.0);
        let c = self
            .components
            .iter()
            .position(|c| {
                u -= c.weight;
                u <= 0.0
            })
            .unwrap_or(self.components.len() - 1);
        let comp = &self.components[c];
        let d = self.dim;
        let z: Vec<f64> = (0..d).map(|_| rng.normal()).collect();
        (0..d)
            .map(|i| comp.mean[i] + (0..=i).map(|j| comp.cholesky[i * d + j] * z[j]).sum::<f64>())
            .collect()
    }

    /// A mixture from its weights, means and row-major covariances (factors recomputed);
    /// `None` when a covariance is not positive definite.
    pub fn from_parts(
        weights: &[f64],
        means: &[Vec<f64>],
        covariances: &[Vec<f64>],
    ) -> Option<Gmm> {
        let dim = means.first()?.len();
        let components = weights
            .iter()
            .zip(means)
            .zip(covariances)
            .map(|((w, m), c)| Component::new(*w, m.clone(), c.clone()))
            .collect::<Option<Vec<_>>>()?;
        Some(Gmm { dim, components, history: vec![] })
    }

    /// `log p(x)` of the rows of `x` `[N, dim]` -> `[N]`, differentiable in `x`.
    pub fn log_prob_tensor(&self, x: Tensor<2>) -> Tensor<1> {
        let [n, d] = x.dims();
        let dev: Device = x.device();
        let k = self.components.len();
        let means = tensor_f64(
            self.components.iter().flat_map(|c| c.mean.clone()).collect(),
            [1, k, d],
            &dev,
        );
        // whitening W_k = L_k^{-1}: the Mahalanobis term is |W_k (x - mu_k)|^2
        let whiten: Vec<f64> =
            self.components.iter().flat_map(|c| c.whitening.iter().copied()).collect();
        let whiten = tensor_f64(whiten, [k, d, d], &dev);
        let diff = x.reshape([n, 1, d]) - means; // [N, K, d]
        let y = diff.swap_dims(0, 1).matmul(whiten.swap_dims(1, 2)); // [K, N, d]
        let maha = y.powi_scalar(2).sum_dim(2).reshape([k, n]).swap_dims(0, 1); // [N, K]
        let consts: Vec<f64> = self
            .components
            .iter()
            .map(|c| {
                c.weight.ln() - 0.5 * (c.log_det + d as f64 * (2.0 * std::f64::consts::PI).ln())
            })
            .collect();
        let logs = maha * -0.5 + tensor_f64(consts, [1, k], &dev);
        let max = logs.clone().detach().max_dim(1); // [N, 1]
        ((logs - max.clone()).exp().sum_dim(1).log() + max).reshape([n])
    }
}

/// Weights, means and covariances from responsibilities.
fn m_step(points: &[Vec<f64>], resp: &[Vec<f64>], reg: f64) -> Result<Vec<Component>> {
    let (n, d, k) = (points.len(), points[0].len(), resp[0].len());
    (0..k)
        .map(|c| {
            let nk: f64 = resp.iter().map(|r| r[c]).sum::<f64>().max(1e-10);
            let mut mean = vec![0.0; d];
            for (p, r) in points.iter().zip(resp) {
                for (m, v) in mean.iter_mut().zip(p) {
                    *m += r[c] * v;
                }
            }
            mean.iter_mut().for_each(|m| *m /= nk);
            let mut cov = vec![0.0; d * d];
            for (p, r) in points.iter().zip(resp) {
                let w = r[c];
                if w == 0.0 {
                    continue;
                }
                for i in 0..d {
                    let di = p[i] - mean[i];
                    for j in 0..=i {
                        cov[i * d + j] += w * di * (p[j] - mean[j]);
                    }
                }
            }
            for i in 0..d {
                for j in 0..=i {
                    let v = cov[i * d + j] / nk + if i == j { reg } else { 0.0 };
                    cov[i * d + j] = v;
                    cov[j * d + i] = v;
                }
            }
            Component::new(nk / n as f64, mean, cov).ok_or_else(|| {
                Error::Diverged(format!(
                    "GMM: component {c} has a singular covariance (raise reg_covar)"
                ))
            })
        })
        .collect()
}
