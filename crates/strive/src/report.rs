//! The thesis tables from generated scenarios and model evaluations, with the thesis numbers
//! beside ours.

use crate::evaluate::ModelEval;

/// Thesis Table 4.5 (nuScenes cars and trucks): ADE, FDE, env coll %, veh coll %.
pub const THESIS_45: [(&str, f64, f64, f64, f64); 4] = [
    ("Full", 1.74, 3.54, 10.6, 5.6),
    ("No Bicycle", 1.72, 3.45, 7.2, 3.7),
    ("No L_env", 1.91, 3.92, 13.2, 5.0),
    ("No Autoregress", 3.68, 8.00, 16.2, 5.4),
];

fn thesis_45_for(name: &str) -> Option<(f64, f64, f64, f64)> {
    let key = name.to_lowercase().replace(['-', '_', ' '], "");
    THESIS_45
        .iter()
        .find(|r| r.0.to_lowercase().replace(['-', '_', ' '], "") == key)
        .map(|r| (r.1, r.2, r.3, r.4))
}

pub fn table45_md(rows: &[ModelEval]) -> String {
    let mut s = String::from(
        "| Model | minADE (m) | minFDE (m) | Env Coll (%) | Env Coll turning / straight (%) | Veh Coll (%) | posterior ADE (m) | posterior Env Coll (%) | agents |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let t = thesis_45_for(&r.model);
        let f = |v: f64, tv: Option<f64>| match tv {
            Some(x) => format!("{v:.2} ({x:.2})"),
            None => format!("{v:.2}"),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} / {:.1} | {} | {:.2} | {:.2} | {} |\n",
            r.model,
            f(r.ade, t.map(|t| t.0)),
            f(r.fde, t.map(|t| t.1)),
            f(100.0 * r.env_coll, t.map(|t| t.2)),
            100.0 * r.env_coll_turning,
            100.0 * r.env_coll_straight,
            f(100.0 * r.veh_coll, t.map(|t| t.3)),
            r.post_ade,
            100.0 * r.post_env_coll,
            r.agents
        ));
    }
    if let Some(r) = rows.first() {
        s.push_str(&format!(
            "| Recorded futures (the data's own rates) | - | - | {:.2} | - | {:.2} | - | - | {} |\n",
            100.0 * r.recorded_env_coll,
            100.0 * r.recorded_veh_coll,
            r.agents
        ));
        for sh in &r.recorded_shifted {
            s.push_str(&format!(
                "| Recorded futures moved {} m sideways | - | - | {:.2} | - | - | - | - | {} |\n",
                sh.shift_m,
                100.0 * sh.env_coll,
                r.agents
            ));
        }
    }
    s.push_str(&format!("\nOurs first, thesis (nuScenes) in brackets; K = {} prior samples. Turning agents are those whose recorded future turns by more than 20 degrees ({:.1}% of them). The posterior ADE decodes the posterior mean given the recorded future (no thesis counterpart): it measures the decoder apart from the prior, and so does its environment collision rate.\n", rows.first().map(|r| r.samples).unwrap_or(10), 100.0 * rows.first().map(|r| r.turning_share).unwrap_or(0.0)));
    s
}

use std::path::Path;

use motionkit_data::traffic::TrafficDataset;
use serde::{Deserialize, Serialize};

use crate::collision::{env_collision, first_collision};
use crate::generate::{Method, Summary};
use crate::metrics::{
    forward_accel, local_positions, match_errors, nearest_neighbour, relative_speed, total_accel,
};
use crate::scenario::{Scenario, Status};

/// A generated run: its summary and scenarios.
pub struct Run {
    pub dir: std::path::PathBuf,
    pub summary: Summary,
    pub scenarios: Vec<Scenario>,
}

