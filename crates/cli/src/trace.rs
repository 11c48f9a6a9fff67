//! `motionkit trace ...`: argument parsing and printing for the TRACE crate.

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use motionkit_base::Shard;
use motionkit_data::orca::{self, OrcaConfig};
use motionkit_trace::TraceConfig;
use motionkit_trace::config::Preset;
use motionkit_trace::sample::{
    ClosedLoop, GuideMode, PlanRequest, SampleOpts, closed_loop, plannable, sample_scene,
};
use motionkit_trace::train::{self, TraceTrainOptions};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum TraceCmd {
    /// Make or import pedestrian datasets.
    #[command(subcommand)]
    Data(DataCmd),
    /// Train a TRACE model (or continue one with --resume).
    Train(TrainArgs),
    /// Distil a TRACE checkpoint into a few-step DDIM student (progressive distillation: each
    /// student step learns --teacher-steps / --steps of the teacher's; repeat to halve again).
    Distill(DistillArgs),
    /// Sample guided futures for every pedestrian of a scene; writes plans.json and scene.png
    /// (and rollout.gif with --gif).
    Sample(SampleArgs),
    /// Table 5.1 on held-out scenes (ORCA-Maps for the thesis rows, or any scenes, imported ones
    /// included; rows that need a map are skipped on scenes without one): writes table51.md,
    /// table51.json and index.html (table plus example scenes per guidance mode) into --out.
    Eval(EvalArgs),
    /// The pedestrian-forecasting protocol on any scenes: best-of-N minADE / minFDE, agent
    /// collisions and realism EMDs of TRACE, further TRACE checkpoints (--compare, a
    /// fine-tuned one, say), the VAE baseline and constant velocity, under the ETH/UCY 8/12
    /// windows at 2.5 Hz and the thesis's 10 Hz window; writes table_forecast.md/json.
    Forecast(ForecastArgs),
    /// Write the batches of a fresh training run (the same data, preset, --seed and batch as
    /// `trace train`): every step's samples after context dropout, diffusion steps and noise,
    /// the validation batch and the initial weights, for training a twin in another framework
    /// on exactly what motionkit trains on (bench/pytorch/trace_train_twin.py).
    Export(ExportArgs),
    /// Measure the latency of a guided plan for a 20-agent scene (100 steps and strided), one
    /// guided denoising step at batch 400, and training throughput.
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// TRACE checkpoint.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Steps of the strided setting.
    #[arg(long, default_value_t = 10)]
    few: usize,
    /// Repetitions (median reported).
    #[arg(long, default_value_t = 1)]
    reps: usize,
    /// Distilled checkpoints (`trace distill`) whose plan latency to measure beside the
    /// teacher's, each at its own steps with DDIM (repeatable).
    #[arg(long)]
    distilled: Vec<PathBuf>,
    /// Skip the plan latencies: time only the denoising and training steps (seconds instead of
    /// a minute; for profiling).
    #[arg(long, conflicts_with = "distilled")]
    no_plans: bool,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// TRACE checkpoint directory.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// VAE baseline checkpoint directory ("none" to skip the VAE rows).
    #[arg(long, default_value = DEFAULT_VAE, value_parser = crate::ui::asset_path)]
    vae: PathBuf,
    /// Scenes to evaluate: a dataset (its test split), a directory of scene JSONs (imported
    /// ones, say) or one scene file. Rows that need a map are skipped, with a note, when a
    /// scene has none.
    #[arg(long)]
    data: PathBuf,
    /// Number of test scenes.
    #[arg(long, default_value_t = 100)]
    scenes: usize,
    /// Evaluate only shard I of N (0-based): the test scenes at positions k with k % N == I.
    /// `motionkit merge` puts the N shards together into the one-run Table 5.1.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    /// Samples per pedestrian.
    #[arg(long, default_value_t = 20)]
    samples: usize,
    /// Denoising steps (default: the model's 100).
    #[arg(long)]
    steps: Option<usize>,
    /// Guidance weights for waypoint,obstacle,agent.
    #[arg(long, value_delimiter = ',', default_values_t = [1.0, 1.0, 1.0])]
    weights: Vec<f64>,
    /// Row groups to evaluate: none, obstacle, agent, waypoint, all.
    #[arg(long, value_delimiter = ',', default_value = "none,obstacle,agent,waypoint,all")]
    guides: Vec<String>,
    /// Only TRACE's own rows (clean guidance), no TRACE-Filter or TRACE-Noisy rows.
    #[arg(long)]
    trace_only: bool,
    /// How guidance enters the TRACE rows: clean (the thesis's) or adam (on the clean
    /// prediction, forward passes only).
    #[arg(long, value_enum, default_value_t = ModeArg::Clean)]
    mode: ModeArg,
    /// Sampler instead of the checkpoint's own (ddim on a DDPM-trained model: the undistilled
    /// few-step baseline).
    #[arg(long, value_enum)]
    sampler: Option<SamplerArg>,
    /// Adam iterations of the VAE latent optimization.
    #[arg(long, default_value_t = 50)]
    vae_iters: usize,
    /// How filtering picks the samples under agent guidance: per-agent, or one index for the
    /// whole scene (the reference's).
    #[arg(long, value_enum, default_value_t = SelectionArg::PerAgent)]
    selection: SelectionArg,
    /// Classifier-free weight of the TRACE rows: eps = (1 + w) eps_cond - w eps_uncond (0: the
    /// conditional model alone; above 0 leans harder on the map and neighbours).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    w: f64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct ForecastArgs {
    /// Scene sets, each evaluated in its own rows (repeat or comma-separate): a dataset (its
    /// test split), a directory of scene JSONs (imported ones, say) or one scene file.
    #[arg(long, required = true, value_delimiter = ',')]
    data: Vec<PathBuf>,
    /// TRACE checkpoint (the row `trace`).
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// A further TRACE checkpoint in its own row, as LABEL=DIR (repeatable), e.g.
    /// fine-tuned=runs/ft.
    #[arg(long, value_parser = parse_labelled_checkpoint)]
    compare: Vec<LabelledCheckpoint>,
    /// VAE baseline checkpoint ("none" to skip its row).
    #[arg(long, default_value = DEFAULT_VAE, value_parser = crate::ui::asset_path)]
    vae: PathBuf,
    /// Window settings: eth-ucy (8 observed / 12 predicted at 2.5 Hz) and thesis (the model's
    /// 3.0 s / 5.2 s at 10 Hz).
    #[arg(long, value_delimiter = ',', default_value = "eth-ucy,thesis")]
    protocol: Vec<motionkit_trace::eval::forecast::Protocol>,
    /// Samples per pedestrian (best-of-N).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    samples: u64,
    /// Denoising steps of TRACE (default: each checkpoint's own).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    steps: Option<u64>,
    /// Seconds between window starts (default: the protocol's predicted span, so windows share
    /// no predicted frame; the ETH/UCY benchmark slides by 0.4 s).
    #[arg(long)]
    stride: Option<f64>,
    /// At most this many windows per protocol and scene set (evenly spread).
    #[arg(long, default_value_t = 100)]
    windows: usize,
    /// Forecast only shard I of N (0-based) of each protocol's windows: those at positions k
    /// with k % N == I. `motionkit merge` sums the N shards into the table.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

/// `LABEL=DIR` of `--compare`.
#[derive(Clone, Debug)]
pub struct LabelledCheckpoint {
    label: String,
    dir: PathBuf,
}

fn parse_labelled_checkpoint(s: &str) -> Result<LabelledCheckpoint, String> {
    let (label, dir) = s
        .split_once('=')
        .filter(|(l, d)| !l.is_empty() && !d.is_empty())
        .ok_or_else(|| format!("`{s}`: expected LABEL=DIR, e.g. fine-tuned=runs/ft"))?;
    Ok(LabelledCheckpoint { label: label.to_string(), dir: crate::ui::asset_path(dir)? })
}

/// The VAE baseline checkpoint shipped in the repository.
pub const DEFAULT_VAE: &str = "models/trace-vae-small";

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Simulate ORCA crowds: ORCA-Maps (--maps, default: up to 10 agents among up to 20
    /// obstacles) or ORCA-Interact (--interact: up to 20 agents, no obstacles). 10 s per scene,
    /// stored at 10 Hz, split 80/10/10 by the seed.
    Orca {
        /// Output dataset directory (must not already hold scenes).
        #[arg(long)]
        out: PathBuf,
        /// Number of scenes.
        #[arg(long, default_value_t = 1000)]
        scenes: usize,
        /// ORCA-Maps (default).
        #[arg(long, conflicts_with = "interact")]
        maps: bool,
        /// ORCA-Interact.
        #[arg(long)]
        interact: bool,
        /// Generate only shard I of N (0-based): the scenes whose index k has k % N == I.
        /// `motionkit merge` puts the N shard directories together into the one-run dataset.
        #[arg(long, default_value = "0/1")]
        shard: Shard,
    },
    /// Convert a pedestrian annotation file into a scene JSON: ETH/UCY text (`frame id x y`
    /// per line, the default), BIWI obsmat.txt, trajnet++ ndjson or SDD annotations.txt
    /// (--format). Also `trace data import`.
    #[command(visible_alias = "import")]
    Ethucy {
        /// Input file.
        file: PathBuf,
        /// The file's format.
        #[arg(long, value_enum, default_value_t = FormatArg::Ethucy)]
        format: FormatArg,
        /// SDD: metres per pixel of the scene's reference image (SDD publishes one per scene).
        #[arg(long)]
        metres_per_pixel: Option<f64>,
        /// SDD: the agent label to import.
        #[arg(long, default_value = "Pedestrian")]
        label: String,
        /// Obstacles of the scene (walls, buildings) as polygons and segments, rasterized into
        /// its map so that obstacle guidance and the map features see them. JSON:
        /// {"polygons": [[[x, y], ...]], "segments": [[[x0, y0], [x1, y1]]], "segment_width":
        /// 0.3}; or WKT, one POLYGON ((x y, ...)) or LINESTRING (x y, ...) per line.
        #[arg(long)]
        obstacles: Option<PathBuf>,
        /// Frame numbers per second of the file (ETH/UCY annotations: 25, with a frame step of 10).
        #[arg(long, allow_negative_numbers = true)]
        fps: f64,
        /// Two rows of one pedestrian at one frame: refuse the file (naming the lines) or
        /// average them.
        #[arg(long, value_enum, default_value_t = DedupeArg::Refuse)]
        dedupe: DedupeArg,
        /// Resampling onto the 10 Hz grid: cubic (continuous velocity through the samples) or
        /// linear (velocity jumps at every sample, acceleration spikes between).
        #[arg(long, value_enum, default_value_t = InterpolateArg::Cubic)]
        interpolate: InterpolateArg,
        /// Output directory for the scene JSON.
        #[arg(long)]
        out: PathBuf,
        /// Agent radius in metres.
        #[arg(long, default_value_t = 0.3)]
        radius: f64,
    },
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset directories (repeat or comma-separate to mix, e.g. ORCA-Maps and ORCA-Interact).
    #[arg(long, required = true, value_delimiter = ',')]
    data: Vec<PathBuf>,
    /// Model size: small (CPU, minutes) or paper (reference sizes); tiny is for tests.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// What to train: trace (the diffusion model) or vae (the CVAE baseline of Table 5.1).
    #[arg(long, value_enum, default_value_t = ModelKind::Trace)]
    model: ModelKind,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the checkpoint in --out.
    #[arg(long)]
    resume: bool,
    /// Fine-tune: start from this trained checkpoint (its config, normalization and weights;
    /// --config is not used) on --data, by default for 2000 steps at half the learning rate.
    #[arg(long, conflicts_with = "resume", value_parser = crate::ui::asset_path)]
    resume_from: Option<PathBuf>,
    /// Optimizer steps (default: 20000 small, 100000 paper, 2000 fine-tuning).
    #[arg(long)]
    steps: Option<usize>,
    /// Batch size (default: 64 small, 400 paper).
    #[arg(long)]
    batch: Option<usize>,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    /// Stop (with a checkpoint) after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Load at most this many scenes per dataset split.
    #[arg(long)]
    limit_scenes: Option<usize>,
    /// Validate (a `loss.csv` row) every this many steps (default: 250 small and paper).
    #[arg(long)]
    val_every: Option<usize>,
    /// The model from this TOML (the format of a checkpoint's config.toml) instead of the
    /// --config preset's; its normalization is measured again on --data. --config still sets
    /// the training options (steps, batch, learning rate, EMA).
    #[arg(long, conflicts_with_all = ["resume", "resume_from"])]
    model_config: Option<PathBuf>,
    /// Weight of TRACE's obstacle term (`loss.obstacle_weight`: the clean prediction's overlap
    /// with the obstacles of its map crop; not the thesis's loss) for a new or fine-tuning run.
    #[arg(long, conflicts_with = "resume")]
    obstacle_weight: Option<f64>,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Dataset directories, as `trace train --data` takes them.
    #[arg(long, required = true, value_delimiter = ',')]
    data: Vec<PathBuf>,
    /// Model size whose features and normalization the arrays follow.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// Training steps to export (rows: steps x batch).
    #[arg(long)]
    steps: usize,
    /// Batch size (default: the preset's).
    #[arg(long)]
    batch: Option<usize>,
    /// Load at most this many scenes per dataset split.
    #[arg(long)]
    limit_scenes: Option<usize>,
    /// Validation every this many steps, written to run.json for the twin (default: the
    /// preset's).
    #[arg(long)]
    val_every: Option<usize>,
    /// The directory to write (refused if it exists).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct DistillArgs {
    /// The teacher checkpoint (a trained model or an earlier student).
    #[arg(long = "from", default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    teacher: PathBuf,
    /// Denoising steps of the student.
    #[arg(long)]
    steps: usize,
    /// The teacher's steps (default 2 * steps - 1; an earlier student's own count is used).
    #[arg(long)]
    teacher_steps: Option<usize>,
    /// Dataset directories the teacher was trained on (their train and val splits).
    #[arg(long, required = true, value_delimiter = ',')]
    data: Vec<PathBuf>,
    /// Student checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the distillation in --out.
    #[arg(long)]
    resume: bool,
    /// Optimizer steps.
    #[arg(long, default_value_t = 2000)]
    train_steps: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    /// Stop (with a checkpoint) after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Load at most this many scenes per dataset split.
    #[arg(long)]
    limit_scenes: Option<usize>,
}

#[derive(Args, Debug)]
pub struct SampleArgs {
    /// TRACE checkpoint directory.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Scene JSON file (from `trace data`).
    #[arg(long)]
    scene: PathBuf,
    /// Obstacles to add to the scene: polygons and wall segments in JSON or WKT (see
    /// `trace data import --help`), rasterized into its map.
    #[arg(long)]
    obstacles: Option<PathBuf>,
    /// Current frame (default: the first with a full 3 s history).
    #[arg(long)]
    t: Option<usize>,
    /// Samples per pedestrian.
    #[arg(long, default_value_t = 20)]
    samples: usize,
    /// Classifier-free weight w (0 = conditional, -1 = unconditional, >0 = stronger conditioning).
    #[arg(long, default_value_t = 0.0)]
    w: f64,
    /// Guidance terms: comma list of name[:weight] from waypoint, obstacle, agent, social,
    /// speed=TARGET (m/s), or none. Waypoint goals are the recorded positions 4 s ahead.
    #[arg(long, default_value = "none")]
    guide: String,
    /// Goal of one pedestrian for waypoint guidance, as ID=X,Y (metres, world frame; repeatable).
    /// Pedestrians without one use their recorded position 4 s ahead.
    #[arg(long = "goal", value_name = "ID=X,Y")]
    goals: Vec<String>,
    /// Guidance terms from a TOML file ([[guide]] name = "..." weight = ...), instead of --guide.
    #[arg(long)]
    guide_file: Option<PathBuf>,
    /// clean (TRACE, Eq. 5.8), noisy (Eq. 5.7), filter (no guidance while denoising) or adam
    /// (on the clean prediction without a backward pass through the denoiser).
    #[arg(long, value_enum, default_value_t = ModeArg::Clean)]
    mode: ModeArg,
    /// How filtering picks the samples under agent or social guidance: per-agent, or one
    /// index for the whole scene (the reference's).
    #[arg(long, value_enum, default_value_t = SelectionArg::PerAgent)]
    selection: SelectionArg,
    /// Denoising steps (default: the model's 100; fewer = strided sampling).
    #[arg(long)]
    steps: Option<usize>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Also run a closed-loop rollout and write it as rollout.gif.
    #[arg(long)]
    gif: bool,
    /// Closed loop: re-plan every N steps (0.1 s each).
    #[arg(long, default_value_t = 10)]
    replan: usize,
    /// Closed loop: steps to simulate.
    #[arg(long, default_value_t = 50)]
    duration: usize,
}

/// The TRACE checkpoint shipped in the repository.
pub const DEFAULT_CKPT: &str = "models/trace-small";

pub fn parse_guide(
    spec: &str,
    file: Option<&PathBuf>,
) -> anyhow::Result<Vec<motionkit_trace::guidance::GuideTerm>> {
    match file {
        Some(f) => Ok(motionkit_trace::guidance::load_spec_file(f)?),
        None => Ok(motionkit_trace::guidance::parse_spec(spec)?),
    }
}

/// A denoising sampler named on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SamplerArg {
    Ddpm,
    Ddim,
}

