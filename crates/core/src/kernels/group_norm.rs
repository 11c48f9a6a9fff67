//! GroupNorm over `[batch, channels, time]`, optionally followed by an activation (Mish, ReLU,
//! SiLU, tanh, softplus), as one custom operation.
//!
//! burn's GroupNorm is a chain of reshapes, two reductions, a subtraction, a division and the
//! affine product, each a pass over the tensor with its own buffer, and its backward is the
//! reverse chain; the activation after it is one more. Here the forward is one pass per group
//! (statistics, normalization, affine, the activation and its slope) that reads the input through its strides, and the
//! backward is one pass per group with the classic closed form
//!
//! `dx = rstd * (dn - mean(dn) - n * mean(dn * n))`, `dn = dy * gamma`,
//!
//! where `n` is the normalized input and the means run over the group, plus the per-channel sums
//! `dgamma = sum(dy * n)` and `dbeta = sum(dy)`. Sums run in eight lanes of the tensor's type,
//! added up in f64, so the loops vectorize (in `kernels::wide` code); the elementwise passes run
//! in the tensor's type. The forward computes the mean, then the variance of the centred values,
//! as burn does (biased variance, `epsilon` inside the square root).
//!
//! [`group_norm_act_add`] also adds an [`Addend`] after the activation, in the same pass: a
//! `[batch, channels]` conditioning (its gradient, `sum over time of dy`, is summed in the
//! backward's first pass) or a `[batch, channels, time]` residual (its gradient is `dy`), as a
//! residual block adds both.
//!
//! The output (and the input's gradient) can be stored channels last ([`Layout`],
//! [`group_norm_act_channels_last`]), for maps that stay channels last from one convolution to
//! the next. That path runs one sequence per task over its `[length, channels]` values: the
//! statistics are per-channel sums over the pixels (lanes over the channels, flushed to f64),
//! and the normalization and the backward's closed form run over each pixel's channels, so no
//! pass transposes the map. Its loops are compiled for 8, 16, 32, 64 and 128 channels (other counts
//! run them with the count read at run time), and what they read per channel or accumulate is
//! a local row ([`ChannelRow`]): an array the compiler keeps in registers and knows aliases
//! nothing the loop writes, so the unrolled loops vectorize. Sequences of one step (an MLP's
//! features `[batch, width, 1]`, whose two layouts are the same values) run that path too,
//! group by group over contiguous channels.

use std::mem::MaybeUninit;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::nn::GroupNorm;
use burn::tensor::DType;
use rayon::prelude::*;

use super::{
    HostFloat, Layout, Strided, TaskBuffer, assume_written, chunks_or_none, dims3, native,
    new_flex, unsupported, wide, with_strided,
};
use crate::backend::Tensor;
use crate::nn::Activation;

/// Sizes of one normalization.
#[derive(Clone, Copy, Debug, PartialEq)]
struct NormShape {
    batch: usize,
    channels: usize,
    length: usize,
    groups: usize,
    epsilon: f64,
    activation: Option<Activation>,
    /// How the output and the input's gradient are stored.
    layout: Layout,
    /// What is added to the activation's output.
    addend: AddendKind,
}

impl NormShape {
    fn per_group(&self) -> usize {
        self.channels / self.groups
    }
    /// Elements of one (sequence, group) block, contiguous in the output.
    fn block(&self) -> usize {
        self.per_group() * self.length
    }
    /// Elements of one sequence (all its groups).
    fn image(&self) -> usize {
        self.channels * self.length
    }
    /// The loops that run this normalization. Sequences of one step (an MLP's features) run
    /// the features loops in either layout: both store the same values in the same order.
    fn loops(&self) -> Loops {
        match (self.length, self.layout) {
            (1, _) => Loops::Features,
            (_, Layout::ChannelsLast) => Loops::Pixels,
            (_, Layout::ChannelMajor) => Loops::Blocks,
        }
    }
    /// A contiguous flex tensor of shape `[batch, channels, length]` stored in `self.layout`
    /// holding `values` (in that layout's order).
    fn tensor<E: HostFloat>(&self, values: Vec<E>) -> FlexTensor {
        match self.layout {
            Layout::ChannelMajor => new_flex(values, &[self.batch, self.channels, self.length]),
            Layout::ChannelsLast => {
                new_flex(values, &[self.batch, self.length, self.channels]).transpose(1, 2)
            }
        }
    }
}

/// What a normalization adds to its activation's output ([`group_norm_act_add`]).
#[derive(Clone, Copy, Debug, PartialEq)]
enum AddendKind {
    Nothing,
    /// `[batch, channels]`: one value per sequence and channel, the same at every step.
    PerChannel,
    /// `[batch, channels, time]`, any strides: a residual.
    Full,
}

/// The addend as the forward loops read it.
#[derive(Clone, Copy)]
enum AddendView<'a, E> {
    Nothing,
    /// The `[batch, channels]` values, row-major.
    PerChannel(&'a [E]),
    Full(&'a Strided<'a, E>),
}

/// Which loops run a normalization ([`NormShape::loops`]).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Loops {
    /// Channel-major: one task per (sequence, group) block, row by row.
    Blocks,
    /// Channels last: one task per sequence, over each pixel's channels.
    Pixels,
    /// Sequences of one step: one task per sequence, each group a contiguous run of channels.
    Features,
}

/// The custom operation: `y = act(gamma * normalize(x) + beta) + addend` over `[batch,
/// channels, time]` (any strides), with `act` the activation or the identity and the addend
/// nothing, `[batch, channels]` (the same at every step) or `[batch, channels, time]` (any
/// strides); `y` (and, in the backward, the input's gradient) is stored in `settings.layout`:
/// contiguous, or a view of contiguous `[batch, time, channels]` values.
#[backend_extension(Flex, Autodiff)]
pub trait GroupNormBackend: Backend {
    fn group_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self>;
    fn group_norm_act_add(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        addend: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self>;
}

/// The sizes and choices of one normalization that are not tensors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormSettings {
    pub groups: usize,
    pub epsilon: f64,
    pub activation: Option<Activation>,
    pub layout: Layout,
}

/// What the backward needs: the normalized input, the activation's slope at the affine output
/// and the reciprocal standard deviation of each (sequence, group). `normalized` and `slope`
/// hold their values in the order of `shape.layout` (they are read only here, as slices).
#[derive(Clone, Debug)]
struct Saved {
    normalized: FlexTensor,
    slope: Option<FlexTensor>,
    rstd: Vec<f64>,
    gamma: FlexTensor,
    shape: NormShape,
}

struct Forward<E> {
    output: Vec<E>,
    normalized: Vec<E>,
    slope: Vec<E>,
    rstd: Vec<f64>,
}

/// Lanes of the partial sums: eight independent accumulators, so the loop vectorizes (an
/// ordered float sum cannot), added up in f64.
const LANES: usize = 8;

