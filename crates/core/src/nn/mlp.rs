//! MLP builder: Linear -> [norm -> activation -> Linear]*, with optional skip input concatenated
//! into every layer.

use crate::kernels::{group_norm_act, linear};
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
            h = linear(&self.layers[i], h);
        }
        h
    }

    pub fn out_dim(&self) -> usize {
        self.layers.last().map(|l| l.weight.dims()[1]).unwrap_or(0)
    }
}
