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
//! The output (and the input's gradient) can be stored channels last ([`Layout`],
//! [`group_norm_act_channels_last`]), for maps that stay channels last from one convolution to
//! the next. That path runs one sequence per task over its `[length, channels]` values: the
//! statistics are per-channel sums over the pixels (lanes over the channels, flushed to f64),
//! and the normalization and the backward's closed form run over each pixel's channels, so no
//! pass transposes the map. Its loops are compiled for 8, 16, 32 and 64 channels (other counts
//! run them with the count read at run time), and what they read per channel or accumulate is
//! a local row ([`ChannelRow`]): an array the compiler keeps in registers and knows aliases
//! nothing the loop writes, so the unrolled loops vectorize. Sequences of one step (an MLP's
//! features `[batch, width, 1]`, whose two layouts are the same values) run that path too,
//! group by group over contiguous channels.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::nn::GroupNorm;
use burn::tensor::DType;
use rayon::prelude::*;

use super::{HostFloat, Layout, Strided, dims3, native, new_flex, unsupported, wide, with_strided};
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

/// The custom operation: `y = act(gamma * normalize(x) + beta)` over `[batch, channels, time]`
/// (any strides), with `act` the activation or the identity; `y` (and, in the backward, the
/// input's gradient) is stored in `layout`: contiguous, or a view of contiguous `[batch, time,
/// channels]` values.
#[backend_extension(Flex, Autodiff)]
pub trait GroupNormBackend: Backend {
    fn group_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
        activation: Option<Activation>,
        layout: Layout,
    ) -> FloatTensor<Self>;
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

/// What one block of the backward reads.
struct BackwardBlock<'a, E> {
    dy: &'a Strided<'a, E>,
    normalized: &'a [E],
    slope: Option<&'a [E]>,
    gamma: &'a [E],
    shape: NormShape,
}

/// The input gradient of one (sequence, group) block into `dx`; returns the block's
/// `(Σ dy n, Σ dy)` per channel (the gamma and beta gradients' parts).
#[inline(always)]
fn backward_block<E: HostFloat>(
    view: &BackwardBlock<E>,
    index: usize,
    rstd: f64,
    dx: &mut [E],
) -> (Vec<f64>, Vec<f64>) {
    let s = view.shape;
    let (per, l, block) = (s.per_group(), s.length, s.block());
    let (b, g) = (index / s.groups, index % s.groups);
    let (c0, base) = (g * per, index * block);
    let normalized = &view.normalized[base..base + block];
    let (mut dgamma, mut dbeta) = (vec![0.0; per], vec![0.0; per]);
    let (mut sum_dn, mut sum_dn_n) = (0.0, 0.0);
    // dx holds dy (after the activation's slope) until the last pass
    for ci in 0..per {
        let row = ci * l..(ci + 1) * l;
        let dy = &mut dx[row.clone()];
        view.dy.row(b, c0 + ci, dy);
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
    (dgamma, dbeta)
}

/// What one block of the forward reads.
struct ForwardBlock<'a, E> {
    x: &'a Strided<'a, E>,
    gamma: &'a [E],
    beta: &'a [E],
    shape: NormShape,
}

/// One (sequence, group) block of the forward into `output`; with `normalized` and `slope`
/// also what the backward needs. Returns the block's reciprocal standard deviation.
#[inline(always)]
fn forward_block<E: HostFloat>(
    view: &ForwardBlock<E>,
    index: usize,
    output: &mut [E],
    normalized: Option<&mut [E]>,
    slope: Option<&mut [E]>,
) -> f64 {
    let ForwardBlock { x, gamma, beta, shape: s } = *view;
    let (b, g) = (index / s.groups, index % s.groups);
    let (per, l) = (s.per_group(), s.length);
    let c0 = g * per;
    for ci in 0..per {
        x.row(b, c0 + ci, &mut output[ci * l..(ci + 1) * l]);
    }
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
                normalized[i] = n;
            }
            output[i] = n * scale + shift;
        }
    }
    if let Some(kind) = s.activation {
        super::activate_slice(kind, output, slope);
    }
    rstd
}

/// The fewest blocks one thread takes: about 32 K elements, so that a small normalization (a
/// batch-16 MLP layer is 256 blocks of 64) runs on one thread instead of paying a wake-up per
/// block.
fn min_blocks(block: usize) -> usize {
    (1 << 15) / block.max(1)
}

