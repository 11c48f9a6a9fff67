//! Traffic model prediction metrics (Tables 4.4/4.5): minADE/minFDE over K prior samples,
//! environment collision rate (a predicted trajectory whose box is ever more than 5% off the
//! drivable area) and vehicle collision rate (an agent whose box ever overlaps another's with
//! IoU > 0.02), both over every agent of every scene and all K samples.

use motionkit_base::Shard;
use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use serde::{Deserialize, Serialize};

use crate::attack::setup::Setup;
use crate::batch::Batch;
use crate::collision::{env_collision, first_collision};
use crate::config::StriveConfig;
use crate::model::TrafficModel;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelEval {
    pub model: String,
    pub ade: f64,
    pub fde: f64,
    pub env_coll: f64,
    pub veh_coll: f64,
    /// ADE of the decoded posterior mean (the decoder's reconstruction, independent of the prior).
    pub post_ade: f64,
    /// The same collision tests on the recorded futures (one per agent): the floor the data
    /// itself sets for `env_coll` and `veh_coll` (SUMO's junction polygons leave gaps at curb
    /// corners that a recorded car can cross).
    #[serde(default)]
    pub recorded_env_coll: f64,
    /// Environment collision rate of the decoded posterior means: what the decoder's precision
    /// alone costs, apart from the spread of the prior.
    #[serde(default)]
    pub post_env_coll: f64,
    #[serde(default)]
    pub recorded_veh_coll: f64,
    /// The recorded futures moved sideways by each of [`SIDEWAYS_SHIFTS`]: how often a
    /// lateral error of that size alone leaves the road.
    #[serde(default)]
    pub recorded_shifted: Vec<ShiftedRecorded>,
    /// Share of the agents whose recorded future turns (heading change over the future of
    /// more than [`TURNING_RAD`]), and the environment collision rates of the prior samples
    /// of those agents and of the others.
    #[serde(default)]
    pub turning_share: f64,
    #[serde(default)]
    pub env_coll_turning: f64,
    #[serde(default)]
    pub env_coll_straight: f64,
    pub scenes: usize,
    pub agents: usize,
    pub samples: usize,
    pub seconds: f64,
}

/// A recorded future whose heading changes by more than this (rad, 20 degrees) from the last
/// past frame to its end is a turn: Table 4.5 splits the environment collisions by it.
pub const TURNING_RAD: f64 = 0.35;

/// Sideways offsets (m) of the recorded futures whose environment collision rates Table 4.5
/// shows: the metric's sensitivity to a decoder's lateral error on these lanes.
pub const SIDEWAYS_SHIFTS: [f64; 2] = [0.5, 1.0];

/// The environment collision rate of the recorded futures moved sideways by `shift_m`, half of
/// them to the left and half to the right (each agent once in each direction).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShiftedRecorded {
    pub shift_m: f64,
    pub env_coll: f64,
}

/// Which scenes Table 4.5 is measured on and how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    pub split: String,
    /// Scenes (a seeded shuffle of the split).
    pub scenes: usize,
    /// Prior samples per scene (K of minADE/minFDE).
    pub samples: usize,
    pub seed: u64,
}

/// Scenes evaluated together (one decoding batch): the unit a shard owns, so that a sharded
/// evaluation sums exactly what one run sums.
pub const CHUNK: usize = 8;

/// The sums of one chunk of scenes, from which the table's means are formed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    /// Sums of the best ADE, best FDE and posterior ADE over valid agents.
    pub ade: f64,
    pub fde: f64,
    pub post_ade: f64,
    pub agents: usize,
    /// Sampled trajectories, and those off the road / hitting another vehicle.
    pub trajs: usize,
    pub env: usize,
    pub veh: usize,
    /// Recorded futures off the road / hitting another recorded vehicle (one per agent).
    #[serde(default)]
    pub recorded_env: usize,
    #[serde(default)]
    pub recorded_veh: usize,
    /// Decoded posterior means off the road (one per agent).
    #[serde(default)]
    pub post_env: usize,
    /// Recorded futures off the road when moved sideways by each of [`SIDEWAYS_SHIFTS`] (two
    /// per agent: left and right).
    #[serde(default)]
    pub shifted_env: [usize; 2],
    /// Agents whose recorded future turns, and their sampled trajectories off the road.
    #[serde(default)]
    pub turning_agents: usize,
    #[serde(default)]
    pub turning_env: usize,
    pub scenes: usize,
}

