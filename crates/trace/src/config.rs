//! TRACE configuration, the burn way: one config per concern, nested in [`TraceConfig`], with
//! `small`, `paper` and `tiny` presets and a [`ModelConfig::validate`] called on load.
//!
//! * [`FeatureConfig`]: what a training sample is (windows, neighbours, map crop, the unicycle
//!   limits its actions obey, the normalization of states and actions). TRACE and the VAE
//!   baseline share it.
//! * [`ContextEncoderConfig`]: the history and map encoders (shared with the VAE baseline).
//! * [`DenoiserConfig`]: the temporal U-Net. [`DiffusionConfig`]: the noise schedule.
//! * [`ContextDropout`]: classifier-free training dropout of the map and the neighbours.

use motionkit_core::checkpoint::ModelConfig;
pub use motionkit_core::preset::Preset;
use serde::{Deserialize, Serialize};

/// Per-channel normalization of states `(x, y, speed, yaw)` and actions `(acc, yaw rate)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub state_mean: [f64; 4],
    pub state_std: [f64; 4],
    pub action_mean: [f64; 2],
    pub action_std: [f64; 2],
}

impl Default for Normalization {
    fn default() -> Self {
        Self {
            state_mean: [0.0; 4],
            state_std: [1.0; 4],
            action_mean: [0.0; 2],
            action_std: [1.0; 2],
        }
    }
}

/// Limits of the unicycle actions and states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UnicycleLimits {
    /// Accelerations are clamped to `[acc_min, acc_max]` (m/s^2).
    pub acc_min: f64,
    pub acc_max: f64,
    /// Yaw rates to `[-yaw_rate_max, yaw_rate_max]` (rad/s).
    pub yaw_rate_max: f64,
    /// Speeds to `[0, speed_max]` (m/s).
    pub speed_max: f64,
}

/// What one agent-centric sample is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    /// Past frames including the current one (3 s at 10 Hz + 1).
    pub history: usize,
    /// Future steps (5.2 s at 10 Hz).
    pub horizon: usize,
    /// Seconds per step.
    pub dt: f64,
    /// Neighbours kept per sample (nearest at the current frame).
    pub max_neighbors: usize,
    /// Local map crop: pixels per side and metres per pixel (ego at the centre, heading along +x).
    pub crop_px: usize,
    pub crop_res: f64,
    pub limits: UnicycleLimits,
    /// Computed from the training data when a run starts.
    pub normalization: Normalization,
}

impl FeatureConfig {
    /// Per-step features of a history: (x, y, hx, hy, speed, length, width, available).
    pub const HIST_FEATS: usize = 8;

    /// Half the side of the crop in metres.
    pub fn crop_half(&self) -> f64 {
        self.crop_px as f64 * self.crop_res / 2.0
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        if self.history < 2 {
            return Err(format!(
                "features.history: expected at least 2 frames, found {}",
                self.history
            ));
        }
        if self.horizon == 0 || self.max_neighbors == 0 || self.crop_px == 0 {
            return Err("features: horizon, max_neighbors and crop_px must be positive".into());
        }
        let positive = [
            ("dt", self.dt),
            ("crop_res", self.crop_res),
            ("limits.speed_max", self.limits.speed_max),
        ];
        if let Some((name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("features.{name}: expected a positive number, found {v}"));
        }
        if self.limits.acc_min.partial_cmp(&self.limits.acc_max) != Some(std::cmp::Ordering::Less) {
            return Err(format!(
                "features.limits: expected acc_min < acc_max, found {} and {}",
                self.limits.acc_min, self.limits.acc_max
            ));
        }
        let n = &self.normalization;
        if n.state_std.iter().chain(&n.action_std).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("features.normalization: every std must be a positive number".into());
        }
        Ok(())
    }
}

/// Encoders of the ego and neighbour histories (MLPs with LayerNorm) and of the local map (a
/// stride-2 CNN giving a feature grid).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContextEncoderConfig {
    /// History encoder widths after the flattened input.
    pub hist_widths: Vec<usize>,
    /// Map encoder: channels of each stride-2 convolution.
    pub map_channels: Vec<usize>,
    /// Channels of the map feature grid.
    pub map_feat: usize,
}

impl ContextEncoderConfig {
    /// Width of one encoded history.
    pub fn hist_dim(&self) -> usize {
        self.hist_widths.last().copied().unwrap_or(0)
    }

