//! Custom CPU operations with their own backward pass.
//!
//! Each kernel is a burn backend extension (`#[backend_extension(Flex, Autodiff)]`): a host
//! implementation on the `flex` backend, and an implementation on `Autodiff<Flex>` that registers
//! the operation in the graph with a hand-written backward. The public functions take and return
//! ordinary `Tensor`s and fall back to the composite burn ops on every other backend (GPU) and
//! dtype, so model code calls them unconditionally; tests check that both paths give the same
//! values and gradients.
//!
//! - [`linear`]: the affine map `x W + b` of every linear layer and convolution.
//! - [`rolled`]: a linear layer applied at every step of a rollout, its weight gradient deferred
//!   to one product over all steps.
//! - `narrow`: the few-row products `a b^T` of a linear layer's input gradient, without gemm's
//!   packing.
//! - [`bilinear`]: the bilinear query of a feature grid at continuous positions.
//! - [`unfold`]: the windows of a 1D or 2D convolution (im2col) and their adjoint.
//! - [`window`]: a stride-1 1D convolution as one product over its overlapping windows, read in
//!   place, with no unfolding.
//! - [`group_norm`]: GroupNorm, optionally followed by an activation, in one pass each way.
//! - [`gru`]: the gate arithmetic of a GRU cell after its two products.
//! - [`concat_squash`]: the gating of a CNF ConcatSquash layer after its product, with the
//!   tangents of the exact divergence.

pub mod bilinear;
pub mod concat_squash;
pub mod group_norm;
pub mod gru;
pub mod linear;
pub(crate) mod narrow;
pub mod rolled;
pub mod unfold;
pub mod window;

pub use bilinear::bilinear_query;
pub use concat_squash::concat_squash;
pub use group_norm::{Addend, group_norm_act, group_norm_act_add, group_norm_act_channels_last};
pub use gru::gru_gates;
pub use linear::{affine, linear, product};
pub use rolled::RolledLinear;
pub use unfold::{Windows2d, unfold_2d, unfold_2d_composite, unfold_time, unfold_time_composite};
pub use window::{conv1d_same, conv1d_same_unfolded};

use std::mem::MaybeUninit;

use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Shape, TensorData};

use crate::backend::Tensor;
use crate::nn::Activation;

/// How a feature map `[batch, channels, pixels]` (or `[batch, channels, height, width]`) is
/// stored: each channel's pixels together (channel-major, contiguous in that shape) or each
/// pixel's channels together (channels last: the values of `[batch, pixels, channels]`, viewed
/// with the channel axis second). Kernels read either; where a kernel writes a new map, this
/// says which it writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    ChannelMajor,
    ChannelsLast,
}

/// Host element types of the kernels: f32 (models) and f64 (gradient checks).
pub(crate) trait HostFloat:
    bytemuck::Pod
    + Send
    + Sync
    + Default
    + std::ops::AddAssign
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + PartialOrd
    + burn::tensor::Element
{
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
    /// The activation `kind` at `self` and its derivative.
    fn activate(self, kind: Activation) -> (Self, Self);
}

impl HostFloat for f32 {
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn activate(self, kind: Activation) -> (Self, Self) {
        use crate::nn::activation::{mish_and_slope, softplus_and_sigmoid, tanh_kernel};
        match kind {
            Activation::Relu => relu(self),
            Activation::Mish => mish_and_slope(self),
            Activation::Silu => {
                let s = softplus_and_sigmoid(self).1;
                (self * s, s * (1.0 + self * (1.0 - s)))
            }
            Activation::Tanh => {
                let t = tanh_kernel(self);
                (t, 1.0 - t * t)
            }
            Activation::Softplus => softplus_and_sigmoid(self),
        }
    }
}

impl HostFloat for f64 {
    fn to_f64(self) -> f64 {
        self
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn activate(self, kind: Activation) -> (Self, Self) {
        let sigmoid = 1.0 / (1.0 + (-self).exp());
        let softplus = if self > 30.0 { self } else { self.exp().ln_1p() };
        match kind {
            Activation::Relu => relu(self),
            Activation::Mish => {
                let w = softplus.tanh();
                (self * w, w + self * (1.0 - w * w) * sigmoid)
            }
            Activation::Silu => (self * sigmoid, sigmoid * (1.0 + self * (1.0 - sigmoid))),
            Activation::Tanh => {
                let t = self.tanh();
                (t, 1.0 - t * t)
            }
            Activation::Softplus => (softplus, sigmoid),
        }
    }
}

/// Runs `body` inside a function compiled for AVX2 when the CPU has it, so that the loops
/// inlined into it run 8 lanes wide: the crate is compiled for baseline x86-64 (4-wide SSE), and
/// a binary must run on every x86-64 machine. Both run the same operations in the same order
/// (LLVM neither contracts to FMA nor reassociates float sums without fast-math), so the results
/// do not depend on the CPU. Call only `#[inline(always)]`
/// loops inside `body`; a function that is not inlined keeps its own (SSE) code.
#[inline(always)]
pub(crate) fn wide<R>(body: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn with_avx2<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { with_avx2(body) };
        }
    }
    body()
}

