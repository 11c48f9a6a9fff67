//! TRACE configuration: model sizes, data windows, diffusion and training settings, with `small` and `paper` presets.

use serde::{Deserialize, Serialize};

/// Per-channel normalization of states `(x, y, speed, yaw)` and actions `(acc, yaw rate)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Norm {
    pub state_mean: [f64; 4],
    pub state_std: [f64; 4],
    pub action_mean: [f64; 2],
    pub action_std: [f64; 2],
}

impl Default for Norm {
    fn default() -> Self {
        Self { state_mean: [0.0; 4], state_std: [1.0; 4], action_mean: [0.0; 2], action_std: [1.0; 2] }
    }
}

/// Everything that defines a TRACE model. Saved as `config.toml` beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceConfig {
    pub preset: String,
    /// Past frames including the current one (3 s at 10 Hz + 1).
    pub history: usize,
    /// Future steps (5.2 s at 10 Hz).
    pub horizon: usize,
    pub dt: f64,
    /// Neighbours kept per sample (nearest at the current frame).
    pub max_neighbors: usize,
    /// Local map crop: pixels per side and metres per pixel (ego at the centre, heading along +x).
    pub crop_px: usize,
    pub crop_res: f64,
    /// Map encoder: stride-2 conv channels and the feature-grid channels.
    pub map_channels: Vec<usize>,
    pub map_feat: usize,
    /// History encoder widths after the flattened input (ego and neighbours, LayerNorm).
    pub hist_widths: Vec<usize>,
    /// U-Net channel multipliers after the input (each level halves the time length, but the last).
    pub unet_dims: Vec<usize>,
    pub time_dim: usize,
    /// Diffusion steps.
    pub steps: usize,
    /// Unicycle limits.
    pub acc_range: (f64, f64),
    pub yaw_rate_max: f64,
    pub v_max: f64,
    /// Classifier-free training: probabilities of dropping the map and the neighbours.
    pub drop_map: f64,
    pub drop_neighbors: f64,
    pub norm: Norm,
}

impl TraceConfig {
    /// Reference sizes (reference-implementations.md section 4), except the map encoder: a
    /// 4-level CNN instead of ResNet-18 (the feature grid still has 32 channels).
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            history: 31,
            horizon: 52,
            dt: 0.1,
            max_neighbors: 16,
            crop_px: 224,
            crop_res: 1.0 / 12.0,
            map_channels: vec![32, 64, 64, 64],
            map_feat: 32,
            hist_widths: vec![248, 128, 128],
            unet_dims: vec![64, 128, 256],
            time_dim: 32,
            steps: 100,
            acc_range: (-10.0, 8.0),
            yaw_rate_max: std::f64::consts::TAU,
            v_max: 40.0,
            drop_map: 0.1,
            drop_neighbors: 0.1,
            norm: Norm::default(),
        }
    }

    /// Small CPU model: U-Net 32/64/128, 64x64 crop at 0.3 m/px, 16x16 feature grid.
    pub fn small() -> Self {
        Self {
            preset: "small".into(),
            max_neighbors: 12,
            crop_px: 64,
            crop_res: 0.3,
            map_channels: vec![16, 32],
            hist_widths: vec![128, 64, 64],
            unet_dims: vec![32, 64, 128],
            ..Self::paper()
        }
    }

    /// Tiny model for tests.
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            max_neighbors: 4,
            crop_px: 16,
            crop_res: 1.0,
            map_channels: vec![8],
            map_feat: 8,
            hist_widths: vec![32, 16],
            unet_dims: vec![16, 16],
            time_dim: 16,
            steps: 20,
            ..Self::paper()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "small" => Some(Self::small()),
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Channels per future step fed to the U-Net: normalized states (4) + actions (2) + map features.
    pub fn unet_in(&self) -> usize {
        6 + self.map_feat
    }

    /// Half the side of the crop in metres.
    pub fn crop_half(&self) -> f64 {
        self.crop_px as f64 * self.crop_res / 2.0
    }

    /// Per-step features of a history: (x, y, hx, hy, speed, length, width, available).
    pub const HIST_FEATS: usize = 8;
}
