//! The scene-level graph CVAE traffic model (Sec. 4.3.1, Fig. 4.2).
//!
//! * Context per vehicle `h = [p, m, s]`: past encoder (MLP over the past in the vehicle's own
//!   frame, class one-hot and box size), local map CNN over a heading-aligned crop at the last
//!   past frame, and the class one-hot.
//! * Prior `p(z | X, M)` and posterior `q(z | Y, X, M)`: interaction networks, one round of
//!   max-aggregated message passing on the fully connected scene graph; the edge network sees
//!   `(h_i, h_j, T_ij)`, `T_ij` being vehicle j's position, heading and speed in i's frame.
//!   The posterior adds an encoding of the recorded future. One Gaussian latent per vehicle.
//! * Decoder: autoregressive; at each step an interaction network over the current states,
//!   the context, `z` and a GRU memory predicts acceleration and steering rate, which pass
//!   through the kinematic bicycle model ([`motionkit_core::bicycle`]). Ablations: `bicycle = false`
//!   predicts displacement and heading change directly; `autoregress = false` predicts all
//!   controls in one shot from the initial graph.
//! * Per-step map patch (`StriveConfig::step_map`, not in the thesis's figure but in its
//!   reference, which re-crops the map at every decoder step): at each step the decoder's node
//!   also sees an MLP encoding of the 4 px/m map read around the vehicle's current decoded pose.
//!
//! Positions are normalized by 15 m and speeds by 10 m/s inside the network.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::kernels::{affine, linear, product};
use motionkit_core::nn::{
    Activation, GruCell, GruCellConfig, MapEncoder, MapEncoderConfig, Mlp, MlpConfig, NormKind,
};

use crate::batch::Inputs;
use crate::config::{FUT_FEAT, FUTURE_STEPS, PAST_FEAT, REL, StriveConfig};
use motionkit_core::bicycle::BikeTensor;
use motionkit_data::roadnet::LAYERS;

impl StriveConfig {
    /// Build the traffic model this config describes.
    pub fn init(&self, device: &Device) -> TrafficModel {
        let mlp = |i: usize, o: usize| {
            let mut w = vec![i];
            w.extend(std::iter::repeat_n(self.hidden, self.mlp_layers - 1));
            w.push(o);
            MlpConfig::new(w)
                .with_activation(Activation::Relu)
                .with_norm(NormKind::Layer)
                .init(device)
        };
        let inet = |node: usize, out: usize| InteractionNet {
            edge: mlp(2 * node + REL, self.hidden),
            update: mlp(node + self.hidden, out),
        };
        let ctx = 2 * self.feat + 2;
        let t = FUTURE_STEPS;
        let patch = if self.step_map.is_some() { self.feat } else { 0 };
        let dec_node = if self.autoregress {
            ctx + self.latent + 2 + self.gru + patch
        } else {
            ctx + self.latent + patch
        };
        let head = match (self.autoregress, self.bicycle) {
            (true, true) => 2,
            (true, false) => 3,
            (false, true) => 2 * t,
            (false, false) => 3 * t,
        };
        let cells = self.crop_px >> self.map_channels.len();
        TrafficModel {
            past_enc: mlp(PAST_FEAT, self.feat),
            fut_enc: mlp(FUT_FEAT, self.feat),
            map_enc: MapEncoderConfig {
                in_channels: 3,
                channels: self.map_channels.clone(),
                out_channels: 16,
                groups: 1,
            }
            .init(device),
            map_head: LinearConfig::new(16 * cells * cells, self.feat).init(device),
            prior: inet(ctx, 2 * self.latent),
            post: inet(ctx + self.feat, 2 * self.latent),
            dec: inet(dec_node, self.hidden),
            // zero-initialized controls: an untrained decoder keeps speed and steering
            dec_head: LinearConfig::new(self.hidden, head)
                .with_initializer(burn::nn::Initializer::Zeros)
                .init(device),
            gru: GruCellConfig::new(4, self.gru).init(device),
            step_map_enc: self.step_map.as_ref().map(|m| mlp(m.inputs(), self.feat)),
        }
    }
}

/// One round of max-aggregated message passing on the fully connected scene graph.
#[derive(Module, Debug)]
pub struct InteractionNet {
    pub edge: Mlp,
    pub update: Mlp,
}

