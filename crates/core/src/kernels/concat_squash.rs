//! The gating of a ConcatSquash layer (FFJORD's CNF) with its tangents, as one custom operation.
//!
//! A ConcatSquash layer is `u = (x W + c) g + b` with a per-code gate `g` and shift `b`, and
//! softplus after it except at the last layer. The exact divergence pushes tangents `t` through
//! the same layer: `t' = (t W) g σ(u)` (`σ` the sigmoid, softplus's slope; no slope at the last
//! layer). Both products use the same `W`, so the caller stacks the values and the tangents as
//! rows of one tensor `q = [x, t_1, .., t_d] W` (`[F, N, 1 + d, O]`, one GEMM) and this
//! operation does everything after it in one pass:
//!
//! `out_0 = softplus(u)`, `u = (q_0 + c) g + b`; `out_r = q_r g σ(u)` for `r = 1..=d`.
//!
//! In burn ops that is a broadcast add, product and sum, the softplus and sigmoid, and two more
//! broadcast products for the tangents, each with its own buffer and backward. The backward here
//! is one pass as well, with `C = Σ_r dout_r q_r`:
//!
//! `du = dout_0 σ + C g σ (1 - σ)`, `dq_0 = du g`, `dq_r = dout_r g σ`,
//! `dg = Σ_n du (q_0 + c) + C σ`, `db = Σ_n du`, `dc = Σ_{f,n} du g`.
//!
//! Without softplus (the last layer) `out_0 = u`, `out_r = q_r g`, the same with `σ = 1`.
//! The sums over points run per fixed block of rows and add up in block order, so the result does
//! not depend on the number of threads.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;
use rayon::prelude::*;

use super::{
    HostFloat, activate_slice, as_uninit, host_values, native, new_flex, unsupported, wide,
};
use crate::backend::Tensor;
use crate::nn::Activation;

/// The custom operation: `q` `[F, N, R, O]` (row 0 the values' products, rows 1.. the
/// tangents'), `linear_bias` `[O]`, `gate` and `shift` `[F, O]`; returns `[F, N, R, O]`.
#[backend_extension(Flex, Autodiff)]
pub trait ConcatSquashBackend: Backend {
    fn concat_squash(
        q: FloatTensor<Self>,
        linear_bias: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        softplus: bool,
    ) -> FloatTensor<Self>;
}

/// The sizes of one call.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Sizes {
    frames: usize,
    points: usize,
    rows: usize,
    width: usize,
}

impl Sizes {
    fn of(q: &FlexTensor, linear_bias: &FlexTensor, gate: &FlexTensor, shift: &FlexTensor) -> Self {
        let (sq, sc, sg, sb) = (
            q.layout().shape(),
            linear_bias.layout().shape(),
            gate.layout().shape(),
            shift.layout().shape(),
        );
        assert!(
            sq.num_dims() == 4 && sc.num_dims() == 1 && sg.num_dims() == 2 && sb.num_dims() == 2,
            "concat_squash: shapes [F, N, R, O], [O], [F, O], [F, O] expected, got {sq:?}, {sc:?}, \
             {sg:?} and {sb:?}"
        );
        let sizes = Self { frames: sq[0], points: sq[1], rows: sq[2], width: sq[3] };
        let (f, o) = (sizes.frames, sizes.width);
        assert!(
            sc[0] == o && sg[0] == f && sg[1] == o && sb[0] == f && sb[1] == o,
            "concat_squash: bias {sc:?}, gate {sg:?} and shift {sb:?} do not match the products \
             {sq:?} (expected [{o}], [{f}, {o}], [{f}, {o}])"
        );
        assert!(sizes.rows >= 1, "concat_squash: at least the value row is needed, got {sq:?}");
        sizes
    }

    /// Elements of one point: its value row and its tangent rows.
    fn block(&self) -> usize {
        self.rows * self.width
    }
}

/// What the backward needs: the inputs (the pre-activation is recomputed from them).
#[derive(Clone, Debug)]
struct Saved {
    q: FlexTensor,
    linear_bias: FlexTensor,
    gate: FlexTensor,
    shift: FlexTensor,
    softplus: bool,
    sizes: Sizes,
}

/// Points per block of the parallel passes (fixed, so sums are grouped the same way on any
/// number of threads).
const POINTS_PER_BLOCK: usize = 64;

