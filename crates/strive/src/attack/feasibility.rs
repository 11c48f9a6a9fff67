//! Step 1, feasibility: 20 prior samples; a scene is kept if some non-ego vehicle that starts in
//! front of the ego and moves (faster than 1 m/s at some future step of the sample) comes within
//! 10 m of it in the future with drivable ground between.

use motionkit_core::rng::Rng;

use super::setup::Setup;
use crate::batch::Batch;
use crate::planner::State;

/// Key of the feasibility stream of a batch.
pub const FEASIBILITY_KEY: u64 = 4242;

/// Why a scene was filtered out.
pub const FILTERED_REASON: &str = "no vehicle that starts in front of the ego and moves comes within 10 m of it in the prior samples";

/// Which non-ego slots can attack (`[B * N]`, 1 or 0): valid, not starting behind the ego.
pub fn attack_mask(batch: &Batch) -> Vec<f32> {
    let mut m = vec![0.0; batch.b * batch.n];
    for b in 0..batch.b {
        for i in 1..batch.n {
            if batch.is_valid(b, i) && batch.past_states[b][i][batch.past - 1][0] >= 0.0 {
                m[b * batch.n + i] = 1.0;
            }
        }
    }
    m
}

/// The feasibility test for every scene of the batch; each scene's prior samples come from the
/// stream of (`seed`, its id), so the outcome does not depend on the batch.
pub fn feasible(setup: &Setup, seed: u64, samples: usize, radius: f64) -> Vec<bool> {
    let batch = &setup.batch;
    let amask = attack_mask(batch);
    let mut ok = vec![false; batch.b];
    let mut streams = setup.scene_streams(Rng::derive(seed, FEASIBILITY_KEY).next_u64());
    for _ in 0..samples {
        let states = setup.decode_states(setup.sample_prior(&mut streams));
        for (b, pass) in ok.iter_mut().enumerate() {
            *pass = *pass || comes_close(batch, b, &amask, &states[b], radius);
        }
    }
    ok
}

/// Whether a moving attacker of scene `b` comes within `radius` of the ego in `states`.
fn comes_close(batch: &Batch, b: usize, amask: &[f32], states: &[Vec<State>], radius: f64) -> bool {
    (1..batch.n).any(|i| {
        // in front of the ego and moving at some point (not parked)
        if amask[b * batch.n + i] == 0.0 || states[i].iter().all(|s| s[3] < 1.0) {
            return false;
        }
        (0..batch.future).any(|t| {
            let (e, a) = (states[0][t], states[i][t]);
            (e[0] - a[0]).hypot(e[1] - a[1]) <= radius && drivable_between(batch, b, e, a)
        })
    })
}

/// Whether the segment between two scene-frame states of scene `b` is drivable (11 samples).
pub fn drivable_between(batch: &Batch, b: usize, p: State, q: State) -> bool {
    let map = &batch.maps[b].raster;
    (0..=10).all(|k| {
        let u = k as f64 / 10.0;
        let w = batch.frames[b].apply([p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]);
        map.drivable(w)
    })
}