impl InteractionNet {
    /// `h` `[B, N, H]`, `rel` `[B, N, N, REL]` (j in i's frame), `adj` `[B, N, N]` (1 where
    /// j sends to i) -> `[B, N, O]`.
    ///
    /// The edge MLP sees `[h_i, h_j, rel_ij]` for every pair. Its first layer is computed in
    /// parts, `h_i W_i + h_j W_j + rel_ij W_rel + b` (`W_i`, `W_j`, `W_rel` the row blocks of its
    /// weight), so the `[B N N, 2 H + REL]` input is never built: the node products cost
    /// `B N` rows instead of `B N N`.
    pub fn forward(&self, h: Tensor<3>, rel: Tensor<4>, adj: &Tensor<3>) -> Tensor<3> {
        let [b, n, d] = h.dims();
        let first = &self.edge.layers[0];
        let w = first.weight.val();
        let width = w.dims()[1];
        let nodes = h.clone().reshape([b * n, d]);
        let wi = w.clone().narrow(0, 0, d);
        let wj = w.clone().narrow(0, d, d);
        let wr = w.narrow(0, 2 * d, REL);
        let pi = product(nodes.clone(), wi).reshape([b, n, 1, width]);
        let pj = product(nodes, wj).reshape([b, 1, n, width]);
        let rel = rel.reshape([b * n * n, REL]);
        let pr = match &first.bias {
            Some(bias) => affine(rel, wr, bias.val()),
            None => product(rel, wr),
        };
        let pre = (pr.reshape([b, n, n, width]) + pi + pj).reshape([b * n * n, width]);
        let e = self.edge.forward_after_first(pre, None);
        let eh = e.dims()[1];
        let e = e.reshape([b, n, n, eh]);
        let bias = (adj.clone() - 1.0).unsqueeze_dim::<4>(3) * 1e4;
        let agg = (e + bias).max_dim(2).reshape([b, n, eh]);
        let has = adj.clone().sum_dim(2).clamp_max(1.0); // [B, N, 1]
        let agg = agg * has;
        let out = self.update.forward(Tensor::cat(vec![h, agg], 2).reshape([b * n, d + eh]));
        let o = out.dims()[1];
        out.reshape([b, n, o])
    }
}

#[derive(Module, Debug)]
pub struct TrafficModel {
    pub past_enc: Mlp,
    pub fut_enc: Mlp,
    pub map_enc: MapEncoder,
    pub map_head: Linear,
    pub prior: InteractionNet,
    pub post: InteractionNet,
    pub dec: InteractionNet,
    pub dec_head: Linear,
    pub gru: GruCell,
    /// Encoder of the per-step map patch `[B * N, layers * rows * cols] -> [B * N, feat]`.
    pub step_map_enc: Option<Mlp>,
}

/// Relative features `[B, N, N, REL]`: j's position (scaled), heading (cos, sin) and both
/// speeds in i's frame. Inputs `[B, N]`.
fn relative(
    x: &Tensor<2>,
    y: &Tensor<2>,
    h: &Tensor<2>,
    s: &Tensor<2>,
    cfg: &StriveConfig,
) -> Tensor<4> {
    let [b, n] = x.dims();
    let col = |t: &Tensor<2>| t.clone().reshape([b, n, 1]);
    let row = |t: &Tensor<2>| t.clone().reshape([b, 1, n]);
    let dx = row(x) - col(x);
    let dy = row(y) - col(y);
    let (c, sn) = (col(h).cos(), col(h).sin());
    let lx = (c.clone() * dx.clone() + sn.clone() * dy.clone()) / cfg.pos_scale;
    let ly = (c * dy - sn * dx) / cfg.pos_scale;
    let dh = row(h) - col(h);
    let sj = row(s).repeat_dim(1, n) / cfg.speed_scale;
    let si = col(s).repeat_dim(2, n) / cfg.speed_scale;
    Tensor::stack(vec![lx, ly, dh.clone().cos(), dh.sin(), sj, si], 3)
}

/// Decoded trajectories.
pub struct Decoded {
    /// `[B, N, T, 4]` `(x, y, h, s)` in the scene frame.
    pub states: Tensor<4>,
}

impl Decoded {
    /// `(x, y, cos h, sin h)` `[B, N, T, 4]`.
    pub fn xycs(&self) -> Tensor<4> {
        let [b, n, t, _] = self.states.dims();
        let p = self.states.clone().narrow(3, 0, 2);
        let h = self.states.clone().narrow(3, 2, 1);
        let _ = (b, n, t);
        Tensor::cat(vec![p, h.clone().cos(), h.sin()], 3)
    }
}