    pub(crate) fn validate(&self, section: &str, crop_px: usize) -> Result<(), String> {
        if self.hist_widths.is_empty() || self.hist_widths.contains(&0) {
            return Err(format!(
                "{section}.hist_widths: expected at least one positive width, found {:?}",
                self.hist_widths
            ));
        }
        if self.map_channels.is_empty() || self.map_channels.contains(&0) || self.map_feat == 0 {
            return Err(format!(
                "{section}.map_channels and map_feat: expected positive channel counts, found {:?} and {}",
                self.map_channels, self.map_feat
            ));
        }
        // GroupNorm with 8 groups over the map channels
        if let Some(c) = self.map_channels.iter().chain([&self.map_feat]).find(|c| *c % 8 != 0) {
            return Err(format!(
                "{section}.map_channels: every channel count must be a multiple of 8 (group norm), found {c}"
            ));
        }
        let halvings = self.map_channels.len();
        if crop_px >> halvings == 0 {
            return Err(format!(
                "{section}.map_channels: {halvings} stride-2 convolutions leave nothing of a {crop_px} px crop"
            ));
        }
        Ok(())
    }
}

/// The temporal U-Net denoiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenoiserConfig {
    pub context: ContextEncoderConfig,
    /// Channel width of each U-Net level (each level but the last halves the time length).
    pub unet_widths: Vec<usize>,
    /// Width of the diffusion-step embedding.
    pub time_dim: usize,
}

/// The diffusion process (cosine schedule).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiffusionConfig {
    /// The schedule's K (cosine betas); noise levels of every sampler are taken from it.
    pub steps: usize,
    /// The sampler this checkpoint is meant for: DDPM for trained models, DDIM for distilled
    /// ones.
    #[serde(default)]
    pub sampler: Sampler,
    /// Denoising steps of a distilled model (evenly spread over `0..K`); `None`: any.
    #[serde(default)]
    pub sample_steps: Option<usize>,
}

pub use motionkit_core::guided::Sampler;

/// Classifier-free training: probabilities of dropping the map and the neighbours of a sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContextDropout {
    pub map: f64,
    pub neighbors: f64,
}

/// What classifier-free dropout removed from one sample's context.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dropped {
    pub map: bool,
    pub neighbors: bool,
}

impl ContextDropout {
    /// Draw one sample's dropout: the map first, then the neighbours.
    pub fn draw(&self, rng: &mut motionkit_core::rng::Rng) -> Dropped {
        let map = rng.bernoulli(self.map);
        Dropped { map, neighbors: rng.bernoulli(self.neighbors) }
    }

    pub(crate) fn validate(&self, section: &str) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.map) || !(0.0..=1.0).contains(&self.neighbors) {
            return Err(format!(
                "{section}: expected probabilities in [0, 1], found {} and {}",
                self.map, self.neighbors
            ));
        }
        Ok(())
    }
}

/// Terms of the training loss beyond the reference's denoising loss.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    /// Weight of the obstacle term: the clean prediction's overlap (m) with the obstacles of
    /// its own map crop, a mean over the batch's future steps, on the samples whose map the
    /// model saw. 0 (the reference's loss) leaves it out. Not part of the thesis's TRACE.
    #[serde(default)]
    pub obstacle_weight: f64,
}

/// Everything that defines a TRACE model. Saved as `config.toml` beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceConfig {
    pub preset: Preset,
    pub features: FeatureConfig,
    pub denoiser: DenoiserConfig,
    pub diffusion: DiffusionConfig,
    pub dropout: ContextDropout,
    /// Checkpoints made before this section existed read as the reference's loss.
    #[serde(default)]
    pub loss: LossConfig,
}

impl TraceConfig {
    /// Denoising steps when a user names none: a distilled model's own count, else the full K.
    pub fn default_sample_steps(&self) -> usize {
        self.diffusion.sample_steps.unwrap_or(self.diffusion.steps)
    }

    /// The sizes of the public TRACE reference code, except the map encoder: a
    /// 4-level CNN instead of ResNet-18 (the feature grid still has 32 channels).
    pub fn paper() -> Self {
        Self {
            preset: Preset::Paper,
            features: FeatureConfig {
                history: 31,
                horizon: 52,
                dt: 0.1,
                max_neighbors: 16,
                crop_px: 224,
                crop_res: 1.0 / 12.0,
                limits: UnicycleLimits {
                    acc_min: -10.0,
                    acc_max: 8.0,
                    yaw_rate_max: std::f64::consts::TAU,
                    speed_max: 40.0,
                },
                normalization: Normalization::default(),
            },
            denoiser: DenoiserConfig {
                context: ContextEncoderConfig {
                    hist_widths: vec![248, 128, 128],
                    map_channels: vec![32, 64, 64, 64],
                    map_feat: 32,
                },
                unet_widths: vec![64, 128, 256],
                time_dim: 32,
            },
            diffusion: DiffusionConfig { steps: 100, sampler: Sampler::Ddpm, sample_steps: None },
            dropout: ContextDropout { map: 0.1, neighbors: 0.1 },
            loss: LossConfig::default(),
        }
    }

