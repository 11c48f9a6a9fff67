//! `motionkit strive attack`: pick scenes, optimize them in batches, write one JSON and one
//! PNG per scenario, cluster the collisions and write an HTML page over all of them.
//!
//! Output directory:
//! ```text
//! OUT/scenarios/ID.json   one Scenario (fields documented on crate::scenario::Scenario)
//! OUT/img/ID.png          initial | adversarial | solution
//! OUT/summary.json        the run's settings, the planned scene ids and, per finished
//!                         scenario: status, attacker, collision time, solution, cluster, label
//! OUT/clusters.png        scenarios per collision cluster
//! OUT/index.html          cluster histogram and every scene's picture
//! ```
//!
//! The summary, the histogram and the page are rewritten (atomically) after every batch, so a
//! run that is killed part-way leaves a consistent partial run (`complete: false`), which
//! `strive report` reads and `--resume` finishes. Every per-scene draw comes from the seed and
//! the scene id, so a resumed run writes the same files as an uninterrupted one (apart from
//! the seconds it took).

use std::path::Path;

use motionkit_base::Shard;
use motionkit_core::checkpoint::write_atomic;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::TrafficScene;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::attack::{Job, attack_batch};
use crate::cluster::{collision_feature, kmeans, label};
use crate::scenario::{Scenario, Status, scenario_path};

pub use crate::index_page::{histogram, html};

/// Which scenario generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Strive,
    Bicycle,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// Iterations, learning rates and weights of the optimization (absent in older runs).
    #[serde(default)]
    pub attack: Option<crate::attack::AttackConfig>,
    /// Seconds of optimization, summed over every session of a resumed run.
    pub seconds_total: f64,
    /// Ids of every scene the run was asked for, in order (empty in runs written before runs
    /// could be resumed).
    #[serde(default)]
    pub planned: Vec<String>,
    /// Which shard of a `--shard I/N` run this is (absent for a whole run); `planned` then
    /// holds the shard's scenes only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    /// Whether every planned scene is finished (older runs were always complete).
    #[serde(default = "complete_by_default")]
    pub complete: bool,
    /// The finished scenes, in the planned order.
    pub rows: Vec<SummaryRow>,
}

