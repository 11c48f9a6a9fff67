//! A stride-1 1D convolution over `[batch, length, channels]` sequences as one custom operation,
//! forward and backward, with no unfolded copy of its input.
//!
//! The windows of a zero-padded sequence stored channels last are the rows of a matrix whose
//! rows overlap: window `t` is the `kernel * channels` values from step `t`, so one row starts
//! `channels` elements after the previous one. gemm reads such a matrix through its strides, in
//! place, so the convolution is one product over the padded sequence. The unfolding
//! ([`crate::kernels::unfold`]) instead writes every window out, `kernel` times the input, and
//! its adjoint (the fold) adds them back.
//!
//! The sequences of a batch lie end to end with `pad = kernel / 2` zero steps before each and
//! after the last: a gap serves as the right padding of one sequence and the left padding of
//! the next. The `pad` windows that straddle a gap are computed and dropped (4% of the rows at
//! length 52 and kernel 5, 13% at length 13). The work is split into chunks of whole
//! sequences, about [`CHUNK_ROWS`] windows each and the same at any thread count: each chunk pads
//! its sequences into a small buffer, runs a one-threaded product and writes its rows of the
//! output, in cache.
//!
//! The backward uses the output's gradient `g`, padded the same way:
//! - the input's gradient is the same window product over padded `g`, with the taps reversed
//!   and each tap's weight transposed (`flipped_taps`);
//! - the weight's gradient is the input's windows transposed times `g` aligned with them (the
//!   rows of the gaps are zero), each chunk's product added to the total in chunk order;
//! - the bias's gradient is the column sums of `g`.
//!
//! It computes only the gradients whose inputs the graph tracks.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;
use std::mem::MaybeUninit;
use std::ops::Range;

use rayon::prelude::*;

use super::linear::{Matrix, Threads, product_with};
use super::{
    HostFloat, Strided, chunks_or_none, dims3, host_values, native, new_flex, unsupported, wide,
    with_strided,
};
use crate::backend::Tensor;

/// Windows per chunk of the parallel loops, about: enough rows for gemm's blocks, few enough
/// that a chunk's padded input and output stay in the L2 cache.
pub const CHUNK_ROWS: usize = 256;

/// The custom operation: `x [batch, length, channels_in]` (any strides), `weight [kernel *
/// channels_in, channels_out]` (row `j * channels_in + c`: tap `j`, input channel `c`) and `bias
/// [channels_out]` -> `[batch, length, channels_out]`, with zero padding `kernel / 2` on both
/// sides; `kernel` is odd.
#[backend_extension(Flex, Autodiff)]
pub trait WindowBackend: Backend {
    fn conv1d_same(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        kernel: usize,
    ) -> FloatTensor<Self>;
}

/// The sizes of one convolution's batch of sequences.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Sequences {
    batch: usize,
    length: usize,
    kernel: usize,
}

impl Sequences {
    fn new(x: &FlexTensor, kernel: usize) -> (Self, usize) {
        assert!(kernel % 2 == 1, "conv1d_same: the kernel must be odd, got {kernel}");
        let [batch, length, channels] = dims3(x.layout().shape(), "conv1d_same");
        (Self { batch, length, kernel }, channels)
    }
    fn pad(&self) -> usize {
        self.kernel / 2
    }
    /// Rows from the start of one sequence to the start of the next in a padded buffer.
    fn period(&self) -> usize {
        self.length + self.pad()
    }
    /// Sequences per chunk.
    fn per_chunk(&self) -> usize {
        (CHUNK_ROWS / self.period().max(1)).max(1)
    }
    /// The chunks' sequences, in order.
    fn chunks(&self) -> impl IndexedParallelIterator<Item = Range<usize>> + '_ {
        let per_chunk = self.per_chunk();
        (0..self.batch.div_ceil(per_chunk))
            .into_par_iter()
            .map(move |chunk| chunk * per_chunk..((chunk + 1) * per_chunk).min(self.batch))
    }
    /// Window rows over `count` sequences: each sequence's `length`, then the `pad` windows that
    /// straddle the gap before the next.
    fn window_rows(&self, count: usize) -> usize {
        count * self.period() - self.pad()
    }
}

