//! The affine map `x W + b` as one custom operation, forward and backward, on the GEMM kernels
//! that burn's flex backend itself uses (the `gemm` crate).
//!
//! Written in burn ops, `x.matmul(w) + b` costs the product plus a broadcast add, and each
//! product's output buffer is allocated zero-filled and then copied once more to realign it
//! (bench/RESULTS.md, the upstream note on `FlexTensor::empty`). Here the output starts as the
//! bias rows and the product accumulates into it; the backward computes `dx = g W^T` and
//! `dW = x^T g` by reading the transposes through their strides, and `db` as column sums. Every
//! buffer is written once. Inputs of any 2-D strides are read in place.
//!
//! A weight applied at many steps (a rollout) gets its gradient summed in place: each step's
//! `x^T g` is added by the product itself into the sum registered so far, instead of being
//! written as a new tensor that burn then adds (`backward_step`). And gemm runs matrix-vector
//! and outer products (batch 1: the forward product and `x^T g`) on one thread whatever its
//! parallelism; large ones run here as parallel tasks over fixed blocks of the output
//! (`gemm_in_blocks`). Together they took the batch-1 rollout of `cargo bench -p
//! motionkit-core --bench blocks rollout90_b1` from 121-138 ms to 49-80 ms on 2 threads.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::nn::Linear;
use burn::tensor::DType;

use rayon::prelude::*;

use super::{HostFloat, OutPtr, host_values, narrow, native, new_flex, unsupported, wide};
use crate::backend::Tensor;

/// The custom operations: `affine`, `x [n, in] * weight [in, out] + bias [out]` -> `[n, out]`,
/// and `product`, the same without the bias.
#[backend_extension(Flex, Autodiff)]
pub trait LinearBackend: Backend {
    fn affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    fn product(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// A 2-D operand: its data pointer at the first element and its (row, column) strides.
#[derive(Clone, Copy)]
pub(super) struct Matrix<'a, E> {
    storage: &'a [E],
    offset: usize,
    pub(super) rows: usize,
    pub(super) cols: usize,
    row_stride: isize,
    col_stride: isize,
}

impl<'a, E: HostFloat> Matrix<'a, E> {
    pub(super) fn new(t: &'a FlexTensor, what: &str) -> Self {
        let layout = t.layout();
        let (shape, strides) = (layout.shape(), layout.strides());
        assert_eq!(shape.num_dims(), 2, "affine: {what} must be 2-D, got {shape:?}");
        Self {
            storage: t.storage::<E>(),
            offset: layout.start_offset(),
            rows: shape[0],
            cols: shape[1],
            row_stride: strides[0],
            col_stride: strides[1],
        }
    }
    /// `rows x cols` elements of `storage` from `offset`, `row_stride` and `col_stride` apart.
    /// Rows may overlap (a row stride smaller than the row's span): the windows of a sequence.
    pub(super) fn over(
        storage: &'a [E],
        offset: usize,
        [rows, cols]: [usize; 2],
        [row_stride, col_stride]: [usize; 2],
    ) -> Self {
        if rows > 0 && cols > 0 {
            let last = offset + (rows - 1) * row_stride + (cols - 1) * col_stride;
            assert!(last < storage.len(), "matrix: element {last} past {}", storage.len());
        }
        let (row_stride, col_stride) = (row_stride as isize, col_stride as isize);
        Self { storage, offset, rows, cols, row_stride, col_stride }
    }
    /// The transpose, as a view.
    pub(super) fn t(&self) -> Self {
        Self {
            storage: self.storage,
            offset: self.offset,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }
    /// Rows `range`, as a view.
    fn rows_in(&self, range: std::ops::Range<usize>) -> Self {
        assert!(range.start <= range.end && range.end <= self.rows, "matrix: rows {range:?}");
        let offset = self.offset as isize + range.start as isize * self.row_stride;
        Self { offset: offset as usize, rows: range.len(), ..*self }
    }
    /// Columns `range`, as a view.
    fn columns_in(&self, range: std::ops::Range<usize>) -> Self {
        assert!(range.start <= range.end && range.end <= self.cols, "matrix: columns {range:?}");
        let offset = self.offset as isize + range.start as isize * self.col_stride;
        Self { offset: offset as usize, cols: range.len(), ..*self }
    }
    /// Element `[row, col]`, read through the strides.
    fn at(&self, row: usize, col: usize) -> E {
        let index =
            self.offset as isize + row as isize * self.row_stride + col as isize * self.col_stride;
        self.storage[index as usize]
    }
    /// Whether each row's elements are contiguous (and rows go forward).
    fn contiguous_rows(&self) -> bool {
        self.col_stride == 1 && self.row_stride >= 0
    }
    /// Row `row` as a slice, when its elements are contiguous.
    fn row(&self, row: usize) -> Option<&[E]> {
        self.contiguous_rows().then(|| {
            let start = self.offset + row * self.row_stride as usize;
            &self.storage[start..start + self.cols]
        })
    }
    /// The rows as [`narrow::Rows`], when `E` is f32 and the rows are contiguous.
    fn f32_rows(&self) -> Option<narrow::Rows<'a>> {
        let is_f32 = std::any::TypeId::of::<E>() == std::any::TypeId::of::<f32>();
        (is_f32 && self.contiguous_rows()).then(|| narrow::Rows {
            data: bytemuck::cast_slice(self.storage),
            start: self.offset,
            rows: self.rows,
            len: self.cols,
            stride: self.row_stride as usize,
        })
    }
    fn ptr(&self) -> *const E {
        self.storage[self.offset..].as_ptr()
    }
}

/// Whether a product may use the thread pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Threads {
    /// burn-flex's rule for gemm's threads (only above about 192^3 multiply-adds), and the
    /// shapes gemm keeps on one thread in parallel blocks ([`gemm_in_blocks`]).
    Pool,
    /// One thread: the product is one task of a parallel loop.
    One,
}

