//! Neural building blocks shared by the method crates.

pub mod activation;
pub mod gru;
pub mod map;
pub mod mlp;
pub mod temporal;
pub mod unet;

pub use gru::{GruCell, GruCellConfig};
pub use map::{MapEncoder, MapEncoderConfig, bilinear_query};
pub use mlp::{Activation, Mlp, MlpConfig, NormKind, RolledMlp};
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

/// Max-pool of per-neighbour features `[B * N, D]` over the neighbours present in `mask`
/// `[B, N]` (1 present, 0 padding): `[B, D]`, zero for a row with no neighbour.
pub fn masked_max_pool(features: Tensor<2>, mask: Tensor<2>) -> Tensor<2> {
    let [b, n] = mask.dims();
    let d = features.dims()[1];
    let m = mask.reshape([b, n, 1]);
    let pooled = (features.reshape([b, n, d]) * m.clone() + (m.clone() - 1.0) * 1e4).max_dim(1);
    pooled.reshape([b, d]) * m.max_dim(1).reshape([b, 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, to_vec};

    #[test]
    fn masked_max_pool_ignores_padding_and_zeroes_empty_rows() {
        let dev = cpu();
        // row 0: neighbours (1, -5) present, (9, 9) padding; row 1: nobody
        let f = tensor(vec![1.0, -5.0, 9.0, 9.0, 3.0, 3.0, 4.0, 4.0], [4, 2], &dev);
        let m = tensor(vec![1.0, 0.0, 0.0, 0.0], [2, 2], &dev);
        assert_eq!(to_vec(masked_max_pool(f, m)), vec![1.0, -5.0, 0.0, 0.0]);
    }

    #[test]
    fn standardize_inverts() {
        let dev = cpu();
        let x = tensor(vec![1.0, 10.0, 3.0, 30.0], [1, 2, 2], &dev);
        let (m, s) = ([2.0, 20.0], [2.0, 10.0]);
        assert_eq!(to_vec(standardize(x.clone(), &m, &s)), vec![-0.5, -1.0, 0.5, 1.0]);
        assert_eq!(to_vec(unstandardize(standardize(x.clone(), &m, &s), &m, &s)), to_vec(x));
    }
}
