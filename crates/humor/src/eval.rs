//! Table 2.1: the prior as a generative model on held-out clips. Future prediction: from the
//! first frame of each 2 s test window, 50 samples; the sample of lowest ADE is the prediction
//! (ADE, FDE in cm on the 22 joints; contact accuracy of its contacts). Diversity: 50 samples
//! of 5 s from each test clip's first frame; APD = mean joint distance over all sample pairs.

use std::path::Path;

use motionkit_body::BodyTensors;
use motionkit_core::backend::{Device, Tensor, tensor_f64, to_vec_f64};
use motionkit_core::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::data::Clip;
use crate::data::clip::FPS;
use crate::model::Humor;
use crate::sample::{Feedback, rollout};
use crate::state::{JOINTS, clip_states};

/// Which row of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Mvae,
    Humor,
    HumorQual,
}

impl Method {
    pub fn label(self) -> &'static str {
        match self {
            Method::Mvae => "MVAE",
            Method::Humor => "HuMoR",
            Method::HumorQual => "HuMoR (Qual)",
        }
    }
    /// The thesis's row (contact, ADE, FDE, APD) on AMASS.
    pub fn thesis(self) -> (Option<f64>, f64, f64, f64) {
        match self {
            Method::Mvae => (None, 25.8, 50.6, 85.4),
            Method::Humor => (Some(0.88), 21.5, 42.1, 94.9),
            Method::HumorQual => (Some(0.88), 22.0, 46.3, 100.0),
        }
    }
}

/// One row of `table21.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub method: Method,
    pub contact: Option<f64>,
    pub ade_cm: f64,
    pub fde_cm: f64,
    pub apd_cm: f64,
}

#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub samples: usize,
    pub predict_seconds: f64,
    pub diversity_seconds: f64,
    /// Frames between the starts of prediction windows.
    pub stride: usize,
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            samples: 50,
            predict_seconds: 2.0,
            diversity_seconds: 5.0,
            stride: 30,
            seed: 0,
        }
    }
}

/// Joint positions `[steps][N][66]` of a rollout (the start excluded).
fn joints_of(states: &[Tensor<2>]) -> Vec<Vec<Vec<f64>>> {
    states[1..]
        .iter()
        .map(|s| {
            let v = to_vec_f64(s.clone().narrow(1, JOINTS, 66));
            v.chunks_exact(66).map(|c| c.to_vec()).collect()
        })
        .collect()
}

fn mean_joint_distance(a: &[f64], b: &[f64]) -> f64 {
    a.chunks_exact(3)
        .zip(b.chunks_exact(3))
        .map(|(p, q)| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / 22.0
}

/// Table 2.1's row of one method over `clips`.
pub fn evaluate(
    model: &Humor,
    method: Method,
    body: &BodyTensors,
    clips: &[Clip],
    cfg: &EvalConfig,
    device: &Device,
) -> Result<Row> {
    let tallies: Vec<ClipTally> =
        clips.iter().map(|c| tally_clip(model, method, body, c, cfg, device)).collect();
    Ok(row_of(method, &tallies))
}

/// One clip's sums for one method: prediction errors of its windows, contact agreement and
/// the average pairwise distance of its samples.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClipTally {
    pub ade_sum: f64,
    pub fde_sum: f64,
    pub windows: usize,
    pub contact_hits: f64,
    pub contact_total: f64,
    pub apd: f64,
}

/// The row from per-clip tallies, summed in clip order (`tallies.len()` clips).
pub fn row_of(method: Method, tallies: &[ClipTally]) -> Row {
    let mut t = ClipTally::default();
    for c in tallies {
        t.ade_sum += c.ade_sum;
        t.fde_sum += c.fde_sum;
        t.windows += c.windows;
        t.contact_hits += c.contact_hits;
        t.contact_total += c.contact_total;
        t.apd += c.apd;
    }
    let w = t.windows.max(1) as f64;
    Row {
        method,
        contact: (t.contact_total > 0.0).then(|| t.contact_hits / t.contact_total),
        ade_cm: 100.0 * t.ade_sum / w,
        fde_cm: 100.0 * t.fde_sum / w,
        apd_cm: 100.0 * t.apd / tallies.len().max(1) as f64,
    }
}