impl Tally {
    fn add(&mut self, o: &Tally) {
        self.ade += o.ade;
        self.fde += o.fde;
        self.post_ade += o.post_ade;
        self.agents += o.agents;
        self.trajs += o.trajs;
        self.env += o.env;
        self.veh += o.veh;
        self.recorded_env += o.recorded_env;
        self.recorded_veh += o.recorded_veh;
        self.post_env += o.post_env;
        for (a, b) in self.shifted_env.iter_mut().zip(o.shifted_env) {
            *a += b;
        }
        self.turning_agents += o.turning_agents;
        self.turning_env += o.turning_env;
        self.scenes += o.scenes;
    }
}

/// One model's tallies, chunk by chunk (`index` = the chunk's position in the seeded scene
/// list): what a (sharded) evaluation writes, and what `motionkit merge` sums.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelTallies {
    pub model: String,
    pub protocol: Protocol,
    /// Chunks of the whole run.
    pub chunks_total: usize,
    pub chunks: Vec<(usize, Tally)>,
    pub seconds: f64,
}

impl ModelTallies {
    /// The table row: means over every chunk, summed in chunk order. Errors when chunks are
    /// missing.
    pub fn eval(&self) -> crate::Result<ModelEval> {
        let mut chunks = self.chunks.clone();
        chunks.sort_by_key(|c| c.0);
        let have: Vec<usize> = chunks.iter().map(|c| c.0).collect();
        if have != (0..self.chunks_total).collect::<Vec<_>>() {
            return Err(crate::Error::Invalid(format!(
                "model {}: tallies of {} of {} chunks (a shard is missing or repeated)",
                self.model,
                have.len(),
                self.chunks_total
            )));
        }
        let mut t = Tally::default();
        for (_, c) in &chunks {
            t.add(c);
        }
        let a = t.agents.max(1) as f64;
        let turning_trajs = t.turning_agents * self.protocol.samples;
        Ok(ModelEval {
            model: self.model.clone(),
            ade: t.ade / a,
            fde: t.fde / a,
            env_coll: t.env as f64 / t.trajs.max(1) as f64,
            veh_coll: t.veh as f64 / t.trajs.max(1) as f64,
            post_ade: t.post_ade / a,
            recorded_env_coll: t.recorded_env as f64 / a,
            recorded_veh_coll: t.recorded_veh as f64 / a,
            post_env_coll: t.post_env as f64 / a,
            recorded_shifted: SIDEWAYS_SHIFTS
                .iter()
                .zip(t.shifted_env)
                .map(|(&shift_m, n)| ShiftedRecorded { shift_m, env_coll: n as f64 / (2.0 * a) })
                .collect(),
            turning_share: t.turning_agents as f64 / a,
            env_coll_turning: t.turning_env as f64 / turning_trajs.max(1) as f64,
            env_coll_straight: (t.env - t.turning_env) as f64
                / (t.trajs - turning_trajs).max(1) as f64,
            scenes: t.scenes,
            agents: t.agents,
            samples: self.protocol.samples,
            seconds: self.seconds,
        })
    }
}

