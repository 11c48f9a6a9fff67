//! Tuning the rule-based planner (Table 4.3): grid search over its hyperparameters on regular
//! and challenging scenarios, and the learned accident-mode switch.

use std::sync::Arc;

use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::collision::first_collision;
use crate::metrics::{forward_accel, relative_speed};
use crate::planner::mode::{ModeSwitch, mode_features};
use crate::planner::rule::{RuleConfig, RuleParams, RulePlanner};
use crate::planner::{
    EgoLimits, Episode, EpisodeStart, Observation, Planner, PlannerError, State, VehicleTrack,
};
use crate::scenario::Scenario;

/// A scenario the planner is rolled out in: the other vehicles' futures are fixed (recorded
/// for regular scenes, adversarial for generated ones).
#[derive(Clone)]
pub struct TuneCase {
    pub id: String,
    pub episode: Arc<Episode>,
    /// Seconds after the end of the past at which the generated collision happened.
    pub collision_time: Option<f64>,
}

impl TuneCase {
    pub fn from_scene(s: &TrafficScene, ds: &TrafficDataset) -> crate::Result<TuneCase> {
        let others = s
            .vehicles
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != s.ego)
            .map(|(_, v)| VehicleTrack {
                id: v.id.clone(),
                lw: (v.length, v.width),
                states: v.states.clone(),
            })
            .collect();
        Ok(TuneCase {
            id: s.id.clone(),
            episode: Arc::new(Episode {
                start: EpisodeStart::for_scene(s, ds.map(&s.map)?, &ds.dir.join("maps")),
                others,
                past: s.past,
            }),
            collision_time: None,
        })
    }

    /// A generated collision scenario (status `collision`), others on their adversarial futures.
    pub fn from_scenario(s: &Scenario, ds: &TrafficDataset) -> crate::Result<Option<TuneCase>> {
        let (Some(adv), Some(t)) = (&s.fut_adv, s.attack_t) else { return Ok(None) };
        let map = ds.map(&s.map)?;
        let others = (1..s.n)
            .map(|i| VehicleTrack {
                id: s.vehicle_ids[i].clone(),
                lw: (s.lw[i][0], s.lw[i][1]),
                states: s.past[i].iter().chain(&adv[i]).copied().collect(),
            })
            .collect();
        Ok(Some(TuneCase {
            id: s.id.clone(),
            episode: Arc::new(Episode {
                start: EpisodeStart {
                    map,
                    map_file: ds.dir.join("maps").join(format!("{}.json", s.map)),
                    map_name: s.map.clone(),
                    ego_id: s.vehicle_ids[0].clone(),
                    ego_lw: (s.lw[0][0], s.lw[0][1]),
                    ego_past: s.past[0].clone(),
                    dt: s.dt,
                    steps: adv[0].len(),
                    recorded_future: Some(s.fut_init[0].clone()),
                    limits: EgoLimits::default(),
                },
                others,
                past: s.past[0].len(),
            }),
            collision_time: Some((t + 1) as f64 * s.dt),
        }))
    }
}

/// Outcome of driving one tuning case.
#[derive(Clone, Copy, Debug, Default)]
pub struct Outcome {
    pub collided: bool,
    pub coll_vel: f64,
    pub accel: f64,
}

/// Roll the rule planner with `cfg` in a case.
pub fn drive_case(cfg: &RuleConfig, case: &TuneCase) -> Result<Outcome, PlannerError> {
    let mut p = RulePlanner::new(cfg.clone());
    let ep = &*case.episode;
    let traj = crate::planner::run(&mut p, ep)?;
    let lw = ep.start.ego_lw;
    let hit = ep
        .others
        .iter()
        .filter_map(|o| first_collision(&traj, lw, &o.states[ep.past..], o.lw).map(|t| (t, o)))
        .min_by_key(|x| x.0);
    let start = *ep.start.ego_past.last().unwrap();
    Ok(match hit {
        Some((t, o)) => Outcome {
            collided: true,
            coll_vel: relative_speed(traj[t], o.states[ep.past + t]),
            accel: forward_accel(start, &traj, ep.start.dt, Some(t)),
        },
        None => Outcome {
            collided: false,
            coll_vel: 0.0,
            accel: forward_accel(start, &traj, ep.start.dt, None),
        },
    })
}

/// Collision rate, mean collision velocity (over collisions) and mean forward accel.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Stats {
    pub n: usize,
    pub collision: f64,
    pub coll_vel: f64,
    pub accel: f64,
}

