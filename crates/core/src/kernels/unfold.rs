//! Unfolding (im2col) of 1D sequences and 2D images as custom backend operations.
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
//!
//! The 2D unfolding ([`unfold_2d`], for the map encoders' convolutions) is the same operation
//! over an image `[batch, channels, height, width]` (burn's layout for `conv2d`, any strides):
//! window `(y, x)` covers the
//! `kernel[0] x kernel[1]` pixels from `(y * stride[0] - pad[0], x * stride[1] - pad[1])`, and
//! column `(i * kernel[1] + j) * channels + c` is channel `c` of its pixel `(i, j)`. Both run on
//! one host implementation: a sequence is an image of height 1. burn's own `conv2d` on the CPU
//! is a direct convolution; through the unfolding and one product the map encoder of a TRACE
//! training step ran in half the time (bench/RESULTS.md). The adjoint writes the layout the
//! image is stored in (`Windows2d::layout`), so a channels-last map gets its gradient back
//! channels last, with no transposition.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::{HostFloat, Layout, TaskBuffer, dims3, native, new_flex, unsupported, wide, zeroed};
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
}

impl From<UnfoldShape> for Windows2d {
    /// A sequence as an image of height 1.
    fn from(s: UnfoldShape) -> Self {
        Windows2d {
            batch: s.batch,
            height: 1,
            width: s.length,
            channels: s.channels,
            kernel: [1, s.kernel],
            stride: [1, s.stride],
            pad_before: [0, s.pad()],
            pad_after: [0, s.pad()],
            layout: Layout::ChannelsLast,
        }
    }
}

/// Sizes of one 2D unfolding: the input `[batch, channels, height, width]`, the
/// window, its stride and the zero padding before and after each axis (rows, columns).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Windows2d {
    pub batch: usize,
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub pad_before: [usize; 2],
    pub pad_after: [usize; 2],
    /// The memory layout of the image, which the adjoint ([`UnfoldBackend::fold_2d`]) writes
    /// too. The unfolding reads any layout; this only saves the adjoint's gradient a
    /// transposition on the way back to a channels-last image (a `[batch, height, width,
    /// channels]` tensor viewed as `[batch, channels, height, width]`).
    pub layout: Layout,
}

impl Windows2d {
    /// Windows along each axis: `(size + pads - kernel) / stride + 1`.
    pub fn size_out(&self) -> [usize; 2] {
        let axis = |size: usize, a: usize| {
            (size + self.pad_before[a] + self.pad_after[a] - self.kernel[a]) / self.stride[a] + 1
        };
        [axis(self.height, 0), axis(self.width, 1)]
    }
    /// Windows per image.
    pub fn windows(&self) -> usize {
        let [rows, cols] = self.size_out();
        rows * cols
    }
    /// Columns of the unfolded matrix.
    pub fn columns(&self) -> usize {
        self.kernel[0] * self.kernel[1] * self.channels
    }
    /// Input row (`axis` 0) or column (1) read by window `o` at tap `j`, if inside the image.
    fn source(&self, axis: usize, o: usize, j: usize) -> Option<usize> {
        let size = [self.height, self.width][axis];
        (o * self.stride[axis] + j).checked_sub(self.pad_before[axis]).filter(|&i| i < size)
    }
}

/// Reads an image through its layout: pixel `[b, y, x]` is the channels at
/// `offset + b*s0 + y*s1 + x*s2 + c*s3` (`strides` in pixel order: batch, row, column, channel),
/// so permuted views need no copy. The rank-4 counterpart of `kernels::Strided`, whose rows are
/// a rank-3 tensor's last axis; here the channel axis is read wherever it lies.
pub(super) struct Pixels<'a, E> {
    pub(super) storage: &'a [E],
    offset: usize,
    pub(super) strides: [usize; 4],
}