/// The threading of an `m x k` by `k x n` product.
fn parallelism(m: usize, n: usize, k: usize, threads: Threads) -> gemm::Parallelism {
    if threads == Threads::Pool && m.saturating_mul(n).saturating_mul(k) >= 192 * 192 * 192 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    }
}

/// `out [m, n] (row-major) += a b`.
fn accumulate_product<E: HostFloat>(out: &mut [E], a: &Matrix<E>, b: &Matrix<E>) {
    assert_eq!(out.len(), a.rows * b.cols);
    // SAFETY: `out` is a live, initialized buffer of m*n elements.
    unsafe { gemm_into(out.as_mut_ptr(), a, b, true, Threads::Pool) }
}

/// A new row-major `[m, n]` buffer holding `a b`, written once (not zero-filled first).
pub(super) fn product_new<E: HostFloat>(a: &Matrix<E>, b: &Matrix<E>) -> Vec<E> {
    product_with(a, b, Threads::Pool)
}

/// [`product_new`] with the given threading.
pub(super) fn product_with<E: HostFloat>(a: &Matrix<E>, b: &Matrix<E>, threads: Threads) -> Vec<E> {
    let len = a.rows * b.cols;
    if a.cols == 0 {
        return vec![E::default(); len];
    }
    let mut out = Vec::with_capacity(len);
    if let Some(()) = narrow_product(a, b, out.spare_capacity_mut()) {
        // SAFETY: `narrow_product` wrote all `len` elements.
        unsafe { out.set_len(len) };
        return out;
    }
    // SAFETY: with `read_dst = false` gemm writes every one of the m*n destination elements and
    // reads none of them, so all `len` elements are initialized before `set_len`.
    unsafe {
        gemm_into(out.as_mut_ptr(), a, b, false, threads);
        out.set_len(len);
    }
    out
}

/// `out = a b` by [`narrow::product_nt`] when `a` is a few contiguous rows of f32 and `b` the
/// transpose of a row-major matrix (a linear layer's input gradient at a small batch); `None`,
/// with nothing written, otherwise.
fn narrow_product<E: HostFloat>(
    a: &Matrix<E>,
    b: &Matrix<E>,
    out: &mut [std::mem::MaybeUninit<E>],
) -> Option<()> {
    let (rows_of_a, rows_of_b_transposed) = (a.f32_rows()?, b.t().f32_rows()?);
    let out = &mut out[..a.rows * b.cols];
    // SAFETY: E is f32 (`f32_rows` checked it), so the two slice types have the same layout.
    let out = unsafe {
        &mut *(out as *mut [std::mem::MaybeUninit<E>] as *mut [std::mem::MaybeUninit<f32>])
    };
    narrow::product_nt(rows_of_a, rows_of_b_transposed, out)
}

