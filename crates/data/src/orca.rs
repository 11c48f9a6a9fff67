//! ORCA crowd generator (dodgy_2d) for ORCA-Maps (agents among static obstacles) and ORCA-Interact
//! (more agents, no obstacles).
//!
//! Parameters follow the data generator of the public TRACE reference code:
//! spawn in `[-15, 15]^2` without overlaps, radius 0.4 m, max speed 2 m/s, neighbour distance
//! U(10, 20) m (10 nearest), time horizons U(2, 5) s, preferred speed U(1, 2) m/s aimed at the
//! centre +-45 deg, preferred heading changed by N(0, 10 deg) every U(2, 4) s; obstacles are
//! ellipses, boxes and triangles scaled U(3, 10) m per axis with a random rotation. Simulated
//! at 60 Hz, stored at 10 Hz, 10 s per scene (101 frames); maps rasterized over 90 x 90 m.
//! Choices not fixed by the reference (written down here): agent count U{min_agents..max_agents}
//! (2..),
//! obstacle count U{max_obstacles/2..max_obstacles}, obstacle centres U([-20, 20]^2) and kept
//! clear of the world origin by 2 m, ellipses as 16-gons, obstacle time horizon U(2, 5) s.

use std::borrow::Cow;
use std::path::Path;

use dodgy_2d::{Agent, AvoidanceOptions, Obstacle, Vec2};
use motionkit_base::progress::Progress;
use motionkit_base::{Rng, Shard};
use motionkit_geometry::{Grid, Polygon, Se2};
use serde::{Deserialize, Serialize};

use crate::scene::{Dataset, MapLayer, Scene, Track};

/// Generator parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrcaConfig {
    /// "maps" (ORCA-Maps) or "interact" (ORCA-Interact).
    pub kind: String,
    pub min_agents: usize,
    pub max_agents: usize,
    pub max_obstacles: usize,
    pub spawn_half: f64,
    pub obstacle_half: f64,
    pub radius: f64,
    pub max_speed: f64,
    pub neighbor_dist: (f64, f64),
    pub max_neighbors: usize,
    pub time_horizon: (f64, f64),
    pub pref_speed: (f64, f64),
    pub heading_spread_deg: f64,
    pub resample_every: (f64, f64),
    pub heading_noise_deg: f64,
    pub obstacle_scale: (f64, f64),
    pub sim_hz: usize,
    pub store_hz: usize,
    pub duration_s: f64,
    pub map_half: f64,
    pub px_per_m: f64,
}

impl OrcaConfig {
    pub fn maps() -> Self {
        Self {
            kind: "maps".into(),
            min_agents: 2,
            max_agents: 10,
            max_obstacles: 20,
            spawn_half: 15.0,
            obstacle_half: 20.0,
            radius: 0.4,
            max_speed: 2.0,
            neighbor_dist: (10.0, 20.0),
            max_neighbors: 10,
            time_horizon: (2.0, 5.0),
            pref_speed: (1.0, 2.0),
            heading_spread_deg: 45.0,
            resample_every: (2.0, 4.0),
            heading_noise_deg: 10.0,
            obstacle_scale: (3.0, 10.0),
            sim_hz: 60,
            store_hz: 10,
            duration_s: 10.0,
            map_half: 45.0,
            px_per_m: 10.0,
        }
    }
    pub fn interact() -> Self {
        Self { kind: "interact".into(), max_agents: 20, max_obstacles: 0, ..Self::maps() }
    }
}

fn random_obstacle(rng: &mut Rng, cfg: &OrcaConfig) -> Polygon {
    let (lo, hi) = cfg.obstacle_scale;
    let (sx, sy) = (rng.uniform(lo, hi), rng.uniform(lo, hi));
    let h = cfg.obstacle_half;
    // keep the very centre (where preferred headings point) passable
    let mut c = [rng.uniform(-h, h), rng.uniform(-h, h)];
    while (c[0] * c[0] + c[1] * c[1]).sqrt() < 2.0 + sx.max(sy) / 2.0 {
        c = [rng.uniform(-h, h), rng.uniform(-h, h)];
    }
    let theta = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
    let pose = Se2::new(c[0], c[1], theta);
    let poly = match rng.int(0, 2) {
        0 => Polygon::ellipse(c, sx / 2.0, sy / 2.0, theta, 16),
        1 => Polygon::new(
            [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]
                .iter()
                .map(|p| pose.apply([p[0] * sx, p[1] * sy]))
                .collect(),
        ),
        _ => Polygon::new(
            [[-0.5, -0.5], [0.5, -0.5], [0.0, 0.5]]
                .iter()
                .map(|p| pose.apply([p[0] * sx, p[1] * sy]))
                .collect(),
        ),
    };
    poly.ccw()
}