/// Applies `kind` to `values` in place, writing its derivative to `slope` when given. Inlined
/// into its caller, to run inside [`wide`] code; the match is outside the loops, so each loop
/// runs one inlined kernel.
#[inline(always)]
pub(crate) fn activate_slice<E: HostFloat>(
    kind: Activation,
    values: &mut [E],
    slope: Option<&mut [MaybeUninit<E>]>,
) {
    #[inline(always)]
    fn run<E: HostFloat>(
        values: &mut [E],
        slope: Option<&mut [MaybeUninit<E>]>,
        f: impl Fn(E) -> (E, E),
    ) {
        match slope {
            Some(slope) => {
                for (v, d) in values.iter_mut().zip(slope.iter_mut()) {
                    let (value, derivative) = f(*v);
                    *v = value;
                    d.write(derivative);
                }
            }
            None => values.iter_mut().for_each(|v| *v = f(*v).0),
        }
    }
    match kind {
        Activation::Relu => run(values, slope, |v| v.activate(Activation::Relu)),
        Activation::Mish => run(values, slope, |v| v.activate(Activation::Mish)),
        Activation::Silu => run(values, slope, |v| v.activate(Activation::Silu)),
        Activation::Tanh => run(values, slope, |v| v.activate(Activation::Tanh)),
        Activation::Softplus => run(values, slope, |v| v.activate(Activation::Softplus)),
    }
}

/// ReLU and its derivative (0 at 0, as burn's).
#[inline(always)]
fn relu<E: HostFloat>(x: E) -> (E, E) {
    if x > E::default() { (x, E::from_f64(1.0)) } else { (E::default(), E::default()) }
}

/// An output pointer shared by parallel tasks that write disjoint elements through it
/// (`narrow`'s column ranges, `linear`'s blocks of a product).
#[derive(Clone, Copy)]
pub(crate) struct OutPtr<E>(pub(crate) *mut E);
// SAFETY: its users' tasks write disjoint elements through it, and the buffer outlives their
// parallel loop.
unsafe impl<E> Send for OutPtr<E> {}
unsafe impl<E> Sync for OutPtr<E> {}

impl<E> OutPtr<E> {
    /// The pointer `offset` elements on.
    ///
    /// # Safety
    /// `offset` lies inside the buffer (or one past its end).
    pub(crate) unsafe fn at(self, offset: usize) -> *mut E {
        // SAFETY: the caller's contract.
        unsafe { self.0.add(offset) }
    }
}

/// Output buffers written by parallel tasks, allocated without initialization: each task writes
/// its own chunk, or zeroes it ([`zeroed`]) just before it adds to it, so that no serial
/// `memset` of the whole buffer runs first. [`TaskBuffer::into_vec`] is sound once every
/// element of [`TaskBuffer::spare`] has been written.
pub(crate) struct TaskBuffer<E> {
    values: Vec<E>,
    len: usize,
}

impl<E: HostFloat> TaskBuffer<E> {
    pub(crate) fn new(len: usize) -> Self {
        Self { values: Vec::with_capacity(len), len }
    }
    /// The buffer's `len` elements, not yet initialized.
    pub(crate) fn spare(&mut self) -> &mut [MaybeUninit<E>] {
        &mut self.values.spare_capacity_mut()[..self.len]
    }
    /// The written buffer.
    ///
    /// # Safety
    /// Every element of [`TaskBuffer::spare`] was initialized.
    pub(crate) unsafe fn into_vec(mut self) -> Vec<E> {
        // SAFETY: the caller guarantees that all `len` elements are initialized.
        unsafe { self.values.set_len(self.len) };
        self.values
    }
}

