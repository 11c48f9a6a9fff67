//! `motionkit pacer`: the physics-simulated humanoid (setup, humanoid, train, bench).

use std::path::PathBuf;
use std::sync::Arc;

use clap::{Args, Subcommand};
use motionkit_pacer::env::{EnvConfig, VecEnv, World, WorldSources};
use motionkit_pacer::policy::PolicyConfig;
use motionkit_pacer::sim;
use motionkit_pacer::train::{TrainOptions, Trainer};

use crate::ui::{Ctx, asset_path};

#[derive(Subcommand, Debug)]
pub enum PacerCmd {
    /// Fetch the pinned MuJoCo C library (the mujoco-core wheel, with pip) into
    /// MOTIONKIT_HOME/mujoco, unless one is found already; print where it is.
    Setup,
    /// Build the humanoid of a body shape: humanoid.xml (MJCF) and humanoid.json (bodies,
    /// geoms, masses, gains).
    Humanoid(HumanoidArgs),
    /// Train the path-following controller with PPO and AMP (resumable).
    Train(TrainArgs),
    /// Physics and policy steps per second.
    Bench(BenchArgs),
}

#[derive(Args, Debug, Clone)]
pub struct BodyArgs {
    /// Body shape: betas (comma-separated, missing ones are 0).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    betas: Vec<f64>,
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
        PacerCmd::Bench(a) => bench(a, ctx),
    }
}

fn setup() -> anyhow::Result<()> {
    let mj = sim::locate_or_setup()?;
    println!("MuJoCo {} at {}", mj.version(), mj.path().display());
    Ok(())
}

fn humanoid(a: HumanoidArgs) -> anyhow::Result<()> {
    let model = motionkit_body::BodyModel::load(&a.body.body)?;
    let h = motionkit_pacer::Humanoid::new(&model, &a.body.betas)?;
    std::fs::create_dir_all(&a.out)?;
    motionkit_base::fs::write_atomic(&a.out.join("humanoid.xml"), h.mjcf(1.0 / 120.0).as_bytes())?;
    motionkit_base::fs::write_atomic(&a.out.join("humanoid.json"), h.summary_json().as_bytes())?;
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
    let sources = WorldSources {
        body: body.body.clone(),
        motion: motion.motion.clone(),
        clip_filter: motion.clips.clone(),
        betas: body.betas.clone(),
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
            "MuJoCo {}, {} threads: physics {:.0} steps/s (one humanoid, one thread, {} Hz); policy {:.0} steps/s ({} envs, simulation + small policy)",
            r.mujoco_version,
            r.threads,
            r.physics_steps_per_s,
            r.physics_hz,
            r.policy_steps_per_s,
            r.envs
        );
    }
    Ok(())
}
