//! Turning traffic scenes into padded scene batches for the traffic model ([`Batch`], on the
//! host) and those into device tensors ([`Inputs`]).
//!
//! Each scene is expressed in its own frame: origin at the ego's box centre at the last past
//! frame, +x along the ego's heading (`frames[b]` maps it back to the map). Vehicles beyond
//! `max_agents` (farthest from the ego) are dropped; shorter scenes are padded and masked.

use std::sync::Arc;

use motionkit_data::roadnet::LAYERS;
use motionkit_data::traffic::{TrafficDataset, TrafficMap, TrafficScene};
use motionkit_geometry::{Se2, wrap_angle};

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::rng::Rng;

use crate::config::{FUT_FEAT, PAST_FEAT, StriveConfig};
use motionkit_core::bicycle::{BikeState, BikeTensor, K_MAX};

/// A batch of scenes on the host.
#[derive(Clone)]
pub struct Batch {
    pub b: usize,
    pub n: usize,
    pub past: usize,
    pub future: usize,
    pub dt: f64,
    /// Scene frame -> map frame, per scene.
    pub frames: Vec<Se2>,
    pub maps: Vec<Arc<TrafficMap>>,
    /// Index into the original scene's `vehicles` per slot (`usize::MAX` for padding).
    pub slots: Vec<Vec<usize>>,
    /// `[B, N]` 1 for a real vehicle.
    pub valid: Vec<f32>,
    /// Slot of the ego in each scene (always 0).
    pub ego: usize,
    /// `[B, N, 2]` length, width (m).
    pub lw: Vec<f32>,
    /// `[B, N, 2]` class one-hot.
    pub class: Vec<f32>,
    /// `[B][N][past]` states `(x, y, h, s)` in the scene frame.
    pub past_states: Vec<Vec<Vec<[f64; 4]>>>,
    /// `[B][N][future]` recorded future states in the scene frame.
    pub future_states: Vec<Vec<Vec<[f64; 4]>>>,
    /// `[B * N, 3, S, S]` map crops around each vehicle at the last past frame.
    pub crops: Vec<f32>,
    pub ids: Vec<String>,
}

impl Batch {
    /// Build from scenes; `ds` provides the maps.
    pub fn new(
        scenes: &[&TrafficScene],
        ds: &TrafficDataset,
        cfg: &StriveConfig,
    ) -> motionkit_data::Result<Batch> {
        let maps =
            scenes.iter().map(|s| ds.map(&s.map)).collect::<motionkit_data::Result<Vec<_>>>()?;
        Ok(Self::with_maps(scenes, maps, cfg))
    }

    pub fn with_maps(
        scenes: &[&TrafficScene],
        maps: Vec<Arc<TrafficMap>>,
        cfg: &StriveConfig,
    ) -> Batch {
        let b = scenes.len();
        let past = scenes[0].past;
        let future = scenes[0].future;
        let mut slots = vec![];
        for s in scenes {
            let e = s.vehicles[s.ego].states[s.past - 1];
            let mut order: Vec<usize> = (0..s.vehicles.len()).filter(|&i| i != s.ego).collect();
            order.sort_by(|&a, &c| {
                let d = |i: usize| {
                    let p = s.vehicles[i].states[s.past - 1];
                    (p[0] - e[0]).hypot(p[1] - e[1])
                };
                d(a).total_cmp(&d(c)).then(a.cmp(&c))
            });
            let mut sl = vec![s.ego];
            sl.extend(order);
            sl.truncate(cfg.max_agents);
            slots.push(sl);
        }
        let n = slots.iter().map(|s| s.len()).max().unwrap_or(1);
        let crop = cfg.crop_px;
        let plane = 3 * crop * crop;
        let mut batch = Batch {
            b,
            n,
            past,
            future,
            dt: scenes[0].dt,
            frames: vec![],
            maps: maps.clone(),
            slots: vec![],
            valid: vec![0.0; b * n],
            ego: 0,
            lw: vec![0.0; b * n * 2],
            class: vec![0.0; b * n * 2],
            past_states: vec![],
            future_states: vec![],
            crops: vec![0.0; b * n * plane],
            ids: scenes.iter().map(|s| s.id.clone()).collect(),
        };
        for (bi, s) in scenes.iter().enumerate() {
            let e = s.vehicles[s.ego].states[s.past - 1];
            let frame = Se2::new(e[0], e[1], e[2]);
            let to_local = |st: &[f64; 4]| {
                let p = frame.apply_inv([st[0], st[1]]);
                [p[0], p[1], wrap_angle(st[2] - frame.theta), st[3]]
            };
            let mut ps = vec![vec![[0.0; 4]; past]; n];
            let mut fs = vec![vec![[0.0; 4]; future]; n];
            let mut sl = slots[bi].clone();
            for (k, &vi) in slots[bi].iter().enumerate() {
                let v = &s.vehicles[vi];
                let idx = bi * n + k;
                batch.valid[idx] = 1.0;
                batch.lw[idx * 2] = v.length as f32;
                batch.lw[idx * 2 + 1] = v.width as f32;
                let oh = v.class.one_hot();
                batch.class[idx * 2] = oh[0];
                batch.class[idx * 2 + 1] = oh[1];
                ps[k] = v.states[..past].iter().map(to_local).collect();
                fs[k] = v.states[past..].iter().map(to_local).collect();
                let last = v.states[past - 1];
                maps[bi].raster.crop(
                    Se2::new(last[0], last[1], last[2]),
                    cfg.crop_extent,
                    crop,
                    &mut batch.crops[idx * plane..(idx + 1) * plane],
                );
            }
            sl.resize(n, usize::MAX);
            batch.slots.push(sl);
            batch.frames.push(frame);
            batch.past_states.push(ps);
            batch.future_states.push(fs);
        }
        batch
    }

