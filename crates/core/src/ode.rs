//! ODE solvers on tensors for `dy/dt = f(t, y)`: fixed-step RK4 and adaptive Dormand-Prince
//! 5(4) with rtol/atol step control. Both are ordinary tensor code, so gradients flow back
//! through every step (backpropagation through the solver); step-size decisions use detached
//! host values, as in torchdiffeq.
//!
//! Integration may run backwards (`t1 < t0`).

use serde::{Deserialize, Serialize};

use crate::backend::{Tensor, scalar};
use crate::{Error, Result};

/// Integrate from `t0` to `t1` in `steps` equal RK4 steps.
pub fn rk4<const D: usize>(
    f: impl Fn(f64, Tensor<D>) -> Tensor<D>,
    y0: Tensor<D>,
    t0: f64,
    t1: f64,
    steps: usize,
) -> Tensor<D> {
    let h = (t1 - t0) / steps.max(1) as f64;
    let mut y = y0;
    for i in 0..steps.max(1) {
        let t = t0 + i as f64 * h;
        let k1 = f(t, y.clone());
        let k2 = f(t + h / 2.0, y.clone() + k1.clone() * (h / 2.0));
        let k3 = f(t + h / 2.0, y.clone() + k2.clone() * (h / 2.0));
        let k4 = f(t + h, y.clone() + k3.clone() * h);
        y = y + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
    }
    y
}

/// Tolerances and limits of the adaptive solver.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveConfig {
    pub rtol: f64,
    pub atol: f64,
    /// First step size (|t1 - t0| / 100 when not given).
    pub first_step: Option<f64>,
    /// Accepted plus rejected steps at most; more is an error.
    pub max_steps: usize,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        AdaptiveConfig { rtol: 1e-5, atol: 1e-5, first_step: None, max_steps: 10_000 }
    }
}

/// What an adaptive solve took.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SolveStats {
    pub accepted: usize,
    pub rejected: usize,
    /// Evaluations of the vector field.
    pub evaluations: usize,
}

/// Dormand-Prince 5(4) tableau: nodes, stage coefficients, 5th-order weights and the
/// difference of the 5th- and 4th-order weights (the error estimate).
const C: [f64; 6] = [0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
const A: [&[f64]; 6] = [
    &[0.2],
    &[3.0 / 40.0, 9.0 / 40.0],
    &[44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0],
    &[19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0],
    &[9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0],
    &[35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0],
];
const E: [f64; 7] = [
    35.0 / 384.0 - 5179.0 / 57600.0,
    0.0,
    500.0 / 1113.0 - 7571.0 / 16695.0,
    125.0 / 192.0 - 393.0 / 640.0,
    -2187.0 / 6784.0 + 92097.0 / 339200.0,
    11.0 / 84.0 - 187.0 / 2100.0,
    -1.0 / 40.0,
];

/// Integrate from `t0` to `t1` with Dormand-Prince 5(4): a step is accepted when the RMS of
/// `err / (atol + rtol max(|y|, |y_new|))` is at most 1, and the next step is scaled by
/// `0.9 err^(-1/5)` within `[0.2, 10]`.
pub fn dopri5<const D: usize>(
    f: impl Fn(f64, Tensor<D>) -> Tensor<D>,
    y0: Tensor<D>,
    t0: f64,
    t1: f64,
    cfg: &AdaptiveConfig,
) -> Result<(Tensor<D>, SolveStats)> {
    let mut stats = SolveStats::default();
    let span = t1 - t0;
    if span == 0.0 {
        return Ok((y0, stats));
    }
    let direction = span.signum();
    let mut h =
        cfg.first_step.map(f64::abs).unwrap_or(span.abs() / 100.0).min(span.abs()) * direction;
    let (mut t, mut y) = (t0, y0);
    let mut k1 = f(t, y.clone());
    stats.evaluations += 1;
    while (t1 - t) * direction > 0.0 {
        if stats.accepted + stats.rejected >= cfg.max_steps {
            return Err(Error::Diverged(format!(
                "dopri5: {} steps did not reach t = {t1} from t = {t0} (at t = {t}, step {h:e}); the system is stiff or the tolerances too tight",
                cfg.max_steps
            )));
        }
        if (t + h - t1) * direction > 0.0 {
            h = t1 - t;
        }
        let mut k = vec![k1.clone()];
        for (stage, coeffs) in A.iter().enumerate() {
            let mut yi = y.clone();
            for (a, kj) in coeffs.iter().zip(&k) {
                if *a != 0.0 {
                    yi = yi + kj.clone() * (h * a);
                }
            }
            if stage == 5 {
                // the last stage evaluates at the 5th-order solution (first same as last)
                let k7 = f(t + h, yi.clone());
                stats.evaluations += 1;
                k.push(k7);
                let mut err = k[0].clone() * (h * E[0]);
                for (e, kj) in E.iter().zip(&k).skip(1) {
                    if *e != 0.0 {
                        err = err + kj.clone() * (h * e);
                    }
                }
                let scale = y.clone().abs().detach().max_pair(yi.clone().abs().detach()) * cfg.rtol
                    + cfg.atol;
                let ratio = (err.detach() / scale).powi_scalar(2);
                let count = ratio.dims().iter().product::<usize>().max(1) as f64;
                let norm = (scalar(ratio.sum()) / count).sqrt();
                if !norm.is_finite() {
                    return Err(Error::Diverged(format!(
                        "dopri5: the solution became non-finite at t = {t}"
                    )));
                }
                if norm <= 1.0 {
                    t += h;
                    y = yi;
                    k1 = k.pop().expect("seven stages");
                    stats.accepted += 1;
                } else {
                    stats.rejected += 1;
                }
                let factor =
                    if norm == 0.0 { 10.0 } else { (0.9 * norm.powf(-0.2)).clamp(0.2, 10.0) };
                h *= factor;
                break;
            }
            k.push(f(t + C[stage] * h, yi));
            stats.evaluations += 1;
        }
    }
    Ok((y, stats))
}

/// The states at each of `times` (increasing or decreasing, starting from the time of `y0`),
/// integrating each interval adaptively.
pub fn dopri5_path<const D: usize>(
    f: impl Fn(f64, Tensor<D>) -> Tensor<D>,
    y0: Tensor<D>,
    times: &[f64],
    cfg: &AdaptiveConfig,
) -> Result<(Vec<Tensor<D>>, SolveStats)> {
    let mut out = vec![y0.clone()];
    let mut total = SolveStats::default();
    let mut y = y0;
    for w in times.windows(2) {
        let (next, stats) = dopri5(&f, y, w[0], w[1], cfg)?;
        total.accepted += stats.accepted;
        total.rejected += stats.rejected;
        total.evaluations += stats.evaluations;
        out.push(next.clone());
        y = next;
    }
    Ok((out, total))
}
