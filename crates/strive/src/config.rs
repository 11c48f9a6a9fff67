//! The traffic model's config (saved as the checkpoint's `config.toml`) and the shapes of the
//! thesis setting.

use motionkit_core::checkpoint::ModelConfig;
pub use motionkit_core::preset::Preset;
use serde::{Deserialize, Serialize};

/// Past frames and future steps of the thesis setting.
pub const PAST_STEPS: usize = 4;
pub const FUTURE_STEPS: usize = 12;
pub const PAST_FEAT: usize = PAST_STEPS * 5 + 1 + 4;
pub const FUT_FEAT: usize = FUTURE_STEPS * 5;
pub const REL: usize = 6;

/// How the reconstruction NLL is reduced over a vehicle's future steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ReconReduction {
    /// Mean over future steps, as the reference (`TrafficModelLoss`: the NLL of every valid
    /// frame, then `mean()`), so that the KL weight 0.004 and the collision weights weigh
    /// against one frame's error.
    StepMean,
    /// Sum over future steps: what motionkit trained with before 2026-12-18, kept so that those
    /// runs resume unchanged (12x the reference's reconstruction weight at 12 steps). The
    /// value of a `config.toml` without the field.
    #[default]
    StepSum,
}

/// Where training applies the collision penalties of its prior sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TrainingCollisions {
    /// As the reference (`TrafficModelLoss`): the vehicle penalty on the decoded future steps
    /// themselves, the environment penalty on the ego vehicle only (whose recorded track is
    /// certain to be on the road).
    Reference,
    /// Both on the trajectory with its initial state, upsampled 3x (as scenario optimization
    /// applies them), the environment penalty on every vehicle: about 3x the reference's vehicle
    /// term and 6x its environment term at 12 vehicles, which pulls the prior away from the
    /// data. What motionkit trained with before 2026-12-18; the value of a `config.toml`
    /// without the field.
    #[default]
    AllVehiclesUpsampled,
}

/// What the collision penalties of training's prior sample teach.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CollisionGradient {
    /// The decoder and the prior (the reference: the sample is reparameterized). On SUMO
    /// traffic this drives the prior to latents whose vehicles stop where they are, which
    /// never collide: minADE over prior samples rose from 2.4 m to 6.9 m as the penalties came
    /// in (reports/strive/fidelity). The value of a `config.toml` without the field.
    #[default]
    PriorAndDecoder,
    /// The decoder (and the context encoders) only: the prior's mean and variance are held
    /// constant in the penalties, so only the KL moves the prior.
    DecoderOnly,
}

/// The map patch the autoregressive decoder reads again at every step around each vehicle's
/// current decoded pose: bilinear reads of the 4 px/m map raster (`MapRaster::patch`) on a
/// `rows x cols` grid spanning `extent` `[x0, x1, y0, y1]` (m, vehicle frame, ends included),
/// encoded by an MLP into a `feat`-wide part of the decoder's node features. The reference
/// re-crops and re-encodes its 4 px/m map at every decoder step; the context's single crop of
/// the `small` preset (1.2 m per pixel, at the last past frame) cannot place a vehicle within
/// its 3.2 m lane (reports/strive/fidelity). The one-shot decoder (`autoregress = false`)
/// reads it once, at the initial pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepMapConfig {
    pub extent: [f64; 4],
    pub rows: usize,
    pub cols: usize,
    /// Differentiate the reads to first order in the decoded pose (the bilinear slopes of the
    /// raster), as the reference's `grid_sample` is, so that training sees how a control
    /// changes what the next steps read. Off (the value of a `config.toml` without the field),
    /// the reads are constants of the pose: on SUMO's binary rasters the slopes are 4 per metre
    /// on every edge, and both runs with them diverged by step 2200
    /// (reports/strive/fidelity).
    #[serde(default)]
    pub pose_gradient: bool,
}

impl StepMapConfig {
    /// 6 rows every 3 m from 2 m behind to 13 m ahead, 33 columns every 0.25 m (the raster's
    /// pixel) across 8 m: the vehicle's own lane and half of each neighbour.
    pub fn standard() -> StepMapConfig {
        StepMapConfig { extent: [-2.0, 13.0, -4.0, 4.0], rows: 6, cols: 33, pose_gradient: false }
    }

