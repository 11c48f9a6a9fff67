//! The rule-based lane-graph planner of Sec. 4.4.2.
//!
//! 1. Splines: the ego's path is fixed at reset from the lane graph (the car lane matching its
//!    pose within `match_dist` m and `match_angle_deg`, followed along the straightest
//!    successors), resampled every `spline_step` m and smoothed by a moving average over
//!    `path_smoothing` m each side. It never changes lanes. Its curvature limits the speed to
//!    `sqrt(max_lateral_accel / curvature)`, braked back at `accmax` into an envelope.
//! 2. Predictions: every other vehicle within `interaction_dist` is matched to lanes the same
//!    way and predicted along each matched lane's path, its speed moving towards
//!    `pred_speed_factors` times its current speed at half of `accmax` (constant heading when
//!    no lane matches).
//! 3. Candidates: `n_speeds x n_speeds` two-phase speed profiles: a target speed for the first
//!    half of the look-ahead among those reachable at `accmax` (braking included), then another
//!    for the second half.
//! 4. Collision probability of a candidate: at each look-ahead step `t = 0..horizon`, `d_t` is
//!    the smallest clearance between the ego's circle cover and any prediction's (5 circles: one
//!    of radius `w/2` at the centre and four of radius `w/4` towards the corners);
//!    `p_t = 1 + tanh(-d_t (wmin + t wfac))` (`1` if they overlap) and `p_col = 1 - prod_t (1 -
//! p_t)`.
//!    Each candidate is capped by the envelope along the path (never braking harder than
//!    `accmax` for it).
//! 5. Among candidates with `p_col < pmax` drive the one covering most distance (the least, if
//!    the ego is off the lane graph), else the least likely to collide; re-plan every `dt` (5 Hz).
//!
//! Hyperparameters are a TOML file of [`RuleConfig`]'s fields (`--planner rule:FILE.toml`);
//! the defaults are the reference planner's. The `accident` field holds an optional second
//! parameter set used in "accident mode" (Table 4.3), switched by [`ModeSwitch`].

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use motionkit_data::roadnet::{arc_lengths, point_at, resample};
use motionkit_data::traffic::TrafficMap;
use motionkit_geometry::{P2, Se2};
use serde::{Deserialize, Serialize};

use super::mode::{ModeSwitch, logistic, mode_features};
use super::{EpisodeStart, Observation, PLAN_DT, Planner, PlannerError, State};

/// The tunable parameters of one driving mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuleParams {
    /// Maximum speed (m/s).
    pub smax: f64,
    /// Maximum acceleration and braking (m/s^2).
    pub accmax: f64,
    pub wmin: f64,
    pub wfac: f64,
    /// Collision probability below which a candidate is safe.
    pub pmax: f64,
}