/// The sequences `range` of `source` (a `[batch, length, channels]` view) in a padded buffer:
/// `pad` zero rows, then each sequence followed by `pad` zero rows.
fn padded<E: HostFloat>(
    source: &Strided<E>,
    s: Sequences,
    range: Range<usize>,
    channels: usize,
) -> Vec<E> {
    let (pad, period) = (s.pad(), s.period());
    let mut rows = vec![E::default(); (pad + range.len() * period) * channels];
    if channels == 0 {
        return rows;
    }
    for (i, sequence) in range.enumerate() {
        let start = (pad + i * period) * channels;
        let sequence_rows = &mut rows[start..start + s.length * channels];
        for (t, row) in sequence_rows.chunks_exact_mut(channels).enumerate() {
            source.row(sequence, t, row);
        }
    }
    rows
}

/// The windows of a padded buffer of `count` sequences: [`Sequences::window_rows`] rows of
/// `kernel * channels` values, one step apart. Window `i * period + t` is step `t` of sequence
/// `i`.
fn windows<E: HostFloat>(
    padded: &[E],
    s: Sequences,
    count: usize,
    channels: usize,
) -> Matrix<'_, E> {
    Matrix::over(padded, 0, [s.window_rows(count), s.kernel * channels], [channels, 1])
}

/// Writes the rows of `count` sequences' windows (`rows`, `period` apart per sequence, `width`
/// values each) to `out` (`length` rows per sequence), adding `bias` when given.
#[inline(always)]
fn write_steps<E: HostFloat>(
    rows: &[E],
    s: Sequences,
    width: usize,
    bias: Option<&[E]>,
    out: &mut [MaybeUninit<E>],
) {
    if out.is_empty() {
        return;
    }
    for (i, sequence) in out.chunks_exact_mut(s.length * width).enumerate() {
        let source = &rows[i * s.period() * width..][..s.length * width];
        match bias {
            Some(bias) => {
                for (step, values) in sequence.chunks_exact_mut(width).zip(source.chunks(width)) {
                    for ((o, &v), &b) in step.iter_mut().zip(values).zip(bias) {
                        o.write(v + b);
                    }
                }
            }
            None => {
                sequence.write_copy_of_slice(source);
            }
        }
    }
}

/// `y [batch, length, channels_out]` of one convolution.
fn forward_host<E: HostFloat>(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    kernel: usize,
) -> FlexTensor {
    let (s, channels_in) = Sequences::new(x, kernel);
    let w = Matrix::<E>::new(weight, "weight");
    assert_eq!(
        w.rows,
        kernel * channels_in,
        "conv1d_same: weight of {} rows for kernel {kernel} over {channels_in} channels",
        w.rows
    );
    let channels_out = w.cols;
    let bias = host_values::<E>(bias);
    assert_eq!(bias.len(), channels_out, "conv1d_same: bias of {} for {channels_out}", bias.len());
    let len = s.batch * s.length * channels_out;
    let mut out = Vec::with_capacity(len);
    if len > 0 {
        with_strided::<E, _>(x, |source| {
            let spare = &mut out.spare_capacity_mut()[..len];
            let chunk_len = s.per_chunk() * s.length * channels_out;
            spare.par_chunks_mut(chunk_len).zip(s.chunks()).for_each(|(rows_out, range)| {
                let count = range.len();
                let padded = padded(source, s, range, channels_in);
                let y = product_with(&windows(&padded, s, count, channels_in), &w, Threads::One);
                wide(
                    #[inline(always)]
                    || write_steps(&y, s, channels_out, Some(&bias), rows_out),
                );
            });
        });
    }
    // SAFETY: each chunk wrote all of its rows (`write_steps` writes every step of every
    // sequence), and the chunks cover the `len` elements.
    unsafe { out.set_len(len) };
    new_flex(out, &[s.batch, s.length, channels_out])
}

/// The weight of the input's gradient, `[kernel * channels_out, channels_in]`: row
/// `j * channels_out + o` is tap `kernel - 1 - j`'s row of output channel `o`.
fn flipped_taps<E: HostFloat>(weight: &FlexTensor, kernel: usize, channels_in: usize) -> Vec<E> {
    let w = host_values::<E>(weight);
    let channels_out = w.len() / (kernel * channels_in).max(1);
    let mut flipped = vec![E::default(); w.len()];
    for j in 0..kernel {
        for c in 0..channels_in {
            let row = &w[(j * channels_in + c) * channels_out..][..channels_out];
            for (o, &v) in row.iter().enumerate() {
                flipped[((kernel - 1 - j) * channels_out + o) * channels_in + c] = v;
            }
        }
    }
    flipped
}

/// One chunk's share of the weight's and the bias's gradients.
struct ChunkSums<E> {
    weight: Option<Vec<E>>,
    bias: Option<Vec<E>>,
}

