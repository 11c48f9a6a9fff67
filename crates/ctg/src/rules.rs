//! Traffic rules: a rule file of STL formulas (`core::stl`) over the signals of vehicle
//! trajectories, and those signals computed differentiably from world-frame states.
//!
//! # Rule file (TOML)
//! ```toml
//! [[rule]]
//! name = "speed limit"              # optional (default: the formula)
//! formula = "always(speed <= 8)"
//! vehicles = "all"                  # "all" (default), "ego", or a list of vehicle ids
//! weight = 1.0                      # guidance weight (default 1)
//! goal = [120.0, 43.5]              # for dist(goal): a world point, or "logged" (default):
//!                                   # where each vehicle's logged future ends
//! ```
//! A line of plain text instead of TOML is also read as one rule per non-empty line.
//!
//! # Signals (per vehicle and future step, step 0 the first future state)
//! `speed` (m/s), `acc` (longitudinal m/s^2), `lat_acc` (speed x yaw rate), `yaw_rate`
//! (rad/s), `x`, `y` (world m), `dist(goal)` (m), `on_road` (signed distance of the box's
//! side to the edge of the drivable area, m, positive on the road), `no_collision` (clearance
//! to the nearest other vehicle's disk cover, m), `gap_ahead` (bumper-to-bumper distance to
//! the nearest vehicle ahead within 2 m of the heading line, m; 100 when none).

use std::path::Path;

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::collision::disk_clearance;
use motionkit_core::nn::bilinear_query;
use motionkit_core::stl::{self, Formula, Semantics, SignalRef, SignalSource};
use motionkit_data::roadnet::MapRaster;
use motionkit_data::traffic::TrafficScene;
use motionkit_geometry::P2;
use motionkit_geometry::raster::{Grid, distance_to};
use serde::Deserialize;

use crate::{Error, Result};

/// The signals a rule may read.
pub const SIGNALS: [&str; 10] = [
    "speed",
    "acc",
    "lat_acc",
    "yaw_rate",
    "x",
    "y",
    "dist",
    "on_road",
    "no_collision",
    "gap_ahead",
];
/// Value of distance-like signals where nothing is near.
pub const FAR: f64 = 100.0;
/// Half-width of the lane corridor in which `gap_ahead` looks for a leader (m).
const AHEAD_HALF_WIDTH: f64 = 2.0;

/// Who a rule constrains.
#[derive(Clone, Debug, PartialEq)]
pub enum Vehicles {
    All,
    /// The scene's ego vehicle.
    Ego,
    Ids(Vec<String>),
}

/// Where `dist(goal)` measures to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Goal {
    /// The end of each vehicle's logged future.
    Logged,
    Point(P2),
}