    pub fn is_valid(&self, b: usize, i: usize) -> bool {
        self.valid[b * self.n + i] > 0.0
    }

    pub fn length(&self, b: usize, i: usize) -> f64 {
        self.lw[(b * self.n + i) * 2] as f64
    }

    pub fn width(&self, b: usize, i: usize) -> f64 {
        self.lw[(b * self.n + i) * 2 + 1] as f64
    }

    /// Bicycle state at the last past frame (steering from the last heading change).
    pub fn init_state(&self, b: usize, i: usize) -> BikeState {
        let p = &self.past_states[b][i];
        let (a, c) = (p[self.past - 2], p[self.past - 1]);
        let k = if self.is_valid(b, i) {
            BikeState::k_from_yaw(
                wrap_angle(c[2] - a[2]),
                c[3],
                self.length(b, i).max(1.0),
                self.dt,
            )
        } else {
            0.0
        };
        BikeState { x: c[0], y: c[1], h: c[2], s: c[3].max(0.0), k }
    }

    /// Scene-frame states -> map-frame states.
    pub fn to_world(&self, b: usize, traj: &[[f64; 4]]) -> Vec<[f64; 4]> {
        let f = self.frames[b];
        traj.iter()
            .map(|s| {
                let p = f.apply([s[0], s[1]]);
                [p[0], p[1], wrap_angle(s[2] + f.theta), s[3]]
            })
            .collect()
    }

    /// Map-frame states -> scene-frame states.
    pub fn to_scene(&self, b: usize, traj: &[[f64; 4]]) -> Vec<[f64; 4]> {
        let f = self.frames[b];
        traj.iter()
            .map(|s| {
                let p = f.apply_inv([s[0], s[1]]);
                [p[0], p[1], wrap_angle(s[2] - f.theta), s[3]]
            })
            .collect()
    }
}

/// Each scene's map and frame on the host, with the batch's padding: what the decoder's
/// per-step map patch ([`crate::config::StepMapConfig`]) reads.
#[derive(Clone)]
pub struct SceneMaps {
    pub n: usize,
    /// Scene frame -> map frame, per scene.
    pub frames: Vec<Se2>,
    pub maps: Vec<Arc<TrafficMap>>,
    /// `[B * N]` 1 for a real vehicle.
    pub valid: Vec<f32>,
}

/// Map patches of a batch's vehicles ([`SceneMaps::patches`]).
pub struct Patches {
    /// `[B * N, layers, points]` bilinear reads.
    pub values: Vec<f32>,
    /// `[B * N, layers, points, 2]` their gradients with respect to each point's scene-frame
    /// position (per metre), when asked for.
    pub gradients: Option<Vec<f32>>,
}

impl SceneMaps {
    /// The map read at `points` (local to each vehicle) around scene-frame poses `x`, `y`,
    /// `h` (`[B * N]` each), with the gradients when `slopes`; padding rows are 0.
    pub fn patches(
        &self,
        x: &[f32],
        y: &[f32],
        h: &[f32],
        points: &[[f64; 2]],
        slopes: bool,
    ) -> Patches {
        let per = LAYERS.len() * points.len();
        let mut values = vec![0.0; x.len() * per];
        let mut gradients = slopes.then(|| vec![0.0; x.len() * per * 2]);
        for (row, value) in values.chunks_mut(per).enumerate() {
            if self.valid[row] == 0.0 {
                continue;
            }
            let b = row / self.n;
            let local = Se2::new(x[row] as f64, y[row] as f64, h[row] as f64);
            let pose = self.frames[b].compose(&local);
            let Some(all) = gradients.as_mut() else {
                self.maps[b].raster.patch(pose, points, value, None);
                continue;
            };
            let gradient = &mut all[row * per * 2..(row + 1) * per * 2];
            self.maps[b].raster.patch(pose, points, value, Some(&mut *gradient));
            // world gradients into the scene frame: p_world = R p_scene + t
            let (s, c) = self.frames[b].theta.sin_cos();
            let (s, c) = (s as f32, c as f32);
            for g in gradient.chunks_mut(2) {
                let (gx, gy) = (g[0], g[1]);
                g[0] = c * gx + s * gy;
                g[1] = -s * gx + c * gy;
            }
        }
        Patches { values, gradients }
    }
}

