//! `motionkit strive ...`: thin wrappers over motionkit-strive.

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use motionkit_core::checkpoint::write_atomic;
use motionkit_core::preset::Preset;
use motionkit_data::sumo::{self, SumoConfig};
use motionkit_data::traffic::TrafficDataset;
use motionkit_strive::attack::{AttackConfig, Job};
use motionkit_strive::generate::{Method, Selection};
use motionkit_strive::planner::PlannerSpec;
use motionkit_strive::scenario::Status;

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum StriveCmd {
    /// Make traffic data.
    #[command(subcommand)]
    Data(DataCmd),
    /// Train the graph CVAE traffic model (resumable; checkpoints and validation every
    /// --val-every steps). Ablations of Table 4.5 via --no-bicycle, --no-autoregress,
    /// --no-env-loss.
    Train(TrainArgs),
    /// Generate challenging scenarios against a planner: latent initialization, adversarial
    /// optimization (re-rolling the real planner each iteration), solution optimization, collision
    /// clustering. Writes scenarios/*.json, img/*.png, summary.json and index.html to --out.
    Attack(AttackArgs),
    /// Prediction accuracy and realism of traffic models (Table 4.5): minADE/minFDE over K
    /// samples, environment and vehicle collision rates. Writes table45.json/.md to --out.
    EvalModel(EvalModelArgs),
    /// Thesis Tables 4.1 and 4.2 from attack runs (markdown and JSON, thesis numbers beside
    /// ours); Table 4.2 needs a --method bicycle run and a STRIVE run against the replay planner.
    Report(ReportArgs),
    /// Table 4.3: tune the rule-based planner by grid search on regular scenes and on the
    /// collision scenarios of a `strive attack --planner rule` run, and add the learned and the
    /// oracle accident-mode switch. Writes table43.{md,json} and the tuned planner configs.
    Tune(TuneArgs),
    /// Speed: the traffic model's training step (compare with bench/pytorch/strive_model.py)
    /// and seconds per generated scenario, one per batch against --batch together.
    Bench(BenchArgs),
    /// Draw scenes of a dataset (map layers, past in grey, recorded future) as PNGs.
    Show(ShowArgs),
    /// Write a split's scenes as the traffic model's input tensors (features, map crops,
    /// initial states, recorded futures; padded to the config's vehicles) in one NPZ, for
    /// training a model of another framework on exactly the same inputs (the PyTorch twin in
    /// bench/pytorch/strive_train_twin.py).
    Export(ExportArgs),
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Traffic dataset directory.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Split to export (train, val or test).
    #[arg(long, default_value = "train")]
    split: String,
    /// Export only the first this many scenes of the split (all if not given).
    #[arg(long)]
    scenes: Option<usize>,
    /// Config whose crops, vehicle count and scales the arrays follow.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// The NPZ file to write (refused if it exists).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct ShowArgs {
    /// Traffic dataset directory.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Split to draw from.
    #[arg(long, default_value = "test")]
    split: String,
    /// Number of scenes (the first N of the split).
    #[arg(long, default_value_t = 4)]
    scenes: usize,
    /// Output directory for the PNGs.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Traffic dataset directory (train and val splits).
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Model size: small (CPU) or paper (reference sizes); tiny is for tests.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// Checkpoint directory to create (or continue with --resume).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out exactly where it stopped.
    #[arg(long)]
    resume: bool,
    /// Optimizer steps in total.
    #[arg(long, default_value_t = 20000)]
    steps: usize,
    /// Stop (and checkpoint) after this many minutes of this invocation.
    #[arg(long)]
    minutes: Option<f64>,
    /// Scenes per batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 200)]
    val_every: usize,
    /// Ablation: the decoder predicts positions and headings directly, without the bicycle model.
    #[arg(long)]
    no_bicycle: bool,
    /// Ablation: the decoder predicts the whole future in one shot.
    #[arg(long)]
    no_autoregress: bool,
    /// Ablation: no environment collision penalty in training.
    #[arg(long)]
    no_env_loss: bool,
    /// The decoder reads the 4 px/m map again at every step around each vehicle's decoded
    /// pose (a 6 x 33 patch, 15 m by 8 m), as the thesis's reference re-crops its map at every
    /// step; without it the decoder sees only the context's crop at the last past frame.
    #[arg(long)]
    step_map: bool,
    /// With --step-map: differentiate the map reads in the decoded pose (diverged in both
    /// runs of reports/strive/fidelity).
    #[arg(long, requires = "step_map")]
    step_map_pose_gradient: bool,
    /// KL weight (after annealing); the preset's (the reference's 0.004) if not given.
    #[arg(long)]
    kl_weight: Option<f64>,
    /// Steps over which the KL weight rises linearly from 0; the preset's (2000) if not given.
    #[arg(long)]
    kl_anneal: Option<usize>,
    /// Weight of the vehicle collision penalty on a prior sample; the preset's (the
    /// reference's 0.05) if not given.
    #[arg(long)]
    vehicle_weight: Option<f64>,
    /// Weight of the environment collision penalty on a prior sample; the preset's (the
    /// reference's 0.1) if not given. `--no-env-loss` turns it off.
    #[arg(long)]
    env_weight: Option<f64>,
    /// Weight of an environment penalty on the posterior sample's decoded future, over every
    /// vehicle whose recorded future stays on the road (not in the thesis; it teaches the
    /// decoder only); the preset's (0, off) if not given.
    #[arg(long)]
    posterior_env_weight: Option<f64>,
    /// Step at which the collision penalties start (rising to their weights over the KL's
    /// annealing steps); the preset's (1000) if not given, 0 for the reference's schedule.
    #[arg(long)]
    collision_start: Option<usize>,
}

