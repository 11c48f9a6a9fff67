//! Vehicle-centric samples of the traffic data: ego and neighbour histories, the heading-aligned
//! map crop and the future, all in the vehicle's frame at the current frame; ground-truth
//! actions; batching into tensors.
//!
//! Actions are `(a, k)`: acceleration and the bicycle model's steering state (`core::bicycle`),
//! one per future step. The rollout turns them into the bicycle's controls `(a, u)` with the
//! steering rate `u_t = (k_t - k_{t-1}) / dt` from the current steering state `k0`, so every
//! denoised trajectory is dynamically feasible by construction.

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::bicycle::{BikeState, BikeTensor, K_MAX, bicycle_states};
use motionkit_data::roadnet::{LAYERS, MapRaster};
use motionkit_data::traffic::TrafficScene;
use motionkit_geometry::{Se2, wrap_angle};

use crate::config::{FeatureConfig, Normalization};

/// One vehicle of one scene at a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRef {
    pub scene: usize,
    pub vehicle: usize,
    /// The current frame (the last history frame).
    pub frame: usize,
}

/// The features of a [`SampleRef`], in the vehicle's frame (origin at its centre, +x along its
/// heading).
#[derive(Clone, Debug)]
pub struct Sample {
    pub at: SampleRef,
    /// The vehicle's pose in the world at the current frame.
    pub pose: Se2,
    pub speed: f64,
    /// Steering state at the current frame, from the last history step.
    pub steer: f64,
    pub length: f64,
    pub width: f64,
    /// `[past * HIST_FEATS]`, oldest first.
    pub ego_hist: Vec<f32>,
    /// `[max_neighbors * past * HIST_FEATS]`, nearest first.
    pub neigh_hist: Vec<f32>,
    pub neigh_mask: Vec<f32>,
    /// `[LAYERS, crop_px, crop_px]` (see `MapRaster::crop`).
    pub map: Vec<f32>,
    /// `[future * 4]` local `(x, y, h, s)` and `[future * 2]` actions, when the scene holds the
    /// future.
    pub future: Option<(Vec<f32>, Vec<f32>)>,
}

/// Every vehicle of every scene at the scenes' current frame (`past - 1`).
pub fn scene_refs(scenes: &[TrafficScene]) -> Vec<SampleRef> {
    let mut v = Vec::new();
    for (si, s) in scenes.iter().enumerate() {
        for vi in 0..s.vehicles.len() {
            v.push(SampleRef { scene: si, vehicle: vi, frame: s.past - 1 });
        }
    }
    v
}

fn hist_feats(
    out: &mut [f32],
    states: &[[f64; 4]],
    frames: std::ops::Range<usize>,
    pose: &Se2,
    lw: [f64; 2],
) {
    let hf = FeatureConfig::HIST_FEATS;
    for (k, f) in frames.enumerate() {
        let s = states[f];
        let p = pose.apply_inv([s[0], s[1]]);
        let h = wrap_angle(s[2] - pose.theta);
        out[k * hf..(k + 1) * hf].copy_from_slice(&[
            p[0] as f32,
            p[1] as f32,
            h.cos() as f32,
            h.sin() as f32,
            s[3] as f32,
            lw[0] as f32,
            lw[1] as f32,
            1.0,
        ]);
    }
}

/// Steering state that turns heading `h0` into `h1` in one step at speed `s` (host twin of the
/// rollout's integration).
fn steer_between(h0: f64, h1: f64, speed: f64, length: f64, dt: f64) -> f64 {
    BikeState::k_from_yaw(wrap_angle(h1 - h0), speed, length, dt)
}