/// `chunk` zeroed, as initialized values.
#[inline(always)]
pub(crate) fn zeroed<E: HostFloat>(chunk: &mut [MaybeUninit<E>]) -> &mut [E] {
    chunk.fill(MaybeUninit::new(E::default()));
    // SAFETY: every element was just written.
    unsafe { assume_written(chunk) }
}

/// `values` as a buffer to write, for the functions that write every element of a
/// `MaybeUninit` buffer.
///
/// # Safety
/// Only initialized values are written through the returned slice: writing
/// `MaybeUninit::uninit()` would leave `values` uninitialized.
#[inline(always)]
pub(crate) unsafe fn as_uninit<E>(values: &mut [E]) -> &mut [MaybeUninit<E>] {
    // SAFETY: `MaybeUninit<E>` has the layout of `E`; the caller writes only initialized values.
    unsafe { &mut *(values as *mut [E] as *mut [MaybeUninit<E>]) }
}

/// `chunk`, every element of which has been written, as initialized values.
///
/// # Safety
/// Every element of `chunk` is initialized.
#[inline(always)]
pub(crate) unsafe fn assume_written<E>(chunk: &mut [MaybeUninit<E>]) -> &mut [E] {
    // SAFETY: the caller guarantees that every element is initialized, and `MaybeUninit<E>` has
    // the layout of `E`.
    unsafe { &mut *(chunk as *mut [MaybeUninit<E>] as *mut [E]) }
}

/// `buffer` cut into `count` chunks of `len`, or `count` times `None` when it is empty (not
/// kept or not needed).
pub(crate) fn chunks_or_none<T>(
    buffer: &mut [T],
    len: usize,
    count: usize,
) -> Vec<Option<&mut [T]>> {
    if buffer.is_empty() {
        (0..count).map(|_| None).collect()
    } else {
        buffer.chunks_mut(len).map(Some).collect()
    }
}

/// The values of `t` in row-major order, copied to the host (a copy even when `t` is
/// contiguous; for large inputs read `t.to_contiguous().as_slice()` in place instead).
pub(crate) fn host_values<E: HostFloat>(t: &FlexTensor) -> Vec<E> {
    t.to_contiguous().as_slice::<E>().expect("contiguous").to_vec()
}

/// A contiguous flex tensor holding `values`.
pub(crate) fn new_flex<E: HostFloat>(values: Vec<E>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, Shape::from(shape.to_vec())))
}

/// Reads a rank-3 flex tensor through its layout: element `[a, b, c]` at
/// `offset + a*s0 + b*s1 + c*s2`, so transposed views need no copy.
pub(crate) struct Strided<'a, E> {
    storage: &'a [E],
    offset: usize,
    strides: [usize; 3],
}

impl<'a, E: HostFloat> Strided<'a, E> {
    /// `None` for layouts with negative strides (flipped views): make those contiguous first.
    pub(crate) fn new(x: &'a FlexTensor) -> Option<Self> {
        let layout = x.layout();
        let strides = layout.strides();
        if strides.len() != 3 || strides.iter().any(|&s| s < 0) {
            return None;
        }
        Some(Self {
            storage: x.storage::<E>(),
            offset: layout.start_offset(),
            strides: [strides[0] as usize, strides[1] as usize, strides[2] as usize],
        })
    }

    /// `[a, 0..out.len(), c]` into `out`: one pixel's channels of a `[batch, channels,
    /// pixels]` map.
    #[inline(always)]
    pub(crate) fn column(&self, a: usize, c: usize, out: &mut [E]) {
        // SAFETY: `column_into` writes values read from the tensor.
        self.column_into(a, c, unsafe { as_uninit(out) });
    }

    /// `[a, b, 0..out.len()]` into `out`.
    #[inline(always)]
    pub(crate) fn row(&self, a: usize, b: usize, out: &mut [E]) {
        // SAFETY: `row_into` writes values read from the tensor.
        self.row_into(a, b, unsafe { as_uninit(out) });
    }

