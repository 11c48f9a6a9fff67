//! Agent-centric samples: ego and neighbour histories, local map crop and future states/actions,
//! all in the ego frame at the current time; batching into tensors.

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::rng::Rng;
use motionkit_data::Scene;
use motionkit_geometry::{Se2, wrap_angle};

use crate::config::{ContextDropout, Dropped, FeatureConfig, Normalization};

/// Where a sample comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRef {
    pub scene: usize,
    pub agent: usize,
    /// Current frame.
    pub t: usize,
}

/// Features of one agent at one time, in its local frame (origin at its position, +x along its
/// heading).
#[derive(Clone, Debug)]
pub struct Sample {
    pub at: SampleRef,
    /// Ego pose in the world at `t`.
    pub pose: Se2,
    /// Speed at `t` (the local state is `(0, 0, speed, 0)`).
    pub speed: f64,
    pub radius: f64,
    pub ego_hist: Vec<f32>,
    pub neigh_hist: Vec<f32>,
    pub neigh_mask: Vec<f32>,
    /// Occupancy crop (1 obstacle, 0 free), row 0 at local +y; `None` if the scene has no map.
    pub map: Option<Vec<f32>>,
    /// Ground-truth future `(x, y, speed, yaw)` per step and actions `(acc, yaw rate)`, if known.
    pub fut_states: Option<Vec<f32>>,
    pub fut_actions: Option<Vec<f32>>,
}

/// All `(scene, agent, t)` with a full history window start, a present current frame and a full
/// future (for training), every `stride` frames.
pub fn training_refs(scenes: &[Scene], cfg: &FeatureConfig, stride: usize) -> Vec<SampleRef> {
    let mut v = Vec::new();
    for (si, s) in scenes.iter().enumerate() {
        for (ai, a) in s.agents.iter().enumerate() {
            let lo = a.first_frame + cfg.history - 1;
            let hi = a.end_frame().saturating_sub(cfg.horizon + 1);
            let mut t = lo;
            while t <= hi && t + cfg.horizon < a.end_frame() {
                v.push(SampleRef { scene: si, agent: ai, t });
                t += stride.max(1);
            }
        }
    }
    v
}

fn hist_feats(
    out: &mut [f32],
    states: &[[f64; 4]],
    first: usize,
    frames: std::ops::Range<usize>,
    pose: &Se2,
    size: f64,
) {
    for (k, f) in frames.enumerate() {
        let o = &mut out[k * FeatureConfig::HIST_FEATS..(k + 1) * FeatureConfig::HIST_FEATS];
        if f < first || f - first >= states.len() {
            o.fill(0.0);
            continue;
        }
        let s = states[f - first];
        let p = pose.apply_inv([s[0], s[1]]);
        let h = wrap_angle(s[2] - pose.theta);
        o.copy_from_slice(&[
            p[0] as f32,
            p[1] as f32,
            h.cos() as f32,
            h.sin() as f32,
            s[3] as f32,
            size as f32,
            size as f32,
            1.0,
        ]);
    }
}

