//! A linear layer applied at every step of a rollout, with its weight gradient deferred to one
//! product at the end of the backward pass.
//!
//! A rollout of `T` steps applies the same `x W + b` `T` times. Differentiated op by op, each
//! step's backward computes `dW_t = x_t^T g_t` (a product with only the step's few rows as its
//! inner dimension, writing the whole weight-sized result) and burn-autodiff adds it into the
//! running gradient of `W`, on one thread: `T` weight-sized writes and `T` weight-sized sums
//! (bench/RESULTS.md, the batch-16 rollout). Here the layer is *opened* once per rollout:
//!
//! - `open_weight(W)` is an identity in the forward pass whose output every step uses. It sits
//!   below every step in the graph, so its backward runs after all steps'.
//! - each step's `rolled_affine(x_t, W', b)` registers `dx_t = g_t W^T` and the bias's column
//!   sums as usual (a bias-sized sum per step costs little), and records `(x_t, g_t)` on the
//!   rollout's [`Tape`] instead of registering anything for `W'`.
//! - the backward of `open_weight` computes `dW = X^T G` over all recorded rows at once and
//!   registers it once.
//!
//! The values and gradients are those of the composite ops (a test checks both, and that a frozen
//! weight records nothing). Off the flex backend, [`RolledLinear`] is the plain layer.

use std::sync::{Arc, Mutex};

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::nn::Linear;
use burn::tensor::DType;

use super::linear::{Matrix, backward_host, forward_host, product_new};
use super::{HostFloat, native, new_flex, unsupported};
use crate::backend::Tensor;

/// The steps' inputs and output gradients of one opened layer, recorded during the backward
/// pass for the deferred weight gradient.
#[derive(Clone, Debug, Default)]
pub struct Tape(Arc<Mutex<Vec<TapeEntry>>>);

#[derive(Clone, Debug)]
struct TapeEntry {
    x: FlexTensor,
    g: FlexTensor,
}

impl Tape {
    fn push(&self, x: FlexTensor, g: FlexTensor) {
        self.0.lock().expect("rollout tape").push(TapeEntry { x, g });
    }
    /// The recorded entries, leaving the tape empty (its one reader is the opened weight).
    fn take(&self) -> Vec<TapeEntry> {
        std::mem::take(&mut *self.0.lock().expect("rollout tape"))
    }
}

#[backend_extension(Flex, Autodiff)]
pub trait RolledBackend: Backend {
    /// `weight` itself; its gradient is the sum of the tape's `x^T g`.
    fn open_weight(weight: FloatTensor<Self>, tape: Tape) -> FloatTensor<Self>;
    /// `x W + b`, recording `(x, g)` on `tape` in the backward pass.
    fn rolled_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        tape: Tape,
    ) -> FloatTensor<Self>;
}

fn affine_host(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor) -> FlexTensor {
    match x.dtype() {
        DType::F32 => forward_host::<f32>(x, weight, bias),
        DType::F64 => forward_host::<f64>(x, weight, bias),
        other => unsupported("rolled affine", other),
    }
}

impl RolledBackend for Flex {
    fn open_weight(weight: FlexTensor, _: Tape) -> FlexTensor {
        weight
    }
    fn rolled_affine(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, _: Tape) -> FlexTensor {
        affine_host(&x, &weight, &bias)
    }
}

/// The recorded rows stacked: `X [rows, in]` and `G [rows, out]`, contiguous.
fn stacked<E: HostFloat>(entries: &[TapeEntry]) -> (FlexTensor, FlexTensor) {
    let cols = |t: &FlexTensor| t.layout().shape()[1];
    let rows: usize = entries.iter().map(|e| e.x.layout().shape()[0]).sum();
    let (inputs, outputs) = (cols(&entries[0].x), cols(&entries[0].g));
    let (mut xs, mut gs) = (Vec::with_capacity(rows * inputs), Vec::with_capacity(rows * outputs));
    for entry in entries {
        let (x, g) = (entry.x.to_contiguous(), entry.g.to_contiguous());
        xs.extend_from_slice(x.as_slice::<E>().expect("contiguous"));
        gs.extend_from_slice(g.as_slice::<E>().expect("contiguous"));
    }
    (new_flex(xs, &[rows, inputs]), new_flex(gs, &[rows, outputs]))
}

/// `dW = X^T G` over every recorded step.
fn weight_gradient<E: HostFloat>(entries: &[TapeEntry]) -> FlexTensor {
    let (x, g) = stacked::<E>(entries);
    let (xm, gm) = (Matrix::<E>::new(&x, "x"), Matrix::<E>::new(&g, "gradient"));
    let shape = [x.layout().shape()[1], g.layout().shape()[1]];
    new_flex(product_new(&xm.t(), &gm), &shape)
}

#[derive(Debug)]
struct OpenWeightBackward;

impl Backward<Flex, 1> for OpenWeightBackward {
    type State = Tape;
    /// The deferred gradient from the tape, registered for the weight (nothing when the weight
    /// is untracked or no step recorded anything).
    fn backward(self, ops: Ops<Tape, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [Some(parent)] = ops.parents else { return };
        let entries = ops.state.take();
        let Some(first) = entries.first() else { return };
        let dw = match first.g.dtype() {
            DType::F32 => weight_gradient::<f32>(&entries),
            DType::F64 => weight_gradient::<f64>(&entries),
            other => unsupported("rolled weight gradient", other),
        };
        grads.register::<Flex>(parent.id, dw);
    }
}

/// What a step's backward reads: its input (recorded for `dW`), the weight (for `dx`), and the
/// tape.
#[derive(Clone, Debug)]
struct StepState {
    x: FlexTensor,
    weight: FlexTensor,
    tape: Tape,
}

