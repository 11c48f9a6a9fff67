//! MLP builder: Linear -> [norm -> activation -> Linear]*, with optional skip input concatenated
//! into every layer.

use crate::kernels::{RolledLinear, group_norm_act, linear};
use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation;
use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor};

/// Activation functions available to blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    Relu,
    Mish,
    Silu,
    Tanh,
    Softplus,
}

impl Activation {
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::Relu => activation::relu(x),
            Self::Mish => crate::nn::temporal::mish(x),
            Self::Silu => activation::silu(x),
            Self::Tanh => crate::nn::activation::tanh(x),
            Self::Softplus => crate::nn::activation::softplus(x),
        }
    }
}

/// Normalization placed between hidden layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum NormKind {
    #[default]
    None,
    /// GroupNorm with this many groups (must divide every hidden width).
    Group {
        groups: usize,
    },
    Layer,
}

/// Configuration of an [`Mlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// `[input, hidden..., output]`; at least two entries.
    pub widths: Vec<usize>,
    #[serde(default)]
    pub activation: Activation,
    #[serde(default)]
    pub norm: NormKind,
    /// Width of a skip input concatenated to the input of every layer after the first (0 = none).
    #[serde(default)]
    pub skip_dim: usize,
}

impl crate::checkpoint::ModelConfig for MlpConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        if self.widths.len() < 2 || self.widths.contains(&0) {
            return Err(format!(
                "widths: expected at least an input and an output width, all positive, found {:?}",
                self.widths
            ));
        }
        Ok(())
    }
}

impl MlpConfig {
    pub fn new(widths: Vec<usize>) -> Self {
        Self { widths, activation: Activation::Relu, norm: NormKind::None, skip_dim: 0 }
    }
    pub fn with_activation(mut self, a: Activation) -> Self {
        self.activation = a;
        self
    }
    pub fn with_norm(mut self, n: NormKind) -> Self {
        self.norm = n;
        self
    }
    pub fn with_skip(mut self, skip_dim: usize) -> Self {
        self.skip_dim = skip_dim;
        self
    }

    pub fn init(&self, device: &Device) -> Mlp {
        assert!(self.widths.len() >= 2, "MlpConfig.widths needs at least input and output widths");
        let n = self.widths.len() - 1;
        let mut layers = Vec::with_capacity(n);
        let mut norms = Vec::new();
        for i in 0..n {
            let d_in = self.widths[i] + if i > 0 { self.skip_dim } else { 0 };
            layers.push(LinearConfig::new(d_in, self.widths[i + 1]).init(device));
            if i + 1 < n {
                let w = self.widths[i + 1];
                match self.norm {
                    NormKind::None => {}
                    NormKind::Group { groups } => {
                        assert!(
                            w.is_multiple_of(groups),
                            "MLP GroupNorm: {groups} groups do not divide width {w}"
                        );
                        norms.push(Norm::Group(GroupNormConfig::new(groups, w).init(device)));
                    }
                    NormKind::Layer => {
                        norms.push(Norm::Layer(LayerNormConfig::new(w).init(device)))
                    }
                }
            }
        }
        Mlp { layers, norms, activation: self.activation, skip: self.skip_dim > 0 }
    }
}

#[derive(Module, Debug)]
pub enum Norm {
    Group(GroupNorm),
    Layer(LayerNorm),
}

impl Norm {
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Norm::Group(g) => g.forward(x),
            Norm::Layer(l) => l.forward(x),
        }
    }
}

/// A multi-layer perceptron over the last dimension of `[batch, features]` inputs.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub norms: Vec<Norm>,
    #[module(skip)]
    pub activation: Activation,
    #[module(skip)]
    pub skip: bool,
}

