//! TPointNet++ (thesis 3.3): maps a sequence of raw partial point clouds to T-NOCS and to a
//! spatiotemporal embedding `z0`.
//!
//! Branches, per point of a `[B, T, N]` sequence of `(x, y, z, t)`:
//! - local: PointNet++ on each frame's `(x, y, z)` plus `x^2, y^2, z^2, xz, xy, yz`
//!   ([`crate::pointnet2`]), `local` features per point;
//! - global: a PointNet on the whole 4D sequence: `4 -> 64 -> 128 -> global` with GroupNorm,
//!   max-pooled over all `T * N` points, broadcast back, with the 64-wide per-point features;
//! - head: `[local, global, 64] -> same width (GroupNorm, ReLU) -> latent (GroupNorm)`;
//!   max-pooled over points gives `z0` `[B, latent]`, and a `Linear -> sigmoid` on the ReLU of
//!   the head's per-point features regresses T-NOCS `[B, T, N, 4]` (3 without time).
//!
//! GroupNorm normalizes each group over all points of a sequence (the reference's
//! `GroupNorm(16)` on `[B, C, T*N]`). The ablations of Table 3.1 switch branches off.

use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid};
use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::kernels::{group_norm_act, linear};
use motionkit_core::nn::Activation;
use motionkit_core::preset::Preset;
use serde::{Deserialize, Serialize};

use crate::pointnet2::{PointNet2, PointNet2Config};

/// Which canonicalization network (the rows of Table 3.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Variant {
    /// Both branches, T-NOCS with time.
    #[default]
    #[serde(rename = "tpointnet2")]
    TPointNet2,
    /// Both branches, T-NOCS without time.
    #[serde(rename = "tpointnet2-no-time")]
    TPointNet2NoTime,
    /// PointNet++ alone (and the head), no time anywhere.
    #[serde(rename = "pointnet2-no-time")]
    PointNet2NoTime,
    /// PointNet++ alone with the timestamp as an extra input feature, regressing time too.
    #[serde(rename = "pointnet2-time")]
    PointNet2WithTime,
    /// The space-time PointNet alone (and the head).
    #[serde(rename = "pointnet")]
    PointNet,
}

impl Variant {
    pub const ALL: [Variant; 5] = [
        Variant::TPointNet2,
        Variant::TPointNet2NoTime,
        Variant::PointNet2NoTime,
        Variant::PointNet2WithTime,
        Variant::PointNet,
    ];

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Variant::TPointNet2 => "tpointnet2",
            Variant::TPointNet2NoTime => "tpointnet2-no-time",
            Variant::PointNet2NoTime => "pointnet2-no-time",
            Variant::PointNet2WithTime => "pointnet2-time",
            Variant::PointNet => "pointnet",
        }
    }

    pub fn parse(s: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == s)
    }
}

impl Variant {
    pub fn local(self) -> bool {
        self != Variant::PointNet
    }
    pub fn global(self) -> bool {
        matches!(self, Variant::TPointNet2 | Variant::TPointNet2NoTime | Variant::PointNet)
    }
    pub fn regresses_time(self) -> bool {
        !matches!(self, Variant::TPointNet2NoTime | Variant::PointNet2NoTime)
    }
    pub fn label(self) -> &'static str {
        match self {
            Variant::TPointNet2 => "TPointNet++",
            Variant::TPointNet2NoTime => "TPointNet++ No Time",
            Variant::PointNet2NoTime => "PointNet++ No Time",
            Variant::PointNet2WithTime => "PointNet++ w/ Time",
            Variant::PointNet => "PointNet",
        }
    }
}

/// TPointNet++'s sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TPointNetConfig {
    pub preset: Preset,
    pub variant: Variant,
    pub local: PointNet2Config,
    /// Global PointNet widths (the first is also the per-point feature passed on).
    pub global: Vec<usize>,
    /// Width of `z0` (1600 in the full model, 1024 when trained alone).
    pub latent: usize,
    pub groups: usize,
}

impl TPointNetConfig {
    pub fn preset(preset: Preset, variant: Variant) -> TPointNetConfig {
        let extra = 6 + (variant == Variant::PointNet2WithTime) as usize;
        let (local, global, latent) = match preset {
            Preset::Paper => (PointNet2Config::paper(extra, 512), vec![64, 128, 1024], 1600),
            Preset::Small => (PointNet2Config::small(extra, 64), vec![32, 64, 128], 256),
            Preset::Tiny => (PointNet2Config::tiny(extra, 16), vec![16, 16, 32], 32),
        };
        let groups = if preset == Preset::Tiny { 4 } else { 16 };
        TPointNetConfig { preset, variant, local, global, latent, groups }
    }

    fn head_width(&self) -> usize {
        let mut w = 0;
        if self.variant.local() {
            w += self.local.out;
        }
        if self.variant.global() {
            w += self.global[0] + self.global.last().unwrap();
        }
        w
    }

    pub fn tnocs_width(&self) -> usize {
        if self.variant.regresses_time() { 4 } else { 3 }
    }

    pub fn init(&self, device: &Device) -> TPointNet {
        let linear = |i: usize, o: usize| LinearConfig::new(i, o).init(device);
        let norm = |c: usize| GroupNormConfig::new(self.groups, c).init(device);
        let mut global = Vec::new();
        let mut global_norms = Vec::new();
        let mut w = 4;
        for &o in self.global.iter().filter(|_| self.variant.global()) {
            global.push(linear(w, o));
            global_norms.push(norm(o));
            w = o;
        }
        let head = self.head_width();
        TPointNet {
            local: self.variant.local().then(|| self.local.init(device)),
            global,
            global_norms,
            head1: linear(head, head),
            norm1: norm(head),
            head2: linear(head, self.latent),
            norm2: norm(self.latent),
            tnocs: linear(self.latent, self.tnocs_width()),
            config: self.clone(),
        }
    }
}