#[derive(Clone, Debug)]
pub struct Rule {
    pub name: String,
    /// The formula as written.
    pub text: String,
    pub formula: Formula,
    pub vehicles: Vehicles,
    pub weight: f64,
    pub goal: Goal,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RuleFile {
    rule: Vec<RuleEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RuleEntry {
    name: Option<String>,
    formula: String,
    #[serde(default)]
    vehicles: Option<toml::Value>,
    weight: Option<f64>,
    goal: Option<toml::Value>,
}

/// Parse one formula and check it against the signals and the horizon; `at` names where it
/// came from.
pub fn parse_formula(text: &str, at: &str, horizon: usize) -> Result<Formula> {
    let f = stl::parse(text).map_err(|e| Error::invalid(at, e.to_string()))?;
    for s in f.signals() {
        let known = SIGNALS.contains(&s.name.as_str());
        let argument_ok = match s.name.as_str() {
            "dist" => s.argument.as_deref() == Some("goal"),
            _ => s.argument.is_none(),
        };
        if !known || !argument_ok {
            return Err(Error::invalid(
                at,
                format!(
                    "unknown signal `{s}` in '{text}'; expected one of speed, acc, lat_acc, yaw_rate, x, y, dist(goal), on_road, no_collision, gap_ahead"
                ),
            ));
        }
    }
    f.check_horizon(horizon).map_err(|e| Error::invalid(at, e.to_string()))?;
    Ok(f)
}

/// Parse a rule file's text (TOML, or one formula per line); `file` names it in errors.
pub fn parse_rules(text: &str, file: &str, horizon: usize) -> Result<Vec<Rule>> {
    let looks_toml = text.lines().any(|l| l.trim_start().starts_with("[[rule]]"));
    if !looks_toml {
        let rules: Vec<Rule> = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
            .map(|(i, l)| {
                Ok(Rule {
                    name: l.trim().to_string(),
                    text: l.trim().to_string(),
                    formula: parse_formula(l.trim(), &format!("{file}:{}", i + 1), horizon)?,
                    vehicles: Vehicles::All,
                    weight: 1.0,
                    goal: Goal::Logged,
                })
            })
            .collect::<Result<_>>()?;
        if rules.is_empty() {
            return Err(Error::invalid(
                file,
                "no rules: expected [[rule]] tables or one formula per line",
            ));
        }
        return Ok(rules);
    }
    let parsed: RuleFile = toml::from_str(text)
        .map_err(|e| Error::invalid(file, format!("not a rule file: {}", e.message())))?;
    parsed
        .rule
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            let at = format!("{file}: rule[{i}]");
            let vehicles = match &r.vehicles {
                None => Vehicles::All,
                Some(toml::Value::String(s)) if s == "all" => Vehicles::All,
                Some(toml::Value::String(s)) if s == "ego" => Vehicles::Ego,
                Some(toml::Value::Array(a)) if a.iter().all(|v| v.is_str()) => {
                    Vehicles::Ids(a.iter().filter_map(|v| v.as_str().map(String::from)).collect())
                }
                Some(v) => {
                    return Err(Error::invalid(
                        format!("{at}.vehicles"),
                        format!("expected \"all\", \"ego\" or a list of vehicle ids, got {v}"),
                    ));
                }
            };
            let goal = match &r.goal {
                None => Goal::Logged,
                Some(toml::Value::String(s)) if s == "logged" => Goal::Logged,
                Some(toml::Value::Array(a))
                    if a.len() == 2
                        && a.iter().all(|v| {
                            v.as_float().or(v.as_integer().map(|i| i as f64)).is_some()
                        }) =>
                {
                    let c: Vec<f64> = a
                        .iter()
                        .map(|v| v.as_float().unwrap_or_else(|| v.as_integer().unwrap_or(0) as f64))
                        .collect();
                    Goal::Point([c[0], c[1]])
                }
                Some(v) => {
                    return Err(Error::invalid(
                        format!("{at}.goal"),
                        format!("expected [x, y] in world metres or \"logged\", got {v}"),
                    ));
                }
            };
            let weight = r.weight.unwrap_or(1.0);
            if !(weight >= 0.0 && weight.is_finite()) {
                return Err(Error::invalid(
                    format!("{at}.weight"),
                    format!("expected a non-negative number, got {weight}"),
                ));
            }
            Ok(Rule {
                name: r.name.unwrap_or_else(|| r.formula.clone()),
                formula: parse_formula(&r.formula, &format!("{at}.formula"), horizon)?,
                text: r.formula,
                vehicles,
                weight,
                goal,
            })
        })
        .collect()
}

/// Read a rule file.
pub fn load_rules(path: &Path, horizon: usize) -> Result<Vec<Rule>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::invalid(path.display(), format!("cannot read the rule file: {e}")))?;
    parse_rules(&text, &path.display().to_string(), horizon)
}

/// A scene's drivable area as a signed distance grid (m, positive on the road), for `on_road`.
#[derive(Clone, Debug)]
pub struct RoadDistance {
    pub grid: Grid,
    /// Row-major signed distances.
    pub values: Vec<f64>,
}

impl RoadDistance {
    /// The signed distance to the drivable edge over the box `lo..hi` (world m) at `res` m per
    /// pixel, sampled from `map`.
    pub fn new(map: &MapRaster, lo: P2, hi: P2, res: f64) -> RoadDistance {
        let grid = Grid::covering(lo, hi, 1.0 / res);
        let (w, h) = (grid.width, grid.height);
        let road: Vec<bool> = (0..h * w).map(|i| map.drivable(grid.center(i / w, i % w))).collect();
        let off: Vec<bool> = road.iter().map(|r| !r).collect();
        let to_off = distance_to(&off, w, h, res);
        let to_road = distance_to(&road, w, h, res);
        let values = (0..w * h).map(|i| if road[i] { to_off[i] } else { -to_road[i] }).collect();
        RoadDistance { grid, values }
    }

