//! Neural building blocks shared by the method crates.

pub mod activation;
pub mod gru;
pub mod map;
pub mod mlp;
pub mod temporal;
pub mod unet;

pub use gru::{GruCell, GruCellConfig};
pub use map::{MapEncoder, MapEncoderConfig, bilinear_query};
pub use mlp::{Activation, Mlp, MlpConfig, NormKind};
pub use temporal::{
    Conv1d, Downsample1d, TemporalResBlock, TemporalResBlockConfig, Upsample1d, mish,
    sinusoidal_embedding,
};
pub use unet::{TemporalUnet, TemporalUnetConfig};

use crate::backend::{Tensor, tensor};

fn channel_constants(x: &Tensor<3>, values: &[f64]) -> Tensor<3> {
    let c = values.len();
    tensor(values.iter().map(|&v| v as f32).collect(), [1, 1, c], &x.device())
}

/// Per-channel standardization of `[B, T, C]` features: `(x - mean) / std`.
pub fn standardize(x: Tensor<3>, mean: &[f64], std: &[f64]) -> Tensor<3> {
    let (m, s) = (channel_constants(&x, mean), channel_constants(&x, std));
    (x - m) / s
}

/// The inverse of [`standardize`]: `x * std + mean`.
pub fn unstandardize(x: Tensor<3>, mean: &[f64], std: &[f64]) -> Tensor<3> {
    let (m, s) = (channel_constants(&x, mean), channel_constants(&x, std));
    x * s + m
}