fn forward_host<E: HostFloat>(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    s: NormShape,
    keep: bool,
) -> Forward<E> {
    let (gamma, beta) = (gamma.to_contiguous(), beta.to_contiguous());
    let (gamma, beta): (&[E], &[E]) = (gamma.as_slice().unwrap(), beta.as_slice().unwrap());
    let total = s.batch * s.channels * s.length;
    let mut output = vec![E::default(); total];
    let mut normalized = vec![E::default(); if keep { total } else { 0 }];
    let mut slope = vec![E::default(); if keep && s.activation.is_some() { total } else { 0 }];
    let block = s.block();
    let rstd = with_strided::<E, _>(x, |view| {
        let block_view = ForwardBlock { x: view, gamma, beta, shape: s };
        if s.loops() != Loops::Blocks {
            return forward_sequences(&block_view, &mut output, &mut normalized, &mut slope);
        }
        let blocks = output.par_chunks_mut(block).enumerate().with_min_len(min_blocks(block));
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
                .zip(normalized.par_chunks_mut(block))
                .map(|((i, out), n)| {
                    wide(
                        #[inline(always)]
                        || forward_block(&block_view, i, out, Some(n), None),
                    )
                })
                .collect(),
            (true, true) => blocks
                .zip(normalized.par_chunks_mut(block))
                .zip(slope.par_chunks_mut(block))
                .map(|(((i, out), n), d)| {
                    wide(
                        #[inline(always)]
                        || forward_block(&block_view, i, out, Some(n), Some(d)),
                    )
                })
                .collect(),
        }
    });
    Forward { output, normalized, slope, rstd }
}

/// `buffer` cut into `count` chunks of `len`, or `count` times `None` when it is empty (not
/// kept).
fn chunks_or_none<E>(buffer: &mut [E], len: usize, count: usize) -> Vec<Option<&mut [E]>> {
    if buffer.is_empty() {
        (0..count).map(|_| None).collect()
    } else {
        buffer.chunks_mut(len).map(Some).collect()
    }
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
    image: &mut [E],
    normalized: Option<&mut [E]>,
    slope: Option<&mut [E]>,
) -> Vec<f64> {
    let ForwardBlock { x, gamma, beta, shape: s } = *view;
    let c = if C == 0 { s.channels } else { C };
    let count = s.block() as f64;
    let chunk = c * PIXELS_PER_FLUSH;
    let (mut sums, mut lanes) = (vec![0.0f64; c], ChannelRow::<E, C>::zeros(c));
    let lanes = &mut lanes.values()[..c];
    for (chunk_index, pixels) in image.chunks_mut(chunk).enumerate() {
        for (t, pixel) in pixels.chunks_exact_mut(c).enumerate() {
            x.column(b, chunk_index * PIXELS_PER_FLUSH + t, pixel);
            lanes.iter_mut().zip(&*pixel).for_each(|(l, &v)| *l += v);
        }
        flush(&mut sums, lanes);
    }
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
    for pixels in image.chunks_mut(chunk) {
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
                kept.next().expect("as many pixels as the image").copy_from_slice(norm);
            }
        }
        if let Some(kind) = s.activation {
            let slope = slope.as_mut().map(|d| d.next().expect("as many chunks as the image"));
            super::activate_slice(kind, pixels, slope);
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
    image: &mut [E],
    normalized: Option<&mut [E]>,
    slope: Option<&mut [E]>,
) -> Vec<f64> {
    let ForwardBlock { x, gamma, beta, shape: s } = *view;
    let per = s.per_group();
    x.column(b, 0, image);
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
                        *n = (*v - mean) * r;
                        *v = *n * g + b;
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
    rstd
}