/// `Σ f(v)` over `values`.
#[inline(always)]
fn sum_lanes<E: HostFloat>(values: &[E], f: impl Fn(E) -> E) -> f64 {
    let mut acc = [E::default(); LANES];
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += f(v);
        }
    }
    let lanes: f64 = acc.iter().map(|v| v.to_f64()).sum();
    lanes + rest.iter().map(|&v| f(v).to_f64()).sum::<f64>()
}

/// `(Σ a, Σ a b)` over two rows of the same length.
#[inline(always)]
fn sum_lanes_pair<E: HostFloat>(a: &[E], b: &[E]) -> (f64, f64) {
    let (mut sa, mut sab) = ([E::default(); LANES], [E::default(); LANES]);
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            sa[k] += x[k];
            sab[k] += x[k] * y[k];
        }
    }
    let mut total =
        (sa.iter().map(|v| v.to_f64()).sum::<f64>(), sab.iter().map(|v| v.to_f64()).sum::<f64>());
    for (&x, &y) in ra.iter().zip(rb) {
        total.0 += x.to_f64();
        total.1 += (x * y).to_f64();
    }
    total
}

/// One backward task's sums per channel: `Σ dy n` and `Σ dy` of the gradient at the affine
/// output (gamma's and beta's gradients), and with a per-channel addend `Σ dy` of the output's
/// gradient (the addend's, per sequence).
struct Partials {
    dgamma: Vec<f64>,
    dbeta: Vec<f64>,
    dshift: Vec<f64>,
}

/// What one block of the backward reads.
struct BackwardBlock<'a, E> {
    dy: &'a Strided<'a, E>,
    normalized: &'a [E],
    slope: Option<&'a [E]>,
    gamma: &'a [E],
    shape: NormShape,
}

/// The input gradient of one (sequence, group) block into `dx`; returns the block's sums per
/// channel.
#[inline(always)]
fn backward_block<E: HostFloat>(
    view: &BackwardBlock<E>,
    index: usize,
    rstd: f64,
    dx: &mut [MaybeUninit<E>],
) -> Partials {
    let s = view.shape;
    let (per, l, block) = (s.per_group(), s.length, s.block());
    let (b, g) = (index / s.groups, index % s.groups);
    let (c0, base) = (g * per, index * block);
    let normalized = &view.normalized[base..base + block];
    let (mut dgamma, mut dbeta) = (vec![0.0; per], vec![0.0; per]);
    let mut dshift = vec![0.0; if s.addend == AddendKind::PerChannel { per } else { 0 }];
    let (mut sum_dn, mut sum_dn_n) = (0.0, 0.0);
    // dx holds dy (after the activation's slope) until the last pass
    for ci in 0..per {
        let row = ci * l..(ci + 1) * l;
        let dy = view.dy.row_into(b, c0 + ci, &mut dx[row.clone()]);
        if let Some(shift) = dshift.get_mut(ci) {
            *shift = sum_lanes(dy, |v| v);
        }
        if let Some(slope) = view.slope {
            let slope = &slope[base + row.start..base + row.end];
            dy.iter_mut().zip(slope).for_each(|(d, &k)| *d = *d * k);
        }
        let (sum_dy, sum_dy_n) = sum_lanes_pair(dy, &normalized[row]);
        dgamma[ci] = sum_dy_n;
        dbeta[ci] = sum_dy;
        // dn = dy * gamma, gamma constant over the row
        let scale = view.gamma[c0 + ci].to_f64();
        sum_dn += scale * sum_dy;
        sum_dn_n += scale * sum_dy_n;
    }
    // SAFETY: the loop just wrote each of the block's rows.
    let dx = unsafe { assume_written(dx) };
    let count = block as f64;
    let (mean_dn, mean_dn_n) = (E::from_f64(sum_dn / count), E::from_f64(sum_dn_n / count));
    let rstd = E::from_f64(rstd);
    for ci in 0..per {
        let row = ci * l..(ci + 1) * l;
        let scale = view.gamma[c0 + ci];
        for (v, &n) in dx[row.clone()].iter_mut().zip(&normalized[row]) {
            *v = rstd * (*v * scale - mean_dn - n * mean_dn_n);
        }
    }
    Partials { dgamma, dbeta, dshift }
}

/// What one block of the forward reads.
struct ForwardBlock<'a, E> {
    x: &'a Strided<'a, E>,
    gamma: &'a [E],
    beta: &'a [E],
    addend: AddendView<'a, E>,
    shape: NormShape,
}

/// One (sequence, group) block of the forward into `output`; with `normalized` and `slope`
/// also what the backward needs. Returns the block's reciprocal standard deviation.
#[inline(always)]
fn forward_block<E: HostFloat>(
    view: &ForwardBlock<E>,
    index: usize,
    output: &mut [MaybeUninit<E>],
    normalized: Option<&mut [MaybeUninit<E>]>,
    slope: Option<&mut [MaybeUninit<E>]>,
) -> f64 {
    let ForwardBlock { x, gamma, beta, addend, shape: s } = *view;
    let (b, g) = (index / s.groups, index % s.groups);
    let (per, l) = (s.per_group(), s.length);
    let c0 = g * per;
    for (ci, row) in output.chunks_exact_mut(l).enumerate() {
        x.row_into(b, c0 + ci, row);
    }
    // SAFETY: the block's `per` rows of `l` were just written.
    let output = unsafe { assume_written(output) };
    let count = (per * l) as f64;
    let mean = sum_lanes(output, |v| v) / count;
    let mean_e = E::from_f64(mean);
    // two passes: the variance of the centred values (no cancellation)
    let var = sum_lanes(output, |v| (v - mean_e) * (v - mean_e)) / count;
    let rstd = 1.0 / (var + s.epsilon).sqrt();
    let rstd_e = E::from_f64(rstd);
    let mut normalized = normalized;
    for ci in 0..per {
        let (scale, shift) = (gamma[c0 + ci], beta[c0 + ci]);
        for t in 0..l {
            let i = ci * l + t;
            let n = (output[i] - mean_e) * rstd_e;
            if let Some(normalized) = normalized.as_deref_mut() {
                normalized[i].write(n);
            }
            output[i] = n * scale + shift;
        }
    }
    if let Some(kind) = s.activation {
        super::activate_slice(kind, output, slope);
    }
    let rows = output.chunks_exact_mut(l).enumerate();
    match addend {
        AddendView::Nothing => {}
        AddendView::PerChannel(values) => rows.for_each(|(ci, row)| {
            let v = values[b * s.channels + c0 + ci];
            row.iter_mut().for_each(|o| *o += v);
        }),
        AddendView::Full(residual) => rows.for_each(|(ci, row)| residual.add_row(b, c0 + ci, row)),
    }
    rstd
}

