//! What Table 5.1 is made of, scene by scene: every row's collision and guidance-error sums and
//! its speed and acceleration histograms. A (sharded) evaluation writes these tallies
//! (`tallies51.json`); the table is formed from them in scene order, so that merged shards give
//! exactly the table of one run.

use std::collections::BTreeMap;

use motionkit_base::Shard;
use motionkit_eval as ev;
use serde::{Deserialize, Serialize};

use super::Row;

/// Bins of the realism histograms, and their ranges (m/s, m/s^2).
pub const BINS: usize = 40;
pub const SPEED_RANGE: (f64, f64) = (0.0, 2.0);
pub const ACC_RANGE: (f64, f64) = (-1.0, 1.0);

/// A sum and a count, for a mean.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Moment {
    pub sum: f64,
    pub n: usize,
}

impl Moment {
    pub fn push(&mut self, x: f64) {
        self.sum += x;
        self.n += 1;
    }

    pub(crate) fn add(&mut self, o: &Moment) {
        self.sum += o.sum;
        self.n += o.n;
    }

    pub fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

/// One row's measurements (over one scene, or summed over scenes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Acc {
    /// Per evaluated scene: the fraction of agents colliding with an obstacle / another agent.
    pub obstacle: Moment,
    pub agent: Moment,
    /// Per agent: the distance of its chosen future to its waypoint.
    pub waypoint: Moment,
    /// Histogram counts (`BINS` bins) of speed, longitudinal and lateral acceleration.
    pub speed: Vec<u64>,
    pub lon: Vec<u64>,
    pub lat: Vec<u64>,
}

impl Default for Acc {
    fn default() -> Self {
        Acc {
            obstacle: Moment::default(),
            agent: Moment::default(),
            waypoint: Moment::default(),
            speed: vec![0; BINS],
            lon: vec![0; BINS],
            lat: vec![0; BINS],
        }
    }
}

fn count(bins: &mut [u64], values: &[f64], (lo, hi): (f64, f64)) {
    for &x in values {
        if let Some(b) = ev::bin_of(x, lo, hi, BINS) {
            bins[b] += 1;
        }
    }
}

/// Distance (m) two disks (or a disk and an obstacle) may overlap before it counts as a
/// collision.
pub const COLLISION_TOLERANCE: f64 = 0.1;

impl Acc {
    /// The realism part of a row for one scene: the fraction of `agents` (indices into
    /// `scene.agents`) whose future `trajs[i]` (after frame `t`) overlaps another's and, with
    /// the scene map's signed distances `sdf`, an obstacle; and every future's speed and
    /// accelerations (0.5 s statistics, from the agent's position at `t`).
    pub fn realism(
        &mut self,
        scene: &motionkit_data::Scene,
        (t, agents): (usize, &[usize]),
        trajs: &[Vec<motionkit_geometry::P2>],
        sdf: Option<&[f64]>,
    ) {
        let tol = COLLISION_TOLERANCE;
        let radius: Vec<f64> = agents.iter().map(|&a| scene.agents[a].radius).collect();
        self.agent.push(ev::rate(&ev::agent_collisions(trajs, &radius, tol)));
        if let (Some(sdf), Some(m)) = (sdf, &scene.map) {
            let g = m.occupancy.grid;
            let look = |p| g.cell(p).map(|(r, c)| sdf[r * g.width + c]).unwrap_or(f64::INFINITY);
            self.obstacle.push(ev::rate(&ev::obstacle_collisions(trajs, &radius, tol, look)));
        }
        for (tr, &a) in trajs.iter().zip(agents) {
            let mut full = vec![scene.agents[a].at(t).unwrap_or(tr[0])];
            full.extend_from_slice(tr);
            self.kinematics(&ev::kinematics(&full, scene.dt, 5));
        }
    }

    pub fn kinematics(&mut self, k: &ev::Kinematics) {
        count(&mut self.speed, &k.speed, SPEED_RANGE);
        count(&mut self.lon, &k.lon_acc, ACC_RANGE);
        count(&mut self.lat, &k.lat_acc, ACC_RANGE);
    }