/// A loss weight given on the command line: finite and non-negative.
fn loss_weight(flag: &str, w: Option<f64>, preset: f64) -> anyhow::Result<f64> {
    match w {
        None => Ok(preset),
        Some(w) if w.is_finite() && w >= 0.0 => Ok(w),
        Some(w) => anyhow::bail!("--{flag}: expected a non-negative number, got {w}"),
    }
}

#[derive(Args, Debug)]
pub struct AttackArgs {
    /// Traffic model checkpoint directory.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Traffic dataset directory.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Split the scenes come from.
    #[arg(long, default_value = "test")]
    split: String,
    /// Planner under attack: replay, rule, rule:CONFIG.toml or exec:COMMAND (an executable
    /// speaking the JSON-lines planner protocol, see examples/planners/).
    #[arg(long, default_value = "rule", value_parser = planner_syntax)]
    planner: String,
    /// Stop with an error at the first scene whose planner fails (crash, timeout, garbage).
    #[arg(long)]
    fail_fast: bool,
    /// Seconds an external planner may take to answer one message.
    #[arg(long, default_value_t = 10.0)]
    planner_timeout: f64,
    /// Number of scenes (a seeded shuffle of the split).
    #[arg(long, default_value_t = 8)]
    scenes: usize,
    /// Scenes optimized together in one batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// strive (learned traffic model) or bicycle (the baseline of Table 4.2).
    #[arg(long, value_enum, default_value_t = MethodArg::Strive)]
    method: MethodArg,
    /// Scale every iteration count (1 = the reference's; smaller for quick looks).
    #[arg(long, default_value_t = 1.0)]
    iters: f64,
    /// Output directory (must not already hold scenarios, unless --resume).
    #[arg(long)]
    out: PathBuf,
    /// Finish the interrupted run in --out: its finished scenes are kept and the rest are
    /// optimized, giving the files of an uninterrupted run. The other settings must be the
    /// ones it was started with.
    #[arg(long)]
    resume: bool,
    /// Attack only shard I of N (0-based): the batches of --batch selected scenes at positions
    /// k with k % N == I, each optimized as in the unsharded run. `motionkit merge` puts the N
    /// output directories together into the files of the one run.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
}