impl Default for RuleParams {
    fn default() -> Self {
        RuleParams { smax: 15.0, accmax: 3.0, wmin: 0.7, wfac: 0.05, pmax: 0.1 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuleConfig {
    /// Look-ahead steps of `dt` (re-planning period, 0.2 s).
    pub horizon: usize,
    pub match_dist: f64,
    pub match_angle_deg: f64,
    pub spline_step: f64,
    /// Half-width (m) of the moving average that smooths the ego's path: lane shapes meet at
    /// junctions with kinks that no vehicle can follow; the average turns them into arcs.
    pub path_smoothing: f64,
    /// Largest lateral acceleration (m/s^2) on the ego's path: candidate speeds are capped at
    /// `sqrt(max_lateral_accel / curvature)`, braked back at `accmax` from every curve ahead.
    /// The default, 5.5, is SUMO's own limit on turning speeds (netconvert's
    /// `junctions.limit-turn-speed`), so the ego takes curves as the recorded traffic does.
    pub max_lateral_accel: f64,
    pub pred_speed_factors: Vec<f64>,
    pub n_speeds: usize,
    /// Lanes per vehicle considered for predictions.
    pub max_pred_lanes: usize,
    /// Vehicles farther than this (m) are ignored.
    pub interaction_dist: f64,
    pub regular: RuleParams,
    pub accident: Option<RuleParams>,
    pub switch: ModeSwitch,
}

impl Default for RuleConfig {
    fn default() -> Self {
        RuleConfig {
            horizon: 25,
            match_dist: 2.0,
            match_angle_deg: 20.0,
            spline_step: 0.4,
            path_smoothing: 3.0,
            max_lateral_accel: 5.5,
            pred_speed_factors: vec![0.5, 1.0],
            n_speeds: 5,
            max_pred_lanes: 3,
            interaction_dist: 70.0,
            regular: RuleParams::default(),
            accident: None,
            switch: ModeSwitch::Off,
        }
    }
}

impl RuleConfig {
    /// Read and validate a planner config file.
    pub fn load(path: &Path) -> crate::Result<RuleConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| crate::Error::io(path, "read planner config", e))?;
        let c: RuleConfig = toml::from_str(&text).map_err(|e| {
            crate::Error::invalid(
                path.display(),
                format!("not a rule planner config: {}", e.to_string().replace('\n', " ")),
            )
        })?;
        c.validate().map_err(|m| crate::Error::invalid(path.display(), m))?;
        Ok(c)
    }
    pub fn validate(&self) -> Result<(), String> {
        let ps = std::iter::once(&self.regular).chain(self.accident.as_ref());
        for p in ps {
            if !(p.smax > 0.0
                && p.accmax > 0.0
                && p.pmax > 0.0
                && p.pmax < 1.0
                && p.wmin > 0.0
                && p.wfac >= 0.0)
            {
                return Err(format!(
                    "field `regular`/`accident`: expected positive smax, accmax, wmin, wfac >= 0 and 0 < pmax < 1, got {p:?}"
                ));
            }
        }
        if self.horizon == 0
            || self.n_speeds < 2
            || self.spline_step <= 0.0
            || !self.path_smoothing.is_finite()
            || self.path_smoothing < 0.0
            || !self.max_lateral_accel.is_finite()
            || self.max_lateral_accel <= 0.0
            || self.pred_speed_factors.is_empty()
        {
            return Err("fields `horizon`, `n_speeds` (>= 2), `spline_step` and `pred_speed_factors` must be positive/non-empty, `path_smoothing` >= 0 and `max_lateral_accel` > 0".into());
        }
        Ok(())
    }
}

struct Path2 {
    pts: Vec<P2>,
    cum: Vec<f64>,
    /// Largest speed at each vertex (empty: no limit).
    speed_limits: Vec<f64>,
}

impl Path2 {
    fn new(pts: Vec<P2>) -> Path2 {
        let cum = arc_lengths(&pts);
        Path2 { pts, cum, speed_limits: vec![] }
    }
    /// A path whose speed is limited by its curvature to `max_lateral_accel`.
    fn with_speed_limits(pts: Vec<P2>, max_lateral_accel: f64) -> Path2 {
        let speed_limits = curvature_speed_limits(&pts, max_lateral_accel);
        Path2 { speed_limits, ..Path2::new(pts) }
    }
    fn pose(&self, s: f64) -> (P2, f64) {
        point_at(&self.pts, &self.cum, s)
    }
    /// The curvature speed limits braked back at `decel`: no vertex's limit is higher than
    /// what braking at `decel` from it reaches at the next one, so keeping under it never
    /// takes more braking than `decel`. Empty without limits.
    fn braking_envelope(&self, decel: f64) -> Vec<f64> {
        let mut env = self.speed_limits.clone();
        for i in (0..env.len().saturating_sub(1)).rev() {
            let ds = self.cum[i + 1] - self.cum[i];
            env[i] = env[i].min((env[i + 1] * env[i + 1] + 2.0 * decel * ds).sqrt());
        }
        env
    }
    /// The lowest value of `envelope` at the vertices passed in moving from arc length `a` to
    /// `b` (those of the segments holding `a` and `b` included).
    fn lowest_between(&self, envelope: &[f64], a: f64, b: f64) -> f64 {
        if envelope.is_empty() {
            return f64::INFINITY;
        }
        let n = self.cum.len();
        let first = self.cum.partition_point(|&c| c < a).saturating_sub(1);
        let last = self.cum.partition_point(|&c| c <= b).min(n - 1);
        envelope[first..=last.max(first)].iter().copied().fold(f64::INFINITY, f64::min)
    }
}

/// Moving average of a polyline over `half` vertices on each side; the window narrows towards
/// the ends, which stay where they are.
fn smooth(pts: &[P2], half: usize) -> Vec<P2> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let k = half.min(i).min(n - 1 - i);
            let window = &pts[i - k..=i + k];
            let m = window.len() as f64;
            [
                window.iter().map(|p| p[0]).sum::<f64>() / m,
                window.iter().map(|p| p[1]).sum::<f64>() / m,
            ]
        })
        .collect()
}