/// The fewest blocks one thread takes: about 32 K elements, so that a small normalization (a
/// batch-16 MLP layer is 256 blocks of 64) runs on one thread instead of paying a wake-up per
/// block.
fn min_blocks(block: usize) -> usize {
    (1 << 15) / block.max(1)
}

/// Runs `f` on the forward loops' view of `addend`, the tensor of `s.addend`.
fn with_addend<E: HostFloat, R>(
    addend: Option<&FlexTensor>,
    s: NormShape,
    f: impl FnOnce(AddendView<E>) -> R,
) -> R {
    match (s.addend, addend) {
        (AddendKind::Nothing, _) => f(AddendView::Nothing),
        (AddendKind::PerChannel, Some(values)) => {
            let values = values.to_contiguous();
            f(AddendView::PerChannel(values.as_slice().expect("contiguous")))
        }
        (AddendKind::Full, Some(residual)) => {
            with_strided::<E, _>(residual, |view| f(AddendView::Full(view)))
        }
        (kind, None) => unreachable!("group_norm_act: an addend of kind {kind:?} without values"),
    }
}

fn forward_host<E: HostFloat>(
    x: &FlexTensor,
    (gamma, beta): (&FlexTensor, &FlexTensor),
    addend: Option<&FlexTensor>,
    s: NormShape,
    keep: bool,
) -> Forward<E> {
    let (gamma, beta) = (gamma.to_contiguous(), beta.to_contiguous());
    let (gamma, beta): (&[E], &[E]) = (gamma.as_slice().unwrap(), beta.as_slice().unwrap());
    let total = s.batch * s.channels * s.length;
    let mut output = TaskBuffer::new(total);
    let mut normalized = TaskBuffer::new(if keep { total } else { 0 });
    let mut slope = TaskBuffer::new(if keep && s.activation.is_some() { total } else { 0 });
    let block = s.block();
    let (out, kept, slopes) = (output.spare(), normalized.spare(), slope.spare());
    let rstd = with_strided::<E, _>(x, |view| {
        with_addend(addend, s, |addend| {
            let block_view = ForwardBlock { x: view, gamma, beta, addend, shape: s };
            if s.loops() != Loops::Blocks {
                return forward_sequences(&block_view, out, kept, slopes);
            }
            let blocks = out.par_chunks_mut(block).enumerate().with_min_len(min_blocks(block));
            match (keep, s.activation.is_some()) {
                (false, _) => blocks
                    .map(|(i, out)| {
                        wide(
                            #[inline(always)]
                            || forward_block(&block_view, i, out, None, None),
                        )
                    })
                    .collect(),
                (true, false) => blocks
                    .zip(kept.par_chunks_mut(block))
                    .map(|((i, out), n)| {
                        wide(
                            #[inline(always)]
                            || forward_block(&block_view, i, out, Some(n), None),
                        )
                    })
                    .collect(),
                (true, true) => blocks
                    .zip(kept.par_chunks_mut(block))
                    .zip(slopes.par_chunks_mut(block))
                    .map(|(((i, out), n), d)| {
                        wide(
                            #[inline(always)]
                            || forward_block(&block_view, i, out, Some(n), Some(d)),
                        )
                    })
                    .collect(),
            }
        })
    });
    // SAFETY: both loops cut each buffer into chunks that cover it, and each task writes every
    // element of its chunks (the loops' first pass copies the input over the whole output, and
    // each element of `normalized` and `slope` is written once); a buffer not kept is empty.
    let (output, normalized, slope) =
        unsafe { (output.into_vec(), normalized.into_vec(), slope.into_vec()) };
    Forward { output, normalized, slope, rstd }
}

/// Pixels summed into the lanes of the tensor's type before they are added to the f64 sums;
/// also the pixels one pass of the forward normalizes before it applies the activation to them
/// (while they are in the L1 cache).
const PIXELS_PER_FLUSH: usize = 128;

/// Adds the lanes to the f64 sums and clears them.
#[inline(always)]
fn flush<E: HostFloat>(sums: &mut [f64], lanes: &mut [E]) {
    for (s, l) in sums.iter_mut().zip(lanes.iter_mut()) {
        *s += l.to_f64();
        *l = E::default();
    }
}

/// One value per channel, local to a sequence's loops: an array for a compiled channel count
/// `C` (so that the loops keep it in registers and know it aliases nothing they write), a
/// vector of the run-time count for `C = 0`.
struct ChannelRow<E, const C: usize> {
    fixed: [E; C],
    any: Vec<E>,
}

impl<E: HostFloat, const C: usize> ChannelRow<E, C> {
    #[inline(always)]
    fn zeros(channels: usize) -> Self {
        let any = if C == 0 { vec![E::default(); channels] } else { Vec::new() };
        Self { fixed: [E::default(); C], any }
    }
    #[inline(always)]
    fn from_slice(values: &[E]) -> Self {
        let mut row = Self::zeros(values.len());
        row.values().copy_from_slice(values);
        row
    }
    #[inline(always)]
    fn values(&mut self) -> &mut [E] {
        if C == 0 { &mut self.any } else { &mut self.fixed }
    }
}

/// Each group's total of the per-channel `sums`, spread back to its channels.
fn group_totals(sums: &[f64], s: NormShape) -> Vec<f64> {
    let per = s.per_group();
    sums.chunks(per).flat_map(|group| std::iter::repeat_n(group.iter().sum::<f64>(), per)).collect()
}

/// Channels per pixel that the channels-last loops are compiled for; other counts run the same
/// loops with the count read at run time (`C = 0`).
macro_rules! with_fixed_channels {
    ($channels:expr, $f:ident :: <$e:ty> ($($arg:expr),*)) => {
        match $channels {
            8 => $f::<$e, 8>($($arg),*),
            16 => $f::<$e, 16>($($arg),*),
            32 => $f::<$e, 32>($($arg),*),
            64 => $f::<$e, 64>($($arg),*),
            128 => $f::<$e, 128>($($arg),*),
            _ => $f::<$e, 0>($($arg),*),
        }
    };
}