impl TrafficModel {
    /// Context features `[B, N, 2 feat + 2]`.
    pub fn context(&self, inp: &Inputs) -> Tensor<3> {
        let (b, n) = (inp.b, inp.n);
        let p = self.past_enc.forward(inp.past_feat.clone().reshape([b * n, PAST_FEAT]));
        let m = self.map_enc.forward(inp.crops.clone());
        let [r, c, hh, ww] = m.dims();
        let m = linear(&self.map_head, m.reshape([r, c * hh * ww]));
        let f = p.dims()[1];
        Tensor::cat(vec![p.reshape([b, n, f]), m.reshape([b, n, f]), inp.class.clone()], 2)
    }

    /// Encoded map patches `[B, N, feat]` at `points` (the step map's, computed once per
    /// decoding) around the scene-frame poses of `st` (none without a step map). The reads are
    /// made on the host at the poses' values; with `pose_gradient` they are linearized there,
    /// `read + slope . (point - point.detach())`, which is the read itself forward and its
    /// first-order change with the pose backward.
    fn step_map_features(
        &self,
        st: &BikeTensor,
        inp: &Inputs,
        cfg: &StriveConfig,
        points: &[[f64; 2]],
    ) -> Option<Tensor<3>> {
        let (enc, m) = (self.step_map_enc.as_ref()?, cfg.step_map.as_ref()?);
        let host = |t: &Tensor<1>| to_vec(t.clone().detach());
        let (x, y, h) = (host(&st.x), host(&st.y), host(&st.h));
        let read = inp.maps.patches(&x, &y, &h, points, m.pose_gradient);
        let (rows, layers, k) = (inp.b * inp.n, LAYERS.len(), points.len());
        let dev = inp.valid.device();
        let values = tensor(read.values, [rows, layers, k], &dev);
        let Some(gradients) = read.gradients else {
            let features = enc.forward(values.reshape([rows, layers * k]));
            return Some(features.reshape([inp.b, inp.n, cfg.feat]));
        };
        let local =
            |axis: usize| tensor(points.iter().map(|p| p[axis] as f32).collect(), [1, k], &dev);
        let (lx, ly) = (local(0), local(1));
        let col = |t: &Tensor<1>| t.clone().reshape([rows, 1]);
        let (c, s) = (col(&st.h).cos(), col(&st.h).sin());
        let px = col(&st.x) + c.clone() * lx.clone() - s.clone() * ly.clone();
        let py = col(&st.y) + s * lx + c * ly;
        let moved = |p: Tensor<2>| (p.clone() - p.detach()).reshape([rows, 1, k]);
        let slopes = tensor(gradients, [rows, layers, k, 2], &dev);
        let slope = |axis: usize| slopes.clone().narrow(3, axis, 1).reshape([rows, layers, k]);
        let patch = values + slope(0) * moved(px) + slope(1) * moved(py);
        let features = enc.forward(patch.reshape([rows, layers * k]));
        Some(features.reshape([inp.b, inp.n, cfg.feat]))
    }

    fn init_rel(&self, inp: &Inputs, cfg: &StriveConfig) -> Tensor<4> {
        let sh = |t: &Tensor<1>| t.clone().reshape([inp.b, inp.n]);
        relative(&sh(&inp.init.x), &sh(&inp.init.y), &sh(&inp.init.h), &sh(&inp.init.s), cfg)
    }

    /// Conditional prior, one Gaussian per vehicle (`[B * N, latent]` mean and log-variance).
    pub fn prior(&self, ctx: &Tensor<3>, inp: &Inputs, cfg: &StriveConfig) -> DiagGaussian {
        let o = self.prior.forward(ctx.clone(), self.init_rel(inp, cfg), &inp.adj);
        DiagGaussian::from_params(o.reshape([inp.b * inp.n, 2 * cfg.latent]))
    }

    /// Posterior given the recorded future in `inp.fut_feat`.
    pub fn posterior(&self, ctx: &Tensor<3>, inp: &Inputs, cfg: &StriveConfig) -> DiagGaussian {
        let (b, n) = (inp.b, inp.n);
        let f = self
            .fut_enc
            .forward(inp.fut_feat.clone().reshape([b * n, FUT_FEAT]))
            .reshape([b, n, cfg.feat]);
        let o = self.post.forward(
            Tensor::cat(vec![ctx.clone(), f], 2),
            self.init_rel(inp, cfg),
            &inp.adj,
        );
        DiagGaussian::from_params(o.reshape([b * n, 2 * cfg.latent]))
    }