#[derive(Args, Debug)]
pub struct EvalModelArgs {
    /// Checkpoints to evaluate, as NAME=DIR (or DIR, named after it). Repeat for several.
    #[arg(long, required = true)]
    ckpt: Vec<String>,
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// Scenes to evaluate (seeded shuffle of the split).
    #[arg(long, default_value_t = 200)]
    scenes: usize,
    /// Samples per scene (K of minADE/minFDE).
    #[arg(long, default_value_t = 10)]
    samples: usize,
    /// Output directory for table45.json and table45.md (and tallies45.json, the sums they
    /// are made of).
    #[arg(long)]
    out: PathBuf,
    /// Evaluate only shard I of N (0-based): the chunks of 8 selected scenes at positions k
    /// with k % N == I. `motionkit merge` sums the N shards into Table 4.5.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Output directories of `strive attack` runs. Repeat for several.
    #[arg(long, required = true)]
    run: Vec<PathBuf>,
    /// Dataset whose train split is the nearest-neighbour bank (default: the runs' own).
    #[arg(long)]
    bank: Option<PathBuf>,
    /// Where to write table41.{md,json} and table42.{md,json}.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct TuneArgs {
    /// Attack run(s) against the rule planner whose collision scenarios are the challenging set.
    #[arg(long, required = true)]
    run: Vec<PathBuf>,
    /// Dataset of the regular scenes.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// Number of regular scenes.
    #[arg(long, default_value_t = 120)]
    regular: usize,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Scenes per throughput measurement.
    #[arg(long, default_value_t = 8)]
    scenes: usize,
    /// Scenes optimized together in the batched measurement.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Fraction of the reference iteration counts used in the throughput runs.
    #[arg(long, default_value_t = 0.25)]
    iters: f64,
    /// Planners to measure against.
    #[arg(long, default_value = "replay,rule")]
    planners: String,
}

/// Which scenario generator `strive attack` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// The learned traffic model (STRIVE).
    Strive,
    /// The Bicycle baseline of Table 4.2.
    Bicycle,
}

impl MethodArg {
    fn method(self) -> Method {
        match self {
            MethodArg::Strive => Method::Strive,
            MethodArg::Bicycle => Method::Bicycle,
        }
    }
}

/// The shipped traffic model (see models/README.md).
pub const DEFAULT_CKPT: &str = "models/strive-small";

/// The committed sample dataset (made by `motionkit strive data sumo`, see data/README.md).
pub const DEFAULT_DATA: &str = "data/strive-sample";

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Simulate random car and truck trips with SUMO on road networks and cut scenes (default 8 s
    /// at 2 Hz: 2 s past, 6 s future). Needs SUMO (`apt-get install sumo sumo-tools`).
    Sumo(SumoArgs),
}

#[derive(Args, Debug)]
pub struct SumoArgs {
    /// Road network: a .net.xml path, a network bundled with SUMO (acosta, pasubio,
    /// bologna-joined, rilsa, a10kw, cross, highway, square, grid6) or
    /// netgenerate:grid|spider|rand.
    /// Repeat for several.
    #[arg(long, required = true)]
    net: Vec<String>,
    /// Route or trip file to simulate instead of random trips (applies to every --net).
    #[arg(long)]
    routes: Option<PathBuf>,
    /// Output dataset directory (must not already hold a dataset).
    #[arg(long)]
    out: PathBuf,
    /// Simulated seconds per network after a 60 s warm-up.
    #[arg(long, default_value_t = 600.0)]
    duration: f64,
    /// Mean seconds between random trip departures (smaller = denser traffic). Repeat for
    /// several densities: each network is simulated once per period, and the scenes of all
    /// of them make one dataset (ids then carry the period, e.g. `acosta_tp1_...`).
    #[arg(long, default_values_t = [2.0])]
    trip_period: Vec<f64>,
    /// Frames between scene window starts.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    /// Seconds per scene frame (the thesis's 0.5; CTG's 10 Hz is 0.1). STRIVE's models expect
    /// 0.5 s frames with --past 4 --future 12; CTG adapts to the dataset's windows.
    #[arg(long, default_value_t = 0.5)]
    dt: f64,
    /// History frames per scene, the current one included.
    #[arg(long, default_value_t = 4)]
    past: usize,
    /// Future frames per scene.
    #[arg(long, default_value_t = 12)]
    future: usize,
    /// Simulate only shard I of N (0-based): the simulations (network k, --trip-period j,
    /// numbered u = k * periods + j) with u % N == I. `motionkit merge` puts the N shard directories together into the one-run
    /// dataset.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
}

