//! The reconstruction CNF (FFJORD, thesis 3.3): a continuous normalizing flow over 3D points
//! conditioned on a latent code, `dx/ds = f(s, x; c)` with ConcatSquash layers
//! `(W x + b) * sigmoid(G [s, c] + g) + H [s, c]` and softplus between them.
//!
//! Log-likelihood: integrating `[x, Δ]` with `dΔ/ds = tr(∂f/∂x)` from `s = 0` (data) to the
//! learned end time `S` gives `log p(x) = log N(x(S); 0, I) + Δ(S)`. The trace is exact: three
//! tangents (the unit vectors) are pushed through the layers as ordinary tensor operations
//! alongside the values (forward-mode, so first-order autodiff differentiates the trace), or
//! estimated by Hutchinson's `ε^T (∂f/∂x) ε` with one Gaussian `ε` per point.
//! Sampling integrates base samples from `S` back to 0.
//!
//! Shapes: points `[F, N, 3]` (F conditioning codes, N points each), codes `[F, C]`.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::kernels::{concat_squash, linear, product};
use motionkit_core::nn::activation::sigmoid;
use motionkit_core::ode::{AdaptiveConfig, dopri5, rk4};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// How an ODE (the flow, the latent dynamics) is integrated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Solver {
    /// Fixed-step RK4.
    Rk4 { steps: usize },
    /// Adaptive Dormand-Prince 5(4) (the reference: atol = rtol = 1e-5 for the flow, 1e-3 for
    /// the latent dynamics).
    Dopri5 { rtol: f64, atol: f64 },
}

impl Solver {
    /// Integrate `dy/dt = f(t, y)` from `t0` to `t1`; returns the state and the evaluations of
    /// `f`. `what` names the ODE in errors.
    pub fn solve<const D: usize>(
        &self,
        f: impl Fn(f64, Tensor<D>) -> Tensor<D>,
        y0: Tensor<D>,
        t0: f64,
        t1: f64,
        what: &str,
    ) -> Result<(Tensor<D>, usize)> {
        match self {
            Solver::Rk4 { steps } => Ok((rk4(f, y0, t0, t1, *steps), 4 * steps)),
            Solver::Dopri5 { rtol, atol } => {
                let cfg =
                    AdaptiveConfig { rtol: *rtol, atol: *atol, first_step: None, max_steps: 2000 };
                let (y, stats) = dopri5(f, y0, t0, t1, &cfg)
                    .map_err(|e| Error::Diverged(format!("{what}: {e}")))?;
                Ok((y, stats.evaluations))
            }
        }
    }
}

/// How the divergence is computed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Trace {
    /// Exact, from three tangents.
    #[default]
    Exact,
    /// Hutchinson's estimator with Gaussian noise (the reference's training choice).
    Hutchinson,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CnfConfig {
    /// Hidden widths (the reference: 512, 512, 512).
    pub hidden: Vec<usize>,
    /// Width of the conditioning code.
    pub context: usize,
    pub solver: Solver,
    pub trace: Trace,
    /// Initial end time of the flow (learned; the reference: 0.5).
    pub end_time: f64,
}