/// Extract the sample of `r` (future included when the track covers it).
pub fn extract(scenes: &[Scene], r: SampleRef, cfg: &FeatureConfig) -> Sample {
    let s = &scenes[r.scene];
    let a = &s.agents[r.agent];
    let states = a.states(s.dt);
    let cur = states[r.t - a.first_frame];
    let pose = Se2::new(cur[0], cur[1], cur[2]);
    let hf = FeatureConfig::HIST_FEATS;
    let h = cfg.history;
    let frames = (r.t + 1).saturating_sub(h)..r.t + 1;
    let pad = h - frames.len();
    let mut ego_hist = vec![0f32; h * hf];
    hist_feats(
        &mut ego_hist[pad * hf..],
        &states,
        a.first_frame,
        frames.clone(),
        &pose,
        2.0 * a.radius,
    );
    // neighbours present at t, nearest first
    let mut near: Vec<(f64, usize)> = s
        .agents
        .iter()
        .enumerate()
        .filter(|(j, b)| *j != r.agent && b.at(r.t).is_some())
        .map(|(j, b)| {
            let p = b.at(r.t).unwrap();
            (((p[0] - cur[0]).powi(2) + (p[1] - cur[1]).powi(2)).sqrt(), j)
        })
        .collect();
    near.sort_by(|x, y| x.0.total_cmp(&y.0));
    near.truncate(cfg.max_neighbors);
    let mut neigh_hist = vec![0f32; cfg.max_neighbors * h * hf];
    let mut neigh_mask = vec![0f32; cfg.max_neighbors];
    for (n, &(_, j)) in near.iter().enumerate() {
        let b = &s.agents[j];
        let st = b.states(s.dt);
        let o = &mut neigh_hist[n * h * hf..(n + 1) * h * hf];
        hist_feats(&mut o[pad * hf..], &st, b.first_frame, frames.clone(), &pose, 2.0 * b.radius);
        neigh_mask[n] = 1.0;
    }
    let map = s.map.as_ref().map(|m| {
        let p = cfg.crop_px;
        let half = p as f64 / 2.0;
        let mut v = vec![0f32; p * p];
        for row in 0..p {
            for col in 0..p {
                let local = [
                    (col as f64 + 0.5 - half) * cfg.crop_res,
                    (half - row as f64 - 0.5) * cfg.crop_res,
                ];
                if m.blocked(pose.apply(local)) {
                    v[row * p + col] = 1.0;
                }
            }
        }
        v
    });
    let (fut_states, fut_actions) = if r.t + cfg.horizon < a.end_frame() {
        let mut fs = Vec::with_capacity(cfg.horizon * 4);
        let mut fa = Vec::with_capacity(cfg.horizon * 2);
        for i in 1..=cfg.horizon {
            let st = states[r.t + i - a.first_frame];
            let pr = states[r.t + i - 1 - a.first_frame];
            let p = pose.apply_inv([st[0], st[1]]);
            fs.extend_from_slice(&[
                p[0] as f32,
                p[1] as f32,
                st[3] as f32,
                (st[2] - pose.theta) as f32,
            ]);
            fa.extend_from_slice(&[
                ((st[3] - pr[3]) / s.dt) as f32,
                ((st[2] - pr[2]) / s.dt) as f32,
            ]);
        }
        (Some(fs), Some(fa))
    } else {
        (None, None)
    };
    Sample {
        at: r,
        pose,
        speed: cur[3],
        radius: a.radius,
        ego_hist,
        neigh_hist,
        neigh_mask,
        map,
        fut_states,
        fut_actions,
    }
}

/// Mean and standard deviation of future states and actions over samples.
pub fn compute_normalization(samples: &[Sample]) -> Normalization {
    let mut n = Normalization::default();
    let mut count = 0.0;
    let (mut s1, mut s2) = ([0.0; 6], [0.0; 6]);
    for s in samples {
        let (Some(fs), Some(fa)) = (&s.fut_states, &s.fut_actions) else { continue };
        for i in 0..fs.len() / 4 {
            for c in 0..4 {
                let v = fs[i * 4 + c] as f64;
                s1[c] += v;
                s2[c] += v * v;
            }
            for c in 0..2 {
                let v = fa[i * 2 + c] as f64;
                s1[4 + c] += v;
                s2[4 + c] += v * v;
            }
            count += 1.0;
        }
    }
    if count > 0.0 {
        for c in 0..6 {
            let m = s1[c] / count;
            let sd = (s2[c] / count - m * m).max(1e-6).sqrt();
            if c < 4 {
                n.state_mean[c] = m;
                n.state_std[c] = sd;
            } else {
                n.action_mean[c - 4] = m;
                n.action_std[c - 4] = sd;
            }
        }
    }
    n
}

/// Conditioning of a batch.
#[derive(Clone, Debug)]
pub struct Cond {
    /// `[B, history * 8]`
    pub ego_hist: Tensor<2>,
    /// `[B * max_neighbors, history * 8]`
    pub neigh_hist: Tensor<2>,
    /// `[B, max_neighbors]`, 1 where a neighbour exists (and is not dropped).
    pub neigh_mask: Tensor<2>,
    /// `[B, 1, crop, crop]`, 0.5 where unknown or dropped.
    pub map: Tensor<4>,
    /// `[B, 4]` current local state `(0, 0, speed, 0)`.
    pub cur: Tensor<2>,
}

impl Cond {
    /// The same batch with map and neighbours removed (the unconditional branch of classifier-free
    /// sampling).
    pub fn unconditional(&self) -> Cond {
        Cond {
            ego_hist: self.ego_hist.clone(),
            neigh_hist: self.neigh_hist.clone(),
            neigh_mask: self.neigh_mask.zeros_like(),
            map: self.map.ones_like() * 0.5,
            cur: self.cur.clone(),
        }
    }

