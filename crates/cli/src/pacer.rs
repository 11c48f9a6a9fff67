//! `motionkit pacer`: the physics-simulated humanoid (setup, humanoid, train, bench).

use std::path::PathBuf;
use std::sync::Arc;

use clap::{Args, Subcommand};
use motionkit_pacer::env::{EnvConfig, VecEnv, World, WorldSources};
use motionkit_pacer::policy::PolicyConfig;
use motionkit_pacer::train::{TrainOptions, Trainer};
use motionkit_pacer::{eval, follow, sim};

use crate::ui::{Ctx, asset_path};

#[derive(Subcommand, Debug)]
pub enum PacerCmd {
    /// Fetch the pinned MuJoCo C library (the mujoco-core wheel, with pip) into
    /// MOTIONKIT_HOME/mujoco, unless one is found already; print where it is.
    Setup,
    /// Build the humanoid of a body shape: humanoid.xml (MJCF), humanoid.json (bodies, geoms,
    /// masses, gains) and humanoid.png (the skinned mesh beside the fitted geoms).
    Humanoid(HumanoidArgs),
    /// Train the path-following controller with PPO and AMP (resumable).
    Train(TrainArgs),
    /// Simulate a trained controller along a path: follow.gif (the skinned body, the path on
    /// the floor), follow.bvh, follow.npz (per-frame bodies), follow.json (following error,
    /// falls).
    Follow(FollowArgs),
    /// Table 5.3's metrics on procedural paths (fail rate, following error, discriminator
    /// reward): eval.md and eval.json.
    Eval(EvalArgs),
    /// Physics and policy steps per second.
    Bench(BenchArgs),
}

/// The shipped PACER controller (see models/README.md).
pub const DEFAULT_CKPT: &str = "models/pacer-small";

#[derive(Args, Debug)]
pub struct FollowArgs {
    /// The controller checkpoint (`pacer train`).
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = asset_path)]
    ckpt: PathBuf,
    /// A path: JSON `{"dt": s, "points": [[x, y], ...]}` or CSV `t,x,y` (evenly spaced).
    #[arg(long, required_unless_present = "plans", conflicts_with = "plans")]
    path: Option<PathBuf>,
    /// Or the plan TRACE chose for one pedestrian in a `plans.json` of `motionkit trace sample`.
    #[arg(long)]
    plans: Option<PathBuf>,
    /// The pedestrian of `--plans` (its index in the file's `agents`).
    #[arg(long, default_value_t = 0)]
    agent: usize,
    /// Seconds between the plan's steps (the scene's rate).
    #[arg(long, default_value_t = 0.1)]
    plan_dt: f64,
    /// Seconds to simulate (default: the path's duration).
    #[arg(long)]
    seconds: Option<f64>,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    body: BodyArgs,
    #[command(flatten)]
    motion: MotionArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The controller checkpoint (`pacer train`).
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = asset_path)]
    ckpt: PathBuf,
    #[arg(long, default_value_t = 64)]
    episodes: usize,
    /// Path speeds, min and max (m/s).
    #[arg(long, value_delimiter = ',', default_value = "0,2")]
    speed: Vec<f64>,
    /// Evaluate only shard I of N (0-based): the episodes k with k % N == I.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    body: BodyArgs,
    #[command(flatten)]
    motion: MotionArgs,
}

#[derive(Args, Debug, Clone)]
pub struct BodyArgs {
    /// Body shape: betas (comma-separated, missing ones are 0).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, conflicts_with = "phenotype")]
    betas: Vec<f64>,
    /// Or anny's phenotype sliders in [0, 1], projected onto the betas:
    /// gender=1,age=0.5,muscle=0.5,weight=0.5,height=0.8,proportions=0.5 (missing ones 0.5).
    #[arg(long)]
    phenotype: Option<String>,
    /// The body model.
    #[arg(long, default_value = "models/body", value_parser = asset_path)]
    body: PathBuf,
}

