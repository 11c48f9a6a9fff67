//! Fast elementwise activations for the CPU backend.
//!
//! burn's `flex` backend evaluates `exp` and `log1p` one element at a time through libm: on
//! `[2048, 64]` a softplus takes 6.8 ms where a multiply takes 0.07 ms (bench/RESULTS.md), so a
//! CNF spends most of its time there. Here the values (and the derivative) are computed on the
//! host by branch-free polynomial kernels the compiler vectorizes, in parallel chunks, and put
//! back into the graph as a custom op with its own first-order backward:
//!
//! `y = stop(f(x)) + (x - stop(x)) * stop(f'(x))`
//!
//! whose value is `f(x)` and whose gradient with respect to `x` is `f'(x)` (higher orders are
//! not carried). On any other backend (GPU) the composite burn ops are used, so model code is
//! the same everywhere. Accuracy: within 4e-7 relative (3 ulp) of the libm functions (tested).

use burn::tensor::activation;
use rayon::prelude::*;

use crate::backend::{Device, Tensor, tensor, to_vec};

/// Whether tensors on `device` live on the flex (CPU) backend, with or without autodiff.
pub fn is_flex(device: &Device) -> bool {
    device.clone().without_autodiff() == Device::flex()
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
const ROUND: f32 = 12_582_912.0;

/// `exp(x)` for `x` in `[-87, 88]` (clamped), Cephes' polynomial.
#[inline(always)]
fn exp_clamped(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // `ROUND + n` exactly, `n` the integer nearest `x log2(e)`
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^n: the bits of `shifted` are ROUND's plus `n` (its ulp is 1), and ROUND's low 9 bits are
    // zero, so `(bits + 127) << 23` is `(n + 127) << 23` (n + 127 in 1..=254), with no
    // float-to-int conversion (`as i32` saturates, several vector operations per lane)
    e * f32::from_bits(shifted.to_bits().wrapping_add(127) << 23)
}

/// `log(1 + t)` for `t` in `[0, 1]`: `2 atanh(t / (2 + t))` by its series (s <= 1/3).
#[inline(always)]
fn log1p_unit(t: f32) -> f32 {
    let s = t / (2.0 + t);
    let s2 = s * s;
    let mut p = 1.0 / 13.0_f32;
    p = p * s2 + 1.0 / 11.0;
    p = p * s2 + 1.0 / 9.0;
    p = p * s2 + 1.0 / 7.0;
    p = p * s2 + 1.0 / 5.0;
    p = p * s2 + 1.0 / 3.0;
    p = p * s2 + 1.0;
    2.0 * s * p
}

/// `softplus(x) = log(1 + e^x)` and its derivative `sigmoid(x)`.
#[inline(always)]
pub(crate) fn softplus_and_sigmoid(x: f32) -> (f32, f32) {
    let e = exp_clamped(-x.abs());
    let inv = 1.0 / (1.0 + e);
    let sigmoid = if x >= 0.0 { inv } else { e * inv };
    (x.max(0.0) + log1p_unit(e), sigmoid)
}

/// Mish `x tanh(softplus(x))` as `x n / (n + 2)`, `n = e^x (e^x + 2)`, and its derivative
/// `w + x (1 - w^2) sigmoid(x)` with `w = tanh(softplus(x))`, from one division: with
/// `r = 1 / ((n + 2)(1 + e^x))`, `w = n (1 + e^x) r`, and since `1 - w = 2 / (n + 2)` and
/// `sigmoid(x) = e^x / (1 + e^x)`, `(1 - w^2) sigmoid(x) = 2 e^x (1 + w) r`, with no
/// cancellation where `w` is near 1.
#[inline(always)]
pub(crate) fn mish_and_slope(x: f32) -> (f32, f32) {
    let e = exp_clamped(x.min(20.0));
    let n = e * (e + 2.0);
    let r = 1.0 / ((n + 2.0) * (1.0 + e));
    let w = n * (1.0 + e) * r;
    let slope = w + 2.0 * x * e * (1.0 + w) * r;
    // past 20, w = 1 and the slope 1 in f32 (selects, so that the loops stay vectorized)
    let (w, slope) = if x > 20.0 { (1.0, 1.0) } else { (w, slope) };
    (x * w, slope)
}

/// `tanh(x)`: Cephes' odd polynomial below 0.625, `(1 - e^-2|x|) / (1 + e^-2|x|)` above.
#[inline(always)]
pub(crate) fn tanh_kernel(x: f32) -> f32 {
    let z = x * x;
    let mut p = -5.704_988_7e-3_f32;
    p = p * z + 2.063_909e-2;
    p = p * z - 5.373_971_6e-2;
    p = p * z + 0.133_314_42;
    p = p * z - 0.333_332_8;
    let small = p * z * x + x;
    let e = exp_clamped(-2.0 * x.abs());
    let big = ((1.0 - e) / (1.0 + e)).copysign(x);
    if x.abs() < 0.625 { small } else { big }
}

const CHUNK: usize = 16 * 1024;

/// `f` over `x` in parallel chunks, into two outputs.
fn map2(x: &[f32], f: impl Fn(f32) -> (f32, f32) + Sync) -> (Vec<f32>, Vec<f32>) {
    let mut a = vec![0.0; x.len()];
    let mut b = vec![0.0; x.len()];
    a.par_chunks_mut(CHUNK).zip(b.par_chunks_mut(CHUNK)).zip(x.par_chunks(CHUNK)).for_each(
        |((a, b), x)| {
            for ((a, b), &x) in a.iter_mut().zip(b.iter_mut()).zip(x) {
                (*a, *b) = f(x);
            }
        },
    );
    (a, b)
}

/// The custom op: value `y`, derivative `dy` (host values of `x`'s shape).
fn with_gradient<const D: usize>(x: Tensor<D>, y: Vec<f32>, dy: Option<Vec<f32>>) -> Tensor<D> {
    let device = x.device();
    let shape: [usize; D] = x.dims();
    let value = tensor(y, shape, &device);
    match dy {
        Some(dy) => {
            let slope = tensor(dy, shape, &device);
            value + (x.clone() - x.detach()) * slope
        }
        None => value,
    }
}

fn tracked<const D: usize>(x: &Tensor<D>) -> bool {
    x.is_tracked()
}

/// Whether the host kernels apply: f32 tensors on flex (f64 work, e.g. gradient checks, keeps
/// burn's ops and their precision).
fn host<const D: usize>(x: &Tensor<D>) -> bool {
    x.dtype() == burn::tensor::DType::F32 && is_flex(&x.device())
}

/// `log(1 + e^x)`, elementwise.
pub fn softplus<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !host(&x) {
        return activation::softplus(x, 1.0);
    }
    let host = to_vec(x.clone());
    let (y, dy) = map2(&host, softplus_and_sigmoid);
    let grad = tracked(&x).then_some(dy);
    with_gradient(x, y, grad)
}