/// The forward of sequence `b` with everything stored channels last (`image`, `normalized` and
/// `slope` are its `[length, channels]` values), for `C` channels (`0`: any). Three passes over
/// the pixels: copy them in while summing each channel, sum the squares of the centred values,
/// then normalize each pixel's channels (and apply the activation, a chunk of pixels at a
/// time). What the loops read per channel and each pixel's values are local rows
/// ([`ChannelRow`]). Returns the groups' reciprocal standard deviations.
#[inline(always)]
fn forward_sequence_channels_last<E: HostFloat, const C: usize>(
    view: &ForwardBlock<E>,
    b: usize,
    image: &mut [MaybeUninit<E>],
    normalized: Option<&mut [MaybeUninit<E>]>,
    slope: Option<&mut [MaybeUninit<E>]>,
) -> Vec<f64> {
    let ForwardBlock { x, gamma, beta, addend, shape: s } = *view;
    let c = if C == 0 { s.channels } else { C };
    let count = s.block() as f64;
    let chunk = c * PIXELS_PER_FLUSH;
    let (mut sums, mut lanes) = (vec![0.0f64; c], ChannelRow::<E, C>::zeros(c));
    let lanes = &mut lanes.values()[..c];
    for (chunk_index, pixels) in image.chunks_mut(chunk).enumerate() {
        for (t, pixel) in pixels.chunks_exact_mut(c).enumerate() {
            let pixel = x.column_into(b, chunk_index * PIXELS_PER_FLUSH + t, pixel);
            lanes.iter_mut().zip(&*pixel).for_each(|(l, &v)| *l += v);
        }
        flush(&mut sums, lanes);
    }
    // SAFETY: the loop just wrote every pixel of the image.
    let image = unsafe { assume_written(image) };
    let mean: Vec<E> = group_totals(&sums, s).iter().map(|&v| E::from_f64(v / count)).collect();
    let mut mean = ChannelRow::<E, C>::from_slice(&mean);
    let mean = &mean.values()[..c];
    let mut squares = vec![0.0f64; c];
    for pixels in image.chunks(chunk) {
        for pixel in pixels.chunks_exact(c) {
            for ((l, &v), &m) in lanes.iter_mut().zip(pixel).zip(mean) {
                *l += (v - m) * (v - m);
            }
        }
        flush(&mut squares, lanes);
    }
    let rstd: Vec<f64> =
        group_totals(&squares, s).iter().map(|&v| 1.0 / (v / count + s.epsilon).sqrt()).collect();
    let rstd_e: Vec<E> = rstd.iter().map(|&v| E::from_f64(v)).collect();
    let (mut rstd_e, mut gamma, mut beta) = (
        ChannelRow::<E, C>::from_slice(&rstd_e),
        ChannelRow::<E, C>::from_slice(&gamma[..c]),
        ChannelRow::<E, C>::from_slice(&beta[..c]),
    );
    let (rstd_e, gamma, beta) = (&rstd_e.values()[..c], &gamma.values()[..c], &beta.values()[..c]);
    let (mut value, mut norm) = (ChannelRow::<E, C>::zeros(c), ChannelRow::<E, C>::zeros(c));
    let (value, norm) = (&mut value.values()[..c], &mut norm.values()[..c]);
    let mut normalized = normalized.map(|n| n.chunks_mut(chunk));
    let mut slope = slope.map(|d| d.chunks_mut(chunk));
    let mut shift = ChannelRow::<E, C>::zeros(c);
    let shift = &mut shift.values()[..c];
    if let AddendView::PerChannel(values) = addend {
        shift.copy_from_slice(&values[b * c..(b + 1) * c]);
    }
    for (chunk_index, pixels) in image.chunks_mut(chunk).enumerate() {
        let mut kept = normalized
            .as_mut()
            .map(|n| n.next().expect("as many chunks as the image").chunks_exact_mut(c));
        for pixel in pixels.chunks_exact_mut(c) {
            value.copy_from_slice(pixel);
            for k in 0..c {
                norm[k] = (value[k] - mean[k]) * rstd_e[k];
                value[k] = norm[k] * gamma[k] + beta[k];
            }
            pixel.copy_from_slice(value);
            if let Some(kept) = kept.as_mut() {
                kept.next().expect("as many pixels as the image").write_copy_of_slice(norm);
            }
        }
        if let Some(kind) = s.activation {
            let slope = slope.as_mut().map(|d| d.next().expect("as many chunks as the image"));
            super::activate_slice(kind, pixels, slope);
        }
        let pixels = pixels.chunks_exact_mut(c);
        match addend {
            AddendView::Nothing => {}
            AddendView::PerChannel(_) => pixels.for_each(|pixel| {
                pixel.iter_mut().zip(&*shift).for_each(|(o, &v)| *o += v);
            }),
            AddendView::Full(residual) => pixels.enumerate().for_each(|(t, pixel)| {
                residual.add_column(b, chunk_index * PIXELS_PER_FLUSH + t, pixel)
            }),
        }
    }
    rstd.chunks(s.per_group()).map(|g| g[0]).collect()
}

/// The forward of sequence `b` of one step (an MLP's features, `image` its channels): each
/// group is a contiguous run of channels, normalized with the group's statistics. Returns the
/// groups' reciprocal standard deviations.
#[inline(always)]
fn forward_features<E: HostFloat>(
    view: &ForwardBlock<E>,
    b: usize,
    image: &mut [MaybeUninit<E>],
    normalized: Option<&mut [MaybeUninit<E>]>,
    slope: Option<&mut [MaybeUninit<E>]>,
) -> Vec<f64> {
    let ForwardBlock { x, gamma, beta, addend, shape: s } = *view;
    let per = s.per_group();
    let image = x.column_into(b, 0, image);
    let mut normalized = normalized.map(|n| n.chunks_mut(per));
    let groups = image.chunks_mut(per).zip(gamma.chunks(per)).zip(beta.chunks(per));
    let rstd = groups
        .map(|((group, gamma), beta)| {
            let mean = E::from_f64(sum_lanes(group, |v| v) / per as f64);
            let var = sum_lanes(group, |v| (v - mean) * (v - mean)) / per as f64;
            let rstd = 1.0 / (var + s.epsilon).sqrt();
            let r = E::from_f64(rstd);
            match normalized.as_mut().map(|n| n.next().expect("as many groups as the image")) {
                Some(kept) => {
                    for (((v, n), &g), &b) in group.iter_mut().zip(kept).zip(gamma).zip(beta) {
                        let value = (*v - mean) * r;
                        n.write(value);
                        *v = value * g + b;
                    }
                }
                None => {
                    for ((v, &g), &b) in group.iter_mut().zip(gamma).zip(beta) {
                        *v = (*v - mean) * r * g + b;
                    }
                }
            }
            rstd
        })
        .collect();
    if let Some(kind) = s.activation {
        super::activate_slice(kind, image, slope);
    }
    match addend {
        AddendView::Nothing => {}
        AddendView::PerChannel(values) => {
            let c = s.channels;
            image.iter_mut().zip(&values[b * c..(b + 1) * c]).for_each(|(o, &v)| *o += v);
        }
        AddendView::Full(residual) => residual.add_column(b, 0, image),
    }
    rstd
}