#[derive(Args, Debug)]
pub struct HumanoidArgs {
    #[command(flatten)]
    body: BodyArgs,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct MotionArgs {
    /// Datasets of processed clips (`motionkit humor data ...`).
    #[arg(long, default_value = "data/humor-deepmimic", value_parser = asset_path, value_delimiter = ',')]
    motion: Vec<PathBuf>,
    /// Only clips whose names contain one of these (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "walk,run,turn")]
    clips: Vec<String>,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 32)]
    envs: usize,
    /// Stop after this many iterations in all (a resumed run counts the earlier ones).
    #[arg(long, default_value_t = 1_000_000)]
    iterations: usize,
    /// Network sizes: small (2 cores) or paper.
    #[arg(long, default_value = "small")]
    config: String,
    #[arg(long)]
    resume: bool,
    /// Weights of the task and style (AMP) rewards (a new run only).
    #[arg(long, value_delimiter = ',', default_value = "0.5,0.5")]
    reward_weights: Vec<f32>,
    /// Learning rate (a new run only).
    #[arg(long, default_value_t = 2e-4)]
    lr: f64,
    #[command(flatten)]
    body: BodyArgs,
    #[command(flatten)]
    motion: MotionArgs,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 32)]
    envs: usize,
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    body: BodyArgs,
    #[command(flatten)]
    motion: MotionArgs,
}

pub fn run(cmd: PacerCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        PacerCmd::Setup => setup(),
        PacerCmd::Humanoid(a) => humanoid(a),
        PacerCmd::Train(a) => train(a, ctx),
        PacerCmd::Follow(a) => follow(a, ctx),
        PacerCmd::Eval(a) => eval(a, ctx),
        PacerCmd::Bench(a) => bench(a, ctx),
    }
}

fn setup() -> anyhow::Result<()> {
    let mj = sim::locate_or_setup()?;
    println!("MuJoCo {} at {}", mj.version(), mj.path().display());
    Ok(())
}

impl BodyArgs {
    /// The betas asked for (from the sliders when given).
    fn betas(&self, model: &motionkit_body::BodyModel) -> anyhow::Result<Vec<f64>> {
        Ok(match &self.phenotype {
            Some(p) => model.betas_of_phenotype(&crate::body::parse_phenotype(p)?),
            None => self.betas.clone(),
        })
    }
}

/// The skinned rest mesh beside the fitted geoms, standing on the floor.
fn humanoid_picture(
    model: &motionkit_body::BodyModel,
    h: &motionkit_pacer::Humanoid,
) -> anyhow::Result<motionkit_viz::Canvas> {
    use motionkit_viz::Rgb;
    use motionkit_viz::mesh3d::{Camera, Scene3d};
    let lift = h.pelvis_height - h.bodies[0].joint[2];
    let rest: Vec<f32> = motionkit_pacer::humanoid::rest_vertices(model, &h.betas)
        .iter()
        .flat_map(|p| [p[0] as f32 + 0.6, p[1] as f32, (p[2] + lift) as f32])
        .collect();
    let (geoms, faces, owner) = h.geom_mesh();
    let shifted: Vec<f32> = geoms.chunks(3).flat_map(|p| [p[0] - 0.6, p[1], p[2]]).collect();
    let palette = [Rgb(205, 120, 90), Rgb(90, 150, 205), Rgb(120, 185, 110), Rgb(210, 180, 80)];
    let colors: Vec<Rgb> = owner.iter().map(|&b| palette[b % palette.len()]).collect();
    let skin = vec![Rgb(150, 160, 190); rest.len() / 3];
    let camera = Camera::orbit([0.0, 0.0, 0.9], 3.9, 0.35, 0.12, 720, 480);
    let mut scene = Scene3d::new(camera, Rgb(245, 245, 242));
    scene.floor([-1.5, -1.0], [1.5, 1.0], 0.5);
    scene.mesh(&rest, &model.faces, &skin);
    scene.mesh(&shifted, &faces, &colors);
    let mut canvas = scene.canvas;
    canvas.text(
        6,
        6,
        &format!("{} bodies, {:.1} kg: skinned mesh | fitted geoms", h.bodies.len(), h.total_mass),
        Rgb(40, 40, 40),
        1,
    );
    Ok(canvas)
}

fn humanoid(a: HumanoidArgs) -> anyhow::Result<()> {
    let model = motionkit_body::BodyModel::load(&a.body.body)?;
    let h = motionkit_pacer::Humanoid::new(&model, &a.body.betas(&model)?)?;
    std::fs::create_dir_all(&a.out)?;
    motionkit_base::fs::write_atomic(&a.out.join("humanoid.xml"), h.mjcf(1.0 / 120.0).as_bytes())?;
    motionkit_base::fs::write_atomic(&a.out.join("humanoid.json"), h.summary_json().as_bytes())?;
    humanoid_picture(&model, &h)?.save_png(&a.out.join("humanoid.png"))?;
    println!(
        "{} bodies, {:.2} kg, gain scale {:.3} -> {}",
        h.bodies.len(),
        h.total_mass,
        h.gain_scale,
        a.out.display()
    );
    Ok(())
}