/// `dst [m, n] (row-major) = (accumulate ? dst : 0) + a b`.
///
/// # Safety
/// `dst` must be valid for writes of m*n elements (and reads, when `accumulate`).
unsafe fn gemm_into<E: HostFloat>(
    dst: *mut E,
    a: &Matrix<E>,
    b: &Matrix<E>,
    accumulate: bool,
    threads: Threads,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(k, b.rows, "affine: inner dimensions {k} and {} differ", b.rows);
    if k == 0 {
        return;
    }
    let work = m.saturating_mul(n).saturating_mul(k);
    if threads == Threads::Pool && one_thread_in_gemm(m, n, k) && work >= 2 * BLOCK_WORK {
        // SAFETY: the caller's contract, passed on.
        return unsafe { gemm_in_blocks(dst, a, b, accumulate) };
    }
    // SAFETY: the caller's contract, with the row stride of a whole `[m, n]` output.
    unsafe { gemm_call(dst, n, a, b, accumulate, parallelism(m, n, k, threads)) }
}

/// Whether gemm runs an `m x k` by `k x n` product on one thread whatever parallelism it is
/// given: its matrix-vector kernels (`m` or `n` of 1) and outer-product kernel (`k` up to 2).
/// A linear layer at batch 1 runs on them: the forward product (`m = 1`) and the weight
/// gradient `x^T g` (`k = 1`).
fn one_thread_in_gemm(m: usize, n: usize, k: usize) -> bool {
    m <= 1 || n <= 1 || k <= 2
}

/// The multiply-adds of one task of [`gemm_in_blocks`].
const BLOCK_WORK: usize = 1 << 16;
/// Column blocks are multiples of this width (gemm's vector width in f32 on AVX-512).
const BLOCK_COLUMNS: usize = 16;

/// [`gemm_into`] as parallel tasks over blocks of the output, each a one-threaded gemm: blocks
/// of rows when `a` is the larger operand (each task reads its rows of `a` and all of `b`),
/// else blocks of columns. The blocks follow from the shape alone, so the values do not depend
/// on the number of threads.
///
/// # Safety
/// As [`gemm_into`].
unsafe fn gemm_in_blocks<E: HostFloat>(
    dst: *mut E,
    a: &Matrix<E>,
    b: &Matrix<E>,
    accumulate: bool,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let by_rows = m > n;
    let (len, per_block) = if by_rows {
        (m, BLOCK_WORK.div_ceil(n * k).clamp(1, m))
    } else {
        (n, BLOCK_WORK.div_ceil(m * k).next_multiple_of(BLOCK_COLUMNS).min(n))
    };
    let dst = OutPtr(dst);
    (0..len.div_ceil(per_block)).into_par_iter().for_each(|block| {
        let range = block * per_block..((block + 1) * per_block).min(len);
        let (start, a, b) = match by_rows {
            true => (range.start * n, a.rows_in(range), *b),
            false => (range.start, *a, b.columns_in(range)),
        };
        // SAFETY: the block's rows (or columns) of the output, row stride `n`, from element
        // `start`, are written only by this task.
        unsafe { gemm_call(dst.at(start), n, &a, &b, accumulate, gemm::Parallelism::None) }
    });
}

/// `dst [a.rows, b.cols]`, rows `dst_row_stride` apart, `= (accumulate ? dst : 0) + a b`, by
/// gemm with the given parallelism.
///
/// # Safety
/// `dst` must be valid for writes (and reads, when `accumulate`) of every element it reaches,
/// and must not alias `a` or `b`.
unsafe fn gemm_call<E: HostFloat>(
    dst: *mut E,
    dst_row_stride: usize,
    a: &Matrix<E>,
    b: &Matrix<E>,
    accumulate: bool,
    parallelism: gemm::Parallelism,
) {
    // SAFETY: the caller provides `dst` for its elements (column stride 1); `a` and `b` point
    // into live storage that covers every index their shapes and strides reach (the layouts
    // come from valid flex tensors, or `Matrix::over` checked them).
    unsafe {
        gemm::gemm(
            a.rows,
            b.cols,
            a.cols,
            dst,
            1,
            dst_row_stride as isize,
            accumulate,
            a.ptr(),
            a.col_stride,
            a.row_stride,
            b.ptr(),
            b.col_stride,
            b.row_stride,
            E::from_f64(1.0),
            E::from_f64(1.0),
            false,
            false,
            false,
            parallelism,
        );
    }
}