impl SamplerArg {
    fn sampler(self) -> motionkit_trace::sample::Sampler {
        match self {
            SamplerArg::Ddpm => motionkit_trace::sample::Sampler::Ddpm,
            SamplerArg::Ddim => motionkit_trace::sample::Sampler::Ddim,
        }
    }
}

/// What `trace train` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModelKind {
    /// The TRACE diffusion model.
    Trace,
    /// The CVAE baseline of Table 5.1.
    Vae,
}

/// How guidance enters sampling.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// On the clean prediction (TRACE, Eq. 5.8).
    Clean,
    /// On the noisy mean (Eq. 5.7).
    Noisy,
    /// No guidance while denoising; only the filtering of samples.
    #[value(alias = "off")]
    Filter,
    /// On the clean prediction itself, as CTG does: Adam steps on the prediction (each bounded by
    /// the step's noise scale), with no backward pass through the denoiser, so a step costs one
    /// forward pass.
    Adam,
}

/// How filtering picks the samples when agent or social guidance couples agents.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SelectionArg {
    /// Each agent its own sample, the coupling terms measured between the chosen samples.
    PerAgent,
    /// One sample index for the whole scene (the reference's filtering).
    Scene,
}

impl SelectionArg {
    pub fn selection(self) -> motionkit_trace::sample::Selection {
        match self {
            SelectionArg::PerAgent => motionkit_trace::sample::Selection::PerAgent,
            SelectionArg::Scene => motionkit_trace::sample::Selection::SceneIndex,
        }
    }
}