    /// Signed distances at world points `[R, T, 2]` -> `[R, T]` (bilinear, differentiable).
    pub fn query(&self, pos: Tensor<3>) -> Tensor<2> {
        let [r, t, _] = pos.dims();
        let dev = pos.device();
        let g = &self.grid;
        let sdf = tensor(
            self.values.iter().map(|&v| v as f32).collect(),
            [1, 1, g.height, g.width],
            &dev,
        );
        let top = g.origin[1] + g.height as f64 * g.res;
        let flat = pos.reshape([1, r * t, 2]);
        let u =
            (flat.clone().narrow(2, 0, 1) - g.origin[0]) * (2.0 / (g.res * g.width as f64)) - 1.0;
        let v = (flat.narrow(2, 1, 1).neg() + top) * (2.0 / (g.res * g.height as f64)) - 1.0;
        bilinear_query(sdf, Tensor::cat(vec![u, v], 2)).reshape([r, t])
    }
}

/// What the signals of a batch of scene samples are computed from: `S` samples of the same
/// `A` vehicles.
pub struct SceneContext {
    /// `[A, 2]` length and width.
    pub lw: Vec<[f64; 2]>,
    /// Current `(x, y, h, s)` of each vehicle (for the first step's differences).
    pub current: Vec<[f64; 4]>,
    pub road: Option<RoadDistance>,
    pub dt: f64,
}

/// Signals of world states `[S, A, T, 4]` `(x, y, h, s)`, each `[S * A, T]` (row `s * A + a`).
pub struct TrajectorySignals<'a> {
    pub states: Tensor<4>,
    pub scene: &'a SceneContext,
    /// Goal of each vehicle for `dist(goal)`.
    pub goals: Option<&'a [P2]>,
}

impl TrajectorySignals<'_> {
    fn dims(&self) -> [usize; 3] {
        let [s, a, t, _] = self.states.dims();
        [s, a, t]
    }

    fn channel(&self, c: usize) -> Tensor<2> {
        let [s, a, t] = self.dims();
        self.states.clone().narrow(3, c, 1).reshape([s * a, t])
    }

    /// Per-row constants of channel `c` of the current states, `[S * A, 1]`.
    fn current(&self, c: usize, dev: &Device) -> Tensor<2> {
        let [s, a, _] = self.dims();
        let v: Vec<f32> = (0..s * a).map(|r| self.scene.current[r % a][c] as f32).collect();
        tensor(v, [s * a, 1], dev)
    }

    /// Backward differences per step of channel `c` (the first against the current state).
    fn rate(&self, c: usize) -> Tensor<2> {
        let x = self.channel(c);
        let [_, t] = x.dims();
        let prev =
            Tensor::cat(vec![self.current(c, &x.device()), x.clone().narrow(1, 0, t - 1)], 1);
        (x - prev) / self.scene.dt
    }

    fn gap_ahead(&self) -> Tensor<2> {
        let [s, a, t] = self.dims();
        let dev = self.states.device();
        let x = self.states.clone().narrow(3, 0, 1); // [S, A, T, 1]
        let y = self.states.clone().narrow(3, 1, 1);
        let h = self.states.clone().narrow(3, 2, 1);
        let (c, sn) = (h.clone().cos(), h.sin());
        // others relative to each vehicle i: [S, T, A_i, A_j]
        let col = |v: Tensor<4>| v.swap_dims(1, 2).reshape([s, t, a, 1]);
        let row = |v: Tensor<4>| v.swap_dims(1, 2).reshape([s, t, 1, a]);
        let dx = row(x.clone()) - col(x);
        let dy = row(y.clone()) - col(y);
        let lon = dx.clone() * col(c.clone()) + dy.clone() * col(sn.clone());
        let lat = dy * col(c) - dx * col(sn);
        let len: Vec<f32> = self.scene.lw.iter().map(|l| l[0] as f32).collect();
        let li = tensor(len.clone(), [1, 1, a, 1], &dev);
        let lj = tensor(len, [1, 1, 1, a], &dev);
        let gap = lon.clone() - (li + lj) * 0.5;
        let eye = Tensor::<2>::eye(a, &dev).reshape([1, 1, a, a]);
        let ahead = lon.greater_elem(0.0).float()
            * lat.abs().lower_elem(AHEAD_HALF_WIDTH).float()
            * (-eye + 1.0);
        let ahead = ahead.detach();
        let gap = gap * ahead.clone() + (-ahead + 1.0) * FAR;
        gap.min_dim(3).reshape([s, t, a]).swap_dims(1, 2).reshape([s * a, t]).clamp_max(FAR)
    }

    fn no_collision(&self) -> Tensor<2> {
        let [s, a, t] = self.dims();
        let dev = self.states.device();
        let pos = self.states.clone().narrow(3, 0, 2);
        let h = self.states.clone().narrow(3, 2, 1);
        let dir = Tensor::cat(vec![h.clone().cos(), h.sin()], 3);
        let lw: Vec<f32> = (0..s)
            .flat_map(|_| self.scene.lw.iter().flat_map(|l| [l[0] as f32, l[1] as f32]))
            .collect();
        let valid = Tensor::<2>::ones([s, a], &dev);
        disk_clearance(pos, dir, tensor(lw, [s, a, 2], &dev), valid, FAR).reshape([s * a, t])
    }
}

