//! A trained controller walking a given path: loading a checkpoint, path files, the closed-loop
//! simulation and its outputs (`follow.json`, `follow.npz`, `follow.bvh`, `follow.gif`).

use std::path::Path;

use burn::module::Module;
use motionkit_base::Rng;
use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_core::backend::{Device, tensor, to_vec};
use motionkit_core::checkpoint::{self, ModelConfig};
use motionkit_core::rl::RunningNorm;
use motionkit_data::npz::{self, Npy, Npz};
use motionkit_geometry::rot3::{self, Mat3};
use serde::{Deserialize, Serialize};

use crate::env::{Env, Outcome, World};
use crate::features::BodyState;
use crate::humanoid::BODY_COUNT;
use crate::motion::SMPL22_OF_BODY;
use crate::policy::{PolicyConfig, PolicyNet, style_reward};
use crate::trajectory::Path2;
use crate::{Error, Result};

/// The normalizers a checkpoint needs besides its weights (`normalizers.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Normalizers {
    pub obs: RunningNorm,
    pub amp: RunningNorm,
    pub disc_reward_scale: f32,
}

pub const NORMALIZERS_FILE: &str = "normalizers.json";

/// A trained controller on the plain (inference) device.
pub struct Controller {
    pub config: PolicyConfig,
    pub net: PolicyNet,
    pub norms: Normalizers,
    device: Device,
}

impl Controller {
    /// Load `dir` (`config.toml`, `model.safetensors`, `normalizers.json`) and check it fits
    /// the world's observations.
    pub fn load(dir: &Path, world: &World, device: &Device) -> Result<Controller> {
        let config: PolicyConfig = checkpoint::load_config(dir)?;
        config.validate().map_err(|e| Error::invalid(dir.join("config.toml").display(), e))?;
        if config.obs_dim != world.obs_dim() || config.amp_dim != world.amp_dim() {
            return Err(Error::invalid(
                dir.join("config.toml").display(),
                format!(
                    "obs_dim {} / amp_dim {}: this humanoid's observations have {} / {} values",
                    config.obs_dim,
                    config.amp_dim,
                    world.obs_dim(),
                    world.amp_dim()
                ),
            ));
        }
        let net = checkpoint::load_weights(dir, config.init(device))?;
        let path = dir.join(NORMALIZERS_FILE);
        let text = motionkit_base::fs::read_text(&path)?;
        let norms: Normalizers = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(path.display(), format!("not normalizers: {e}")))?;
        if norms.obs.dim() != config.obs_dim || norms.amp.dim() != config.amp_dim {
            return Err(Error::invalid(path.display(), "sizes differ from config.toml"));
        }
        Ok(Controller { config, net: net.valid(), norms, device: device.clone() })
    }

    /// Deterministic actions (the means) of raw observations `[N, obs_dim]`.
    pub fn act(&self, obs: &[f32]) -> Vec<f32> {
        let mut x = obs.to_vec();
        self.norms.obs.normalize(&mut x);
        let n = x.len() / self.config.obs_dim;
        to_vec(self.net.act(tensor(x, [n, self.config.obs_dim], &self.device)))
    }

    /// Style rewards of raw discriminator windows `[N, amp_dim]`.
    pub fn style_rewards(&self, amp: &[f32]) -> Vec<f32> {
        let mut x = amp.to_vec();
        self.norms.amp.normalize(&mut x);
        let n = x.len() / self.config.amp_dim;
        to_vec(self.net.logit(tensor(x, [n, self.config.amp_dim], &self.device)))
            .into_iter()
            .map(|l| style_reward(l, self.norms.disc_reward_scale))
            .collect()
    }
}

/// A path file: `{"dt": s, "points": [[x, y], ...]}`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PathFile {
    dt: f64,
    points: Vec<[f64; 2]>,
}

/// Fastest path a person is asked to follow (m/s).
pub const MAX_PATH_SPEED: f64 = 10.0;

/// Check a path: at least two points, finite, a positive step, no segment faster than
/// [`MAX_PATH_SPEED`].
pub fn check_path(path: &Path2, at: &str) -> Result<()> {
    if !(path.dt > 0.0 && path.dt.is_finite()) {
        return Err(Error::invalid(
            format!("{at}: dt"),
            format!("expected a positive time step, found {}", path.dt),
        ));
    }
    if path.points.len() < 2 {
        return Err(Error::invalid(
            format!("{at}: points"),
            format!("expected at least 2 points, found {}", path.points.len()),
        ));
    }
    for (i, p) in path.points.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                format!("{at}: points[{i}]"),
                format!("expected finite x, y, found {p:?}"),
            ));
        }
    }
    for (i, w) in path.points.windows(2).enumerate() {
        let speed = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt() / path.dt;
        if speed > MAX_PATH_SPEED {
            return Err(Error::invalid(
                format!("{at}: points[{}]", i + 1),
                format!(
                    "the path moves at {speed:.1} m/s there; a person follows at most {MAX_PATH_SPEED} m/s"
                ),
            ));
        }
    }
    Ok(())
}

