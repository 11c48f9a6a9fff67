//! The scenario format written by `strive attack` (`scenarios/ID.json`) and its one assembly
//! from the results of an optimization batch, used by STRIVE and the Bicycle baseline alike.

use std::path::{Path, PathBuf};

use motionkit_data::traffic::TrafficScene;
use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::collision::env_collision;
use crate::planner::State;

/// How a scenario's optimization ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The planner collided.
    Collision,
    /// Optimized to the end without a collision.
    NoCollision,
    /// Failed the feasibility test; not optimized.
    Filtered,
    /// The planner failed (crashed, timed out, answered garbage); see `reason`.
    Failed,
}

impl Status {
    pub fn name(self) -> &'static str {
        match self {
            Status::Collision => "collision",
            Status::NoCollision => "no_collision",
            Status::Filtered => "filtered",
            Status::Failed => "failed",
        }
    }

    /// Whether the scene went through adversarial optimization.
    pub fn optimized(self) -> bool {
        matches!(self, Status::Collision | Status::NoCollision)
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a scene left the optimization before its end.
#[derive(Clone, Debug, PartialEq)]
pub struct Halted {
    /// [`Status::Filtered`] or [`Status::Failed`].
    pub status: Status,
    pub reason: String,
}

impl Halted {
    pub fn filtered(reason: impl Into<String>) -> Halted {
        Halted { status: Status::Filtered, reason: reason.into() }
    }
    pub fn failed(reason: impl Into<String>) -> Halted {
        Halted { status: Status::Failed, reason: reason.into() }
    }
}

/// The first collision of the planner's rollout: with which vehicle slot, at which future frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Collision {
    pub agent: usize,
    pub step: usize,
}

/// One generated scenario, written as `scenarios/ID.json`.
///
/// Trajectories are `[vehicle][frame] = [x, y, heading, speed]` in the map frame (vehicle 0
/// is the ego, then the others nearest first); futures have 12 frames at 2 Hz after the
/// 4-frame past. Fields:
/// * `status`: `"collision"` (the planner collided), `"no_collision"`, `"filtered"` (failed
///   the feasibility test; not optimized) or `"failed"` (the planner failed; see `reason`);
/// * `fut_init`: recorded futures, the ego's being the planner's rollout in the unmodified scene;
/// * `fut_adv`: decoded adversarial futures of the others, and the real planner's rollout
///   against them for the ego; `fut_internal_ego`: the traffic model's approximation of the
///   planner (`Y-hat plan`);
/// * `fut_sol`: the solution (decoded ego future avoiding the collision, others held), or
///   null; `solution_found`;
/// * `attack_agt`: index of the vehicle the planner collided with; `attack_t`: future frame of
///   the first collision;
/// * `z_adv`, `z_sol`, `z_prior`: latents (`[vehicle][latent]`) after adversarial and solution
///   optimization and the prior means;
/// * `planner_offroad`: whether the planner's rollout in the adversarial scenario leaves the
///   drivable area (more than 5% of its box off the road at some frame); null if not optimized;
/// * `lw`, `sem` (`"car"`/`"truck"`), `vehicle_ids`; `seconds`: optimization time of its batch
///   divided by the batch size.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Scenario {
    pub id: String,
    pub map: String,
    pub planner: String,
    pub status: Status,
    pub reason: Option<String>,
    pub dt: f64,
    #[serde(rename = "N")]
    pub n: usize,
    pub vehicle_ids: Vec<String>,
    pub lw: Vec<[f64; 2]>,
    pub sem: Vec<String>,
    pub past: Vec<Vec<State>>,
    pub fut_init: Vec<Vec<State>>,
    pub fut_adv: Option<Vec<Vec<State>>>,
    pub fut_internal_ego: Option<Vec<State>>,
    pub fut_sol: Option<Vec<Vec<State>>>,
    pub attack_agt: Option<usize>,
    pub attack_t: Option<usize>,
    pub solution_found: Option<bool>,
    pub z_adv: Option<Vec<Vec<f32>>>,
    pub z_sol: Option<Vec<Vec<f32>>>,
    pub z_prior: Vec<Vec<f32>>,
    /// `-log p(z)` of the attacker's latent under the learned prior (adversarial latents for
    /// STRIVE, latents fitted to the scenario for the Bicycle baseline).
    pub nll_attacker: Option<f64>,
    pub adv_iters: usize,
    pub seconds: f64,
    #[serde(default)]
    pub planner_offroad: Option<bool>,
}