    /// Inputs of the patch encoder: map layers x rows x cols.
    pub fn inputs(&self) -> usize {
        motionkit_data::roadnet::LAYERS.len() * self.rows * self.cols
    }

    /// The patch's points in the vehicle's frame, row-major (`roadnet::patch_points`).
    pub fn points(&self) -> Vec<[f64; 2]> {
        motionkit_data::roadnet::patch_points(self.extent, self.rows, self.cols)
    }
}

/// Model, data and loss settings (saved as the checkpoint's `config.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StriveConfig {
    pub preset: Preset,
    pub max_agents: usize,
    /// Map crop: pixels per side and extent `[x0, x1, y0, y1]` in the vehicle frame (m).
    pub crop_px: usize,
    pub crop_extent: [f64; 4],
    pub map_channels: Vec<usize>,
    pub feat: usize,
    pub hidden: usize,
    pub mlp_layers: usize,
    pub latent: usize,
    pub gru: usize,
    pub pos_scale: f64,
    pub speed_scale: f64,
    pub accel_scale: f64,
    pub steer_scale: f64,
    /// Ablations (Table 4.5).
    pub bicycle: bool,
    pub autoregress: bool,
    pub env_loss: bool,
    /// Loss weights: KL (annealed linearly over `kl_anneal` steps), vehicle and environment
    /// collision penalties on a prior sample.
    pub kl_weight: f64,
    pub kl_anneal: usize,
    pub w_vehicle: f64,
    pub w_env: f64,
    pub input_noise: f64,
    /// Reduction of the reconstruction NLL over the future steps.
    #[serde(default)]
    pub recon: ReconReduction,
    /// Where the collision penalties of training apply.
    #[serde(default)]
    pub training_collisions: TrainingCollisions,
    /// The collision penalties weigh nothing before this step and then rise linearly to
    /// `w_vehicle` and `w_env` over `kl_anneal` steps. From step 0 (the reference, and the value
    /// of a `config.toml` without the field) they drive the prior, before the KL has pulled
    /// it onto the posterior, to latents that decode to vehicles that stop where they are.
    #[serde(default)]
    pub collision_start: usize,
    /// What the collision penalties teach.
    #[serde(default)]
    pub collision_gradient: CollisionGradient,
    /// Weight of an environment penalty on the posterior sample's decoded steps, over every
    /// vehicle whose recorded future stays on the road; it rises with the collision penalties
    /// (`collision_start`). Not in the thesis or its reference, whose environment penalty is
    /// on the ego of a prior sample (`w_env`): this one teaches the decoder to keep a
    /// reconstruction on the road without moving the prior. 0 (a `config.toml` without the
    /// field) is off.
    #[serde(default)]
    pub w_env_posterior: f64,
    /// The decoder's per-step map patch; none (the presets, and a `config.toml` without the
    /// field) decodes from the context's crop alone. `strive train --step-map` sets
    /// [`StepMapConfig::standard`].
    #[serde(default)]
    pub step_map: Option<StepMapConfig>,
}

impl StriveConfig {
    /// `small`: CPU-sized (64 px crops at 1.2 m/px, 4 convolutions, 128-wide MLPs);
    /// `paper`: the reference sizes (256 px crops, 6 convolutions); `tiny`: tests.
    pub fn preset(preset: Preset) -> StriveConfig {
        let small = StriveConfig {
            preset: Preset::Small,
            max_agents: 12,
            crop_px: 64,
            crop_extent: [-17.0, 60.0, -38.5, 38.5],
            map_channels: vec![16, 32, 64, 64],
            feat: 64,
            hidden: 128,
            mlp_layers: 3,
            latent: 32,
            gru: 64,
            pos_scale: 15.0,
            speed_scale: 10.0,
            accel_scale: 4.0,
            steer_scale: 2.0,
            bicycle: true,
            autoregress: true,
            env_loss: true,
            kl_weight: 0.004,
            kl_anneal: 2000,
            w_vehicle: 0.05,
            w_env: 0.1,
            input_noise: 0.01,
            recon: ReconReduction::StepMean,
            training_collisions: TrainingCollisions::Reference,
            collision_start: 1000,
            collision_gradient: CollisionGradient::DecoderOnly,
            w_env_posterior: 0.0,
            step_map: None,
        };
        match preset {
            Preset::Small => small,
            Preset::Paper => StriveConfig {
                preset: Preset::Paper,
                crop_px: 256,
                map_channels: vec![16, 32, 64, 64, 128, 128],
                ..small
            },
            Preset::Tiny => StriveConfig {
                preset: Preset::Tiny,
                max_agents: 6,
                crop_px: 16,
                map_channels: vec![8, 8],
                feat: 16,
                hidden: 32,
                mlp_layers: 2,
                latent: 8,
                gru: 16,
                kl_anneal: 10,
                collision_start: 0,
                ..small
            },
        }
    }
}