/// Table 4.5 metrics of one traffic model.
pub fn eval_model(
    model: &TrafficModel,
    cfg: &StriveConfig,
    name: &str,
    ds: &TrafficDataset,
    protocol: &Protocol,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<ModelEval> {
    tally_model(model, cfg, name, ds, protocol, Shard::WHOLE, device, progress)?.eval()
}

/// The tallies of the chunks of the seeded scene list that `shard` owns.
#[allow(clippy::too_many_arguments)]
pub fn tally_model(
    model: &TrafficModel,
    cfg: &StriveConfig,
    name: &str,
    ds: &TrafficDataset,
    protocol: &Protocol,
    shard: Shard,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<ModelTallies> {
    let t0 = std::time::Instant::now();
    let scenes = ds.load_split(&protocol.split)?;
    let picked = crate::generate::pick_scenes(&scenes, protocol.scenes, protocol.seed);
    let chunks: Vec<(usize, &[&TrafficScene])> = picked.chunks(CHUNK).enumerate().collect();
    let chunks_total = chunks.len();
    let mine = shard.select(chunks);
    progress.start("eval-model", mine.iter().map(|c| c.1.len() as u64).sum());
    let mut tallies = vec![];
    for (index, chunk) in mine {
        tallies.push((index, tally_chunk(model, cfg, ds, chunk, protocol, device)?));
        progress.inc(chunk.len() as u64);
    }
    progress.finish();
    Ok(ModelTallies {
        model: name.to_string(),
        protocol: protocol.clone(),
        chunks_total,
        chunks: tallies,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The sums of one chunk: K prior samples per scene, each scene from its own stream.
fn tally_chunk(
    model: &TrafficModel,
    cfg: &StriveConfig,
    ds: &TrafficDataset,
    chunk: &[&TrafficScene],
    protocol: &Protocol,
    device: &Device,
) -> crate::Result<Tally> {
    let mut t = Tally { scenes: chunk.len(), ..Tally::default() };
    let batch = Batch::new(chunk, ds, cfg)?;
    let setup = Setup::new(model, cfg, batch, device);
    // each scene's samples from its own stream: results do not depend on the chunking
    let mut streams = setup.scene_streams(Rng::derive(protocol.seed, 5150).next_u64());
    let batch = &setup.batch;
    let (b, nn) = (batch.b, batch.n);
    let mut best = vec![(f64::INFINITY, f64::INFINITY); b * nn];
    let sq = setup.decode_states(setup.post_mean_host.clone());
    for bi in 0..b {
        for i in (0..nn).filter(|&i| batch.is_valid(bi, i)) {
            t.post_ade += sq[bi][i]
                .iter()
                .zip(&batch.future_states[bi][i])
                .map(|(p, g)| (p[0] - g[0]).hypot(p[1] - g[1]))
                .sum::<f64>()
                / batch.future as f64;
        }
    }
    t.post_env = off_road_count(batch, &sq);
    let recorded = collisions(batch, &batch.future_states);
    t.recorded_env = recorded.iter().filter(|c| c.env).count();
    t.recorded_veh = recorded.iter().filter(|c| c.vehicle).count();
    for (k, &shift) in SIDEWAYS_SHIFTS.iter().enumerate() {
        for side in [-1.0, 1.0] {
            let moved = shifted_sideways(&batch.future_states, side * shift);
            t.shifted_env[k] += off_road_count(batch, &moved);
        }
    }
    let turning = turning_agents(batch);
    t.turning_agents = turning.iter().filter(|&&turn| turn).count();
    for _ in 0..protocol.samples {
        let st = setup.decode_states(setup.sample_prior(&mut streams));
        for bi in 0..b {
            for i in (0..nn).filter(|&i| batch.is_valid(bi, i)) {
                let gt = &batch.future_states[bi][i];
                let errs: Vec<f64> = st[bi][i]
                    .iter()
                    .zip(gt)
                    .map(|(p, g)| (p[0] - g[0]).hypot(p[1] - g[1]))
                    .collect();
                let e = &mut best[bi * nn + i];
                e.0 = e.0.min(errs.iter().sum::<f64>() / errs.len() as f64);
                e.1 = e.1.min(*errs.last().unwrap());
            }
        }
        let sampled = collisions(batch, &st);
        t.trajs += sampled.len();
        t.env += sampled.iter().filter(|c| c.env).count();
        t.turning_env += sampled.iter().zip(&turning).filter(|(c, turn)| c.env && **turn).count();
        t.veh += sampled.iter().filter(|c| c.vehicle).count();
    }
    for (r, e) in best.iter().enumerate() {
        if batch.valid[r] > 0.0 {
            t.ade += e.0;
            t.fde += e.1;
            t.agents += 1;
        }
    }
    Ok(t)
}

/// Whether each valid agent's recorded future turns ([`TURNING_RAD`]), in slot order (as
/// [`collisions`] lists them).
fn turning_agents(batch: &Batch) -> Vec<bool> {
    let mut out = vec![];
    for bi in 0..batch.b {
        for i in (0..batch.n).filter(|&i| batch.is_valid(bi, i)) {
            let last_past = batch.past_states[bi][i][batch.past - 1][2];
            let end = batch.future_states[bi][i][batch.future - 1][2];
            out.push(motionkit_geometry::wrap_angle(end - last_past).abs() > TURNING_RAD);
        }
    }
    out
}

/// Trajectories `[b][slot][t]` of states `[x, y, heading, speed]` moved `d` m to the left of
/// their heading (right for negative `d`).
fn shifted_sideways(st: &[Vec<Vec<[f64; 4]>>], d: f64) -> Vec<Vec<Vec<[f64; 4]>>> {
    st.iter()
        .map(|scene| {
            scene
                .iter()
                .map(|traj| {
                    traj.iter()
                        .map(|s| [s[0] - d * s[2].sin(), s[1] + d * s[2].cos(), s[2], s[3]])
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// The success tests of one agent's trajectory.
struct Collisions {
    /// More than 5% of the box off the drivable area at some step.
    env: bool,
    /// Overlapping another agent's box (IoU > 0.02) at some step.
    vehicle: bool,
}

/// The collision tests of every valid agent of `batch` on trajectories `[b][slot][t]` (scene
/// frame), in slot order.
fn collisions(batch: &Batch, st: &[Vec<Vec<[f64; 4]>>]) -> Vec<Collisions> {
    let mut out = vec![];
    for bi in 0..batch.b {
        let valid: Vec<usize> = (0..batch.n).filter(|&i| batch.is_valid(bi, i)).collect();
        for &i in &valid {
            let lw = (batch.length(bi, i), batch.width(bi, i));
            let vehicle = valid.iter().any(|&j| {
                j != i
                    && first_collision(
                        &st[bi][i],
                        lw,
                        &st[bi][j],
                        (batch.length(bi, j), batch.width(bi, j)),
                    )
                    .is_some()
            });
            out.push(Collisions { env: off_road(batch, st, bi, i), vehicle });
        }
    }
    out
}

/// Whether agent `i` of scene `bi` leaves the drivable area on its trajectory in `st`.
pub(crate) fn off_road(batch: &Batch, st: &[Vec<Vec<[f64; 4]>>], bi: usize, i: usize) -> bool {
    let lw = (batch.length(bi, i), batch.width(bi, i));
    env_collision(&batch.to_world(bi, &st[bi][i]), lw, &batch.maps[bi].raster)
}

/// How many valid agents of `batch` leave the drivable area on trajectories `st` (the
/// environment half of [`collisions`], without the vehicle tests).
fn off_road_count(batch: &Batch, st: &[Vec<Vec<[f64; 4]>>]) -> usize {
    (0..batch.b)
        .flat_map(|bi| (0..batch.n).map(move |i| (bi, i)))
        .filter(|&(bi, i)| batch.is_valid(bi, i) && off_road(batch, st, bi, i))
        .count()
}

/// What `strive eval-model` writes to `tallies45.json`: every model's chunk tallies, and which
/// shard of the run they are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRun {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub models: Vec<ModelTallies>,
}

impl EvalRun {
    /// Write `tallies45.json` into `out` and, for a whole run, Table 4.5 (`table45.json`,
    /// `table45.md`). Returns the table's rows (empty for a shard).
    pub fn write(&self, out: &std::path::Path) -> crate::Result<Vec<ModelEval>> {
        use motionkit_base::fs::write_atomic;
        write_atomic(&out.join("tallies45.json"), &pretty(self))?;
        if self.shard.is_some() {
            return Ok(vec![]);
        }
        let rows: Vec<ModelEval> =
            self.models.iter().map(ModelTallies::eval).collect::<crate::Result<_>>()?;
        write_atomic(&out.join("table45.json"), &pretty(&rows))?;
        write_atomic(&out.join("table45.md"), crate::report::table45_md(&rows).as_bytes())?;
        Ok(rows)
    }

    pub fn load(dir: &std::path::Path) -> crate::Result<EvalRun> {
        let path = dir.join("tallies45.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the tallies of `strive eval-model`: {e}",
                path.display()
            ))
        })
    }
}

/// Pretty JSON of evaluation results.
fn pretty<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec_pretty(v).expect("evaluation results serialize")
}

/// Merge the output directories of the N shards of one `strive eval-model --shard I/N` run
/// into `out`: Table 4.5 summed chunk by chunk as one run sums it.
pub fn merge_shards(
    dirs: &[std::path::PathBuf],
    out: &std::path::Path,
) -> crate::Result<Vec<ModelEval>> {
    let runs: Vec<EvalRun> = dirs.iter().map(|d| EvalRun::load(d)).collect::<crate::Result<_>>()?;
    let key = |r: &EvalRun| -> Vec<(String, Protocol, usize)> {
        r.models.iter().map(|m| (m.model.clone(), m.protocol.clone(), m.chunks_total)).collect()
    };
    let shards: Vec<Option<Shard>> = runs.iter().map(|r| r.shard).collect();
    let same: Vec<bool> = runs.iter().map(|r| key(r) == key(&runs[0])).collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "tallies45.json")?;
    if out.join("tallies45.json").exists() {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds an evaluation; choose another --out",
            out.display()
        )));
    }
    let models = runs[0]
        .models
        .iter()
        .enumerate()
        .map(|(m, first)| {
            let mut chunks: Vec<(usize, Tally)> =
                runs.iter().flat_map(|r| r.models[m].chunks.clone()).collect();
            chunks.sort_by_key(|c| c.0);
            ModelTallies {
                chunks,
                seconds: runs.iter().map(|r| r.models[m].seconds).sum(),
                ..first.clone()
            }
        })
        .collect();
    std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, "create directory", e))?;
    EvalRun { shard: None, models }.write(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    /// The committed sample dataset and its val split.
    fn sample_val() -> (TrafficDataset, Vec<TrafficScene>) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample");
        let ds = TrafficDataset::open(&dir).unwrap();
        let scenes = ds.load_split("val").unwrap();
        (ds, scenes)
    }

    #[test]
    fn collision_tests_flag_a_car_moved_off_the_road_or_onto_another() {
        let (ds, scenes) = sample_val();
        let cfg = StriveConfig::preset(Preset::Small);
        let batch = Batch::new(&[&scenes[0]], &ds, &cfg).unwrap();
        let recorded = collisions(&batch, &batch.future_states);
        let valid = (0..batch.n).filter(|&i| batch.is_valid(0, i)).count();
        assert_eq!(recorded.len(), valid);
        assert!(recorded.iter().all(|c| !c.vehicle), "recorded traffic does not crash");
        assert!(valid >= 3);
        // the ego 200 m to its left: off the road; vehicle 1 on vehicle 2's recorded track
        let mut moved = batch.future_states.clone();
        for s in &mut moved[0][0] {
            s[1] += 200.0;
        }
        moved[0][1] = moved[0][2].clone();
        let c = collisions(&batch, &moved);
        assert!(c[0].env && !recorded[0].env, "a box 200 m off its lane is off the road");
        assert!(c[1].vehicle && c[2].vehicle, "two cars on one track collide");
        assert!(!c[0].vehicle, "the ego, far away, hits nobody");
    }

    #[test]
    fn a_turn_is_a_recorded_heading_change_of_more_than_20_degrees() {
        let (ds, scenes) = sample_val();
        let cfg = StriveConfig::preset(Preset::Small);
        let mut batch = Batch::new(&[&scenes[0]], &ds, &cfg).unwrap();
        let straight = turning_agents(&batch);
        assert_eq!(straight.len(), collisions(&batch, &batch.future_states).len());
        // vehicle 1's future turned by 30 degrees at its end, and vehicle 2's by 10
        let (future, past) = (batch.future - 1, batch.past - 1);
        for (i, degrees) in [(1, 30.0f64), (2, 10.0)] {
            batch.future_states[0][i][future][2] =
                batch.past_states[0][i][past][2] + degrees.to_radians();
        }
        let turned = turning_agents(&batch);
        assert!(turned[1] && !turned[2]);
        assert_eq!(turned[0], straight[0]);
    }

    #[test]
    fn sideways_shifts_move_left_of_the_heading_and_leave_the_road_more_as_they_grow() {
        let st =
            vec![vec![vec![[1.0, 2.0, 0.0, 3.0], [1.0, 2.0, std::f64::consts::FRAC_PI_2, 3.0]]]];
        let m = shifted_sideways(&st, 0.5);
        let close = |a: [f64; 4], b: [f64; 4]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(m[0][0][0], [1.0, 2.5, 0.0, 3.0]), "{:?}", m[0][0][0]);
        assert!(
            close(m[0][0][1], [0.5, 2.0, std::f64::consts::FRAC_PI_2, 3.0]),
            "{:?}",
            m[0][0][1]
        );
        // on real lanes: few recorded cars leave the road unshifted, more at 0.5 m, more still
        // at 1 m (a car 1.8 m wide in a 3.2 m lane has 0.7 m on each side)
        let (ds, scenes) = sample_val();
        let refs: Vec<&TrafficScene> = scenes.iter().take(8).collect();
        let cfg = StriveConfig::preset(Preset::Small);
        let batch = Batch::new(&refs, &ds, &cfg).unwrap();
        let off = |d: f64| off_road_count(&batch, &shifted_sideways(&batch.future_states, d));
        let agents = collisions(&batch, &batch.future_states).len();
        let (none, half, one) = (2 * off(0.0), off(0.5) + off(-0.5), off(1.0) + off(-1.0));
        assert!(none <= agents / 5 && none < half && half < one, "{none} < {half} < {one}");
    }
}