pub(super) fn forward_host<E: HostFloat>(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
) -> FlexTensor {
    let (x, w) = (Matrix::<E>::new(x, "x"), Matrix::<E>::new(weight, "weight"));
    let bias = host_values::<E>(bias);
    assert_eq!(bias.len(), w.cols, "affine: bias of {} for {} outputs", bias.len(), w.cols);
    let mut out = Vec::with_capacity(x.rows * w.cols);
    for _ in 0..x.rows {
        out.extend_from_slice(&bias);
    }
    accumulate_product(&mut out, &x, &w);
    new_flex(out, &[x.rows, w.cols])
}

/// `(dx, dW, db)` from the output gradient `g [n, out]`.
pub(super) fn backward_host<E: HostFloat>(
    g: &FlexTensor,
    x: &FlexTensor,
    weight: &FlexTensor,
    need: [bool; 3],
) -> [Option<FlexTensor>; 3] {
    let (gm, xm, wm) =
        (Matrix::<E>::new(g, "gradient"), Matrix::new(x, "x"), Matrix::new(weight, "weight"));
    let dx = need[0].then(|| new_flex(product_new(&gm, &wm.t()), &[xm.rows, xm.cols]));
    let dw = need[1].then(|| new_flex(product_new(&xm.t(), &gm), &[wm.rows, wm.cols]));
    let db = need[2].then(|| new_flex(column_sums(&gm), &[gm.cols]));
    [dx, dw, db]
}

/// Rows summed in the element type before their sums are added to the f64 totals.
const ROWS_PER_FLUSH: usize = 64;

/// The column sums of `m` (a bias gradient): each run of [`ROWS_PER_FLUSH`] rows summed in
/// `E`, in parallel (tasks of about 32 K elements), then the runs' sums added in f64 in order,
/// so the result does not depend on the thread count.
fn column_sums<E: HostFloat>(m: &Matrix<E>) -> Vec<E> {
    let runs: Vec<Vec<f64>> = (0..m.rows.div_ceil(ROWS_PER_FLUSH))
        .into_par_iter()
        .with_min_len((1 << 15) / (ROWS_PER_FLUSH * m.cols).max(1))
        .map(|run| {
            let mut sums = vec![E::default(); m.cols];
            let rows = run * ROWS_PER_FLUSH..((run + 1) * ROWS_PER_FLUSH).min(m.rows);
            wide(
                #[inline(always)]
                || {
                    for row in rows {
                        match m.row(row) {
                            Some(values) => sums.iter_mut().zip(values).for_each(|(s, &v)| *s += v),
                            None => {
                                for (col, s) in sums.iter_mut().enumerate() {
                                    *s += m.at(row, col);
                                }
                            }
                        }
                    }
                },
            );
            sums.into_iter().map(|v| v.to_f64()).collect()
        })
        .collect();
    let mut totals = vec![0.0f64; m.cols];
    for run in &runs {
        totals.iter_mut().zip(run).for_each(|(t, &v)| *t += v);
    }
    totals.into_iter().map(E::from_f64).collect()
}

fn product_host<E: HostFloat>(x: &FlexTensor, weight: &FlexTensor) -> FlexTensor {
    let (x, w) = (Matrix::<E>::new(x, "x"), Matrix::<E>::new(weight, "weight"));
    new_flex(product_new(&x, &w), &[x.rows, w.cols])
}

impl LinearBackend for Flex {
    fn affine(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        match x.dtype() {
            DType::F32 => forward_host::<f32>(&x, &weight, &bias),
            DType::F64 => forward_host::<f64>(&x, &weight, &bias),
            other => unsupported("affine", other),
        }
    }

    fn product(x: FlexTensor, weight: FlexTensor) -> FlexTensor {
        match x.dtype() {
            DType::F32 => product_host::<f32>(&x, &weight),
            DType::F64 => product_host::<f64>(&x, &weight),
            other => unsupported("product", other),
        }
    }
}

/// The operands the backward reads: the input (for `dW`) and the weight (for `dx`), and the
/// weight's autodiff tensor when it is tracked, to find the gradient it has so far.
#[derive(Clone, Debug)]
struct Operands {
    x: FlexTensor,
    weight: FlexTensor,
    tracked_weight: Option<FloatTensor<Autodiff<Flex>>>,
}