impl ModelConfig for StriveConfig {
    fn validate(&self) -> Result<(), String> {
        let widths = [
            ("max_agents", self.max_agents),
            ("crop_px", self.crop_px),
            ("feat", self.feat),
            ("hidden", self.hidden),
            ("latent", self.latent),
            ("gru", self.gru),
        ];
        if let Some((name, _)) = widths.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{name}: expected a positive number, found 0"));
        }
        if self.mlp_layers == 0 {
            return Err("mlp_layers: expected at least 1 layer, found 0".into());
        }
        if self.map_channels.is_empty() || self.map_channels.contains(&0) {
            return Err(format!(
                "map_channels: expected at least one positive channel count, found {:?}",
                self.map_channels
            ));
        }
        if self.crop_px >> self.map_channels.len() == 0 {
            return Err(format!(
                "map_channels: {} stride-2 convolutions leave nothing of a {} px crop",
                self.map_channels.len(),
                self.crop_px
            ));
        }
        let [x0, x1, y0, y1] = self.crop_extent;
        if !(x0 < x1 && y0 < y1) {
            return Err(format!(
                "crop_extent: expected [x0, x1, y0, y1] with x0 < x1 and y0 < y1, found {:?}",
                self.crop_extent
            ));
        }
        let scales = [
            ("pos_scale", self.pos_scale),
            ("speed_scale", self.speed_scale),
            ("accel_scale", self.accel_scale),
            ("steer_scale", self.steer_scale),
        ];
        if let Some((name, v)) = scales.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("{name}: expected a positive number, found {v}"));
        }
        let weights = [
            ("kl_weight", self.kl_weight),
            ("w_vehicle", self.w_vehicle),
            ("w_env", self.w_env),
            ("input_noise", self.input_noise),
            ("w_env_posterior", self.w_env_posterior),
        ];
        if let Some((name, v)) = weights.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(format!("{name}: expected a non-negative number, found {v}"));
        }
        if let Some(m) = &self.step_map {
            if m.rows == 0 || m.cols == 0 {
                return Err(format!(
                    "step_map: expected at least 1 row and 1 column, found {} x {}",
                    m.rows, m.cols
                ));
            }
            let [x0, x1, y0, y1] = m.extent;
            if !(x0 <= x1 && y0 <= y1 && m.extent.iter().all(|v| v.is_finite())) {
                return Err(format!(
                    "step_map.extent: expected finite [x0, x1, y0, y1] with x0 <= x1 and y0 <= y1, found {:?}",
                    m.extent
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_bad_values_are_named() {
        for p in [Preset::Small, Preset::Paper, Preset::Tiny] {
            StriveConfig::preset(p).validate().unwrap();
        }
        let mut c = StriveConfig::preset(Preset::Small);
        c.mlp_layers = 0;
        assert!(c.validate().unwrap_err().starts_with("mlp_layers"));
        let mut c = StriveConfig::preset(Preset::Small);
        c.map_channels = vec![8; 7];
        assert!(c.validate().unwrap_err().starts_with("map_channels"));
        let mut c = StriveConfig::preset(Preset::Small);
        c.step_map = Some(StepMapConfig { cols: 0, ..StepMapConfig::standard() });
        assert!(c.validate().unwrap_err().starts_with("step_map:"));
    }
}
