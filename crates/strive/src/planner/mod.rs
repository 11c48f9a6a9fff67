//! Planners: the black boxes STRIVE attacks, and the closed-loop runner that drives them.
//!
//! A planner controls the ego vehicle. An episode starts with [`Planner::reset`] (map, the
//! ego's box and past); then, every `dt` seconds (0.2 s, re-planning at 5 Hz) the runner
//! gives it an [`Observation`] (the ego's current state and the other vehicles' states over
//! the last 2 s, never their future) and the planner answers the ego's state `dt` later.
//! After 6 s the runner samples the ego trajectory at the scene's 2 Hz. The runner never looks
//! inside a planner: STRIVE treats every planner as a black box.
//!
//! Planners here: [`replay::ReplayPlanner`] (plays back the recorded ego future, open loop),
//! [`rule::RulePlanner`] (the lane-graph planner of Sec. 4.4.2) and [`exec::ExecPlanner`]
//! (any executable speaking the JSON-lines protocol documented in [`exec`]).

pub mod exec;
pub mod mode;
pub mod replay;
pub mod rule;

use std::path::PathBuf;
use std::sync::Arc;

use motionkit_data::traffic::TrafficMap;
use motionkit_geometry::wrap_angle;
use serde::{Deserialize, Serialize};

/// `[x, y, heading, speed]` in the map frame.
pub type State = [f64; 4];

/// Seconds between planner steps and the episode length.
pub const PLAN_DT: f64 = 0.2;
/// Seconds of other vehicles' history in each observation.
pub const HISTORY_S: f64 = 2.0;

/// Why a planner failed; the scenario it was run in is marked failed with this reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlannerError {
    #[error("planner `{0}` could not be started: {1}")]
    Spawn(String, String),
    #[error("planner `{0}` exited or closed its output{1}")]
    Crashed(String, String),
    #[error("planner `{0}` did not answer within {1:.1} s")]
    Timeout(String, f64),
    #[error("planner `{0}` answered something that is not a valid message: {1}")]
    Protocol(String, String),
    #[error("planner `{0}` answered an ego state no vehicle can reach: {1}")]
    Impossible(String, String),
}

/// Another vehicle as the planner sees it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AgentObs {
    pub id: String,
    pub length: f64,
    pub width: f64,
    /// States at `time - k dt` for `k = K..0` (oldest first, the last one is now); starts at
    /// the beginning of the scene's past if that is shorter than 2 s.
    pub history: Vec<State>,
}

/// What the planner sees at one step.
#[derive(Clone, Debug)]
pub struct Observation {
    pub step: usize,
    /// Seconds since the end of the past.
    pub time: f64,
    pub ego: State,
    pub agents: Vec<AgentObs>,
}

/// Episode start.
#[derive(Clone)]
pub struct EpisodeStart {
    pub map: Arc<TrafficMap>,
    /// The map's JSON file (what external planners load).
    pub map_file: PathBuf,
    pub map_name: String,
    pub ego_id: String,
    pub ego_lw: (f64, f64),
    /// Ego past at the scene rate (oldest first, the last one is time 0).
    pub ego_past: Vec<State>,
    pub dt: f64,
    pub steps: usize,
    /// The recorded ego future at the scene rate. Only the replay planner uses it; it is
    /// never sent to external planners.
    pub recorded_future: Option<Vec<State>>,
    /// What a planner's answers must respect.
    pub limits: EgoLimits,
}

/// The physical limits of the ego: a planner's answer that breaks one (a jump no vehicle can
/// make in one re-planning step) fails its episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoLimits {
    /// m/s.
    pub speed_max: f64,
    /// Change of speed, m/s^2.
    pub accel_max: f64,
    /// Change of heading, rad/s.
    pub yaw_rate_max: f64,
}

impl Default for EgoLimits {
    fn default() -> Self {
        // well beyond any car (80 m/s, 15 m/s^2, a full turn in 2 s), so that only answers
        // that cannot happen are refused
        EgoLimits { speed_max: 80.0, accel_max: 15.0, yaw_rate_max: std::f64::consts::PI }
    }
}

