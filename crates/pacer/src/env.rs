//! The vectorized path-following environment on flat ground (pacer.md §3, §4).
//!
//! `N` humanoids of one shape, each with its own MuJoCo data, stepped in parallel on the thread
//! pool. Control at 30 Hz (4 physics steps at 120 Hz); actions are PD targets
//! (`pi * a`, the knee's flexion hinge `5 * a`, toes and hands held at 0). Episodes last 300
//! steps (10 s), start from a random frame of a random reference clip (reference state init,
//! the discriminator's history filled from the clip's previous frames) and follow a procedural
//! path from the start point. An episode fails when the non-foot bodies press on the ground
//! with more than 50 N, when the root is more than 4 m from the path, or when the simulation
//! produces a bad number (MuJoCo's bad-acceleration warning or a non-finite state), which is
//! counted apart and never continued.
//!
//! Randomness: episode `k` of environment `i` draws its clip, frame and path from
//! `Rng::for_item(seed, "env{i}/episode{k}")`, so what an environment does depends on the seed
//! and its index only, never on the thread count.

use std::sync::Arc;

use motionkit_base::Rng;
use motionkit_geometry::rot3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::features::{self, AMP_FRAME, BodyState, PATH_POINTS, PATH_SPACING, SELF_OBS, TASK_OBS};
use crate::humanoid::{BODY_COUNT, FOOT_BODIES, HINGE_COUNT, Humanoid};
use crate::motion::ReferenceClip;
use crate::sim::{Data, Model};
use crate::trajectory::{Path2, TrajectoryConfig};

/// Settings of the environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    pub physics_hz: f64,
    pub substeps: usize,
    pub episode_steps: usize,
    pub fail_distance: f64,
    pub contact_force_limit: f64,
    pub power_coefficient: f64,
    /// Discriminator history length (frames at the control rate).
    pub amp_steps: usize,
    pub trajectory: TrajectoryConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            physics_hz: 120.0,
            substeps: 4,
            episode_steps: 300,
            fail_distance: 4.0,
            contact_force_limit: 50.0,
            power_coefficient: 0.0005,
            amp_steps: 10,
            trajectory: TrajectoryConfig::default(),
        }
    }
}

impl EnvConfig {
    /// The reference's settings (the `Default`).
    pub fn paper() -> EnvConfig {
        EnvConfig::default()
    }

    /// For short budgets: the power penalty at a 25th of the reference's. With the
    /// reference's 0.0005, the exploration noise alone (`sigma` 0.055 on targets scaled by pi,
    /// gains of 300-1000 N m/rad) costs 1-3 per step from a standing start
    /// (`examples/hold_pose.rs`), more than staying up earns, and a fresh policy learned to fall
    /// at once; at a fifth of it (0.0001) runs of 3.7 million samples still did not learn to stay
    /// up longer than the rest pose does.
    pub fn small() -> EnvConfig {
        EnvConfig { power_coefficient: 0.00002, ..EnvConfig::default() }
    }

    pub fn control_dt(&self) -> f64 {
        self.substeps as f64 / self.physics_hz
    }
}

/// How a step ended an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    Running,
    Timeout,
    Fell,
    Strayed,
    BadNumber,
}

/// What one environment step gives back.
#[derive(Clone, Debug)]
pub struct StepResult {
    /// `exp(-2 d^2)` of the root's distance `d` to the path point, plus the power penalty.
    pub task_reward: f32,
    pub following_error: f64,
    pub outcome: Outcome,
    /// Discriminator window of the state reached (before any reset).
    pub amp: Vec<f32>,
    /// Policy observation of the state reached, before any reset (for timeout bootstraps).
    pub final_obs: Vec<f32>,
}

/// What every environment shares: the model, the humanoid, the reference motion.
pub struct World {
    pub config: EnvConfig,
    pub humanoid: Humanoid,
    pub model: Arc<Model>,
    pub clips: Vec<ReferenceClip>,
    /// Per clip and frame, the discriminator features of the clip's state.
    pub clip_amp: Vec<Vec<Vec<f32>>>,
    pub betas: Vec<f32>,
}