/// `sqrt(max_lateral_accel / curvature)` at each vertex, the curvature being the turn between
/// its two segments over their mean length (unlimited at the ends and on straight parts).
fn curvature_speed_limits(pts: &[P2], max_lateral_accel: f64) -> Vec<f64> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            if i == 0 || i + 1 == n {
                return f64::INFINITY;
            }
            let (a, b, c) = (pts[i - 1], pts[i], pts[i + 1]);
            let h1 = (b[1] - a[1]).atan2(b[0] - a[0]);
            let h2 = (c[1] - b[1]).atan2(c[0] - b[0]);
            let length =
                0.5 * ((b[0] - a[0]).hypot(b[1] - a[1]) + (c[0] - b[0]).hypot(c[1] - b[1]));
            let curvature = motionkit_geometry::wrap_angle(h2 - h1).abs() / length.max(1e-9);
            if curvature < 1e-9 { f64::INFINITY } else { (max_lateral_accel / curvature).sqrt() }
        })
        .collect()
}

/// Predicted poses of another vehicle (one per planning step) with its box size.
struct Prediction {
    poses: Vec<(P2, f64)>,
    length: f64,
    width: f64,
}

/// One candidate speed profile of the ego.
#[derive(Clone, Copy)]
struct Candidate {
    /// `1 - prod_t (1 - p_t)` over the profile.
    collision_probability: f64,
    /// Distance travelled along the path.
    distance: f64,
    /// Speed after the first step (what is executed).
    first_speed: f64,
}

pub struct RulePlanner {
    cfg: RuleConfig,
    map: Option<Arc<TrafficMap>>,
    path: Option<Path2>,
    s: f64,
    lw: (f64, f64),
    lane_paths: HashMap<usize, Arc<Path2>>,
    off_graph: bool,
    /// Whether accident mode was on at each step of the last episode.
    pub modes: Vec<bool>,
}

/// The planner's circle cover of a box: `w/2` at the centre, `w/4` towards each corner.
fn circles(p: P2, h: f64, l: f64, w: f64) -> [(P2, f64); 5] {
    let (l, w) = (l.max(w), l.min(w));
    let (c, s) = (h.cos(), h.sin());
    let a = (l - w) / 2.0 + w / 4.0;
    let b = w / 4.0;
    let at = |u: f64, v: f64| ([p[0] + c * u - s * v, p[1] + s * u + c * v], w / 4.0);
    [at(a, b), at(-a, b), at(-a, -b), at(a, -b), (p, w / 2.0)]
}

/// Signed clearance between two boxes' circle covers (negative when they overlap).
pub fn disk_clearance(a: (P2, f64, f64, f64), b: (P2, f64, f64, f64)) -> f64 {
    let ca = circles(a.0, a.1, a.2, a.3);
    let cb = circles(b.0, b.1, b.2, b.3);
    let mut m = f64::INFINITY;
    for (p, rp) in &ca {
        for (q, rq) in &cb {
            m = m.min((p[0] - q[0]).hypot(p[1] - q[1]) - rp - rq);
        }
    }
    m
}

/// Speeds after each of `n` steps moving from `s0` towards `target` at `acc` (length `n + 1`,
/// starting with `s0`).
fn speed_profile(s0: f64, target: f64, acc: f64, n: usize) -> Vec<f64> {
    (0..=n)
        .map(|k| {
            let d = k as f64 * acc * PLAN_DT;
            if target > s0 { (s0 + d).min(target) } else { (s0 - d).max(target) }
        })
        .collect()
}

impl RulePlanner {
    pub fn new(cfg: RuleConfig) -> RulePlanner {
        RulePlanner {
            cfg,
            map: None,
            path: None,
            s: 0.0,
            lw: (4.5, 1.8),
            lane_paths: HashMap::new(),
            off_graph: false,
            modes: vec![],
        }
    }