impl EgoLimits {
    /// Why going from `from` to `to` in `dt` is impossible, if it is.
    pub fn violation(&self, from: State, to: State, dt: f64) -> Option<String> {
        let moved = (to[0] - from[0]).hypot(to[1] - from[1]);
        let reach = self.speed_max * dt;
        if moved > reach {
            return Some(format!(
                "the ego moved {moved:.3e} m in {dt} s (at most {reach} m at {} m/s)",
                self.speed_max
            ));
        }
        if to[3].abs() > self.speed_max {
            return Some(format!("speed {} m/s (at most {} m/s)", to[3], self.speed_max));
        }
        let dv = (to[3] - from[3]).abs();
        if dv > self.accel_max * dt + 1e-9 {
            return Some(format!(
                "speed changed by {dv:.3} m/s in {dt} s (at most {} m/s^2)",
                self.accel_max
            ));
        }
        let dh = wrap_angle(to[2] - from[2]).abs();
        if dh > self.yaw_rate_max * dt + 1e-9 {
            return Some(format!(
                "heading changed by {dh:.3} rad in {dt} s (at most {} rad/s)",
                self.yaw_rate_max
            ));
        }
        None
    }
}

impl EpisodeStart {
    /// The start of an episode for the ego of a dataset scene on its (loaded) map, with the
    /// recorded future for the replay planner; `maps_dir` is the dataset's `maps/`.
    pub fn for_scene(
        sc: &motionkit_data::traffic::TrafficScene,
        map: Arc<TrafficMap>,
        maps_dir: &std::path::Path,
    ) -> EpisodeStart {
        let e = &sc.vehicles[sc.ego];
        EpisodeStart {
            map,
            map_file: maps_dir.join(format!("{}.json", sc.map)),
            map_name: sc.map.clone(),
            ego_id: e.id.clone(),
            ego_lw: (e.length, e.width),
            ego_past: e.states[..sc.past].to_vec(),
            dt: sc.dt,
            steps: sc.future,
            recorded_future: Some(e.states[sc.past..].to_vec()),
            limits: EgoLimits::default(),
        }
    }
}

pub trait Planner: Send {
    fn name(&self) -> String;
    fn reset(&mut self, start: &EpisodeStart) -> Result<(), PlannerError>;
    /// The ego state `dt` after `obs.time`.
    fn step(&mut self, obs: &Observation) -> Result<State, PlannerError>;
    /// Whether the planner reacts to other vehicles (closed loop). An open-loop planner's
    /// rollout does not depend on the other vehicles, so it is computed once.
    fn closed_loop(&self) -> bool {
        true
    }
}

/// A vehicle's trajectory sampled at the scene rate.
#[derive(Clone, Debug)]
pub struct VehicleTrack {
    pub id: String,
    pub lw: (f64, f64),
    /// `past + future` states, frame `past - 1` at time 0.
    pub states: Vec<State>,
}

/// Interpolate a track at `time` (seconds since the end of the past), clamped to its span.
pub fn state_at(states: &[State], past: usize, dt: f64, time: f64) -> State {
    let f = (time / dt + (past - 1) as f64).clamp(0.0, (states.len() - 1) as f64);
    let i = (f.floor() as usize).min(states.len() - 2);
    let u = f - i as f64;
    let (a, b) = (states[i], states[i + 1]);
    [
        a[0] + u * (b[0] - a[0]),
        a[1] + u * (b[1] - a[1]),
        wrap_angle(a[2] + u * wrap_angle(b[2] - a[2])),
        a[3] + u * (b[3] - a[3]),
    ]
}

/// Everything an episode needs.
pub struct Episode {
    pub start: EpisodeStart,
    pub past: usize,
    pub others: Vec<VehicleTrack>,
}

