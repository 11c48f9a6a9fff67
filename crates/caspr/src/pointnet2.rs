//! PointNet++ segmentation network giving per-point features for each frame (the local branch
//! of TPointNet++): multi-scale set abstraction (farthest point sampling, ball query, a shared
//! MLP on each neighbourhood, max-pooled) down to a few points, then feature propagation
//! (three-nearest inverse-distance interpolation, skip features, an MLP) back up to every
//! input point, and a final `Linear -> GroupNorm -> ReLU -> Linear`.
//!
//! Layout: features are `[F, N, C]` (frames, points, channels). Index structures are computed
//! on the host from the frames' coordinates ([`crate::points`]); the features are gathered
//! with `select`, so gradients flow to every layer.

use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use motionkit_core::backend::{Device, Tensor, int_tensor, tensor};
use motionkit_core::kernels::{group_norm_act, linear};
use motionkit_core::nn::Activation;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::points::{ball_query, farthest_point_sample, three_nearest};

/// One grouping scale of a set-abstraction level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScaleConfig {
    pub radius: f32,
    pub samples: usize,
    /// Widths of the shared MLP (the input width is implied).
    pub widths: Vec<usize>,
}

/// A set-abstraction level: `points` centres by farthest point sampling, grouped at each scale.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelConfig {
    pub points: usize,
    pub scales: Vec<ScaleConfig>,
}

impl LevelConfig {
    pub fn out_width(&self) -> usize {
        self.scales.iter().map(|s| *s.widths.last().expect("scale widths")).sum()
    }
}

/// The whole per-frame network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointNet2Config {
    /// Per-point input features besides xyz (xyz is always used, and again relative to each
    /// centre inside a neighbourhood).
    pub in_features: usize,
    pub levels: Vec<LevelConfig>,
    /// MLP widths of each propagation level, from the coarsest up (one per level).
    pub propagation: Vec<Vec<usize>>,
    /// Output width per point.
    pub out: usize,
    pub groups: usize,
}

impl PointNet2Config {
    /// The reference network (Kaolin's PointNet2 segmentation, as CaSPR modified it):
    /// 5 levels to 1024/512/256/64/16 points, radii pairs from `radii`, 16/32 samples.
    pub fn paper(in_features: usize, out: usize) -> PointNet2Config {
        let r = [0.02, 0.05, 0.1, 0.2, 0.4, 0.8];
        let widths: [[&[usize]; 2]; 5] = [
            [&[16, 16, 32], &[32, 32, 64]],
            [&[32, 32, 64], &[32, 32, 64]],
            [&[64, 64, 128], &[64, 96, 128]],
            [&[128, 256, 256], &[128, 256, 256]],
            [&[256, 256, 512], &[256, 256, 512]],
        ];
        let points = [1024, 512, 256, 64, 16];
        let levels = (0..5)
            .map(|l| LevelConfig {
                points: points[l],
                scales: (0..2)
                    .map(|s| ScaleConfig {
                        radius: r[l + s],
                        samples: [16, 32][s],
                        widths: widths[l][s].to_vec(),
                    })
                    .collect(),
            })
            .collect();
        let p = out.max(512);
        PointNet2Config {
            in_features,
            levels,
            propagation: vec![
                vec![p, p],
                vec![p, p],
                vec![p / 2, p / 2],
                vec![p / 2, p / 2],
                vec![p / 4, p / 4],
            ],
            out,
            groups: 16,
        }
    }

    /// A CPU-sized network: 3 levels to 256/64/16 points, narrower MLPs.
    pub fn small(in_features: usize, out: usize) -> PointNet2Config {
        let scale = |radius: f32, samples: usize, widths: &[usize]| ScaleConfig {
            radius,
            samples,
            widths: widths.to_vec(),
        };
        PointNet2Config {
            in_features,
            levels: vec![
                LevelConfig {
                    points: 256,
                    scales: vec![scale(0.05, 16, &[32, 32]), scale(0.1, 16, &[32, 64])],
                },
                LevelConfig {
                    points: 64,
                    scales: vec![scale(0.1, 16, &[64, 64]), scale(0.2, 16, &[64, 128])],
                },
                LevelConfig {
                    points: 16,
                    scales: vec![scale(0.2, 16, &[128, 128]), scale(0.4, 16, &[128, 256])],
                },
            ],
            propagation: vec![vec![128, 128], vec![128, 128], vec![64, 64]],
            out,
            groups: 16,
        }
    }