impl<E: HostFloat> Pixels<'_, E> {
    /// Where pixel `[b, y, x]`'s first channel is.
    #[inline(always)]
    pub(super) fn at(&self, b: usize, y: usize, x: usize) -> usize {
        let [s0, s1, s2, _] = self.strides;
        self.offset + b * s0 + y * s1 + x * s2
    }

    /// The channels of pixel `[b, y, x]` into `out`.
    #[inline(always)]
    fn read(&self, b: usize, y: usize, x: usize, out: &mut [MaybeUninit<E>]) {
        let start = self.at(b, y, x);
        if self.strides[3] == 1 {
            out.write_copy_of_slice(&self.storage[start..start + out.len()]);
        } else {
            for (c, o) in out.iter_mut().enumerate() {
                *o = MaybeUninit::new(self.storage[start + c * self.strides[3]]);
            }
        }
    }
}

/// Runs `f` on a pixel view of `x`, a sequence `[batch, length, channels]` (height 1) or an image
/// `[batch, channels, height, width]`, copying it first only when it has negative strides.
pub(super) fn with_pixels<E: HostFloat, R>(x: &FlexTensor, f: impl FnOnce(&Pixels<E>) -> R) -> R {
    let view = |t: &FlexTensor| -> Option<[usize; 4]> {
        let strides = t.layout().strides();
        if strides.iter().any(|&s| s < 0) {
            return None;
        }
        let s: Vec<usize> = strides.iter().map(|&s| s as usize).collect();
        match s.len() {
            3 => Some([s[0], 0, s[1], s[2]]),
            4 => Some([s[0], s[2], s[3], s[1]]),
            n => panic!("unfold: expected a rank-3 or rank-4 tensor, got rank {n}"),
        }
    };
    let run = |t: &FlexTensor, strides| {
        f(&Pixels { storage: t.storage::<E>(), offset: t.layout().start_offset(), strides })
    };
    match view(x) {
        Some(strides) => run(x, strides),
        None => {
            let owned = x.to_contiguous();
            let strides = view(&owned).expect("a contiguous tensor has positive strides");
            run(&owned, strides)
        }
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
    /// `[batch, channels, height, width]` (any strides) -> `[batch * windows, columns]`.
    fn unfold_2d(x: FloatTensor<Self>, windows: Windows2d) -> FloatTensor<Self>;
    /// The adjoint of `unfold_2d`: `[batch * windows, columns]` ->
    /// `[batch, channels, height, width]`, stored in `windows.layout` (channels last: a view of
    /// `[batch, height, width, channels]` values).
    fn fold_2d(cols: FloatTensor<Self>, windows: Windows2d) -> FloatTensor<Self>;
}

/// The unfolded windows `[batch * windows, columns]` (row-major values) of `x`.
fn unfold_host<E: HostFloat>(x: &FlexTensor, w: Windows2d) -> Vec<E> {
    let ([rows, cols], width, c) = (w.size_out(), w.columns(), w.channels);
    let len = w.batch * rows * cols * width;
    // every element is written below (a tap outside the image as zeros), so the buffer is not
    // zero-filled first
    let mut out = Vec::with_capacity(len);
    with_pixels::<E, _>(x, |view| {
        let spare = &mut out.spare_capacity_mut()[..len];
        spare.par_chunks_mut(rows * cols * width).enumerate().for_each(|(b, image)| {
            if view.strides[3] == 1 || c == 1 && w.kernel[1] == 1 {
                unfold_pixels(view, w, b, image);
            } else if c == 1 {
                unfold_plane(view, w, b, image);
            } else {
                // Channel-major: reading a pixel's channels from planes 4 KiB apart (a 32 x 32
                // grid) maps them all to one L1 set, so the image is transposed to channels
                // last first (2.6 ms -> 1.0 ms for a TRACE map layer).
                let channels_last = transpose_image(view, w, b);
                let strides = [0, w.width * c, c, 1];
                let view = Pixels { storage: &channels_last, offset: 0, strides };
                unfold_pixels(&view, w, 0, image);
            }
        })
    });
    // SAFETY: the unfolding wrote all `len` elements (each window's taps cover its columns).
    unsafe { out.set_len(len) };
    out
}

/// The windows of image `b` whose pixels' channels are contiguous: one copy per tap, or per
/// window row where the row's pixels are adjacent in the input and all inside it.
fn unfold_pixels<E: HostFloat>(
    view: &Pixels<E>,
    w: Windows2d,
    b: usize,
    image: &mut [MaybeUninit<E>],
) {
    let (cols, c, taps) = (w.size_out()[1], w.channels, w.kernel[1]);
    // a window row's taps are one contiguous run of the input where its pixels are adjacent
    let adjacent = view.strides[3] == 1 && view.strides[2] == c;
    for (o, window) in image.chunks_mut(w.columns()).enumerate() {
        let (oy, ox) = (o / cols, o % cols);
        for i in 0..w.kernel[0] {
            let y = w.source(0, oy, i);
            let inside = w.source(1, ox, taps - 1).is_some();
            if let (true, true, Some(y), Some(x)) = (adjacent, inside, y, w.source(1, ox, 0)) {
                view.read(b, y, x, &mut window[i * taps * c..(i + 1) * taps * c]);
                continue;
            }
            for j in 0..w.kernel[1] {
                let tap = i * w.kernel[1] + j;
                let target = &mut window[tap * c..(tap + 1) * c];
                match (y, w.source(1, ox, j)) {
                    (Some(y), Some(x)) => view.read(b, y, x, target),
                    _ => target.fill(MaybeUninit::new(E::default())),
                }
            }
        }
    }
}

/// The windows of image `b` with one channel, read element by element.
fn unfold_plane<E: HostFloat>(
    view: &Pixels<E>,
    w: Windows2d,
    b: usize,
    image: &mut [MaybeUninit<E>],
) {
    let ([rows, cols], width, taps) = (w.size_out(), w.columns(), w.kernel[1]);
    let [s0, s1, s2, _] = view.strides;
    // each window column's source offsets within an image row, once
    let sources: Vec<Option<usize>> = (0..cols)
        .flat_map(|ox| (0..taps).map(move |j| w.source(1, ox, j).map(|x| x * s2)))
        .collect();
    for oy in 0..rows {
        for i in 0..w.kernel[0] {
            let line = w.source(0, oy, i).map(|y| view.offset + b * s0 + y * s1);
            for (ox, column) in sources.chunks(taps).enumerate() {
                let at = (oy * cols + ox) * width + i * taps;
                for (target, source) in image[at..at + taps].iter_mut().zip(column) {
                    let value = match (line, source) {
                        (Some(line), Some(x)) => view.storage[line + x],
                        _ => E::default(),
                    };
                    *target = MaybeUninit::new(value);
                }
            }
        }
    }
}

/// Image `b` of `view` copied to channels-last order `[height, width, channels]`, a row at a
/// time (each channel's run of the row is read contiguously when the planes are).
fn transpose_image<E: HostFloat>(view: &Pixels<E>, w: Windows2d, b: usize) -> Vec<E> {
    let c = w.channels;
    let [s0, s1, s2, s3] = view.strides;
    let mut out = vec![E::default(); w.height * w.width * c];
    for (y, line) in out.chunks_mut(w.width * c).enumerate() {
        for channel in 0..c {
            let start = view.offset + b * s0 + channel * s3 + y * s1;
            for (x, pixel) in line.chunks_mut(c).enumerate() {
                pixel[channel] = view.storage[start + x * s2];
            }
        }
    }
    out
}

/// The adjoint: each window of `cols` added back to its pixels. `channel_major`: the values in
/// the order `[batch, channels, height, width]` (of the 2D unfolding), else `[batch, height,
/// width, channels]` (of the time unfolding, `[batch, length, channels]`).
fn fold_host<E: HostFloat>(cols: &FlexTensor, w: Windows2d, channel_major: bool) -> Vec<E> {
    let contiguous;
    let cols = if cols.is_contiguous() && cols.layout().start_offset() == 0 {
        cols
    } else {
        contiguous = cols.to_contiguous();
        &contiguous
    };
    let values: &[E] = cols.as_slice().expect("contiguous");
    let ([rows, out_cols], width, c) = (w.size_out(), w.columns(), w.channels);
    let (per_image, pixels) = (rows * out_cols * width, w.height * w.width);
    let mut out = TaskBuffer::new(w.batch * pixels * c);
    out.spare().par_chunks_mut(pixels * c).enumerate().for_each(|(b, image)| {
        let image = zeroed(image);
        let windows = &values[b * per_image..(b + 1) * per_image];
        // accumulated channels last (contiguous adds), then transposed when asked
        let mut scratch = (channel_major && c > 1).then(|| vec![E::default(); pixels * c]);
        let target = scratch.as_deref_mut().unwrap_or(&mut *image);
        wide(
            #[inline(always)]
            || add_windows(windows, w, target),
        );
        if let Some(channels_last) = scratch {
            for (pixel, values) in channels_last.chunks(c).enumerate() {
                for (channel, &v) in values.iter().enumerate() {
                    image[channel * pixels + pixel] = v;
                }
            }
        }
    });
    // SAFETY: the loop cut the buffer into images that cover it and zeroed each in its task.
    unsafe { out.into_vec() }
}

/// Adds each window of one image (`windows`, its rows of the unfolded matrix) back to its pixels
/// in `target`, the image's `[height, width, channels]` values.
#[inline(always)]
fn add_windows<E: HostFloat>(windows: &[E], w: Windows2d, target: &mut [E]) {
    let (out_cols, c, taps) = (w.size_out()[1], w.channels, w.kernel[1]);
    let add = |sums: &mut [E], values: &[E]| {
        sums.iter_mut().zip(values).for_each(|(t, &g)| *t += g);
    };
    for (o, window) in windows.chunks(w.columns()).enumerate() {
        let (oy, ox) = (o / out_cols, o % out_cols);
        let inside = w.source(1, ox, taps - 1).is_some();
        for i in 0..w.kernel[0] {
            let Some(y) = w.source(0, oy, i) else { continue };
            let row = &window[i * taps * c..(i + 1) * taps * c];
            // a window row inside the image adds to one contiguous run of pixels
            if let (true, Some(x)) = (inside, w.source(1, ox, 0)) {
                let pixel = y * w.width + x;
                add(&mut target[pixel * c..(pixel + taps) * c], row);
                continue;
            }
            for j in 0..taps {
                if let Some(x) = w.source(1, ox, j) {
                    let pixel = y * w.width + x;
                    add(&mut target[pixel * c..(pixel + 1) * c], &row[j * c..(j + 1) * c]);
                }
            }
        }
    }
}

/// `unfold_host` of `x` as an f32 or f64 flex tensor of shape `[batch * windows, columns]`.
fn unfold_flex(x: &FlexTensor, w: Windows2d) -> FlexTensor {
    let shape = [w.batch * w.windows(), w.columns()];
    match x.dtype() {
        DType::F32 => new_flex(unfold_host::<f32>(x, w), &shape),
        DType::F64 => new_flex(unfold_host::<f64>(x, w), &shape),
        other => unsupported("unfold", other),
    }
}

/// `fold_host` of `cols` as a flex tensor of shape `shape`.
fn fold_flex(cols: &FlexTensor, w: Windows2d, channel_major: bool, shape: &[usize]) -> FlexTensor {
    match cols.dtype() {
        DType::F32 => new_flex(fold_host::<f32>(cols, w, channel_major), shape),
        DType::F64 => new_flex(fold_host::<f64>(cols, w, channel_major), shape),
        other => unsupported("fold", other),
    }
}

impl UnfoldBackend for Flex {
    fn unfold_time(x: FlexTensor, kernel: usize, stride: usize) -> FlexTensor {
        let [batch, length, channels] = dims3(x.layout().shape(), "unfold_time");
        unfold_flex(&x, UnfoldShape { batch, length, channels, kernel, stride }.into())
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
        fold_flex(&cols, shape.into(), false, &[batch, length, channels])
    }

    fn unfold_2d(x: FlexTensor, windows: Windows2d) -> FlexTensor {
        unfold_flex(&x, windows)
    }

    fn fold_2d(cols: FlexTensor, w: Windows2d) -> FlexTensor {
        match w.layout {
            Layout::ChannelMajor => {
                fold_flex(&cols, w, true, &[w.batch, w.channels, w.height, w.width])
            }
            Layout::ChannelsLast => {
                fold_flex(&cols, w, false, &[w.batch, w.height, w.width, w.channels])
                    .permute(&[0, 3, 1, 2])
            }
        }
    }
}

/// Which operation a graph node is, with its sizes; its backward is the adjoint.
#[derive(Clone, Copy, Debug)]
enum Adjoint {
    UnfoldTime(UnfoldShape),
    FoldTime(UnfoldShape),
    Unfold2d(Windows2d),
    Fold2d(Windows2d),
}

/// Backward of every operation here: the gradient goes through its adjoint.
#[derive(Debug)]
struct AdjointBackward;

impl<B: UnfoldBackend> Backward<B, 1> for AdjointBackward {
    type State = Adjoint;
    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let state = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| match state {
            Adjoint::UnfoldTime(s) => {
                B::fold_time(grad, s.batch, s.length, s.channels, s.kernel, s.stride)
            }
            Adjoint::FoldTime(s) => B::unfold_time(grad, s.kernel, s.stride),
            Adjoint::Unfold2d(w) => B::fold_2d(grad, w),
            Adjoint::Fold2d(w) => B::unfold_2d(grad, w),
        });
    }
}