impl SignalSource for TrajectorySignals<'_> {
    fn signal(&self, signal: &SignalRef) -> motionkit_base::Result<Tensor<2>> {
        let [s, a, t] = self.dims();
        let dev = self.states.device();
        Ok(match signal.name.as_str() {
            "x" => self.channel(0),
            "y" => self.channel(1),
            "speed" => self.channel(3),
            "acc" => self.rate(3),
            "yaw_rate" => self.rate(2),
            "lat_acc" => self.rate(2) * self.channel(3),
            "dist" => {
                let goals = self.goals.ok_or_else(|| {
                    Error::invalid("rule signal dist(goal)", "no goal is known for this scene")
                })?;
                let gx: Vec<f32> = (0..s * a).map(|r| goals[r % a][0] as f32).collect();
                let gy: Vec<f32> = (0..s * a).map(|r| goals[r % a][1] as f32).collect();
                let dx = self.channel(0) - tensor(gx, [s * a, 1], &dev);
                let dy = self.channel(1) - tensor(gy, [s * a, 1], &dev);
                (dx.powi_scalar(2) + dy.powi_scalar(2) + 1e-6).sqrt()
            }
            "on_road" => match &self.scene.road {
                Some(road) => {
                    let half: Vec<f32> =
                        (0..s * a).map(|r| (self.scene.lw[r % a][1] / 2.0) as f32).collect();
                    let pos = self.states.clone().narrow(3, 0, 2).reshape([s * a, t, 2]);
                    road.query(pos) - tensor(half, [s * a, 1], &dev)
                }
                None => return Err(Error::invalid("rule signal on_road", "the scene has no map")),
            },
            "no_collision" => self.no_collision(),
            "gap_ahead" => self.gap_ahead(),
            _ => {
                return Err(Error::invalid(
                    format!("rule signal `{signal}`"),
                    format!("unknown; expected one of {}", SIGNALS.join(", ")),
                ));
            }
        })
    }
}

/// Rules resolved on one scene: who each applies to and its goals, the scene's signal context.
pub struct SceneRules {
    pub rules: Vec<Rule>,
    /// `[rule][vehicle]`: whether the rule constrains the vehicle.
    pub applies: Vec<Vec<bool>>,
    /// `[rule]`: the goal of each vehicle, when the rule reads `dist(goal)`.
    pub goals: Vec<Option<Vec<P2>>>,
    pub context: SceneContext,
}

/// Margin (m) around the scene's vehicles covered by the `on_road` distance grid.
const ROAD_MARGIN: f64 = 40.0;
/// Resolution of the `on_road` distance grid (m per pixel).
const ROAD_RES: f64 = 0.5;

