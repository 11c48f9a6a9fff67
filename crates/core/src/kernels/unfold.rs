//! Time-major unfolding (im2col) of 1D sequences as a custom backend operation.
//!
//! A 1D convolution over `[batch, time, channels]` is one matrix product of the unfolded windows
//! `[batch * time_out, kernel * channels]` with the weight. Written in burn ops, the unfolding is
//! a padded `cat`, `kernel` strided slices and a second `cat`, and its backward is as many
//! `slice_assign`s into zero buffers: about a third of a TRACE plan's time went to these copies
//! (bench/RESULTS.md). Here it is one pass on the CPU backend, forward ([`unfold_time`]: read the
//! input through its strides, write each window once) and backward (its adjoint [`fold_time`]:
//! add each window's gradient back where it came from), registered with burn's autodiff as an
//! operation with its own backward. On other backends (GPU) the same function is computed by the
//! composite burn ops ([`unfold_time_composite`]), so model code is the same everywhere; a test
//! checks that the two agree, values and gradients.
//!
//! Window `t` of the output covers input steps `t * stride - kernel / 2 ..` (`kernel` of them),
//! zero outside the sequence; column `j * channels + c` of a window is channel `c` at its step
//! `j`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;
use rayon::prelude::*;

use super::{HostFloat, dims3, native, new_flex, unsupported, with_strided};
use crate::backend::Tensor;

/// Sizes of one unfolding: the input `[batch, length, channels]`, the window and its stride.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UnfoldShape {
    pub batch: usize,
    pub length: usize,
    pub channels: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl UnfoldShape {
    /// Zero padding before the first step.
    pub fn pad(&self) -> usize {
        self.kernel / 2
    }
    /// Windows per sequence: `(length + 2 * pad - kernel) / stride + 1`.
    pub fn length_out(&self) -> usize {
        (self.length + 2 * self.pad() - self.kernel) / self.stride + 1
    }
    /// Columns of the unfolded matrix.
    pub fn width(&self) -> usize {
        self.kernel * self.channels
    }
    /// Input step read by window `t` at tap `j`, if inside the sequence.
    fn source(&self, t: usize, j: usize) -> Option<usize> {
        (t * self.stride + j).checked_sub(self.pad()).filter(|&i| i < self.length)
    }
}

/// The custom operations. `unfold_time`: `[batch, length, channels]` (any strides) ->
/// `[batch * length_out, kernel * channels]`; `fold_time`, its adjoint: the unfolded matrix ->
/// `[batch, length, channels]`, each window added back where it came from.
#[backend_extension(Flex, Autodiff)]
pub trait UnfoldBackend: Backend {
    fn unfold_time(x: FloatTensor<Self>, kernel: usize, stride: usize) -> FloatTensor<Self>;
    fn fold_time(
        cols: FloatTensor<Self>,
        batch: usize,
        length: usize,
        channels: usize,
        kernel: usize,
        stride: usize,
    ) -> FloatTensor<Self>;
}

fn unfold_host<E: HostFloat>(x: &FlexTensor, shape: UnfoldShape) -> FlexTensor {
    let (lout, width, c) = (shape.length_out(), shape.width(), shape.channels);
    let mut out = vec![E::default(); shape.batch * lout * width];
    with_strided::<E, _>(x, |view| {
        out.par_chunks_mut(lout * width).enumerate().for_each(|(b, sequence)| {
            for (t, window) in sequence.chunks_mut(width).enumerate() {
                for j in 0..shape.kernel {
                    if let Some(i) = shape.source(t, j) {
                        view.row(b, i, &mut window[j * c..(j + 1) * c]);
                    }
                }
            }
        })
    });
    new_flex(out, &[shape.batch * lout, width])
}

fn fold_host<E: HostFloat>(cols: &FlexTensor, shape: UnfoldShape) -> FlexTensor {
    let contiguous;
    let cols = if cols.is_contiguous() && cols.layout().start_offset() == 0 {
        cols
    } else {
        contiguous = cols.to_contiguous();
        &contiguous
    };
    let values: &[E] = cols.as_slice().expect("contiguous");
    let (lout, width, c, l) = (shape.length_out(), shape.width(), shape.channels, shape.length);
    let mut out = vec![E::default(); shape.batch * l * c];
    out.par_chunks_mut(l * c).enumerate().for_each(|(b, sequence)| {
        let windows = &values[b * lout * width..(b + 1) * lout * width];
        for (t, window) in windows.chunks(width).enumerate() {
            for j in 0..shape.kernel {
                if let Some(i) = shape.source(t, j) {
                    let target = &mut sequence[i * c..(i + 1) * c];
                    for (o, &g) in target.iter_mut().zip(&window[j * c..(j + 1) * c]) {
                        *o += g;
                    }
                }
            }
        }
    });
    new_flex(out, &[shape.batch, l, c])
}