impl ModelConfig for TPointNetConfig {
    fn validate(&self) -> Result<(), String> {
        if self.variant.local() {
            self.local.validate()?;
        }
        if self.global.len() < 2 || self.latent == 0 {
            return Err("global needs at least two widths and latent must be positive".into());
        }
        for w in self.global.iter().chain([&self.head_width(), &self.latent]) {
            if !w.is_multiple_of(self.groups) {
                return Err(format!("{} groups do not divide the width {w}", self.groups));
            }
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct TPointNet {
    pub local: Option<PointNet2>,
    pub global: Vec<Linear>,
    pub global_norms: Vec<GroupNorm>,
    pub head1: Linear,
    pub norm1: GroupNorm,
    pub head2: Linear,
    pub norm2: GroupNorm,
    pub tnocs: Linear,
    #[module(skip)]
    pub config: TPointNetConfig,
}

/// A batch of point cloud sequences: `[B][T][N]` points `(x, y, z)` and times `[B][T]`
/// (canonical seconds as the model sees them: world seconds; the reference uses 0..5).
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceBatch {
    pub batch: usize,
    pub frames: usize,
    pub points: usize,
    /// `[B * T * N * 3]`
    pub xyz: Vec<f32>,
    /// `[B * T]`
    pub time: Vec<f32>,
}

impl SequenceBatch {
    /// One sequence of frames `[T][N]` (every frame the same size) at model times `[T]`.
    pub fn single(frames: &[Vec<[f32; 3]>], times: &[f64]) -> SequenceBatch {
        SequenceBatch {
            batch: 1,
            frames: frames.len(),
            points: frames[0].len(),
            xyz: frames.iter().flatten().flatten().copied().collect(),
            time: times.iter().map(|&t| t as f32).collect(),
        }
    }

    fn frame_points(&self) -> Vec<Vec<[f32; 3]>> {
        self.xyz
            .chunks_exact(self.points * 3)
            .map(|c| c.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
            .collect()
    }

    /// `[B, T * N, 4]` of `(x, y, z, t)`.
    pub fn xyzt(&self, device: &Device) -> Tensor<3> {
        let (b, t, n) = (self.batch, self.frames, self.points);
        let mut v = Vec::with_capacity(b * t * n * 4);
        for f in 0..b * t {
            for i in 0..n {
                let at = (f * n + i) * 3;
                v.extend_from_slice(&self.xyz[at..at + 3]);
                v.push(self.time[f]);
            }
        }
        tensor(v, [b, t * n, 4], device)
    }
}

/// What TPointNet++ gives.
pub struct TPointNetOutput {
    /// `[B, latent]`
    pub z0: Tensor<2>,
    /// `[B, T * N, 3 or 4]` in [0, 1]
    pub tnocs: Tensor<3>,
}

/// GroupNorm over `[B, P, C]` with statistics over all P points of each item, then
/// `activation` (the fused kernel reads the channel-major view through its strides).
fn norm_points(norm: &GroupNorm, x: Tensor<3>, activation: Option<Activation>) -> Tensor<3> {
    group_norm_act(norm, x.swap_dims(1, 2), activation).swap_dims(1, 2)
}

impl TPointNet {
    pub fn forward(&self, input: &SequenceBatch) -> TPointNetOutput {
        let device = self.head1.weight.device();
        let (b, t, n) = (input.batch, input.frames, input.points);
        let xyzt = input.xyzt(&device);
        let mut parts = Vec::new();
        if let Some(local) = &self.local {
            let frames = input.frame_points();
            let xyz = xyzt.clone().slice([0..b, 0..t * n, 0..3]).reshape([b * t, n, 3]);
            let [x, y, z] = [0, 1, 2].map(|a| xyz.clone().slice([0..b * t, 0..n, a..a + 1]));
            let mut extra = vec![
                x.clone() * x.clone(),
                y.clone() * y.clone(),
                z.clone() * z.clone(),
                x.clone() * z.clone(),
                x * y.clone(),
                z * y,
            ];
            if self.config.variant == Variant::PointNet2WithTime {
                extra.push(xyzt.clone().slice([0..b, 0..t * n, 3..4]).reshape([b * t, n, 1]));
            }
            let features = local.forward(&frames, Tensor::cat(extra, 2));
            let width = features.dims()[2];
            parts.push(features.reshape([b, t * n, width]));
        }
        if self.config.variant.global() {
            let mut h = xyzt;
            let mut first = None;
            let last = self.global.len() - 1;
            for (k, (l, norm)) in self.global.iter().zip(&self.global_norms).enumerate() {
                h = norm_points(norm, linear(l, h), (k < last).then_some(Activation::Relu));
                if k == 0 {
                    first = Some(h.clone());
                }
            }
            let width = h.dims()[2];
            let pooled = h.max_dim(1).expand([b, t * n, width]);
            parts.push(pooled);
            parts.push(first.expect("global has layers"));
        }
        let x = Tensor::cat(parts, 2);
        let x = norm_points(&self.norm1, linear(&self.head1, x), Some(Activation::Relu));
        let features = norm_points(&self.norm2, linear(&self.head2, x), None);
        let tnocs = sigmoid(linear(&self.tnocs, relu(features.clone())));
        let z0 = features.max_dim(1).reshape([b, self.config.latent]);
        TPointNetOutput { z0, tnocs }
    }
}