impl SceneRules {
    /// Resolve `rules` on `scene` planned from frame `frame` (its current frame); `map` gives
    /// `on_road`. Errors name the rule whose vehicles or goal cannot be resolved.
    pub fn new(
        scene: &TrafficScene,
        map: Option<&MapRaster>,
        rules: &[Rule],
        frame: usize,
    ) -> Result<SceneRules> {
        let vehicles = &scene.vehicles;
        let mut applies = Vec::new();
        let mut goals = Vec::new();
        for r in rules {
            let at = format!("rule '{}' on scene `{}`", r.name, scene.id);
            applies.push(match &r.vehicles {
                Vehicles::All => vec![true; vehicles.len()],
                Vehicles::Ego => (0..vehicles.len()).map(|i| i == scene.ego).collect(),
                Vehicles::Ids(ids) => {
                    if let Some(bad) = ids.iter().find(|id| !vehicles.iter().any(|v| &v.id == *id))
                    {
                        return Err(Error::invalid(
                            &at,
                            format!("no vehicle with id `{bad}` in the scene"),
                        ));
                    }
                    vehicles.iter().map(|v| ids.contains(&v.id)).collect()
                }
            });
            let reads_goal = r.formula.signals().iter().any(|s| s.name == "dist");
            goals.push(reads_goal.then(|| {
                match r.goal {
                    Goal::Point(p) => vec![p; vehicles.len()],
                    Goal::Logged => vehicles
                        .iter()
                        .map(|v| {
                            let last = v.states[v.states.len() - 1];
                            [last[0], last[1]]
                        })
                        .collect(),
                }
            }));
            if reads_goal && matches!(r.goal, Goal::Logged) && scene.frames() <= frame + 1 {
                return Err(Error::invalid(
                    &at,
                    "goal = \"logged\" needs the scene's logged future; give goal = [x, y]",
                ));
            }
        }
        let road = map.map(|m| {
            let pts = vehicles.iter().flat_map(|v| v.states.iter());
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            for s in pts {
                lo = [lo[0].min(s[0]), lo[1].min(s[1])];
                hi = [hi[0].max(s[0]), hi[1].max(s[1])];
            }
            RoadDistance::new(
                m,
                [lo[0] - ROAD_MARGIN, lo[1] - ROAD_MARGIN],
                [hi[0] + ROAD_MARGIN, hi[1] + ROAD_MARGIN],
                ROAD_RES,
            )
        });
        let context = SceneContext {
            lw: vehicles.iter().map(|v| [v.length, v.width]).collect(),
            current: vehicles.iter().map(|v| v.states[frame]).collect(),
            road,
            dt: scene.dt,
        };
        Ok(SceneRules { rules: rules.to_vec(), applies, goals, context })
    }

    fn signals<'a>(&'a self, states: &Tensor<4>, rule: usize) -> TrajectorySignals<'a> {
        TrajectorySignals {
            states: states.clone(),
            scene: &self.context,
            goals: self.goals[rule].as_deref(),
        }
    }

    /// Robustness `[S * A]` (row `s * A + a`) of every rule on world states `[S, A, T, 4]`.
    pub fn robustness(&self, states: &Tensor<4>, semantics: Semantics) -> Result<Vec<Tensor<1>>> {
        (0..self.rules.len())
            .map(|r| {
                stl::robustness_at_start(
                    &self.rules[r].formula,
                    &self.signals(states, r),
                    semantics,
                )
            })
            .collect()
    }

    /// The weighted rule loss `[S]` of each scene sample: `sum_rules w sum_vehicles
    /// relu(-robustness)` over the vehicles each rule applies to, times `scale`.
    pub fn loss(&self, states: &Tensor<4>, semantics: Semantics, scale: f64) -> Result<Tensor<1>> {
        let [s, a, _, _] = states.dims();
        let dev = states.device();
        let mut total = Tensor::<1>::zeros([s * a], &dev);
        for (r, rho) in self.robustness(states, semantics)?.into_iter().enumerate() {
            let mask = row_mask(&self.applies[r], s, &dev);
            total = total + rho.neg().clamp_min(0.0) * mask * (self.rules[r].weight * scale);
        }
        Ok(total.reshape([s, a]).sum_dim(1).reshape([s]))
    }

    /// Exact robustness `[rule][s * A + a]` on the host.
    pub fn exact(&self, states: &Tensor<4>) -> Result<Vec<Vec<f64>>> {
        Ok(self
            .robustness(states, Semantics::Exact)?
            .into_iter()
            .map(motionkit_core::backend::to_vec_f64)
            .collect())
    }
}