impl ModeArg {
    pub fn mode(self) -> GuideMode {
        match self {
            ModeArg::Clean => GuideMode::Clean,
            ModeArg::Noisy => GuideMode::Noisy,
            ModeArg::Filter => GuideMode::Off,
            ModeArg::Adam => motionkit_trace::sample::ADAM_GUIDANCE,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ModeArg::Clean => "clean",
            ModeArg::Noisy => "noisy",
            ModeArg::Filter => "filter",
            ModeArg::Adam => "adam",
        }
    }
}

pub fn run(cmd: TraceCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        TraceCmd::Data(DataCmd::Orca { out, scenes, maps: _, interact, shard }) => {
            data_orca(&out, scenes, interact, shard, ctx)
        }
        TraceCmd::Data(DataCmd::Ethucy {
            file,
            format,
            metres_per_pixel,
            label,
            obstacles,
            fps,
            out,
            radius,
            dedupe,
            interpolate,
        }) => {
            use motionkit_data::ethucy::Format;
            let format = match format {
                FormatArg::Ethucy => Format::EthUcy,
                FormatArg::Obsmat => Format::Obsmat,
                FormatArg::Trajnet => Format::Trajnet,
                FormatArg::Sdd => Format::Sdd {
                    metres_per_pixel: metres_per_pixel.ok_or_else(|| {
                        anyhow::anyhow!(
                            "--format sdd needs --metres-per-pixel (the scale SDD gives for the scene's reference image)"
                        )
                    })?,
                    label,
                },
            };
            let options = motionkit_data::ethucy::ImportOptions {
                format,
                radius,
                dedupe: dedupe.into(),
                interpolation: match interpolate {
                    InterpolateArg::Cubic => motionkit_data::ethucy::Interpolation::Cubic,
                    InterpolateArg::Linear => motionkit_data::ethucy::Interpolation::Linear,
                },
                ..motionkit_data::ethucy::ImportOptions::new(fps)
            };
            data_ethucy(&file, &options, obstacles.as_deref(), &out)
        }
        TraceCmd::Train(a) => train_cmd(a, ctx),
        TraceCmd::Export(a) => export_cmd(a, ctx),
        TraceCmd::Distill(a) => distill_cmd(a, ctx),
        TraceCmd::Sample(a) => sample(a, ctx),
        TraceCmd::Eval(a) => eval(a, ctx),
        TraceCmd::Forecast(a) => forecast(a, ctx),
        TraceCmd::Bench(a) => bench(a, ctx),
    }
}

