//! The full CaSPR model (thesis 3.3): TPointNet++ gives `z0 = [z_dyn, z_static]`; a latent ODE
//! `dz/dt = f(z)` (an autonomous MLP with tanh) advects `z_dyn` to any canonical time `t`;
//! the CNF, conditioned on `[z_static, z_t]`, gives the likelihood of (and samples) the
//! canonical partial surface at `t`.
//!
//! Loss: `L = w_r * 1024 * mean NLL per point + w_c * mean |T-NOCS error|` per coordinate,
//! which is the reference's `0.01 * mean(sum over 1024 points of NLL) + 100 * L1` at any
//! number of points. The CNF works on `NOCS - 0.5` (centred on the base distribution).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use motionkit_core::backend::{Device, Tensor, int_tensor, tensor};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::kernels::linear;
use motionkit_core::preset::Preset;
use serde::{Deserialize, Serialize};

use crate::cnf::{Cnf, CnfConfig, Solver, Trace};
use crate::tpointnet::{SequenceBatch, TPointNet, TPointNetConfig, TPointNetOutput, Variant};
use crate::{Error, Result};

/// Loss weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CasprLosses {
    /// `w_r` (the reference: 0.01, on the sum over 1024 points).
    pub reconstruction: f64,
    /// `w_c` (the reference: 100).
    pub canonical: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CasprConfig {
    pub preset: Preset,
    pub tpointnet: TPointNetConfig,
    /// Leading dimensions of `z0` that the latent ODE evolves (the reference: 64 of 1600).
    pub dynamic: usize,
    /// Hidden widths of the latent dynamics (the reference: 512, 512, 512, tanh).
    pub ode_hidden: Vec<usize>,
    pub ode_solver: Solver,
    pub cnf: CnfConfig,
    pub losses: CasprLosses,
    /// Points per frame the CNF is trained on (the reference: all 1024).
    pub cnf_points: usize,
    /// Regress T-NOCS (off for deforming data without canonical labels).
    pub regress_tnocs: bool,
}

impl CasprConfig {
    pub fn preset(preset: Preset) -> CasprConfig {
        let tpointnet = TPointNetConfig::preset(preset, Variant::TPointNet2);
        let latent = tpointnet.latent;
        let (dynamic, ode_hidden, cnf_hidden, ode_solver, cnf_solver, cnf_points) = match preset {
            Preset::Paper => (
                64,
                vec![512, 512, 512],
                vec![512, 512, 512],
                Solver::Dopri5 { rtol: 1e-3, atol: 1e-3 },
                Solver::Dopri5 { rtol: 1e-5, atol: 1e-5 },
                1024,
            ),
            Preset::Small => (
                32,
                vec![128, 128],
                vec![64, 64, 64],
                Solver::Rk4 { steps: 4 },
                Solver::Rk4 { steps: 4 },
                128,
            ),
            Preset::Tiny => {
                (8, vec![16], vec![16, 16], Solver::Rk4 { steps: 2 }, Solver::Rk4 { steps: 2 }, 32)
            }
        };
        CasprConfig {
            preset,
            tpointnet,
            dynamic,
            ode_hidden,
            ode_solver,
            cnf: CnfConfig {
                hidden: cnf_hidden,
                context: latent,
                solver: cnf_solver,
                trace: Trace::Exact,
                end_time: 0.5,
            },
            losses: CasprLosses { reconstruction: 0.01, canonical: 100.0 },
            cnf_points,
            regress_tnocs: true,
        }
    }

    pub fn init(&self, device: &Device) -> Caspr {
        Caspr {
            tpointnet: self.tpointnet.init(device),
            dynamics: init_dynamics(self.dynamic, &self.ode_hidden, device),
            cnf: self.cnf.init(device),
            config: self.clone(),
        }
    }
}

/// The latent dynamics `f`: `dynamic -> hidden... -> dynamic` with tanh between, weights drawn
/// from N(0, 0.1) (the reference's).
pub fn init_dynamics(dynamic: usize, hidden: &[usize], device: &Device) -> Vec<Linear> {
    let mut layers = Vec::new();
    let mut w = dynamic;
    for &o in hidden.iter().chain([&dynamic]) {
        layers.push(
            LinearConfig::new(w, o)
                .with_initializer(burn::nn::Initializer::Normal { mean: 0.0, std: 0.1 })
                .init(device),
        );
        w = o;
    }
    layers
}