    fn lane_path(&mut self, lane: usize) -> Arc<Path2> {
        if let Some(p) = self.lane_paths.get(&lane) {
            return p.clone();
        }
        let net = &self.map.as_ref().expect("reset before step").net;
        let seq = net.straightest_path(lane, 200.0);
        let p = Arc::new(Path2::new(resample(&net.path_polyline(&seq), self.cfg.spline_step)));
        self.lane_paths.insert(lane, p.clone());
        p
    }

    /// Predicted `(position, heading)` at look-ahead steps `0..=horizon` for every hypothesis
    /// of a vehicle.
    fn predict(&mut self, st: &State, accmax: f64) -> Vec<Vec<(P2, f64)>> {
        let h = self.cfg.horizon;
        let dists: Vec<Vec<f64>> = self
            .cfg
            .pred_speed_factors
            .iter()
            .map(|f| {
                let sp = speed_profile(st[3].max(0.0), st[3].max(0.0) * f, 0.5 * accmax, h);
                let mut acc = 0.0;
                sp.iter()
                    .enumerate()
                    .map(|(k, v)| {
                        if k > 0 {
                            acc += v * PLAN_DT;
                        }
                        acc
                    })
                    .collect()
            })
            .collect();
        let net = &self.map.as_ref().expect("reset").net;
        let matched: Vec<(usize, f64)> = net
            .match_lanes(
                Se2::new(st[0], st[1], st[2]),
                self.cfg.match_dist,
                self.cfg.match_angle_deg.to_radians(),
            )
            .into_iter()
            .take(self.cfg.max_pred_lanes)
            .map(|(l, pr)| (l, pr.s))
            .collect();
        let mut out = vec![];
        if matched.is_empty() {
            for d in &dists {
                out.push(
                    d.iter()
                        .map(|&d| ([st[0] + d * st[2].cos(), st[1] + d * st[2].sin()], st[2]))
                        .collect(),
                );
            }
            return out;
        }
        for (lane, s0) in matched {
            let p = self.lane_path(lane);
            for d in &dists {
                out.push(d.iter().map(|&d| p.pose(s0 + d)).collect());
            }
        }
        out
    }

    fn accident_mode(&self, obs: &Observation) -> bool {
        match &self.cfg.switch {
            ModeSwitch::Off => false,
            ModeSwitch::Oracle { from_time } => obs.time + 1e-9 >= *from_time,
            ModeSwitch::Learned { weights, bias, threshold } => {
                logistic(weights, *bias, &mode_features(obs, self.lw)) > *threshold
            }
        }
    }
}

impl Planner for RulePlanner {
    fn name(&self) -> String {
        "rule".into()
    }

    fn reset(&mut self, start: &EpisodeStart) -> Result<(), PlannerError> {
        if self.map.as_ref().is_none_or(|m| !Arc::ptr_eq(m, &start.map)) {
            self.lane_paths.clear();
        }
        self.map = Some(start.map.clone());
        self.lw = start.ego_lw;
        self.modes.clear();
        let e = *start.ego_past.last().expect("ego past");
        let net = &start.map.net;
        let m = net.match_lanes(
            Se2::new(e[0], e[1], e[2]),
            self.cfg.match_dist,
            self.cfg.match_angle_deg.to_radians(),
        );
        self.off_graph = m.is_empty();
        let pts = match m.first() {
            Some(&(lane, _)) => {
                let seq = net.straightest_path(lane, 250.0);
                resample(&net.path_polyline(&seq), self.cfg.spline_step)
            }
            // off the lane graph: keep straight along the current heading
            None => vec![[e[0], e[1]], [e[0] + 300.0 * e[2].cos(), e[1] + 300.0 * e[2].sin()]],
        };
        let half = (self.cfg.path_smoothing / self.cfg.spline_step).round() as usize;
        let p = Path2::with_speed_limits(smooth(&pts, half), self.cfg.max_lateral_accel);
        self.s = motionkit_data::roadnet::project(&p.pts, [e[0], e[1]]).s;
        self.path = Some(p);
        Ok(())
    }

