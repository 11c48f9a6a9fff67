//! motionkit-cli: the `motionkit` binary. Thin: parses arguments, sets up threads/logging/progress,
//! and calls the library crates; it holds no model logic.

mod body;
mod caspr;
mod ctg;
mod demo;
mod doctor;
mod humor;
mod merge;
mod models;
mod pacer;
mod strive;
mod trace;
mod ui;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Learned motion models for perceiving and generating the motion of people, objects and traffic.
///
/// Every command is deterministic for a given --seed on a given machine. Outputs are written
/// atomically (temporary file, then rename) and never replace a file you did not ask to replace.
#[derive(Parser, Debug)]
#[command(name = "motionkit", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// Seed of every random process (data generation, initialization, sampling).
    #[arg(long, global = true, default_value_t = 0)]
    pub seed: u64,
    /// CPU threads for tensor work (0 = one per core).
    #[arg(long, global = true, default_value_t = 0)]
    pub threads: usize,
    /// Tensor backend: flex (pure-Rust CPU, always built), wgpu or cuda (when compiled in).
    #[arg(long, global = true, default_value = "flex")]
    pub backend: String,
    /// More log output (-v info, -vv debug, -vvv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// No progress bars.
    #[arg(short, long, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Sample guided pedestrian crowds on a fresh ORCA scene with the shipped TRACE model
    /// (unguided.png, guided.png, rollout.gif), then attack the rule-based planner on sample
    /// traffic scenes with the shipped STRIVE model (strive/*.png, *.json), and samples 3 s of
    /// human motion from a held-out start with the shipped HuMoR prior (humor/sample_00.gif,
    /// .bvh, .npz); all in out/demo.
    Demo(demo::DemoArgs),
    /// The open body model (anny cmu_mb): export it from anny, inspect it, write meshes.
    #[command(subcommand)]
    Body(body::BodyCmd),
    /// HuMoR: a motion prior over 3D human pose transitions (data, ...).
    #[command(subcommand)]
    Humor(humor::HumorCmd),
    /// CaSPR: canonical spatiotemporal point cloud representations of moving objects (data).
    #[command(subcommand)]
    Caspr(caspr::CasprCmd),
    /// CTG: controllable traffic generation, diffusion guided by signal temporal logic rules
    /// (train, sample, eval).
    #[command(subcommand)]
    Ctg(ctg::CtgCmd),
    /// Check the installation: versions, backend, threads, and a tiny training step end to end.
    Doctor,
    /// Merge the output directories of the shards of one batch command (`--shard I/N` of
    /// `trace data orca`, `strive data sumo`, `strive attack`, the `eval` commands; README lists
    /// them all) into what one run writes.
    Merge(merge::MergeArgs),
    /// PACER: a physics-simulated humanoid of any body shape that follows paths (setup,
    /// humanoid, train, follow, eval, bench).
    #[command(subcommand)]
    Pacer(pacer::PacerCmd),
    /// The shipped models, sample data and examples: list them, install them where the binary
    /// finds them from anywhere (MOTIONKIT_HOME), print where one is.
    #[command(subcommand)]
    Models(models::ModelsCmd),
    /// TRACE: guided diffusion of pedestrian trajectories (data, train, sample, eval, bench).
    #[command(subcommand)]
    Trace(trace::TraceCmd),
    /// STRIVE: adversarial traffic scenarios against a black-box planner (data, train,
    /// eval-model, attack, report, tune, bench).
    #[command(subcommand)]
    Strive(strive::StriveCmd),
}

fn main() -> ExitCode {
    ui::install_panic_hook();
    ui::end_children_on_signals();
    let cli = Cli::parse();
    ui::init_logging(cli.verbose);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}{}", ui::one_line(&e), ui::missing_asset_hint(&e));
            ExitCode::from(1)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    motionkit_core::backend::tune_allocator();
    motionkit_core::backend::set_threads(cli.threads)?;
    let kind: motionkit_core::backend::BackendKind = cli.backend.parse()?;
    let device = motionkit_core::backend::device(kind)?;
    let ctx = ui::Ctx { seed: cli.seed, quiet: cli.quiet, kind, device };
    motionkit_core::backend::in_pool(|| dispatch(cli.command, &ctx))
}

fn dispatch(command: Command, ctx: &ui::Ctx) -> anyhow::Result<()> {
    match command {
        Command::Demo(a) => demo::run(a, ctx),
        Command::Body(c) => body::run(c, ctx),
        Command::Humor(c) => humor::run(c, ctx),
        Command::Caspr(c) => caspr::run(c, ctx),
        Command::Ctg(c) => ctg::run(c, ctx),
        Command::Doctor => doctor::run(ctx),
        Command::Models(c) => models::run(c),
        Command::Pacer(c) => pacer::run(c, ctx),
        Command::Merge(a) => merge::run(a),
        Command::Trace(c) => trace::run(c, ctx),
        Command::Strive(c) => strive::run(c, ctx),
    }
}