    /// [`Strided::row`] into a buffer not yet written: returns it written.
    #[inline(always)]
    pub(crate) fn row_into<'o>(
        &self,
        a: usize,
        b: usize,
        out: &'o mut [MaybeUninit<E>],
    ) -> &'o mut [E] {
        let start = self.offset + a * self.strides[0] + b * self.strides[1];
        self.gather(start, self.strides[2], out)
    }

    /// [`Strided::column`] into a buffer not yet written: returns it written.
    #[inline(always)]
    pub(crate) fn column_into<'o>(
        &self,
        a: usize,
        c: usize,
        out: &'o mut [MaybeUninit<E>],
    ) -> &'o mut [E] {
        let start = self.offset + a * self.strides[0] + c * self.strides[2];
        self.gather(start, self.strides[1], out)
    }

    /// `[a, 0..out.len(), c]` added to `out`.
    #[inline(always)]
    pub(crate) fn add_column(&self, a: usize, c: usize, out: &mut [E]) {
        let start = self.offset + a * self.strides[0] + c * self.strides[2];
        self.accumulate(start, self.strides[1], out);
    }

    /// `[a, b, 0..out.len()]` added to `out`.
    #[inline(always)]
    pub(crate) fn add_row(&self, a: usize, b: usize, out: &mut [E]) {
        let start = self.offset + a * self.strides[0] + b * self.strides[1];
        self.accumulate(start, self.strides[2], out);
    }

    /// `out.len()` elements from `start`, `stride` apart, added to `out`.
    #[inline(always)]
    fn accumulate(&self, start: usize, stride: usize, out: &mut [E]) {
        if stride == 1 {
            let values = &self.storage[start..start + out.len()];
            out.iter_mut().zip(values).for_each(|(o, &v)| *o += v);
        } else {
            for (i, o) in out.iter_mut().enumerate() {
                *o += self.storage[start + i * stride];
            }
        }
    }

    /// `out.len()` elements from `start`, `stride` apart, into `out`: returns it written.
    #[inline(always)]
    fn gather<'o>(
        &self,
        start: usize,
        stride: usize,
        out: &'o mut [MaybeUninit<E>],
    ) -> &'o mut [E] {
        if stride == 1 {
            out.write_copy_of_slice(&self.storage[start..start + out.len()])
        } else {
            for (i, o) in out.iter_mut().enumerate() {
                o.write(self.storage[start + i * stride]);
            }
            // SAFETY: the loop wrote every element of `out`.
            unsafe { assume_written(out) }
        }
    }
}

/// Runs `f` on a strided view of `x`, copying it to a contiguous layout first only when its
/// strides cannot be read directly.
pub(crate) fn with_strided<E: HostFloat, R>(x: &FlexTensor, f: impl FnOnce(&Strided<E>) -> R) -> R {
    match Strided::new(x) {
        Some(view) => f(&view),
        None => {
            let owned = x.to_contiguous();
            f(&Strided::new(&owned).expect("a contiguous tensor has positive strides"))
        }
    }
}

/// The dimensions of a rank-3 shape.
pub(crate) fn dims3(shape: &Shape, what: &str) -> [usize; 3] {
    assert_eq!(shape.num_dims(), 3, "{what}: expected a rank-3 tensor, got shape {shape:?}");
    [shape[0], shape[1], shape[2]]
}

/// Whether the custom kernels run for `x`: f32 or f64 tensors on the flex backend.
pub(crate) fn native<const D: usize>(x: &Tensor<D>) -> bool {
    matches!(x.dtype(), DType::F32 | DType::F64) && crate::nn::activation::is_flex(&x.device())
}

/// Panic message for tensors of another dtype reaching a host kernel.
pub(crate) fn unsupported(op: &str, dtype: DType) -> ! {
    panic!("{op}: float tensors of f32 or f64 expected, got {dtype:?}")
}

/// Both layouts, for tests that run each.
#[cfg(test)]
pub(crate) const LAYOUTS: [Layout; 2] = [Layout::ChannelMajor, Layout::ChannelsLast];

/// Test inputs: `n` values in [-1.5, 1.6] that vary with `seed`.
#[cfg(test)]
pub(crate) fn test_values(n: usize, seed: usize) -> Vec<f32> {
    (0..n).map(|i| ((i * 7919 + seed * 31) % 29) as f32 / 9.0 - 1.5).collect()
}

/// Asserts that every part of `fast` equals the same part of `slow` within `tolerance`
/// (relative, absolute below 1).
#[cfg(test)]
pub(crate) fn assert_parts_close(fast: &[Vec<f32>], slow: &[Vec<f32>], tolerance: f32) {
    assert_eq!(fast.len(), slow.len());
    for (k, (a, b)) in fast.iter().zip(slow).enumerate() {
        assert_eq!(a.len(), b.len(), "part {k}");
        for (u, v) in a.iter().zip(b) {
            assert!((u - v).abs() <= tolerance * v.abs().max(1.0), "part {k}: {u} vs {v}");
        }
    }
}