    /// Decode latents `z` `[B * N, latent]` into future trajectories.
    pub fn decode(
        &self,
        ctx: &Tensor<3>,
        z: Tensor<2>,
        inp: &Inputs,
        cfg: &StriveConfig,
        steps: usize,
    ) -> Decoded {
        let (b, n) = (inp.b, inp.n);
        let r = b * n;
        let z = z.reshape([b, n, cfg.latent]);
        let dt = inp.dt;
        let points = cfg.step_map.as_ref().map(|m| m.points()).unwrap_or_default();
        if !cfg.autoregress {
            let mut parts = vec![ctx.clone(), z];
            parts.extend(self.step_map_features(&inp.init, inp, cfg, &points));
            let node = Tensor::cat(parts, 2);
            let o =
                self.dec.forward(node, self.init_rel(inp, cfg), &inp.adj).reshape([r, cfg.hidden]);
            let per = if cfg.bicycle { 2 } else { 3 };
            let out = linear(&self.dec_head, o).reshape([r, FUTURE_STEPS, per]).narrow(1, 0, steps);
            let states = if cfg.bicycle {
                let scale = tensor(
                    vec![cfg.accel_scale as f32, cfg.steer_scale as f32],
                    [1, 1, 2],
                    &out.device(),
                );
                motionkit_core::bicycle::bicycle_states(&inp.init, out * scale, &inp.length, dt)
            } else {
                let mut st = inp.init.clone();
                let mut v = vec![];
                for t in 0..steps {
                    let c = out.clone().narrow(1, t, 1).reshape([r, 3]);
                    st = direct_step(&st, c, cfg, dt);
                    v.push(Tensor::stack::<2>(
                        vec![st.x.clone(), st.y.clone(), st.h.clone(), st.s.clone()],
                        1,
                    ));
                }
                Tensor::stack(v, 1)
            };
            return Decoded { states: states.reshape([b, n, steps, 4]) };
        }
        let dev = z.device();
        let mut st = inp.init.clone();
        let mut g = Tensor::<2>::zeros([r, cfg.gru], &dev);
        let mut out = Vec::with_capacity(steps);
        for _ in 0..steps {
            let sh = |t: &Tensor<1>| t.clone().reshape([b, n]);
            let rel = relative(&sh(&st.x), &sh(&st.y), &sh(&st.h), &sh(&st.s), cfg);
            let dyn_feat = Tensor::stack::<2>(
                vec![st.s.clone() / cfg.speed_scale, st.k.clone() / motionkit_core::bicycle::K_MAX],
                1,
            );
            let mut parts = vec![
                ctx.clone(),
                z.clone(),
                dyn_feat.reshape([b, n, 2]),
                g.clone().reshape([b, n, cfg.gru]),
            ];
            parts.extend(self.step_map_features(&st, inp, cfg, &points));
            let node = Tensor::cat(parts, 2);
            let o = self.dec.forward(node, rel, &inp.adj).reshape([r, cfg.hidden]);
            let c = linear(&self.dec_head, o);
            let gin;
            if cfg.bicycle {
                let a = c.clone().narrow(1, 0, 1).reshape([r]) * cfg.accel_scale;
                let u = c.clone().narrow(1, 1, 1).reshape([r]) * cfg.steer_scale;
                st = st.step(a, u, &inp.length, dt);
                gin = Tensor::cat(
                    vec![
                        c,
                        Tensor::stack::<2>(
                            vec![
                                st.s.clone() / cfg.speed_scale,
                                st.k.clone() / motionkit_core::bicycle::K_MAX,
                            ],
                            1,
                        ),
                    ],
                    1,
                );
            } else {
                st = direct_step(&st, c.clone(), cfg, dt);
                gin = Tensor::cat(
                    vec![
                        c.narrow(1, 0, 2),
                        Tensor::stack::<2>(vec![st.s.clone() / cfg.speed_scale, st.k.clone()], 1),
                    ],
                    1,
                );
            }
            g = self.gru.forward(gin, g);
            out.push(Tensor::stack::<2>(
                vec![st.x.clone(), st.y.clone(), st.h.clone(), st.s.clone()],
                1,
            ));
        }
        Decoded { states: Tensor::stack::<3>(out, 1).reshape([b, n, steps, 4]) }
    }
}