/// Registers `output`, computed from the tensor of `node`, in the graph.
fn register<B: UnfoldBackend, C: CheckpointStrategy>(
    node: burn::backend::autodiff::ops::NodeGuard,
    state: Adjoint,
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
            Adjoint::UnfoldTime(shape),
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
        register::<B, C>(node, Adjoint::FoldTime(shape), output)
    }

    fn unfold_2d(x: FloatTensor<Self>, windows: Windows2d) -> FloatTensor<Self> {
        let (primitive, node) = x.into_parts();
        register::<B, C>(node, Adjoint::Unfold2d(windows), B::unfold_2d(primitive, windows))
    }

    fn fold_2d(cols: FloatTensor<Self>, windows: Windows2d) -> FloatTensor<Self> {
        let (primitive, node) = cols.into_parts();
        register::<B, C>(node, Adjoint::Fold2d(windows), B::fold_2d(primitive, windows))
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

/// `[batch, channels, height, width]` (any strides) -> `[batch * windows, columns]`,
/// differentiable; the custom operation on flex, [`unfold_2d_composite`] elsewhere.
pub fn unfold_2d(x: Tensor<4>, windows: Windows2d) -> Tensor<2> {
    assert_eq!(
        x.dims(),
        [windows.batch, windows.channels, windows.height, windows.width],
        "unfold_2d: input shape"
    );
    if !native(&x) {
        return unfold_2d_composite(x, windows);
    }
    Tensor::from_dispatch(<Dispatch as UnfoldBackend>::unfold_2d(x.into_dispatch(), windows))
}

/// [`unfold_2d`] in burn ops: pad, take each tap's strided slice, concatenate.
pub fn unfold_2d_composite(x: Tensor<4>, w: Windows2d) -> Tensor<2> {
    let [rows, cols] = w.size_out();
    let device = x.device();
    let mut padded = x.permute([0, 2, 3, 1]);
    for axis in 0..2 {
        let (before, after) = (w.pad_before[axis], w.pad_after[axis]);
        let zeros = |n: usize, t: &Tensor<4>| {
            let mut dims = t.dims();
            dims[axis + 1] = n;
            Tensor::<4>::zeros(dims, &device)
        };
        let mut parts = Vec::with_capacity(3);
        if before > 0 {
            parts.push(zeros(before, &padded));
        }
        let after_part = (after > 0).then(|| zeros(after, &padded));
        parts.push(padded);
        parts.extend(after_part);
        padded = Tensor::cat(parts, axis + 1);
    }
    let mut taps = Vec::with_capacity(w.kernel[0] * w.kernel[1]);
    for i in 0..w.kernel[0] {
        for j in 0..w.kernel[1] {
            let ranges = [
                0..w.batch,
                i..i + (rows - 1) * w.stride[0] + 1,
                j..j + (cols - 1) * w.stride[1] + 1,
                0..w.channels,
            ];
            let tap = padded.clone().slice(ranges);
            let strided = tap.slice([
                burn::tensor::s![..],
                burn::tensor::s![..;w.stride[0] as isize],
                burn::tensor::s![..;w.stride[1] as isize],
                burn::tensor::s![..],
            ]);
            taps.push(strided);
        }
    }
    Tensor::cat(taps, 3).reshape([w.batch * rows * cols, w.columns()])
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
    use crate::kernels::LAYOUTS;

    fn input(batch: usize, length: usize, channels: usize) -> Vec<f32> {
        (0..batch * length * channels).map(|i| ((i * 7919) % 23) as f32 / 7.0 - 1.5).collect()
    }

    /// The unfolded matrix's shape and values, and the gradient of `leaf` under a fixed
    /// weighting of its elements.
    fn probe<const D: usize>(u: Tensor<2>, leaf: &Tensor<D>) -> ([usize; 2], Vec<f32>, Vec<f32>) {
        let [rows, cols] = u.dims();
        let weight: Vec<f32> = (0..rows * cols).map(|i| ((i * 31) % 13) as f32 - 6.0).collect();
        let loss = (u.clone() * tensor(weight, [rows, cols], &u.device())).sum();
        let grads = loss.backward();
        (u.dims(), to_vec(u), to_vec(leaf.grad(&grads).unwrap()))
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
                probe(u, &leaf)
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
        assert_adjoint(&x, &unfolded, &y, &to_vec::<3>(folded));
    }

    /// `<U x, y> = <x, F y>` for `unfolded = U x` and `folded = F y`.
    fn assert_adjoint(x: &[f32], unfolded: &[f32], y: &[f32], folded: &[f32]) {
        let lhs: f64 = unfolded.iter().zip(y).map(|(a, b)| (a * b) as f64).sum();
        let rhs: f64 = x.iter().zip(folded).map(|(a, b)| (a * b) as f64).sum();
        assert!((lhs - rhs).abs() < 1e-4, "{lhs} vs {rhs}");
    }

    fn image(w: Windows2d) -> Vec<f32> {
        input(w.batch * w.height, w.width, w.channels)
    }

    /// The 2D unfolding: the custom op and the composite agree exactly, values and input
    /// gradients, for channel-major and permuted (channels-last) inputs, odd and even sizes,
    /// strides 1 and 2, asymmetric padding and 1 x 1 windows.
    #[test]
    fn unfold_2d_equals_the_composite_values_and_gradients() {
        let device = cpu().autodiff();
        let cases = [
            ([3, 3], [2, 2], [1, 1], [1, 1], [7, 8]),
            ([3, 3], [1, 1], [1, 1], [1, 1], [4, 5]),
            ([3, 2], [2, 1], [1, 0], [0, 1], [6, 5]),
            ([1, 1], [1, 1], [0, 0], [0, 0], [3, 4]),
            ([2, 2], [2, 2], [0, 0], [0, 0], [5, 5]),
        ];
        for (kernel, stride, pad_before, pad_after, [height, width]) in cases {
            let w = Windows2d {
                batch: 2,
                height,
                width,
                channels: 3,
                kernel,
                stride,
                pad_before,
                pad_after,
                layout: Layout::ChannelMajor,
            };
            let host = image(w);
            let run = |custom: bool, channel_major: bool, w: Windows2d| {
                let (b, h, wd, c) = (w.batch, w.height, w.width, w.channels);
                let (leaf, x) = if channel_major {
                    let leaf = tensor(host.clone(), [b, c, h, wd], &device).require_grad();
                    (leaf.clone(), leaf)
                } else {
                    let leaf = tensor(host.clone(), [b, h, wd, c], &device).require_grad();
                    (leaf.clone(), leaf.permute([0, 3, 1, 2]))
                };
                let u = if custom { unfold_2d(x, w) } else { unfold_2d_composite(x, w) };
                probe(u, &leaf)
            };
            // the layout the adjoint writes, matching the input's or not, changes no number
            for (channel_major, layout) in [true, false]
                .into_iter()
                .zip(LAYOUTS)
                .chain([(true, Layout::ChannelsLast), (false, Layout::ChannelMajor)])
            {
                let w = Windows2d { layout, ..w };
                let fast = run(true, channel_major, w);
                assert_eq!(fast.0, [w.batch * w.windows(), w.columns()]);
                let slow = run(false, channel_major, w);
                assert_eq!(fast, slow, "{w:?}, channel-major {channel_major}");
            }
        }
    }

    /// A hand-checked 2D case: the 3 x 3 windows (padding 1, stride 2) of a 3 x 3 image.
    #[test]
    fn windows_2d_are_zero_padded_patches() {
        let device = cpu();
        let x = tensor((1..=9).map(|v| v as f32).collect(), [1, 1, 3, 3], &device);
        let w = Windows2d {
            batch: 1,
            height: 3,
            width: 3,
            channels: 1,
            kernel: [3, 3],
            stride: [2, 2],
            pad_before: [1, 1],
            pad_after: [1, 1],
            layout: Layout::ChannelMajor,
        };
        let u = to_vec(unfold_2d(x, w));
        #[rustfmt::skip]
        let expected = vec![
            0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 0.0, 4.0, 5.0, // window (0, 0)
            0.0, 0.0, 0.0, 2.0, 3.0, 0.0, 5.0, 6.0, 0.0, // (0, 1)
            0.0, 4.0, 5.0, 0.0, 7.0, 8.0, 0.0, 0.0, 0.0, // (1, 0)
            5.0, 6.0, 0.0, 8.0, 9.0, 0.0, 0.0, 0.0, 0.0, // (1, 1)
        ];
        assert_eq!(u, expected);
    }

    /// `fold_2d` is the adjoint of `unfold_2d`: <U x, y> = <x, F y>.
    #[test]
    fn fold_2d_is_the_adjoint_of_unfold_2d() {
        let device = cpu();
        let w = Windows2d {
            batch: 2,
            height: 5,
            width: 6,
            channels: 2,
            kernel: [3, 3],
            stride: [2, 2],
            pad_before: [1, 1],
            pad_after: [1, 0],
            layout: Layout::ChannelMajor,
        };
        let x = image(w);
        let rows = w.batch * w.windows();
        let y: Vec<f32> = input(rows, w.columns(), 1).iter().map(|v| v * 0.5).collect();
        let shape = [w.batch, w.channels, w.height, w.width];
        let unfolded = to_vec(unfold_2d(tensor(x.clone(), shape, &device), w));
        for layout in LAYOUTS {
            let folded = Tensor::<4>::from_dispatch(<Dispatch as UnfoldBackend>::fold_2d(
                tensor(y.clone(), [rows, w.columns()], &device).into_dispatch(),
                Windows2d { layout, ..w },
            ));
            assert_adjoint(&x, &unfolded, &y, &to_vec(folded));
        }
    }
}