/// The forward of the [`Loops::Pixels`] and [`Loops::Features`] loops, one sequence per task
/// (the pixel loops compiled for the shape's channel count). Returns the reciprocal standard
/// deviations in (sequence, group) order.
fn forward_sequences<E: HostFloat>(
    view: &ForwardBlock<E>,
    output: &mut [MaybeUninit<E>],
    normalized: &mut [MaybeUninit<E>],
    slope: &mut [MaybeUninit<E>],
) -> Vec<f64> {
    let s = view.shape;
    let normalized = chunks_or_none(normalized, s.image(), s.batch);
    let slope = chunks_or_none(slope, s.image(), s.batch);
    let sequences: Vec<_> =
        output.chunks_mut(s.image()).zip(normalized).zip(slope).enumerate().collect();
    let rstd: Vec<Vec<f64>> = sequences
        .into_par_iter()
        .with_min_len(min_blocks(s.image()))
        .map(|(b, ((image, normalized), slope))| {
            wide(
                #[inline(always)]
                || match s.loops() {
                    Loops::Features => forward_features(view, b, image, normalized, slope),
                    _ => with_fixed_channels!(
                        s.channels,
                        forward_sequence_channels_last::<E>(view, b, image, normalized, slope)
                    ),
                },
            )
        })
        .collect();
    rstd.concat()
}

/// The backward of sequence `b` stored channels last (`dx` its `[length, channels]` values),
/// for `C` channels (`0`: any). Two passes over the pixels: copy the output's gradient in,
/// times the activation's slope, while summing `dy` and `dy n` per channel; then the closed
/// form over each pixel's channels. As in the forward, the loops read and accumulate local
/// rows ([`ChannelRow`]). Returns the sequence's sums per channel.
#[inline(always)]
fn backward_sequence_channels_last<E: HostFloat, const C: usize>(
    view: &BackwardBlock<E>,
    b: usize,
    rstd: &[f64],
    dx: &mut [MaybeUninit<E>],
) -> Partials {
    let s = view.shape;
    let c = if C == 0 { s.channels } else { C };
    let (per, image, chunk) = (s.per_group(), s.image(), c * PIXELS_PER_FLUSH);
    let normalized = &view.normalized[b * image..(b + 1) * image];
    let slope = view.slope.map(|d| &d[b * image..(b + 1) * image]);
    let (mut dbeta, mut dgamma) = (vec![0.0f64; c], vec![0.0f64; c]);
    let per_channel = s.addend == AddendKind::PerChannel;
    let mut dshift = vec![0.0f64; if per_channel { c } else { 0 }];
    let (mut lanes_dy, mut lanes_dy_n, mut lanes_shift) =
        (ChannelRow::<E, C>::zeros(c), ChannelRow::<E, C>::zeros(c), ChannelRow::<E, C>::zeros(c));
    let (lanes_dy, lanes_dy_n, lanes_shift) = (
        &mut lanes_dy.values()[..c],
        &mut lanes_dy_n.values()[..c],
        &mut lanes_shift.values()[..c],
    );
    let mut value = ChannelRow::<E, C>::zeros(c);
    let value = &mut value.values()[..c];
    for (chunk_index, (pixels, n)) in dx.chunks_mut(chunk).zip(normalized.chunks(chunk)).enumerate()
    {
        let first = chunk_index * PIXELS_PER_FLUSH;
        let slope = slope.map(|d| &d[first * c..first * c + pixels.len()]);
        for (t, (pixel, n)) in pixels.chunks_exact_mut(c).zip(n.chunks_exact(c)).enumerate() {
            view.dy.column(b, first + t, value);
            if per_channel {
                lanes_shift.iter_mut().zip(&*value).for_each(|(l, &v)| *l += v);
            }
            if let Some(slope) = slope {
                let k = &slope[t * c..(t + 1) * c];
                value.iter_mut().zip(k).for_each(|(d, &k)| *d = *d * k);
            }
            for k in 0..c {
                lanes_dy[k] += value[k];
                lanes_dy_n[k] += value[k] * n[k];
            }
            pixel.write_copy_of_slice(value);
        }
        flush(&mut dbeta, lanes_dy);
        flush(&mut dgamma, lanes_dy_n);
        if per_channel {
            flush(&mut dshift, lanes_shift);
        }
    }
    // SAFETY: the first pass just wrote every pixel.
    let dx = unsafe { assume_written(dx) };
    // dn = dy * gamma: the group means of dn and dn * n, per channel
    let scaled = |sums: &[f64]| -> Vec<f64> {
        sums.iter().zip(view.gamma).map(|(&v, g)| v * g.to_f64()).collect()
    };
    let count = s.block() as f64;
    let mean_of = |sums: Vec<f64>| -> Vec<E> {
        group_totals(&sums, s).iter().map(|&v| E::from_f64(v / count)).collect()
    };
    let (mean_dn, mean_dn_n) = (mean_of(scaled(&dbeta)), mean_of(scaled(&dgamma)));
    let rstd: Vec<E> = (0..c).map(|k| E::from_f64(rstd[b * s.groups + k / per])).collect();
    let (mut mean_dn, mut mean_dn_n, mut rstd, mut gamma) = (
        ChannelRow::<E, C>::from_slice(&mean_dn),
        ChannelRow::<E, C>::from_slice(&mean_dn_n),
        ChannelRow::<E, C>::from_slice(&rstd),
        ChannelRow::<E, C>::from_slice(&view.gamma[..c]),
    );
    let (mean_dn, mean_dn_n, rstd, gamma) = (
        &mean_dn.values()[..c],
        &mean_dn_n.values()[..c],
        &rstd.values()[..c],
        &gamma.values()[..c],
    );
    for (pixel, n) in dx.chunks_exact_mut(c).zip(normalized.chunks_exact(c)) {
        value.copy_from_slice(pixel);
        for k in 0..c {
            value[k] = rstd[k] * (value[k] * gamma[k] - mean_dn[k] - n[k] * mean_dn_n[k]);
        }
        pixel.copy_from_slice(value);
    }
    Partials { dgamma, dbeta, dshift }
}

/// The backward of sequence `b` of one step (`dx` its channels), group by group. Returns the
/// sequence's sums per channel.
#[inline(always)]
fn backward_features<E: HostFloat>(
    view: &BackwardBlock<E>,
    b: usize,
    rstd: &[f64],
    dx: &mut [MaybeUninit<E>],
) -> Partials {
    let s = view.shape;
    let (c, per) = (s.channels, s.per_group());
    let normalized = &view.normalized[b * c..(b + 1) * c];
    let dx = view.dy.column_into(b, 0, dx);
    let dshift = match s.addend {
        AddendKind::PerChannel => dx.iter().map(|d| d.to_f64()).collect(),
        _ => Vec::new(),
    };
    if let Some(slope) = view.slope {
        dx.iter_mut().zip(&slope[b * c..(b + 1) * c]).for_each(|(d, &k)| *d = *d * k);
    }
    let dgamma: Vec<f64> = dx.iter().zip(normalized).map(|(&d, &n)| (d * n).to_f64()).collect();
    let dbeta: Vec<f64> = dx.iter().map(|d| d.to_f64()).collect();
    let groups = dx.chunks_mut(per).zip(normalized.chunks(per)).zip(view.gamma.chunks(per));
    for (group, ((dx, n), gamma)) in groups.enumerate() {
        // dn = dy * gamma: the group's sums of dn and dn * n
        let channels = group * per..(group + 1) * per;
        let weighted = |sums: &[f64]| -> f64 {
            sums.iter().zip(gamma).map(|(&v, g)| v * g.to_f64()).sum::<f64>() / per as f64
        };
        let mean_dn = E::from_f64(weighted(&dbeta[channels.clone()]));
        let mean_dn_n = E::from_f64(weighted(&dgamma[channels]));
        let r = E::from_f64(rstd[b * s.groups + group]);
        for ((v, &n), &g) in dx.iter_mut().zip(n).zip(gamma) {
            *v = r * (*v * g - mean_dn - n * mean_dn_n);
        }
    }
    Partials { dgamma, dbeta, dshift }
}