/// The rows (`s * A + a`) a rule applies to, as a `[S * A]` 0/1 mask over vehicle indices
/// `applies[a]`.
pub fn row_mask(applies: &[bool], samples: usize, device: &Device) -> Tensor<1> {
    let a = applies.len();
    tensor((0..samples * a).map(|r| applies[r % a] as u8 as f32).collect(), [samples * a], device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_core::backend::{cpu, to_vec};

    /// Two cars on the x axis heading +x: the follower at x = 0, 10 m/s; the leader at x = 20,
    /// 5 m/s; both 4 m long and 2 m wide; a road 10 m wide along the axis.
    fn two_cars() -> (SceneContext, Tensor<4>) {
        let dev = cpu();
        let mut v = Vec::new();
        for (x0, speed) in [(0.0f32, 10.0f32), (20.0, 5.0)] {
            for t in 1..=3 {
                v.extend([x0 + speed * 0.5 * t as f32, 0.0, 0.0, speed]);
            }
        }
        let grid = Grid::covering([-50.0, -50.0], [100.0, 50.0], 2.0);
        let (w, h) = (grid.width, grid.height);
        let data = (0..w * h)
            .map(|i| {
                let p = grid.center(i / w, i % w);
                (p[1].abs() < 5.0) as u8 * motionkit_data::roadnet::DRIVABLE
            })
            .collect();
        let map = MapRaster { grid, data };
        let context = SceneContext {
            lw: vec![[4.0, 2.0], [4.0, 2.0]],
            current: vec![[0.0, 0.0, 0.0, 8.0], [20.0, 0.0, 0.0, 5.0]],
            road: Some(RoadDistance::new(&map, [-20.0, -20.0], [60.0, 20.0], 0.25)),
            dt: 0.5,
        };
        (context, tensor(v, [1, 2, 3, 4], &dev))
    }

    fn signal(name: &str, argument: Option<&str>, goals: Option<&[P2]>) -> Vec<f32> {
        let (ctx, states) = two_cars();
        let s = TrajectorySignals { states, scene: &ctx, goals };
        let r = SignalRef { name: name.into(), argument: argument.map(String::from) };
        to_vec(s.signal(&r).unwrap())
    }

    #[test]
    fn signals_match_hand_computed_values() {
        assert_eq!(signal("speed", None, None), vec![10.0, 10.0, 10.0, 5.0, 5.0, 5.0]);
        // the follower went from 8 m/s (current) to 10 in its first 0.5 s step
        assert_eq!(signal("acc", None, None), vec![4.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // the leader is 20 + 2.5 t - 5 t ahead, bumper to bumper minus 4 m; nobody leads it
        let gap = signal("gap_ahead", None, None);
        for (t, g) in gap[..3].iter().enumerate() {
            let want = 20.0 - 2.5 * (t + 1) as f32 - 4.0;
            assert!((g - want).abs() < 1e-4, "{gap:?}");
        }
        assert!(gap[3..].iter().all(|g| *g == FAR as f32), "{gap:?}");
        // disk covers: centres 1 m from the box ends, radius 1 -> clearance = gap
        let clearance = signal("no_collision", None, None);
        for (t, c) in clearance[..3].iter().enumerate() {
            let want = 20.0 - 2.5 * (t + 1) as f32 - 4.0;
            assert!((c - want).abs() < 1e-3, "{clearance:?}");
        }
        let goal = [[5.0, 0.0], [25.0, 3.0]];
        let d = signal("dist", Some("goal"), Some(&goal));
        assert!((d[0] - 0.0).abs() < 1e-2 && (d[4] - 3.0).abs() < 1e-2, "{d:?}");
        // the road edge is 5 m from the axis, the box side 1 m from it
        let on = signal("on_road", None, None);
        assert!(on.iter().all(|v| (v - 4.0).abs() < 0.3), "{on:?}");
    }

    #[test]
    fn rules_apply_to_their_vehicles_and_the_loss_counts_violations() {
        let (ctx, states) = two_cars();
        let rules = parse_rules(
            "[[rule]]\nformula = \"always(speed <= 6)\"\nvehicles = [\"b\"]\n[[rule]]\nformula = \"always(speed <= 6)\"\nvehicles = \"ego\"\nweight = 2\n",
            "r.toml",
            3,
        )
        .unwrap();
        let scene_rules = SceneRules {
            applies: vec![vec![false, true], vec![true, false]],
            goals: vec![None, None],
            rules,
            context: ctx,
        };
        // vehicle b (5 m/s) satisfies its rule by 1; the ego (10 m/s) violates its by 4
        let exact = scene_rules.exact(&states).unwrap();
        assert!((exact[0][1] - 1.0).abs() < 1e-5 && (exact[1][0] + 4.0).abs() < 1e-5);
        let loss = to_vec(scene_rules.loss(&states, Semantics::Exact, 1.0).unwrap());
        assert!((loss[0] - 8.0).abs() < 1e-4, "{loss:?}");
    }
}
