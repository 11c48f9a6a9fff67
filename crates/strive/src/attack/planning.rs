//! The real planner in the loop: episodes built from decoded futures, rolled for every scene of
//! a batch in parallel, and the first collision of its rollout.

use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use rayon::prelude::*;

use super::setup::Setup;
use crate::collision::first_collision;
use crate::planner::{Episode, EpisodeStart, Planner, State, VehicleTrack};
use crate::scenario::Collision;

/// The planner episode of scene `b` with the others' futures `others_future` (scene frame, per
/// slot).
pub fn episode(
    setup: &Setup,
    scenes: &[&TrafficScene],
    ds: &TrafficDataset,
    b: usize,
    others_future: &[Vec<State>],
) -> Episode {
    let batch = &setup.batch;
    let sc = scenes[b];
    let mut others = vec![];
    for i in 1..batch.n {
        if !batch.is_valid(b, i) {
            continue;
        }
        let v = &sc.vehicles[batch.slots[b][i]];
        let mut states = v.states[..sc.past].to_vec();
        states.extend(batch.to_world(b, &others_future[i]));
        others.push(VehicleTrack { id: v.id.clone(), lw: (v.length, v.width), states });
    }
    Episode {
        start: EpisodeStart::for_scene(sc, batch.maps[b].clone(), &ds.dir.join("maps")),
        past: sc.past,
        others,
    }
}

/// A planner rollout in the scene frame, or why the planner failed.
pub type Rollout = Result<Vec<State>, String>;

/// Roll every scene's planner that has an episode (in parallel); results in the scene frame.
pub fn roll_planners(
    planners: &mut [Box<dyn Planner>],
    episodes: Vec<Option<Episode>>,
    setup: &Setup,
) -> Vec<Option<Rollout>> {
    let results: Vec<Option<Rollout>> = planners
        .par_iter_mut()
        .zip(episodes.into_par_iter())
        .map(|(p, e)| e.map(|e| crate::planner::run(p.as_mut(), &e).map_err(|x| x.to_string())))
        .collect();
    results
        .into_iter()
        .enumerate()
        .map(|(b, r)| r.map(|r| r.map(|t| setup.batch.to_scene(b, &t))))
        .collect()
}

/// The earliest collision of the planner's rollout `plan` with the other vehicles of scene `b`.
pub fn collision_of(
    setup: &Setup,
    b: usize,
    plan: &[State],
    others: &[Vec<State>],
) -> Option<Collision> {
    let batch = &setup.batch;
    let ego_size = (batch.length(b, 0), batch.width(b, 0));
    let mut best: Option<Collision> = None;
    for (i, other) in others.iter().enumerate().take(batch.n).skip(1) {
        if !batch.is_valid(b, i) {
            continue;
        }
        if let Some(step) =
            first_collision(plan, ego_size, other, (batch.length(b, i), batch.width(b, i)))
            && best.is_none_or(|c| step < c.step)
        {
            best = Some(Collision { agent: i, step });
        }
    }
    best
}
