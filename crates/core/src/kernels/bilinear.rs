//! The bilinear query of a feature grid at continuous positions ([`crate::nn::bilinear_query`])
//! as one custom operation, forward and backward.
//!
//! A position `(x, y)` (normalized, in `[-1, 1]`) reads the grid at pixel coordinates
//! `u = clamp(((x + 1) W - 1) / 2, 0, W - 1)` and `v` alike, between the four pixel centres
//! `(u0, v0)`, `(u0 + 1, v0)`, `(u0, v0 + 1)`, `(u0 + 1, v0 + 1)`, `u0 = min(floor(u), W - 2)`,
//! with the weights `(1 - fu)(1 - fv)`, `fu (1 - fv)`, `(1 - fu) fv` and `fu fv` of the fractions
//! `fu = u - u0`, `fv = v - v0`. In burn ops that is four gathers over an index tensor expanded to
//! every channel (each of them a scatter in the backward) and a dozen elementwise products, each
//! with its own buffer and graph node; TRACE and CTG query the map along every step of every
//! trajectory, forward and backward, in each denoising step. Here the forward is one pass over
//! the positions that sums the four corners' channels, and the backward one pass that adds the
//! weighted output gradient back to the corners and writes the positions' gradients:
//!
//! `d out / d u = (1 - fv)(g01 - g00) + fv (g11 - g10)`, `d out / d v = (1 - fu)(g10 - g00) +
//! fu (g11 - g01)`, times `W / 2` (`H / 2`) for the normalized coordinate, and zero where the
//! clamp holds `u` (`v`) at the border (as burn's clamp: the gradient passes at the bounds).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;
use rayon::prelude::*;

use super::unfold::{Pixels, with_pixels};
use super::{HostFloat, TaskBuffer, chunks_or_none, native, new_flex, unsupported, wide, zeroed};
use crate::backend::{Int, Tensor};