/// Device tensors of a [`Batch`].
#[derive(Clone)]
pub struct Inputs {
    pub b: usize,
    pub n: usize,
    pub past_feat: Tensor<3>,
    pub fut_feat: Tensor<3>,
    pub crops: Tensor<4>,
    pub class: Tensor<3>,
    pub lw: Tensor<3>,
    pub valid: Tensor<2>,
    pub adj: Tensor<3>,
    pub init: BikeTensor,
    /// `[B * N]` lengths used by the bicycle model (>= 1 m, padding included).
    pub length: Tensor<1>,
    /// `[B, N, T, 4]` recorded future `(x, y, cos h, sin h)` in the scene frame (m).
    pub future: Tensor<4>,
    pub dt: f64,
    pub maps: SceneMaps,
}

fn local_feats(states: &[[f64; 4]], origin: [f64; 4], cfg: &StriveConfig, out: &mut Vec<f32>) {
    let (c, s) = (origin[2].cos(), origin[2].sin());
    for st in states {
        let (dx, dy) = (st[0] - origin[0], st[1] - origin[1]);
        let dh = st[2] - origin[2];
        out.extend_from_slice(&[
            ((c * dx + s * dy) / cfg.pos_scale) as f32,
            ((-s * dx + c * dy) / cfg.pos_scale) as f32,
            dh.cos() as f32,
            dh.sin() as f32,
            (st[3] / cfg.speed_scale) as f32,
        ]);
    }
}

impl Inputs {
    /// Move a batch to the device; `noise` adds N(0, std) to the normalized past features.
    pub fn new(
        batch: &Batch,
        cfg: &StriveConfig,
        device: &Device,
        noise: Option<(&mut Rng, f64)>,
    ) -> Inputs {
        let (b, n) = (batch.b, batch.n);
        let (mut pf, mut ff) = (vec![], vec![]);
        let mut init = [vec![], vec![], vec![], vec![], vec![]];
        let mut fut = vec![];
        let mut length = vec![];
        for bi in 0..b {
            for i in 0..n {
                let p = &batch.past_states[bi][i];
                let o = p[batch.past - 1];
                let st = batch.init_state(bi, i);
                local_feats(p, o, cfg, &mut pf);
                pf.push((st.k / K_MAX) as f32);
                pf.extend_from_slice(&batch.class[(bi * n + i) * 2..(bi * n + i) * 2 + 2]);
                pf.push(batch.lw[(bi * n + i) * 2] / 5.0);
                pf.push(batch.lw[(bi * n + i) * 2 + 1] / 5.0);
                local_feats(&batch.future_states[bi][i], o, cfg, &mut ff);
                for (k, v) in [st.x, st.y, st.h, st.s, st.k].into_iter().enumerate() {
                    init[k].push(v as f32);
                }
                length.push(batch.length(bi, i).max(1.0) as f32);
                for s in &batch.future_states[bi][i] {
                    fut.extend_from_slice(&[
                        s[0] as f32,
                        s[1] as f32,
                        s[2].cos() as f32,
                        s[2].sin() as f32,
                    ]);
                }
            }
        }
        if let Some((rng, std)) = noise {
            for v in pf.iter_mut() {
                *v += (rng.normal() * std) as f32;
            }
        }
        let mut adj = vec![0.0; b * n * n];
        for bi in 0..b {
            for i in 0..n {
                for j in 0..n {
                    if i != j && batch.is_valid(bi, i) && batch.is_valid(bi, j) {
                        adj[(bi * n + i) * n + j] = 1.0;
                    }
                }
            }
        }
        let t1 = |v: Vec<f32>| tensor(v, [b * n], device);
        let [x, y, h, s, k] = init;
        Inputs {
            b,
            n,
            past_feat: tensor(pf, [b, n, PAST_FEAT], device),
            fut_feat: tensor(ff, [b, n, FUT_FEAT], device),
            crops: tensor(batch.crops.clone(), [b * n, 3, cfg.crop_px, cfg.crop_px], device),
            class: tensor(batch.class.clone(), [b, n, 2], device),
            lw: tensor(batch.lw.clone(), [b, n, 2], device),
            valid: tensor(batch.valid.clone(), [b, n], device),
            adj: tensor(adj, [b, n, n], device),
            init: BikeTensor { x: t1(x), y: t1(y), h: t1(h), s: t1(s), k: t1(k) },
            length: t1(length),
            future: tensor(fut, [b, n, batch.future, 4], device),
            dt: batch.dt,
            maps: SceneMaps {
                n,
                frames: batch.frames.clone(),
                maps: batch.maps.clone(),
                valid: batch.valid.clone(),
            },
        }
    }
}
