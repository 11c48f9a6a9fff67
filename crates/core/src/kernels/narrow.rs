//! Products of a few rows with the transpose of a row-major matrix, `out[i, j] = a_i . b_j`,
//! as register-blocked dot products.
//!
//! This is the input gradient of a linear layer at a small batch, `dx = g W^T`: `W [in, out]`
//! is row-major, so its transpose is read along the rows of `W`. gemm packs that whole operand
//! into panels on every call (8 MB of traffic for a 1072 x 1024 weight, to multiply 16 rows),
//! which was 18 % of the batch-16 MLP rollout. Here each row of `W` is read once from memory
//! and met by every row of `a` while it is in L1, with no packing. On the rollout's shapes this
//! took a third of gemm's time (16 x 1024 x 1072: 0.24 ms against 0.72 ms on 2 threads; the
//! `linear_b16_1072to1024_fwd_bwd` row of `cargo bench -p motionkit-core --bench blocks`
//! measures the layer); past about 100 rows gemm's packed panels win, so [`product_nt`]
//! declines them.
//!
//! Each output element is one thread's dot product: eight FMA lanes over the shared length,
//! added up in a fixed tree, then the tail. So the result does not depend on the thread count.
//! It uses FMA where the CPU has AVX2 and FMA, like gemm's own kernels; elsewhere it declines
//! and the caller runs gemm.

use std::mem::MaybeUninit;

use super::OutPtr;

/// The most rows of `a` this kernel takes; above it gemm is faster.
pub(crate) const MAX_ROWS: usize = 64;

/// Rows of equal length inside a slice: row `r` is `data[start + r * stride..][..len]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Rows<'a> {
    pub data: &'a [f32],
    pub start: usize,
    pub rows: usize,
    pub len: usize,
    pub stride: usize,
}

impl Rows<'_> {
    /// Whether every row lies inside `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0 || self.start + (self.rows - 1) * self.stride + self.len <= self.data.len()
    }
}

/// `out [a.rows, b.rows]` (row-major) `= a b^T`, every element written, or `None` (nothing
/// written) when the shapes are outside this kernel's range or the CPU lacks AVX2 + FMA.
pub(crate) fn product_nt(a: Rows, b: Rows, out: &mut [MaybeUninit<f32>]) -> Option<()> {
    assert_eq!(a.len, b.len, "product_nt: row lengths {} and {} differ", a.len, b.len);
    assert_eq!(out.len(), a.rows * b.rows, "product_nt: output of {} elements", out.len());
    assert!(a.in_bounds() && b.in_bounds(), "product_nt: rows outside their storage");
    if a.rows == 0 || a.rows > MAX_ROWS || b.rows == 0 || a.len == 0 {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        run_threaded(a, b, out);
        return Some(());
    }
    None
}

