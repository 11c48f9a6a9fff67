//! The gate arithmetic of a GRU cell as one custom operation, forward and backward.
//!
//! With the two products `gi = W_i x + b_i` and `gh = W_h h + b_h` (each `[batch, 3 * hidden]`,
//! gate blocks r, z, n in PyTorch's order) the cell is
//!
//! `r = s(gi_r + gh_r)`, `z = s(gi_z + gh_z)`, `n = tanh(gi_n + r * gh_n)`, `h' = (1 - z) n + z h`.
//!
//! In burn ops that is six narrows (strided views, made contiguous by the elementwise ops that
//! read them), two sigmoids, a tanh and seven elementwise products and sums, each with its own
//! buffer and autodiff node; an autoregressive decoder repeats them every step. Here the forward
//! is one pass over the rows that keeps `r`, `z`, `n` and `gh_n`, and the backward one pass that
//! writes the gradients of `gi`, `gh` and `h`:
//!
//! `dn = dh' (1 - z)`, `da_n = dn (1 - n^2)`, `dgi_n = da_n`, `dgh_n = da_n r`,
//! `da_r = da_n gh_n r (1 - r)`, `da_z = dh' (h - n) z (1 - z)`, `dgi_{r,z} = dgh_{r,z} = da_{r,z}`,
//! `dh = dh' z`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::DType;

use super::{HostFloat, host_values, native, new_flex, unsupported};
use crate::backend::Tensor;