/// The custom operation: `grid` `[batch, channels, height, width]` (any strides) read at `pos`
/// `[batch, points, 2]` (any strides) -> `[batch, points, channels]`, contiguous.
#[backend_extension(Flex, Autodiff)]
pub trait BilinearBackend: Backend {
    fn bilinear_query(grid: FloatTensor<Self>, pos: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Sizes of one query.
#[derive(Clone, Copy, Debug, PartialEq)]
struct QueryShape {
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
    points: usize,
}

fn query_shape(grid: &FlexTensor, pos: &FlexTensor) -> QueryShape {
    let (g, p) = (grid.layout().shape(), pos.layout().shape());
    assert!(
        g.num_dims() == 4 && p.num_dims() == 3 && p[0] == g[0] && p[2] == 2,
        "bilinear_query: expected a grid [batch, channels, height, width] and positions \
         [batch, points, 2], got {g:?} and {p:?}"
    );
    assert!(g[2] > 0 && g[3] > 0, "bilinear_query: the grid {g:?} has no pixels");
    QueryShape { batch: g[0], channels: g[1], height: g[2], width: g[3], points: p[1] }
}

/// One axis of a position: the lower corner's pixel, the fraction towards the next one, the
/// corners' distance in pixels (0 on a one-pixel axis) and whether the gradient passes the clamp.
#[derive(Clone, Copy, Debug)]
struct Axis<E> {
    lower: usize,
    fraction: E,
    step: usize,
    passes: bool,
}

impl<E: HostFloat> Axis<E> {
    /// The composite's arithmetic, in `E`: `((p + 1) size - 1) / 2`, clamped to the border
    /// pixels' centres, its lower corner held at `size - 2` so that the upper one is inside.
    #[inline(always)]
    fn new(p: E, size: usize) -> Self {
        let (one, half) = (E::from_f64(1.0), E::from_f64(0.5));
        let raw = ((p + one) * E::from_f64(size as f64) - one) * half;
        let (low, high) = (E::default(), E::from_f64((size - 1) as f64));
        let passes = raw >= low && raw <= high;
        let clamped = if raw < low {
            low
        } else if raw > high {
            high
        } else {
            raw
        };
        let lower = clamped.to_f64().floor().clamp(0.0, (size.max(2) - 2) as f64);
        let fraction = clamped - E::from_f64(lower);
        Axis { lower: lower as usize, fraction, step: usize::from(size > 1), passes }
    }
}

/// The four corners of one position, in the order `(u0, v0)`, `(u0 + 1, v0)`, `(u0, v0 + 1)`,
/// `(u0 + 1, v0 + 1)`: their offsets in the grid's view (image `b`) and their pixels' indices
/// `y W + x`, with the two axes.
#[derive(Clone, Copy, Debug)]
struct Corners<E> {
    at: [usize; 4],
    pixel: [usize; 4],
    u: Axis<E>,
    v: Axis<E>,
}

impl<E: HostFloat> Corners<E> {
    #[inline(always)]
    fn new(view: &Pixels<E>, s: QueryShape, b: usize, p: &[E]) -> Self {
        let (u, v) = (Axis::new(p[0], s.width), Axis::new(p[1], s.height));
        let (x0, y0) = (u.lower, v.lower);
        let (x1, y1) = (x0 + u.step, y0 + v.step);
        let yx = [(y0, x0), (y0, x1), (y1, x0), (y1, x1)];
        Corners {
            at: yx.map(|(y, x)| view.at(b, y, x)),
            pixel: yx.map(|(y, x)| y * s.width + x),
            u,
            v,
        }
    }
    /// The corners' weights.
    #[inline(always)]
    fn weights(&self) -> [E; 4] {
        let one = E::from_f64(1.0);
        let (fu, fv) = (self.u.fraction, self.v.fraction);
        let (gu, gv) = (one - fu, one - fv);
        [gu * gv, fu * gv, gu * fv, fu * fv]
    }
    /// Channel `k` of the four corners.
    #[inline(always)]
    fn values(&self, view: &Pixels<E>, k: usize) -> [E; 4] {
        let stride = view.strides[3];
        self.at.map(|start| view.storage[start + k * stride])
    }
}

/// `[batch, points, channels]` values of the query.
fn forward_host<E: HostFloat>(grid: &FlexTensor, pos: &FlexTensor) -> Vec<E> {
    let s = query_shape(grid, pos);
    let pos = pos.to_contiguous();
    let pos: &[E] = pos.as_slice().expect("contiguous");
    let c = s.channels;
    if s.batch * s.points * c == 0 {
        return Vec::new();
    }
    let mut out = TaskBuffer::new(s.batch * s.points * c);
    with_pixels::<E, _>(grid, |view| {
        out.spare().par_chunks_mut(s.points * c).enumerate().for_each(|(b, image)| {
            let image = zeroed(image);
            wide(
                #[inline(always)]
                || {
                    let pos = &pos[b * s.points * 2..(b + 1) * s.points * 2];
                    for (row, p) in image.chunks_exact_mut(c).zip(pos.chunks_exact(2)) {
                        forward_point(view, Corners::new(view, s, b, p), row);
                    }
                },
            )
        });
    });
    // SAFETY: the loop cut the buffer into images that cover it and zeroed each in its task.
    unsafe { out.into_vec() }
}

/// The channels of one position into `row`.
#[inline(always)]
fn forward_point<E: HostFloat>(view: &Pixels<E>, corners: Corners<E>, row: &mut [E]) {
    let w = corners.weights();
    let c = row.len();
    if view.strides[3] == 1 {
        let g = corners.at.map(|start| &view.storage[start..start + c]);
        for (k, o) in row.iter_mut().enumerate() {
            *o = g[0][k] * w[0] + g[1][k] * w[1] + g[2][k] * w[2] + g[3][k] * w[3];
        }
    } else {
        for (k, o) in row.iter_mut().enumerate() {
            let g = corners.values(view, k);
            *o = g[0] * w[0] + g[1] * w[1] + g[2] * w[2] + g[3] * w[3];
        }
    }
}

/// Which inputs' gradients the backward computes: those the graph tracks. A sampler's frozen
/// map needs none for the grid, and training's positions (rolled out from the data) none for
/// the positions.
#[derive(Clone, Copy, Debug)]
struct Needed {
    grid: bool,
    positions: bool,
}

/// The gradients of the grid (the values of `[batch, height, width, channels]`: channels last)
/// and of the positions (`[batch, points, 2]`) from the output's gradient `grad`; empty where
/// not `needed`.
fn backward_host<E: HostFloat>(
    grad: &FlexTensor,
    grid: &FlexTensor,
    pos: &FlexTensor,
    needed: Needed,
) -> (Vec<E>, Vec<E>) {
    let s = query_shape(grid, pos);
    let (pos, grad) = (pos.to_contiguous(), grad.to_contiguous());
    let (pos, dy): (&[E], &[E]) =
        (pos.as_slice().expect("contiguous"), grad.as_slice().expect("contiguous"));
    let (c, pixels) = (s.channels, s.height * s.width);
    let length = |needed: bool, len: usize| if needed { len } else { 0 };
    let (grid_len, pos_len) = (
        length(needed.grid, s.batch * pixels * c),
        length(needed.positions, s.batch * s.points * 2),
    );
    if s.batch * s.points * c == 0 {
        return (vec![E::default(); grid_len], vec![E::default(); pos_len]);
    }
    let (mut dgrid, mut dpos) = (TaskBuffer::new(grid_len), TaskBuffer::new(pos_len));
    let images = chunks_or_none(dgrid.spare(), pixels * c, s.batch);
    let positions = chunks_or_none(dpos.spare(), s.points * 2, s.batch);
    with_pixels::<E, _>(grid, |view| {
        images.into_par_iter().zip(positions).enumerate().for_each(|(b, (image, dp))| {
            let (mut image, mut dp) = (image.map(zeroed), dp.map(zeroed));
            wide(
                #[inline(always)]
                || {
                    let pos = &pos[b * s.points * 2..(b + 1) * s.points * 2];
                    let dy = &dy[b * s.points * c..(b + 1) * s.points * c];
                    for (q, (p, dy)) in pos.chunks_exact(2).zip(dy.chunks_exact(c)).enumerate() {
                        let corners = Corners::new(view, s, b, p);
                        if let Some(image) = image.as_deref_mut() {
                            add_to_corners(corners, dy, image);
                        }
                        if let Some(dp) = dp.as_deref_mut() {
                            position_gradient(view, s, corners, dy, &mut dp[q * 2..q * 2 + 2]);
                        }
                    }
                },
            )
        });
    });
    // SAFETY: each buffer is empty or cut into one chunk per image, all zeroed in their tasks.
    unsafe { (dgrid.into_vec(), dpos.into_vec()) }
}

/// One position's channels' gradient `dy`, weighted, added to its corners in the channels-last
/// gradient `image` of the grid.
#[inline(always)]
fn add_to_corners<E: HostFloat>(corners: Corners<E>, dy: &[E], image: &mut [E]) {
    let c = dy.len();
    let w = corners.weights();
    for (&pixel, &weight) in corners.pixel.iter().zip(&w) {
        for (t, &d) in image[pixel * c..(pixel + 1) * c].iter_mut().zip(dy) {
            *t += d * weight;
        }
    }
}

/// The gradient of one position (`dp`, its two coordinates) from its channels' gradient `dy`.
#[inline(always)]
fn position_gradient<E: HostFloat>(
    view: &Pixels<E>,
    s: QueryShape,
    corners: Corners<E>,
    dy: &[E],
    dp: &mut [E],
) {
    let one = E::from_f64(1.0);
    let (fu, fv) = (corners.u.fraction, corners.v.fraction);
    let (mut du, mut dv) = (E::default(), E::default());
    for (k, &d) in dy.iter().enumerate() {
        let [g00, g01, g10, g11] = corners.values(view, k);
        du += d * ((one - fv) * (g01 - g00) + fv * (g11 - g10));
        dv += d * ((one - fu) * (g10 - g00) + fu * (g11 - g01));
    }
    // d u / d x = W / 2, d v / d y = H / 2
    let zero = E::default();
    dp[0] = if corners.u.passes { du * E::from_f64(s.width as f64 / 2.0) } else { zero };
    dp[1] = if corners.v.passes { dv * E::from_f64(s.height as f64 / 2.0) } else { zero };
}

fn run_forward(grid: &FlexTensor, pos: &FlexTensor) -> FlexTensor {
    let s = query_shape(grid, pos);
    let shape = [s.batch, s.points, s.channels];
    match (grid.dtype(), pos.dtype()) {
        (DType::F32, DType::F32) => new_flex(forward_host::<f32>(grid, pos), &shape),
        (DType::F64, DType::F64) => new_flex(forward_host::<f64>(grid, pos), &shape),
        (other, _) => unsupported("bilinear_query", other),
    }
}

impl BilinearBackend for Flex {
    fn bilinear_query(grid: FlexTensor, pos: FlexTensor) -> FlexTensor {
        run_forward(&grid, &pos)
    }
}

/// What the backward reads: the inputs (shared storage, not copies).
#[derive(Clone, Debug)]
struct Saved {
    grid: FlexTensor,
    pos: FlexTensor,
}

#[derive(Debug)]
struct BilinearBackward;

impl Backward<Flex, 2> for BilinearBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let Saved { grid, pos } = ops.state;
        let s = query_shape(&grid, &pos);
        let [grid_node, pos_node] = ops.parents;
        let needed = Needed { grid: grid_node.is_some(), positions: pos_node.is_some() };
        macro_rules! typed {
            ($e:ty) => {{
                let (dgrid, dpos) = backward_host::<$e>(&grad, &grid, &pos, needed);
                let grid_shape = [s.batch, s.height, s.width, s.channels];
                (
                    needed.grid.then(|| new_flex(dgrid, &grid_shape).permute(&[0, 3, 1, 2])),
                    needed.positions.then(|| new_flex(dpos, &[s.batch, s.points, 2])),
                )
            }};
        }
        let (dgrid, dpos) = match grad.dtype() {
            DType::F32 => typed!(f32),
            DType::F64 => typed!(f64),
            other => unsupported("bilinear_query backward", other),
        };
        for (parent, value) in [(grid_node, dgrid), (pos_node, dpos)] {
            if let (Some(node), Some(value)) = (parent, value) {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl<C: CheckpointStrategy> BilinearBackend for Autodiff<Flex, C> {
    fn bilinear_query(grid: FloatTensor<Self>, pos: FloatTensor<Self>) -> FloatTensor<Self> {
        let (grid, grid_node) = grid.into_parts();
        let (pos, pos_node) = pos.into_parts();
        let prep = BilinearBackward.prepare::<C>([grid_node, pos_node]);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = run_forward(&grid, &pos);
                prep.finish(Saved { grid, pos }, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(run_forward(&grid, &pos)),
        }
    }
}

/// Bilinear query of `grid` (`[batch, C, H, W]`, any strides) at `pos` (`[batch, N, 2]`) ->
/// `[batch, N, C]`, as [`crate::nn::bilinear_query`] documents: the custom operation on flex,
/// [`composite`] elsewhere.
pub fn bilinear_query(grid: Tensor<4>, pos: Tensor<3>) -> Tensor<3> {
    if !native(&grid) || pos.dtype() != grid.dtype() {
        return composite(grid, pos);
    }
    Tensor::from_dispatch(<Dispatch as BilinearBackend>::bilinear_query(
        grid.into_dispatch(),
        pos.into_dispatch(),
    ))
}

/// [`bilinear_query`] in burn ops: four gathers and their weighted sum.
pub fn composite(grid: Tensor<4>, pos: Tensor<3>) -> Tensor<3> {
    let [b, c, h, w] = grid.dims();
    let n = pos.dims()[1];
    // continuous pixel coordinates, clamped to the centres of border pixels
    let u = ((pos.clone().narrow(2, 0, 1) + 1.0) * (w as f64) - 1.0) * 0.5; // [b, n, 1]
    let v = ((pos.narrow(2, 1, 1) + 1.0) * (h as f64) - 1.0) * 0.5;
    let u = u.clamp(0.0, (w - 1) as f64);
    let v = v.clamp(0.0, (h - 1) as f64);
    let u0 = u.clone().detach().floor().clamp(0.0, (w.max(2) - 2) as f64);
    let v0 = v.clone().detach().floor().clamp(0.0, (h.max(2) - 2) as f64);
    let fu = u - u0.clone(); // in [0, 1]
    let fv = v - v0.clone();
    let u0i: Tensor<3, Int> = u0.int();
    let v0i: Tensor<3, Int> = v0.int();
    let flat = grid.reshape([b, c, h * w]);
    let (du, dv) = (if w > 1 { 1 } else { 0 }, if h > 1 { w as i64 } else { 0 });
    let base = v0i * (w as i64) + u0i; // [b, n, 1]
    let gather = |off: i64| -> Tensor<3> {
        let idx = (base.clone() + off).reshape([b, 1, n]).expand([b, c, n]);
        flat.clone().gather(2, idx) // [b, c, n]
    };
    let g00 = gather(0);
    let g01 = gather(du);
    let g10 = gather(dv);
    let g11 = gather(dv + du);
    let fu = fu.reshape([b, 1, n]);
    let fv = fv.reshape([b, 1, n]);
    let one_u = fu.clone().neg() + 1.0;
    let one_v = fv.clone().neg() + 1.0;
    let out = g00 * one_u.clone() * one_v.clone()
        + g01 * fu.clone() * one_v
        + g10 * one_u * fv.clone()
        + g11 * fu * fv;
    out.swap_dims(1, 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};
    use crate::kernels::{LAYOUTS, Layout, test_values};

    const SIZES: [(usize, usize, usize, usize, usize); 3] =
        [(2, 3, 5, 7, 11), (1, 4, 1, 6, 5), (2, 1, 4, 1, 5)];

    /// Positions inside the grid, near its border and outside it (clamped), none on a pixel
    /// centre or a bound, where the derivative jumps.
    fn positions(n: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 37 + 11) % 61) as f32 / 25.0 - 1.213).collect()
    }

    /// A `[b, c, h, w]` grid stored in `layout`, its leaf, and the query's inputs.
    fn grid(
        (b, c, h, w): (usize, usize, usize, usize),
        layout: Layout,
        device: &crate::backend::Device,
    ) -> (Tensor<4>, Tensor<4>) {
        let values = test_values(b * c * h * w, 3);
        match layout {
            Layout::ChannelMajor => {
                let leaf = tensor(values, [b, c, h, w], device).require_grad();
                (leaf.clone(), leaf)
            }
            Layout::ChannelsLast => {
                let leaf = tensor(values, [b, h, w, c], device).require_grad();
                (leaf.clone().permute([0, 3, 1, 2]), leaf)
            }
        }
    }

    /// Values and the gradients of the grid and of the positions equal the composite's, for
    /// both layouts of the grid and one-pixel axes.
    #[test]
    fn custom_op_equals_the_composite_values_and_gradients() {
        let device = cpu().autodiff();
        for (b, c, h, w, n) in SIZES {
            for layout in LAYOUTS {
                let run = |fused: bool| {
                    let (g, leaf) = grid((b, c, h, w), layout, &device);
                    let pos = tensor(positions(b * n * 2), [b, n, 2], &device).require_grad();
                    let y = if fused {
                        bilinear_query(g, pos.clone())
                    } else {
                        composite(g, pos.clone())
                    };
                    let probe = tensor(test_values(b * n * c, 5), [b, n, c], &device);
                    let grads = (y.clone() * probe).sum().backward();
                    [
                        to_vec(y),
                        to_vec(leaf.grad(&grads).unwrap()),
                        to_vec(pos.grad(&grads).unwrap()),
                    ]
                };
                let (fast, slow) = (run(true), run(false));
                for (k, what) in ["value", "grid gradient", "position gradient"].iter().enumerate()
                {
                    assert_eq!(fast[k].len(), slow[k].len(), "{what}");
                    for (i, (x, y)) in fast[k].iter().zip(&slow[k]).enumerate() {
                        assert!(
                            (x - y).abs() <= 1e-5 * y.abs().max(1.0),
                            "{what}[{i}] ({b}, {c}, {h}, {w}, {layout:?}): {x} vs {y}"
                        );
                    }
                }
            }
        }
    }

    /// With constant positions (training's) the grid's gradient alone is computed, and equals
    /// the composite's.
    #[test]
    fn grid_gradient_without_the_positions_gradient() {
        let device = cpu().autodiff();
        let (b, c, h, w, n) = SIZES[0];
        let run = |fused: bool| {
            let (g, leaf) = grid((b, c, h, w), Layout::ChannelsLast, &device);
            let pos = tensor(positions(b * n * 2), [b, n, 2], &device);
            let y = if fused { bilinear_query(g, pos) } else { composite(g, pos) };
            let probe = tensor(test_values(b * n * c, 5), [b, n, c], &device);
            to_vec(leaf.grad(&(y * probe).sum().backward()).unwrap())
        };
        let (fast, slow) = (run(true), run(false));
        assert_eq!(fast.len(), slow.len());
        for (i, (x, y)) in fast.iter().zip(&slow).enumerate() {
            assert!((x - y).abs() <= 1e-5 * y.abs().max(1.0), "grid gradient[{i}]: {x} vs {y}");
        }
    }

    /// The positions' gradient is the central difference of the query: the query is linear in
    /// each coordinate between pixel centres, so a step that stays inside a cell gives it
    /// exactly (up to rounding). A clamped coordinate has none.
    #[test]
    fn position_gradient_is_the_central_difference() {
        let device = cpu().autodiff();
        let (b, c, h, w, n) = (1, 2, 6, 5, 13);
        let (g, _) = grid((b, c, h, w), Layout::ChannelsLast, &device);
        let g = g.detach();
        let probe = tensor(test_values(b * n * c, 7), [b, n, c], &device);
        let base = positions(b * n * 2);
        let value = |p: Vec<f32>| -> f32 {
            let y = bilinear_query(g.clone(), tensor(p, [b, n, 2], &device));
            to_vec((y * probe.clone()).sum())[0]
        };
        let pos = tensor(base.clone(), [b, n, 2], &device).require_grad();
        let grads = (bilinear_query(g.clone(), pos.clone()) * probe.clone()).sum().backward();
        let analytic = to_vec(pos.grad(&grads).unwrap());
        // a step of 1e-3 pixels in normalized units, per coordinate
        let mut compared = 0;
        for (i, &p) in base.iter().enumerate() {
            let size = if i % 2 == 0 { w } else { h };
            let step = 2e-3 / size as f32;
            let pixel = ((p + 1.0) * size as f32 - 1.0) * 0.5;
            let distance_to_centre = (pixel - pixel.round()).abs() * 2.0 / size as f32;
            if distance_to_centre <= step {
                continue;
            }
            let (mut up, mut down) = (base.clone(), base.clone());
            up[i] += step;
            down[i] -= step;
            let numeric = (value(up) - value(down)) / (2.0 * step);
            compared += 1;
            assert!(
                (numeric - analytic[i]).abs() <= 2e-2 * analytic[i].abs().max(1.0),
                "position {i} (pixel {pixel}): {} analytic vs {numeric} numeric",
                analytic[i]
            );
        }
        assert!(compared >= n, "{compared} coordinates compared");
        assert!(analytic.iter().any(|v| v.abs() > 1e-3), "some gradient is not zero");
    }
}
