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
use motionkit_core::kernels::{linear, product};
use motionkit_core::nn::activation as fast;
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
    /// Per layer `(gate [F, 1, o], bias [F, 1, o])` at flow time `s`.
    fn hyper(&self, s: Tensor<1>) -> Vec<(Tensor<3>, Tensor<3>)> {
        let [f, _] = self.code.dims();
        let ctx = Tensor::cat(vec![s.reshape([1, 1]).expand([f, 1]), self.code.clone()], 1);
        self.cnf
            .layers
            .iter()
            .map(|l| {
                let o = l.linear.weight.dims()[1];
                (
                    sigmoid(linear(&l.gate, ctx.clone())).reshape([f, 1, o]),
                    linear(&l.bias, ctx.clone()).reshape([f, 1, o]),
                )
            })
            .collect()
    }

    /// `f(s, x)` `[F, N, 3]` and, when asked, `tr(∂f/∂x)` `[F, N, 1]`.
    fn eval(&self, s: Tensor<1>, x: Tensor<3>, with_trace: bool) -> (Tensor<3>, Option<Tensor<3>>) {
        let [f, n, _] = x.dims();
        let device = x.device();
        let hyper = self.hyper(s);
        let dirs = if self.noise.is_some() { 1 } else { 3 };
        // tangents [F, N, dirs, 3]
        let mut v: Option<Tensor<4>> = with_trace.then(|| match &self.noise {
            Some(e) => e.clone(),
            None => {
                tensor(vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [1, 1, 3, 3], &device)
                    .expand([f, n, 3, 3])
            }
        });
        let mut h = x;
        let last = self.cnf.layers.len() - 1;
        for (k, (layer, (gate, bias))) in self.cnf.layers.iter().zip(hyper).enumerate() {
            let o = layer.linear.weight.dims()[1];
            let u = linear(&layer.linear, h) * gate.clone() + bias;
            // softplus between layers; its slope (the sigmoid) scales the tangents
            let (value, slope) = match (k < last, v.is_some()) {
                (false, _) => (u, None),
                (true, false) => (fast::softplus(u), None),
                (true, true) => {
                    let (value, slope) = fast::softplus_sigmoid(u);
                    (value, Some(slope))
                }
            };
            if let Some(t) = v.take() {
                let i = t.dims()[3];
                let w = layer.linear.weight.val();
                let mut dt = product(t.reshape([f * n * dirs, i]), w).reshape([f, n, dirs, o])
                    * gate.reshape([f, 1, 1, o]);
                if let Some(slope) = slope {
                    dt = dt * slope.reshape([f, n, 1, o]);
                }
                v = Some(dt);
            }
            h = value;
        }
        let trace = v.map(|jv| match &self.noise {
            // ε^T J ε
            Some(e) => (jv * e.clone()).sum_dim(3).reshape([f, n, 1]),
            // Σ_i (J e_i)_i
            None => {
                let eye = tensor(
                    vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    [1, 1, 3, 3],
                    &device,
                );
                (jv * eye).sum_dim(3).sum_dim(2).reshape([f, n, 1])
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