/// The forward of the [`Loops::Pixels`] and [`Loops::Features`] loops, one sequence per task
/// (the pixel loops compiled for the shape's channel count). Returns the reciprocal standard
/// deviations in (sequence, group) order.
fn forward_sequences<E: HostFloat>(
    view: &ForwardBlock<E>,
    output: &mut [E],
    normalized: &mut [E],
    slope: &mut [E],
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
/// rows ([`ChannelRow`]). Returns `(Σ dy n, Σ dy)` per channel.
#[inline(always)]
fn backward_sequence_channels_last<E: HostFloat, const C: usize>(
    view: &BackwardBlock<E>,
    b: usize,
    rstd: &[f64],
    dx: &mut [E],
) -> (Vec<f64>, Vec<f64>) {
    let s = view.shape;
    let c = if C == 0 { s.channels } else { C };
    let (per, image, chunk) = (s.per_group(), s.image(), c * PIXELS_PER_FLUSH);
    let normalized = &view.normalized[b * image..(b + 1) * image];
    let slope = view.slope.map(|d| &d[b * image..(b + 1) * image]);
    let (mut dbeta, mut dgamma) = (vec![0.0f64; c], vec![0.0f64; c]);
    let (mut lanes_dy, mut lanes_dy_n) =
        (ChannelRow::<E, C>::zeros(c), ChannelRow::<E, C>::zeros(c));
    let (lanes_dy, lanes_dy_n) = (&mut lanes_dy.values()[..c], &mut lanes_dy_n.values()[..c]);
    let mut value = ChannelRow::<E, C>::zeros(c);
    let value = &mut value.values()[..c];
    for (chunk_index, (pixels, n)) in dx.chunks_mut(chunk).zip(normalized.chunks(chunk)).enumerate()
    {
        let first = chunk_index * PIXELS_PER_FLUSH;
        let slope = slope.map(|d| &d[first * c..first * c + pixels.len()]);
        for (t, (pixel, n)) in pixels.chunks_exact_mut(c).zip(n.chunks_exact(c)).enumerate() {
            view.dy.column(b, first + t, value);
            if let Some(slope) = slope {
                let k = &slope[t * c..(t + 1) * c];
                value.iter_mut().zip(k).for_each(|(d, &k)| *d = *d * k);
            }
            for k in 0..c {
                lanes_dy[k] += value[k];
                lanes_dy_n[k] += value[k] * n[k];
            }
            pixel.copy_from_slice(value);
        }
        flush(&mut dbeta, lanes_dy);
        flush(&mut dgamma, lanes_dy_n);
    }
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
    (dgamma, dbeta)
}

/// The backward of sequence `b` of one step (`dx` its channels), group by group. Returns
/// `(dy n, dy)` per channel.
#[inline(always)]
fn backward_features<E: HostFloat>(
    view: &BackwardBlock<E>,
    b: usize,
    rstd: &[f64],
    dx: &mut [E],
) -> (Vec<f64>, Vec<f64>) {
    let s = view.shape;
    let (c, per) = (s.channels, s.per_group());
    let normalized = &view.normalized[b * c..(b + 1) * c];
    view.dy.column(b, 0, dx);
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
    (dgamma, dbeta)
}

/// The backward of the [`Loops::Pixels`] and [`Loops::Features`] loops, one sequence per task;
/// returns each sequence's `(Σ dy n, Σ dy)` per channel, in order.
fn backward_sequences<E: HostFloat>(
    view: &BackwardBlock<E>,
    rstd: &[f64],
    dx: &mut [E],
) -> Vec<(Vec<f64>, Vec<f64>)> {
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

/// Gradients of the input, gamma and beta from the gradient of the output.
fn backward_host<E: HostFloat>(
    grad: &FlexTensor,
    saved: &Saved,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let s = saved.shape;
    let (per, l, block) = (s.per_group(), s.length, s.block());
    let normalized: &[E] = saved.normalized.as_slice().unwrap();
    let slope: Option<&[E]> = saved.slope.as_ref().map(|t| t.as_slice().unwrap());
    let gamma = saved.gamma.to_contiguous();
    let gamma: &[E] = gamma.as_slice().unwrap();
    let mut dx = vec![E::default(); s.batch * s.channels * l];
    // per block: (sum dy * n, sum dy) for each of its channels
    let partials: Vec<(Vec<f64>, Vec<f64>)> = with_strided::<E, _>(grad, |dy_view| {
        if s.loops() != Loops::Blocks {
            let view = BackwardBlock { dy: dy_view, normalized, slope, gamma, shape: s };
            return backward_sequences(&view, &saved.rstd, &mut dx);
        }
        dx.par_chunks_mut(block)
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
    let mut dgamma = vec![0.0; s.channels];
    let mut dbeta = vec![0.0; s.channels];
    for (index, (dg, db)) in partials.iter().enumerate() {
        // blocks: one part per (sequence, group); the other loops: one per sequence
        let c0 = if s.loops() == Loops::Blocks { (index % s.groups) * per } else { 0 };
        let per = dg.len();
        for ci in 0..per {
            dgamma[c0 + ci] += dg[ci];
            dbeta[c0 + ci] += db[ci];
        }
    }
    let host = |v: Vec<f64>| new_flex(v.into_iter().map(E::from_f64).collect(), &[s.channels]);
    (s.tensor(dx), host(dgamma), host(dbeta))
}

fn norm_shape(
    x: &FlexTensor,
    groups: usize,
    epsilon: f64,
    activation: Option<Activation>,
    layout: Layout,
) -> NormShape {
    let [batch, channels, length] = dims3(x.layout().shape(), "group_norm_act");
    assert!(
        groups > 0 && channels % groups == 0,
        "group_norm_act: {channels} channels do not split into {groups} groups"
    );
    NormShape { batch, channels, length, groups, epsilon, activation, layout }
}

fn run_forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    s: NormShape,
    keep: bool,
) -> (FlexTensor, Option<Saved>) {
    let dims = [s.batch, s.channels, s.length];
    macro_rules! typed {
        ($e:ty) => {{
            let f = forward_host::<$e>(x, gamma, beta, s, keep);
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
        groups: usize,
        epsilon: f64,
        activation: Option<Activation>,
        layout: Layout,
    ) -> FlexTensor {
        let s = norm_shape(&x, groups, epsilon, activation, layout);
        run_forward(&x, &gamma, &beta, s, false).0
    }
}

#[derive(Debug)]
struct GroupNormBackward;

impl Backward<Flex, 3> for GroupNormBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let saved = ops.state;
        let (dx, dgamma, dbeta) = match grad.dtype() {
            DType::F32 => backward_host::<f32>(&grad, &saved),
            DType::F64 => backward_host::<f64>(&grad, &saved),
            other => unsupported("group_norm_act backward", other),
        };
        let [x, gamma, beta] = ops.parents;
        for (parent, value) in [(x, dx), (gamma, dgamma), (beta, dbeta)] {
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
        groups: usize,
        epsilon: f64,
        activation: Option<Activation>,
        layout: Layout,
    ) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        let (gamma, gamma_node) = gamma.into_parts();
        let (beta, beta_node) = beta.into_parts();
        let s = norm_shape(&x, groups, epsilon, activation, layout);
        let prep = GroupNormBackward.prepare::<C>([x_node, gamma_node, beta_node]);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (output, saved) = run_forward(&x, &gamma, &beta, s, true);
                prep.finish(saved.expect("kept for the backward"), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(run_forward(&x, &gamma, &beta, s, false).0),
        }
    }
}

/// `norm` applied to `x` (`[batch, channels, time]`), then `activation`: the custom operation
/// on flex for affine norms, burn's GroupNorm and [`Activation::apply`] elsewhere.
pub fn group_norm_act(norm: &GroupNorm, x: Tensor<3>, activation: Option<Activation>) -> Tensor<3> {
    group_norm_act_stored(norm, x, activation, Layout::ChannelMajor)
}

/// [`group_norm_act`] whose output, and the input's gradient, are stored channels last (on
/// flex): `[batch, channels, time]` views of `[batch, time, channels]` values, which a
/// channels-last map reshapes and a convolution's unfolding reads without a transposition.
pub fn group_norm_act_channels_last(
    norm: &GroupNorm,
    x: Tensor<3>,
    activation: Option<Activation>,
) -> Tensor<3> {
    group_norm_act_stored(norm, x, activation, Layout::ChannelsLast)
}

fn group_norm_act_stored(
    norm: &GroupNorm,
    x: Tensor<3>,
    activation: Option<Activation>,
    layout: Layout,
) -> Tensor<3> {
    let (Some(gamma), Some(beta)) = (&norm.gamma, &norm.beta) else {
        return composite(norm, x, activation);
    };
    if !native(&x) {
        return composite(norm, x, activation);
    }
    Tensor::from_dispatch(<Dispatch as GroupNormBackend>::group_norm_act(
        x.into_dispatch(),
        gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        norm.num_groups,
        norm.epsilon,
        activation,
        layout,
    ))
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

    fn fused_op_equals_burns_group_norm(length: usize, channels: usize, groups: usize) {
        let device = cpu().autodiff();
        let batch = 3;
        let host: Vec<f32> =
            (0..batch * channels * length).map(|i| ((i * 7919) % 31) as f32 / 5.0 - 3.0).collect();
        let weight: Vec<f32> =
            (0..batch * channels * length).map(|i| ((i * 13) % 11) as f32 / 3.0 - 1.5).collect();
        let kinds = [
            Some(Activation::Mish),
            None,
            Some(Activation::Relu),
            Some(Activation::Silu),
            Some(Activation::Tanh),
            Some(Activation::Softplus),
        ];
        for activation in kinds {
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
                    let y = if fused {
                        group_norm_act_stored(&norm, x, activation, layout)
                    } else {
                        composite(&norm, x, activation)
                    };
                    let loss = (y.clone()
                        * tensor(weight.clone(), [batch, channels, length], &device))
                    .sum();
                    let grads = loss.backward();
                    let gamma = norm.gamma.as_ref().unwrap().val().grad(&grads).unwrap();
                    let beta = norm.beta.as_ref().unwrap().val().grad(&grads).unwrap();
                    [to_vec(y), to_vec(leaf.grad(&grads).unwrap()), to_vec(gamma), to_vec(beta)]
                };
                let (fast, slow) = (run(true), run(false));
                for (k, what) in ["value", "input gradient", "gamma gradient", "beta gradient"]
                    .iter()
                    .enumerate()
                {
                    for (a, b) in fast[k].iter().zip(&slow[k]) {
                        assert!(
                            (a - b).abs() <= 2e-5 * b.abs().max(1.0),
                            "{what} ({activation:?}, transposed {transposed}, {layout:?}, \
                             length {length}, {channels} channels): {a} vs {b}"
                        );
                    }
                }
            }
        }
    }
}