/// `u = (q_0 + c) g + b` of one point into `u`.
#[inline(always)]
fn pre_activation<E: HostFloat>(q0: &[E], c: &[E], g: &[E], b: &[E], u: &mut [E]) {
    for ((((u, &q), &c), &g), &b) in u.iter_mut().zip(q0).zip(c).zip(g).zip(b) {
        *u = (q + c) * g + b;
    }
}

/// Softplus of `u` in place with its slope in `slope`, or the identity with slope 1.
#[inline(always)]
fn squash<E: HostFloat>(u: &mut [E], slope: &mut [E], softplus: bool) {
    if softplus {
        // SAFETY: `activate_slice` writes a derivative to every element of the slope.
        activate_slice(Activation::Softplus, u, Some(unsafe { as_uninit(slope) }));
    } else {
        slope.fill(E::from_f64(1.0));
    }
}

fn forward_host<E: HostFloat>(
    q: &FlexTensor,
    linear_bias: &FlexTensor,
    gate: &FlexTensor,
    shift: &FlexTensor,
    softplus: bool,
) -> FlexTensor {
    let sizes = Sizes::of(q, linear_bias, gate, shift);
    let Sizes { frames, points, rows, width } = sizes;
    let q_contiguous = q.to_contiguous();
    let qs = q_contiguous.as_slice::<E>().expect("contiguous");
    let (c, g, b) =
        (host_values::<E>(linear_bias), host_values::<E>(gate), host_values::<E>(shift));
    let block = sizes.block();
    let mut out = vec![E::default(); frames * points * block];
    out.par_chunks_mut(block * POINTS_PER_BLOCK).enumerate().for_each(|(chunk, out)| {
        wide(
            #[inline(always)]
            || {
                let (mut slope, mut scale) = (vec![E::default(); width], vec![E::default(); width]);
                for (k, out) in out.chunks_mut(block).enumerate() {
                    let point = chunk * POINTS_PER_BLOCK + k;
                    let frame = point / points;
                    let (g, b) = (&g[frame * width..][..width], &b[frame * width..][..width]);
                    let (q0, qt) = qs[point * block..][..block].split_at(width);
                    let (out0, out_t) = out.split_at_mut(width);
                    pre_activation(q0, &c, g, b, out0);
                    if rows == 1 {
                        if softplus {
                            activate_slice(Activation::Softplus, out0, None);
                        }
                        continue;
                    }
                    squash(out0, &mut slope, softplus);
                    for ((scale, &g), &s) in scale.iter_mut().zip(g).zip(&slope) {
                        *scale = g * s;
                    }
                    for (qr, out_r) in qt.chunks_exact(width).zip(out_t.chunks_exact_mut(width)) {
                        for ((o, &q), &s) in out_r.iter_mut().zip(qr).zip(&scale) {
                            *o = q * s;
                        }
                    }
                }
            },
        )
    });
    new_flex(out, &[frames, points, rows, width])
}

/// Partial sums of the small parameters' gradients over one block of one frame's points.
struct Partial<E> {
    frame: usize,
    /// `[O]`, each
    gate: Vec<E>,
    shift: Vec<E>,
    linear_bias: Vec<E>,
}

/// Scratch rows of one point in the backward.
struct Scratch<E> {
    pre: Vec<E>,
    slope: Vec<E>,
    tangents: Vec<E>,
    du: Vec<E>,
}

/// The inputs of the backward as host slices.
struct Inputs<'a, E> {
    sizes: Sizes,
    softplus: bool,
    dy: &'a [E],
    q: &'a [E],
    c: &'a [E],
    g: &'a [E],
    b: &'a [E],
}

/// The backward over the points `first..first + count` of `frame`, writing their `dq` rows
/// (when given) and returning the block's sums.
fn backward_block<E: HostFloat>(
    inputs: &Inputs<E>,
    frame: usize,
    first: usize,
    count: usize,
    dq: Option<&mut [E]>,
) -> Partial<E> {
    wide(
        #[inline(always)]
        || backward_block_inline(inputs, frame, first, count, dq),
    )
}