pub fn stats(outs: &[Outcome]) -> Stats {
    let n = outs.len().max(1) as f64;
    let c: Vec<&Outcome> = outs.iter().filter(|o| o.collided).collect();
    Stats {
        n: outs.len(),
        collision: c.len() as f64 / n,
        coll_vel: if c.is_empty() {
            0.0
        } else {
            c.iter().map(|o| o.coll_vel).sum::<f64>() / c.len() as f64
        },
        accel: outs.iter().map(|o| o.accel).sum::<f64>() / n,
    }
}

/// Roll a config through cases (in parallel). The oracle switch is set per case from its
/// collision time (accident mode 2 s before it); regular cases never switch.
pub fn evaluate(cfg: &RuleConfig, cases: &[TuneCase]) -> Vec<Outcome> {
    cases
        .par_iter()
        .map(|c| {
            let mut cc = cfg.clone();
            if let ModeSwitch::Oracle { .. } = cc.switch {
                cc.switch = ModeSwitch::Oracle {
                    from_time: c.collision_time.map(|t| t - 2.0).unwrap_or(f64::INFINITY),
                };
            }
            drive_case(&cc, c).unwrap_or(Outcome { collided: true, coll_vel: 0.0, accel: 0.0 })
        })
        .collect()
}

/// The hyperparameter grid (72 settings; the thesis swept 432).
pub fn grid() -> Vec<RuleParams> {
    let mut out = vec![];
    for pmax in [0.05, 0.1, 0.2] {
        for smax in [12.5, 15.0, 20.0] {
            for accmax in [3.0, 4.5] {
                for wmin in [0.3, 0.7] {
                    for wfac in [0.02, 0.05] {
                        out.push(RuleParams { smax, accmax, wmin, wfac, pmax });
                    }
                }
            }
        }
    }
    out
}

/// Grid search: the setting with the lowest collision rate over `cases` (ties: the first).
pub fn search(
    base: &RuleConfig,
    cases: &[TuneCase],
    progress: &mut dyn motionkit_core::progress::Progress,
) -> (RuleParams, f64) {
    let g = grid();
    progress.start("grid search", g.len() as u64);
    let mut best = (g[0].clone(), f64::INFINITY);
    for p in g {
        let cfg = RuleConfig {
            regular: p.clone(),
            accident: None,
            switch: ModeSwitch::Off,
            ..base.clone()
        };
        let s = stats(&evaluate(&cfg, cases));
        if s.collision < best.1 - 1e-12 {
            best = (p, s.collision);
        }
        progress.inc(1);
    }
    progress.finish();
    best
}

/// Records the mode features of every observation while driving a rule planner.
struct Recorder {
    inner: RulePlanner,
    lw: (f64, f64),
    feats: Vec<(f64, Vec<f64>)>,
}

impl Planner for Recorder {
    fn name(&self) -> String {
        "recorder".into()
    }
    fn reset(&mut self, s: &EpisodeStart) -> Result<(), PlannerError> {
        self.lw = s.ego_lw;
        self.inner.reset(s)
    }
    fn step(&mut self, obs: &Observation) -> Result<State, PlannerError> {
        self.feats.push((obs.time, mode_features(obs, self.lw)));
        self.inner.step(obs)
    }
}