/// `1 / (1 + e^-x)`, elementwise.
pub fn sigmoid<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !host(&x) {
        return activation::sigmoid(x);
    }
    let host = to_vec(x.clone());
    let (y, dy) = map2(&host, |v| {
        let s = softplus_and_sigmoid(v).1;
        (s, s * (1.0 - s))
    });
    let grad = tracked(&x).then_some(dy);
    with_gradient(x, y, grad)
}

/// `tanh(x)`, elementwise.
pub fn tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !host(&x) {
        return activation::tanh(x);
    }
    let host = to_vec(x.clone());
    let (y, dy) = map2(&host, |v| {
        let t = tanh_kernel(v);
        (t, 1.0 - t * t)
    });
    let grad = tracked(&x).then_some(dy);
    with_gradient(x, y, grad)
}

/// Mish, `x * tanh(softplus(x))`.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !host(&x) {
        return crate::nn::temporal::mish_composite(x);
    }
    let host = to_vec(x.clone());
    let (y, dy) = map2(&host, mish_and_slope);
    let grad = tracked(&x).then_some(dy);
    with_gradient(x, y, grad)
}

/// Softplus and sigmoid of the same input in one pass (the CNF needs both of each layer's
/// pre-activation: the value and the tangents' slope).
pub fn softplus_sigmoid<const D: usize>(x: Tensor<D>) -> (Tensor<D>, Tensor<D>) {
    if !host(&x) {
        return (activation::softplus(x.clone(), 1.0), activation::sigmoid(x));
    }
    let host = to_vec(x.clone());
    let (sp, s) = map2(&host, softplus_and_sigmoid);
    if !tracked(&x) {
        return (with_gradient(x.clone(), sp, None), with_gradient(x, s, None));
    }
    let ds: Vec<f32> = s.iter().map(|s| s * (1.0 - s)).collect();
    (with_gradient(x.clone(), sp, Some(s.clone())), with_gradient(x, s, Some(ds)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, scalar};

    fn inputs() -> Vec<f32> {
        let mut v: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.01).collect();
        v.extend([-200.0, -88.0, -50.0, -1e-8, 0.0, 1e-8, 50.0, 88.0, 200.0]);
        v
    }

    /// The exponential over its whole range, where `2^n` comes from the bits of the rounding sum.
    #[test]
    fn exp_matches_libm_from_minus_87_to_88() {
        for i in 0..=17500 {
            let x = -87.0 + i as f32 * 0.01;
            let (e, e_ref) = (exp_clamped(x) as f64, (x as f64).exp());
            assert!((e - e_ref).abs() <= 3e-7 * e_ref, "exp({x}) = {e}, not {e_ref}");
        }
        assert_eq!(exp_clamped(200.0), exp_clamped(88.0));
        assert_eq!(exp_clamped(-200.0), exp_clamped(-87.0));
    }

    #[test]
    fn the_kernels_match_libm() {
        for x in inputs() {
            let (sp, s) = softplus_and_sigmoid(x);
            let sp_ref = if x > 20.0 { x as f64 } else { (x as f64).exp().ln_1p() };
            let s_ref = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!(
                (sp as f64 - sp_ref).abs() <= 4e-7 * sp_ref.abs().max(1e-30) + 1e-37,
                "softplus({x}) = {sp}, not {sp_ref}"
            );
            assert!(
                (s as f64 - s_ref).abs() <= 4e-7 * s_ref + 1e-37,
                "sigmoid({x}) = {s}, not {s_ref}"
            );
            let t = tanh_kernel(x) as f64;
            let t_ref = (x as f64).tanh();
            assert!(
                (t - t_ref).abs() <= 4e-7 * t_ref.abs().max(1e-6),
                "tanh({x}) = {t}, not {t_ref}"
            );
            let (m, slope) = mish_and_slope(x);
            let w_ref = sp_ref.tanh();
            let m_ref = x as f64 * w_ref;
            assert!(
                (m as f64 - m_ref).abs() <= 4e-7 * m_ref.abs() + 1e-30,
                "mish({x}) = {m}, not {m_ref}"
            );
            let slope_ref = w_ref + x as f64 * (1.0 - w_ref * w_ref) * s_ref;
            assert!(
                (slope as f64 - slope_ref).abs() <= 4e-7 * slope_ref.abs().max(1.0),
                "mish'({x}) = {slope}, not {slope_ref}"
            );
        }
    }

    #[test]
    fn values_and_gradients_equal_burns_composites() {
        let device = cpu().autodiff();
        let host = inputs();
        let n = host.len();
        let w: Vec<f32> = (0..n).map(|i| ((i * 37) % 11) as f32 / 11.0 - 0.4).collect();
        type Op = fn(Tensor<1>) -> Tensor<1>;
        let cases: [(Op, Op); 4] = [
            (tanh, activation::tanh),
            (softplus, |x| activation::softplus(x, 1.0)),
            (sigmoid, activation::sigmoid),
            (mish, |x| x.clone() * activation::tanh(activation::softplus(x, 1.0))),
        ];
        for (fast, slow) in cases {
            let run = |f: Op| {
                let x = tensor(host.clone(), [n], &device).require_grad();
                // an intermediate of the graph, not the leaf
                let y = f(x.clone() * 1.0 + 0.0);
                let loss = (y.clone() * tensor(w.clone(), [n], &device)).sum();
                let grads = loss.backward();
                (to_vec(y), to_vec(x.grad(&grads).unwrap()))
            };
            let ((y1, g1), (y2, g2)) = (run(fast), run(slow));
            for i in 0..n {
                assert!(
                    (y1[i] - y2[i]).abs() <= 1e-6 * y2[i].abs().max(1.0),
                    "value at {}",
                    host[i]
                );
                assert!(
                    (g1[i] - g2[i]).abs() <= 1e-6,
                    "gradient at {}: {} vs {}",
                    host[i],
                    g1[i],
                    g2[i]
                );
            }
        }
        // the pair agrees with the singles, and chains: d/dx sum(softplus(x) * sigmoid(x))
        let x = tensor(host.clone(), [n], &device).require_grad();
        let (sp, s) = softplus_sigmoid(x.clone());
        let loss = (sp * s).sum();
        let g = to_vec(x.grad(&loss.clone().backward()).unwrap());
        let xs = tensor(host.clone(), [n], &device).require_grad();
        let slow = (activation::softplus(xs.clone(), 1.0) * activation::sigmoid(xs.clone())).sum();
        let gs = to_vec(xs.grad(&slow.clone().backward()).unwrap());
        assert!((scalar(loss) - scalar(slow)).abs() < 1e-3);
        for i in 0..n {
            assert!((g[i] - gs[i]).abs() <= 1e-5 * gs[i].abs().max(1.0), "at {}", host[i]);
        }
    }

    #[test]
    fn untracked_inputs_give_plain_values() {
        let device = cpu();
        let x = tensor(vec![-1.0, 0.0, 2.0], [3], &device);
        let y = to_vec(softplus(x));
        assert!((y[1] - std::f32::consts::LN_2).abs() < 1e-7);
        assert!(is_flex(&device) && is_flex(&device.autodiff()));
    }
}
