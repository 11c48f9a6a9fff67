//! `motionkit strive attack`: pick scenes, optimize them in batches, write one JSON and one
//! PNG per scenario, cluster the collisions and write an HTML page over all of them.
//!
//! Output directory:
//! ```text
//! OUT/scenarios/ID.json   one Scenario (fields documented on crate::scenario::Scenario)
//! OUT/img/ID.png          initial | adversarial | solution
//! OUT/summary.json        per scenario: status, attacker, collision time, solution, cluster, label
//! OUT/index.html          cluster histogram and all pictures
//! ```

use std::path::Path;

use motionkit_core::checkpoint::write_atomic;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::TrafficScene;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::attack::{Job, attack_batch};
use crate::cluster::{collision_feature, kmeans, label};
use crate::scenario::{Scenario, Status, scenario_path};

/// Which scenario generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Strive,
    Bicycle,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SummaryRow {
    pub id: String,
    pub status: Status,
    pub reason: Option<String>,
    pub attack_agt: Option<usize>,
    pub attack_t: Option<usize>,
    pub solution_found: Option<bool>,
    pub cluster: Option<usize>,
    pub label: Option<String>,
    pub seconds: f64,
    /// The planner left the road in the adversarial scenario.
    #[serde(default)]
    pub planner_offroad: Option<bool>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub planner: String,
    pub method: Method,
    pub data: String,
    pub split: String,
    pub seed: u64,
    pub batch: usize,
    pub seconds_total: f64,
    pub rows: Vec<SummaryRow>,
}

/// The scenes an attack run uses: a seeded shuffle of the split's scenes with at least two
/// vehicles, the first `n`.
pub fn pick_scenes(scenes: &[TrafficScene], n: usize, seed: u64) -> Vec<&TrafficScene> {
    let mut v: Vec<&TrafficScene> = scenes.iter().filter(|s| s.vehicles.len() >= 2).collect();
    let mut rng = Rng::derive(seed, 77);
    rng.shuffle(&mut v);
    v.truncate(n);
    v
}

impl Summary {
    /// The failed scenes grouped by cause (planner crashed, timed out, answered garbage, could
    /// not start), most frequent first.
    pub fn failure_causes(&self) -> Vec<(&'static str, usize)> {
        let mut counts: std::collections::BTreeMap<&'static str, usize> = Default::default();
        for r in self.rows.iter().filter(|r| r.status == Status::Failed) {
            let reason = r.reason.as_deref().unwrap_or("");
            let cause = if reason.contains("exited or closed its output") {
                "the planner crashed"
            } else if reason.contains("did not answer within") {
                "the planner timed out"
            } else if reason.contains("not a valid message") {
                "the planner answered something that is not a valid message"
            } else if reason.contains("could not be started") {
                "the planner could not be started"
            } else {
                "other"
            };
            *counts.entry(cause).or_default() += 1;
        }
        let mut v: Vec<_> = counts.into_iter().collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
        v
    }

    /// Scenes that passed the feasibility test (optimized or failed).
    pub fn attempted(&self) -> usize {
        self.rows.iter().filter(|r| r.status != Status::Filtered).count()
    }
}

/// Which scenes an attack run takes and how it optimizes them.
#[derive(Clone, Debug)]
pub struct Selection {
    /// Split the scenes come from.
    pub split: String,
    pub method: Method,
    /// Number of scenes (a seeded shuffle of the split).
    pub scenes: usize,
    /// Scenes optimized together.
    pub batch: usize,
    pub seed: u64,
    /// Stop with an error at the first scene whose planner failed.
    pub fail_fast: bool,
}