struct Sim {
    agent: Agent,
    neighbor_dist: f64,
    horizon: f64,
    horizon_obst: f64,
    speed: f64,
    heading: f64,
    next_resample: f64,
}

/// Generate scene `index` of a dataset with seed `seed` (independent of every other index).
pub fn generate_scene(cfg: &OrcaConfig, seed: u64, index: usize) -> Scene {
    let mut rng = Rng::derive(seed, index as u64 + 1);
    let n_obst = if cfg.max_obstacles > 0 {
        rng.int((cfg.max_obstacles / 2).max(1) as i64, cfg.max_obstacles as i64) as usize
    } else {
        0
    };
    let obstacles: Vec<Polygon> = (0..n_obst).map(|_| random_obstacle(&mut rng, cfg)).collect();
    let dodgy_obst: Vec<Obstacle> = obstacles
        .iter()
        .map(|p| Obstacle::Closed {
            vertices: p.points.iter().map(|q| Vec2::new(q[0] as f32, q[1] as f32)).collect(),
        })
        .collect();
    let obst_bounds: Vec<([f64; 2], f64)> = obstacles
        .iter()
        .map(|p| {
            let (lo, hi) = p.bounds();
            let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
            (c, ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2)).sqrt() / 2.0)
        })
        .collect();
    let n_agents =
        rng.int(cfg.min_agents.min(cfg.max_agents) as i64, cfg.max_agents as i64) as usize;
    let r = cfg.radius;
    let mut sims: Vec<Sim> = Vec::new();
    let mut tries = 0;
    while sims.len() < n_agents && tries < 10_000 {
        tries += 1;
        let p = [
            rng.uniform(-cfg.spawn_half, cfg.spawn_half),
            rng.uniform(-cfg.spawn_half, cfg.spawn_half),
        ];
        let clear_agents = sims.iter().all(|s| {
            let q = s.agent.position;
            ((q.x as f64 - p[0]).powi(2) + (q.y as f64 - p[1]).powi(2)).sqrt() > 2.0 * r + 0.2
        });
        let clear_obst =
            obstacles.iter().all(|o| !o.contains(p) && o.boundary_distance(p) > r + 0.1);
        if !(clear_agents && clear_obst) {
            continue;
        }
        let to_centre = (-p[1]).atan2(-p[0]);
        let spread = cfg.heading_spread_deg.to_radians();
        sims.push(Sim {
            agent: Agent {
                position: Vec2::new(p[0] as f32, p[1] as f32),
                velocity: Vec2::ZERO,
                radius: r as f32,
                avoidance_responsibility: 1.0,
            },
            neighbor_dist: rng.uniform(cfg.neighbor_dist.0, cfg.neighbor_dist.1),
            horizon: rng.uniform(cfg.time_horizon.0, cfg.time_horizon.1),
            horizon_obst: rng.uniform(cfg.time_horizon.0, cfg.time_horizon.1),
            speed: rng.uniform(cfg.pref_speed.0, cfg.pref_speed.1),
            heading: to_centre + rng.uniform(-spread, spread),
            next_resample: rng.uniform(cfg.resample_every.0, cfg.resample_every.1),
        });
    }
    let steps = (cfg.duration_s * cfg.sim_hz as f64).round() as usize;
    let every = cfg.sim_hz / cfg.store_hz;
    let dt = 1.0 / cfg.sim_hz as f64;
    let frames = steps / every + 1;
    let mut tracks: Vec<Vec<[f64; 2]>> =
        sims.iter().map(|s| vec![[s.agent.position.x as f64, s.agent.position.y as f64]]).collect();
    let noise = cfg.heading_noise_deg.to_radians();
    for step in 1..=steps {
        let t = step as f64 * dt;
        let snapshot: Vec<Agent> = sims.iter().map(|s| s.agent.clone()).collect();
        let mut new_v = Vec::with_capacity(sims.len());
        for (i, s) in sims.iter().enumerate() {
            let p = snapshot[i].position;
            let mut near: Vec<(f32, usize)> = snapshot
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(j, a)| (a.position.distance(p), j))
                .filter(|(d, _)| (*d as f64) < s.neighbor_dist)
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            near.truncate(cfg.max_neighbors);
            let neighbours: Vec<Cow<'_, Agent>> =
                near.iter().map(|&(_, j)| Cow::Borrowed(&snapshot[j])).collect();
            let reach = cfg.max_speed * s.horizon_obst + r;
            let obst: Vec<Cow<'_, Obstacle>> = dodgy_obst
                .iter()
                .zip(&obst_bounds)
                .filter(|(_, (c, rad))| {
                    ((c[0] - p.x as f64).powi(2) + (c[1] - p.y as f64).powi(2)).sqrt() < reach + rad
                })
                .map(|(o, _)| Cow::Borrowed(o))
                .collect();
            let pref =
                Vec2::new((s.speed * s.heading.cos()) as f32, (s.speed * s.heading.sin()) as f32);
            let v = snapshot[i].compute_avoiding_velocity(
                &neighbours,
                &obst,
                pref,
                cfg.max_speed as f32,
                dt as f32,
                &AvoidanceOptions {
                    obstacle_margin: r as f32,
                    time_horizon: s.horizon as f32,
                    obstacle_time_horizon: s.horizon_obst as f32,
                },
            );
            new_v.push(v);
        }
        for (s, v) in sims.iter_mut().zip(new_v) {
            s.agent.velocity = v;
            s.agent.position += v * dt as f32;
            if t >= s.next_resample {
                s.heading += noise * rng.normal();
                s.next_resample = t + rng.uniform(cfg.resample_every.0, cfg.resample_every.1);
            }
        }
        if step % every == 0 {
            for (tr, s) in tracks.iter_mut().zip(&sims) {
                tr.push([s.agent.position.x as f64, s.agent.position.y as f64]);
            }
        }
    }
    let map = (cfg.kind == "maps").then(|| {
        let h = cfg.map_half;
        MapLayer::from_obstacles(Grid::covering([-h, -h], [h, h], cfg.px_per_m), &obstacles)
    });
    Scene {
        name: format!("orca_{}_{index:05}", cfg.kind),
        dt: 1.0 / cfg.store_hz as f64,
        frames,
        agents: tracks
            .into_iter()
            .enumerate()
            .map(|(i, xy)| Track { id: i as u32, radius: r, first_frame: 0, xy })
            .collect(),
        obstacles,
        map,
    }
}