/// The backward of the [`Loops::Pixels`] and [`Loops::Features`] loops, one sequence per task;
/// returns each sequence's sums per channel, in order.
fn backward_sequences<E: HostFloat>(
    view: &BackwardBlock<E>,
    rstd: &[f64],
    dx: &mut [MaybeUninit<E>],
) -> Vec<Partials> {
    let s = view.shape;
    dx.par_chunks_mut(s.image())
        .enumerate()
        .with_min_len(min_blocks(s.image()))
        .map(|(b, dx)| {
            wide(
                #[inline(always)]
                || match s.loops() {
                    Loops::Features => backward_features(view, b, rstd, dx),
                    _ => with_fixed_channels!(
                        s.channels,
                        backward_sequence_channels_last::<E>(view, b, rstd, dx)
                    ),
                },
            )
        })
        .collect()
}

/// The gradients of one normalization's inputs.
struct InputGradients {
    x: FlexTensor,
    gamma: FlexTensor,
    beta: FlexTensor,
    /// The addend's, when there is one.
    addend: Option<FlexTensor>,
}

/// Gradients of the input, gamma, beta and the addend from the gradient of the output.
fn backward_host<E: HostFloat>(grad: &FlexTensor, saved: &Saved) -> InputGradients {
    let s = saved.shape;
    let (per, l, block) = (s.per_group(), s.length, s.block());
    let normalized: &[E] = saved.normalized.as_slice().unwrap();
    let slope: Option<&[E]> = saved.slope.as_ref().map(|t| t.as_slice().unwrap());
    let gamma = saved.gamma.to_contiguous();
    let gamma: &[E] = gamma.as_slice().unwrap();
    let mut dx = TaskBuffer::new(s.batch * s.channels * l);
    let spare = dx.spare();
    // per block (or sequence): its sums for each of its channels
    let partials: Vec<Partials> = with_strided::<E, _>(grad, |dy_view| {
        if s.loops() != Loops::Blocks {
            let view = BackwardBlock { dy: dy_view, normalized, slope, gamma, shape: s };
            return backward_sequences(&view, &saved.rstd, spare);
        }
        spare
            .par_chunks_mut(block)
            .enumerate()
            .with_min_len(min_blocks(block))
            .map(|(index, dx)| {
                let view = BackwardBlock { dy: dy_view, normalized, slope, gamma, shape: s };
                wide(
                    #[inline(always)]
                    || backward_block(&view, index, saved.rstd[index], dx),
                )
            })
            .collect()
    });
    // SAFETY: both loops cut the buffer into chunks that cover it, and each task's first pass
    // writes every element of its chunk.
    let dx = unsafe { dx.into_vec() };
    let mut dgamma = vec![0.0; s.channels];
    let mut dbeta = vec![0.0; s.channels];
    let mut dshift =
        vec![0.0; if s.addend == AddendKind::PerChannel { s.batch * s.channels } else { 0 }];
    for (index, part) in partials.iter().enumerate() {
        // blocks: one part per (sequence, group); the other loops: one per sequence
        let (b, c0) = match s.loops() {
            Loops::Blocks => (index / s.groups, (index % s.groups) * per),
            _ => (index, 0),
        };
        for (ci, (dg, db)) in part.dgamma.iter().zip(&part.dbeta).enumerate() {
            dgamma[c0 + ci] += dg;
            dbeta[c0 + ci] += db;
        }
        for (ci, &v) in part.dshift.iter().enumerate() {
            dshift[b * s.channels + c0 + ci] = v;
        }
    }
    let host =
        |v: Vec<f64>, shape: &[usize]| new_flex(v.into_iter().map(E::from_f64).collect(), shape);
    let addend = match s.addend {
        AddendKind::Nothing => None,
        AddendKind::PerChannel => Some(host(dshift, &[s.batch, s.channels])),
        // added after everything else: its gradient is the output's
        AddendKind::Full => Some(grad.clone()),
    };
    InputGradients {
        x: s.tensor(dx),
        gamma: host(dgamma, &[s.channels]),
        beta: host(dbeta, &[s.channels]),
        addend,
    }
}

fn norm_shape(x: &FlexTensor, addend: Option<&FlexTensor>, settings: NormSettings) -> NormShape {
    let NormSettings { groups, epsilon, activation, layout } = settings;
    let [batch, channels, length] = dims3(x.layout().shape(), "group_norm_act");
    assert!(
        groups > 0 && channels % groups == 0,
        "group_norm_act: {channels} channels do not split into {groups} groups"
    );
    let addend = match addend.map(|t| t.layout().shape().clone()) {
        None => AddendKind::Nothing,
        Some(shape) if shape.as_slice() == [batch, channels] => AddendKind::PerChannel,
        Some(shape) if shape.as_slice() == [batch, channels, length] => AddendKind::Full,
        Some(shape) => panic!(
            "group_norm_act: the addend's shape {shape:?} is neither [{batch}, {channels}] nor \
             [{batch}, {channels}, {length}]"
        ),
    };
    NormShape { batch, channels, length, groups, epsilon, activation, layout, addend }
}

/// The flex tensors of one normalization: its input, gamma and beta, and what it adds to the
/// activation's output.
struct Inputs<'a> {
    x: &'a FlexTensor,
    gamma: &'a FlexTensor,
    beta: &'a FlexTensor,
    addend: Option<&'a FlexTensor>,
}

fn run_forward(inputs: Inputs, s: NormShape, keep: bool) -> (FlexTensor, Option<Saved>) {
    let Inputs { x, gamma, beta, addend } = inputs;
    let dims = [s.batch, s.channels, s.length];
    macro_rules! typed {
        ($e:ty) => {{
            let f = forward_host::<$e>(x, (gamma, beta), addend, s, keep);
            let saved = keep.then(|| Saved {
                normalized: new_flex(f.normalized, &dims),
                slope: s.activation.map(|_| new_flex(f.slope, &dims)),
                rstd: f.rstd,
                gamma: gamma.clone(),
                shape: s,
            });
            (s.tensor(f.output), saved)
        }};
    }
    match x.dtype() {
        DType::F32 => typed!(f32),
        DType::F64 => typed!(f64),
        other => unsupported("group_norm_act", other),
    }
}