impl UnfoldBackend for Flex {
    fn unfold_time(x: FlexTensor, kernel: usize, stride: usize) -> FlexTensor {
        let [batch, length, channels] = dims3(x.layout().shape(), "unfold_time");
        let shape = UnfoldShape { batch, length, channels, kernel, stride };
        match x.dtype() {
            DType::F32 => unfold_host::<f32>(&x, shape),
            DType::F64 => unfold_host::<f64>(&x, shape),
            other => unsupported("unfold_time", other),
        }
    }

    fn fold_time(
        cols: FlexTensor,
        batch: usize,
        length: usize,
        channels: usize,
        kernel: usize,
        stride: usize,
    ) -> FlexTensor {
        let shape = UnfoldShape { batch, length, channels, kernel, stride };
        match cols.dtype() {
            DType::F32 => fold_host::<f32>(&cols, shape),
            DType::F64 => fold_host::<f64>(&cols, shape),
            other => unsupported("fold_time", other),
        }
    }
}

/// Which of the two adjoint operations a graph node is; its backward is the other one.
#[derive(Clone, Copy, Debug)]
enum Direction {
    Unfold,
    Fold,
}

/// Backward of either operation: the gradient goes through its adjoint.
#[derive(Debug)]
struct AdjointBackward;

impl<B: UnfoldBackend> Backward<B, 1> for AdjointBackward {
    type State = (UnfoldShape, Direction);
    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (s, direction) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| match direction {
            Direction::Unfold => {
                B::fold_time(grad, s.batch, s.length, s.channels, s.kernel, s.stride)
            }
            Direction::Fold => B::unfold_time(grad, s.kernel, s.stride),
        });
    }
}