/// Best-of-N prediction over the clip's windows, and the diversity of its samples; every draw
/// from the seed and the clip's name.
pub fn tally_clip(
    model: &Humor,
    method: Method,
    body: &BodyTensors,
    clip: &Clip,
    cfg: &EvalConfig,
    device: &Device,
) -> ClipTally {
    let feedback =
        if method == Method::HumorQual { Feedback::BodyModel } else { Feedback::Decoded };
    let horizon = (cfg.predict_seconds * FPS).round() as usize;
    let n = cfg.samples;
    let mut t = ClipTally::default();
    let betas = tensor_f64(
        clip.betas.iter().cycle().take(n * clip.betas.len()).copied().collect(),
        [n, clip.betas.len()],
        device,
    );
    let mut start = 0;
    while start + horizon < clip.frames() {
        let mut rng = Rng::for_item(cfg.seed, &format!("predict:{}:{start}", clip.name));
        let x0 = clip_states(clip, start, 1, device).repeat_dim(0, n);
        let r = rollout(model, body, x0, betas.clone(), horizon, feedback, &mut rng);
        let joints = joints_of(&r.states);
        let truth: Vec<Vec<f64>> = (1..=horizon)
            .map(|k| clip.joints[start + k].iter().flatten().copied().collect())
            .collect();
        let ade: Vec<f64> = (0..n)
            .map(|i| {
                (0..horizon).map(|t| mean_joint_distance(&joints[t][i], &truth[t])).sum::<f64>()
                    / horizon as f64
            })
            .collect();
        let best = (0..n).min_by(|&a, &b| ade[a].total_cmp(&ade[b])).expect("samples");
        t.ade_sum += ade[best];
        t.fde_sum += mean_joint_distance(&joints[horizon - 1][best], &truth[horizon - 1]);
        for (f, c) in r.contacts.iter().enumerate() {
            let p = to_vec_f64(c.clone().narrow(0, best, 1));
            for k in 0..9 {
                let predicted = if p[k] > 0.5 { 1.0 } else { 0.0 };
                t.contact_hits +=
                    if predicted == clip.contacts[start + f + 1][k] { 1.0 } else { 0.0 };
                t.contact_total += 1.0;
            }
        }
        t.windows += 1;
        start += cfg.stride;
    }
    t.apd = diversity(model, feedback, body, clip, cfg, device);
    t
}

/// The average pairwise joint distance of 5 s samples from the clip's first frame (m).
fn diversity(
    model: &Humor,
    feedback: Feedback,
    body: &BodyTensors,
    clip: &Clip,
    cfg: &EvalConfig,
    device: &Device,
) -> f64 {
    let steps = (cfg.diversity_seconds * FPS).round() as usize;
    let n = cfg.samples;
    let mut rng = Rng::for_item(cfg.seed, &format!("diversity:{}", clip.name));
    let betas = tensor_f64(
        clip.betas.iter().cycle().take(n * clip.betas.len()).copied().collect(),
        [n, clip.betas.len()],
        device,
    );
    let r = rollout(
        model,
        body,
        clip_states(clip, 0, 1, device).repeat_dim(0, n),
        betas,
        steps,
        feedback,
        &mut rng,
    );
    let joints = joints_of(&r.states);
    let (mut sum, mut pairs) = (0.0, 0usize);
    for i in 0..n {
        for j in i + 1..n {
            sum +=
                (0..steps).map(|t| mean_joint_distance(&joints[t][i], &joints[t][j])).sum::<f64>()
                    / steps as f64;
            pairs += 1;
        }
    }
    sum / pairs.max(1) as f64
}

/// What Table 2.1 is made of (`tallies21.json`): per method, per test clip (by its index in
/// the split) the sums of [`ClipTally`]; a sharded run holds its clips only, and the table sums
/// the clips in order, so merged shards give the table of one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PriorTally {
    pub note: String,
    pub clips_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<motionkit_base::Shard>,
    /// (method, [(clip index, tally)]).
    pub methods: Vec<(Method, Vec<(usize, ClipTally)>)>,
}