fn data_orca(
    out: &std::path::Path,
    scenes: usize,
    interact: bool,
    shard: Shard,
    ctx: &Ctx,
) -> anyhow::Result<()> {
    if out.join("dataset.toml").exists() {
        anyhow::bail!(
            "{}: already holds a dataset (dataset.toml); choose another --out",
            out.display()
        );
    }
    let cfg = if interact { OrcaConfig::interact() } else { OrcaConfig::maps() };
    let t = std::time::Instant::now();
    let [a, b, c] = orca::generate(&cfg, scenes, ctx.seed, shard, out, &mut ctx.progress())?;
    let kind = if interact { "Interact" } else { "Maps" };
    let of_shard =
        if shard.is_whole() { String::new() } else { format!(" (shard {shard} of {scenes})") };
    println!(
        "wrote {} ORCA-{kind} scenes{of_shard} to {} (train {a}, val {b}, test {c}) in {:.1} s",
        a + b + c,
        out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn data_ethucy(
    file: &std::path::Path,
    options: &motionkit_data::ethucy::ImportOptions,
    obstacles: Option<&std::path::Path>,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let mut import = motionkit_data::ethucy::read(file, options)?;
    if let Some(o) = obstacles {
        motionkit_data::obstacles::attach(&mut import.scene, motionkit_data::obstacles::read(o)?);
    }
    for warning in import.warnings(options.fps) {
        eprintln!("warning: {}: {warning}", file.display());
    }
    std::fs::create_dir_all(out)?;
    let s = &import.scene;
    let p = s.save(out)?;
    let mut notes = Vec::new();
    if import.header {
        notes.push("header line skipped".to_string());
    }
    if import.duplicates_averaged > 0 {
        notes.push(format!(
            "{} duplicate rows averaged (--dedupe mean)",
            import.duplicates_averaged
        ));
    }
    notes.push(format!("median speed {:.2} m/s", import.median_speed));
    if !s.obstacles.is_empty() {
        notes.push(format!("{} obstacles rasterized into the map", s.obstacles.len()));
    }
    println!(
        "wrote {} ({} tracks, {} frames at 10 Hz; {})",
        p.display(),
        s.agents.len(),
        s.frames,
        notes.join(", ")
    );
    Ok(())
}

/// `trace data import --format`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    Ethucy,
    Obsmat,
    Trajnet,
    Sdd,
}

/// `--interpolate`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum InterpolateArg {
    Cubic,
    Linear,
}