/// Read a path from JSON (`{"dt", "points"}`) or CSV (`t,x,y` with a header, evenly spaced).
pub fn read_path(file: &Path) -> Result<Path2> {
    let text = motionkit_base::fs::read_text(file)?;
    let at = file.display().to_string();
    let path = if file.extension().is_some_and(|e| e == "csv") {
        let mut rows = Vec::new();
        for (i, line) in text.lines().enumerate().skip(1) {
            if line.trim().is_empty() {
                continue;
            }
            let v: Vec<f64> = line
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| {
                    Error::invalid(format!("{at}: line {}", i + 1), "expected three numbers t,x,y")
                })?;
            if v.len() != 3 {
                return Err(Error::invalid(
                    format!("{at}: line {}", i + 1),
                    "expected three numbers t,x,y",
                ));
            }
            rows.push(v);
        }
        let dt = if rows.len() >= 2 { rows[1][0] - rows[0][0] } else { 0.1 };
        for (i, w) in rows.windows(2).enumerate() {
            if ((w[1][0] - w[0][0]) - dt).abs() > 1e-6 * dt.abs().max(1.0) {
                return Err(Error::invalid(
                    format!("{at}: line {}", i + 3),
                    "expected evenly spaced times t",
                ));
            }
        }
        Path2 { dt, points: rows.iter().map(|r| [r[1], r[2]]).collect() }
    } else {
        let f: PathFile = serde_json::from_str(&text).map_err(|e| {
            Error::invalid(&at, format!("not a path file ({{\"dt\", \"points\"}}): {e}"))
        })?;
        Path2 { dt: f.dt, points: f.points }
    };
    check_path(&path, &at)?;
    Ok(path)
}

/// The plan TRACE chose for one pedestrian in a `plans.json` of `motionkit trace sample`
/// (`world[agent][chosen[agent]]`), its steps `dt` seconds apart (the scene's rate, 0.1 s for
/// ORCA scenes).
pub fn read_trace_plan(file: &Path, agent: usize, dt: f64) -> Result<Path2> {
    #[derive(Deserialize)]
    struct Plans {
        world: Vec<Vec<Vec<[f64; 2]>>>,
        chosen: Vec<usize>,
    }
    let text = motionkit_base::fs::read_text(file)?;
    let at = file.display().to_string();
    let plans: Plans = serde_json::from_str(&text)
        .map_err(|e| Error::invalid(&at, format!("not a plans.json of `trace sample`: {e}")))?;
    let samples = plans.world.get(agent).ok_or_else(|| {
        Error::invalid(
            format!("{at}: world"),
            format!("no agent {agent} (the plans hold {})", plans.world.len()),
        )
    })?;
    let k = *plans.chosen.get(agent).ok_or_else(|| {
        Error::invalid(format!("{at}: chosen"), format!("no entry for agent {agent}"))
    })?;
    let points = samples
        .get(k)
        .ok_or_else(|| {
            Error::invalid(
                format!("{at}: chosen[{agent}]"),
                format!("sample {k} of {}", samples.len()),
            )
        })?
        .clone();
    let path = Path2 { dt, points };
    check_path(&path, &format!("{at}: world[{agent}][{k}]"))?;
    Ok(path)
}

/// What a simulated walk along a path did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FollowSummary {
    pub frames: usize,
    pub seconds: f64,
    pub outcome: Outcome,
    pub fell: bool,
    /// Mean and largest root distance to the path point of the moment (m).
    pub following_error_m: f64,
    pub max_following_error_m: f64,
    pub disc_reward: f64,
    pub path_speed_m_s: f64,
}

/// The simulated walk: per control step the body state, and the summary.
pub struct Walk {
    pub states: Vec<BodyState>,
    pub summary: FollowSummary,
}