    fn step(&mut self, obs: &Observation) -> Result<State, PlannerError> {
        let accident = self.accident_mode(obs);
        self.modes.push(accident);
        let params = if accident {
            self.cfg.accident.clone().unwrap_or(self.cfg.regular.clone())
        } else {
            self.cfg.regular.clone()
        };
        let h = self.cfg.horizon;
        let e = obs.ego;
        // predictions of every nearby vehicle (current state = last of its history)
        let mut preds: Vec<Prediction> = vec![];
        for a in &obs.agents {
            let cur = *a.history.last().expect("history has the current state");
            if (cur[0] - e[0]).hypot(cur[1] - e[1]) > self.cfg.interaction_dist {
                continue;
            }
            for p in self.predict(&cur, params.accmax) {
                preds.push(Prediction { poses: p, length: a.length, width: a.width });
            }
        }
        let path = self.path.as_ref().expect("reset before step");
        let v0 = e[3].max(0.0);
        let n = self.cfg.n_speeds;
        let (n1, n2) = (h / 2, h - h / 2);
        let acc = params.accmax;
        let lin = |lo: f64, hi: f64, k: usize| {
            if n == 1 { hi } else { lo + (hi - lo) * k as f64 / (n - 1) as f64 }
        };
        let envelope = path.braking_envelope(acc);
        let mut cands: Vec<Candidate> = vec![];
        for i in 0..n {
            let s1 = lin(
                (v0 - n1 as f64 * PLAN_DT * acc).max(0.0),
                params.smax.min(v0 + n1 as f64 * PLAN_DT * acc),
                i,
            );
            let p1 = speed_profile(v0, s1, acc, n1);
            let mid = *p1.last().unwrap();
            for j in 0..n {
                let s2 = lin(
                    (mid - n2 as f64 * PLAN_DT * acc).max(0.0),
                    params.smax.min(mid + n2 as f64 * PLAN_DT * acc),
                    j,
                );
                let p2 = speed_profile(mid, s2, acc, n2);
                let mut prof: Vec<f64> = p1.iter().chain(&p2[1..]).copied().collect();
                let mut dist = 0.0;
                let mut logsafe = 0.0;
                for t in 0..prof.len() {
                    if t > 0 {
                        // never faster than the curves ahead allow
                        let before = self.s + dist;
                        let cap =
                            path.lowest_between(&envelope, before, before + prof[t] * PLAN_DT);
                        prof[t] = prof[t].min(cap.max(prof[t - 1] - acc * PLAN_DT));
                        dist += prof[t] * PLAN_DT;
                    }
                    if preds.is_empty() {
                        continue;
                    }
                    let (ego_pos, ego_heading) = path.pose(self.s + dist);
                    let mut d = f64::INFINITY;
                    for pred in &preds {
                        let (po, ho) = pred.poses[t];
                        let (l, w) = (pred.length, pred.width);
                        if (po[0] - ego_pos[0]).hypot(po[1] - ego_pos[1])
                            - 0.5 * (l.max(w) + self.lw.0)
                            > d.min(30.0)
                        {
                            continue;
                        }
                        d = d.min(disk_clearance(
                            (ego_pos, ego_heading, self.lw.0, self.lw.1),
                            (po, ho, l, w),
                        ));
                    }
                    let p = if d < 0.0 {
                        1.0
                    } else {
                        1.0 + (-d * (params.wmin + t as f64 * params.wfac)).tanh()
                    };
                    logsafe += (1.0 - p).max(1e-300).ln();
                }
                cands.push(Candidate {
                    collision_probability: 1.0 - logsafe.exp(),
                    distance: dist,
                    first_speed: prof[1],
                });
            }
        }
        let safe: Vec<Candidate> =
            cands.iter().copied().filter(|c| c.collision_probability < params.pmax).collect();
        // ties keep the first candidate (deterministic)
        let pick = |v: &[Candidate], key: &dyn Fn(&Candidate) -> f64| {
            let mut best = v[0];
            for c in &v[1..] {
                if key(c) < key(&best) {
                    best = *c;
                }
            }
            best
        };
        let chosen = if safe.is_empty() {
            pick(&cands, &|c| c.collision_probability)
        } else if self.off_graph {
            pick(&safe, &|c| c.distance)
        } else {
            pick(&safe, &|c| -c.distance)
        };
        let v1 = chosen.first_speed;
        self.s += v1 * PLAN_DT;
        let (p, hd) = path.pose(self.s);
        Ok([p[0], p[1], hd, v1])
    }
}