/// `--dedupe`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DedupeArg {
    Refuse,
    Mean,
}

impl From<DedupeArg> for motionkit_data::ethucy::Dedupe {
    fn from(a: DedupeArg) -> Self {
        match a {
            DedupeArg::Refuse => Self::Refuse,
            DedupeArg::Mean => Self::Mean,
        }
    }
}

fn train_cmd(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let cfg = match &a.model_config {
        Some(file) => motionkit_core::checkpoint::read_config_file::<TraceConfig>(file)?,
        None => TraceConfig::preset(a.config),
    };
    let mut opts = TraceTrainOptions::for_preset(a.config);
    let start = match (&a.resume_from, a.resume) {
        (Some(from), _) => {
            opts = opts.fine_tune(from);
            train::Start::FineTune(from)
        }
        (None, true) => train::Start::Resume,
        (None, false) => train::Start::New,
    };
    opts.run.seed = ctx.seed;
    if let Some(s) = a.steps {
        opts.run.steps = s;
    }
    if let Some(b) = a.batch {
        opts.run.batch = b;
    }
    opts.run.max_seconds = a.minutes.map(|m| m * 60.0).unwrap_or(0.0);
    opts.run.lr_schedule = a.lr_schedule.schedule(opts.run.steps)?;
    opts.limit_scenes = a.limit_scenes;
    opts.obstacle_weight = a.obstacle_weight;
    if let Some(v) = a.val_every {
        opts.run.val_every = v.max(1);
    }
    let r = match a.model {
        ModelKind::Trace => train::train::<motionkit_trace::model::TraceModel>(
            &a.data,
            cfg,
            opts,
            &a.out,
            start,
            &ctx.device,
            &mut ctx.progress(),
        )?,
        ModelKind::Vae => {
            let v = motionkit_trace::vae::VaeConfig::from_trace(&cfg);
            train::train::<motionkit_trace::vae::VaeModel>(
                &a.data,
                v,
                opts,
                &a.out,
                start,
                &ctx.device,
                &mut ctx.progress(),
            )?
        }
    };
    crate::ui::print_trained(&r);
    Ok(())
}

