//! The Replay planner: plays back the recorded ego future, ignoring everyone (open loop).

use super::{EpisodeStart, Observation, Planner, PlannerError, State, state_at};

#[derive(Default)]
pub struct ReplayPlanner {
    track: Vec<State>,
    past: usize,
    dt: f64,
}

impl Planner for ReplayPlanner {
    fn name(&self) -> String {
        "replay".into()
    }
    fn reset(&mut self, start: &EpisodeStart) -> Result<(), PlannerError> {
        let fut = start.recorded_future.as_ref().ok_or_else(|| {
            PlannerError::Protocol(
                "replay".into(),
                "the scene has no recorded ego future to replay".into(),
            )
        })?;
        self.track = start.ego_past.iter().chain(fut).copied().collect();
        self.past = start.ego_past.len();
        self.dt = start.dt;
        Ok(())
    }
    fn step(&mut self, obs: &Observation) -> Result<State, PlannerError> {
        Ok(state_at(&self.track, self.past, self.dt, obs.time + super::PLAN_DT))
    }
    fn closed_loop(&self) -> bool {
        false
    }
}