pub fn run(cmd: StriveCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        StriveCmd::Data(DataCmd::Sumo(a)) => data_sumo(a, ctx),
        StriveCmd::Train(a) => train(a, ctx),
        StriveCmd::Attack(a) => attack(a, ctx),
        StriveCmd::EvalModel(a) => eval_model(a, ctx),
        StriveCmd::Report(a) => report(a),
        StriveCmd::Tune(a) => tune(a, ctx),
        StriveCmd::Bench(a) => bench(a, ctx),
        StriveCmd::Show(a) => show(a),
        StriveCmd::Export(a) => export(a, ctx),
    }
}

fn data_sumo(a: SumoArgs, ctx: &Ctx) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.dt.is_finite() && a.dt > 0.0,
        "--dt: expected a positive number of seconds, got {}",
        a.dt
    );
    anyhow::ensure!(
        a.past >= 2 && a.future >= 1,
        "--past/--future: expected past >= 2 and future >= 1, got {}/{}",
        a.past,
        a.future
    );
    let base = SumoConfig::default();
    // the simulator's step must divide the frame time
    let divides = ((a.dt / base.sim_step) - (a.dt / base.sim_step).round()).abs() < 1e-9;
    let cfg = SumoConfig {
        duration: a.duration,
        trip_periods: a.trip_period,
        stride: a.stride,
        dt: a.dt,
        sim_step: if divides { base.sim_step } else { a.dt },
        past: a.past,
        future: a.future,
        ..base
    };
    cfg.check_trip_periods().map_err(|e| anyhow::anyhow!("--trip-period: {e}"))?;
    let t = std::time::Instant::now();
    let info = sumo::generate(&a.net, a.routes.as_deref(), &a.out, &cfg, ctx.seed, a.shard, |m| {
        if !ctx.quiet {
            eprintln!("{m}")
        }
    })?;
    let [train, val, test] = ["train", "val", "test"].map(|k| info.scenes[k]);
    println!(
        "wrote {} (train {train}, val {val}, test {test} scenes) in {:.1} s",
        a.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn train(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let mut cfg = motionkit_strive::StriveConfig::preset(a.config);
    cfg.bicycle = !a.no_bicycle;
    cfg.autoregress = !a.no_autoregress;
    cfg.env_loss = !a.no_env_loss;
    if a.step_map {
        cfg.step_map = Some(motionkit_strive::config::StepMapConfig {
            pose_gradient: a.step_map_pose_gradient,
            ..motionkit_strive::config::StepMapConfig::standard()
        });
    }
    cfg.kl_weight = loss_weight("kl-weight", a.kl_weight, cfg.kl_weight)?;
    cfg.w_vehicle = loss_weight("vehicle-weight", a.vehicle_weight, cfg.w_vehicle)?;
    cfg.w_env = loss_weight("env-weight", a.env_weight, cfg.w_env)?;
    cfg.w_env_posterior =
        loss_weight("posterior-env-weight", a.posterior_env_weight, cfg.w_env_posterior)?;
    cfg.kl_anneal = a.kl_anneal.unwrap_or(cfg.kl_anneal);
    cfg.collision_start = a.collision_start.unwrap_or(cfg.collision_start);
    let mut opts = motionkit_strive::train::default_options();
    opts.steps = a.steps;
    opts.batch = a.batch;
    opts.lr = a.lr;
    opts.lr_schedule = a.lr_schedule.schedule(a.steps)?;
    opts.seed = ctx.seed;
    opts.val_every = a.val_every;
    opts.ckpt_every = a.val_every;
    opts.max_seconds = a.minutes.map(|m| m * 60.0).unwrap_or(0.0);
    let r = motionkit_strive::train::train(
        &a.data,
        cfg,
        opts,
        &a.out,
        a.resume,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    let last = r.state.history.last().map(|h| {
        let v = |name: &str| h.get(name).unwrap_or(f64::NAN);
        format!(
            "; val loss {:.4} (recon {:.4}, kl {:.3}, vehicle {:.4}, env {:.4})",
            v("val_loss"),
            v("val_recon"),
            v("val_kl"),
            v("val_vehicle"),
            v("val_env")
        )
    });
    println!(
        "trained {} steps ({:.1} scenes/s) into {}{}",
        r.state.step,
        r.items_per_second,
        a.out.display(),
        last.unwrap_or_default()
    );
    Ok(())
}

fn planner_spec(planner: &str, timeout: f64) -> anyhow::Result<PlannerSpec> {
    let mut spec = PlannerSpec::parse(planner)?;
    if let PlannerSpec::Exec { timeout_s, .. } = &mut spec {
        *timeout_s = timeout;
    }
    Ok(spec)
}

/// `exec:` without a command is a command-line mistake (exit code 2); what a `--planner` value
/// names (a config file, a program) is checked when it is used.
fn planner_syntax(s: &str) -> Result<String, String> {
    match s.strip_prefix("exec:") {
        Some(cmd) if cmd.trim().is_empty() => {
            Err("exec: needs a command, for example exec:'python3 examples/planners/cautious.py'"
                .into())
        }
        _ => Ok(s.to_string()),
    }
}

fn attack(a: AttackArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let spec = planner_spec(&a.planner, a.planner_timeout)?;
    // a planner that cannot be started is found before any model work
    spec.check()?;
    let (model, cfg) = motionkit_strive::load_model(&a.ckpt, &ctx.device.clone().autodiff())?;
    let ds = TrafficDataset::open(&a.data)?;
    let attack_cfg = if (a.iters - 1.0).abs() < 1e-9 {
        AttackConfig::default()
    } else {
        AttackConfig::scaled(a.iters)
    };
    let t = std::time::Instant::now();
    let job = Job {
        model: &model,
        cfg: &cfg,
        attack_cfg: &attack_cfg,
        ds: &ds,
        spec: &spec,
        device: &ctx.device,
    };
    let selection = Selection {
        split: a.split.clone(),
        method: a.method.method(),
        scenes: a.scenes,
        batch: a.batch,
        seed: ctx.seed,
        fail_fast: a.fail_fast,
        resume: a.resume,
        shard: a.shard,
    };
    let s = motionkit_strive::generate::generate(job, &selection, &a.out, &mut ctx.progress())?;
    let count = |st: Status| s.rows.iter().filter(|r| r.status == st).count();
    let sol = s.rows.iter().filter(|r| r.solution_found == Some(true)).count();
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{} scenes against {}: {} collisions ({sol} with a solution), {} without, {} filtered, {} failed; {secs:.1} s ({:.1} s per scene); see {}",
        s.rows.len(),
        s.planner,
        count(Status::Collision),
        count(Status::NoCollision),
        count(Status::Filtered),
        count(Status::Failed),
        secs / s.rows.len().max(1) as f64,
        a.out.join("index.html").display()
    );
    for r in s.rows.iter().filter(|r| r.status == Status::Failed) {
        println!("  {} failed: {}", r.id, r.reason.as_deref().unwrap_or("?"));
    }
    let causes = s.failure_causes();
    let failed = count(Status::Failed);
    if failed > 0 && failed == s.attempted() {
        let grouped: Vec<String> = causes.iter().map(|(c, n)| format!("{n}: {c}")).collect();
        anyhow::bail!(
            "no scene could be run against {}: all {failed} feasible scenes failed ({})",
            s.planner,
            grouped.join(", ")
        );
    }
    Ok(())
}

fn export(a: ExportArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.out.exists() {
        anyhow::bail!("{}: already exists; choose another --out", a.out.display());
    }
    let ds = TrafficDataset::open(&a.data)?;
    let mut scenes = ds.load_split(&a.split)?;
    if let Some(k) = a.scenes {
        scenes.truncate(k);
    }
    anyhow::ensure!(
        !scenes.is_empty(),
        "{}: no scenes to export",
        ds.split_path(&a.split).display()
    );
    let cfg = motionkit_strive::StriveConfig::preset(a.config);
    let arrays = motionkit_strive::export::model_inputs(&scenes, &ds, &cfg, &ctx.device)?;
    motionkit_data::npz::write_npz(&a.out, &arrays)?;
    eprintln!(
        "wrote {} ({} scenes, {} vehicles each)",
        a.out.display(),
        scenes.len(),
        cfg.max_agents
    );
    Ok(())
}

fn eval_model(a: EvalModelArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_strive::evaluate::{EvalRun, Protocol, tally_model};
    let ds = TrafficDataset::open(&a.data)?;
    if a.out.join("tallies45.json").exists() {
        anyhow::bail!("{}: already holds an evaluation; choose another --out", a.out.display());
    }
    let protocol =
        Protocol { split: a.split.clone(), scenes: a.scenes, samples: a.samples, seed: ctx.seed };
    let mut models = vec![];
    for spec in &a.ckpt {
        let (name, dir) = match spec.split_once('=') {
            Some((n, d)) => (n.to_string(), PathBuf::from(d)),
            None => (
                PathBuf::from(spec)
                    .file_name()
                    .map(|f| f.to_string_lossy().to_string())
                    .unwrap_or(spec.clone()),
                PathBuf::from(spec),
            ),
        };
        let dir = crate::ui::shipped(&dir.to_string_lossy());
        let (model, cfg) = motionkit_strive::load_model(&dir, &ctx.device)?;
        let t = tally_model(
            &model,
            &cfg,
            &name,
            &ds,
            &protocol,
            a.shard,
            &ctx.device,
            &mut ctx.progress(),
        )?;
        if a.shard.is_whole() {
            let r = t.eval()?;
            println!(
                "{name}: minADE {:.2} m  minFDE {:.2} m  env coll {:.1}%  veh coll {:.1}%  ({} agents, {:.0} s)",
                r.ade,
                r.fde,
                100.0 * r.env_coll,
                100.0 * r.veh_coll,
                r.agents,
                r.seconds
            );
        } else {
            println!(
                "{name}: shard {} ({} chunks of {}) in {:.0} s",
                a.shard,
                t.chunks.len(),
                t.chunks_total,
                t.seconds
            );
        }
        models.push(t);
    }
    std::fs::create_dir_all(&a.out)?;
    let run = EvalRun { shard: (!a.shard.is_whole()).then_some(a.shard), models };
    run.write(&a.out)?;
    if a.shard.is_whole() {
        println!("wrote {}", a.out.join("table45.md").display());
    } else {
        println!(
            "wrote {} (merge the shards with `motionkit merge` for Table 4.5)",
            a.out.join("tallies45.json").display()
        );
    }
    Ok(())
}

fn report(a: ReportArgs) -> anyhow::Result<()> {
    use motionkit_strive::report::*;
    let runs: Vec<Run> = a.run.iter().map(|d| Run::load(d)).collect::<Result<_, _>>()?;
    // a partial run (interrupted, not yet resumed) is reported on what it has, saying so
    let notes: String = runs
        .iter()
        .filter_map(|r| r.summary.partial_note().map(|n| format!("> {}: {n}\n\n", r.dir.display())))
        .collect();
    let rows41: Vec<Row41> = runs.iter().filter(|r| !is_bicycle(r)).flat_map(table41).collect();
    std::fs::create_dir_all(&a.out)?;
    let w = |name: &str, bytes: Vec<u8>| write_atomic(&a.out.join(name), &bytes);
    w("table41.json", serde_json::to_vec_pretty(&rows41)?)?;
    let md41 = format!("{notes}{}", table41_md(&rows41));
    w("table41.md", md41.clone().into_bytes())?;
    println!("{md41}");
    let bike = runs.iter().find(|r| is_bicycle(r));
    let strive_replay = runs.iter().find(|r| !is_bicycle(r) && r.summary.planner == "replay");
    if let (Some(b), Some(s)) = (bike, strive_replay) {
        let ds = TrafficDataset::open(&crate::ui::shipped(&s.summary.data))?;
        let bank_ds = match &a.bank {
            Some(p) => TrafficDataset::open(p)?,
            None => TrafficDataset::open(&crate::ui::shipped(&s.summary.data))?,
        };
        let bank = trajectory_bank(&bank_ds, 20000)?;
        let rows42 = table42(b, s, &ds, &bank)?;
        w("table42.json", serde_json::to_vec_pretty(&rows42)?)?;
        let md42 = format!("{notes}{}", table42_md(&rows42));
        w("table42.md", md42.clone().into_bytes())?;
        println!("{md42}");
    } else {
        println!(
            "(no Table 4.2: it needs a --method bicycle run and a STRIVE run, both against --planner replay)"
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

fn tune(a: TuneArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_strive::tune::*;
    let ds = TrafficDataset::open(&a.data)?;
    let scenes = ds.load_split(&a.split)?;
    let regular: Vec<TuneCase> =
        motionkit_strive::generate::pick_scenes(&scenes, a.regular, ctx.seed ^ 0x5eed)
            .into_iter()
            .map(|s| TuneCase::from_scene(s, &ds))
            .collect::<Result<_, _>>()?;
    let mut challenging = vec![];
    for d in &a.run {
        let run = motionkit_strive::report::Run::load(d)?;
        let rds = TrafficDataset::open(&crate::ui::shipped(&run.summary.data))?;
        for s in &run.scenarios {
            if let Some(c) = TuneCase::from_scenario(s, &rds)? {
                challenging.push(c);
            }
        }
    }
    if challenging.len() < 2 {
        anyhow::bail!("--run: need at least two collision scenarios, found {}", challenging.len());
    }
    let t = std::time::Instant::now();
    let rows = table43(&regular, &challenging, &mut ctx.progress());
    std::fs::create_dir_all(&a.out)?;
    write_atomic(&a.out.join("table43.json"), &serde_json::to_vec_pretty(&rows)?)?;
    write_atomic(&a.out.join("table43.md"), table43_md(&rows).as_bytes())?;
    for (k, r) in rows.iter().enumerate() {
        write_atomic(
            &a.out.join(format!("rule-tuned-{k}.toml")),
            toml::to_string(&r.config)?.as_bytes(),
        )?;
    }
    println!("{}", table43_md(&rows));
    println!(
        "tuned on {} regular and {} challenging scenarios in {:.0} s; wrote {}",
        regular.len(),
        challenging.len(),
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

fn bench(a: BenchArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let ds = TrafficDataset::open(&a.data)?;
    let (model, cfg) = motionkit_strive::load_model(&a.ckpt, &ctx.device.clone().autodiff())?;
    let ms = motionkit_strive::bench::model_step_ms(&model, &cfg, &ds, &ctx.device, 10)?;
    println!(
        "bench strive_model_b8_fwd_bwd          median_ms={ms:>9.3}  ({} threads)",
        motionkit_core::backend::threads()
    );
    let attack_cfg = AttackConfig::scaled(a.iters);
    for p in a.planners.split(',') {
        let spec = PlannerSpec::parse(p)?;
        let job = Job {
            model: &model,
            cfg: &cfg,
            attack_cfg: &attack_cfg,
            ds: &ds,
            spec: &spec,
            device: &ctx.device,
        };
        let (one, n1) = motionkit_strive::bench::attack_seconds(job, a.scenes, 1)?;
        let (many, n2) = motionkit_strive::bench::attack_seconds(job, a.scenes, a.batch)?;
        println!(
            "attack vs {p:<7} (iterations x{:.2}): batch 1: {one:.2} s/scenario ({:.1}/min, {n1} optimized); batch {}: {many:.2} s/scenario ({:.1}/min, {n2} optimized); speed-up {:.2}x",
            a.iters,
            60.0 / one,
            a.batch,
            60.0 / many,
            one / many
        );
    }
    Ok(())
}

fn show(a: ShowArgs) -> anyhow::Result<()> {
    let ds = TrafficDataset::open(&a.data)?;
    let scenes = ds.load_split(&a.split)?;
    std::fs::create_dir_all(&a.out)?;
    for s in scenes.iter().take(a.scenes) {
        let map = ds.map(&s.map)?;
        let fut: Vec<Vec<[f64; 4]>> =
            s.vehicles.iter().map(|v| v.states[s.past..].to_vec()).collect();
        let sets = [motionkit_strive::render::FutureSet {
            label: "recorded future",
            color: motionkit_viz::Rgb(60, 110, 220),
            futures: &fut,
            box_at: None,
        }];
        let view = motionkit_strive::render::view_around(s, 45.0, 512);
        let c = motionkit_strive::render::scenario(
            &map.raster,
            s,
            &sets,
            motionkit_viz::traffic::Highlight { ego: Some(s.ego), attacker: None },
            &s.id,
            view,
        );
        let p = a.out.join(format!("{}.png", s.id));
        c.save_png(&p)?;
        println!("{}", p.display());
    }
    Ok(())
}