/// What a generated dataset's `dataset.toml` says. A shard's also names its shard; the rest is
/// the whole run's, so that merged shards write exactly the file of one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub generator: String,
    pub seed: u64,
    /// Scenes of the whole run, and per split.
    pub scenes: usize,
    pub train: usize,
    pub val: usize,
    pub test: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub config: OrcaConfig,
}

impl DatasetMeta {
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("meta serializes")
    }
}

/// Generate scenes `0..n` of the seeded run into `out/{train,val,test}` (80/10/10 by a seeded
/// shuffle), or, for a shard, only the scenes it owns; each scene is drawn from `(seed, its
/// index)`. Returns the scenes written per split.
pub fn generate(
    cfg: &OrcaConfig,
    n: usize,
    seed: u64,
    shard: Shard,
    out: &Path,
    progress: &mut dyn Progress,
) -> crate::Result<[usize; 3]> {
    use rayon::prelude::*;
    let splits = Dataset::split_indices(n, seed);
    let mut split_of = vec![0usize; n];
    for (s, idx) in splits.iter().enumerate() {
        for &i in idx {
            split_of[i] = s;
        }
    }
    for s in Dataset::SPLITS {
        std::fs::create_dir_all(out.join(s))
            .map_err(|e| crate::invalid(out.join(s), format!("cannot create directory: {e}")))?;
    }
    let mine = shard.select(0..n);
    progress.start("generate", mine.len() as u64);
    let mut written = [0usize; 3];
    for chunk in mine.chunks(32) {
        chunk.par_iter().try_for_each(|&i| -> crate::Result<()> {
            let s = generate_scene(cfg, seed, i);
            s.save(&out.join(Dataset::SPLITS[split_of[i]]))?;
            Ok(())
        })?;
        for &i in chunk {
            written[split_of[i]] += 1;
        }
        progress.inc(chunk.len() as u64);
    }
    progress.finish();
    let meta = DatasetMeta {
        generator: "orca (dodgy_2d 0.5.5)".into(),
        seed,
        scenes: n,
        train: splits[0].len(),
        val: splits[1].len(),
        test: splits[2].len(),
        shard: (!shard.is_whole()).then_some(shard),
        config: cfg.clone(),
    };
    motionkit_base::fs::write_atomic(&out.join("dataset.toml"), meta.to_toml().as_bytes())?;
    Ok(written)
}

