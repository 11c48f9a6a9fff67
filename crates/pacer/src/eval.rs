//! Table 5.3's metrics on procedural paths: fail rate, trajectory following error and
//! discriminator reward, from per-episode tallies so that shards merge into the one run.
//!
//! Episode `k` draws its start and path from `Rng::for_item(seed, "eval/episode{k}")`; a shard
//! `I/N` runs the episodes `k` with `k mod N = I`.

use std::path::Path;

use motionkit_base::{Rng, Shard};
use serde::{Deserialize, Serialize};

use crate::env::World;
use crate::follow::{Controller, random_start, walk};
use crate::trajectory::TrajectoryConfig;
use crate::{Error, Result};

/// What an evaluation runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    pub episodes: usize,
    pub speed_min: f64,
    pub speed_max: f64,
    pub seed: u64,
}

/// One episode's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTally {
    pub episode: usize,
    pub steps: usize,
    pub failed: bool,
    /// Sums over the episode's steps.
    pub following_error_sum: f64,
    pub disc_reward_sum: f64,
    pub path_speed: f64,
}

/// `eval.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    /// What was evaluated (the checkpoint and the body), for the table's caption.
    pub what: String,
    pub options: EvalOptions,
    /// `I/N` for a shard, `None` for a whole run.
    pub shard: Option<String>,
    pub episodes: usize,
    pub fail_rate: f64,
    pub following_error_m: f64,
    pub disc_reward: f64,
    pub speed_range: [f64; 2],
    pub tallies: Vec<EpisodeTally>,
}

/// Run the shard's episodes.
pub fn run(
    world: &World,
    controller: &Controller,
    options: &EvalOptions,
    shard: Shard,
) -> Result<Vec<EpisodeTally>> {
    if options.episodes == 0 {
        return Err(Error::invalid("--episodes", "expected at least one episode"));
    }
    if !(0.0 <= options.speed_min && options.speed_min <= options.speed_max) {
        return Err(Error::invalid("--speed", "expected 0 <= min <= max"));
    }
    let paths = TrajectoryConfig {
        speed_min: options.speed_min,
        speed_max: options.speed_max,
        ..world.config.trajectory.clone()
    };
    let steps = world.config.episode_steps;
    let episodes: Vec<usize> = shard.select(0..options.episodes);
    use rayon::prelude::*;
    episodes
        .par_iter()
        .map(|&k| {
            let mut rng = Rng::for_item(options.seed, &format!("eval/episode{k}"));
            let start = random_start(world, &mut rng);
            let path = paths.generate([0.0, 0.0], &mut rng);
            let w = walk(world, controller, &path, start, steps, options.seed)?;
            Ok(EpisodeTally {
                episode: k,
                steps: w.summary.frames,
                failed: w.summary.fell,
                following_error_sum: w.summary.following_error_m * w.summary.frames as f64,
                disc_reward_sum: w.summary.disc_reward * w.summary.frames as f64,
                path_speed: w.summary.path_speed_m_s,
            })
        })
        .collect()
}

/// The table of a set of tallies (in episode order).
pub fn report(
    what: &str,
    options: &EvalOptions,
    shard: Option<String>,
    mut tallies: Vec<EpisodeTally>,
) -> EvalReport {
    tallies.sort_by_key(|t| t.episode);
    let steps: usize = tallies.iter().map(|t| t.steps).sum();
    let n = tallies.len().max(1) as f64;
    EvalReport {
        what: what.to_string(),
        options: options.clone(),
        shard,
        episodes: tallies.len(),
        fail_rate: tallies.iter().filter(|t| t.failed).count() as f64 / n,
        following_error_m: tallies.iter().map(|t| t.following_error_sum).sum::<f64>()
            / steps.max(1) as f64,
        disc_reward: tallies.iter().map(|t| t.disc_reward_sum).sum::<f64>() / steps.max(1) as f64,
        speed_range: [options.speed_min, options.speed_max],
        tallies,
    }
}

/// `eval.md`: the table beside the thesis's Table 5.3 row for flat ground.
pub fn markdown(r: &EvalReport) -> String {
    let what = &r.what;
    format!(
        "# PACER evaluation (Table 5.3 metrics)\n\n{what}\n\n{} episodes of 10 s on procedural paths at {:.1}-{:.1} m/s, flat ground, seed {}.\n\n\
         | | fail rate | following error (m) | discriminator reward |\n|---|---|---|---|\n\
         | motionkit | {:.3} | {:.3} | {:.3} |\n\
         | thesis, Table 5.3 (random terrain, procedural paths) | 0.133 | 0.680 | 1.950 |\n\n\
         Fail: a fall (non-foot bodies pressing the ground over 50 N), straying over 4 m from the path, or a bad number in the simulation. \
         Following error: mean root distance to the path point of the moment over all steps. Discriminator reward: `-log(1 - sigmoid(D)) * 2` per step. \
         The thesis's rows are on its terrain with a model trained about a billion steps; these are on flat ground.\n",
        r.episodes,
        r.speed_range[0],
        r.speed_range[1],
        r.options.seed,
        r.fail_rate,
        r.following_error_m,
        r.disc_reward
    )
}

/// Read the `eval.json` of a shard directory.
pub fn read_report(dir: &Path) -> Result<EvalReport> {
    let path = dir.join("eval.json");
    let text = motionkit_base::fs::read_text(&path)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::invalid(path.display(), format!("not a PACER eval.json: {e}")))
}

/// Write `eval.json` and `eval.md` of a report into `out`.
pub fn write(out: &Path, r: &EvalReport) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, "create", e))?;
    let json = serde_json::to_string_pretty(r).map_err(|e| Error::Encode(e.to_string()))?;
    motionkit_base::fs::write_atomic(&out.join("eval.json"), json.as_bytes())?;
    motionkit_base::fs::write_atomic(&out.join("eval.md"), markdown(r).as_bytes())
}

/// Whether `dir` holds a PACER evaluation.
pub fn is_eval_dir(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join("eval.json"))
        .is_ok_and(|t| t.contains("\"disc_reward\"") && t.contains("\"tallies\""))
}

/// Merge the shard directories of one evaluation into what the whole run writes.
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> Result<EvalReport> {
    let reports = dirs.iter().map(|d| read_report(d)).collect::<Result<Vec<_>>>()?;
    let shards = reports
        .iter()
        .zip(dirs)
        .map(|(r, d)| {
            r.shard
                .as_deref()
                .map(|s| {
                    s.parse::<Shard>().map_err(|e| {
                        Error::invalid(d.join("eval.json").display(), format!("shard: {e}"))
                    })
                })
                .transpose()
        })
        .collect::<Result<Vec<_>>>()?;
    let same: Vec<bool> = reports
        .iter()
        .map(|r| r.options == reports[0].options && r.what == reports[0].what)
        .collect();
    let order = motionkit_base::shard::in_shard_order(dirs, &shards, &same, "eval.json")?;
    if out.join("eval.json").exists() {
        return Err(Error::invalid(out.display(), "holds an evaluation already"));
    }
    let tallies = order.iter().flat_map(|&i| reports[i].tallies.clone()).collect();
    let r = report(&reports[0].what, &reports[0].options, None, tallies);
    write(out, &r)?;
    Ok(r)
}