/// The custom operation: `h'` (`[batch, hidden]`) from `gi`, `gh` (`[batch, 3 * hidden]`) and
/// `h` (`[batch, hidden]`), any strides.
#[backend_extension(Flex, Autodiff)]
pub trait GruBackend: Backend {
    fn gru_gates(
        gi: FloatTensor<Self>,
        gh: FloatTensor<Self>,
        h: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// What the backward needs, each `[batch, hidden]`, contiguous.
#[derive(Clone, Debug)]
struct Saved {
    r: FlexTensor,
    z: FlexTensor,
    n: FlexTensor,
    gh_n: FlexTensor,
    h: FlexTensor,
    batch: usize,
    hidden: usize,
}

fn sizes(gi: &FlexTensor, gh: &FlexTensor, h: &FlexTensor) -> (usize, usize) {
    let (si, sh, s) = (gi.layout().shape(), gh.layout().shape(), h.layout().shape());
    assert!(
        s.num_dims() == 2 && si.num_dims() == 2 && sh.num_dims() == 2,
        "gru_gates: 2-D tensors expected, got {si:?}, {sh:?} and {s:?}"
    );
    let (batch, hidden) = (s[0], s[1]);
    assert!(
        si[0] == batch && sh[0] == batch && si[1] == 3 * hidden && sh[1] == 3 * hidden,
        "gru_gates: gates {si:?} and {sh:?} do not match the state {s:?} (expected [{batch}, {}])",
        3 * hidden
    );
    (batch, hidden)
}

#[inline(always)]
fn sigmoid<E: HostFloat>(x: E) -> E {
    E::from_f64(1.0 / (1.0 + (-x.to_f64()).exp()))
}

/// `h'`, and when `keep` the saved gates.
fn forward_host<E: HostFloat>(
    gi: &FlexTensor,
    gh: &FlexTensor,
    h: &FlexTensor,
    keep: bool,
) -> (FlexTensor, Option<Saved>) {
    let (batch, hidden) = sizes(gi, gh, h);
    // read in place when contiguous; `h` is kept for the backward, so it is copied
    let (gi, gh) = (gi.to_contiguous(), gh.to_contiguous());
    let (gi, gh) =
        (gi.as_slice::<E>().expect("contiguous"), gh.as_slice::<E>().expect("contiguous"));
    let h = host_values::<E>(h);
    let total = batch * hidden;
    let mut out = vec![E::default(); total];
    let kept = if keep { total } else { 0 };
    let (mut r, mut z, mut n, mut gh_n) = (
        vec![E::default(); kept],
        vec![E::default(); kept],
        vec![E::default(); kept],
        vec![E::default(); kept],
    );
    let one = E::from_f64(1.0);
    for b in 0..batch {
        let (gi, gh) = (&gi[b * 3 * hidden..(b + 1) * 3 * hidden], &gh[b * 3 * hidden..]);
        for j in 0..hidden {
            let i = b * hidden + j;
            let rj = sigmoid(gi[j] + gh[j]);
            let zj = sigmoid(gi[hidden + j] + gh[hidden + j]);
            let hn = gh[2 * hidden + j];
            let nj = E::from_f64((gi[2 * hidden + j] + rj * hn).to_f64().tanh());
            out[i] = (one - zj) * nj + zj * h[i];
            if keep {
                (r[i], z[i], n[i], gh_n[i]) = (rj, zj, nj, hn);
            }
        }
    }
    let dims = [batch, hidden];
    let saved = keep.then(|| Saved {
        r: new_flex(r, &dims),
        z: new_flex(z, &dims),
        n: new_flex(n, &dims),
        gh_n: new_flex(gh_n, &dims),
        h: new_flex(h, &dims),
        batch,
        hidden,
    });
    (new_flex(out, &dims), saved)
}

/// Gradients of `gi`, `gh` and `h` from the gradient of `h'`.
fn backward_host<E: HostFloat>(
    grad: &FlexTensor,
    saved: &Saved,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let (batch, hidden) = (saved.batch, saved.hidden);
    let dy = grad.to_contiguous();
    let dy = dy.as_slice::<E>().expect("contiguous");
    fn slice<E: HostFloat>(t: &FlexTensor) -> &[E] {
        t.as_slice::<E>().expect("saved tensors are contiguous")
    }
    let (r, z, n, gh_n, h) = (
        slice::<E>(&saved.r),
        slice::<E>(&saved.z),
        slice::<E>(&saved.n),
        slice::<E>(&saved.gh_n),
        slice::<E>(&saved.h),
    );
    let mut dgi = vec![E::default(); batch * 3 * hidden];
    let mut dgh = vec![E::default(); batch * 3 * hidden];
    let mut dh = vec![E::default(); batch * hidden];
    let one = E::from_f64(1.0);
    for b in 0..batch {
        let row = b * 3 * hidden;
        for j in 0..hidden {
            let i = b * hidden + j;
            let (dyi, ri, zi, ni) = (dy[i], r[i], z[i], n[i]);
            let da_n = dyi * (one - zi) * (one - ni * ni);
            let da_r = da_n * gh_n[i] * ri * (one - ri);
            let da_z = dyi * (h[i] - ni) * zi * (one - zi);
            dgi[row + j] = da_r;
            dgh[row + j] = da_r;
            dgi[row + hidden + j] = da_z;
            dgh[row + hidden + j] = da_z;
            dgi[row + 2 * hidden + j] = da_n;
            dgh[row + 2 * hidden + j] = da_n * ri;
            dh[i] = dyi * zi;
        }
    }
    let gates = [batch, 3 * hidden];
    (new_flex(dgi, &gates), new_flex(dgh, &gates), new_flex(dh, &[batch, hidden]))
}

fn run_forward(
    gi: &FlexTensor,
    gh: &FlexTensor,
    h: &FlexTensor,
    keep: bool,
) -> (FlexTensor, Option<Saved>) {
    match h.dtype() {
        DType::F32 => forward_host::<f32>(gi, gh, h, keep),
        DType::F64 => forward_host::<f64>(gi, gh, h, keep),
        other => unsupported("gru_gates", other),
    }
}

impl GruBackend for Flex {
    fn gru_gates(gi: FlexTensor, gh: FlexTensor, h: FlexTensor) -> FlexTensor {
        run_forward(&gi, &gh, &h, false).0
    }
}

#[derive(Debug)]
struct GruBackward;

impl Backward<Flex, 3> for GruBackward {
    type State = Saved;
    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<Flex>(&ops.node);
        let saved = ops.state;
        let (dgi, dgh, dh) = match grad.dtype() {
            DType::F32 => backward_host::<f32>(&grad, &saved),
            DType::F64 => backward_host::<f64>(&grad, &saved),
            other => unsupported("gru_gates backward", other),
        };
        let [gi, gh, h] = ops.parents;
        for (parent, value) in [(gi, dgi), (gh, dgh), (h, dh)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, value);
            }
        }
    }
}