/// The gradients of `affine`'s (or, without the last, `product`'s) inputs that have parents.
///
/// A weight applied at several steps (a rollout) meets its gradient once per step. Registered
/// as a new tensor, each step's `x^T g` is written and then added to the sum so far, three
/// weight-sized passes over memory; here it is added into the sum in place by the product
/// itself when the sum is a plain buffer held by the gradients alone, one read and one write.
fn backward_step<const N: usize>(ops: Ops<Operands, N>, grads: &mut Gradients) {
    let g = grads.consume::<Flex>(&ops.node);
    let mut need = [0, 1, 2].map(|i| ops.parents.get(i).is_some_and(|p| p.is_some()));
    let Operands { x, weight, tracked_weight } = &ops.state;
    let summed = match (need[1], tracked_weight) {
        (true, Some(tracked)) => accumulate_weight_gradient(grads, tracked, x, &g),
        _ => None,
    };
    need[1] &= summed.is_none();
    let mut results = match g.dtype() {
        DType::F32 => backward_host::<f32>(&g, x, weight, need),
        DType::F64 => backward_host::<f64>(&g, x, weight, need),
        other => unsupported("affine backward", other),
    };
    if summed.is_some() {
        results[1] = summed;
    }
    for (parent, value) in ops.parents.into_iter().zip(results) {
        if let (Some(node), Some(value)) = (parent, value) {
            grads.register::<Flex>(node.id, value);
        }
    }
}

/// The weight's gradient so far plus `x^T g`, summed in its own buffer; `None`, with the
/// gradients as they were, when there is none yet or it is not a contiguous buffer held by
/// the gradients alone (the caller then registers `x^T g` as a new tensor).
fn accumulate_weight_gradient(
    grads: &mut Gradients,
    tracked: &FloatTensor<Autodiff<Flex>>,
    x: &FlexTensor,
    g: &FlexTensor,
) -> Option<FlexTensor> {
    let mut sum = tracked.grad_remove(grads)?;
    let added = match g.dtype() {
        DType::F32 => add_outer_product::<f32>(&mut sum, x, g),
        DType::F64 => add_outer_product::<f64>(&mut sum, x, g),
        _ => false,
    };
    if added {
        return Some(sum);
    }
    // Put it back untouched: nothing is registered for the weight now, so this only inserts.
    grads.register::<Flex>(tracked.id(), sum);
    None
}

/// `sum += x^T g` in place, when `sum` is a row-major `[x.cols, g.cols]` buffer of `E`
/// starting at its first element and owned by nobody else; `false`, with `sum` untouched,
/// otherwise.
fn add_outer_product<E: HostFloat>(sum: &mut FlexTensor, x: &FlexTensor, g: &FlexTensor) -> bool {
    let (xm, gm) = (Matrix::<E>::new(x, "x"), Matrix::<E>::new(g, "gradient"));
    let (rows, cols) = (xm.cols, gm.cols);
    let layout = sum.layout();
    let row_major = layout.shape().num_dims() == 2
        && layout.shape()[0] == rows
        && layout.shape()[1] == cols
        && layout.is_contiguous()
        && layout.start_offset() == 0;
    if sum.dtype() != x.dtype() || !row_major {
        return false;
    }
    let Some(values) = sum.try_storage_mut::<E>() else { return false };
    accumulate_product(&mut values[..rows * cols], &xm.t(), &gm);
    true
}

#[derive(Debug)]
struct AffineBackward;

impl Backward<Flex, 3> for AffineBackward {
    type State = Operands;
    fn backward(self, ops: Ops<Operands, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        backward_step(ops, grads);
    }
}

#[derive(Debug)]
struct ProductBackward;

impl Backward<Flex, 2> for ProductBackward {
    type State = Operands;
    fn backward(self, ops: Ops<Operands, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        backward_step(ops, grads);
    }
}

impl<C: CheckpointStrategy> LinearBackend for Autodiff<Flex, C> {
    fn affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let tracked_weight = weight.is_tracked().then(|| weight.clone());
        let (x, x_node) = x.into_parts();
        let (weight, weight_node) = weight.into_parts();
        let (bias, bias_node) = bias.into_parts();
        let output = Flex::affine(x.clone(), weight.clone(), bias);
        match AffineBackward
            .prepare::<C>([x_node, weight_node, bias_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(Operands { x, weight, tracked_weight }, output),
            OpsKind::UnTracked(prep) => prep.finish(output),
        }
    }