impl World {
    pub fn new(
        config: EnvConfig,
        humanoid: Humanoid,
        model: Arc<Model>,
        clips: Vec<ReferenceClip>,
    ) -> Result<World> {
        let mut data = Data::new(&model)?;
        let mut clip_amp = Vec::with_capacity(clips.len());
        for c in &clips {
            let mut frames = Vec::with_capacity(c.frames());
            for t in 0..c.frames() {
                let s = clip_state(&mut data, c, t);
                let mut f = Vec::with_capacity(AMP_FRAME);
                features::amp_frame(&s, &mut f);
                frames.push(f);
            }
            clip_amp.push(frames);
        }
        let betas = humanoid.betas.iter().map(|&b| b as f32).collect();
        Ok(World { config, humanoid, model, clips, clip_amp, betas })
    }

    /// Policy observation size: body state, shape, path.
    pub fn obs_dim(&self) -> usize {
        SELF_OBS + self.betas.len() + TASK_OBS
    }

    /// Discriminator input size: the window of frames and the shape.
    pub fn amp_dim(&self) -> usize {
        self.config.amp_steps * AMP_FRAME + self.betas.len()
    }

    /// A demonstration window: clip `c` ending at frame `t` (earlier frames clamp at 0).
    pub fn demo_window(&self, c: usize, t: usize, out: &mut Vec<f32>) {
        for k in 0..self.config.amp_steps {
            out.extend_from_slice(&self.clip_amp[c][t.saturating_sub(k)]);
        }
        out.extend_from_slice(&self.betas);
    }
}

/// The body state of frame `t` of a clip, through MuJoCo's kinematics.
pub fn clip_state(data: &mut Data, c: &ReferenceClip, t: usize) -> BodyState {
    data.qpos_mut().copy_from_slice(&c.qpos[t]);
    data.qvel_mut().copy_from_slice(&c.qvel[t]);
    data.kinematics();
    BodyState::from_data(data)
}

/// One environment.
pub struct Env {
    pub index: usize,
    data: Data,
    path: Path2,
    step: usize,
    pub episodes: u64,
    /// Discriminator frames, newest first.
    history: std::collections::VecDeque<Vec<f32>>,
    state: BodyState,
    last_bad: i32,
}

/// Held joint targets: toes and hands (pacer.md §3).
const FROZEN: [usize; 4] = [4, 8, 18, 23];
/// Knee bodies, whose flexion hinge (about the lateral x axis) gets a wider range.
const KNEES: [usize; 2] = [2, 6];

/// PD targets of an action.
pub fn pd_targets(action: &[f32], ctrl: &mut [f64]) {
    for b in 1..BODY_COUNT {
        for a in 0..3 {
            let k = 3 * (b - 1) + a;
            let scale = if FROZEN.contains(&b) {
                0.0
            } else if KNEES.contains(&b) && a == 0 {
                5.0
            } else {
                std::f64::consts::PI
            };
            ctrl[k] = scale * action[k] as f64;
        }
    }
}

impl Env {
    pub fn new(world: &World, index: usize, seed: u64) -> Result<Env> {
        let data = Data::new(&world.model)?;
        let state = BodyState::from_data(&data);
        let mut env = Env {
            index,
            data,
            path: Path2 { dt: 0.1, points: vec![[0.0; 2]] },
            step: 0,
            episodes: 0,
            history: Default::default(),
            state,
            last_bad: 0,
        };
        env.reset(world, seed);
        Ok(env)
    }

    /// Start the next episode: a random clip frame at the origin and a procedural path.
    pub fn reset(&mut self, world: &World, seed: u64) {
        let mut rng = Rng::for_item(seed, &format!("env{}/episode{}", self.index, self.episodes));
        self.episodes += 1;
        let c = rng.int(0, world.clips.len() as i64 - 1) as usize;
        let t = rng.int(0, world.clips[c].frames() as i64 - 1) as usize;
        self.reset_to(world, c, t, [0.0, 0.0], None);
        self.path = world.config.trajectory.generate([0.0, 0.0], &mut rng);
    }