/// Run a planner through an episode: `start.steps` future frames at the scene rate, re-planning
/// every [`PLAN_DT`]. Returns the ego future at the scene rate.
pub fn run(planner: &mut dyn Planner, ep: &Episode) -> Result<Vec<State>, PlannerError> {
    let st = &ep.start;
    let total = st.steps as f64 * st.dt;
    let n = (total / PLAN_DT).round() as usize;
    planner.reset(st)?;
    let mut ego = *st.ego_past.last().expect("ego has a past");
    let mut traj = vec![ego];
    let hist_steps = (HISTORY_S / PLAN_DT).round() as usize;
    let past_span = (ep.past - 1) as f64 * st.dt;
    for k in 0..n {
        let time = k as f64 * PLAN_DT;
        let agents = ep
            .others
            .iter()
            .map(|o| {
                let history = (0..=hist_steps)
                    .rev()
                    .map(|j| time - j as f64 * PLAN_DT)
                    .filter(|&t| t >= -past_span - 1e-9)
                    .map(|t| state_at(&o.states, ep.past, st.dt, t))
                    .collect();
                AgentObs { id: o.id.clone(), length: o.lw.0, width: o.lw.1, history }
            })
            .collect();
        let obs = Observation { step: k, time, ego, agents };
        let next = planner.step(&obs)?;
        if next.iter().any(|v| !v.is_finite()) {
            return Err(PlannerError::Protocol(
                planner.name(),
                format!("non-finite ego state {next:?} at step {k}"),
            ));
        }
        if let Some(why) = st.limits.violation(ego, next, PLAN_DT) {
            return Err(PlannerError::Impossible(
                planner.name(),
                format!("step {k}: answered {next:?}: {why}"),
            ));
        }
        ego = next;
        traj.push(ego);
    }
    // resample at the scene rate
    Ok((1..=st.steps)
        .map(|f| {
            let t = f as f64 * st.dt / PLAN_DT;
            let i = (t.floor() as usize).min(n - 1);
            let u = t - i as f64;
            let (a, b) = (traj[i], traj[i + 1]);
            [
                a[0] + u * (b[0] - a[0]),
                a[1] + u * (b[1] - a[1]),
                wrap_angle(a[2] + u * wrap_angle(b[2] - a[2])),
                a[3] + u * (b[3] - a[3]),
            ]
        })
        .collect())
}

/// Which planner to build, parsed from `replay`, `rule`, `rule:FILE.toml` or `exec:CMD`.
#[derive(Clone, Debug, PartialEq)]
pub enum PlannerSpec {
    Replay,
    Rule(rule::RuleConfig),
    Exec { cmd: String, timeout_s: f64 },
}

impl PlannerSpec {
    /// Parse a `--planner` value.
    pub fn parse(s: &str) -> crate::Result<PlannerSpec> {
        if s == "replay" {
            return Ok(PlannerSpec::Replay);
        }
        if s == "rule" {
            return Ok(PlannerSpec::Rule(rule::RuleConfig::default()));
        }
        if let Some(f) = s.strip_prefix("rule:") {
            return rule::RuleConfig::load(std::path::Path::new(f)).map(PlannerSpec::Rule);
        }
        if let Some(cmd) = s.strip_prefix("exec:") {
            if cmd.trim().is_empty() {
                return Err(crate::Error::invalid(
                    "--planner exec",
                    "needs a command, for example exec:'python3 examples/planners/cautious.py'",
                ));
            }
            return Ok(PlannerSpec::Exec { cmd: cmd.to_string(), timeout_s: 10.0 });
        }
        Err(crate::Error::invalid(
            "--planner",
            format!(
                "unknown planner `{s}`; expected replay, rule, rule:CONFIG.toml or exec:COMMAND"
            ),
        ))
    }

    /// Check, before any model work, that an external planner's program can be started: the
    /// first word of its command (after `VAR=value` assignments) must be a shell builtin, a
    /// command on PATH or an executable file.
    pub fn check(&self) -> crate::Result<()> {
        let PlannerSpec::Exec { cmd, .. } = self else { return Ok(()) };
        let Some(program) = cmd.split_whitespace().find(|w| !w.contains('=') || w.starts_with('='))
        else {
            return Err(crate::Error::invalid("--planner exec", "needs a command"));
        };
        let found = std::process::Command::new("sh")
            .args(["-c", "command -v \"$1\" >/dev/null", "sh", program])
            .status()
            .map_err(|e| {
                crate::Error::External(format!(
                    "--planner exec:{cmd}: cannot run sh to look up `{program}`: {e}"
                ))
            })?;
        if !found.success() {
            return Err(crate::Error::External(format!(
                "--planner exec:{cmd}: `{program}` is not a command on PATH nor an executable file"
            )));
        }
        Ok(())
    }

    pub fn name(&self) -> String {
        match self {
            PlannerSpec::Replay => "replay".into(),
            PlannerSpec::Rule(_) => "rule".into(),
            PlannerSpec::Exec { cmd, .. } => format!("exec:{cmd}"),
        }
    }

    pub fn build(&self) -> Box<dyn Planner> {
        match self {
            PlannerSpec::Replay => Box::new(replay::ReplayPlanner::default()),
            PlannerSpec::Rule(c) => Box::new(rule::RulePlanner::new(c.clone())),
            PlannerSpec::Exec { cmd, timeout_s } => {
                Box::new(exec::ExecPlanner::new(cmd, *timeout_s))
            }
        }
    }
}