/// What every chunk of the backward reads.
struct BackwardChunks<'a, E> {
    s: Sequences,
    gradient: &'a Strided<'a, E>,
    input: &'a Strided<'a, E>,
    /// [`flipped_taps`], or empty when the input's gradient is not needed.
    flipped: &'a [E],
    channels: [usize; 2],
    need: [bool; 3],
}

impl<E: HostFloat> BackwardChunks<'_, E> {
    /// The backward of the sequences `range`: their rows of the input's gradient into
    /// `dx_rows` (when needed), and their shares of the weight's and the bias's gradients.
    fn run(&self, range: Range<usize>, dx_rows: Option<&mut [MaybeUninit<E>]>) -> ChunkSums<E> {
        let (s, [channels_in, channels_out]) = (self.s, self.channels);
        let count = range.len();
        let q = padded(self.gradient, s, range.clone(), channels_out);
        if let Some(dx_rows) = dx_rows {
            let shape = [s.kernel * channels_out, channels_in];
            let taps = Matrix::over(self.flipped, 0, shape, [channels_in, 1]);
            let d = product_with(&windows(&q, s, count, channels_out), &taps, Threads::One);
            wide(
                #[inline(always)]
                || write_steps(&d, s, channels_in, None, dx_rows),
            );
        }
        let weight = self.need[1].then(|| {
            // the gradient's rows aligned with the windows: window `r` is centred on padded row
            // `r + pad`, and the rows between sequences are zero
            let shape = [s.window_rows(count), channels_out];
            let aligned = Matrix::over(&q, s.pad() * channels_out, shape, [channels_out, 1]);
            let p = padded(self.input, s, range, channels_in);
            product_with(&windows(&p, s, count, channels_in).t(), &aligned, Threads::One)
        });
        let bias = self.need[2].then(|| {
            let mut sums = vec![E::default(); channels_out];
            for row in q.chunks_exact(channels_out) {
                sums.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
            }
            sums
        });
        ChunkSums { weight, bias }
    }
}

/// `(dx, dW, db)` from the output's gradient `g [batch, length, channels_out]`, those in `need`.
fn backward_host<E: HostFloat>(
    g: &FlexTensor,
    x: &FlexTensor,
    weight: &FlexTensor,
    kernel: usize,
    need: [bool; 3],
) -> [Option<FlexTensor>; 3] {
    let (s, channels_in) = Sequences::new(x, kernel);
    let channels_out = g.layout().shape()[2];
    let flipped = if need[0] { flipped_taps::<E>(weight, kernel, channels_in) } else { vec![] };
    let dx_len = if need[0] { s.batch * s.length * channels_in } else { 0 };
    let mut dx = Vec::with_capacity(dx_len);
    let chunk_count = s.batch.div_ceil(s.per_chunk());
    let sums: Vec<ChunkSums<E>> = with_strided::<E, _>(g, |gradient| {
        with_strided::<E, _>(x, |input| {
            let channels = [channels_in, channels_out];
            let chunks = BackwardChunks { s, gradient, input, flipped: &flipped, channels, need };
            let dx_len_per_chunk = s.per_chunk() * s.length * channels_in;
            let spare = &mut dx.spare_capacity_mut()[..dx_len];
            chunks_or_none(spare, dx_len_per_chunk, chunk_count)
                .into_par_iter()
                .zip(s.chunks())
                .map(|(dx_rows, range)| chunks.run(range, dx_rows))
                .collect()
        })
    });
    let dx = need[0].then(|| {
        // SAFETY: each chunk wrote all of its rows of the input's gradient (`write_steps`).
        unsafe { dx.set_len(dx_len) };
        new_flex(dx, &[s.batch, s.length, channels_in])
    });
    let part = |select: fn(&ChunkSums<E>) -> Option<&[E]>| {
        sums.iter().filter_map(select).collect::<Vec<_>>()
    };
    let dw = need[1].then(|| {
        let len = kernel * channels_in * channels_out;
        let totals = ordered_sum(&part(|c| c.weight.as_deref()), len);
        new_flex(totals, &[kernel * channels_in, channels_out])
    });
    let db = need[2].then(|| {
        new_flex(ordered_sum(&part(|c| c.bias.as_deref()), channels_out), &[channels_out])
    });
    [dx, dw, db]
}

/// Values of the totals one task of [`ordered_sum`] adds up.
const SUM_TASK: usize = 4096;