impl CnfConfig {
    pub fn init(&self, device: &Device) -> Cnf {
        let mut layers = Vec::new();
        let mut w = 3;
        for &o in self.hidden.iter().chain([&3]) {
            layers.push(ConcatSquash {
                linear: LinearConfig::new(w, o).init(device),
                gate: LinearConfig::new(1 + self.context, o).init(device),
                bias: LinearConfig::new(1 + self.context, o).with_bias(false).init(device),
            });
            w = o;
        }
        Cnf {
            layers,
            sqrt_end_time: Param::from_tensor(tensor(
                vec![self.end_time.sqrt() as f32],
                [1],
                device,
            )),
            config: self.clone(),
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.hidden.is_empty()
            || self.hidden.contains(&0)
            || self.context == 0
            || self.end_time.is_nan()
            || self.end_time <= 0.0
        {
            return Err(
                "cnf: hidden widths, a context width and a positive end time are needed".into()
            );
        }
        if let Solver::Rk4 { steps: 0 } = self.solver {
            return Err("cnf: rk4 needs at least one step".into());
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct ConcatSquash {
    pub linear: Linear,
    pub gate: Linear,
    pub bias: Linear,
}

#[derive(Module, Debug)]
pub struct Cnf {
    pub layers: Vec<ConcatSquash>,
    pub sqrt_end_time: Param<Tensor<1>>,
    #[module(skip)]
    pub config: CnfConfig,
}

/// What the vector field needs besides the state: the code and the tangents' kind.
struct Field<'a> {
    cnf: &'a Cnf,
    /// `[F, C]`
    code: Tensor<2>,
    /// Hutchinson noise `[F, N, 1, 3]` (None: exact trace with the unit vectors).
    noise: Option<Tensor<4>>,
}

impl Field<'_> {
    /// Per layer `(gate, shift)`, each `[F, o]`, at flow time `s`.
    fn hyper(&self, s: Tensor<1>) -> Vec<(Tensor<2>, Tensor<2>)> {
        let [f, _] = self.code.dims();
        let ctx = Tensor::cat(vec![s.reshape([1, 1]).expand([f, 1]), self.code.clone()], 1);
        self.cnf
            .layers
            .iter()
            .map(|l| (sigmoid(linear(&l.gate, ctx.clone())), linear(&l.bias, ctx.clone())))
            .collect()
    }

    /// `f(s, x)` `[F, N, 3]` and, when asked, `tr(∂f/∂x)` `[F, N, 1]`.
    ///
    /// The values and the tangents travel as the rows of one tensor `[F, N, 1 + dirs, width]`:
    /// each layer multiplies all rows by its weight in one product, and
    /// [`concat_squash`] gates them (the bias, gate and softplus on row 0; the gate and the
    /// softplus's slope on the tangent rows).
    fn eval(&self, s: Tensor<1>, x: Tensor<3>, with_trace: bool) -> (Tensor<3>, Option<Tensor<3>>) {
        let [f, n, _] = x.dims();
        let device = x.device();
        let hyper = self.hyper(s);
        let eye =
            || tensor(vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [1, 1, 3, 3], &device);
        // tangents [F, N, dirs, 3]
        let tangents: Option<Tensor<4>> = with_trace.then(|| match &self.noise {
            Some(e) => e.clone(),
            None => eye().expand([f, n, 3, 3]),
        });
        let dirs = tangents.as_ref().map_or(0, |t| t.dims()[2]);
        let rows = 1 + dirs;
        let mut packed = match tangents {
            Some(t) => Tensor::cat(vec![x.reshape([f, n, 1, 3]), t], 2),
            None => x.reshape([f, n, 1, 3]),
        };
        let last = self.cnf.layers.len() - 1;
        for (k, (layer, (gate, shift))) in self.cnf.layers.iter().zip(hyper).enumerate() {
            let [i, o] = layer.linear.weight.dims();
            let q = product(packed.reshape([f * n * rows, i]), layer.linear.weight.val())
                .reshape([f, n, rows, o]);
            let bias = match &layer.linear.bias {
                Some(b) => b.val(),
                None => Tensor::zeros([o], &device),
            };
            // softplus between layers; none after the last
            packed = concat_squash(q, bias, gate, shift, k < last);
        }
        let h = packed.clone().narrow(2, 0, 1).reshape([f, n, 3]);
        let trace = (dirs > 0).then(|| {
            let jv = packed.narrow(2, 1, dirs);
            match &self.noise {
                // ε^T J ε
                Some(e) => (jv * e.clone()).sum_dim(3).reshape([f, n, 1]),
                // Σ_i (J e_i)_i
                None => (jv * eye()).sum_dim(3).sum_dim(2).reshape([f, n, 1]),
            }
        });
        (h, trace)
    }
}

/// `log p(x)` and the flow's solve statistics.
pub struct LogLikelihood {
    /// `[F, N]`
    pub log_p: Tensor<2>,
    pub evaluations: usize,
}

const LOG_2PI: f64 = 1.837_877_066_409_345_5;

impl Cnf {
    /// The learned end time `S` (`[1]`).
    pub fn end_time(&self) -> Tensor<1> {
        self.sqrt_end_time.val().powi_scalar(2)
    }

    fn solve<const D: usize>(
        &self,
        f: impl Fn(f64, Tensor<D>) -> Tensor<D>,
        y0: Tensor<D>,
        t0: f64,
        t1: f64,
    ) -> Result<(Tensor<D>, usize)> {
        match &self.config.solver {
            Solver::Rk4 { steps } => Ok((rk4(f, y0, t0, t1, *steps), 4 * steps)),
            Solver::Dopri5 { rtol, atol } => {
                let cfg =
                    AdaptiveConfig { rtol: *rtol, atol: *atol, first_step: None, max_steps: 2000 };
                let (y, stats) = dopri5(f, y0, t0, t1, &cfg)
                    .map_err(|e| Error::Diverged(format!("cnf: {e}")))?;
                Ok((y, stats.evaluations))
            }
        }
    }

    /// `log p(x | code)` of points `x` `[F, N, 3]` under codes `[F, C]`. Integrates in
    /// normalized time `τ in [0, 1]` (`s = S τ`, so the end time is differentiable); `noise`
    /// `[F, N, 3]` selects Hutchinson's estimator.
    pub fn log_likelihood(
        &self,
        x: Tensor<3>,
        code: Tensor<2>,
        noise: Option<Tensor<3>>,
    ) -> Result<LogLikelihood> {
        let [f, n, _] = x.dims();
        let field = Field { cnf: self, code, noise: noise.map(|e| e.reshape([f, n, 1, 3])) };
        let end = self.end_time();
        let device = x.device();
        let state = Tensor::cat(vec![x, Tensor::zeros([f, n, 1], &device)], 2);
        let rhs = |tau: f64, y: Tensor<3>| {
            let s = end.clone() * tau;
            let (dx, tr) = field.eval(s, y.slice([0..f, 0..n, 0..3]), true);
            Tensor::cat(vec![dx, tr.expect("trace asked")], 2) * end.clone().reshape([1, 1, 1])
        };
        let (y, evaluations) = self.solve(rhs, state, 0.0, 1.0)?;
        let z = y.clone().slice([0..f, 0..n, 0..3]);
        let delta = y.slice([0..f, 0..n, 3..4]).reshape([f, n]);
        let log_base = (z.powi_scalar(2).sum_dim(2).reshape([f, n]) * -0.5) - 1.5 * LOG_2PI;
        Ok(LogLikelihood { log_p: log_base + delta, evaluations })
    }

    /// Map base samples `z` `[F, N, 3]` to points under codes `[F, C]`.
    pub fn sample(&self, z: Tensor<3>, code: Tensor<2>) -> Result<Tensor<3>> {
        let field = Field { cnf: self, code, noise: None };
        let end = self.end_time();
        let rhs = |tau: f64, y: Tensor<3>| {
            field.eval(end.clone() * tau, y, false).0 * end.clone().reshape([1, 1, 1])
        };
        Ok(self.solve(rhs, z, 1.0, 0.0)?.0)
    }

    /// The vector field and its exact divergence at flow time `s` (for tests and checks).
    pub fn field(&self, s: f64, x: Tensor<3>, code: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        let device = x.device();
        let field = Field { cnf: self, code, noise: None };
        let (dx, tr) = field.eval(tensor(vec![s as f32], [1], &device), x, true);
        (dx, tr.expect("trace asked"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_core::backend::{cpu, to_vec, with_seed};

    /// The field in burn ops, layer by layer as the thesis writes it: values and tangents in
    /// separate products, burn's softplus and sigmoid.
    fn reference_field(cnf: &Cnf, s: f32, x: Tensor<3>, code: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        use burn::tensor::activation;
        let [f, n, _] = x.dims();
        let device = x.device();
        let ctx = Tensor::cat(vec![tensor(vec![s; f], [f, 1], &device), code], 1);
        let eye = tensor(vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [1, 1, 3, 3], &device);
        let mut v: Tensor<4> = eye.clone().expand([f, n, 3, 3]);
        let mut h = x;
        let last = cnf.layers.len() - 1;
        for (k, layer) in cnf.layers.iter().enumerate() {
            let o = layer.linear.weight.dims()[1];
            let gate = activation::sigmoid(layer.gate.forward(ctx.clone())).reshape([f, 1, o]);
            let u = layer.linear.forward(h) * gate.clone()
                + layer.bias.forward(ctx.clone()).reshape([f, 1, o]);
            let i = layer.linear.weight.dims()[0];
            let dv =
                v.reshape([f * n * 3, i]).matmul(layer.linear.weight.val()).reshape([f, n, 3, o])
                    * gate.reshape([f, 1, 1, o]);
            if k < last {
                v = dv * activation::sigmoid(u.clone()).reshape([f, n, 1, o]);
                h = activation::softplus(u, 1.0);
            } else {
                v = dv;
                h = u;
            }
        }
        (h, (v * eye).sum_dim(3).sum_dim(2).reshape([f, n, 1]))
    }

    /// The packed field (one product per layer, the fused gating) gives the reference's values,
    /// divergence and gradients of every parameter and of the code.
    #[test]
    fn the_packed_field_equals_the_layer_by_layer_reference() {
        let device = cpu().autodiff();
        let config = CnfConfig {
            hidden: vec![7, 6],
            context: 4,
            solver: Solver::Rk4 { steps: 1 },
            trace: Trace::Exact,
            end_time: 0.5,
        };
        let cnf = with_seed(&device, 5, || config.init(&device));
        let (f, n) = (2, 9);
        let xs: Vec<f32> = (0..f * n * 3).map(|i| ((i * 37) % 23) as f32 / 11.0 - 1.0).collect();
        let cs: Vec<f32> = (0..f * 4).map(|i| ((i * 13) % 7) as f32 / 3.0 - 1.0).collect();
        let run = |packed: bool| {
            let code = tensor(cs.clone(), [f, 4], &device).require_grad();
            let x = tensor(xs.clone(), [f, n, 3], &device);
            let (h, tr) = if packed {
                let field = Field { cnf: &cnf, code: code.clone(), noise: None };
                let (h, tr) = field.eval(tensor(vec![0.3], [1], &device), x, true);
                (h, tr.unwrap())
            } else {
                reference_field(&cnf, 0.3, x, code.clone())
            };
            let loss = (h.clone() * h.clone()).sum() + (tr.clone() * 0.7).sum();
            let grads = loss.backward();
            let mut out = vec![to_vec(h), to_vec(tr), to_vec(code.grad(&grads).unwrap())];
            for layer in &cnf.layers {
                out.push(to_vec(layer.linear.weight.val().grad(&grads).unwrap()));
                out.push(to_vec(layer.linear.bias.as_ref().unwrap().val().grad(&grads).unwrap()));
                out.push(to_vec(layer.gate.weight.val().grad(&grads).unwrap()));
                out.push(to_vec(layer.bias.weight.val().grad(&grads).unwrap()));
            }
            out
        };
        let (fast, slow) = (run(true), run(false));
        for (k, (a, b)) in fast.iter().zip(&slow).enumerate() {
            assert_eq!(a.len(), b.len(), "output {k}");
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-4 * y.abs().max(1.0), "output {k}: {x} vs {y}");
            }
        }
    }
}