fn complete_by_default() -> bool {
    true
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
            } else if reason.contains("no vehicle can reach") {
                "the planner answered an impossible ego state"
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

    /// Scenes the run was asked for (finished or not).
    pub fn planned_count(&self) -> usize {
        self.planned.len().max(self.rows.len())
    }

    /// `K of N scenes` for a partial run, `None` for a complete one.
    pub fn partial_note(&self) -> Option<String> {
        (!self.complete).then(|| {
            format!(
                "partial run: {} of {} scenes finished (finish it with `strive attack --resume`)",
                self.rows.len(),
                self.planned_count()
            )
        })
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
    /// Continue the partial run in the output directory: its finished scenes are kept and
    /// skipped. The settings must be those it was started with.
    pub resume: bool,
    /// Only this shard of the selected scenes' batches (`Shard::WHOLE` for all): batch `k`
    /// (of `batch` scenes, in the seeded order) belongs to shard `k % N`.
    pub shard: Shard,
}

/// A run's settings and finished scenarios as it goes.
struct RunRecord {
    header: Summary,
    /// Finished scenarios, in the planned order.
    done: Vec<Scenario>,
    /// Seconds of earlier sessions (resumed runs).
    earlier_seconds: f64,
    /// Position of each planned scene id.
    rank: std::collections::HashMap<String, usize>,
}

impl RunRecord {
    fn new(header: Summary, done: Vec<Scenario>, earlier_seconds: f64) -> RunRecord {
        let rank = header.planned.iter().enumerate().map(|(i, id)| (id.clone(), i)).collect();
        RunRecord { header, done, earlier_seconds, rank }
    }

    /// A fresh run into `out`, which must not hold one.
    fn fresh(header: Summary, out: &Path) -> Result<RunRecord> {
        let has_scenarios = std::fs::read_dir(out.join("scenarios"))
            .map(|mut d| d.next().is_some())
            .unwrap_or(false);
        if out.join("summary.json").exists() || has_scenarios {
            return Err(crate::Error::Invalid(format!(
                "{}: already holds generated scenarios; choose another --out, or add --resume to \
                 finish an interrupted run (nothing was overwritten)",
                out.display()
            )));
        }
        Ok(RunRecord::new(header, vec![], 0.0))
    }

    /// The partial run in `out`, which must have been started with the settings of `header`.
    fn resumed(header: Summary, out: &Path) -> Result<RunRecord> {
        let path = out.join("summary.json");
        if !path.exists() {
            return Err(crate::Error::Invalid(format!(
                "{}: nothing to resume (no summary.json); run without --resume to start",
                out.display()
            )));
        }
        let old = crate::report::Run::load(out)?;
        let s = &old.summary;
        let method = |m: Method| format!("{m:?}");
        let shard = |x: Option<Shard>| x.unwrap_or_default().to_string();
        let fields = [
            ("planner", s.planner.clone(), header.planner.clone()),
            ("method", method(s.method), method(header.method)),
            ("data", s.data.clone(), header.data.clone()),
            ("split", s.split.clone(), header.split.clone()),
            ("seed", s.seed.to_string(), header.seed.to_string()),
            ("batch", s.batch.to_string(), header.batch.to_string()),
            ("shard", shard(s.shard), shard(header.shard)),
            ("attack", json(&s.attack).to_string(), json(&header.attack).to_string()),
        ];
        let changed = fields.into_iter().find(|(_, was, now)| was != now).or_else(|| {
            (s.planned != header.planned).then(|| {
                ("scenes", s.planned_count().to_string(), header.planned.len().to_string())
            })
        });
        if let Some((field, was, now)) = changed {
            return Err(crate::Error::Invalid(format!(
                "{}: field `{field}` is `{was}` but this run asks for `{now}`; --resume \
                 continues a run with the settings it was started with",
                path.display()
            )));
        }
        let earlier_seconds = s.seconds_total;
        Ok(RunRecord::new(header, old.scenarios, earlier_seconds))
    }

    /// Where scene `id` is, or would go, in `done` (kept in the planned order).
    fn position(&self, id: &str) -> usize {
        let rank = |id: &str| self.rank.get(id).copied().unwrap_or(usize::MAX);
        self.done.partition_point(|d| rank(&d.id) < rank(id))
    }

    fn has(&self, id: &str) -> bool {
        self.done.get(self.position(id)).is_some_and(|d| d.id == id)
    }

    /// Add a finished scenario where the planned order puts it.
    fn add(&mut self, s: Scenario) {
        let at = self.position(&s.id);
        self.done.insert(at, s);
    }

    /// The summary of what is finished, with the collisions clustered, and the cluster centres.
    fn summarize(&self, session_seconds: f64) -> (Summary, Vec<[f64; 4]>) {
        let done = &self.done;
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
        let (centres, assign) = kmeans(&feats, 10, self.header.seed);
        let mut rows: Vec<SummaryRow> = done.iter().map(summary_row).collect();
        for (k, &i) in coll.iter().enumerate() {
            rows[i].cluster = Some(assign[k]);
            rows[i].label = Some(label(&centres[assign[k]]).to_string());
        }
        let summary = Summary {
            seconds_total: self.earlier_seconds + session_seconds,
            complete: rows.len() == self.header.planned.len(),
            rows,
            ..self.header.clone()
        };
        (summary, centres)
    }

    /// Write the summary, the histogram and the page of what is finished (atomically).
    fn write(&self, out: &Path, session_seconds: f64) -> Result<Summary> {
        let (summary, centres) = self.summarize(session_seconds);
        std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, "create directory", e))?;
        histogram(&summary, &centres).save_png(&out.join("clusters.png"))?;
        write_atomic(out.join("index.html").as_path(), html(&summary, &centres).as_bytes())?;
        // the summary last: it marks what the directory holds
        write_atomic(
            &out.join("summary.json"),
            &serde_json::to_vec_pretty(&summary).expect("summary serializes"),
        )?;
        Ok(summary)
    }
}

fn json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("settings serialize")
}

fn summary_row(s: &Scenario) -> SummaryRow {
    SummaryRow {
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
    }
}