/// The sum of the chunks' `parts` (each `len` values), added in f64 in chunk order: in
/// parallel over runs of the values, so the result does not depend on the thread count.
fn ordered_sum<E: HostFloat>(parts: &[&[E]], len: usize) -> Vec<E> {
    let mut totals = vec![E::default(); len];
    totals.par_chunks_mut(SUM_TASK).enumerate().for_each(|(task, out)| {
        let start = task * SUM_TASK;
        let mut sums = vec![0.0f64; out.len()];
        for part in parts {
            let values = &part[start..start + out.len()];
            sums.iter_mut().zip(values).for_each(|(t, &v)| *t += v.to_f64());
        }
        out.iter_mut().zip(&sums).for_each(|(o, &v)| *o = E::from_f64(v));
    });
    totals
}

impl WindowBackend for Flex {
    fn conv1d_same(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        kernel: usize,
    ) -> FlexTensor {
        match x.dtype() {
            DType::F32 => forward_host::<f32>(&x, &weight, &bias, kernel),
            DType::F64 => forward_host::<f64>(&x, &weight, &bias, kernel),
            other => unsupported("conv1d_same", other),
        }
    }
}

/// What the backward reads: the input (for the weight's gradient) and the weight (for the
/// input's).
#[derive(Clone, Debug)]
struct Operands {
    x: FlexTensor,
    weight: FlexTensor,
    kernel: usize,
}

#[derive(Debug)]
struct ConvBackward;