/// Walk `path` with the controller, starting from frame `frame` of clip `clip` placed at the
/// path's start and turned to face along it, for at most `steps` control steps.
pub fn walk(
    world: &World,
    controller: &Controller,
    path: &Path2,
    start: (usize, usize),
    steps: usize,
    seed: u64,
) -> Result<Walk> {
    let mut env = Env::new(world, 0, seed)?;
    let heading =
        (path.points[1][1] - path.points[0][1]).atan2(path.points[1][0] - path.points[0][0]);
    env.reset_to(world, start.0, start.1, path.points[0], Some(heading));
    env.set_path(path.clone());
    let mut states = vec![env.state().clone()];
    let (mut err_sum, mut err_max, mut disc_sum) = (0.0, 0.0f64, 0.0);
    let mut outcome = Outcome::Running;
    for _ in 0..steps {
        let mut obs = Vec::with_capacity(world.obs_dim());
        env.observe(world, &mut obs);
        let action = controller.act(&obs);
        let r = env.step(world, &action, seed, false);
        err_sum += r.following_error;
        err_max = err_max.max(r.following_error);
        disc_sum += controller.style_rewards(&r.amp)[0] as f64;
        states.push(env.state().clone());
        outcome = r.outcome;
        if outcome != Outcome::Running {
            break;
        }
    }
    let frames = states.len() - 1;
    let summary = FollowSummary {
        frames,
        seconds: frames as f64 * world.config.control_dt(),
        outcome,
        fell: matches!(outcome, Outcome::Fell | Outcome::Strayed | Outcome::BadNumber),
        following_error_m: err_sum / frames.max(1) as f64,
        max_following_error_m: err_max,
        disc_reward: disc_sum / frames.max(1) as f64,
        path_speed_m_s: path.mean_speed(),
    };
    Ok(Walk { states, summary })
}

/// A random start: a clip and a frame, from `rng`.
pub fn random_start(world: &World, rng: &mut Rng) -> (usize, usize) {
    let c = rng.int(0, world.clips.len() as i64 - 1) as usize;
    (c, rng.int(0, world.clips[c].frames() as i64 - 1) as usize)
}

/// The walk as a body-model motion (the simulated joint rotations; other bones at rest).
pub fn to_motion(model: &BodyModel, world: &World, states: &[BodyState]) -> Motion {
    let fps = 1.0 / world.config.control_dt();
    let bones = model.bone_count();
    let mut rotations = Vec::with_capacity(states.len());
    let mut translation = Vec::with_capacity(states.len());
    for s in states {
        let mut r: Vec<Mat3> = vec![rot3::IDENTITY; bones];
        r[model.meta.smpl22_bones[0]] = s.rot[0];
        for (b, j) in SMPL22_OF_BODY.iter().enumerate().skip(1) {
            if let Some(j) = j {
                let q = &s.qpos[7 + 3 * (b - 1)..7 + 3 * b];
                r[model.meta.smpl22_bones[*j]] = rot3::mul(
                    &rot3::mul(&rot3::rot_x(q[0]), &rot3::rot_y(q[1])),
                    &rot3::rot_z(q[2]),
                );
            }
        }
        rotations.push(r);
        translation.push(s.pos[0]);
    }
    Motion { betas: world.humanoid.betas.clone(), fps, translation, rotations }
}

/// `follow.npz`: per frame the 24 bodies' positions `[T, 24, 3]` and quaternions `[T, 24, 4]`
/// (w, x, y, z), `qpos` `[T, 76]`, and the path `[P, 2]`.
pub fn write_follow_npz(file: &Path, states: &[BodyState], path: &Path2) -> Result<()> {
    let t = states.len();
    let pos: Vec<f64> = states.iter().flat_map(|s| s.pos.iter().flatten().copied()).collect();
    let quat: Vec<f64> =
        states.iter().flat_map(|s| s.rot.iter().flat_map(rot3::matrix_to_quaternion)).collect();
    let qpos: Vec<f64> = states.iter().flat_map(|s| s.qpos.iter().copied()).collect();
    let pts: Vec<f64> = path.points.iter().flatten().copied().collect();
    let mut npz = Npz::default();
    npz.insert("body_pos".into(), Npy::f64(vec![t, BODY_COUNT, 3], pos));
    npz.insert("body_quat".into(), Npy::f64(vec![t, BODY_COUNT, 4], quat));
    npz.insert("qpos".into(), Npy::f64(vec![t, states[0].qpos.len()], qpos));
    npz.insert("path".into(), Npy::f64(vec![path.points.len(), 2], pts));
    npz::write_npz(file, &npz)
}

/// Every `every`-th frame of a motion (a lighter GIF).
pub fn gif_motion(motion: &Motion, every: usize) -> Motion {
    let every = every.max(1);
    Motion {
        betas: motion.betas.clone(),
        fps: motion.fps / every as f64,
        translation: motion.translation.iter().step_by(every).copied().collect(),
        rotations: motion.rotations.iter().step_by(every).cloned().collect(),
    }
}
