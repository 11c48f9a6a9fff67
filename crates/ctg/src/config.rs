//! The CTG config: features (windows, map crop, normalization), the denoiser's sizes and the
//! diffusion process, nested in [`CtgConfig`] with presets `tiny | small | paper`.

use motionkit_core::checkpoint::ModelConfig;
pub use motionkit_core::guided::Sampler;
pub use motionkit_core::preset::Preset;
use serde::{Deserialize, Serialize};

/// Mean and standard deviation of the model's inputs, measured on the training data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Of the per-step state features `(x, y, cos h, sin h, speed)` in the ego frame.
    pub state_mean: Vec<f64>,
    pub state_std: Vec<f64>,
    /// Of the actions `(acceleration m/s^2, steering state k)`.
    pub action_mean: Vec<f64>,
    pub action_std: Vec<f64>,
}

impl Default for Normalization {
    fn default() -> Self {
        Normalization {
            state_mean: vec![20.0, 0.0, 0.9, 0.0, 8.0],
            state_std: vec![20.0, 3.0, 0.3, 0.3, 5.0],
            action_mean: vec![0.0, 0.0],
            action_std: vec![1.0, 0.1],
        }
    }
}

/// What a sample holds: the windows of the traffic data and the heading-aligned map crop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    /// Frames of history, the current one included (the dataset's `past`).
    pub past: usize,
    /// Future steps denoised (the dataset's `future`).
    pub future: usize,
    /// Seconds per step (the dataset's `dt`).
    pub dt: f64,
    pub max_neighbors: usize,
    /// Crop side in pixels.
    pub crop_px: usize,
    /// Local extent of the crop `[x0, x1, y0, y1]` in metres (x forward, y left).
    pub crop_extent: [f64; 4],
    pub normalization: Normalization,
}

impl FeatureConfig {
    /// Numbers per history frame: `(x, y, cos h, sin h, speed, length, width, present)`.
    pub const HIST_FEATS: usize = 8;
    /// Numbers per future state fed to the U-Net: `(x, y, cos h, sin h, speed)`.
    pub const STATE_FEATS: usize = 5;

    fn validate(&self) -> Result<(), String> {
        if self.past < 2 || self.future == 0 {
            return Err(format!(
                "features.past/future: expected past >= 2 and future >= 1, found {}/{}",
                self.past, self.future
            ));
        }
        if !(self.dt > 0.0 && self.dt.is_finite()) {
            return Err(format!("features.dt: expected a positive number, found {}", self.dt));
        }
        let [x0, x1, y0, y1] = self.crop_extent;
        if !(x0 < 0.0 && x1 > 0.0 && y0 < 0.0 && y1 > 0.0) {
            return Err(format!(
                "features.crop_extent: expected [x0 < 0, x1 > 0, y0 < 0, y1 > 0] around the vehicle, found {:?}",
                self.crop_extent
            ));
        }
        if self.crop_px < 4 {
            return Err(format!("features.crop_px: expected at least 4, found {}", self.crop_px));
        }
        let n = &self.normalization;
        let sizes = [
            (&n.state_mean, Self::STATE_FEATS),
            (&n.state_std, Self::STATE_FEATS),
            (&n.action_mean, 2),
            (&n.action_std, 2),
        ];
        if sizes.iter().any(|(v, len)| v.len() != *len)
            || n.state_std.iter().chain(&n.action_std).any(|s| !(*s > 0.0 && s.is_finite()))
        {
            return Err("features.normalization: expected 5 state and 2 action means and positive standard deviations".into());
        }
        Ok(())
    }
}

/// Sizes of the denoiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenoiserConfig {
    /// Widths of the history MLPs (ego and neighbours); the last is the feature width.
    pub hist_widths: Vec<usize>,
    /// Channels of the stride-2 map CNN.
    pub map_channels: Vec<usize>,
    /// Channels of the map feature grid queried along the trajectory.
    pub map_feat: usize,
    pub unet_widths: Vec<usize>,
    pub time_dim: usize,
}

/// The diffusion process (cosine schedule of `steps`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiffusionConfig {
    pub steps: usize,
    #[serde(default)]
    pub sampler: Sampler,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CtgConfig {
    pub preset: Preset,
    pub features: FeatureConfig,
    pub denoiser: DenoiserConfig,
    pub diffusion: DiffusionConfig,
}