impl Backward<Flex, 3> for ConvBackward {
    type State = Operands;
    fn backward(self, ops: Ops<Operands, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let need = ops.parents.each_ref().map(|p| p.is_some());
        let Operands { x, weight, kernel } = &ops.state;
        let results = match g.dtype() {
            DType::F32 => backward_host::<f32>(&g, x, weight, *kernel, need),
            DType::F64 => backward_host::<f64>(&g, x, weight, *kernel, need),
            other => unsupported("conv1d_same backward", other),
        };
        for (parent, value) in ops.parents.into_iter().zip(results) {
            if let (Some(node), Some(value)) = (parent, value) {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl<C: CheckpointStrategy> WindowBackend for Autodiff<Flex, C> {
    fn conv1d_same(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        kernel: usize,
    ) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        let (weight, weight_node) = weight.into_parts();
        let (bias, bias_node) = bias.into_parts();
        let output = Flex::conv1d_same(x.clone(), weight.clone(), bias, kernel);
        match ConvBackward.prepare::<C>([x_node, weight_node, bias_node]).compute_bound().stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(Operands { x, weight, kernel }, output),
            OpsKind::UnTracked(prep) => prep.finish(output),
        }
    }
}

/// `x [batch, length, channels_in]` convolved with `weight [kernel * channels_in,
/// channels_out]` (row `j * channels_in + c`) plus `bias`, zero padding `kernel / 2` on both
/// sides: `[batch, length, channels_out]`. The custom operation on flex; elsewhere the
/// unfolding and one product, [`conv1d_same_unfolded`].
///
/// # Panics
/// If `kernel` is even.
pub fn conv1d_same(x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>, kernel: usize) -> Tensor<3> {
    assert!(kernel % 2 == 1, "conv1d_same: the kernel must be odd, got {kernel}");
    if !native(&x) || x.dtype() != weight.dtype() || x.dtype() != bias.dtype() {
        return conv1d_same_unfolded(x, weight, bias, kernel);
    }
    Tensor::from_dispatch(<Dispatch as WindowBackend>::conv1d_same(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        kernel,
    ))
}

/// [`conv1d_same`] as the unfolded windows ([`crate::kernels::unfold_time`]) times the weight.
pub fn conv1d_same_unfolded(
    x: Tensor<3>,
    weight: Tensor<2>,
    bias: Tensor<1>,
    kernel: usize,
) -> Tensor<3> {
    let [batch, length, _] = x.dims();
    let y = crate::kernels::affine(crate::kernels::unfold_time(x, kernel, 1), weight, bias);
    let channels_out = y.dims()[1];
    y.reshape([batch, length, channels_out])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};
    use crate::kernels::{assert_parts_close, test_values as values};

    /// Values and every tracked gradient agree with the unfolding and one product, for kernels
    /// 1, 3 and 5, sequences shorter than the padding, batches of one chunk and of several
    /// (with a last, shorter chunk), a sequence longer than a chunk, channels-last and
    /// channel-major (transposed) inputs, and each subset of tracked inputs.
    #[test]
    fn window_product_equals_unfolded_product() {
        let device = cpu().autodiff();
        // (batch, length, channels in, channels out, kernel)
        let shapes = [
            (1, 1, 3, 2, 5),
            (3, 5, 4, 3, 3),
            (2, 13, 8, 5, 5),
            (2, 4, 3, 4, 1),
            (70, 7, 3, 2, 5),
            (1, 600, 2, 3, 5),
        ];
        for (batch, length, cin, cout, kernel) in shapes {
            for channel_major in [false, true] {
                for tracked in [[true, true, true], [true, false, false], [false, true, true]] {
                    let run = |custom: bool| {
                        let n = batch * length * cin;
                        let leaf = if channel_major {
                            tensor(values(n, 1), [batch, cin, length], &device)
                        } else {
                            tensor(values(n, 1), [batch, length, cin], &device)
                        };
                        let track = |t: Tensor<2>, on| if on { t.require_grad() } else { t };
                        let leaf = if tracked[0] { leaf.require_grad() } else { leaf };
                        let x =
                            if channel_major { leaf.clone().swap_dims(1, 2) } else { leaf.clone() };
                        let w = track(
                            tensor(values(kernel * cin * cout, 2), [kernel * cin, cout], &device),
                            tracked[1],
                        );
                        let b = tensor(values(cout, 3), [cout], &device);
                        let b = if tracked[2] { b.require_grad() } else { b };
                        let y = if custom {
                            conv1d_same(x, w.clone(), b.clone(), kernel)
                        } else {
                            conv1d_same_unfolded(x, w.clone(), b.clone(), kernel)
                        };
                        let probe = tensor(
                            values(batch * length * cout, 4),
                            [batch, length, cout],
                            &device,
                        );
                        let grads = (y.clone() * probe).sum().backward();
                        let mut parts = vec![to_vec(y)];
                        if tracked[0] {
                            parts.push(to_vec(leaf.grad(&grads).unwrap()));
                        }
                        if tracked[1] {
                            parts.push(to_vec(w.grad(&grads).unwrap()));
                        }
                        if tracked[2] {
                            parts.push(to_vec(b.grad(&grads).unwrap()));
                        }
                        parts
                    };
                    assert_parts_close(&run(true), &run(false), 1e-4);
                }
            }
        }
    }

    /// The values and gradients have the same bits on one thread and on three: the weight's
    /// gradient over many chunks is summed in chunk order.
    #[test]
    fn same_bits_on_one_and_three_threads() {
        let device = cpu().autodiff();
        let (batch, length, cin, cout, kernel) = (90, 11, 6, 5, 5);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let x = tensor(values(batch * length * cin, 1), [batch, length, cin], &device)
                    .require_grad();
                let w = tensor(values(kernel * cin * cout, 2), [kernel * cin, cout], &device)
                    .require_grad();
                let b = tensor(values(cout, 3), [cout], &device).require_grad();
                let y = conv1d_same(x.clone(), w.clone(), b.clone(), kernel);
                let grads = (y.clone() * y.clone()).sum().backward();
                let parts =
                    [to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(w.grad(&grads).unwrap())];
                parts.map(|p| p.iter().map(|v| v.to_bits()).collect::<Vec<u32>>())
            })
        };
        assert!(batch.div_ceil(Sequences { batch, length, kernel }.per_chunk()) > 3);
        assert_eq!(run(1), run(3));
    }

    /// Empty batches, empty sequences and inputs without channels give outputs of the right
    /// shape (the bias, where there is no input channel) and gradients of the inputs' shapes.
    #[test]
    fn empty_shapes_give_empty_or_bias_outputs() {
        let device = cpu().autodiff();
        for (batch, length, cin, kernel) in [(0, 4, 3, 5), (2, 0, 3, 5), (2, 0, 3, 1), (2, 4, 0, 3)]
        {
            let x = Tensor::<3>::zeros([batch, length, cin], &device).require_grad();
            let w = Tensor::<2>::ones([kernel * cin, 2], &device).require_grad();
            let b = tensor(vec![0.5, -1.0], [2], &device).require_grad();
            let y = conv1d_same(x.clone(), w.clone(), b.clone(), kernel);
            assert_eq!(y.dims(), [batch, length, 2]);
            let values = to_vec(y.clone());
            assert!(values.chunks(2).all(|v| v == [0.5, -1.0]), "{values:?}");
            let grads = y.sum().backward();
            assert_eq!(x.grad(&grads).map(|g| g.dims()), Some([batch, length, cin]));
            assert_eq!(w.grad(&grads).unwrap().dims(), [kernel * cin, 2]);
            let db = to_vec(b.grad(&grads).unwrap());
            assert_eq!(db, vec![(batch * length) as f32; 2]);
        }
    }
}
