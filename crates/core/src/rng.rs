//! Seeded host-side randomness (defined in motionkit-base) and its one tensor-producing draw.

pub use motionkit_base::rng::Rng;

use crate::backend::{Device, Tensor, tensor};

/// Tensors of i.i.d. standard normals drawn from a host [`Rng`] stream (so noise depends on the
/// seed and the stream's key, never on the device generator).
pub trait NormalTensor {
    fn normal_tensor<const D: usize>(&mut self, shape: [usize; D], device: &Device) -> Tensor<D>;
}

impl NormalTensor for Rng {
    fn normal_tensor<const D: usize>(&mut self, shape: [usize; D], device: &Device) -> Tensor<D> {
        let count = shape.iter().product();
        let values: Vec<f32> = (0..count).map(|_| self.normal() as f32).collect();
        tensor(values, shape, device)
    }
}