fn world(
    body: &BodyArgs,
    motion: &MotionArgs,
    config: EnvConfig,
) -> anyhow::Result<(sim::MuJoCo, Arc<World>)> {
    let mj = sim::locate_or_setup()?;
    let model = motionkit_body::BodyModel::load(&body.body)?;
    let sources = WorldSources {
        body: body.body.clone(),
        motion: motion.motion.clone(),
        clip_filter: motion.clips.clone(),
        betas: body.betas(&model)?,
    };
    let w = World::build(&mj, &sources, config)?;
    Ok((mj, Arc::new(w)))
}

fn train(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let env_config = match a.config.as_str() {
        "small" => EnvConfig::small(),
        "paper" => EnvConfig::paper(),
        other => anyhow::bail!("--config: unknown preset '{other}', expected small or paper"),
    };
    let (_mj, world) = world(&a.body, &a.motion, env_config)?;
    let config = match a.config.as_str() {
        "small" => PolicyConfig::small(world.obs_dim(), world.amp_dim()),
        _ => PolicyConfig::paper(world.obs_dim(), world.amp_dim()),
    };
    let mut options = TrainOptions::small(a.envs);
    options.seed = ctx.seed;
    options.lr = a.lr;
    if a.reward_weights.len() != 2 {
        anyhow::bail!("--reward-weights: expected two numbers TASK,STYLE");
    }
    (options.task_reward_weight, options.style_reward_weight) =
        (a.reward_weights[0], a.reward_weights[1]);
    let env = VecEnv::new(world.clone(), a.envs, ctx.seed)?;
    let mut t = Trainer::open(&a.out, a.resume, config, options, env, &ctx.device)?;
    eprintln!(
        "{} clips, {} obs, {} disc inputs; from iteration {}",
        world.clips.len(),
        world.obs_dim(),
        world.amp_dim(),
        t.state.iteration
    );
    while t.state.iteration < a.iterations {
        let r = t.iterate()?;
        if !ctx.quiet {
            eprintln!(
                "it {} samples {} task {:.3} style {:.3} fail {:.3} len {:.1} follow {:.2} m  {:.0} samples/s (update {:.0}%)",
                r.iteration,
                r.samples,
                r.mean_task_reward,
                r.mean_style_reward,
                r.fail_rate,
                r.episode_length,
                r.following_error_m,
                r.samples_per_s,
                100.0 * r.update_fraction
            );
        }
    }
    t.save()?;
    Ok(())
}

fn bench(a: BenchArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let (mj, world) = world(&a.body, &a.motion, EnvConfig::small())?;
    let mut env = VecEnv::new(world, a.envs, ctx.seed)?;
    let r = motionkit_pacer::bench::run(&mut env, mj.version(), &ctx.device, a.seconds)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "MuJoCo {}, {} threads: physics {:.0} steps/s (one humanoid, one thread, {} Hz); \
             policy {:.0} steps/s ({} envs, simulation + small policy); PPO + AMP update {:.2} s \
             per 10k samples; training {:.0} samples/s, the update {:.0}% of it",
            r.mujoco_version,
            r.threads,
            r.physics_steps_per_s,
            r.physics_hz,
            r.policy_steps_per_s,
            r.envs,
            r.ppo_update_s_per_10k,
            r.train_samples_per_s,
            100.0 * r.update_fraction
        );
    }
    Ok(())
}

/// The demo's PACER step: the controller `ckpt` on `path` for its duration, the default body.
pub fn demo(
    ckpt: &std::path::Path,
    path: &motionkit_pacer::trajectory::Path2,
    out: &std::path::Path,
    ctx: &Ctx,
) -> anyhow::Result<follow::FollowSummary> {
    follow::check_path(path, "the demo's path")?;
    let body =
        BodyArgs { betas: vec![], phenotype: None, body: motionkit_body::model::default_dir() };
    let motion = MotionArgs {
        motion: vec![motionkit_base::assets::resolve(std::path::Path::new("data/humor-deepmimic"))],
        clips: vec!["walk".into(), "run".into(), "turn".into()],
    };
    simulate(ckpt, path, path.duration(), &body, &motion, out, ctx)
}