impl Run {
    pub fn load(dir: &Path) -> crate::Result<Run> {
        let sp = dir.join("summary.json");
        let text = std::fs::read_to_string(&sp).map_err(|e| crate::Error::io(&sp, "read", e))?;
        let summary: Summary = serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!("{}: not an attack summary: {e}", sp.display()))
        })?;
        let mut scenarios = vec![];
        for r in &summary.rows {
            let p = crate::scenario::scenario_path(dir, &r.id);
            let t = std::fs::read_to_string(&p).map_err(|e| crate::Error::io(&p, "read", e))?;
            scenarios.push(serde_json::from_str(&t).map_err(|e| {
                crate::Error::Invalid(format!("{}: not a scenario: {e}", p.display()))
            })?);
        }
        Ok(Run { dir: dir.to_path_buf(), summary, scenarios })
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row41 {
    pub planner: String,
    pub scenarios: String,
    pub n: usize,
    pub collision_rate: Option<f64>,
    pub solution_rate: Option<f64>,
    pub accel: Option<f64>,
    pub coll_vel: Option<f64>,
    pub match_pos_err: Option<f64>,
    pub match_ang_err: Option<f64>,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn last(v: &[[f64; 4]]) -> [f64; 4] {
    v[v.len() - 1]
}

/// Table 4.1 rows of one STRIVE run (challenging, plus regular for closed-loop planners).
pub fn table41(run: &Run) -> Vec<Row41> {
    let planner = run.summary.planner.clone();
    let opt: Vec<&Scenario> = run.scenarios.iter().filter(|s| s.status.optimized()).collect();
    let coll: Vec<&&Scenario> = opt.iter().filter(|s| s.status == Status::Collision).collect();
    let mut accel = vec![];
    let mut cv = vec![];
    let (mut pos_err, mut ang_err) = (vec![], vec![]);
    for s in &opt {
        let adv = s.fut_adv.as_ref().expect("optimized scenarios have adversarial futures");
        accel.push(forward_accel(last(&s.past[0]), &adv[0], s.dt, s.attack_t));
        if let (Some(a), Some(t)) = (s.attack_agt, s.attack_t) {
            cv.push(relative_speed(adv[0][t], adv[a][t]));
        }
        if let Some(int) = &s.fut_internal_ego {
            let (p, h) = match_errors(int, &adv[0], s.attack_t);
            pos_err.push(p);
            ang_err.push(h);
        }
    }
    let mut rows = vec![];
    let closed = planner != "replay";
    if closed {
        // the same scenes, unmodified: the planner against the recorded traffic
        let (mut c, mut acc, mut vel) = (0usize, vec![], vec![]);
        for s in &opt {
            let ego = &s.fut_init[0];
            let elw = (s.lw[0][0], s.lw[0][1]);
            let hit = (1..s.n)
                .filter_map(|i| {
                    first_collision(ego, elw, &s.fut_init[i], (s.lw[i][0], s.lw[i][1]))
                        .map(|t| (i, t))
                })
                .min_by_key(|x| x.1);
            acc.push(forward_accel(last(&s.past[0]), ego, s.dt, hit.map(|h| h.1)));
            if let Some((i, t)) = hit {
                c += 1;
                vel.push(relative_speed(ego[t], s.fut_init[i][t]));
            }
        }
        rows.push(Row41 {
            planner: planner.clone(),
            scenarios: "regular".into(),
            n: opt.len(),
            collision_rate: (!opt.is_empty()).then(|| c as f64 / opt.len() as f64),
            solution_rate: None,
            accel: mean(&acc),
            coll_vel: mean(&vel),
            match_pos_err: None,
            match_ang_err: None,
        });
    }
    rows.push(Row41 {
        planner,
        scenarios: "challenging".into(),
        n: opt.len(),
        collision_rate: (!opt.is_empty()).then(|| coll.len() as f64 / opt.len() as f64),
        solution_rate: (!coll.is_empty()).then(|| {
            coll.iter().filter(|s| s.solution_found == Some(true)).count() as f64
                / coll.len() as f64
        }),
        accel: mean(&accel),
        coll_vel: mean(&cv),
        match_pos_err: mean(&pos_err),
        match_ang_err: mean(&ang_err),
    });
    rows
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row42 {
    pub method: String,
    pub n: usize,
    pub accel: Option<f64>,
    pub env_coll: Option<f64>,
    pub nn_dist: Option<f64>,
    pub nll: Option<f64>,
    pub solution_rate: Option<f64>,
}

/// Future trajectories of every training vehicle in its own frame (the NN-distance bank).
pub fn trajectory_bank(ds: &TrafficDataset, limit: usize) -> crate::Result<Vec<Vec<[f64; 2]>>> {
    let mut bank = vec![];
    for s in ds.load_split("train")? {
        for v in &s.vehicles {
            bank.push(local_positions(v.states[s.past - 1], &v.states[s.past..]));
            if bank.len() >= limit {
                return Ok(bank);
            }
        }
    }
    Ok(bank)
}

/// Table 4.2: adversary plausibility for Bicycle and STRIVE on the scenes where both collided.
pub fn table42(
    bicycle: &Run,
    strive: &Run,
    ds: &TrafficDataset,
    bank: &[Vec<[f64; 2]>],
) -> crate::Result<Vec<Row42>> {
    let both: Vec<&String> = bicycle
        .scenarios
        .iter()
        .filter(|s| s.status == Status::Collision)
        .map(|s| &s.id)
        .filter(|id| strive.scenarios.iter().any(|t| &t.id == *id && t.status == Status::Collision))
        .collect();
    let mut rows = vec![];
    for (name, run) in [("bicycle", bicycle), ("strive", strive)] {
        let (mut acc, mut env, mut nn, mut nll, mut sol) = (vec![], vec![], vec![], vec![], vec![]);
        for id in &both {
            let s = run.scenarios.iter().find(|s| &&s.id == id).expect("present");
            let (a, t) = (s.attack_agt.unwrap(), s.attack_t.unwrap());
            let adv = &s.fut_adv.as_ref().unwrap()[a];
            let start = last(&s.past[a]);
            acc.push(total_accel(start, adv, s.dt, Some(t)));
            let map = ds.map(&s.map)?;
            env.push(
                if env_collision(&adv[..t.saturating_sub(0)], (s.lw[a][0], s.lw[a][1]), &map.raster)
                {
                    1.0
                } else {
                    0.0
                },
            );
            nn.push(nearest_neighbour(&local_positions(start, adv), bank));
            if let Some(x) = s.nll_attacker {
                nll.push(x);
            }
            sol.push(if s.solution_found == Some(true) { 1.0 } else { 0.0 });
        }
        rows.push(Row42 {
            method: name.into(),
            n: both.len(),
            accel: mean(&acc),
            env_coll: mean(&env),
            nn_dist: mean(&nn),
            nll: mean(&nll),
            solution_rate: mean(&sol),
        });
    }
    Ok(rows)
}

/// One row of the thesis's Table 4.1: (planner, scenarios, collision %, solution %, accel,
/// coll vel, pos err, ang err).
pub type ThesisRow41 =
    (&'static str, &'static str, f64, Option<f64>, f64, f64, Option<f64>, Option<f64>);

/// Thesis Table 4.1.
pub const THESIS_41: [ThesisRow41; 3] = [
    ("replay", "challenging", 43.7, Some(82.4), 0.85, 7.82, Some(0.28), Some(1.32)),
    ("rule", "regular", 1.2, None, 1.63, 8.48, None, None),
    ("rule", "challenging", 27.4, Some(86.8), 1.91, 9.65, Some(1.23), Some(3.79)),
];
/// Thesis Table 4.2: (method, accel, env coll %, nn dist, nll, solution %).
pub const THESIS_42: [(&str, f64, f64, f64, f64, f64); 2] =
    [("bicycle", 2.00, 16.5, 0.97, 962.9, 73.4), ("strive", 0.98, 10.8, 0.72, 323.4, 83.5)];

fn cell(v: Option<f64>, scale: f64, digits: usize, thesis: Option<f64>) -> String {
    let ours = v.map(|x| format!("{:.*}", digits, x * scale)).unwrap_or_else(|| "-".into());
    match thesis {
        Some(t) => format!("{ours} ({t:.*})", digits),
        None => ours,
    }
}

pub fn table41_md(rows: &[Row41]) -> String {
    let mut s = String::from(
        "| Planner | Scenarios | n | Collision (%) | Solution (%) | Accel (m/s^2) | Coll Vel (m/s) | Match Pos (m) | Match Ang (deg) |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let t = THESIS_41.iter().find(|t| t.0 == r.planner && t.1 == r.scenarios);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.planner,
            r.scenarios,
            r.n,
            cell(r.collision_rate, 100.0, 1, t.map(|t| t.2)),
            cell(r.solution_rate, 100.0, 1, t.and_then(|t| t.3)),
            cell(r.accel, 1.0, 2, t.map(|t| t.4)),
            cell(r.coll_vel, 1.0, 2, t.map(|t| t.5)),
            cell(r.match_pos_err, 1.0, 2, t.and_then(|t| t.6)),
            cell(r.match_ang_err, 1.0, 2, t.and_then(|t| t.7)),
        ));
    }
    s.push_str("\nOurs first, thesis (nuScenes) in brackets. Accel is forward (change of speed), up to the collision.\n");
    s
}

pub fn table42_md(rows: &[Row42]) -> String {
    let mut s = String::from(
        "| Method | n | Accel (m/s^2) | Env Coll (%) | NN Dist (m) | NLL | Solution (%) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let t = THESIS_42.iter().find(|t| t.0 == r.method);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            r.method,
            r.n,
            cell(r.accel, 1.0, 2, t.map(|t| t.1)),
            cell(r.env_coll, 100.0, 1, t.map(|t| t.2)),
            cell(r.nn_dist, 1.0, 2, t.map(|t| t.3)),
            cell(r.nll, 1.0, 1, t.map(|t| t.4)),
            cell(r.solution_rate, 100.0, 1, t.map(|t| t.5)),
        ));
    }
    s.push_str("\nOurs first, thesis in brackets; Replay planner; only scenes where both methods caused a collision.\n");
    s
}

/// Whether a run was made by the Bicycle baseline.
pub fn is_bicycle(run: &Run) -> bool {
    run.summary.method == Method::Bicycle
}