impl ModelConfig for CasprConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        self.tpointnet.validate()?;
        self.cnf.validate()?;
        if self.tpointnet.variant != Variant::TPointNet2 {
            return Err("the full model uses the tpointnet2 variant".into());
        }
        if self.dynamic == 0 || self.dynamic >= self.tpointnet.latent {
            return Err(format!(
                "dynamic must be in 1..{} (the latent width)",
                self.tpointnet.latent
            ));
        }
        if self.cnf.context != self.tpointnet.latent {
            return Err("the CNF's context width must equal TPointNet++'s latent width".into());
        }
        if self.cnf_points == 0 {
            return Err("cnf_points must be positive".into());
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct Caspr {
    pub tpointnet: TPointNet,
    pub dynamics: Vec<Linear>,
    pub cnf: Cnf,
    #[module(skip)]
    pub config: CasprConfig,
}

/// What the encoder gives for a batch.
pub struct Encoded {
    pub canonical: TPointNetOutput,
    /// `[B, latent - dynamic]`
    pub z_static: Tensor<2>,
    /// `[B, dynamic]`
    pub z_dynamic: Tensor<2>,
}

fn dynamics_rhs(layers: &[Linear], z: Tensor<2>) -> Tensor<2> {
    let last = layers.len() - 1;
    let mut h = z;
    for (k, l) in layers.iter().enumerate() {
        h = linear(l, h);
        if k < last {
            h = motionkit_core::nn::activation::tanh(h);
        }
    }
    h
}

/// Split TPointNet++'s `z0` into its dynamic (leading `dynamic` dimensions) and static parts.
pub fn split_latent(canonical: TPointNetOutput, dynamic: usize) -> Encoded {
    let [b, latent] = canonical.z0.dims();
    Encoded {
        z_dynamic: canonical.z0.clone().slice([0..b, 0..dynamic]),
        z_static: canonical.z0.clone().slice([0..b, dynamic..latent]),
        canonical,
    }
}

/// The codes `[B * K, latent]` = `[z_static, z_dynamic(t)]` of every item at each of its
/// canonical `times` (`[B][K]`, any order, may exceed 1): the latent ODE with dynamics
/// `layers` is integrated once from 0 through the sorted union of the times.
pub fn latent_codes(
    layers: &[Linear],
    solver: &Solver,
    encoded: &Encoded,
    times: &[Vec<f64>],
) -> Result<Tensor<2>> {
    let [b, d] = encoded.z_dynamic.dims();
    let device = encoded.z_dynamic.device();
    let mut grid: Vec<f64> = times.iter().flatten().copied().chain([0.0]).collect();
    if grid.iter().any(|t| !t.is_finite() || *t < 0.0) {
        return Err(Error::invalid("canonical times", "must be finite and at least 0"));
    }
    grid.sort_by(f64::total_cmp);
    grid.dedup();
    let mut states = vec![encoded.z_dynamic.clone()];
    for w in grid.windows(2) {
        let z = states.last().unwrap().clone();
        let next = solver.solve(|_, z| dynamics_rhs(layers, z), z, w[0], w[1], "latent ODE")?.0;
        states.push(next);
    }
    // [G, B, d] -> pick (grid index, item) for each requested time
    let k = times[0].len();
    let stacked = Tensor::stack::<3>(states, 0).reshape([grid.len() * b, d]);
    let mut index = Vec::with_capacity(b * k);
    for (item, ts) in times.iter().enumerate() {
        for t in ts {
            let g = grid.binary_search_by(|x| x.total_cmp(t)).expect("time on the grid");
            index.push((g * b + item) as i64);
        }
    }
    let z_t = stacked.select(0, int_tensor(index, [b * k], &device));
    let s = encoded.z_static.dims()[1];
    let z_static =
        encoded.z_static.clone().reshape([b, 1, s]).expand([b, k, s]).reshape([b * k, s]);
    Ok(Tensor::cat(vec![z_static, z_t], 1))
}

impl Caspr {
    pub fn encode(&self, input: &SequenceBatch) -> Encoded {
        split_latent(self.tpointnet.forward(input), self.config.dynamic)
    }

    /// The CNF codes `[B * K, latent]` of every item at each of its canonical `times`
    /// ([`latent_codes`]).
    pub fn codes(&self, encoded: &Encoded, times: &[Vec<f64>]) -> Result<Tensor<2>> {
        latent_codes(&self.dynamics, &self.config.ode_solver, encoded, times)
    }

    /// Sample `points` canonical points at each code from base samples `z` `[B*K, points, 3]`;
    /// NOCS coordinates (the CNF's space shifted back by +0.5).
    pub fn reconstruct(&self, codes: Tensor<2>, z: Tensor<3>) -> Result<Tensor<3>> {
        Ok(self.cnf.sample(z, codes)? + 0.5)
    }
}

/// Shifted NOCS targets `[F, N, 3]` for the CNF from host NOCS values.
pub fn cnf_targets(nocs: Vec<f32>, frames: usize, points: usize, device: &Device) -> Tensor<3> {
    tensor(nocs, [frames, points, 3], device) - 0.5
}