fn export_cmd(a: ExportArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.out.exists() {
        anyhow::bail!("{}: already exists; choose another --out", a.out.display());
    }
    let mut opts = TraceTrainOptions::for_preset(a.config);
    opts.run.seed = ctx.seed;
    opts.run.steps = a.steps;
    if let Some(b) = a.batch {
        opts.run.batch = b;
    }
    if let Some(v) = a.val_every {
        opts.run.val_every = v.max(1);
    }
    opts.limit_scenes = a.limit_scenes;
    motionkit_trace::export::export_stream(
        &a.data,
        TraceConfig::preset(a.config),
        &opts,
        &a.out,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    eprintln!(
        "wrote {} ({} steps x {} samples, the validation batch, the initial weights)",
        a.out.display(),
        opts.run.steps,
        opts.run.batch
    );
    Ok(())
}

fn distill_cmd(a: DistillArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let base = TraceTrainOptions::for_preset(motionkit_trace::config::Preset::Small).run;
    let options = motionkit_trace::distill::DistillOptions {
        run: motionkit_core::train::runner::RunOptions {
            steps: a.train_steps,
            batch: a.batch,
            lr: a.lr,
            lr_schedule: a.lr_schedule.schedule(a.train_steps)?,
            seed: ctx.seed,
            val_every: 100,
            ckpt_every: 100,
            max_seconds: a.minutes.map(|m| m * 60.0).unwrap_or(0.0),
            ..base
        },
        teacher: a.teacher,
        teacher_steps: a.teacher_steps.unwrap_or(2 * a.steps - 1),
        student_steps: a.steps,
        limit_scenes: a.limit_scenes,
    };
    let r = motionkit_trace::distill::distill(
        &a.data,
        options,
        &a.out,
        a.resume,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    let last = r.state.history.last();
    println!(
        "distilled to step {} in {:.1} min; last train loss {}, val loss {}; {}-step DDIM student in {}",
        r.state.step,
        r.state.seconds / 60.0,
        last.map(|l| format!("{:.4}", l.train_loss)).unwrap_or_else(|| "-".into()),
        last.and_then(|l| l.get("val_loss"))
            .map(|v| format!("{v:.4}"))
            .unwrap_or_else(|| "-".into()),
        r.state.options.student_steps,
        r.out.display()
    );
    Ok(())
}

fn bench(a: BenchArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let (model, cfg) = motionkit_trace::load_model(&a.ckpt, &ctx.device)?;
    println!(
        "# TRACE benchmarks: {} model, backend {}, {} threads",
        cfg.preset,
        ctx.kind.name(),
        motionkit_core::backend::threads()
    );
    let bench = motionkit_trace::bench::BenchConfig {
        steps_full: cfg.diffusion.steps,
        steps_few: a.few,
        reps: a.reps,
        plans: !a.no_plans,
    };
    motionkit_trace::bench::run(&model, &cfg, &bench, &ctx.device, |m| {
        println!("{:<64} {:>10.3} {}", m.name, m.value, m.unit)
    });
    for dir in &a.distilled {
        let (student, scfg) = motionkit_trace::load_model(dir, &ctx.device)?;
        let steps = scfg.default_sample_steps();
        for mode in [ModeArg::Clean, ModeArg::Adam] {
            let seconds = motionkit_trace::bench::plan_latency(
                &student,
                &scfg,
                steps,
                mode.mode(),
                a.reps,
                &ctx.device,
            );
            let name = format!(
                "guided plan, 20 x 20 samples, {steps} steps (distilled, {:?}, {} guidance)",
                scfg.diffusion.sampler,
                mode.name()
            );
            println!("{name:<64} {seconds:>10.3} s   {}", dir.display());
        }
    }
    Ok(())
}

fn sample(a: SampleArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.samples == 0 {
        anyhow::bail!("--samples: expected at least 1 sample per pedestrian, found 0");
    }
    if a.steps == Some(0) {
        anyhow::bail!("--steps: expected at least 1 denoising step, found 0");
    }
    let mut scene = motionkit_data::Scene::load(&a.scene)?;
    if let Some(file) = &a.obstacles {
        motionkit_data::obstacles::attach(&mut scene, motionkit_data::obstacles::read(file)?);
    }
    let (model, cfg) = motionkit_trace::load_model(&a.ckpt, &ctx.device)?;
    if let Some(steps) = a.steps.filter(|&k| k > cfg.diffusion.steps) {
        anyhow::bail!(
            "--steps: {steps} is more than the {} steps the model was trained with",
            cfg.diffusion.steps
        );
    }
    let t = a.t.unwrap_or(cfg.features.history - 1);
    if t >= scene.frames {
        anyhow::bail!(
            "--t: frame {t} is past the end of {} ({} frames)",
            a.scene.display(),
            scene.frames
        );
    }
    let agents = plannable(&scene, t);
    if agents.is_empty() {
        anyhow::bail!(
            "{}: no pedestrian is present at frame {t} with a past to condition on",
            a.scene.display()
        );
    }
    let guide = parse_guide(&a.guide, a.guide_file.as_ref())?;
    let per_agent = sample_goals(&a, &scene, &agents, t)?;
    let without_goal: Vec<u32> = agents
        .iter()
        .zip(&per_agent)
        .filter(|(_, g)| g.is_none())
        .map(|(&i, _)| scene.agents[i].id)
        .collect();
    let goals: Option<Vec<motionkit_geometry::P2>> = per_agent.into_iter().collect();
    check_guides(&a, &scene, &guide, &without_goal, t)?;
    let mut opts =
        SampleOpts::new(a.samples, a.steps.unwrap_or(cfg.default_sample_steps()), guide, ctx.seed);
    opts.w = a.w;
    opts.mode = a.mode.mode();
    opts.selection = a.selection.selection();
    let t0 = std::time::Instant::now();
    let request = PlanRequest { scene: &scene, frame: t, agents: &agents, goals };
    let plans = sample_scene(&model, &cfg, &request, &opts, &ctx.device);
    let secs = t0.elapsed().as_secs_f64();
    write_plans(&a, &request, &plans, &opts, secs)?;
    if a.gif {
        let rollout = ClosedLoop { duration: a.duration, replan: a.replan.max(1) };
        let (sc, hist) = closed_loop(&model, &cfg, &request, rollout, &opts, &ctx.device);
        let end = t + a.duration.min(sc.frames - 1 - t);
        let frames = motionkit_trace::render::rollout_frames(&sc, &agents, t, end, 480);
        motionkit_viz::save_gif(&a.out.join("rollout.gif"), &frames, 10)?;
        println!(
            "closed loop: {} re-plans over {:.1} s; wrote {}/rollout.gif",
            hist.len(),
            a.duration as f64 * scene.dt,
            a.out.display()
        );
    }
    Ok(())
}

/// Waypoint goals of `agents`: `--goal ID=X,Y` where given, else the recorded position 4 s
/// ahead; `None` for an agent that has neither.
fn sample_goals(
    a: &SampleArgs,
    scene: &motionkit_data::Scene,
    agents: &[usize],
    t: usize,
) -> anyhow::Result<Vec<Option<motionkit_geometry::P2>>> {
    let mut given = std::collections::HashMap::new();
    for g in &a.goals {
        let parsed = g.split_once('=').and_then(|(id, xy)| {
            let (x, y) = xy.split_once(',')?;
            Some((
                id.trim().parse::<u32>().ok()?,
                [x.trim().parse::<f64>().ok()?, y.trim().parse::<f64>().ok()?],
            ))
        });
        match parsed {
            Some((id, p)) if p[0].is_finite() && p[1].is_finite() => {
                if !agents.iter().any(|&i| scene.agents[i].id == id) {
                    anyhow::bail!(
                        "--goal {g}: no pedestrian with id {id} is present at frame {t} of {}",
                        a.scene.display()
                    );
                }
                given.insert(id, p);
            }
            _ => anyhow::bail!("--goal: expected ID=X,Y (for example 3=1.5,-2), found '{g}'"),
        }
    }
    Ok(agents
        .iter()
        .map(|&i| given.get(&scene.agents[i].id).copied().or_else(|| scene.agents[i].at(t + 40)))
        .collect())
}

/// Refuse guidance the scene cannot serve, and a non-finite classifier-free weight.
fn check_guides(
    a: &SampleArgs,
    scene: &motionkit_data::Scene,
    guide: &[motionkit_trace::guidance::GuideTerm],
    without_goal: &[u32],
    t: usize,
) -> anyhow::Result<()> {
    if guide.iter().any(|g| g.kind.name() == "waypoint") && !without_goal.is_empty() {
        let ids: Vec<String> = without_goal.iter().map(u32::to_string).collect();
        anyhow::bail!(
            "--guide waypoint: pedestrian{} {} of {} ha{} neither a --goal nor a recorded position 4 s after frame {t} (give one with --goal {}=X,Y)",
            if ids.len() == 1 { "" } else { "s" },
            ids.join(", "),
            a.scene.display(),
            if ids.len() == 1 { "s" } else { "ve" },
            ids[0]
        );
    }
    if guide.iter().any(|g| g.kind.name() == "obstacle") && scene.map.is_none() {
        anyhow::bail!("--guide obstacle: {} has no map", a.scene.display());
    }
    if !a.w.is_finite() {
        anyhow::bail!("--w: expected a finite classifier-free weight, found {}", a.w);
    }
    Ok(())
}

/// `plans.json` and `scene.png` of a sampling run.
fn write_plans(
    a: &SampleArgs,
    request: &PlanRequest,
    plans: &motionkit_trace::sample::Plans,
    opts: &SampleOpts,
    secs: f64,
) -> anyhow::Result<()> {
    let (scene, t) = (request.scene, request.frame);
    std::fs::create_dir_all(&a.out)?;
    let json = serde_json::json!({
        "scene": a.scene.display().to_string(), "t": t, "agents": plans.agents, "chosen": plans.chosen,
        "loss": plans.loss, "world": plans.world, "speed": plans.speed, "seconds": secs,
        "samples": opts.samples, "steps": opts.steps, "w": opts.w, "mode": a.mode.name(),
        "guide": opts.guide, "goals": request.goals,
    });
    motionkit_core::checkpoint::write_atomic(
        &a.out.join("plans.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let title = format!(
        "{} t={:.1}s guide={} mode={}",
        scene.name,
        t as f64 * scene.dt,
        a.guide,
        a.mode.name()
    );
    motionkit_trace::render::render_plans(scene, t, plans, request.goals.as_deref(), &title, 640)
        .save_png(&a.out.join("scene.png"))?;
    println!(
        "planned {} pedestrians x {} samples in {secs:.2} s; wrote {}/plans.json and scene.png",
        request.agents.len(),
        opts.samples,
        a.out.display()
    );
    Ok(())
}

/// Recorded positions `ahead` steps after `t` for each agent, if all have them.
pub fn goals_ahead(
    scene: &motionkit_data::Scene,
    agents: &[usize],
    t: usize,
    ahead: usize,
) -> Option<Vec<motionkit_geometry::P2>> {
    agents.iter().map(|&i| scene.agents[i].at(t + ahead)).collect()
}

fn eval(a: EvalArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_trace::eval::{EvalOpts, Models, render_examples, tally51, write_tally};
    if a.weights.len() != 3 {
        anyhow::bail!(
            "--weights: expected three numbers waypoint,obstacle,agent, found {}",
            a.weights.len()
        );
    }
    let (model, cfg) = motionkit_trace::load_model(&a.ckpt, &ctx.device)?;
    let vae = load_vae(&a.vae, ctx)?;
    let (scenes, source) = motionkit_data::Dataset::load_eval_scenes(&a.data, Some(a.scenes))?;
    // row groups the data supports: obstacle guidance needs every scene's map
    let mapless = scenes.iter().filter(|s| s.map.is_none()).count();
    let mut guides = a.guides.clone();
    let mut skipped = vec![];
    if mapless > 0 {
        skipped = guides.iter().filter(|g| *g == "obstacle" || *g == "all").cloned().collect();
        guides.retain(|g| g != "obstacle" && g != "all");
        if !skipped.is_empty() {
            eprintln!(
                "note: rows {} skipped: {mapless} of {} scenes have no map (obstacle guidance needs one; `trace data import --obstacles` gives walls to imported scenes)",
                skipped.join(", "),
                scenes.len()
            );
        }
    }
    anyhow::ensure!(!guides.is_empty(), "--guides: no row group the scenes support is left");
    let o = EvalOpts {
        scenes: a.scenes,
        samples: a.samples,
        steps: a.steps.unwrap_or(cfg.default_sample_steps()).clamp(1, cfg.diffusion.steps),
        weights: [a.weights[0], a.weights[1], a.weights[2]],
        vae_iters: a.vae_iters,
        seed: ctx.seed,
        goal_step: 40,
        guides,
        examples: 3,
        clean_only: a.trace_only,
        mode: a.mode.mode(),
        sampler: a.sampler.map(SamplerArg::sampler),
        shard: a.shard,
        selection: a.selection.selection(),
        w: a.w,
    };
    if !o.w.is_finite() {
        anyhow::bail!("--w: expected a finite classifier-free weight, found {}", o.w);
    }
    if let Some(g) = o.guides.iter().find(|g| !motionkit_trace::eval::GUIDES.contains(&g.as_str()))
    {
        anyhow::bail!(
            "--guides: unknown row group '{g}', expected none, obstacle, agent, waypoint or all"
        );
    }
    let models =
        Models { trace: &model, trace_config: &cfg, vae: vae.as_ref().map(|(m, c)| (m, c)) };
    // no timing in the header: a merged sharded run writes the same table as one run
    let mut header = format!(
        "# Table 5.1 ({} scenes: {source}{}), TRACE {} model ({} steps, {:?}), {} samples, weights waypoint/obstacle/agent {:?}",
        scenes.len().min(a.scenes),
        if skipped.is_empty() {
            String::new()
        } else {
            format!("; rows {} skipped: scenes without a map", skipped.join(", "))
        },
        cfg.preset,
        o.steps,
        o.sampler.unwrap_or(cfg.diffusion.sampler),
        o.samples,
        o.weights,
    );
    if o.w != 0.0 {
        header += &format!(", classifier-free w = {}", o.w);
    }
    let (mut tally, examples) =
        tally51(&models, &scenes, &o, &header, &ctx.device, &mut ctx.progress());
    tally.examples = render_examples(&a.out, &examples, &scenes)?;
    let md = write_tally(&a.out, &tally)?;
    let secs = tally.seconds;
    if a.shard.is_whole() {
        println!("{md}");
        println!(
            "wrote {}/table51.md, table51.json and index.html in {secs:.0} s",
            a.out.display()
        );
    } else {
        println!(
            "shard {}: {} of {} scenes in {secs:.0} s; wrote {} (merge the shards with `motionkit merge` for Table 5.1)",
            a.shard,
            tally.scenes.len(),
            tally.scenes_total,
            a.out.join("tallies51.json").display()
        );
    }
    Ok(())
}

/// The VAE baseline of `--vae`, or none for "none".
fn load_vae(
    dir: &std::path::Path,
    ctx: &Ctx,
) -> anyhow::Result<Option<(motionkit_trace::vae::VaeModel, motionkit_trace::vae::VaeConfig)>> {
    if dir.as_os_str() == "none" {
        return Ok(None);
    }
    Ok(Some(motionkit_trace::vae::load(dir, &ctx.device)?))
}

fn forecast(a: ForecastArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_trace::eval::forecast::{self, Forecaster, Method};
    if let Some(s) = a.stride.filter(|s| !(s.is_finite() && *s > 0.0)) {
        anyhow::bail!("--stride: expected a positive number of seconds, found {s}");
    }
    let (model, cfg) = motionkit_trace::load_model(&a.ckpt, &ctx.device)?;
    let mut compared = Vec::new();
    for c in &a.compare {
        compared.push((c.label.clone(), motionkit_trace::load_model(&c.dir, &ctx.device)?));
    }
    let vae = load_vae(&a.vae, ctx)?;
    let mut methods = vec![Method {
        label: "constant_velocity".into(),
        forecaster: Forecaster::ConstantVelocity,
    }];
    if let Some((m, c)) = &vae {
        methods.push(Method { label: "vae".into(), forecaster: Forecaster::Vae(m, c) });
    }
    methods.push(Method { label: "trace".into(), forecaster: Forecaster::Trace(&model, &cfg) });
    for (label, (m, c)) in &compared {
        methods
            .push(Method { label: format!("trace:{label}"), forecaster: Forecaster::Trace(m, c) });
    }
    let o = forecast::ForecastOpts {
        protocols: a.protocol.clone(),
        samples: a.samples as usize,
        steps: a.steps.map(|s| s as usize),
        stride: a.stride.map(|s| ((s / cfg.features.dt).round() as usize).max(1)),
        max_windows: Some(a.windows),
        seed: ctx.seed,
        shard: a.shard,
    };
    let mut sets = Vec::new();
    let mut sources = Vec::new();
    for dir in &a.data {
        let (scenes, source) = motionkit_data::Dataset::load_eval_scenes(dir, None)?;
        let label = dir.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        sources.push(format!("`{label}`: {} scenes ({source})", scenes.len()));
        sets.extend(forecast::tally_forecast(
            &label,
            &scenes,
            &methods,
            &o,
            &ctx.device,
            &mut ctx.progress(),
        )?);
    }
    let mut models = vec![format!("trace `{}`", motionkit_base::assets::shown(&a.ckpt))];
    models.extend(
        a.compare
            .iter()
            .map(|c| format!("trace:{} `{}`", c.label, motionkit_base::assets::shown(&c.dir))),
    );
    if vae.is_some() {
        models.push(format!("vae `{}`", motionkit_base::assets::shown(&a.vae)));
    }
    let header = format!(
        "Data: {}. Models: {}. {} samples per pedestrian, {} denoising steps, seed {}, windows every {}, at most {} per protocol and data.",
        sources.join("; "),
        models.join(", "),
        o.samples,
        o.steps.map_or("each checkpoint's own".to_string(), |s| s.to_string()),
        ctx.seed,
        a.stride.map_or("predicted span".to_string(), |s| format!("{s} s")),
        a.windows,
    );
    let tally = forecast::ForecastTally {
        header,
        methods: methods.iter().map(|m| m.label.clone()).collect(),
        shard: (!a.shard.is_whole()).then_some(a.shard),
        sets,
    };
    let md = tally.write(&a.out)?;
    if !a.shard.is_whole() {
        println!(
            "shard {}: wrote {} (merge the shards with `motionkit merge` for the table)",
            a.shard,
            a.out.join(forecast::TALLY_FILE).display()
        );
        return Ok(());
    }
    if !ctx.quiet {
        println!("{md}");
    }
    println!("wrote {}", a.out.join("table_forecast.md").display());
    Ok(())
}