    /// Repeat every row `n` times (`[a, a, ..., b, b, ...]`), for drawing several samples per
    /// agent.
    pub fn repeat_each(&self, n: usize) -> Cond {
        fn rep<const D: usize>(t: &Tensor<D>, n: usize, group: usize) -> Tensor<D> {
            // rows come in groups of `group` per item: [B*group, ...] -> [B*n*group, ...]
            let dims = t.dims();
            let b = dims[0] / group;
            let flat: usize = dims[1..].iter().product();
            let x = t.clone().reshape([b, 1, group * flat]).repeat_dim(1, n);
            let mut out = dims;
            out[0] = b * n * group;
            x.reshape(out)
        }
        let k = self.neigh_mask.dims()[1];
        Cond {
            ego_hist: rep(&self.ego_hist, n, 1),
            neigh_hist: rep(&self.neigh_hist, n, k),
            neigh_mask: rep(&self.neigh_mask, n, 1),
            map: rep(&self.map, n, 1),
            cur: rep(&self.cur, n, 1),
        }
    }
}

/// Ground-truth targets of a batch.
#[derive(Clone, Debug)]
pub struct Target {
    /// `[B, T, 4]` local `(x, y, speed, yaw)`.
    pub states: Tensor<3>,
    /// `[B, T, 2]` `(acc, yaw rate)`.
    pub actions: Tensor<3>,
    /// Per sample: whether its map crop reached the model (the scene has a map and dropout
    /// kept it), for the obstacle term of the training loss.
    pub map_seen: Vec<bool>,
    /// Per sample: the agent's radius (m).
    pub radius: Vec<f32>,
}

/// Stack samples into tensors; with `dropout`, drop map and neighbours per sample with its
/// probabilities, drawing from its stream (classifier-free training).
pub fn collate(
    samples: &[Sample],
    cfg: &FeatureConfig,
    device: &Device,
    mut dropout: Option<(&mut Rng, &ContextDropout)>,
) -> (Cond, Option<Target>) {
    let b = samples.len();
    let (h, hf, k, p, t) =
        (cfg.history, FeatureConfig::HIST_FEATS, cfg.max_neighbors, cfg.crop_px, cfg.horizon);
    let mut ego = Vec::with_capacity(b * h * hf);
    let mut neigh = Vec::with_capacity(b * k * h * hf);
    let mut mask = Vec::with_capacity(b * k);
    let mut map = Vec::with_capacity(b * p * p);
    let mut cur = Vec::with_capacity(b * 4);
    let mut fs = Vec::with_capacity(b * t * 4);
    let mut fa = Vec::with_capacity(b * t * 2);
    let mut have_future = true;
    let mut map_seen = Vec::with_capacity(b);
    for s in samples {
        let Dropped { map: drop_map, neighbors: drop_neigh } = match dropout.as_mut() {
            Some((rng, p)) => p.draw(rng),
            None => Dropped::default(),
        };
        ego.extend_from_slice(&s.ego_hist);
        neigh.extend_from_slice(&s.neigh_hist);
        if drop_neigh {
            mask.extend(std::iter::repeat_n(0.0, k));
        } else {
            mask.extend_from_slice(&s.neigh_mask);
        }
        match (&s.map, drop_map) {
            (Some(m), false) => map.extend_from_slice(m),
            _ => map.extend(std::iter::repeat_n(0.5, p * p)),
        }
        map_seen.push(s.map.is_some() && !drop_map);
        cur.extend_from_slice(&[0.0, 0.0, s.speed as f32, 0.0]);
        match (&s.fut_states, &s.fut_actions) {
            (Some(a), Some(c)) => {
                fs.extend_from_slice(a);
                fa.extend_from_slice(c);
            }
            _ => have_future = false,
        }
    }
    let cond = Cond {
        ego_hist: tensor(ego, [b, h * hf], device),
        neigh_hist: tensor(neigh, [b * k, h * hf], device),
        neigh_mask: tensor(mask, [b, k], device),
        map: tensor(map, [b, 1, p, p], device),
        cur: tensor(cur, [b, 4], device),
    };
    let target = have_future.then(|| Target {
        states: tensor(fs, [b, t, 4], device),
        actions: tensor(fa, [b, t, 2], device),
        map_seen,
        radius: samples.iter().map(|s| s.radius as f32).collect(),
    });
    (cond, target)
}