    /// A tiny network for tests.
    pub fn tiny(in_features: usize, out: usize) -> PointNet2Config {
        PointNet2Config {
            in_features,
            levels: vec![
                LevelConfig {
                    points: 32,
                    scales: vec![ScaleConfig { radius: 0.1, samples: 8, widths: vec![16] }],
                },
                LevelConfig {
                    points: 8,
                    scales: vec![ScaleConfig { radius: 0.3, samples: 8, widths: vec![32] }],
                },
            ],
            propagation: vec![vec![32], vec![16]],
            out,
            groups: 4,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.levels.is_empty() || self.propagation.len() != self.levels.len() {
            return Err("pointnet2: one propagation MLP per level, at least one level".into());
        }
        for l in &self.levels {
            if l.points == 0
                || l.scales.is_empty()
                || l.scales.iter().any(|s| {
                    s.widths.is_empty() || s.samples == 0 || s.radius.is_nan() || s.radius <= 0.0
                })
            {
                return Err("pointnet2: every level needs points and scales with widths, samples and a radius".into());
            }
        }
        if self.propagation.iter().any(|p| p.is_empty()) || self.out == 0 {
            return Err("pointnet2: propagation MLPs need widths and out must be positive".into());
        }
        let last = *self.propagation.last().unwrap().last().unwrap();
        if !last.is_multiple_of(self.groups) {
            return Err(format!(
                "pointnet2: {} groups do not divide the final width {last}",
                self.groups
            ));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> PointNet2 {
        let linear = |i: usize, o: usize| LinearConfig::new(i, o).init(device);
        let chain = |input: usize, widths: &[usize]| {
            let mut layers = Vec::new();
            let mut w = input;
            for &o in widths {
                layers.push(linear(w, o));
                w = o;
            }
            layers
        };
        let mut abstraction = Vec::new();
        let mut widths_at = vec![self.in_features];
        for level in &self.levels {
            let input = widths_at.last().unwrap() + 3;
            abstraction.push(level.scales.iter().map(|s| chain(input, &s.widths)).collect());
            widths_at.push(level.out_width());
        }
        let mut propagation = Vec::new();
        let mut coarse = *widths_at.last().unwrap();
        for (k, widths) in self.propagation.iter().enumerate() {
            let fine = widths_at[self.levels.len() - 1 - k];
            propagation.push(chain(coarse + fine, widths));
            coarse = *widths.last().unwrap();
        }
        PointNet2 {
            abstraction,
            propagation,
            head: linear(coarse, coarse),
            head_norm: GroupNormConfig::new(self.groups, coarse).init(device),
            out: linear(coarse, self.out),
            config: self.clone(),
        }
    }
}

#[derive(Module, Debug)]
pub struct PointNet2 {
    /// [level][scale][layer]
    pub abstraction: Vec<Vec<Vec<Linear>>>,
    /// [level, coarsest first][layer]
    pub propagation: Vec<Vec<Linear>>,
    pub head: Linear,
    pub head_norm: GroupNorm,
    pub out: Linear,
    #[module(skip)]
    pub config: PointNet2Config,
}

/// The index structures of one batch of frames, computed once on the host.
struct Hierarchy {
    /// Coordinates per level (level 0 = the input points): `[F][n_l]`.
    xyz: Vec<Vec<Vec<[f32; 3]>>>,
    /// Per level >= 1 and scale: flat neighbour indices into level l-1 (`f * n_{l-1} + j`),
    /// `[F * n_l * samples]`, and the neighbours' offsets from their centre.
    groups: Vec<Vec<(Vec<i64>, Vec<f32>)>>,
    /// Per level >= 1: three-nearest flat indices into level l and weights, for the points of
    /// level l-1.
    interpolation: Vec<(Vec<i64>, Vec<f32>)>,
}

fn mlp(layers: &[Linear], mut x: Tensor<3>) -> Tensor<3> {
    for l in layers {
        x = relu(linear(l, x));
    }
    x
}

impl PointNet2 {
    fn hierarchy(&self, frames: &[Vec<[f32; 3]>]) -> Hierarchy {
        let mut xyz = vec![frames.to_vec()];
        let mut groups = Vec::new();
        let mut interpolation = Vec::new();
        for level in &self.config.levels {
            let prev = xyz.last().unwrap().clone();
            let n_prev = prev[0].len();
            let centres: Vec<Vec<[f32; 3]>> = prev
                .par_iter()
                .map(|p| farthest_point_sample(p, level.points).into_iter().map(|i| p[i]).collect())
                .collect();
            let n = centres[0].len();
            let mut scales = Vec::new();
            for s in &level.scales {
                let per_frame: Vec<(Vec<i64>, Vec<f32>)> = prev
                    .par_iter()
                    .zip(centres.par_iter())
                    .enumerate()
                    .map(|(f, (p, c))| {
                        let idx = ball_query(p, c, s.radius, s.samples);
                        let mut offsets = Vec::with_capacity(idx.len() * 3);
                        for (k, &i) in idx.iter().enumerate() {
                            let centre = c[k / s.samples];
                            offsets.extend((0..3).map(|a| p[i][a] - centre[a]));
                        }
                        (idx.into_iter().map(|i| (f * n_prev + i) as i64).collect(), offsets)
                    })
                    .collect();
                let (idx, off): (Vec<Vec<i64>>, Vec<Vec<f32>>) = per_frame.into_iter().unzip();
                scales.push((idx.concat(), off.concat()));
            }
            let interp: Vec<(Vec<i64>, Vec<f32>)> = prev
                .par_iter()
                .zip(centres.par_iter())
                .enumerate()
                .map(|(f, (p, c))| {
                    let (idx, w) = three_nearest(p, c);
                    (idx.into_iter().map(|i| (f * n + i) as i64).collect(), w)
                })
                .collect();
            let (idx, w): (Vec<Vec<i64>>, Vec<Vec<f32>>) = interp.into_iter().unzip();
            interpolation.push((idx.concat(), w.concat()));
            groups.push(scales);
            xyz.push(centres);
        }
        Hierarchy { xyz, groups, interpolation }
    }

    /// Per-point features `[F, N, out]` of frames with coordinates `frames` (`[F][N]`, every
    /// frame the same N) and extra input features `features` `[F, N, in_features]`.
    pub fn forward(&self, frames: &[Vec<[f32; 3]>], features: Tensor<3>) -> Tensor<3> {
        let device = features.device();
        let f = frames.len();
        let h = self.hierarchy(frames);
        let mut feats = vec![features];
        for (l, level) in self.config.levels.iter().enumerate() {
            let prev = feats.last().unwrap().clone();
            let [_, n_prev, c] = prev.dims();
            let flat = prev.reshape([f * n_prev, c]);
            let n = h.xyz[l + 1][0].len();
            let mut outs = Vec::new();
            for (s, scale) in level.scales.iter().enumerate() {
                let (idx, offsets) = &h.groups[l][s];
                let k = scale.samples;
                let gathered = flat
                    .clone()
                    .select(0, int_tensor(idx.clone(), [idx.len()], &device))
                    .reshape([f * n, k, c]);
                let rel = tensor(offsets.clone(), [f * n, k, 3], &device);
                let x = mlp(&self.abstraction[l][s], Tensor::cat(vec![rel, gathered], 2));
                let width = x.dims()[2];
                outs.push(x.max_dim(1).reshape([f, n, width]));
            }
            feats.push(Tensor::cat(outs, 2));
        }
        let mut coarse = feats.pop().unwrap();
        for (k, layers) in self.propagation.iter().enumerate() {
            let level = self.config.levels.len() - 1 - k; // interpolate level+1 onto level
            let fine = feats.pop().unwrap();
            let [_, n_fine, _] = fine.dims();
            let [_, n_coarse, c] = coarse.dims();
            let (idx, w) = &h.interpolation[level];
            let picked = coarse
                .reshape([f * n_coarse, c])
                .select(0, int_tensor(idx.clone(), [idx.len()], &device));
            let weights = tensor(w.clone(), [f * n_fine * 3, 1], &device);
            let interpolated =
                (picked * weights).reshape([f * n_fine, 3, c]).sum_dim(1).reshape([f, n_fine, c]);
            coarse = mlp(layers, Tensor::cat(vec![fine, interpolated], 2));
        }
        let x = linear(&self.head, coarse);
        let x = group_norm_act(&self.head_norm, x.swap_dims(1, 2), Some(Activation::Relu));
        let x = x.swap_dims(1, 2);
        linear(&self.out, x)
    }
}
