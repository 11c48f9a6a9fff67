//! GRU cell (PyTorch gate convention) for recurrent decoders.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GruCellConfig {
    pub input: usize,
    pub hidden: usize,
}

impl GruCellConfig {
    pub fn new(input: usize, hidden: usize) -> Self {
        Self { input, hidden }
    }
    pub fn init(&self, device: &Device) -> GruCell {
        GruCell {
            input: LinearConfig::new(self.input, 3 * self.hidden).init(device),
            hidden: LinearConfig::new(self.hidden, 3 * self.hidden).init(device),
            size: self.hidden,
        }
    }
}

/// `r = s(W_ir x + W_hr h)`, `z = s(W_iz x + W_hz h)`, `n = tanh(W_in x + r*(W_hn h))`, `h' = (1-z)
/// n + z h`.
#[derive(Module, Debug)]
pub struct GruCell {
    pub input: Linear,
    pub hidden: Linear,
    #[module(skip)]
    pub size: usize,
}

impl GruCell {
    /// One step: `x` is `[batch, input]`, `h` is `[batch, hidden]`. The two products are
    /// [`crate::kernels::linear`], the gates one [`crate::kernels::gru_gates`].
    pub fn forward(&self, x: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
        let gi = crate::kernels::linear(&self.input, x);
        let gh = crate::kernels::linear(&self.hidden, h.clone());
        crate::kernels::gru_gates(gi, gh, h)
    }
}