/// Generate scenarios for the selected scenes into `out` (which must not hold any).
pub fn generate(
    job: Job,
    selection: &Selection,
    out: &Path,
    progress: &mut dyn Progress,
) -> Result<Summary> {
    let Job { ds, spec, .. } = job;
    let Selection { split, method, scenes: n, batch, seed, fail_fast } = selection.clone();
    let split = split.as_str();
    spec.check()?;
    let has_scenarios =
        std::fs::read_dir(out.join("scenarios")).map(|mut d| d.next().is_some()).unwrap_or(false);
    if out.join("summary.json").exists() || has_scenarios {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds generated scenarios; choose another --out (nothing was overwritten)",
            out.display()
        )));
    }
    let all = ds.load_split(split)?;
    let scenes = pick_scenes(&all, n, seed);
    if scenes.is_empty() {
        return Err(crate::Error::Invalid(format!(
            "{}: no scene with at least two vehicles",
            ds.split_path(split).display()
        )));
    }
    let t0 = std::time::Instant::now();
    let mut done: Vec<Scenario> = vec![];
    // every per-scene draw comes from (seed, scene id), so batching changes no outcome
    for chunk in scenes.chunks(batch.max(1)) {
        let res = match method {
            Method::Strive => attack_batch(job, chunk, seed, progress)?.scenarios,
            Method::Bicycle => crate::baseline::bicycle_batch(job, chunk, seed, progress)?,
        };
        for s in res {
            let bytes = serde_json::to_vec_pretty(&s).expect("scenario serializes");
            write_atomic(&scenario_path(out, &s.id), &bytes)?;
            let map = ds.map(&s.map)?;
            crate::render::scenario_picture(&map.raster, &s)
                .save_png(&out.join("img").join(format!("{}.png", s.id)))?;
            done.push(s);
        }
        if let Some(s) = done.iter().find(|s| fail_fast && s.status == Status::Failed) {
            return Err(crate::Error::External(format!(
                "--fail-fast: scene {} failed: {} ({} scenarios written to {})",
                s.id,
                s.reason.as_deref().unwrap_or("no reason given"),
                done.len(),
                out.display()
            )));
        }
        progress.message(&format!("{} / {} scenarios", done.len(), scenes.len()));
    }
    // cluster the collisions
    let coll: Vec<usize> = (0..done.len()).filter(|&i| done[i].attack_t.is_some()).collect();
    let feats: Vec<[f64; 4]> = coll
        .iter()
        .map(|&i| {
            let s = &done[i];
            let (a, t) = (s.attack_agt.unwrap(), s.attack_t.unwrap());
            let adv = s.fut_adv.as_ref().expect("colliding scenarios have adversarial futures");
            collision_feature(adv[0][t], adv[a][t])
        })
        .collect();
    let (centres, assign) = kmeans(&feats, 10, seed);
    let mut rows: Vec<SummaryRow> = done
        .iter()
        .map(|s| SummaryRow {
            id: s.id.clone(),
            status: s.status,
            reason: s.reason.clone(),
            attack_agt: s.attack_agt,
            attack_t: s.attack_t,
            solution_found: s.solution_found,
            cluster: None,
            label: None,
            seconds: s.seconds,
            planner_offroad: s.planner_offroad,
        })
        .collect();
    for (k, &i) in coll.iter().enumerate() {
        rows[i].cluster = Some(assign[k]);
        rows[i].label = Some(label(&centres[assign[k]]).to_string());
    }
    let summary = Summary {
        planner: spec.name(),
        method,
        data: ds.dir.display().to_string(),
        split: split.into(),
        seed,
        batch,
        seconds_total: t0.elapsed().as_secs_f64(),
        rows,
    };
    write_atomic(
        &out.join("summary.json"),
        &serde_json::to_vec_pretty(&summary).expect("summary serializes"),
    )?;
    histogram(&summary, &centres).save_png(&out.join("clusters.png"))?;
    write_atomic(&out.join("index.html"), html(&summary, &centres).as_bytes())?;
    Ok(summary)
}