/// Extract the sample of `r` from its scene (`scenes[r.scene]`) on `map`.
pub fn extract(scene: &TrafficScene, map: &MapRaster, r: SampleRef, cfg: &FeatureConfig) -> Sample {
    let v = &scene.vehicles[r.vehicle];
    let c = r.frame;
    let cur = v.states[c];
    let pose = Se2::new(cur[0], cur[1], cur[2]);
    let (hf, p) = (FeatureConfig::HIST_FEATS, cfg.past);
    let first = (c + 1).saturating_sub(p);
    let pad = p - (c + 1 - first);
    let mut ego_hist = vec![0f32; p * hf];
    hist_feats(&mut ego_hist[pad * hf..], &v.states, first..c + 1, &pose, [v.length, v.width]);
    let steer = if c > 0 {
        let prev = v.states[c - 1];
        steer_between(prev[2], cur[2], prev[3], v.length, cfg.dt)
    } else {
        0.0
    };
    let mut near: Vec<(f64, usize)> = (0..scene.vehicles.len())
        .filter(|&j| j != r.vehicle)
        .map(|j| {
            let s = scene.vehicles[j].states[c];
            ((s[0] - cur[0]).hypot(s[1] - cur[1]), j)
        })
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    near.truncate(cfg.max_neighbors);
    let mut neigh_hist = vec![0f32; cfg.max_neighbors * p * hf];
    let mut neigh_mask = vec![0f32; cfg.max_neighbors];
    for (n, &(_, j)) in near.iter().enumerate() {
        let o = &mut neigh_hist[(n * p + pad) * hf..(n + 1) * p * hf];
        let b = &scene.vehicles[j];
        hist_feats(o, &b.states, first..c + 1, &pose, [b.length, b.width]);
        neigh_mask[n] = 1.0;
    }
    let plane = cfg.crop_px * cfg.crop_px;
    let mut crop = vec![0f32; LAYERS.len() * plane];
    map.crop(pose, cfg.crop_extent, cfg.crop_px, &mut crop);
    let future = (c + cfg.future < v.states.len()).then(|| {
        let mut states = Vec::with_capacity(cfg.future * 4);
        let mut actions = Vec::with_capacity(cfg.future * 2);
        for t in 0..cfg.future {
            let (a, b) = (v.states[c + t], v.states[c + t + 1]);
            let lp = pose.apply_inv([b[0], b[1]]);
            states.extend([lp[0], lp[1], wrap_angle(b[2] - pose.theta), b[3]].map(|x| x as f32));
            let acc = (b[3] - a[3]) / cfg.dt;
            let k = steer_between(a[2], b[2], a[3], v.length, cfg.dt);
            actions.extend([acc as f32, k as f32]);
        }
        (states, actions)
    });
    Sample {
        at: r,
        pose,
        speed: cur[3],
        steer,
        length: v.length,
        width: v.width,
        ego_hist,
        neigh_hist,
        neigh_mask,
        map: crop,
        future,
    }
}

/// Means and standard deviations of the future state features and actions of `samples`.
pub fn compute_normalization(samples: &[Sample]) -> Normalization {
    let mut states: Vec<[f64; 5]> = Vec::new();
    let mut actions: Vec<[f64; 2]> = Vec::new();
    for s in samples {
        let Some((st, ac)) = &s.future else { continue };
        for t in 0..st.len() / 4 {
            let h = st[t * 4 + 2] as f64;
            states.push([
                st[t * 4] as f64,
                st[t * 4 + 1] as f64,
                h.cos(),
                h.sin(),
                st[t * 4 + 3] as f64,
            ]);
            actions.push([ac[t * 2] as f64, ac[t * 2 + 1] as f64]);
        }
    }
    fn stats<const C: usize>(rows: &[[f64; C]], fallback: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = rows.len().max(1) as f64;
        let mean: Vec<f64> = (0..C).map(|c| rows.iter().map(|r| r[c]).sum::<f64>() / n).collect();
        let std = (0..C)
            .map(|c| {
                let v = rows.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f64>() / n;
                if v.sqrt() > 1e-3 { v.sqrt() } else { fallback[c] }
            })
            .collect();
        (mean, std)
    }
    let d = Normalization::default();
    let (state_mean, state_std) = stats(&states, &d.state_std);
    let (action_mean, action_std) = stats(&actions, &d.action_std);
    Normalization { state_mean, state_std, action_mean, action_std }
}

/// The current bicycle state of each row, for rollouts in the local frame.
#[derive(Clone, Debug)]
pub struct Current {
    /// `[B]` speed, steering state and vehicle length.
    pub speed: Tensor<1>,
    pub steer: Tensor<1>,
    pub length: Tensor<1>,
}

impl Current {
    pub fn detach(self) -> Current {
        Current {
            speed: self.speed.detach(),
            steer: self.steer.detach(),
            length: self.length.detach(),
        }
    }

    /// Roll actions `[B, T, 2]` `(a, k)` out from the origin of each row's frame: local states
    /// `[B, T, 4]` `(x, y, h, s)`.
    pub fn rollout(&self, actions: Tensor<3>, dt: f64) -> Tensor<3> {
        let [b, t, _] = actions.dims();
        let dev = actions.device();
        let acc = actions.clone().narrow(2, 0, 1);
        let k = actions.narrow(2, 1, 1).clamp(-K_MAX, K_MAX);
        let prev = Tensor::cat(
            vec![self.steer.clone().reshape([b, 1, 1]), k.clone().narrow(1, 0, t - 1)],
            1,
        );
        let u = (k - prev) / dt;
        let zeros = Tensor::<1>::zeros([b], &dev);
        let init = BikeTensor {
            x: zeros.clone(),
            y: zeros.clone(),
            h: zeros,
            s: self.speed.clone(),
            k: self.steer.clone(),
        };
        bicycle_states(&init, Tensor::cat(vec![acc, u], 2), &self.length, dt)
    }
}