impl PriorTally {
    pub fn rows(&self) -> Result<Vec<Row>> {
        self.methods
            .iter()
            .map(|(m, clips)| {
                let mut clips: Vec<&(usize, ClipTally)> = clips.iter().collect();
                clips.sort_by_key(|c| c.0);
                if clips.iter().map(|c| c.0).ne(0..self.clips_total) {
                    return Err(crate::Error::Invalid(format!(
                        "Table 2.1 tallies of {} of {} clips for {} (a shard is missing or repeated)",
                        clips.len(),
                        self.clips_total,
                        m.label()
                    )));
                }
                let t: Vec<ClipTally> = clips.into_iter().map(|c| c.1.clone()).collect();
                Ok(row_of(*m, &t))
            })
            .collect()
    }

    pub fn load(dir: &Path) -> Result<PriorTally> {
        let path = dir.join("tallies21.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the tallies of `humor eval-prior`: {e}",
                path.display()
            ))
        })
    }

    /// Write `tallies21.json` and, for a whole run, `table21.md` and `table21.json`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, "create", e))?;
        let bytes = serde_json::to_vec(self).expect("tallies serialize");
        motionkit_base::fs::write_atomic(&dir.join("tallies21.json"), &bytes)?;
        if self.shard.is_none() {
            write_table(dir, &self.rows()?, &self.note)?;
        }
        Ok(())
    }
}

/// Merge the `tallies21.json` of the N shards of one `humor eval-prior --shard I/N` run.
pub fn merge_shards(dirs: &[std::path::PathBuf], dir: &Path) -> Result<PriorTally> {
    let tallies: Vec<PriorTally> =
        dirs.iter().map(|d| PriorTally::load(d)).collect::<Result<_>>()?;
    let first = &tallies[0];
    let methods = |t: &PriorTally| t.methods.iter().map(|m| m.0).collect::<Vec<_>>();
    let shards: Vec<Option<motionkit_base::Shard>> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies
        .iter()
        .map(|t| {
            t.note == first.note
                && t.clips_total == first.clips_total
                && methods(t) == methods(first)
        })
        .collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "tallies21.json")?;
    if dir.join("tallies21.json").exists() {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds an evaluation",
            dir.display()
        )));
    }
    let merged = PriorTally {
        shard: None,
        methods: first
            .methods
            .iter()
            .enumerate()
            .map(|(k, (m, _))| {
                let mut clips: Vec<(usize, ClipTally)> =
                    tallies.iter().flat_map(|t| t.methods[k].1.clone()).collect();
                clips.sort_by_key(|c| c.0);
                (*m, clips)
            })
            .collect(),
        ..first.clone()
    };
    merged.write(dir)?;
    Ok(merged)
}

/// `table21.md`: ours beside the thesis, with what the data and models were.
pub fn markdown(rows: &[Row], data_note: &str) -> String {
    let mut s = String::from("# Table 2.1: HuMoR as a generative model\n\n");
    s.push_str(&format!("{data_note}\n\n"));
    s.push_str("| Method | Contact (ours) | ADE cm (ours) | FDE cm (ours) | APD cm (ours) | Contact (thesis) | ADE (thesis) | FDE (thesis) | APD (thesis) |\n|---|---|---|---|---|---|---|---|---|\n");
    let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
    for r in rows {
        let (tc, ta, tf, tp) = r.method.thesis();
        s.push_str(&format!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {} | {ta} | {tf} | {tp} |\n",
            r.method.label(),
            f(r.contact, 2),
            r.ade_cm,
            r.fde_cm,
            r.apd_cm,
            f(tc, 2)
        ));
    }
    s
}

/// Write `table21.md` and `table21.json` into `out`.
pub fn write_table(out: &Path, rows: &[Row], data_note: &str) -> Result<()> {
    motionkit_base::fs::write_atomic(
        &out.join("table21.md"),
        markdown(rows, data_note).as_bytes(),
    )?;
    let json = serde_json::to_string_pretty(rows).expect("rows serialize");
    motionkit_base::fs::write_atomic(&out.join("table21.json"), json.as_bytes())
}