#[inline(always)]
fn backward_block_inline<E: HostFloat>(
    inputs: &Inputs<E>,
    frame: usize,
    first: usize,
    count: usize,
    mut dq: Option<&mut [E]>,
) -> Partial<E> {
    let Sizes { points, width, .. } = inputs.sizes;
    let block = inputs.sizes.block();
    let (one, softplus) = (E::from_f64(1.0), inputs.softplus);
    let zero = || vec![E::default(); width];
    let mut partial = Partial { frame, gate: zero(), shift: zero(), linear_bias: zero() };
    let Scratch { mut pre, mut slope, mut tangents, mut du } =
        Scratch { pre: zero(), slope: zero(), tangents: zero(), du: zero() };
    let (gf, bf) = (&inputs.g[frame * width..][..width], &inputs.b[frame * width..][..width]);
    for k in 0..count {
        let point = frame * points + first + k;
        let (q0, qt) = inputs.q[point * block..][..block].split_at(width);
        let (dy0, dyt) = inputs.dy[point * block..][..block].split_at(width);
        // the slope at u (`du` holds u and then softplus(u), unused)
        pre_activation(q0, inputs.c, gf, bf, &mut du);
        squash(&mut du, &mut slope, softplus);
        for ((p, &q), &c) in pre.iter_mut().zip(q0).zip(inputs.c) {
            *p = q + c;
        }
        tangents.fill(E::default());
        for (qr, dyr) in qt.chunks_exact(width).zip(dyt.chunks_exact(width)) {
            for ((t, &q), &d) in tangents.iter_mut().zip(qr).zip(dyr) {
                *t += q * d;
            }
        }
        for ((((du, &d0), &s), &t), &g) in du.iter_mut().zip(dy0).zip(&slope).zip(&tangents).zip(gf)
        {
            let curvature = if softplus { s * (one - s) } else { E::default() };
            *du = d0 * s + t * g * curvature;
        }
        for o in 0..width {
            partial.gate[o] += du[o] * pre[o] + tangents[o] * slope[o];
            partial.shift[o] += du[o];
            partial.linear_bias[o] += du[o] * gf[o];
        }
        if let Some(dq) = dq.as_deref_mut() {
            let (dq0, dqt) = dq[k * block..][..block].split_at_mut(width);
            for ((o, &d), &g) in dq0.iter_mut().zip(&du).zip(gf) {
                *o = d * g;
            }
            // `tangents` is free now: the tangents' scale g σ
            for ((t, &g), &s) in tangents.iter_mut().zip(gf).zip(&slope) {
                *t = g * s;
            }
            for (dqr, dyr) in dqt.chunks_exact_mut(width).zip(dyt.chunks_exact(width)) {
                for ((o, &d), &s) in dqr.iter_mut().zip(dyr).zip(&tangents) {
                    *o = d * s;
                }
            }
        }
    }
    partial
}

/// Gradients of `q` (when `want_q`), `linear_bias`, `gate` and `shift` from the output gradient.
fn backward_host<E: HostFloat>(
    grad: &FlexTensor,
    saved: &Saved,
    want_q: bool,
) -> (Option<FlexTensor>, FlexTensor, FlexTensor, FlexTensor) {
    let sizes = saved.sizes;
    let Sizes { frames, points, rows, width } = sizes;
    let block = sizes.block();
    let (dy, q) = (grad.to_contiguous(), saved.q.to_contiguous());
    let (dy, q) = (dy.as_slice::<E>().expect("contiguous"), q.as_slice::<E>().expect("contiguous"));
    let (c, g, b) = (
        host_values::<E>(&saved.linear_bias),
        host_values::<E>(&saved.gate),
        host_values::<E>(&saved.shift),
    );
    let inputs = Inputs { sizes, softplus: saved.softplus, dy, q, c: &c, g: &g, b: &b };
    let mut dq = vec![E::default(); if want_q { q.len() } else { 0 }];
    let per_block = |(frame, k): (usize, usize), dq: Option<&mut [E]>| {
        let first = k * POINTS_PER_BLOCK;
        backward_block(&inputs, frame, first, POINTS_PER_BLOCK.min(points - first), dq)
    };
    // blocks never cross frames; `collect` keeps their order, so the sums below add in the
    // same order on any number of threads
    let partials: Vec<Partial<E>> = if want_q {
        dq.par_chunks_mut((points * block).max(1))
            .enumerate()
            .flat_map(|(frame, dq)| {
                dq.par_chunks_mut(POINTS_PER_BLOCK * block)
                    .enumerate()
                    .map(move |(k, dq)| per_block((frame, k), Some(dq)))
            })
            .collect()
    } else {
        let blocks = points.div_ceil(POINTS_PER_BLOCK);
        (0..frames * blocks)
            .into_par_iter()
            .map(|i| per_block((i / blocks, i % blocks), None))
            .collect()
    };
    let (mut dg, mut db, mut dc) = (
        vec![E::default(); frames * width],
        vec![E::default(); frames * width],
        vec![E::default(); width],
    );
    for p in &partials {
        let row = p.frame * width..(p.frame + 1) * width;
        dg[row.clone()].iter_mut().zip(&p.gate).for_each(|(t, v)| *t += *v);
        db[row].iter_mut().zip(&p.shift).for_each(|(t, v)| *t += *v);
        dc.iter_mut().zip(&p.linear_bias).for_each(|(t, v)| *t += *v);
    }
    (
        want_q.then(|| new_flex(dq, &[frames, points, rows, width])),
        new_flex(dc, &[width]),
        new_flex(dg, &[frames, width]),
        new_flex(db, &[frames, width]),
    )
}