/// The conditioning of a batch.
#[derive(Clone, Debug)]
pub struct Cond {
    /// `[B, past * HIST_FEATS]`
    pub ego_hist: Tensor<2>,
    /// `[B * N, past * HIST_FEATS]`
    pub neigh_hist: Tensor<2>,
    /// `[B, N]`
    pub neigh_mask: Tensor<2>,
    /// `[B, LAYERS, P, P]`
    pub map: Tensor<4>,
    pub current: Current,
}

/// Ground truth of a batch: actions `[B, T, 2]` and local states `[B, T, 4]`.
#[derive(Clone, Debug)]
pub struct Target {
    pub actions: Tensor<3>,
    pub states: Tensor<3>,
}

/// Stack samples into tensors; the target when every sample has its future.
pub fn collate(samples: &[Sample], cfg: &FeatureConfig, device: &Device) -> (Cond, Option<Target>) {
    let b = samples.len();
    let (n, p, hf) = (cfg.max_neighbors, cfg.past, FeatureConfig::HIST_FEATS);
    let cat = |f: &dyn Fn(&Sample) -> &[f32]| -> Vec<f32> {
        samples.iter().flat_map(|s| f(s).iter().copied()).collect()
    };
    let row = |f: &dyn Fn(&Sample) -> f64| -> Tensor<1> {
        tensor(samples.iter().map(|s| f(s) as f32).collect(), [b], device)
    };
    let cond = Cond {
        ego_hist: tensor(cat(&|s| &s.ego_hist), [b, p * hf], device),
        neigh_hist: tensor(cat(&|s| &s.neigh_hist), [b * n, p * hf], device),
        neigh_mask: tensor(cat(&|s| &s.neigh_mask), [b, n], device),
        map: tensor(cat(&|s| &s.map), [b, LAYERS.len(), cfg.crop_px, cfg.crop_px], device),
        current: Current {
            speed: row(&|s| s.speed),
            steer: row(&|s| s.steer),
            length: row(&|s| s.length),
        },
    };
    let target = samples.iter().all(|s| s.future.is_some()).then(|| {
        let t = cfg.future;
        Target {
            states: tensor(cat(&|s| &s.future.as_ref().expect("future").0), [b, t, 4], device),
            actions: tensor(cat(&|s| &s.future.as_ref().expect("future").1), [b, t, 2], device),
        }
    });
    (cond, target)
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_core::backend::{cpu, to_vec};

    /// Ground-truth actions rolled out through the bicycle model reproduce the logged future of
    /// a turning, accelerating vehicle.
    #[test]
    fn ground_truth_actions_roll_out_to_the_logged_future() {
        let cfg = crate::CtgConfig::tiny().features;
        let (dt, length) = (cfg.dt, 4.5);
        let mut st = BikeState { x: 3.0, y: -2.0, h: 0.4, s: 6.0, k: 0.0 };
        let mut states = vec![st.xyhs()];
        for t in 0..cfg.past + cfg.future - 1 {
            st = st.step(0.5, if t < 6 { 0.05 } else { -0.04 }, length, dt);
            states.push(st.xyhs());
        }
        let scene = TrafficScene {
            id: "s".into(),
            map: "m".into(),
            dt,
            past: cfg.past,
            future: cfg.future,
            ego: 0,
            vehicles: vec![motionkit_data::traffic::Vehicle {
                id: "v".into(),
                class: motionkit_data::traffic::VehicleClass::Car,
                length,
                width: 1.8,
                states,
            }],
        };
        let grid = motionkit_geometry::raster::Grid::covering([-10.0, -10.0], [100.0, 100.0], 1.0);
        let raster = MapRaster { grid, data: vec![0; grid.width * grid.height] };
        let s = extract(&scene, &raster, scene_refs(std::slice::from_ref(&scene))[0], &cfg);
        let (cond, target) = collate(&[s], &cfg, &cpu());
        let target = target.unwrap();
        let rolled = to_vec(cond.current.rollout(target.actions, dt));
        let want = to_vec(target.states);
        for (a, b) in rolled.iter().zip(&want) {
            assert!((a - b).abs() < 2e-3, "{rolled:?}\n{want:?}");
        }
    }
}