/// Bar chart of scenarios per cluster: solvable (green) and unsolvable (red), as Fig. 4.6.
pub fn histogram(s: &Summary, centres: &[[f64; 4]]) -> motionkit_viz::Canvas {
    use motionkit_geometry::Polygon;
    use motionkit_viz::{Canvas, Rgb, View};
    let (w, h) = (640usize, 300usize);
    let mut c = Canvas::new(View::new([0.0, 0.0], [w as f64, h as f64], w, h), Rgb(255, 255, 255));
    let counts: Vec<(usize, usize)> = (0..centres.len())
        .map(|k| {
            let m: Vec<&SummaryRow> = s.rows.iter().filter(|r| r.cluster == Some(k)).collect();
            (m.iter().filter(|r| r.solution_found == Some(true)).count(), m.len())
        })
        .collect();
    let max = counts.iter().map(|c| c.1).max().unwrap_or(1).max(1) as f64;
    let bw = (w as f64 - 40.0) / centres.len().max(1) as f64;
    let rect = |x0: f64, y0: f64, x1: f64, y1: f64| {
        Polygon::new(vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    };
    for (k, (solved, total)) in counts.iter().enumerate() {
        let x0 = 20.0 + k as f64 * bw + 4.0;
        let x1 = x0 + bw - 8.0;
        let base = 70.0;
        let hs = (h as f64 - 100.0) * *solved as f64 / max;
        let ht = (h as f64 - 100.0) * *total as f64 / max;
        c.fill_polygon(&rect(x0, base, x1, base + hs), Rgb(60, 170, 80), 1.0);
        c.fill_polygon(&rect(x0, base + hs, x1, base + ht), Rgb(210, 60, 60), 1.0);
        let px = c.view.px([x0, base]);
        let lab = label(&centres[k]);
        for (li, part) in lab.split([' ', ',']).filter(|p| !p.is_empty()).enumerate() {
            c.text(px[0] as i64, px[1] as i64 + 4 + 10 * li as i64, part, Rgb(0, 0, 0), 1);
        }
        let top = c.view.px([x0, base + ht]);
        c.text(top[0] as i64, top[1] as i64 - 10, &format!("{total}"), Rgb(0, 0, 0), 1);
    }
    c.text(
        8,
        6,
        &format!("collision clusters vs {} (green: solvable, red: not)", s.planner),
        Rgb(0, 0, 0),
        1,
    );
    c
}

fn html(s: &Summary, centres: &[[f64; 4]]) -> String {
    let mut page = motionkit_viz::html::Page::new(&format!(
        "STRIVE scenarios against the {} planner",
        s.planner
    ));
    let n = s.rows.len();
    let coll = s.rows.iter().filter(|r| r.status == Status::Collision).count();
    let filt = s.rows.iter().filter(|r| r.status == Status::Filtered).count();
    let failed = s.rows.iter().filter(|r| r.status == Status::Failed).count();
    let sol = s.rows.iter().filter(|r| r.solution_found == Some(true)).count();
    page.paragraph(&format!(
        "{n} scenes ({:?} method, seed {}): {filt} filtered out, {failed} failed, {coll} of {} optimized scenes made the planner collide, {sol} of those with a solution. {:.0} s in all.",
        s.method,
        s.seed,
        n - filt - failed,
        s.seconds_total
    ));
    page.heading(2, "Collision clusters (k-means, k = 10, labelled by geometry)");
    let mut rows = vec![];
    for (c, centre) in centres.iter().enumerate() {
        let members: Vec<&SummaryRow> = s.rows.iter().filter(|r| r.cluster == Some(c)).collect();
        let solved = members.iter().filter(|r| r.solution_found == Some(true)).count();
        let bar = "#".repeat(members.len());
        rows.push(vec![
            c.to_string(),
            label(centre).to_string(),
            members.len().to_string(),
            solved.to_string(),
            bar,
        ]);
    }
    page.table(
        &[
            "cluster".into(),
            "label".into(),
            "scenarios".into(),
            "solvable".into(),
            "histogram".into(),
        ],
        &rows,
    );
    page.image_grid(&[("clusters.png".to_string(), "scenarios per cluster".to_string())], 640);
    page.heading(2, "Scenarios");
    let imgs: Vec<(String, String)> = s
        .rows
        .iter()
        .filter(|r| r.status != Status::Filtered)
        .map(|r| {
            let cap = match (&r.label, r.solution_found) {
                (Some(l), Some(f)) => {
                    format!("{}: {l}, solution {}", r.id, if f { "found" } else { "not found" })
                }
                _ => format!(
                    "{}: {}{}",
                    r.id,
                    r.status,
                    r.reason.as_ref().map(|x| format!(" ({x})")).unwrap_or_default()
                ),
            };
            (format!("img/{}.png", r.id), cap)
        })
        .collect();
    page.image_grid(&imgs, 900);
    page.render()
}