fn run_forward(
    q: &FlexTensor,
    linear_bias: &FlexTensor,
    gate: &FlexTensor,
    shift: &FlexTensor,
    softplus: bool,
) -> FlexTensor {
    match q.dtype() {
        DType::F32 => forward_host::<f32>(q, linear_bias, gate, shift, softplus),
        DType::F64 => forward_host::<f64>(q, linear_bias, gate, shift, softplus),
        other => unsupported("concat_squash", other),
    }
}

impl ConcatSquashBackend for Flex {
    fn concat_squash(
        q: FlexTensor,
        linear_bias: FlexTensor,
        gate: FlexTensor,
        shift: FlexTensor,
        softplus: bool,
    ) -> FlexTensor {
        run_forward(&q, &linear_bias, &gate, &shift, softplus)
    }
}

#[derive(Debug)]
struct ConcatSquashBackward;

impl Backward<Flex, 4> for ConcatSquashBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let saved = ops.state;
        let [q, c, g, b] = ops.parents;
        let want_q = q.is_some();
        let (dq, dc, dg, db) = match grad.dtype() {
            DType::F32 => backward_host::<f32>(&grad, &saved, want_q),
            DType::F64 => backward_host::<f64>(&grad, &saved, want_q),
            other => unsupported("concat_squash backward", other),
        };
        if let (Some(node), Some(dq)) = (q, dq) {
            grads.register::<Flex>(node.id, dq);
        }
        for (parent, value) in [(c, dc), (g, dg), (b, db)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl<C: CheckpointStrategy> ConcatSquashBackend for Autodiff<Flex, C> {
    fn concat_squash(
        q: FloatTensor<Self>,
        linear_bias: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        softplus: bool,
    ) -> FloatTensor<Self> {
        let (q, q_node) = q.into_parts();
        let (linear_bias, c_node) = linear_bias.into_parts();
        let (gate, g_node) = gate.into_parts();
        let (shift, b_node) = shift.into_parts();
        let prep = ConcatSquashBackward.prepare::<C>([q_node, c_node, g_node, b_node]);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = run_forward(&q, &linear_bias, &gate, &shift, softplus);
                let sizes = Sizes::of(&q, &linear_bias, &gate, &shift);
                let saved = Saved { q, linear_bias, gate, shift, softplus, sizes };
                prep.finish(saved, out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(run_forward(&q, &linear_bias, &gate, &shift, softplus))
            }
        }
    }
}

/// The gated layer after its product: `q` `[F, N, R, O]` (row 0 the values' products `x W`,
/// rows 1.. the tangents' `t W`), the linear layer's bias `[O]`, the gate (after its sigmoid)
/// and the shift `[F, O]`; `softplus` between layers, none after the last. Returns the values
/// in row 0 and the tangents in rows 1.. (`[F, N, R, O]`): the custom operation on flex,
/// [`composite`] elsewhere.
pub fn concat_squash(
    q: Tensor<4>,
    linear_bias: Tensor<1>,
    gate: Tensor<2>,
    shift: Tensor<2>,
    softplus: bool,
) -> Tensor<4> {
    let dtype = q.dtype();
    if !native(&q) || [linear_bias.dtype(), gate.dtype(), shift.dtype()].iter().any(|d| *d != dtype)
    {
        return composite(q, linear_bias, gate, shift, softplus);
    }
    Tensor::from_dispatch(<Dispatch as ConcatSquashBackend>::concat_squash(
        q.into_dispatch(),
        linear_bias.into_dispatch(),
        gate.into_dispatch(),
        shift.into_dispatch(),
        softplus,
    ))
}