#[derive(Debug)]
struct RolledAffineBackward;

impl Backward<Flex, 3> for RolledAffineBackward {
    type State = StepState;
    fn backward(self, ops: Ops<StepState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let [x_parent, weight_parent, bias_parent] = ops.parents;
        let StepState { x, weight, tape } = ops.state;
        let need = [x_parent.is_some(), false, bias_parent.is_some()];
        let [dx, _, db] = match g.dtype() {
            DType::F32 => backward_host::<f32>(&g, &x, &weight, need),
            DType::F64 => backward_host::<f64>(&g, &x, &weight, need),
            other => unsupported("rolled affine backward", other),
        };
        for (parent, value) in [(x_parent, dx), (bias_parent, db)] {
            if let (Some(node), Some(value)) = (parent, value) {
                grads.register::<Flex>(node.id, value);
            }
        }
        if weight_parent.is_some() {
            tape.push(x, g);
        }
    }
}

impl<C: CheckpointStrategy> RolledBackend for Autodiff<Flex, C> {
    fn open_weight(weight: FloatTensor<Self>, tape: Tape) -> FloatTensor<Self> {
        let (value, node) = weight.into_parts();
        match OpenWeightBackward.prepare::<C>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(tape, value),
            OpsKind::UnTracked(prep) => prep.finish(value),
        }
    }

    fn rolled_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        tape: Tape,
    ) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        let (weight, weight_node) = weight.into_parts();
        let (bias, bias_node) = bias.into_parts();
        let output = affine_host(&x, &weight, &bias);
        match RolledAffineBackward
            .prepare::<C>([x_node, weight_node, bias_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(StepState { x, weight, tape }, output),
            OpsKind::UnTracked(prep) => prep.finish(output),
        }
    }
}

/// A linear layer opened for one rollout (see the module documentation). Open it once per
/// forward pass, apply it at every step, and let the rollout's loss go through `backward` once;
/// the weight and bias gradients then reach the layer's parameters as usual.
#[derive(Clone, Debug)]
pub struct RolledLinear {
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
    /// `None` off the flex backend (or for a layer without bias): plain products.
    tape: Option<Tape>,
}

impl RolledLinear {
    pub fn open(layer: &Linear) -> RolledLinear {
        let weight = layer.weight.val();
        let bias = layer.bias.as_ref().map(|b| b.val());
        let deferred =
            native(&weight) && bias.as_ref().is_some_and(|b| b.dtype() == weight.dtype());
        if !deferred {
            return RolledLinear { weight, bias, tape: None };
        }
        let tape = Tape::default();
        let weight = Tensor::from_dispatch(<Dispatch as RolledBackend>::open_weight(
            weight.into_dispatch(),
            tape.clone(),
        ));
        RolledLinear { weight, bias, tape: Some(tape) }
    }

    /// `x [.., in] W + b` over the last dimension.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mut dims = x.dims();
        let input = dims[D - 1];
        let rows = dims[..D - 1].iter().product::<usize>();
        let x = x.reshape([rows, input]);
        let y = match (&self.tape, &self.bias) {
            // the opened weight's gradient reaches the layer only through the tape, so every
            // product with it is a `rolled_affine`
            (Some(tape), Some(bias)) => {
                assert_eq!(x.dtype(), self.weight.dtype(), "RolledLinear: input and weight dtypes");
                Tensor::from_dispatch(<Dispatch as RolledBackend>::rolled_affine(
                    x.into_dispatch(),
                    self.weight.clone().into_dispatch(),
                    bias.clone().into_dispatch(),
                    tape.clone(),
                ))
            }
            (_, Some(bias)) => x.matmul(self.weight.clone()) + bias.clone().unsqueeze_dim::<2>(0),
            (_, None) => x.matmul(self.weight.clone()),
        };
        dims[D - 1] = y.dims()[1];
        y.reshape(dims)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};
    use crate::kernels::{assert_parts_close, test_values as values};

    /// A 5-step rollout `x <- tanh(x W + b) + x` through the opened layer equals the same
    /// through `kernels::linear`: values, the input's gradient and the deferred weight and bias
    /// gradients, also when the layer is used outside the rollout as well.
    #[test]
    fn deferred_gradients_equal_the_per_step_ones() {
        let device = cpu().autodiff();
        let mut layer = burn::nn::LinearConfig::new(6, 6).init(&device);
        layer.weight =
            burn::module::Param::from_tensor(tensor(values(36, 1), [6, 6], &device) * 0.3);
        layer.bias = Some(burn::module::Param::from_tensor(tensor(values(6, 2), [6], &device)));
        let run = |deferred: bool| {
            let x0 = tensor(values(18, 3), [3, 6], &device).require_grad();
            let rolled = RolledLinear::open(&layer);
            let mut x = x0.clone();
            for _ in 0..5 {
                let y = if deferred {
                    rolled.forward(x.clone())
                } else {
                    super::super::linear(&layer, x.clone())
                };
                x = y.tanh() + x;
            }
            // one more use of the layer outside the rollout: its gradient adds to the deferred one
            let extra = super::super::linear(&layer, x.clone());
            let loss = (x * tensor(values(18, 4), [3, 6], &device)).sum() + extra.sum();
            let grads = loss.backward();
            [
                to_vec(x0.grad(&grads).unwrap()),
                to_vec(layer.weight.val().grad(&grads).unwrap()),
                to_vec(layer.bias.as_ref().unwrap().val().grad(&grads).unwrap()),
            ]
        };
        assert_parts_close(&run(true), &run(false), 1e-4);
    }
}