    /// Small CPU model: U-Net 32/64/128, 64x64 crop at 0.3 m/px, 16x16 feature grid.
    pub fn small() -> Self {
        let paper = Self::paper();
        Self {
            preset: Preset::Small,
            features: FeatureConfig {
                max_neighbors: 12,
                crop_px: 64,
                crop_res: 0.3,
                ..paper.features
            },
            denoiser: DenoiserConfig {
                context: ContextEncoderConfig {
                    hist_widths: vec![128, 64, 64],
                    map_channels: vec![16, 32],
                    map_feat: 32,
                },
                unet_widths: vec![32, 64, 128],
                time_dim: 32,
            },
            ..paper
        }
    }

    /// Tiny model for tests.
    pub fn tiny() -> Self {
        let paper = Self::paper();
        Self {
            preset: Preset::Tiny,
            features: FeatureConfig {
                max_neighbors: 4,
                crop_px: 16,
                crop_res: 1.0,
                ..paper.features
            },
            denoiser: DenoiserConfig {
                context: ContextEncoderConfig {
                    hist_widths: vec![32, 16],
                    map_channels: vec![8],
                    map_feat: 8,
                },
                unet_widths: vec![16, 16],
                time_dim: 16,
            },
            diffusion: DiffusionConfig { steps: 20, sampler: Sampler::Ddpm, sample_steps: None },
            ..paper
        }
    }

    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Small => Self::small(),
            Preset::Paper => Self::paper(),
            Preset::Tiny => Self::tiny(),
        }
    }

    /// Channels per future step fed to the U-Net: normalized states (4) + actions (2) + map
    /// features.
    pub fn unet_in(&self) -> usize {
        6 + self.denoiser.context.map_feat
    }
}

impl ModelConfig for TraceConfig {
    fn validate(&self) -> Result<(), String> {
        self.features.validate()?;
        self.denoiser.context.validate("denoiser.context", self.features.crop_px)?;
        let widths = &self.denoiser.unet_widths;
        if widths.is_empty() || widths.iter().any(|w| *w == 0 || w % 8 != 0) {
            return Err(format!(
                "denoiser.unet_widths: expected at least one level, each a positive multiple of 8 (group norm), found {widths:?}"
            ));
        }
        let factor = 1usize << (widths.len() - 1);
        if !self.features.horizon.is_multiple_of(factor) {
            return Err(format!(
                "features.horizon: {} is not divisible by {factor}, the U-Net's downsampling with {} levels",
                self.features.horizon,
                widths.len()
            ));
        }
        let w = self.loss.obstacle_weight;
        if !(w.is_finite() && w >= 0.0) {
            return Err(format!("loss.obstacle_weight: expected a number >= 0, found {w}"));
        }
        if self.denoiser.time_dim == 0 || !self.denoiser.time_dim.is_multiple_of(2) {
            return Err(format!(
                "denoiser.time_dim: expected a positive even width, found {}",
                self.denoiser.time_dim
            ));
        }
        if self.diffusion.steps == 0 {
            return Err("diffusion.steps: expected at least 1".into());
        }
        self.dropout.validate("dropout")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_bad_combinations_are_named() {
        for p in [Preset::Paper, Preset::Small, Preset::Tiny] {
            TraceConfig::preset(p).validate().unwrap();
            assert_eq!(Preset::parse(p.name()), Some(p));
        }
        let mut c = TraceConfig::small();
        c.features.horizon = 51;
        assert!(c.validate().unwrap_err().starts_with("features.horizon"));
        let mut c = TraceConfig::small();
        c.denoiser.context.hist_widths.clear();
        assert!(c.validate().unwrap_err().starts_with("denoiser.context.hist_widths"));
        let mut c = TraceConfig::small();
        c.denoiser.unet_widths.clear();
        assert!(c.validate().unwrap_err().starts_with("denoiser.unet_widths"));
        let mut c = TraceConfig::small();
        c.features.normalization.state_std[2] = 0.0;
        assert!(c.validate().unwrap_err().contains("normalization"));
    }
}