    /// Start from frame `t` of clip `c` with the root at `start` (x, y), turned about +Z to
    /// face `heading` when given; the discriminator history comes from the clip's frames
    /// before `t` (its features are heading-invariant).
    pub fn reset_to(
        &mut self,
        world: &World,
        c: usize,
        t: usize,
        start: [f64; 2],
        heading: Option<f64>,
    ) {
        let clip = &world.clips[c];
        let mut q = clip.qpos[t];
        let mut v = clip.qvel[t];
        if let Some(h) = heading {
            let r = rot3::quaternion_to_matrix([q[3], q[4], q[5], q[6]]);
            let f = rot3::apply(&r, [0.0, -1.0, 0.0]);
            let turn = rot3::rot_z(h - f[1].atan2(f[0]));
            q[3..7].copy_from_slice(&rot3::matrix_to_quaternion(&rot3::mul(&turn, &r)));
            let lin = rot3::apply(&turn, [v[0], v[1], v[2]]);
            v[..3].copy_from_slice(&lin);
        }
        q[0] = start[0];
        q[1] = start[1];
        q[2] += 0.02;
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(&q);
        self.data.qvel_mut().copy_from_slice(&v);
        self.data.kinematics();
        self.last_bad = self.data.bad_acceleration_count();
        self.state = BodyState::from_data(&self.data);
        self.history.clear();
        for k in 0..world.config.amp_steps {
            self.history.push_back(world.clip_amp[c][t.saturating_sub(k)].clone());
        }
        self.path = Path2 { dt: 0.1, points: vec![start] };
        self.step = 0;
    }

    fn time(&self, world: &World) -> f64 {
        self.step as f64 * world.config.control_dt()
    }

    /// The policy observation of the current state.
    pub fn observe(&self, world: &World, out: &mut Vec<f32>) {
        features::self_obs(&self.state, out);
        out.extend_from_slice(&world.betas);
        let t = self.time(world);
        let points: [[f64; 2]; PATH_POINTS] =
            std::array::from_fn(|k| self.path.at(t + k as f64 * PATH_SPACING));
        features::task_obs(&self.state, &points, out);
    }

    /// The policy observation of the mirrored state (left and right exchanged; the same shape).
    pub fn observe_mirrored(&self, world: &World, out: &mut Vec<f32>) {
        let start = out.len();
        self.observe(world, out);
        let task = out[out.len() - TASK_OBS..].to_vec();
        out.truncate(start);
        features::self_obs(&features::mirror_state(&self.state), out);
        out.extend_from_slice(&world.betas);
        let at = out.len();
        out.resize(at + TASK_OBS, 0.0);
        features::mirror_task(&task, &mut out[at..]);
    }

    /// The discriminator window of the current state.
    pub fn amp_window(&self, world: &World, out: &mut Vec<f32>) {
        for f in &self.history {
            out.extend_from_slice(f);
        }
        out.extend_from_slice(&world.betas);
    }

    pub fn state(&self) -> &BodyState {
        &self.state
    }

    pub fn path(&self) -> &Path2 {
        &self.path
    }

    /// Set the path to follow (from the current root position).
    pub fn set_path(&mut self, path: Path2) {
        self.path = path;
        self.step = 0;
    }