    fn product(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        let tracked_weight = weight.is_tracked().then(|| weight.clone());
        let (x, x_node) = x.into_parts();
        let (weight, weight_node) = weight.into_parts();
        let output = Flex::product(x.clone(), weight.clone());
        match ProductBackward.prepare::<C>([x_node, weight_node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Operands { x, weight, tracked_weight }, output),
            OpsKind::UnTracked(prep) => prep.finish(output),
        }
    }
}

/// `x [n, in] * weight [in, out] + bias [out]`: the custom operation on flex, burn ops elsewhere.
pub fn affine(x: Tensor<2>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<2> {
    if !native(&x) || x.dtype() != weight.dtype() || x.dtype() != bias.dtype() {
        return x.matmul(weight) + bias.unsqueeze_dim::<2>(0);
    }
    Tensor::from_dispatch(<Dispatch as LinearBackend>::affine(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
    ))
}

/// `x [n, in] * weight [in, out]`: the custom operation on flex, `matmul` elsewhere.
pub fn product(x: Tensor<2>, weight: Tensor<2>) -> Tensor<2> {
    if !native(&x) || x.dtype() != weight.dtype() {
        return x.matmul(weight);
    }
    Tensor::from_dispatch(<Dispatch as LinearBackend>::product(
        x.into_dispatch(),
        weight.into_dispatch(),
    ))
}

/// `layer` applied to `x [.., in]` (its last dimension): [`affine`] on the rows when the layer
/// has a bias, its own forward otherwise.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let Some(bias) = &layer.bias else {
        return layer.forward(x);
    };
    let mut dims = x.dims();
    let input = dims[D - 1];
    let rows = dims[..D - 1].iter().product::<usize>();
    let y = affine(x.reshape([rows, input]), layer.weight.val(), bias.val());
    dims[D - 1] = y.dims()[1];
    y.reshape(dims)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};
    use crate::kernels::{assert_parts_close, test_values as values};

    /// Values and the gradients of input, weight and bias agree with `x.matmul(w) + b` (and
    /// `product` with `x.matmul(w)`) in burn ops, for contiguous and transposed (strided)
    /// inputs, and for an output's gradient that arrives transposed over more rows than one run
    /// of the bias gradient's sums.
    #[test]
    fn custom_op_equals_matmul_plus_bias() {
        let device = cpu().autodiff();
        let (input, output) = (5, 3);
        for (n, transposed, gradient_transposed) in
            [(7, false, false), (7, true, false), (150, false, true)]
        {
            let run = |custom: bool| {
                let leaf = if transposed {
                    tensor(values(n * input, 1), [input, n], &device).require_grad()
                } else {
                    tensor(values(n * input, 1), [n, input], &device).require_grad()
                };
                let x = if transposed { leaf.clone().transpose() } else { leaf.clone() };
                let w = tensor(values(input * output, 2), [input, output], &device).require_grad();
                let b = tensor(values(output, 3), [output], &device).require_grad();
                // both custom ops on the same operands: the gradients add up from two paths
                let y = if custom {
                    affine(x.clone(), w.clone(), b.clone()) + product(x, w.clone())
                } else {
                    let composite = x.clone().matmul(w.clone()) + b.clone().unsqueeze_dim::<2>(0);
                    composite + x.matmul(w.clone())
                };
                let loss = if gradient_transposed {
                    let probe = tensor(values(n * output, 4), [output, n], &device);
                    (y.clone().transpose() * probe).sum()
                } else {
                    (y.clone() * tensor(values(n * output, 4), [n, output], &device)).sum()
                };
                let grads = loss.backward();
                [
                    to_vec(y),
                    to_vec(leaf.grad(&grads).unwrap()),
                    to_vec(w.grad(&grads).unwrap()),
                    to_vec(b.grad(&grads).unwrap()),
                ]
            };
            assert_parts_close(&run(true), &run(false), 1e-5);
        }
    }

    /// A weight applied at several steps of a chain (a rollout at batch 1 and 2), by `affine`,
    /// `product` and once by burn's `matmul`: the gradients, summed in place over the steps,
    /// agree with burn ops. The shapes are large enough that the batch-1 products run in
    /// blocks ([`gemm_in_blocks`]).
    #[test]
    fn weight_applied_at_several_steps_sums_its_gradient() {
        let device = cpu().autodiff();
        let width = 400;
        for batch in [1, 2] {
            let run = |custom: bool| {
                let x0 = tensor(values(batch * width, 1), [batch, width], &device).require_grad();
                let w = tensor(values(width * width, 2), [width, width], &device).require_grad();
                let b = tensor(values(width, 3), [width], &device).require_grad();
                let step = |x: Tensor<2>, i: usize| -> Tensor<2> {
                    let y = match (custom, i) {
                        (_, 2) => x.matmul(w.clone()),
                        (true, 1) => product(x, w.clone()),
                        (true, _) => affine(x, w.clone(), b.clone()),
                        (false, 1) => x.matmul(w.clone()),
                        (false, _) => x.matmul(w.clone()) + b.clone().unsqueeze_dim::<2>(0),
                    };
                    y.tanh()
                };
                let y = (0..5).fold(x0.clone(), step);
                let grads = (y.clone() * y.clone()).sum().backward();
                [
                    to_vec(y),
                    to_vec(x0.grad(&grads).unwrap()),
                    to_vec(w.grad(&grads).unwrap()),
                    to_vec(b.grad(&grads).unwrap()),
                ]
            };
            assert_parts_close(&run(true), &run(false), 1e-4);
        }
    }

    /// `add_outer_product` sums into a buffer it owns alone, and leaves a shared one (or one of
    /// another shape) untouched for the caller's fallback.
    #[test]
    fn outer_product_sums_in_place_only_into_an_unshared_buffer() {
        let (x, g) = (new_flex(values(6, 1), &[2, 3]), new_flex(values(8, 2), &[2, 4]));
        let expected: Vec<f32> = (0..12)
            .map(|i| {
                let (r, c) = (i / 4, i % 4);
                let start = values(12, 3)[i];
                start
                    + (0..2).map(|k| values(6, 1)[k * 3 + r] * values(8, 2)[k * 4 + c]).sum::<f32>()
            })
            .collect();
        let mut sum = new_flex(values(12, 3), &[3, 4]);
        assert!(add_outer_product::<f32>(&mut sum, &x, &g));
        let got = sum.as_slice::<f32>().unwrap();
        got.iter().zip(&expected).for_each(|(a, b)| assert!((a - b).abs() < 1e-5, "{a} vs {b}"));

        let mut shared = new_flex(values(12, 3), &[3, 4]);
        let other_owner = shared.clone();
        assert!(!add_outer_product::<f32>(&mut shared, &x, &g));
        assert_eq!(shared.as_slice::<f32>().unwrap(), &values(12, 3)[..]);
        drop(other_owner);
        let mut wrong_shape = new_flex(values(12, 3), &[4, 3]);
        assert!(!add_outer_product::<f32>(&mut wrong_shape, &x, &g));
        assert_eq!(wrong_shape.as_slice::<f32>().unwrap(), &values(12, 3)[..]);
    }

    /// The products gemm runs on one thread (`m = 1`, `k = 1`, `n = 1`), run in blocks: close
    /// to f64 sums, accumulating into the output when asked, and the same bits on one and
    /// three threads.
    #[test]
    fn blocked_products_match_sums_on_any_thread_count() {
        for (m, k, n) in [(1, 700, 390), (900, 1, 300), (2, 2, 40_000), (600, 500, 1)] {
            let (a_values, b_values) = (values(m * k, 4), values(k * n, 5));
            let start = values(m * n, 6);
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let (a_flex, b_flex) =
                    (new_flex(a_values.clone(), &[m, k]), new_flex(b_values.clone(), &[k, n]));
                let mut out = start.clone();
                pool.install(|| {
                    accumulate_product(
                        &mut out,
                        &Matrix::new(&a_flex, "a"),
                        &Matrix::new(&b_flex, "b"),
                    )
                });
                out
            };
            let out = run(1);
            assert_eq!(out, run(3), "({m}, {k}, {n})");
            assert!(m * n * k >= 2 * BLOCK_WORK && one_thread_in_gemm(m, n, k));
            for (i, &got) in out.iter().enumerate() {
                let (r, c) = (i / n, i % n);
                let exact = start[i] as f64
                    + (0..k)
                        .map(|p| a_values[r * k + p] as f64 * b_values[p * n + c] as f64)
                        .sum::<f64>();
                assert!(
                    (got as f64 - exact).abs() <= 1e-4 * (1.0 + exact.abs()),
                    "({m},{k},{n}) [{i}]: {got} vs {exact}"
                );
            }
        }
    }
}