impl CtgConfig {
    /// The CTG paper's sizes (its diffuser follows the BITS/TRACE U-Net: widths 64/128/256,
    /// 100 diffusion steps) on the SUMO data's 2 Hz windows (2 s past, 6 s future) instead of
    /// nuScenes' 10 Hz.
    pub fn paper() -> Self {
        CtgConfig {
            preset: Preset::Paper,
            features: FeatureConfig {
                past: 4,
                future: 12,
                dt: 0.5,
                max_neighbors: 12,
                crop_px: 112,
                crop_extent: [-16.0, 96.0, -56.0, 56.0],
                normalization: Normalization::default(),
            },
            denoiser: DenoiserConfig {
                hist_widths: vec![128, 128],
                map_channels: vec![32, 64, 64],
                map_feat: 32,
                unet_widths: vec![64, 128, 256],
                time_dim: 32,
            },
            diffusion: DiffusionConfig { steps: 100, sampler: Sampler::Ddpm },
        }
    }

    /// The shipped CPU model: U-Net 32/64, a 48 px crop at 1.5 m/px, 100 diffusion steps.
    pub fn small() -> Self {
        let paper = Self::paper();
        CtgConfig {
            preset: Preset::Small,
            features: FeatureConfig {
                max_neighbors: 8,
                crop_px: 48,
                crop_extent: [-12.0, 60.0, -36.0, 36.0],
                ..paper.features
            },
            denoiser: DenoiserConfig {
                hist_widths: vec![64, 64],
                map_channels: vec![16, 32],
                map_feat: 16,
                unet_widths: vec![32, 64],
                time_dim: 32,
            },
            ..paper
        }
    }

    /// Tiny model for tests.
    pub fn tiny() -> Self {
        let paper = Self::paper();
        CtgConfig {
            preset: Preset::Tiny,
            features: FeatureConfig {
                max_neighbors: 4,
                crop_px: 16,
                crop_extent: [-8.0, 40.0, -24.0, 24.0],
                ..paper.features
            },
            denoiser: DenoiserConfig {
                hist_widths: vec![32, 16],
                map_channels: vec![8],
                map_feat: 8,
                unet_widths: vec![16, 16],
                time_dim: 16,
            },
            diffusion: DiffusionConfig { steps: 20, sampler: Sampler::Ddpm },
        }
    }

    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Tiny => Self::tiny(),
            Preset::Small => Self::small(),
            Preset::Paper => Self::paper(),
        }
    }

    /// Channels per future step fed to the U-Net: states, noisy actions and map features.
    pub fn unet_in(&self) -> usize {
        FeatureConfig::STATE_FEATS + 2 + self.denoiser.map_feat
    }
}

impl ModelConfig for CtgConfig {
    fn validate(&self) -> Result<(), String> {
        self.features.validate()?;
        let d = &self.denoiser;
        if d.hist_widths.is_empty() || d.hist_widths.contains(&0) {
            return Err(format!(
                "denoiser.hist_widths: expected positive widths, found {:?}",
                d.hist_widths
            ));
        }
        if d.map_channels.is_empty() || d.map_channels.iter().any(|c| *c == 0 || c % 8 != 0) {
            return Err(format!(
                "denoiser.map_channels: expected positive multiples of 8 (group norm), found {:?}",
                d.map_channels
            ));
        }
        if d.unet_widths.is_empty() || d.unet_widths.iter().any(|w| *w == 0 || w % 8 != 0) {
            return Err(format!(
                "denoiser.unet_widths: expected at least one level, each a positive multiple of 8 (group norm), found {:?}",
                d.unet_widths
            ));
        }
        let factor = 1usize << (d.unet_widths.len() - 1);
        if !self.features.future.is_multiple_of(factor) {
            return Err(format!(
                "features.future: {} is not divisible by {factor}, the U-Net's downsampling with {} levels",
                self.features.future,
                d.unet_widths.len()
            ));
        }
        if d.time_dim == 0 || !d.time_dim.is_multiple_of(2) || d.map_feat == 0 {
            return Err(format!(
                "denoiser.time_dim/map_feat: expected a positive even time width and positive map features, found {}/{}",
                d.time_dim, d.map_feat
            ));
        }
        if self.diffusion.steps == 0 {
            return Err("diffusion.steps: expected at least 1".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_bad_values_are_named() {
        for p in [Preset::Tiny, Preset::Small, Preset::Paper] {
            CtgConfig::preset(p).validate().unwrap();
        }
        let mut c = CtgConfig::small();
        c.features.future = 11;
        assert!(c.validate().unwrap_err().starts_with("features.future"));
        let mut c = CtgConfig::small();
        c.features.crop_extent = [1.0, 2.0, -1.0, 1.0];
        assert!(c.validate().unwrap_err().starts_with("features.crop_extent"));
        let mut c = CtgConfig::small();
        c.features.normalization.action_std[1] = 0.0;
        assert!(c.validate().unwrap_err().starts_with("features.normalization"));
    }
}