    pub(crate) fn add(&mut self, o: &Acc) {
        self.obstacle.add(&o.obstacle);
        self.agent.add(&o.agent);
        self.waypoint.add(&o.waypoint);
        for (a, b) in
            [(&mut self.speed, &o.speed), (&mut self.lon, &o.lon), (&mut self.lat, &o.lat)]
        {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
    }

    /// The table row of these measurements, against the recorded futures' `gt`.
    pub fn row(&self, guide: &str, method: &str, gt: &Acc) -> Row {
        let emd = |a: &[u64], b: &[u64]| Some(ev::emd_1d(&ev::normalized(a), &ev::normalized(b)));
        let (obstacle, agent) = (self.obstacle.mean(), self.agent.mean());
        let guidance_error = match guide {
            "obstacle" => obstacle,
            "agent" => agent,
            "waypoint" | "all" => self.waypoint.mean(),
            _ => None,
        };
        Row {
            guide: guide.into(),
            method: method.into(),
            guidance_error,
            obstacle_collision: obstacle,
            agent_collision: agent,
            emd_vel: emd(&self.speed, &gt.speed),
            emd_lon_acc: emd(&self.lon, &gt.lon),
            emd_lat_acc: emd(&self.lat, &gt.lat),
        }
    }
}

/// One scene's measurements: per `guide/method` row, and of the recorded futures.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneTally {
    /// The scene's position in the evaluated list.
    pub index: usize,
    pub rows: BTreeMap<String, Acc>,
    pub truth: Acc,
}

/// Everything a Table 5.1 run (or one shard of it) measured, with what it was asked.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tally51 {
    /// The run's header line (data, model, steps, samples, weights).
    pub header: String,
    /// Methods evaluated, in table order.
    pub methods: Vec<String>,
    /// Row groups evaluated.
    pub guides: Vec<String>,
    /// Scenes of the whole run.
    pub scenes_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub scenes: Vec<SceneTally>,
    /// Example pictures (`img/...png`, caption), in scene order.
    pub examples: Vec<(usize, String, String)>,
    pub seconds: f64,
}

impl Tally51 {
    /// The table: ground truth first, then each row group's methods, every sum taken over the
    /// scenes in order. Errors when scenes are missing (a shard's tally alone).
    pub fn rows(&self) -> crate::Result<Vec<Row>> {
        let mut scenes: Vec<&SceneTally> = self.scenes.iter().collect();
        scenes.sort_by_key(|s| s.index);
        if scenes.iter().map(|s| s.index).ne(0..self.scenes_total) {
            return Err(crate::Error::Invalid(format!(
                "Table 5.1 tallies of {} of {} scenes (a shard is missing or repeated)",
                scenes.len(),
                self.scenes_total
            )));
        }
        let mut truth = Acc::default();
        let mut accs: BTreeMap<&str, Acc> = BTreeMap::new();
        for s in &scenes {
            truth.add(&s.truth);
            for (k, a) in &s.rows {
                accs.entry(k.as_str()).or_default().add(a);
            }
        }
        let mut rows = vec![truth.row("none", "ground_truth", &truth)];
        for g in super::GUIDES {
            for m in &self.methods {
                if g == "none" && (m == "trace_filter" || m == "trace_noisy") {
                    continue;
                }
                if let Some(a) = accs.get(super::row_key(g, m).as_str()) {
                    rows.push(a.row(g, m, &truth));
                }
            }
        }
        Ok(rows)
    }

    /// The same run apart from which scenes it holds (to check shards belong together).
    fn settings(&self) -> (String, &[String], &[String], usize, usize) {
        (
            self.header.clone(),
            &self.methods,
            &self.guides,
            self.scenes_total,
            self.shard.map_or(1, |s| s.count),
        )
    }

    pub fn load(dir: &std::path::Path) -> crate::Result<Tally51> {
        let path = dir.join("tallies51.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the tallies of `trace eval`: {e}",
                path.display()
            ))
        })
    }
}

/// Put the tallies of the N shards of one `trace eval --shard I/N` run together (any order),
/// refusing shards of another run, a shard given twice or missing.
pub fn merge(dirs: &[std::path::PathBuf]) -> crate::Result<Tally51> {
    let tallies: Vec<Tally51> =
        dirs.iter().map(|d| Tally51::load(d)).collect::<crate::Result<_>>()?;
    let shards: Vec<Option<Shard>> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies.iter().map(|t| t.settings() == tallies[0].settings()).collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "tallies51.json")?;
    let mut scenes: Vec<SceneTally> = tallies.iter().flat_map(|t| t.scenes.clone()).collect();
    scenes.sort_by_key(|s| s.index);
    let mut examples: Vec<(usize, String, String)> =
        tallies.iter().flat_map(|t| t.examples.clone()).collect();
    examples.sort_by_key(|e| e.0);
    Ok(Tally51 {
        shard: None,
        scenes,
        examples,
        seconds: tallies.iter().map(|t| t.seconds).sum(),
        ..tallies[0].clone()
    })
}