impl GroupNormBackend for Flex {
    fn group_norm_act(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        settings: NormSettings,
    ) -> FlexTensor {
        let s = norm_shape(&x, None, settings);
        run_forward(Inputs { x: &x, gamma: &gamma, beta: &beta, addend: None }, s, false).0
    }
    fn group_norm_act_add(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        addend: FlexTensor,
        settings: NormSettings,
    ) -> FlexTensor {
        let s = norm_shape(&x, Some(&addend), settings);
        let inputs = Inputs { x: &x, gamma: &gamma, beta: &beta, addend: Some(&addend) };
        run_forward(inputs, s, false).0
    }
}

/// The gradients of `saved`'s normalization from the output's gradient `grad`.
fn input_gradients(grad: &FlexTensor, saved: &Saved) -> InputGradients {
    match grad.dtype() {
        DType::F32 => backward_host::<f32>(grad, saved),
        DType::F64 => backward_host::<f64>(grad, saved),
        other => unsupported("group_norm_act backward", other),
    }
}

/// The backward of a normalization without an addend (three parents) ...
#[derive(Debug)]
struct GroupNormBackward;

/// ... and with one (four).
#[derive(Debug)]
struct GroupNormAddBackward;

impl Backward<Flex, 3> for GroupNormBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let g = input_gradients(&grad, &ops.state);
        let [x, gamma, beta] = ops.parents;
        for (parent, value) in [(x, g.x), (gamma, g.gamma), (beta, g.beta)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl Backward<Flex, 4> for GroupNormAddBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let g = input_gradients(&grad, &ops.state);
        let addend = g.addend.expect("a normalization with an addend has its gradient");
        let [x, gamma, beta, added] = ops.parents;
        for (parent, value) in [(x, g.x), (gamma, g.gamma), (beta, g.beta), (added, addend)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl<C: CheckpointStrategy> GroupNormBackend for Autodiff<Flex, C> {
    fn group_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        let (gamma, gamma_node) = gamma.into_parts();
        let (beta, beta_node) = beta.into_parts();
        let s = norm_shape(&x, None, settings);
        let inputs = Inputs { x: &x, gamma: &gamma, beta: &beta, addend: None };
        record::<C, 3>(GroupNormBackward, [x_node, gamma_node, beta_node], inputs, s)
    }
    fn group_norm_act_add(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        addend: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        let (gamma, gamma_node) = gamma.into_parts();
        let (beta, beta_node) = beta.into_parts();
        let (addend, addend_node) = addend.into_parts();
        let s = norm_shape(&x, Some(&addend), settings);
        let inputs = Inputs { x: &x, gamma: &gamma, beta: &beta, addend: Some(&addend) };
        let nodes = [x_node, gamma_node, beta_node, addend_node];
        record::<C, 4>(GroupNormAddBackward, nodes, inputs, s)
    }
}

/// The forward of `inputs` as a graph node of `backward` over the inputs' `nodes`, keeping what
/// the backward needs where the graph tracks it.
fn record<C: CheckpointStrategy, const N: usize>(
    backward: impl Backward<Flex, N, State = Saved>,
    nodes: [NodeGuard; N],
    inputs: Inputs,
    s: NormShape,
) -> FloatTensor<Autodiff<Flex, C>> {
    match backward.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (output, saved) = run_forward(inputs, s, true);
            prep.finish(saved.expect("kept for the backward"), output)
        }
        OpsKind::UnTracked(prep) => prep.finish(run_forward(inputs, s, false).0),
    }
}

/// `norm` applied to `x` (`[batch, channels, time]`), then `activation`: the custom operation
/// on flex for affine norms, burn's GroupNorm and [`Activation::apply`] elsewhere.
pub fn group_norm_act(norm: &GroupNorm, x: Tensor<3>, activation: Option<Activation>) -> Tensor<3> {
    group_norm_act_stored(norm, x, activation, Layout::ChannelMajor, None)
}

/// [`group_norm_act`] whose output, and the input's gradient, are stored channels last (on
/// flex): `[batch, channels, time]` views of `[batch, time, channels]` values, which a
/// channels-last map reshapes and a convolution's unfolding reads without a transposition.
pub fn group_norm_act_channels_last(
    norm: &GroupNorm,
    x: Tensor<3>,
    activation: Option<Activation>,
) -> Tensor<3> {
    group_norm_act_stored(norm, x, activation, Layout::ChannelsLast, None)
}

/// What [`group_norm_act_add`] adds to the activation's output.
pub enum Addend {
    /// `[batch, channels]`: one value per sequence and channel, the same at every step.
    PerChannel(Tensor<2>),
    /// `[batch, channels, time]` (any strides): a residual.
    Full(Tensor<3>),
}

impl Addend {
    /// `y + self`, in burn ops.
    fn add_to(self, y: Tensor<3>) -> Tensor<3> {
        match self {
            Addend::PerChannel(values) => y + values.unsqueeze_dim::<3>(2),
            Addend::Full(residual) => y + residual,
        }
    }
    /// Whether the custom operation reads it: a flex tensor of `x`'s dtype.
    fn native_like(&self, x: &Tensor<3>) -> bool {
        match self {
            Addend::PerChannel(t) => native(t) && t.dtype() == x.dtype(),
            Addend::Full(t) => native(t) && t.dtype() == x.dtype(),
        }
    }
}

/// [`group_norm_act_channels_last`] followed by adding `addend`, in one pass each way on flex:
/// a residual block's conditioning or skip connection, added while the values are in cache.
pub fn group_norm_act_add(
    norm: &GroupNorm,
    x: Tensor<3>,
    activation: Option<Activation>,
    addend: Addend,
) -> Tensor<3> {
    group_norm_act_stored(norm, x, activation, Layout::ChannelsLast, Some(addend))
}

fn group_norm_act_stored(
    norm: &GroupNorm,
    x: Tensor<3>,
    activation: Option<Activation>,
    layout: Layout,
    addend: Option<Addend>,
) -> Tensor<3> {
    let custom = native(&x) && addend.as_ref().is_none_or(|a| a.native_like(&x));
    let (Some(gamma), Some(beta), true) = (&norm.gamma, &norm.beta, custom) else {
        let y = composite(norm, x, activation);
        return match addend {
            Some(addend) => addend.add_to(y),
            None => y,
        };
    };
    let settings =
        NormSettings { groups: norm.num_groups, epsilon: norm.epsilon, activation, layout };
    let (x, gamma, beta) =
        (x.into_dispatch(), gamma.val().into_dispatch(), beta.val().into_dispatch());
    Tensor::from_dispatch(match addend {
        None => <Dispatch as GroupNormBackend>::group_norm_act(x, gamma, beta, settings),
        Some(Addend::PerChannel(t)) => <Dispatch as GroupNormBackend>::group_norm_act_add(
            x,
            gamma,
            beta,
            t.into_dispatch(),
            settings,
        ),
        Some(Addend::Full(t)) => <Dispatch as GroupNormBackend>::group_norm_act_add(
            x,
            gamma,
            beta,
            t.into_dispatch(),
            settings,
        ),
    })
}

