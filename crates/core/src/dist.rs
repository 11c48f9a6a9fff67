//! Diagonal Gaussian distribution: reparameterized sampling, log-density and KL between two
//! diagonals.

use crate::backend::Tensor;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// A diagonal Gaussian over the last dimension of `[batch, dim]` tensors.
#[derive(Clone, Debug)]
pub struct DiagGaussian {
    pub mean: Tensor<2>,
    pub logvar: Tensor<2>,
}

impl DiagGaussian {
    pub fn new(mean: Tensor<2>, logvar: Tensor<2>) -> Self {
        Self { mean, logvar }
    }
    /// Split `[batch, 2*dim]` network output into (mean, logvar).
    pub fn from_params(p: Tensor<2>) -> Self {
        let d = p.dims()[1] / 2;
        Self { mean: p.clone().narrow(1, 0, d), logvar: p.narrow(1, d, d) }
    }
    /// Standard normal prior of the same shape as `like`.
    pub fn standard_like(like: &Tensor<2>) -> Self {
        Self { mean: like.zeros_like(), logvar: like.zeros_like() }
    }
    pub fn std(&self) -> Tensor<2> {
        (self.logvar.clone() * 0.5).exp()
    }
    /// `mean + std * eps` with `eps ~ N(0, I)` supplied by the caller (seeded host noise).
    pub fn rsample(&self, eps: Tensor<2>) -> Tensor<2> {
        self.mean.clone() + self.std() * eps
    }
    /// Log-density summed over the last dimension, `[batch]`.
    pub fn log_prob(&self, x: Tensor<2>) -> Tensor<1> {
        let d = self.mean.dims()[1] as f64;
        let z = (x - self.mean.clone()) * (self.logvar.clone() * -0.5).exp();
        let quad = z.powi_scalar(2).sum_dim(1) + self.logvar.clone().sum_dim(1);
        (quad * -0.5 - 0.5 * d * LN_2PI).squeeze_dim::<1>(1)
    }
    /// `KL(self || other)` summed over the last dimension, `[batch]`.
    pub fn kl(&self, other: &DiagGaussian) -> Tensor<1> {
        let var_ratio = (self.logvar.clone() - other.logvar.clone()).exp();
        let diff = (self.mean.clone() - other.mean.clone()).powi_scalar(2)
            * (other.logvar.clone().neg()).exp();
        let t = var_ratio + diff - 1.0 - (self.logvar.clone() - other.logvar.clone());
        (t.sum_dim(1) * 0.5).squeeze_dim::<1>(1)
    }
}