/// Registers `output`, computed from the tensor of `node`, in the graph.
fn register<B: UnfoldBackend, C: CheckpointStrategy>(
    node: burn::backend::autodiff::ops::NodeGuard,
    state: (UnfoldShape, Direction),
    output: FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>> {
    match AdjointBackward.prepare::<C>([node]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(state, output),
        OpsKind::UnTracked(prep) => prep.finish(output),
    }
}

impl<B: UnfoldBackend, C: CheckpointStrategy> UnfoldBackend for Autodiff<B, C> {
    fn unfold_time(x: FloatTensor<Self>, kernel: usize, stride: usize) -> FloatTensor<Self> {
        let [batch, length, channels] =
            dims3(&burn::backend::TensorMetadata::shape(x.primitive()), "unfold_time");
        let shape = UnfoldShape { batch, length, channels, kernel, stride };
        let (primitive, node) = x.into_parts();
        register::<B, C>(
            node,
            (shape, Direction::Unfold),
            B::unfold_time(primitive, kernel, stride),
        )
    }

    fn fold_time(
        cols: FloatTensor<Self>,
        batch: usize,
        length: usize,
        channels: usize,
        kernel: usize,
        stride: usize,
    ) -> FloatTensor<Self> {
        let shape = UnfoldShape { batch, length, channels, kernel, stride };
        let (primitive, node) = cols.into_parts();
        let output = B::fold_time(primitive, batch, length, channels, kernel, stride);
        register::<B, C>(node, (shape, Direction::Fold), output)
    }
}

/// `[batch, length, channels]` -> `[batch * length_out, kernel * channels]`, differentiable: the
/// custom operation on flex, [`unfold_time_composite`] elsewhere.
pub fn unfold_time(x: Tensor<3>, kernel: usize, stride: usize) -> Tensor<2> {
    if !native(&x) {
        return unfold_time_composite(x, kernel, stride);
    }
    Tensor::from_dispatch(<Dispatch as UnfoldBackend>::unfold_time(
        x.into_dispatch(),
        kernel,
        stride,
    ))
}

/// [`unfold_time`] in burn ops: pad, take the `kernel` shifted (strided) slices, concatenate.
pub fn unfold_time_composite(x: Tensor<3>, kernel: usize, stride: usize) -> Tensor<2> {
    let [batch, length, channels] = x.dims();
    let shape = UnfoldShape { batch, length, channels, kernel, stride };
    let (pad, lout, s, c) = (shape.pad(), shape.length_out(), stride, channels);
    let right = ((kernel - 1) + s * lout).saturating_sub(length + pad);
    let device = x.device();
    let mut parts = Vec::with_capacity(3);
    if pad > 0 {
        parts.push(Tensor::zeros([batch, pad, c], &device));
    }
    parts.push(x);
    if right > 0 {
        parts.push(Tensor::zeros([batch, right, c], &device));
    }
    let padded = if parts.len() == 1 { parts.pop().unwrap() } else { Tensor::cat(parts, 1) };
    let windows: Vec<Tensor<3>> = (0..kernel)
        .map(|j| {
            let w = padded.clone().narrow(1, j, s * lout);
            if s == 1 { w } else { w.reshape([batch, lout, s * c]).narrow(2, 0, c) }
        })
        .collect();
    let unfolded =
        if kernel == 1 { windows.into_iter().next().unwrap() } else { Tensor::cat(windows, 2) };
    unfolded.reshape([batch * lout, kernel * c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    fn input(batch: usize, length: usize, channels: usize) -> Vec<f32> {
        (0..batch * length * channels).map(|i| ((i * 7919) % 23) as f32 / 7.0 - 1.5).collect()
    }

    /// Values and input gradients of the custom op and the composite agree exactly (the same
    /// sums in the same order), for strided (channel-major) and contiguous inputs.
    #[test]
    fn custom_op_equals_the_composite_values_and_gradients() {
        let device = cpu().autodiff();
        for (kernel, stride, length) in [(5, 1, 9), (3, 2, 8), (3, 2, 7), (1, 1, 4), (3, 1, 2)] {
            let (batch, channels) = (2, 3);
            let host = input(batch, channels, length);
            let run = |custom: bool, channel_major: bool| {
                let leaf = tensor(host.clone(), [batch, channels, length], &device).require_grad();
                let x = if channel_major {
                    leaf.clone().swap_dims(1, 2)
                } else {
                    (leaf.clone().swap_dims(1, 2) * 1.0).reshape([batch, length, channels])
                };
                let u = if custom {
                    unfold_time(x, kernel, stride)
                } else {
                    unfold_time_composite(x, kernel, stride)
                };
                let [rows, cols] = u.dims();
                let weight: Vec<f32> =
                    (0..rows * cols).map(|i| ((i * 31) % 13) as f32 - 6.0).collect();
                let loss = (u.clone() * tensor(weight, [rows, cols], &device)).sum();
                let grads = loss.backward();
                (u.dims(), to_vec(u), to_vec(leaf.grad(&grads).unwrap()))
            };
            for channel_major in [true, false] {
                let fast = run(true, channel_major);
                let slow = run(false, channel_major);
                assert_eq!(fast, slow, "kernel {kernel}, stride {stride}, length {length}");
            }
        }
    }

    /// A hand-checked case: windows of [1, 2, 3] with kernel 3 are [0 1 2], [1 2 3], [2 3 0].
    #[test]
    fn windows_are_zero_padded_shifts() {
        let device = cpu();
        let x = tensor(vec![1.0, 2.0, 3.0], [1, 3, 1], &device);
        assert_eq!(to_vec(unfold_time(x, 3, 1)), vec![0.0, 1.0, 2.0, 1.0, 2.0, 3.0, 2.0, 3.0, 0.0]);
    }

    /// `fold_time` is the adjoint of `unfold_time`: <U x, y> = <x, F y>.
    #[test]
    fn fold_is_the_adjoint_of_unfold() {
        let device = cpu();
        let shape = UnfoldShape { batch: 2, length: 7, channels: 3, kernel: 3, stride: 2 };
        let x = input(2, 7, 3);
        let y: Vec<f32> =
            input(2 * shape.length_out(), shape.width(), 1).iter().map(|v| v * 0.5).collect();
        let unfolded = to_vec(unfold_time(tensor(x.clone(), [2, 7, 3], &device), 3, 2));
        let folded = Tensor::from_dispatch(<Dispatch as UnfoldBackend>::fold_time(
            tensor(y.clone(), [2 * shape.length_out(), shape.width()], &device).into_dispatch(),
            2,
            7,
            3,
            3,
            2,
        ));
        let folded = to_vec::<3>(folded);
        let lhs: f64 = unfolded.iter().zip(&y).map(|(a, b)| (a * b) as f64).sum();
        let rhs: f64 = x.iter().zip(&folded).map(|(a, b)| (a * b) as f64).sum();
        assert!((lhs - rhs).abs() < 1e-4, "{lhs} vs {rhs}");
    }
}