/// [`concat_squash`] in burn ops.
pub fn composite(
    q: Tensor<4>,
    linear_bias: Tensor<1>,
    gate: Tensor<2>,
    shift: Tensor<2>,
    softplus: bool,
) -> Tensor<4> {
    use burn::tensor::activation;
    let [frames, _, rows, width] = q.dims();
    let gate = gate.reshape([frames, 1, 1, width]);
    let u = (q.clone().narrow(2, 0, 1) + linear_bias.reshape([1, 1, 1, width])) * gate.clone()
        + shift.reshape([frames, 1, 1, width]);
    let value = if softplus { activation::softplus(u.clone(), 1.0) } else { u.clone() };
    if rows == 1 {
        return value;
    }
    let mut tangents = q.narrow(2, 1, rows - 1) * gate;
    if softplus {
        tangents = tangents * activation::sigmoid(u);
    }
    Tensor::cat(vec![value, tangents], 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| (((i + seed) * 7919) % 37) as f32 / 9.0 - 2.0).collect()
    }

    /// Values and the gradients of all four inputs agree with the composite, with and without
    /// softplus and tangent rows, for sizes that do not fill the last block of points.
    #[test]
    fn fused_gating_equals_the_composite() {
        let device = cpu().autodiff();
        for (frames, points, rows, softplus) in
            [(3, 50, 4, true), (2, 70, 1, true), (3, 50, 4, false), (1, 130, 2, true)]
        {
            let width = 5;
            let weight = values(frames * points * rows * width, 7);
            let run = |fused: bool| {
                let q = tensor(
                    values(frames * points * rows * width, 0),
                    [frames, points, rows, width],
                    &device,
                )
                .require_grad();
                let c = tensor(values(width, 1), [width], &device).require_grad();
                let g = tensor(values(frames * width, 2), [frames, width], &device).require_grad();
                let b = tensor(values(frames * width, 3), [frames, width], &device).require_grad();
                let (qi, ci, gi, bi) = (q.clone(), c.clone(), g.clone(), b.clone());
                let y = if fused {
                    concat_squash(qi, ci, gi, bi, softplus)
                } else {
                    composite(qi, ci, gi, bi, softplus)
                };
                let w = tensor(weight.clone(), [frames, points, rows, width], &device);
                let grads = (y.clone() * w).sum().backward();
                [
                    to_vec(y),
                    to_vec(q.grad(&grads).unwrap()),
                    to_vec(c.grad(&grads).unwrap()),
                    to_vec(g.grad(&grads).unwrap()),
                    to_vec(b.grad(&grads).unwrap()),
                ]
            };
            let (fast, slow) = (run(true), run(false));
            for (k, what) in ["value", "q", "bias", "gate", "shift"].iter().enumerate() {
                assert_eq!(fast[k].len(), slow[k].len(), "{what}");
                for (a, b) in fast[k].iter().zip(&slow[k]) {
                    assert!(
                        (a - b).abs() <= 2e-5 * b.abs().max(1.0) * (points as f32).sqrt(),
                        "{what} ({frames}x{points}x{rows}, softplus {softplus}): {a} vs {b}"
                    );
                }
            }
        }
    }

    /// Only some inputs tracked: the others get no gradient and the tracked ones the same.
    #[test]
    fn untracked_inputs_are_skipped() {
        let device = cpu().autodiff();
        let (frames, points, rows, width) = (2, 9, 3, 4);
        let q = tensor(
            values(frames * points * rows * width, 0),
            [frames, points, rows, width],
            &device,
        );
        let c = tensor(values(width, 1), [width], &device);
        let g = tensor(values(frames * width, 2), [frames, width], &device).require_grad();
        let b = tensor(values(frames * width, 3), [frames, width], &device);
        let fused =
            concat_squash(q.clone(), c.clone(), g.clone(), b.clone(), true).sum().backward();
        let reference = composite(q, c, g.clone(), b, true).sum().backward();
        let (a, r) = (to_vec(g.grad(&fused).unwrap()), to_vec(g.grad(&reference).unwrap()));
        for (a, r) in a.iter().zip(&r) {
            assert!((a - r).abs() <= 1e-4 * r.abs().max(1.0), "{a} vs {r}");
        }
    }
}