fn follow(a: FollowArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let path = match (&a.path, &a.plans) {
        (Some(p), _) => follow::read_path(p)?,
        (None, Some(p)) => follow::read_trace_plan(p, a.agent, a.plan_dt)?,
        (None, None) => anyhow::bail!("--path or --plans: give one"),
    };
    let seconds = a.seconds.unwrap_or(path.duration());
    if !(seconds > 0.0 && seconds.is_finite()) {
        anyhow::bail!("--seconds: expected a positive duration, found {seconds}");
    }
    let s = simulate(&a.ckpt, &path, seconds, &a.body, &a.motion, &a.out, ctx)?;
    println!(
        "{:.1} s, {:?}: following error {:.3} m (max {:.3}), discriminator reward {:.3} -> {}",
        s.seconds,
        s.outcome,
        s.following_error_m,
        s.max_following_error_m,
        s.disc_reward,
        a.out.display()
    );
    Ok(())
}

/// Walk `path` for `seconds` and write follow.{gif,bvh,npz,json} into `out`.
fn simulate(
    ckpt: &std::path::Path,
    path: &motionkit_pacer::trajectory::Path2,
    seconds: f64,
    body_args: &BodyArgs,
    motion: &MotionArgs,
    out: &std::path::Path,
    ctx: &Ctx,
) -> anyhow::Result<follow::FollowSummary> {
    let (_mj, world) = world(body_args, motion, EnvConfig::small())?;
    let controller = follow::Controller::load(ckpt, &world, &ctx.device)?;
    let steps = (seconds / world.config.control_dt()).round() as usize;
    let mut rng = motionkit_base::Rng::for_item(ctx.seed, "follow/start");
    let start = follow::random_start(&world, &mut rng);
    let walk = follow::walk(&world, &controller, path, start, steps, ctx.seed)?;
    std::fs::create_dir_all(out)?;
    let model = motionkit_body::BodyModel::load(&body_args.body)?;
    let motion = follow::to_motion(&model, &world, &walk.states);
    motionkit_body::io::to_bvh(&model, &motion)?.write(&out.join("follow.bvh"))?;
    follow::write_follow_npz(&out.join("follow.npz"), &walk.states, path)?;
    let gif = follow::gif_motion(&motion, 2);
    let body = motionkit_body::BodyTensors::new(&model, &ctx.device);
    let overlay =
        motionkit_body::render::Overlay { path: Some(&path.points), ..Default::default() };
    motionkit_body::render::write_gif(
        &out.join("follow.gif"),
        &model,
        &body,
        &gif,
        overlay,
        &ctx.device,
    )?;
    let json = serde_json::to_string_pretty(&walk.summary)?;
    motionkit_base::fs::write_atomic(&out.join("follow.json"), json.as_bytes())?;
    Ok(walk.summary)
}

fn eval(a: EvalArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.speed.len() != 2 {
        anyhow::bail!("--speed: expected two numbers MIN,MAX");
    }
    let (_mj, world) = world(&a.body, &a.motion, EnvConfig::small())?;
    let controller = follow::Controller::load(&a.ckpt, &world, &ctx.device)?;
    let options = eval::EvalOptions {
        episodes: a.episodes,
        speed_min: a.speed[0],
        speed_max: a.speed[1],
        seed: ctx.seed,
    };
    let tallies = eval::run(&world, &controller, &options, a.shard)?;
    let shard = (!a.shard.is_whole()).then(|| format!("{}/{}", a.shard.index, a.shard.count));
    let what = format!(
        "Checkpoint `{}` ({} actor, {} critic, {} discriminator), body betas {:?}.",
        motionkit_base::assets::shown(&a.ckpt),
        fmt_widths(&controller.config.actor_hidden),
        fmt_widths(&controller.config.critic_hidden),
        fmt_widths(&controller.config.disc_hidden),
        world.humanoid.betas
    );
    let report = eval::report(&what, &options, shard, tallies);
    eval::write(&a.out, &report)?;
    println!(
        "{} episodes: fail rate {:.3}, following error {:.3} m, discriminator reward {:.3} -> {}",
        report.episodes,
        report.fail_rate,
        report.following_error_m,
        report.disc_reward,
        a.out.display()
    );
    Ok(())
}

fn fmt_widths(w: &[usize]) -> String {
    format!("[{}]", w.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "))
}