/// No-Bicycle ablation step: `c = (forward, lateral, dh)` normalized displacement in the
/// current frame; speed follows from the displacement and `k` holds the heading change.
fn direct_step(st: &BikeTensor, c: Tensor<2>, cfg: &StriveConfig, dt: f64) -> BikeTensor {
    let r = c.dims()[0];
    let fwd = c.clone().narrow(1, 0, 1).reshape([r]) * (cfg.speed_scale * dt);
    let lat = c.clone().narrow(1, 1, 1).reshape([r]) * (0.2 * cfg.speed_scale * dt);
    let dh = c.narrow(1, 2, 1).reshape([r]) * 0.5;
    let (co, si) = (st.h.clone().cos(), st.h.clone().sin());
    let x = st.x.clone() + co.clone() * fwd.clone() - si.clone() * lat.clone();
    let y = st.y.clone() + si * fwd.clone() + co * lat.clone();
    let s = ((fwd.powi_scalar(2) + lat.powi_scalar(2)) + 1e-6).sqrt() / dt;
    BikeTensor { x, y, h: st.h.clone() + dh.clone(), s, k: dh }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The edge MLP on the concatenated pair features `[h_i, h_j, rel_ij]`, as the layer is
    /// defined.
    fn concatenated(
        net: &InteractionNet,
        h: Tensor<3>,
        rel: Tensor<4>,
        adj: &Tensor<3>,
    ) -> Tensor<3> {
        let [b, n, d] = h.dims();
        let hi = h.clone().unsqueeze_dim::<4>(2).repeat_dim(2, n);
        let hj = h.clone().unsqueeze_dim::<4>(1).repeat_dim(1, n);
        let x = Tensor::cat(vec![hi, hj, rel], 3).reshape([b * n * n, 2 * d + REL]);
        let e = net.edge.forward(x);
        let eh = e.dims()[1];
        let bias = (adj.clone() - 1.0).unsqueeze_dim::<4>(3) * 1e4;
        let agg = (e.reshape([b, n, n, eh]) + bias).max_dim(2).reshape([b, n, eh]);
        let agg = agg * adj.clone().sum_dim(2).clamp_max(1.0);
        let out = net.update.forward(Tensor::cat(vec![h, agg], 2).reshape([b * n, d + eh]));
        let o = out.dims()[1];
        out.reshape([b, n, o])
    }

    #[test]
    fn the_split_first_edge_layer_equals_the_concatenated_pairs() {
        let dev = motionkit_core::backend::cpu().autodiff();
        let cfg = StriveConfig::preset(crate::config::Preset::Tiny);
        let model = motionkit_core::backend::with_seed(&dev, 3, || cfg.init(&dev));
        let net = &model.dec;
        let (b, n) = (2, 4);
        let d = (net.edge.layers[0].weight.dims()[0] - REL) / 2;
        let wave = |len: usize, k: usize| -> Vec<f32> {
            (0..len).map(|i| ((i * 37 + k) % 23) as f32 / 7.0 - 1.5).collect()
        };
        let adj: Vec<f32> = (0..b * n * n).map(|i| if i % 3 == 0 { 0.0 } else { 1.0 }).collect();
        let adj = tensor(adj, [b, n, n], &dev);
        let run = |split: bool| {
            let h = tensor(wave(b * n * d, 1), [b, n, d], &dev).require_grad();
            let rel = tensor(wave(b * n * n * REL, 2), [b, n, n, REL], &dev).require_grad();
            let y = if split {
                net.forward(h.clone(), rel.clone(), &adj)
            } else {
                concatenated(net, h.clone(), rel.clone(), &adj)
            };
            let o = y.dims()[2];
            let grads = (y.clone() * tensor(wave(b * n * o, 3), [b, n, o], &dev)).sum().backward();
            let weight = net.edge.layers[0].weight.val().grad(&grads).unwrap();
            [
                to_vec(y),
                to_vec(h.grad(&grads).unwrap()),
                to_vec(rel.grad(&grads).unwrap()),
                to_vec(weight),
            ]
        };
        let (split, whole) = (run(true), run(false));
        for (k, what) in
            ["value", "node gradient", "pair gradient", "first weight gradient"].iter().enumerate()
        {
            assert_eq!(split[k].len(), whole[k].len());
            for (a, b) in split[k].iter().zip(&whole[k]) {
                assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{what}: {a} vs {b}");
            }
        }
    }
}