/// [`group_norm_act`] in burn ops.
pub fn composite(norm: &GroupNorm, x: Tensor<3>, activation: Option<Activation>) -> Tensor<3> {
    let y = norm.forward(x);
    match activation {
        Some(kind) => kind.apply(y),
        None => y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};
    use crate::kernels::LAYOUTS;
    use burn::module::Param;
    use burn::nn::GroupNormConfig;

    fn norm(channels: usize, groups: usize, device: &crate::backend::Device) -> GroupNorm {
        let mut norm = GroupNormConfig::new(groups, channels).init(device);
        let gamma: Vec<f32> = (0..channels).map(|c| 0.5 + 0.1 * c as f32).collect();
        let beta: Vec<f32> = (0..channels).map(|c| 0.2 - 0.05 * c as f32).collect();
        norm.gamma = Some(Param::from_tensor(tensor(gamma, [channels], device)));
        norm.beta = Some(Param::from_tensor(tensor(beta, [channels], device)));
        norm
    }

    /// Values and the gradients of input, gamma and beta agree with burn's GroupNorm and each
    /// activation, for a channel-major input and a transposed (time-major) view, each stored
    /// in both layouts, with sequences of one step (an MLP's features), rows shorter than the
    /// sums' lanes, rows that fill them with a remainder, and (300) more pixels than the
    /// channels-last sums take before a flush; with 8 channels (a count the channels-last loops
    /// are compiled for) and 12 (read at run time).
    #[test]
    fn fused_op_equals_burns_group_norm_and_mish() {
        for (length, channels, groups) in
            [(1, 8, 4), (1, 12, 4), (7, 8, 4), (19, 8, 4), (300, 8, 4), (19, 12, 4), (300, 12, 4)]
        {
            fused_op_equals_burns_group_norm(length, channels, groups);
        }
    }

    /// What the test adds after the activation: nothing, one value per sequence and channel,
    /// or a residual, contiguous or read through a transposed view.
    #[derive(Clone, Copy, Debug, PartialEq)]
    enum AddendCase {
        Nothing,
        PerChannel,
        Residual,
        TransposedResidual,
    }

    fn fused_op_equals_burns_group_norm(length: usize, channels: usize, groups: usize) {
        let device = cpu().autodiff();
        let batch = 3;
        let elements = batch * channels * length;
        let host: Vec<f32> = (0..elements).map(|i| ((i * 7919) % 31) as f32 / 5.0 - 3.0).collect();
        let weight: Vec<f32> = (0..elements).map(|i| ((i * 13) % 11) as f32 / 3.0 - 1.5).collect();
        let added: Vec<f32> = (0..elements).map(|i| ((i * 17) % 7) as f32 / 2.0 - 1.0).collect();
        let kinds = [
            Some(Activation::Mish),
            None,
            Some(Activation::Relu),
            Some(Activation::Silu),
            Some(Activation::Tanh),
            Some(Activation::Softplus),
        ];
        let cases = [
            AddendCase::Nothing,
            AddendCase::PerChannel,
            AddendCase::Residual,
            AddendCase::TransposedResidual,
        ];
        for (activation, case) in kinds.into_iter().flat_map(|k| cases.map(|c| (k, c))) {
            for (transposed, layout) in
                [false, true].into_iter().flat_map(|t| LAYOUTS.map(|l| (t, l)))
            {
                let run = |fused: bool| {
                    let norm = norm(channels, groups, &device);
                    let leaf = if transposed {
                        tensor(host.clone(), [batch, length, channels], &device).require_grad()
                    } else {
                        tensor(host.clone(), [batch, channels, length], &device).require_grad()
                    };
                    let x = if transposed { leaf.clone().swap_dims(1, 2) } else { leaf.clone() };
                    let (addend, addend_leaf) = match case {
                        AddendCase::Nothing => (None, (None, None)),
                        AddendCase::PerChannel => {
                            let t = tensor(
                                added[..batch * channels].to_vec(),
                                [batch, channels],
                                &device,
                            )
                            .require_grad();
                            (Some(Addend::PerChannel(t.clone())), (Some(t), None))
                        }
                        AddendCase::Residual => {
                            let t = tensor(added.clone(), [batch, channels, length], &device)
                                .require_grad();
                            (Some(Addend::Full(t.clone())), (None, Some(t)))
                        }
                        AddendCase::TransposedResidual => {
                            let t = tensor(added.clone(), [batch, length, channels], &device)
                                .require_grad();
                            (Some(Addend::Full(t.clone().swap_dims(1, 2))), (None, Some(t)))
                        }
                    };
                    let y = if fused {
                        group_norm_act_stored(&norm, x, activation, layout, addend)
                    } else {
                        let y = composite(&norm, x, activation);
                        match addend {
                            Some(addend) => addend.add_to(y),
                            None => y,
                        }
                    };
                    let loss = (y.clone()
                        * tensor(weight.clone(), [batch, channels, length], &device))
                    .sum();
                    let grads = loss.backward();
                    let gamma = norm.gamma.as_ref().unwrap().val().grad(&grads).unwrap();
                    let beta = norm.beta.as_ref().unwrap().val().grad(&grads).unwrap();
                    let addend = match addend_leaf {
                        (Some(t), _) => to_vec(t.grad(&grads).unwrap()),
                        (_, Some(t)) => to_vec(t.grad(&grads).unwrap()),
                        _ => Vec::new(),
                    };
                    [
                        to_vec(y),
                        to_vec(leaf.grad(&grads).unwrap()),
                        to_vec(gamma),
                        to_vec(beta),
                        addend,
                    ]
                };
                let (fast, slow) = (run(true), run(false));
                let what = ["value", "input gradient", "gamma gradient", "beta gradient", "addend"];
                for (k, what) in what.iter().enumerate() {
                    assert_eq!(fast[k].len(), slow[k].len(), "{what}");
                    for (a, b) in fast[k].iter().zip(&slow[k]) {
                        assert!(
                            (a - b).abs() <= 2e-5 * b.abs().max(1.0),
                            "{what} ({activation:?}, {case:?}, transposed {transposed}, \
                             {layout:?}, length {length}, {channels} channels): {a} vs {b}"
                        );
                    }
                }
            }
        }
    }
}