impl Mlp {
    /// Forward pass; if the MLP was built with `skip_dim > 0`, the input itself is the skip.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let s = if self.skip { Some(x.clone()) } else { None };
        self.forward_skip(x, s)
    }

    /// Forward pass with an explicit skip tensor (for example a latent `z`) fed to every later
    /// layer.
    pub fn forward_skip(&self, x: Tensor<2>, skip: Option<Tensor<2>>) -> Tensor<2> {
        self.forward_after_first(linear(&self.layers[0], x), skip)
    }

    /// The layers after the first, from the first layer's output `h` (`[batch, width]`), for
    /// callers that compute the first product themselves (in parts, say).
    pub fn forward_after_first(&self, h: Tensor<2>, skip: Option<Tensor<2>>) -> Tensor<2> {
        self.layers_after_first(h, skip, |i, h| linear(&self.layers[i], h))
    }

    /// This MLP opened for a rollout that applies it at every step: the same forward pass, with
    /// each layer's weight gradient deferred to one product over all steps
    /// ([`crate::kernels::rolled`]). Open it once per forward pass of the rollout.
    pub fn rolled(&self) -> RolledMlp<'_> {
        RolledMlp { mlp: self, layers: self.layers.iter().map(RolledLinear::open).collect() }
    }

    /// The layers after the first, each product by `product(layer index, input)`.
    fn layers_after_first(
        &self,
        h: Tensor<2>,
        skip: Option<Tensor<2>>,
        product: impl Fn(usize, Tensor<2>) -> Tensor<2>,
    ) -> Tensor<2> {
        let n = self.layers.len();
        let mut h = h;
        for i in 1..n {
            h = match self.norms.get(i - 1) {
                Some(Norm::Group(norm)) => {
                    let [batch, width] = h.dims();
                    let h = h.reshape([batch, width, 1]);
                    group_norm_act(norm, h, Some(self.activation)).reshape([batch, width])
                }
                Some(Norm::Layer(norm)) => self.activation.apply(norm.forward(h)),
                None => self.activation.apply(h),
            };
            if let Some(s) = &skip {
                h = Tensor::cat(vec![h, s.clone()], 1);
            }
            h = product(i, h);
        }
        h
    }

    pub fn out_dim(&self) -> usize {
        self.layers.last().map(|l| l.weight.dims()[1]).unwrap_or(0)
    }
}

/// An [`Mlp`] opened for one rollout ([`Mlp::rolled`]).
pub struct RolledMlp<'a> {
    mlp: &'a Mlp,
    layers: Vec<RolledLinear>,
}

impl RolledMlp<'_> {
    /// [`Mlp::forward`].
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let s = if self.mlp.skip { Some(x.clone()) } else { None };
        self.forward_skip(x, s)
    }

    /// [`Mlp::forward_skip`].
    pub fn forward_skip(&self, x: Tensor<2>, skip: Option<Tensor<2>>) -> Tensor<2> {
        self.forward_after_first(self.layers[0].forward(x), skip)
    }

    /// [`Mlp::forward_after_first`].
    pub fn forward_after_first(&self, h: Tensor<2>, skip: Option<Tensor<2>>) -> Tensor<2> {
        self.mlp.layers_after_first(h, skip, |i, h| self.layers[i].forward(h))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, to_vec};
    use crate::kernels::assert_parts_close;
    use crate::rng::{NormalTensor, Rng};

    /// The rollout of the benchmark (GroupNorm, a latent skip into every layer), 6 steps: the
    /// opened MLP gives the plain one's values and every parameter's gradient; with the
    /// parameters frozen, the input's gradient is still the same.
    #[test]
    fn a_rolled_mlp_equals_the_plain_one() {
        let device = cpu().autodiff();
        let mlp = MlpConfig::new(vec![14, 16, 16, 10])
            .with_norm(NormKind::Group { groups: 4 })
            .with_skip(4)
            .init(&device);
        let mut rng = Rng::new(11);
        let x0: Tensor<2> = rng.normal_tensor([3, 10], &device);
        let zs: Vec<Tensor<2>> = (0..6).map(|_| rng.normal_tensor([3, 4], &device)).collect();
        let run = |model: &Mlp, rolled: bool| {
            let x0 = x0.clone().require_grad();
            let opened = model.rolled();
            let mut x = x0.clone();
            for z in &zs {
                let inp = Tensor::cat(vec![x.clone(), z.clone()], 1);
                let step = if rolled {
                    opened.forward_skip(inp, Some(z.clone()))
                } else {
                    model.forward_skip(inp, Some(z.clone()))
                };
                x = x + step * 0.1;
            }
            let grads = x.clone().powi_scalar(2).mean().backward();
            let mut parts = vec![to_vec(x), to_vec(x0.grad(&grads).unwrap())];
            for layer in &model.layers {
                if let Some(g) = layer.weight.val().grad(&grads) {
                    parts.push(to_vec(g));
                    parts.push(to_vec(layer.bias.as_ref().unwrap().val().grad(&grads).unwrap()));
                }
            }
            parts
        };
        let close = |a: &[Vec<f32>], b: &[Vec<f32>]| assert_parts_close(a, b, 1e-5);
        let (fast, slow) = (run(&mlp, true), run(&mlp, false));
        assert_eq!(fast.len(), 2 + 2 * 3);
        close(&fast, &slow);
        let frozen = mlp.clone().no_grad();
        let (fast, slow) = (run(&frozen, true), run(&frozen, false));
        assert_eq!(fast.len(), 2);
        close(&fast, &slow);
    }
}