/// Train the learned accident-mode switch: logistic regression on [`mode_features`] of
/// observations while the regular planner drives the tuning cases; positives are observations
/// of generated scenarios within 2 s before their collision.
pub fn train_switch(cfg: &RuleConfig, cases: &[TuneCase]) -> ModeSwitch {
    let data: Vec<(Vec<f64>, f64)> = cases
        .par_iter()
        .flat_map_iter(|c| {
            let mut r =
                Recorder { inner: RulePlanner::new(cfg.clone()), lw: (4.5, 1.8), feats: vec![] };
            let _ = crate::planner::run(&mut r, &c.episode);
            r.feats
                .into_iter()
                .map(|(t, f)| {
                    let y = match c.collision_time {
                        Some(tc) if t >= tc - 2.0 && t <= tc => 1.0,
                        _ => 0.0,
                    };
                    (f, y)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let d = data.first().map(|x| x.0.len()).unwrap_or(7);
    let pos = data.iter().filter(|x| x.1 > 0.5).count().max(1) as f64;
    let neg = (data.len() as f64 - pos).max(1.0);
    let (mut w, mut b) = (vec![0.0; d], 0.0);
    for _ in 0..2000 {
        let mut gw = vec![0.0; d];
        let mut gb = 0.0;
        for (x, y) in &data {
            let z: f64 = b + w.iter().zip(x).map(|(a, c)| a * c).sum::<f64>();
            let p = 1.0 / (1.0 + (-z).exp());
            // class-balanced
            let wt = if *y > 0.5 { 0.5 / pos } else { 0.5 / neg };
            for k in 0..d {
                gw[k] += wt * (p - y) * x[k];
            }
            gb += wt * (p - y);
        }
        for k in 0..d {
            w[k] -= 2.0 * (gw[k] + 1e-3 * w[k]);
        }
        b -= 2.0 * gb;
    }
    ModeSwitch::Learned { weights: w, bias: b, threshold: 0.5 }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row43 {
    pub improvement: String,
    pub reg: Stats,
    pub coll: Stats,
    pub config: RuleConfig,
}

/// Table 4.3: tune on the first half of the regular and challenging cases, report on the
/// second half.
pub fn table43(
    regular: &[TuneCase],
    challenging: &[TuneCase],
    progress: &mut dyn motionkit_core::progress::Progress,
) -> Vec<Row43> {
    let half = |v: &[TuneCase], k: usize| -> Vec<TuneCase> {
        v.iter().enumerate().filter(|(i, _)| i % 2 == k).map(|(_, c)| c.clone()).collect()
    };
    let (reg_t, reg_h) = (half(regular, 0), half(regular, 1));
    let (col_t, col_h) = (half(challenging, 0), half(challenging, 1));
    let base = RuleConfig::default();
    let eval_row = |name: &str, cfg: RuleConfig| Row43 {
        improvement: name.into(),
        reg: stats(&evaluate(&cfg, &reg_h)),
        coll: stats(&evaluate(&cfg, &col_h)),
        config: cfg,
    };
    let (p_reg, _) = search(&base, &reg_t, progress);
    let regular_cfg = RuleConfig { regular: p_reg.clone(), ..base.clone() };
    let both: Vec<TuneCase> = reg_t.iter().chain(&col_t).cloned().collect();
    let (p_both, _) = search(&base, &both, progress);
    let (p_acc, _) = search(&base, &col_t, progress);
    let switch = train_switch(&regular_cfg, &both);
    vec![
        eval_row("None (regular-tuned)", regular_cfg.clone()),
        eval_row("+ Challenging data", RuleConfig { regular: p_both, ..base.clone() }),
        eval_row(
            "+ Extra learned mode",
            RuleConfig { accident: Some(p_acc.clone()), switch, ..regular_cfg.clone() },
        ),
        eval_row(
            "+ Extra oracle mode",
            RuleConfig {
                accident: Some(p_acc),
                switch: ModeSwitch::Oracle { from_time: f64::INFINITY },
                ..regular_cfg
            },
        ),
    ]
}

/// Thesis Table 4.3: collision % reg/coll, coll vel reg/coll, accel reg/coll.
pub const THESIS_43: [(&str, [f64; 6]); 4] = [
    ("None (regular-tuned)", [4.6, 68.6, 4.59, 10.48, 1.96, 2.26]),
    ("+ Challenging data", [6.0, 51.4, 5.48, 13.88, 2.29, 2.50]),
    ("+ Extra learned mode", [4.6, 54.3, 4.60, 10.86, 2.02, 2.55]),
    ("+ Extra oracle mode", [4.6, 54.3, 4.59, 10.40, 1.96, 2.39]),
];

pub fn table43_md(rows: &[Row43]) -> String {
    let mut s = String::from(
        "| Improvement | Collision (%) Reg / Coll | Coll Vel (m/s) Reg / Coll | Accel (m/s^2) Reg / Coll |\n|---|---|---|---|\n",
    );
    for r in rows {
        let t = THESIS_43.iter().find(|t| t.0 == r.improvement).map(|t| t.1);
        let pair = |a: f64, b: f64, ta: Option<f64>, tb: Option<f64>, sc: f64| match (ta, tb) {
            (Some(x), Some(y)) => format!("{:.1} / {:.1} ({x:.1} / {y:.1})", a * sc, b * sc),
            _ => format!("{:.1} / {:.1}", a * sc, b * sc),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            r.improvement,
            pair(r.reg.collision, r.coll.collision, t.map(|t| t[0]), t.map(|t| t[1]), 100.0),
            pair(r.reg.coll_vel, r.coll.coll_vel, t.map(|t| t[2]), t.map(|t| t[3]), 1.0),
            pair(r.reg.accel, r.coll.accel, t.map(|t| t[4]), t.map(|t| t[5]), 1.0),
        ));
    }
    if let Some(r) = rows.first() {
        s.push_str(&format!("\nOurs first, thesis in brackets. Held-out halves: {} regular and {} challenging scenarios.\n", r.reg.n, r.coll.n));
    }
    s
}
