//! Neural building blocks shared by the method crates.

pub mod activation;
pub mod gru;
pub mod map;
pub mod mlp;
pub mod temporal;

pub use gru::{GruCell, GruCellConfig};
pub use map::{MapEncoder, MapEncoderConfig, bilinear_query};
pub use mlp::{Activation, Mlp, MlpConfig, NormKind};
pub use temporal::{
    Conv1d, Downsample1d, TemporalResBlock, TemporalResBlockConfig, Upsample1d, mish,
    sinusoidal_embedding,
};