/// Generate scenarios for the selected scenes into `out`: a new run (the directory must not
/// hold one) or, with `selection.resume`, the rest of the partial run there.
pub fn generate(
    job: Job,
    selection: &Selection,
    out: &Path,
    progress: &mut dyn Progress,
) -> Result<Summary> {
    let Job { ds, spec, .. } = job;
    let Selection { split, method, scenes: n, batch, seed, fail_fast, resume, shard } =
        selection.clone();
    spec.check()?;
    let all = ds.load_split(&split)?;
    let picked = pick_scenes(&all, n, seed);
    if picked.is_empty() {
        return Err(crate::Error::Invalid(format!(
            "{}: no scene with at least two vehicles",
            ds.split_path(&split).display()
        )));
    }
    let header = Summary {
        planner: spec.name(),
        method,
        data: motionkit_base::assets::shown(&ds.dir),
        split,
        seed,
        batch,
        attack: Some(job.attack_cfg.clone()),
        seconds_total: 0.0,
        planned: vec![],
        shard: (!shard.is_whole()).then_some(shard),
        complete: false,
        rows: vec![],
    };
    // a shard owns whole batches, so every scene is optimized in the batch it has in the
    // unsharded run, and the shards' results are bit-identical to that run's
    let batches: Vec<Vec<&TrafficScene>> = picked.chunks(batch.max(1)).map(<[_]>::to_vec).collect();
    let scenes: Vec<&TrafficScene> = shard.select(batches).into_iter().flatten().collect();
    let header = Summary { planned: scenes.iter().map(|s| s.id.clone()).collect(), ..header };
    let mut record =
        if resume { RunRecord::resumed(header, out)? } else { RunRecord::fresh(header, out)? };
    let t0 = std::time::Instant::now();
    let mut summary = record.write(out, 0.0)?;
    let todo: Vec<&TrafficScene> = scenes.into_iter().filter(|s| !record.has(&s.id)).collect();
    // every per-scene draw comes from (seed, scene id), so batching changes no outcome
    for chunk in todo.chunks(batch.max(1)) {
        let res = match method {
            Method::Strive => attack_batch(job, chunk, seed, progress)?.scenarios,
            Method::Bicycle => crate::baseline::bicycle_batch(job, chunk, seed, progress)?,
        };
        let failed = res.iter().find(|s| s.status == Status::Failed).cloned();
        for s in res {
            let bytes = serde_json::to_vec_pretty(&s).expect("scenario serializes");
            write_atomic(&scenario_path(out, &s.id), &bytes)?;
            let map = ds.map(&s.map)?;
            crate::render::scenario_picture(&map.raster, &s)
                .save_png(&out.join("img").join(format!("{}.png", s.id)))?;
            record.add(s);
        }
        summary = record.write(out, t0.elapsed().as_secs_f64())?;
        if let Some(s) = failed.filter(|_| fail_fast) {
            return Err(crate::Error::External(format!(
                "--fail-fast: scene {} failed: {} ({} scenarios written to {})",
                s.id,
                s.reason.as_deref().unwrap_or("no reason given"),
                record.done.len(),
                out.display()
            )));
        }
        progress.message(&format!("{} / {} scenarios", record.done.len(), summary.planned.len()));
    }
    Ok(summary)
}

/// Merge the output directories of the N shards of one `strive attack --shard I/N` run into
/// `out`: the scenarios and pictures of every shard, and the summary, cluster histogram and
/// page of the whole run, computed as one run computes them, so that `out` holds the files of
/// the unsharded run (apart from its timings). Refuses partial shards, shards of different
/// runs, a shard given twice or missing, and a scene in two shards.
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> Result<Summary> {
    let runs: Vec<crate::report::Run> =
        dirs.iter().map(|d| crate::report::Run::load(d)).collect::<Result<_>>()?;
    let same = |s: &Summary| Summary {
        seconds_total: 0.0,
        planned: vec![],
        shard: None,
        complete: true,
        rows: vec![],
        ..s.clone()
    };
    let whole = same(&runs[0].summary);
    for run in &runs {
        if let Some(note) = run.summary.partial_note() {
            let at = run.dir.join("summary.json");
            return Err(crate::Error::Invalid(format!("{}: {note}", at.display())));
        }
    }
    let ids: Vec<Option<Shard>> = runs.iter().map(|r| r.summary.shard).collect();
    let same_run: Vec<bool> =
        runs.iter().map(|r| json(&same(&r.summary)) == json(&whole)).collect();
    let order = motionkit_base::shard::in_shard_order(dirs, &ids, &same_run, "summary.json")?;
    let shards: Vec<&crate::report::Run> = order.iter().map(|&i| &runs[i]).collect();
    // shards own whole batches: put the batches back in order
    let batch = whole.batch.max(1);
    let parts: Vec<Vec<Vec<String>>> = shards
        .iter()
        .map(|r| r.summary.planned.chunks(batch).map(<[_]>::to_vec).collect())
        .collect();
    let planned: Vec<String> = Shard::interleave(parts).into_iter().flatten().collect();
    let header = Summary { planned, ..whole };
    let mut record = RunRecord::fresh(header, out)?;
    record.earlier_seconds = shards.iter().map(|r| r.summary.seconds_total).sum();
    for run in &shards {
        for s in &run.scenarios {
            if record.has(&s.id) {
                return Err(crate::Error::Invalid(format!(
                    "{}: scene {} is in two shards",
                    run.dir.display(),
                    s.id
                )));
            }
            for (from, to) in [
                (scenario_path(&run.dir, &s.id), scenario_path(out, &s.id)),
                (
                    run.dir.join("img").join(format!("{}.png", s.id)),
                    out.join("img").join(format!("{}.png", s.id)),
                ),
            ] {
                let bytes = std::fs::read(&from).map_err(|e| crate::Error::io(&from, "read", e))?;
                write_atomic(&to, &bytes)?;
            }
            record.add(s.clone());
        }
    }
    record.write(out, 0.0)
}
