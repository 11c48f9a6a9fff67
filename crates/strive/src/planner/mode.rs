//! The accident mode of the rule-based planner (Table 4.3): when it switches to its second
//! parameter set, and the features of recent traffic its learned switch reads.

use motionkit_geometry::wrap_angle;
use serde::{Deserialize, Serialize};

use super::{Observation, PLAN_DT};

/// How the planner picks between its regular and accident parameter sets.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum ModeSwitch {
    /// Always regular.
    #[default]
    Off,
    /// Accident mode from `from_time` seconds on (the oracle of Table 4.3, told the
    /// collision time of a generated scenario minus 2 s).
    Oracle { from_time: f64 },
    /// A logistic classifier over features of the last 2 s of traffic (see [`mode_features`]).
    Learned { weights: Vec<f64>, bias: f64, threshold: f64 },
}

/// The logistic classifier of [`ModeSwitch::Learned`]: `sigmoid(bias + weights . features)`.
pub fn logistic(weights: &[f64], bias: f64, features: &[f64]) -> f64 {
    let z: f64 = bias + weights.iter().zip(features).map(|(w, x)| w * x).sum::<f64>();
    1.0 / (1.0 + (-z).exp())
}

/// Features of the last 2 s of traffic seen by the ego, for the accident-mode classifier:
/// inverse distance to the nearest vehicle, its closing speed, the largest closing speed of a
/// vehicle within 20 m, the ego speed, the nearest vehicle's acceleration and yaw change, and
/// the time-to-collision proxy `d / closing speed` (inverted, clamped).
pub fn mode_features(obs: &Observation, ego_lw: (f64, f64)) -> Vec<f64> {
    let e = obs.ego;
    let mut nearest = (f64::INFINITY, 0.0, 0.0, 0.0);
    let mut max_close: f64 = 0.0;
    for a in &obs.agents {
        let cur = *a.history.last().expect("history");
        let d = ((cur[0] - e[0]).hypot(cur[1] - e[1]) - 0.5 * (ego_lw.0 + a.length)).max(0.0);
        let close = if a.history.len() >= 2 {
            let prev = a.history[a.history.len() - 2];
            let dp =
                ((prev[0] - e[0]).hypot(prev[1] - e[1]) - 0.5 * (ego_lw.0 + a.length)).max(0.0);
            (dp - d) / PLAN_DT
        } else {
            0.0
        };
        let first = a.history[0];
        let span = (a.history.len().max(2) - 1) as f64 * PLAN_DT;
        let acc = (cur[3] - first[3]) / span;
        let yaw = wrap_angle(cur[2] - first[2]).abs() / span;
        if d < 20.0 {
            max_close = max_close.max(close);
        }
        if d < nearest.0 {
            nearest = (d, close, acc, yaw);
        }
    }
    let inv_d = if nearest.0.is_finite() { 1.0 / (1.0 + nearest.0) } else { 0.0 };
    let ttc_inv = if nearest.0.is_finite() && nearest.1 > 0.0 {
        (nearest.1 / (nearest.0 + 0.5)).min(5.0)
    } else {
        0.0
    };
    vec![
        inv_d,
        nearest.1 / 10.0,
        max_close / 10.0,
        e[3] / 10.0,
        nearest.2 / 3.0,
        nearest.3,
        ttc_inv,
    ]
}
