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

/// Evaluate one method on the test clips.
pub fn evaluate(
    model: &Humor,
    method: Method,
    body: &BodyTensors,
    clips: &[Clip],
    cfg: &EvalConfig,
    device: &Device,
) -> Result<Row> {
    let feedback =
        if method == Method::HumorQual { Feedback::BodyModel } else { Feedback::Decoded };
    let horizon = (cfg.predict_seconds * FPS).round() as usize;
    let n = cfg.samples;
    let (mut ade_sum, mut fde_sum, mut windows) = (0.0, 0.0, 0usize);
    let (mut contact_hits, mut contact_total) = (0.0, 0.0);
    for clip in clips {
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
            ade_sum += ade[best];
            fde_sum += mean_joint_distance(&joints[horizon - 1][best], &truth[horizon - 1]);
            if !r.contacts.is_empty() {
                for (t, c) in r.contacts.iter().enumerate() {
                    let p = to_vec_f64(c.clone().narrow(0, best, 1));
                    for k in 0..9 {
                        let predicted = if p[k] > 0.5 { 1.0 } else { 0.0 };
                        contact_hits +=
                            if predicted == clip.contacts[start + t + 1][k] { 1.0 } else { 0.0 };
                        contact_total += 1.0;
                    }
                }
            }
            windows += 1;
            start += cfg.stride;
        }
    }
    let apd = diversity(model, feedback, body, clips, cfg, device);
    let w = windows.max(1) as f64;
    Ok(Row {
        method,
        contact: (contact_total > 0.0).then(|| contact_hits / contact_total),
        ade_cm: 100.0 * ade_sum / w,
        fde_cm: 100.0 * fde_sum / w,
        apd_cm: 100.0 * apd,
    })
}

/// Mean over clips of the average pairwise joint distance of 5 s samples (m).
fn diversity(
    model: &Humor,
    feedback: Feedback,
    body: &BodyTensors,
    clips: &[Clip],
    cfg: &EvalConfig,
    device: &Device,
) -> f64 {
    let steps = (cfg.diversity_seconds * FPS).round() as usize;
    let n = cfg.samples;
    let mut total = 0.0;
    for clip in clips {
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
                sum += (0..steps)
                    .map(|t| mean_joint_distance(&joints[t][i], &joints[t][j]))
                    .sum::<f64>()
                    / steps as f64;
                pairs += 1;
            }
        }
        total += sum / pairs.max(1) as f64;
    }
    total / clips.len().max(1) as f64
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