/// The columns of `out` in contiguous ranges, one per thread (multiples of the tile width).
#[cfg(target_arch = "x86_64")]
fn run_threaded(a: Rows, b: Rows, out: &mut [MaybeUninit<f32>]) {
    let n = b.rows;
    let work = a.rows * n * a.len;
    let threads = if work < 1 << 18 { 1 } else { rayon::current_num_threads().max(1) };
    let per_thread = n.div_ceil(threads).next_multiple_of(avx2::COLS);
    let out = OutPtr(out.as_mut_ptr().cast::<f32>());
    rayon::scope(|scope| {
        for t in 0..threads {
            let columns = (t * per_thread).min(n)..((t + 1) * per_thread).min(n);
            if columns.is_empty() {
                continue;
            }
            scope.spawn(move |_| {
                let out = out;
                // SAFETY: AVX2 and FMA were detected by the caller; `a` and `b` are in bounds
                // (checked in `product_nt`); `out` has a.rows * n elements, and each thread
                // writes only the elements of its own column range.
                unsafe { avx2::columns(a, b, columns, out.0) }
            });
        }
    });
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::Rows;

    /// Rows of `a` per register tile.
    const ROWS: usize = 4;
    /// Rows of `b` (output columns) per register tile: 4 x 3 accumulators, 3 loads of `b` and
    /// one of `a` fill the 16 registers.
    pub(super) const COLS: usize = 3;
    const LANES: usize = 8;

    /// `out[i, j] = a_i . b_j` for every row `i` of `a` and `j` in `columns`.
    ///
    /// # Safety
    /// AVX2 and FMA are available, both operands' rows are in bounds, and `out` holds
    /// `a.rows * b.rows` elements.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn columns(a: Rows, b: Rows, columns: Range<usize>, out: *mut f32) {
        let n = b.rows;
        let mut j = columns.start;
        while j < columns.end {
            let width = (columns.end - j).min(COLS);
            let mut i = 0;
            while i < a.rows {
                let height = (a.rows - i).min(ROWS);
                // SAFETY: rows i..i + height of `a` and j..j + width of `b` exist, and the
                // tile's outputs lie inside `out` (the caller's contract).
                unsafe { tile_dispatch(a, b, i, j, height, width, n, out) };
                i += height;
            }
            j += width;
        }
    }

    /// The tile of `height` rows of `a` and `width` rows of `b` at `(i, j)`, with the constant
    /// sizes the loops unroll to.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_dispatch(
        a: Rows,
        b: Rows,
        i: usize,
        j: usize,
        height: usize,
        width: usize,
        n: usize,
        out: *mut f32,
    ) {
        macro_rules! run {
            ($r:literal, $c:literal) => {{
                let sums = unsafe { tile::<$r, $c>(a, b, i, j) };
                for (r, row) in sums.iter().enumerate() {
                    for (c, value) in row.iter().enumerate() {
                        unsafe { *out.add((i + r) * n + j + c) = *value };
                    }
                }
            }};
        }
        match (height, width) {
            (4, 3) => run!(4, 3),
            (4, 2) => run!(4, 2),
            (4, 1) => run!(4, 1),
            (3, 3) => run!(3, 3),
            (3, 2) => run!(3, 2),
            (3, 1) => run!(3, 1),
            (2, 3) => run!(2, 3),
            (2, 2) => run!(2, 2),
            (2, 1) => run!(2, 1),
            (1, 3) => run!(1, 3),
            (1, 2) => run!(1, 2),
            _ => run!(1, 1),
        }
    }

    /// The `R x C` dot products of rows `i..i + R` of `a` with rows `j..j + C` of `b`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const R: usize, const C: usize>(
        a: Rows,
        b: Rows,
        i: usize,
        j: usize,
    ) -> [[f32; C]; R] {
        let k = a.len;
        // SAFETY (all pointer reads below): the rows are in bounds (the caller's contract), and
        // every offset is below `k` within its row.
        let a_row: [*const f32; R] =
            std::array::from_fn(|r| unsafe { a.data.as_ptr().add(a.start + (i + r) * a.stride) });
        let b_row: [*const f32; C] =
            std::array::from_fn(|c| unsafe { b.data.as_ptr().add(b.start + (j + c) * b.stride) });
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        let chunks = k / LANES;
        for chunk in 0..chunks {
            let at = chunk * LANES;
            let bv: [__m256; C] =
                std::array::from_fn(|c| unsafe { _mm256_loadu_ps(b_row[c].add(at)) });
            for r in 0..R {
                let av = unsafe { _mm256_loadu_ps(a_row[r].add(at)) };
                for c in 0..C {
                    acc[r][c] = _mm256_fmadd_ps(av, bv[c], acc[r][c]);
                }
            }
        }
        let mut sums = [[0.0f32; C]; R];
        for r in 0..R {
            for c in 0..C {
                let mut lanes = [0.0f32; LANES];
                unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc[r][c]) };
                let mut sum = ((lanes[0] + lanes[4]) + (lanes[2] + lanes[6]))
                    + ((lanes[1] + lanes[5]) + (lanes[3] + lanes[7]));
                for p in chunks * LANES..k {
                    sum += unsafe { *a_row[r].add(p) * *b_row[c].add(p) };
                }
                sums[r][c] = sum;
            }
        }
        sums
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    /// Every tile shape and tail (rows 1..=9 against 1..=7 columns, lengths with and without a
    /// remainder of 8), with row strides wider than the rows, against f64 dot products.
    #[test]
    fn matches_dot_products_for_every_tile_and_tail() {
        for (m, n, k) in [(1, 1, 1), (5, 7, 13), (9, 4, 16), (16, 11, 67), (64, 10, 300)] {
            let (a_stride, b_stride) = (k + 3, k + 1);
            let a_data = values(m * a_stride, 1);
            let b_data = values(n * b_stride + 2, 2);
            let a = Rows { data: &a_data, start: 0, rows: m, len: k, stride: a_stride };
            let b = Rows { data: &b_data, start: 2, rows: n, len: k, stride: b_stride };
            let mut out = vec![MaybeUninit::new(f32::NAN); m * n];
            if product_nt(a, b, &mut out).is_none() {
                eprintln!("no AVX2 + FMA here: the kernel declines and callers use gemm");
                return;
            }
            for i in 0..m {
                for j in 0..n {
                    let exact: f64 = (0..k)
                        .map(|p| {
                            a_data[i * a_stride + p] as f64 * b_data[2 + j * b_stride + p] as f64
                        })
                        .sum();
                    // SAFETY: product_nt wrote every element.
                    let got = unsafe { out[i * n + j].assume_init() } as f64;
                    assert!(
                        (got - exact).abs() <= 1e-5 * (1.0 + exact.abs()),
                        "({m},{n},{k}) [{i},{j}]: {got} vs {exact}"
                    );
                }
            }
        }
    }

    #[test]
    fn declines_too_many_rows() {
        let data = values((MAX_ROWS + 1) * 8, 3);
        let a = Rows { data: &data, start: 0, rows: MAX_ROWS + 1, len: 8, stride: 8 };
        let b = Rows { data: &data, start: 0, rows: 2, len: 8, stride: 8 };
        let mut out = vec![MaybeUninit::new(0.0); (MAX_ROWS + 1) * 2];
        assert!(product_nt(a, b, &mut out).is_none());
    }

    /// The result does not depend on the number of threads.
    #[test]
    fn same_bits_on_one_and_two_threads() {
        let (m, n, k) = (16, 1000, 600);
        let (a_data, b_data) = (values(m * k, 4), values(n * k, 5));
        let a = Rows { data: &a_data, start: 0, rows: m, len: k, stride: k };
        let b = Rows { data: &b_data, start: 0, rows: n, len: k, stride: k };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut out = vec![MaybeUninit::new(0.0f32); m * n];
            let done = pool.install(|| product_nt(a, b, &mut out));
            // SAFETY: product_nt wrote every element.
            done.map(|()| out.iter().map(|v| unsafe { v.assume_init() }).collect::<Vec<f32>>())
        };
        assert_eq!(run(1), run(2));
    }
}