    /// Apply one action, simulate one control period; on an ended episode, reset.
    pub fn step(
        &mut self,
        world: &World,
        action: &[f32],
        seed: u64,
        auto_reset: bool,
    ) -> StepResult {
        let cfg = &world.config;
        pd_targets(action, self.data.ctrl_mut());
        let mut power = 0.0;
        for _ in 0..cfg.substeps {
            self.data.step(1);
            let f = self.data.actuator_force();
            let v = &self.data.qvel()[6..];
            power += (0..HINGE_COUNT).map(|k| (f[k] * v[k]).abs()).sum::<f64>();
        }
        power /= cfg.substeps as f64;
        self.data.kinematics();
        self.step += 1;
        let bad = self.data.bad_acceleration_count() != self.last_bad
            || !self.data.qpos().iter().chain(self.data.qvel()).all(|x| x.is_finite());
        let mut outcome = Outcome::Running;
        let mut following_error = 0.0;
        let mut task_reward = 0.0;
        if bad {
            outcome = Outcome::BadNumber;
        } else {
            self.state = BodyState::from_data(&self.data);
            let mut f = Vec::with_capacity(AMP_FRAME);
            features::amp_frame(&self.state, &mut f);
            self.history.pop_back();
            self.history.push_front(f);
            let target = self.path.at(self.time(world));
            let root = self.state.pos[0];
            let d2 = (target[0] - root[0]).powi(2) + (target[1] - root[1]).powi(2);
            following_error = d2.sqrt();
            task_reward = ((-2.0 * d2).exp() - cfg.power_coefficient * power) as f32;
            let press: f64 = self
                .data
                .contacts()
                .iter()
                .filter(|c| c.body.iter().any(|&b| b > 0 && !FOOT_BODIES.contains(&(b - 1))))
                .map(|c| c.normal_force)
                .sum();
            if self.step > 1 && press > cfg.contact_force_limit {
                outcome = Outcome::Fell;
            } else if following_error > cfg.fail_distance {
                outcome = Outcome::Strayed;
            } else if self.step >= cfg.episode_steps {
                outcome = Outcome::Timeout;
            }
        }
        let mut amp = Vec::with_capacity(world.amp_dim());
        self.amp_window(world, &mut amp);
        let mut final_obs = Vec::with_capacity(world.obs_dim());
        self.observe(world, &mut final_obs);
        if outcome != Outcome::Running && auto_reset {
            self.reset(world, seed);
        }
        StepResult { task_reward, following_error, outcome, amp, final_obs }
    }
}

/// All environments, stepped in parallel.
pub struct VecEnv {
    pub world: Arc<World>,
    pub envs: Vec<Env>,
    pub seed: u64,
}

impl VecEnv {
    pub fn new(world: Arc<World>, count: usize, seed: u64) -> Result<VecEnv> {
        let envs = (0..count).map(|i| Env::new(&world, i, seed)).collect::<Result<Vec<_>>>()?;
        Ok(VecEnv { world, envs, seed })
    }

    /// Policy observations of every environment `[N, obs_dim]`.
    pub fn observe(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.envs.len() * self.world.obs_dim());
        for e in &self.envs {
            e.observe(&self.world, &mut out);
        }
        out
    }

    /// [`Env::observe_mirrored`] of every environment.
    pub fn observe_mirrored(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.envs.len() * self.world.obs_dim());
        for e in &self.envs {
            e.observe_mirrored(&self.world, &mut out);
        }
        out
    }

    /// Step every environment with its row of `actions` (`[N, 69]`).
    pub fn step(&mut self, actions: &[f32]) -> Vec<StepResult> {
        let (world, seed) = (&self.world, self.seed);
        self.envs
            .par_iter_mut()
            .zip(actions.par_chunks(HINGE_COUNT))
            .map(|(e, a)| e.step(world, a, seed, true))
            .collect()
    }

    /// Reset every environment (starting new episodes).
    pub fn reset_all(&mut self) {
        let (world, seed) = (&self.world, self.seed);
        self.envs.par_iter_mut().for_each(|e| e.reset(world, seed));
    }
}

/// Where a world's pieces come from.
#[derive(Clone, Debug)]
pub struct WorldSources {
    /// The body model directory (`models/body`).
    pub body: std::path::PathBuf,
    /// Dataset directories of processed clips (`data/humor-deepmimic`, ...).
    pub motion: Vec<std::path::PathBuf>,
    /// Only clips whose names contain one of these (all when empty).
    pub clip_filter: Vec<String>,
    pub betas: Vec<f64>,
}

impl World {
    /// Load the body model, build the humanoid, compile it in MuJoCo and retarget the clips.
    pub fn build(
        mj: &crate::sim::MuJoCo,
        sources: &WorldSources,
        config: EnvConfig,
    ) -> Result<World> {
        let body = motionkit_body::BodyModel::load(&sources.body)?;
        let humanoid = Humanoid::new(&body, &sources.betas)?;
        let model = Arc::new(mj.load_xml_text(&humanoid.mjcf(1.0 / config.physics_hz))?);
        let mut clips = Vec::new();
        for dir in &sources.motion {
            for c in crate::motion::read_clips(dir, &sources.clip_filter)? {
                clips.push(crate::motion::retarget(&c, &humanoid, &model)?);
            }
        }
        World::new(config, humanoid, model, clips)
    }
}