/// Read a generated dataset's `dataset.toml`.
pub fn read_meta(dir: &Path) -> crate::Result<DatasetMeta> {
    let path = dir.join("dataset.toml");
    let text = motionkit_base::fs::read_text(&path)?;
    toml::from_str(&text).map_err(|e| {
        crate::invalid(&path, format!("not the dataset.toml of `trace data orca`: {e}"))
    })
}

/// Merge the shard directories of one `trace data orca --shard I/N` run into `out`, which then
/// holds exactly the files of the unsharded run. Refuses shards of different runs, a shard
/// given twice or missing, and a scene present in two shards or in none.
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> crate::Result<usize> {
    let metas: Vec<DatasetMeta> =
        dirs.iter().map(|d| read_meta(d)).collect::<crate::Result<_>>()?;
    let first = &metas[0];
    let whole = DatasetMeta { shard: None, ..first.clone() };
    let shards: Vec<Option<Shard>> = metas.iter().map(|m| m.shard).collect();
    let same: Vec<bool> =
        metas.iter().map(|m| DatasetMeta { shard: None, ..m.clone() } == whole).collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "dataset.toml")?;
    if out.join("dataset.toml").exists() {
        return Err(crate::invalid(
            out,
            "already holds a dataset (dataset.toml); choose another --out",
        ));
    }
    let mut copied = 0;
    for (split, expected) in Dataset::SPLITS.iter().zip([whole.train, whole.val, whole.test]) {
        let target = out.join(split);
        std::fs::create_dir_all(&target)
            .map_err(|e| crate::invalid(&target, format!("cannot create directory: {e}")))?;
        let mut scenes = 0;
        for dir in dirs {
            let from = dir.join(split);
            let entries = std::fs::read_dir(&from)
                .map_err(|e| crate::invalid(&from, format!("cannot list: {e}")))?;
            for e in entries.flatten() {
                let name = e.file_name();
                let to = target.join(&name);
                if to.exists() {
                    return Err(crate::invalid(
                        &to,
                        format!("is in two shards (again in {})", from.display()),
                    ));
                }
                std::fs::copy(e.path(), &to)
                    .map_err(|err| crate::invalid(e.path(), format!("cannot copy: {err}")))?;
                scenes += usize::from(name.to_string_lossy().ends_with(".json"));
            }
        }
        if scenes != expected {
            return Err(crate::invalid(
                &target,
                format!("the shards hold {scenes} {split} scenes, the run has {expected}"),
            ));
        }
        copied += scenes;
    }
    motionkit_base::fs::write_atomic(&out.join("dataset.toml"), whole.to_toml().as_bytes())?;
    Ok(copied)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_deterministic_and_collision_free() {
        let cfg = OrcaConfig::maps();
        let a = generate_scene(&cfg, 11, 3);
        let b = generate_scene(&cfg, 11, 3);
        assert_eq!(a, b, "same seed and index give the same scene");
        assert_ne!(generate_scene(&cfg, 12, 3).agents[0].xy, a.agents[0].xy);
        assert_eq!(a.frames, 101);
        assert!(a.agents.len() >= 2 && a.agents.len() <= 10);
        assert!(a.obstacles.len() >= 10 && a.obstacles.len() <= 20);
        let map = a.map.as_ref().unwrap();
        let mut overlaps = 0;
        let mut moving = 0;
        for f in 0..a.frames {
            for (i, p) in a.agents.iter().enumerate() {
                let pi = p.xy[f];
                for q in &a.agents[i + 1..] {
                    let d = ((pi[0] - q.xy[f][0]).powi(2) + (pi[1] - q.xy[f][1]).powi(2)).sqrt();
                    if d < 2.0 * cfg.radius - 0.05 {
                        overlaps += 1;
                    }
                }
                if map.blocked(pi)
                    || a.obstacles.iter().any(|o| o.boundary_distance(pi) < cfg.radius - 0.05)
                {
                    overlaps += 1;
                }
            }
        }
        for t in &a.agents {
            let s = t.states(a.dt);
            let mean_v = s.iter().map(|x| x[3]).sum::<f64>() / s.len() as f64;
            assert!(mean_v <= cfg.max_speed + 1e-3);
            if mean_v > 0.5 {
                moving += 1;
            }
        }
        assert_eq!(overlaps, 0, "ORCA keeps agents apart and out of obstacles");
        assert!(moving >= 1, "agents walk");
        let i = generate_scene(&OrcaConfig::interact(), 11, 3);
        assert!(i.map.is_none() && i.obstacles.is_empty() && i.agents.len() <= 20);
    }
}