/// A solution of a colliding scene: the decoded futures (scene frame, per slot), its latents
/// (the batch's rows) and whether it avoids every collision.
pub struct Solution<'a> {
    pub futures: &'a [Vec<State>],
    pub latents: &'a [f32],
    pub found: bool,
}

/// What an optimization batch found for one of its scenes. Trajectories are in the scene frame,
/// indexed by slot; latents are the batch's `[B * N, latent]` rows.
pub struct SceneResult<'a> {
    pub halted: Option<&'a Halted>,
    pub collision: Option<Collision>,
    pub fut_init: Vec<Vec<State>>,
    pub fut_adv: Option<Vec<Vec<State>>>,
    pub fut_internal_ego: Option<Vec<State>>,
    pub solution: Option<Solution<'a>>,
    pub z_adv: Option<&'a [f32]>,
    pub z_prior: &'a [f32],
    pub latent: usize,
    pub nll_attacker: Option<f64>,
    pub adv_iters: usize,
    pub seconds: f64,
}

impl Scenario {
    /// Assemble the scenario of slot `b` of an optimization batch of `scene`s.
    pub fn assemble(
        scene: &TrafficScene,
        batch: &Batch,
        b: usize,
        planner: String,
        result: SceneResult,
    ) -> Scenario {
        let slots: Vec<usize> =
            batch.slots[b].iter().copied().filter(|&s| s != usize::MAX).collect();
        let count = slots.len();
        let world = |futures: &[Vec<State>]| -> Vec<Vec<State>> {
            (0..count).map(|i| batch.to_world(b, &futures[i])).collect()
        };
        let (n, l) = (batch.n, result.latent);
        let rows = |z: &[f32]| -> Vec<Vec<f32>> {
            (0..count).map(|i| z[(b * n + i) * l..(b * n + i + 1) * l].to_vec()).collect()
        };
        let (status, reason) = match (result.halted, result.collision) {
            (Some(h), _) => (h.status, Some(h.reason.clone())),
            (None, Some(_)) => (Status::Collision, None),
            (None, None) => (Status::NoCollision, None),
        };
        let vehicle = |s: usize| &scene.vehicles[s];
        let fut_adv = result.fut_adv.as_deref().map(world);
        let ego_size = (batch.length(b, 0), batch.width(b, 0));
        let planner_offroad =
            fut_adv.as_ref().map(|f| env_collision(&f[0], ego_size, &batch.maps[b].raster));
        Scenario {
            id: scene.id.clone(),
            map: scene.map.clone(),
            planner,
            status,
            reason,
            dt: scene.dt,
            n: count,
            vehicle_ids: slots.iter().map(|&s| vehicle(s).id.clone()).collect(),
            lw: slots.iter().map(|&s| [vehicle(s).length, vehicle(s).width]).collect(),
            sem: slots.iter().map(|&s| format!("{:?}", vehicle(s).class).to_lowercase()).collect(),
            past: slots.iter().map(|&s| vehicle(s).states[..scene.past].to_vec()).collect(),
            fut_init: world(&result.fut_init),
            fut_adv,
            fut_internal_ego: result.fut_internal_ego.as_deref().map(|f| batch.to_world(b, f)),
            fut_sol: result.solution.as_ref().map(|s| world(s.futures)),
            attack_agt: result.collision.map(|c| c.agent),
            attack_t: result.collision.map(|c| c.step),
            solution_found: result.solution.as_ref().map(|s| s.found),
            z_adv: result.z_adv.map(rows),
            z_sol: result.solution.as_ref().map(|s| rows(s.latents)),
            z_prior: rows(result.z_prior),
            nll_attacker: result.nll_attacker,
            adv_iters: result.adv_iters,
            seconds: result.seconds,
            planner_offroad,
        }
    }
}

/// Where `attack` writes a scenario: `OUT/scenarios/ID.json` (beside `OUT/img/ID.png`,
/// `OUT/index.html`, `OUT/summary.json`).
pub fn scenario_path(out: &Path, id: &str) -> PathBuf {
    out.join("scenarios").join(format!("{id}.json"))
}