impl<C: CheckpointStrategy> GruBackend for Autodiff<Flex, C> {
    fn gru_gates(
        gi: FloatTensor<Self>,
        gh: FloatTensor<Self>,
        h: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (gi, gi_node) = gi.into_parts();
        let (gh, gh_node) = gh.into_parts();
        let (h, h_node) = h.into_parts();
        let prep = GruBackward.prepare::<C>([gi_node, gh_node, h_node]);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (out, saved) = run_forward(&gi, &gh, &h, true);
                prep.finish(saved.expect("kept for the backward"), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(run_forward(&gi, &gh, &h, false).0),
        }
    }
}

/// The GRU update `h'` from the input products `gi`, the hidden products `gh` (each
/// `[batch, 3 * hidden]`, blocks r, z, n) and the state `h` (`[batch, hidden]`): the custom
/// operation on flex, [`composite`] elsewhere.
pub fn gru_gates(gi: Tensor<2>, gh: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
    if !native(&h) || gi.dtype() != h.dtype() || gh.dtype() != h.dtype() {
        return composite(gi, gh, h);
    }
    Tensor::from_dispatch(<Dispatch as GruBackend>::gru_gates(
        gi.into_dispatch(),
        gh.into_dispatch(),
        h.into_dispatch(),
    ))
}

/// [`gru_gates`] in burn ops.
pub fn composite(gi: Tensor<2>, gh: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
    use crate::nn::activation::{sigmoid, tanh};
    let n = h.dims()[1];
    let r = sigmoid(gi.clone().narrow(1, 0, n) + gh.clone().narrow(1, 0, n));
    let z = sigmoid(gi.clone().narrow(1, n, n) + gh.clone().narrow(1, n, n));
    let c = tanh(gi.narrow(1, 2 * n, n) + r * gh.narrow(1, 2 * n, n));
    (z.clone().neg().add_scalar(1.0)) * c + z * h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    /// Values and the gradients of all three inputs agree with the composite, for contiguous
    /// inputs and a state read through a transposed view.
    #[test]
    fn fused_gates_equal_the_composite_cell() {
        let device = cpu().autodiff();
        let (batch, hidden) = (5, 6);
        let values = |len: usize, seed: usize| -> Vec<f32> {
            (0..len).map(|i| (((i + seed) * 7919) % 37) as f32 / 6.0 - 3.0).collect()
        };
        let weight = values(batch * hidden, 3);
        for transposed in [false, true] {
            let run = |fused: bool| {
                let gi = tensor(values(batch * 3 * hidden, 0), [batch, 3 * hidden], &device)
                    .require_grad();
                let gh = tensor(values(batch * 3 * hidden, 1), [batch, 3 * hidden], &device)
                    .require_grad();
                let leaf = if transposed {
                    tensor(values(batch * hidden, 2), [hidden, batch], &device).require_grad()
                } else {
                    tensor(values(batch * hidden, 2), [batch, hidden], &device).require_grad()
                };
                let h = if transposed { leaf.clone().transpose() } else { leaf.clone() };
                let y = if fused {
                    gru_gates(gi.clone(), gh.clone(), h)
                } else {
                    composite(gi.clone(), gh.clone(), h)
                };
                let grads =
                    (y.clone() * tensor(weight.clone(), [batch, hidden], &device)).sum().backward();
                [
                    to_vec(y),
                    to_vec(gi.grad(&grads).unwrap()),
                    to_vec(gh.grad(&grads).unwrap()),
                    to_vec(leaf.grad(&grads).unwrap()),
                ]
            };
            let (fast, slow) = (run(true), run(false));
            for (k, what) in
                ["value", "gi gradient", "gh gradient", "h gradient"].iter().enumerate()
            {
                assert_eq!(fast[k].len(), slow[k].len());
                for (a, b) in fast[k].iter().zip(&slow[k]) {
                    assert!(
                        (a - b).abs() <= 2e-5 * b.abs().max(1.0),
                        "{what} (transposed {transposed}): {a} vs {b}"
                    );
                }
            }
        }
    }
}
