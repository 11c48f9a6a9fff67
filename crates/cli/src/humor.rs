//! `motionkit humor ...`: HuMoR's data, training and sampling.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use motionkit_body::BodyModel;
use motionkit_body::model;
use motionkit_core::preset::Preset;
use motionkit_core::train::runner::{EmaOptions, RunOptions};
use motionkit_humor::data::amass::AmassImport;
use motionkit_humor::data::bvh::{BvhImport, UpAxis, read_joint_map};
use motionkit_humor::data::{self, DeepMimicImport, Split};
use motionkit_humor::model::{Ablations, HumorConfig};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum HumorCmd {
    /// Build HuMoR's motion dataset (clips at 30 fps on the body model, floor, contacts,
    /// split by clip).
    #[command(subcommand)]
    Data(DataCmd),
    /// Train the CVAE prior (or continue one with --resume).
    Train(TrainArgs),
    /// Sample motion from the prior, starting at a frame of a clip: per sample an NPZ of
    /// per-frame parameters (and contact probabilities), a BVH and an animated GIF of the body
    /// on the floor with its contacts coloured.
    Sample(SampleArgs),
    /// Fit the initial-state GMM (12 components, full covariance, EM from k-means) on the
    /// train clips into a checkpoint directory (`humor train` does it when it finishes).
    FitGmm(FitGmmArgs),
    /// Reproduce Table 2.1 on the test clips (future prediction: best of 50 samples over 2 s
    /// windows; diversity: APD of 50 samples over 5 s) for MVAE, HuMoR and HuMoR (Qual);
    /// writes table21.md and table21.json into --out.
    EvalPrior(EvalPriorArgs),
    /// Time a training step (10-step window, every loss, forward + backward, batch 32) and a
    /// 90-step sampling rollout at batch 1 and 50 (compare with bench/compare_humor.sh).
    Bench(BenchArgs),
    /// Fit motion, body shape and contacts to observed 3D joints, keypoints or markers (NPZ,
    /// JSON or CSV; metres, Z up, floor at z = 0; other rates resampled to 30 fps) or to
    /// OpenPose 2D keypoints with a camera, with HuMoR as the motion prior: the reference's
    /// three stages with L-BFGS. Writes fit.npz, fit.bvh, fit.json, fit.gif, index.html.
    Fit(FitArgs),
    /// Table 2.2 on held-out windows of the test clips: 43 markers occluded below 0.9 m, and
    /// 4 cm noise on the joints (seeded per window), fitted with VPoser-t, MVAE as the prior
    /// and HuMoR.
    EvalFit(EvalFitArgs),
    /// Synthesize observations to fit from a clip of a dataset (seeded): noisy 3D joints,
    /// occluded markers, or 2D keypoints (an OpenPose directory and a camera TOML).
    Synth(SynthArgs),
}

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Dataset directory.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Clip name (one of the dataset's clips/).
    #[arg(long, default_value = "turn_right1")]
    clip: String,
    /// First frame and number of frames.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    #[arg(long, default_value_t = 90)]
    frames: usize,
    /// What to synthesize.
    #[arg(long, value_enum)]
    kind: ObsKind,
    /// Noise: metres for 3D joints, pixels for 2D keypoints (of confidence 1).
    #[arg(long)]
    noise: Option<f64>,
    /// 2D and RGB-D: a camera orbiting 30 degrees while tracking the person.
    #[arg(long)]
    moving: bool,
    /// Output directory (obs.npz; or openpose/ and camera.toml; or clouds/, with openpose/
    /// and camera.toml for points3d-joints2d).
    #[arg(long)]
    out: PathBuf,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// HuMoR dataset directory (windows and start states).
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Model size.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// Repetitions (median reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Skip the fits (90 frames of noisy joints with the shipped prior, batched transitions
    /// and the reference's rollout; the rollout takes minutes).
    #[arg(long)]
    no_fit: bool,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(Args, Debug)]
pub struct EvalPriorArgs {
    /// HuMoR checkpoint (rows humor and humor_qual).
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// MVAE checkpoint (trained with --mvae); "none" skips the row.
    #[arg(long, default_value = DEFAULT_MVAE, value_parser = crate::ui::asset_path)]
    mvae: PathBuf,
    /// HuMoR dataset directory (its test clips are used).
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Samples per start state.
    #[arg(long, default_value_t = 50)]
    samples: usize,
    /// Frames between prediction windows.
    #[arg(long, default_value_t = 30)]
    stride: usize,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
    /// Evaluate only shard I of N (0-based) of the test clips: those at positions k with
    /// k % N == I. `motionkit merge` sums the N shards into Table 2.1.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
}

pub const DEFAULT_MVAE: &str = "models/mvae-small";
pub const DEFAULT_ABLATIONS: &str = "models/humor-ablations";

#[derive(Args, Debug)]
pub struct FitGmmArgs {
    /// HuMoR dataset directory.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Checkpoint directory to write init_gmm.json into.
    #[arg(long)]
    ckpt: PathBuf,
}

pub const DEFAULT_CKPT: &str = "models/humor-small";
pub const DEFAULT_DATA: &str = "data/humor-deepmimic";

#[derive(Args, Debug)]
pub struct SampleArgs {
    /// HuMoR checkpoint directory.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// HuMoR dataset directory the start state comes from.
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Clip of the start state (a name in the dataset's clips/).
    #[arg(long, default_value = "walk")]
    clip: String,
    /// Start frame within the clip.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Seconds to generate.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Number of samples.
    #[arg(long, default_value_t = 3)]
    samples: usize,
    /// HuMoR-Qual: feed the body model's joints back each step.
    #[arg(long)]
    qual: bool,
    /// No GIFs (NPZ and BVH only).
    #[arg(long)]
    no_gif: bool,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// HuMoR dataset directory (train and val clips).
    #[arg(long)]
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
    #[arg(long, default_value_t = 6000)]
    steps: usize,
    /// Stop (and checkpoint) after this many minutes of this invocation.
    #[arg(long)]
    minutes: Option<f64>,
    /// Windows per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 250)]
    val_every: usize,
    /// Exponential moving average of the weights with this decay (off when not given).
    #[arg(long)]
    ema: Option<f64>,
    /// Ablation: predict the next state, not its change.
    #[arg(long)]
    no_delta: bool,
    /// Ablation: no contact outputs or losses.
    #[arg(long)]
    no_contacts: bool,
    /// Ablation: no body-model joint and consistency losses.
    #[arg(long)]
    no_body_loss: bool,
    /// Ablation: a standard normal prior instead of the learned conditional prior.
    #[arg(long)]
    standard_prior: bool,
    /// MVAE: all four ablations together.
    #[arg(long)]
    mvae: bool,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObsKind {
    /// The 22 SMPL-22 joints per frame.
    Joints3d,
    /// The body model's 23 keypoints (17 COCO + 6 foot) per frame.
    Keypoints3d,
    /// The 43 marker-like surface points of `motionkit_humor::fit::markers` per frame.
    Markers3d,
    /// 2D keypoints: an OpenPose JSON directory (BODY_25 or COCO-18), with --camera.
    Joints2d,
    /// Point clouds of the body: one PLY per frame (metres, a roughly Z-up world).
    Points3d,
    /// RGB-D: point clouds (--obs) and 2D keypoints (--keypoints) seen by --camera.
    #[value(name = "points3d-joints2d", alias = "points3d+joints2d")]
    Points3dJoints2d,
}

#[derive(Args, Debug)]
pub struct EvalFitArgs {
    /// Dataset directory (its test clips are used).
    #[arg(long, default_value = DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Windows to fit at most.
    #[arg(long, default_value_t = 8)]
    clips: usize,
    /// Frames per window (the reference's AMASS fits use 60).
    #[arg(long, default_value_t = 60)]
    window: usize,
    /// Joint noise standard deviation (m).
    #[arg(long, default_value_t = 0.04)]
    noise: f64,
    /// HuMoR checkpoint.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// MVAE checkpoint (with init_gmm and pose_gmm; `humor fit-gmm` adds them).
    #[arg(long, default_value = DEFAULT_MVAE, value_parser = crate::ui::asset_path)]
    mvae: PathBuf,
    /// Directory of the HuMoR ablation checkpoints of Table 2.3 (no-delta, no-contacts,
    /// no-body-loss, standard-prior; those missing are left out, with a note).
    #[arg(long, default_value = DEFAULT_ABLATIONS, value_parser = crate::ui::asset_path)]
    ablations: PathBuf,
    /// Which tables: 2.2 (3D inputs), 2.3 and 2.4 (RGB and RGB-D), or all.
    #[arg(long, value_enum, default_value_t = TablesArg::All)]
    tables: TablesArg,
    /// Fit only shard I of N (0-based) of each table's windows: those at positions k with
    /// k % N == I. `motionkit merge` sums the N shards into the tables.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
    /// Windows of Tables 2.3 and 2.4 at most.
    #[arg(long, default_value_t = 4)]
    rgb_clips: usize,
    /// Frames per window of Tables 2.3 and 2.4 (the thesis: 90).
    #[arg(long, default_value_t = 90)]
    rgb_window: usize,
    /// L-BFGS outer iterations of stages 1, 2, 3.
    #[arg(long, default_value = "30,70,70")]
    iterations: String,
    /// Inner L-BFGS iterations per outer one.
    #[arg(long, default_value_t = 4)]
    inner: usize,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum TablesArg {
    /// Table 2.2.
    #[value(name = "3d")]
    ThreeD,
    /// Tables 2.3 and 2.4.
    Rgb,
    All,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotionPriorArg {
    Transitions,
    Rollout,
}

#[derive(Args, Debug)]
pub struct FitArgs {
    /// Observations: a file of 3D points (.npz with `points` [T, P, 3] and optional
    /// `confidence`/`visible` [T, P]; .json {"points": [[[x, y, z] | null, ...], ...]}; .csv
    /// frame,point,x,y,z[,confidence]); an OpenPose JSON directory (joints2d); a directory of
    /// one .ply point cloud per frame in name order (points3d, points3d-joints2d).
    #[arg(long)]
    obs: PathBuf,
    /// OpenPose JSON directory of the 2D keypoints of --kind points3d-joints2d (RGB-D).
    #[arg(long)]
    keypoints: Option<PathBuf>,
    /// Points kept per point-cloud frame (a seeded uniform subsample).
    #[arg(long, default_value_t = 512)]
    max_points: usize,
    /// What the observed points are.
    #[arg(long, value_enum)]
    kind: ObsKind,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Camera TOML for 2D keypoints (intrinsics and one extrinsic or one per frame, mapping
    /// a roughly Z-up world with its floor near z = 0 into the camera; the floor is then
    /// estimated).
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Checkpoint of the prior (with init_gmm and pose_gmm).
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Fit only the first N frames (0 = all).
    #[arg(long, default_value_t = 0)]
    frames: usize,
    /// L-BFGS outer iterations of stages 1, 2, 3 (the reference: 30,80,70 for joints).
    #[arg(long, default_value = "30,70,70")]
    iterations: String,
    /// Inner L-BFGS iterations per outer one (the reference: 20).
    #[arg(long, default_value_t = 4)]
    inner: usize,
    /// Stop after stage 2 (the VPoser-t baseline: per-frame poses under the pose GMM).
    #[arg(long)]
    vposer_t: bool,
    /// Use Adam with this learning rate instead of L-BFGS (one step per inner iteration).
    #[arg(long)]
    adam_lr: Option<f64>,
    /// Stage 3: score every transition in one batch (fast), or roll the latents out step by
    /// step as the reference does.
    #[arg(long, value_enum, default_value_t = MotionPriorArg::Transitions)]
    motion_prior: MotionPriorArg,
    /// No GIF.
    #[arg(long)]
    no_gif: bool,
    /// Also write the posed mesh vertices of every frame into fit.npz (`vertices`).
    #[arg(long)]
    vertices: bool,
    /// 2D and point-cloud inputs: keep the floor of the camera's world (z = 0) instead of
    /// estimating it in stage 3 (better when that floor is already accurate; see
    /// reports/humor/README.md).
    #[arg(long)]
    keep_floor: bool,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Retarget the DeepMimic clips of the pybullet wheel (pybullet_data/data/motions, as
    /// tools/bodydata/setup_bodydata.sh copies them to OUT/deepmimic) onto the body model.
    Deepmimic(DeepMimicArgs),
    /// Retarget BVH files (CMU as converted by cgspeed, Mixamo, most DCC exports) onto the
    /// body model and add them to a dataset (created if absent).
    Bvh(BvhArgs),
    /// Retarget AMASS-style NPZ files (poses, trans, mocap_framerate; SMPL, SMPL-H or SMPL-X
    /// layout, the first 22 joints read) onto the body model and add them to a dataset.
    Amass(AmassArgs),
}

/// Options shared by the file importers.
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Output dataset directory (an existing dataset there is added to).
    #[arg(long)]
    out: PathBuf,
    /// Split of the imported clips: by a hash of the file name (10 % test, 10 % val), or all
    /// into one.
    #[arg(long, value_enum, default_value_t = SplitArg::ByName)]
    split: SplitArg,
    /// Do not add mirrored copies.
    #[arg(long)]
    no_mirror: bool,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitArg {
    ByName,
    Train,
    Val,
    Test,
}

impl SplitArg {
    fn choice(self) -> data::SplitChoice {
        match self {
            SplitArg::ByName => data::SplitChoice::ByName,
            SplitArg::Train => data::SplitChoice::Fixed(Split::Train),
            SplitArg::Val => data::SplitChoice::Fixed(Split::Val),
            SplitArg::Test => data::SplitChoice::Fixed(Split::Test),
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpArg {
    Y,
    Z,
}

impl UpArg {
    fn axis(self) -> UpAxis {
        match self {
            UpArg::Y => UpAxis::Y,
            UpArg::Z => UpAxis::Z,
        }
    }
}

#[derive(Args, Debug)]
pub struct BvhArgs {
    /// BVH files (one clip each, named after the file).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    import: ImportArgs,
    /// The files' up axis.
    #[arg(long, value_enum, default_value_t = UpArg::Y)]
    up: UpArg,
    /// TOML joint map for names the matcher does not know: lines `LeftUpLeg = "l_thigh"`
    /// (cmu_mb bone = BVH joint).
    #[arg(long)]
    joint_map: Option<PathBuf>,
    /// Metres per BVH unit (e.g. 0.01 for centimetres). Given, the body's shape is fitted to
    /// the file's limb lengths; otherwise the mean body is used and the root is scaled by the
    /// ratio of leg lengths.
    #[arg(long)]
    metres_per_unit: Option<f64>,
}

#[derive(Args, Debug)]
pub struct AmassArgs {
    /// AMASS-style NPZ files (one clip each, named after the file).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    import: ImportArgs,
    /// The world's up axis (AMASS: z).
    #[arg(long, value_enum, default_value_t = UpArg::Z)]
    up: UpArg,
    /// Multiplies `trans` (1 keeps SMPL's metres).
    #[arg(long, default_value_t = 1.0)]
    root_scale: f64,
}

#[derive(Args, Debug)]
pub struct DeepMimicArgs {
    /// Directory of humanoid3d_*.txt (and walker/*.txt).
    #[arg(long = "from")]
    from: PathBuf,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Repeat looping clips to at least this many seconds (0 = never).
    #[arg(long, default_value_t = 4.0)]
    loop_seconds: f64,
    /// Do not add mirrored copies.
    #[arg(long)]
    no_mirror: bool,
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    body: PathBuf,
    /// Start a new dataset in --out, dropping the index already there (without it the clips
    /// are added to an existing dataset).
    #[arg(long)]
    force: bool,
}

pub fn run(cmd: HumorCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        HumorCmd::Data(DataCmd::Deepmimic(a)) => run_deepmimic(a, ctx),
        HumorCmd::Data(DataCmd::Bvh(a)) => run_bvh(a, ctx),
        HumorCmd::Data(DataCmd::Amass(a)) => run_amass(a, ctx),
        HumorCmd::Train(a) => run_train(a, ctx),
        HumorCmd::Sample(a) => run_sample(a, ctx),
        HumorCmd::FitGmm(a) => fit_gmm(&a.data, &a.ckpt, ctx),
        HumorCmd::EvalPrior(a) => eval_prior(a, ctx),
        HumorCmd::Bench(a) => bench(a, ctx),
        HumorCmd::Fit(a) => run_fit(a, ctx),
        HumorCmd::EvalFit(a) => eval_fit(a, ctx),
        HumorCmd::Synth(a) => synth(a, ctx),
    }
}

fn run_deepmimic(a: DeepMimicArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let index_path = a.out.join("dataset.json");
    if index_path.exists() && a.force {
        std::fs::remove_file(&index_path)
            .map_err(|e| anyhow::anyhow!("{}: could not remove: {e}", index_path.display()))?;
    }
    let body = BodyModel::load(&a.body)?;
    let opts = DeepMimicImport { loop_seconds: a.loop_seconds, mirror: !a.no_mirror };
    let index = data::import_deepmimic(&a.from, &a.out, &opts, &body, &ctx.device)?;
    print_dataset(&a.out, &index);
    Ok(())
}

fn run_bvh(a: BvhArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let body = BodyModel::load(&a.import.body)?;
    let opts = BvhImport {
        up: a.up.axis(),
        joint_map: match &a.joint_map {
            Some(p) => read_joint_map(p)?,
            None => Default::default(),
        },
        metres_per_unit: a.metres_per_unit,
    };
    let index = data::import_bvh_files(
        &a.files,
        &a.import.out,
        &opts,
        a.import.split.choice(),
        !a.import.no_mirror,
        &body,
        &ctx.device,
    )?;
    print_dataset(&a.import.out, &index);
    Ok(())
}

fn run_amass(a: AmassArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let body = BodyModel::load(&a.import.body)?;
    let opts = AmassImport { world_up: a.up.axis(), root_scale: a.root_scale };
    let index = data::import_amass_files(
        &a.files,
        &a.import.out,
        &opts,
        a.import.split.choice(),
        !a.import.no_mirror,
        &body,
        &ctx.device,
    )?;
    print_dataset(&a.import.out, &index);
    Ok(())
}

fn print_dataset(out: &std::path::Path, index: &data::DatasetIndex) {
    for split in [Split::Train, Split::Val, Split::Test] {
        let names: Vec<&str> = index
            .clips
            .iter()
            .filter(|c| c.split == split && !c.mirrored)
            .map(|c| c.name.as_str())
            .collect();
        println!(
            "{split:?}: {:.1} s in {} clips ({})",
            index.seconds(Some(split)),
            index.clips.iter().filter(|c| c.split == split).count(),
            names.join(", ")
        );
    }
    println!(
        "wrote {} ({:.1} s of motion at {} fps)",
        out.display(),
        index.seconds(None),
        index.fps
    );
}

fn run_train(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let mut cfg = HumorConfig::preset(a.config);
    cfg.ablations = if a.mvae {
        Ablations::MVAE
    } else {
        Ablations {
            no_delta: a.no_delta,
            no_contacts: a.no_contacts,
            no_body_loss: a.no_body_loss,
            standard_prior: a.standard_prior,
        }
    };
    if let Some(d) = a.ema {
        anyhow::ensure!((0.0..1.0).contains(&d), "--ema: expected a decay in [0, 1), got {d}");
    }
    let opts = RunOptions {
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        lr_schedule: a.lr_schedule.schedule(a.steps)?,
        clip_norm: Some(5.0),
        seed: ctx.seed,
        val_every: a.val_every,
        ckpt_every: a.val_every,
        ema: a.ema.map(|decay| EmaOptions { decay, start: 500, every: 1 }),
        max_seconds: a.minutes.map(|m| m * 60.0).unwrap_or(0.0),
    };
    let r = motionkit_humor::train::train(
        &a.data,
        &a.body,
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
            "; val loss {:.4} (recon {:.4}, kl {:.3}, body {:.4}, contact accuracy {:.3})",
            v("val_loss"),
            v("val_recon"),
            v("val_kl"),
            v("val_body"),
            v("val_contact_acc")
        )
    });
    println!(
        "trained {} steps ({:.1} windows/s) into {}{}",
        r.state.step,
        r.items_per_second,
        a.out.display(),
        last.unwrap_or_default()
    );
    if r.state.step >= r.state.options.steps {
        fit_gmm(&a.data, &a.out, ctx)?;
    }
    Ok(())
}

fn fit_gmm(data_dir: &std::path::Path, ckpt: &std::path::Path, ctx: &Ctx) -> anyhow::Result<()> {
    let index = data::DatasetIndex::read(data_dir)?;
    let clips = index.load(data_dir, Split::Train)?;
    let gmm = motionkit_humor::init_gmm::fit(
        &clips,
        &motionkit_humor::init_gmm::reference_config(ctx.seed),
        &ctx.device,
    )?;
    motionkit_humor::init_gmm::save(&gmm, ckpt)?;
    println!(
        "initial-state GMM: {} components over {} train frames, {} EM iterations, mean log-likelihood {:.2}; wrote {}",
        gmm.components.len(),
        clips.iter().map(|c| c.frames()).sum::<usize>(),
        gmm.history.len(),
        gmm.history.last().copied().unwrap_or(f64::NAN),
        ckpt.join(motionkit_humor::init_gmm::FILE).display()
    );
    let pose = motionkit_humor::fit::pose_prior::fit(&clips, ctx.seed)?;
    motionkit_humor::fit::pose_prior::save(&pose, ckpt)?;
    println!(
        "pose GMM (stage 2 of fitting): {} components over the 63 body axis-angles, {} EM iterations; wrote {}",
        pose.components.len(),
        pose.history.len(),
        ckpt.join(motionkit_humor::fit::pose_prior::FILE).display()
    );
    Ok(())
}

/// `--iterations a,b,c`.
fn stage_iterations(text: &str) -> anyhow::Result<[usize; 3]> {
    let bad = || anyhow::anyhow!("--iterations: expected three whole numbers like 30,70,70");
    let v: Vec<usize> = text
        .split(',')
        .map(|v| v.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    v.try_into().map_err(|_| bad())
}

fn synth(a: SynthArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_data::npz::{Npy, write_npz};
    use motionkit_humor::fit::{self, eval};
    let clip = data::Clip::read(&data::clip_path(&a.data, &a.clip))?;
    anyhow::ensure!(
        a.frame + a.frames <= clip.frames() && a.frames >= 2,
        "--frame {} --frames {}: clip {} has {} frames",
        a.frame,
        a.frames,
        a.clip,
        clip.frames()
    );
    let body = BodyModel::load(&a.body)?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", a.out.display()))?;
    let range = a.frame..a.frame + a.frames;
    let motion = fit::motion_of_frames(&clip, range.clone(), &body);
    let mut rng =
        motionkit_core::rng::Rng::for_item(ctx.seed, &format!("synth:{}:{}", a.clip, a.frame));
    let write_points = |points: &[Vec<[f64; 3]>], conf: &[Vec<f64>]| -> anyhow::Result<()> {
        let (t, p) = (points.len(), points[0].len());
        let z = motionkit_data::npz::Npz::from([
            (
                "points".to_string(),
                Npy::f64(vec![t, p, 3], points.iter().flatten().flatten().copied().collect()),
            ),
            (
                "confidence".to_string(),
                Npy::f64(vec![t, p], conf.iter().flatten().copied().collect()),
            ),
        ]);
        write_npz(&a.out.join("obs.npz"), &z)?;
        Ok(())
    };
    match a.kind {
        ObsKind::Joints3d | ObsKind::Keypoints3d => {
            let truth = if a.kind == ObsKind::Joints3d {
                clip.joints[range].to_vec()
            } else {
                fit::keypoints_of_motion(&motion, &body, &ctx.device)
            };
            let sigma = a.noise.unwrap_or(0.04);
            let noisy: Vec<Vec<[f64; 3]>> = truth
                .iter()
                .map(|f| {
                    f.iter().map(|p| std::array::from_fn(|k| p[k] + sigma * rng.normal())).collect()
                })
                .collect();
            write_points(&noisy, &vec![vec![1.0; noisy[0].len()]; noisy.len()])?;
        }
        ObsKind::Markers3d => {
            let cfg = eval::FitEvalConfig::new(
                a.frames,
                1,
                fit::FitConfig::for_layout(fit::PointLayout::Markers43),
            );
            let obs = eval::occluded_markers(&fit::markers_of(&motion, &body, &ctx.device), &cfg);
            write_points(&obs.points, &obs.confidence)?;
        }
        ObsKind::Joints2d | ObsKind::Points3d | ObsKind::Points3dJoints2d => {
            use motionkit_humor::fit::{clouds, synth};
            let mut cfg = synth::SynthConfig::default();
            if let Some(sigma) = a.noise {
                cfg.pixel_noise = sigma;
            }
            let truth = &clip.joints[range];
            let keypoints = fit::keypoints_of_motion(&motion, &body, &ctx.device);
            let id = format!("{}:{}", a.clip, a.frame);
            let syn =
                synth::synthesize(&motion, &keypoints, truth, a.moving, &cfg, (ctx.seed, &id));
            if a.kind != ObsKind::Points3d {
                write_openpose(&a.out, &a.clip, &syn)?;
            }
            if a.kind != ObsKind::Joints2d {
                let sensor = clouds::DepthSensor::KINECT_LIKE;
                let c = synth::depth_clouds(
                    &motion,
                    &body,
                    &syn,
                    &sensor,
                    &cfg,
                    (ctx.seed, &id),
                    &ctx.device,
                )?;
                let dir = a.out.join("clouds");
                std::fs::create_dir_all(&dir)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
                for (f, points) in c.frames.iter().enumerate() {
                    let v: Vec<f32> = points.iter().flatten().map(|x| *x as f32).collect();
                    motionkit_data::mesh::write_ply(
                        &dir.join(format!("frame_{f:05}.ply")),
                        &v,
                        None,
                        &[],
                    )?;
                }
            }
            let truth_floor = syn.rough_floor;
            println!(
                "the floor the camera's world is given is off by tilt ({:.2}, {:.2}) deg and {:.1} cm (the fit estimates it)",
                truth_floor.tilt[0].to_degrees(),
                truth_floor.tilt[1].to_degrees(),
                100.0 * truth_floor.height
            );
        }
    }
    println!(
        "wrote {} ({} frames of {} from frame {})",
        a.out.display(),
        a.frames,
        a.clip,
        a.frame
    );
    Ok(())
}

/// `openpose/` (BODY_25 JSON per frame) and `camera.toml` of synthetic 2D observations.
fn write_openpose(
    out: &std::path::Path,
    clip: &str,
    syn: &motionkit_humor::fit::synth::Synthetic,
) -> anyhow::Result<()> {
    use motionkit_humor::fit::camera::{camera_toml, to_body25};
    std::fs::write(out.join("camera.toml"), camera_toml(&syn.camera))
        .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", out.display()))?;
    let dir = out.join("openpose");
    std::fs::create_dir_all(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    for (f, (uv, conf)) in syn.keypoints.points.iter().zip(&syn.keypoints.confidence).enumerate() {
        let json = serde_json::json!({"version": 1.3, "people": [{"pose_keypoints_2d": to_body25(uv, conf)}]});
        std::fs::write(dir.join(format!("{clip}_{f:012}_keypoints.json")), json.to_string())
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    }
    Ok(())
}

fn eval_fit(a: EvalFitArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.tables != TablesArg::ThreeD {
        eval_fit_rgb(&a, ctx)?;
    }
    if a.tables == TablesArg::Rgb {
        return Ok(());
    }
    use motionkit_humor::fit::eval::{FitEvalConfig, FitMethod, tally_windows, truth_accel};
    use motionkit_humor::fit::{FitConfig, PointLayout, Priors};
    anyhow::ensure!(a.inner > 0, "--inner: expected at least 1");
    anyhow::ensure!(a.window >= 2, "--window: expected at least 2 frames");
    let index = data::DatasetIndex::read(&a.data)?;
    let clips = index.load(&a.data, Split::Test)?;
    let body = BodyModel::load(&a.body)?;
    let ad = ctx.device.clone().autodiff();
    let humor = Priors::load(&a.ckpt, &ad)?;
    let mvae = Priors::load(&a.mvae, &ad)?;
    let mut fit = FitConfig::for_layout(PointLayout::Joints22);
    fit.iterations = stage_iterations(&a.iterations)?;
    fit.lbfgs.max_iters = a.inner;
    let cfg = FitEvalConfig {
        noise: a.noise,
        seed: ctx.seed,
        ..FitEvalConfig::new(a.window, a.clips, fit)
    };
    let methods =
        [(FitMethod::VposerT, &humor), (FitMethod::Mvae, &mvae), (FitMethod::Humor, &humor)];
    let mut bar = ctx.progress();
    let (mut tally, wins) =
        tally_windows(&clips, &methods, &body, &cfg, a.shard, &ctx.device, &mut bar)?;
    anyhow::ensure!(!wins.is_empty(), "{}: no test clip has {} frames", a.data.display(), a.window);
    let seconds: f64 = index.seconds(Some(Split::Test));
    let notes = format!(
        "Data: {} windows of {} frames ({:.1} s each) from the test clips of `{}` ({}; {:.1} s of test motion, DeepMimic clips retargeted onto the anny body, never seen in training). Occluded markers: the 43 markers of the true motion, those below 0.9 m unobserved (no noise). Noisy joints: Gaussian noise of {} cm on the 22 joints, seeded per window (seed {}). The thesis fitted 3 s windows of AMASS's test sets with SMPL; its numbers are beside ours, not comparable one to one. Ground-truth acceleration of these windows: {:.2} m/s^2.\n\nMethods: VPoser-t = stages 1-2 with motionkit's pose GMM (VPoser is not open); MVAE and HuMoR = stage 3 with models/mvae-small and models/humor-small (0.69M parameters, trained on 136 s; the thesis's HuMoR has about 9.7M, trained on about 40 h), scoring all transitions in one batch (`--motion-prior transitions`). L-BFGS iterations {:?} x {} inner (timings: `motionkit humor bench`).\n",
        wins.len(),
        a.window,
        a.window as f64 / 30.0,
        a.data.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        wins.iter().map(|w| format!("{}@{}", w.clip, w.start)).collect::<Vec<_>>().join(", "),
        seconds,
        100.0 * a.noise,
        ctx.seed,
        truth_accel(&clips, &wins, a.window),
        cfg.fit.iterations,
        cfg.fit.lbfgs.max_iters,
    );
    tally.notes = notes;
    std::fs::create_dir_all(&a.out)?;
    tally.write(&a.out)?;
    if a.shard.is_whole() {
        print!("{}", motionkit_humor::fit::eval::markdown(&tally.rows()?, &tally.notes));
    } else {
        println!(
            "shard {}: {} of {} windows in {:.0} s; wrote {} (merge the shards with `motionkit merge` for Table 2.2)",
            a.shard,
            tally.windows.len(),
            tally.windows_total,
            tally.seconds,
            a.out.join("tallies22.json").display()
        );
    }
    Ok(())
}

/// Tables 2.3 and 2.4.
fn eval_fit_rgb(a: &EvalFitArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::fit::eval::FitMethod;
    use motionkit_humor::fit::eval_rgb::{RgbEvalConfig, tally_windows};
    use motionkit_humor::fit::{Priors, clouds::DepthSensor, config_2d, config_clouds, synth};
    anyhow::ensure!(a.rgb_window >= 2, "--rgb-window: expected at least 2 frames");
    let index = data::DatasetIndex::read(&a.data)?;
    let clips = index.load(&a.data, Split::Test)?;
    let body = BodyModel::load(&a.body)?;
    let ad = ctx.device.clone().autodiff();
    let humor = Priors::load(&a.ckpt, &ad)?;
    let mvae = Priors::load(&a.mvae, &ad)?;
    let mut ablations = Vec::new();
    let mut missing = Vec::new();
    for (method, name) in [
        (FitMethod::NoDelta, "no-delta"),
        (FitMethod::NoContacts, "no-contacts"),
        (FitMethod::NoBodyLoss, "no-body-loss"),
        (FitMethod::StandardPrior, "standard-prior"),
    ] {
        let dir = a.ablations.join(name);
        if dir.join("model.safetensors").exists() {
            ablations.push((method, Priors::load(&dir, &ad)?));
        } else {
            eprintln!("warning: {}: no checkpoint; its row is left out", dir.display());
            missing.push(name);
        }
    }
    let mut methods = vec![(FitMethod::VposerT, &humor), (FitMethod::Mvae, &mvae)];
    methods.extend(ablations.iter().map(|(m, p)| (*m, p)));
    methods.push((FitMethod::Humor, &humor));
    let iterations = stage_iterations(&a.iterations)?;
    let tune = |mut c: motionkit_humor::fit::FitConfig| {
        c.iterations = iterations;
        c.lbfgs.max_iters = a.inner;
        c
    };
    let cfg = RgbEvalConfig {
        window: a.rgb_window,
        windows: a.rgb_clips,
        seed: ctx.seed,
        synth: synth::SynthConfig::default(),
        sensor: DepthSensor::KINECT_LIKE,
        fit_rgb: tune(config_2d()),
        fit_rgbd: tune(config_clouds()),
        rgbd: true,
    };
    let mut bar = ctx.progress();
    let (mut tally, wins) =
        tally_windows(&clips, &methods, &body, &cfg, a.shard, &ctx.device, &mut bar)?;
    anyhow::ensure!(
        !wins.is_empty(),
        "{}: no test clip has {} frames",
        a.data.display(),
        a.rgb_window
    );
    let s = &cfg.synth;
    let data = format!(
        "Data: {} windows of {} frames ({:.1} s each) from the test clips of `{}` ({}), never seen in training; there is no i3DB or PROX here, so the observations are synthesized (seed {}): the body model's 23 keypoints projected through a 1280x720 camera (fx = fy = 1000) {:.1}-{:.1} m away and {:.1}-{:.1} m high, static in even windows and orbiting {} degrees while tracking the person in odd ones; confidences uniform in [{}, 1], pixel noise {} px / confidence, detections under {} dropped; an occluder hides everything below {} m for {:.0} % of each window's frames (one run: the Occ column is the SMPL-22 joints it hides); the camera's world is given with its floor off by N(0, {} deg) of tilt on each axis and N(0, {} cm) of height, and every fit with a motion prior estimates the floor (Floor columns: error of the estimate; VPoser-t keeps the given one). Penetration is measured against the true floor.",
        wins.len(),
        a.rgb_window,
        a.rgb_window as f64 / 30.0,
        a.data.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        wins.iter().map(|w| format!("{}@{}", w.clip, w.start)).collect::<Vec<_>>().join(", "),
        ctx.seed,
        s.distance[0],
        s.distance[1],
        s.camera_height[0],
        s.camera_height[1],
        s.orbit_deg,
        s.min_confidence,
        s.pixel_noise,
        s.drop_below,
        s.occluder_height,
        100.0 * s.occluded_fraction,
        s.floor_tilt_deg,
        100.0 * s.floor_height,
    );
    let models = format!(
        "Methods: VPoser-t = stages 1-2 with motionkit's pose GMM; MVAE, the ablations and HuMoR = stage 3 with models/mvae-small, models/humor-ablations/* and models/humor-small (0.69M parameters each, trained on 136 s of DeepMimic motion with the same recipe; the thesis's models have about 9.7M parameters trained on about 40 h of AMASS), scoring all transitions in one batch. Weights: the reference's `fit_rgb` (2D) and `fit_proxd` (RGB-D); L-BFGS iterations {:?} x {} inner.{}",
        iterations,
        a.inner,
        if missing.is_empty() {
            String::new()
        } else {
            format!(" Left out (no checkpoint): {}.", missing.join(", "))
        }
    );
    let n23 = format!(
        "{data}\n\n{models} The thesis fitted i3DB's real videos with OpenPose detections; its numbers are beside ours, not comparable one to one.\n"
    );
    let n24 = format!(
        "{data} RGB-D adds the depth cloud of the skinned mesh rendered from the same camera by a software z-buffer at 320x180 (depth noise 4 mm at 1 m growing with depth squared, capped at 2 cm; 512 points per frame; the occluder hides the same points).\n\n{models} The thesis evaluated PROX's real RGB-D videos (no ground-truth motion; plausibility only); its numbers are beside ours.\n"
    );
    tally.notes = (n23, n24);
    std::fs::create_dir_all(&a.out)?;
    tally.write(&a.out)?;
    if a.shard.is_whole() {
        let (t23, t24) = tally.tables()?;
        print!("{}", motionkit_humor::fit::eval_rgb::markdown23(&t23, &tally.notes.0));
        print!("{}", motionkit_humor::fit::eval_rgb::markdown24(&t24, &tally.notes.1));
    } else {
        println!(
            "shard {}: {} of {} RGB windows in {:.0} s; wrote {}",
            a.shard,
            tally.windows.len(),
            tally.windows_total,
            tally.seconds,
            a.out.join("tallies23.json").display()
        );
    }
    Ok(())
}

fn run_fit(a: FitArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::fit::{self, FitConfig, FitSummary, Observations, PointLayout, Priors};
    let [i1, i2, i3] = stage_iterations(&a.iterations)?;
    anyhow::ensure!(a.inner > 0, "--inner: expected at least 1");
    let want = match a.kind {
        ObsKind::Joints3d => PointLayout::Joints22,
        ObsKind::Keypoints3d => PointLayout::Keypoints23,
        ObsKind::Markers3d => PointLayout::Markers43,
        ObsKind::Joints2d => return run_fit_2d(a, [i1, i2, i3], ctx),
        ObsKind::Points3d | ObsKind::Points3dJoints2d => {
            return run_fit_clouds(a, [i1, i2, i3], ctx);
        }
    };
    let mut obs = Observations::read(&a.obs)?;
    anyhow::ensure!(
        obs.layout == want,
        "{}: {} points per frame, but --kind {:?} expects {}",
        a.obs.display(),
        obs.layout.count(),
        a.kind,
        want.count()
    );
    if a.frames > 0 {
        obs = obs.truncated(a.frames);
    }
    if obs.masked > 0 {
        eprintln!(
            "warning: {}: {} missing or NaN points are fitted with confidence 0",
            a.obs.display(),
            obs.masked
        );
    }
    let body = BodyModel::load(&a.body)?;
    let priors = Priors::load(&a.ckpt, &ctx.device.clone().autodiff())?;
    let cfg = fit_config(FitConfig::for_layout(obs.layout), &a, [i1, i2, i3])?;
    let started = std::time::Instant::now();
    let mut bar = ctx.progress();
    let result = fit::fit(&obs, &priors, &body, &cfg, &ctx.device, &mut bar)?;
    let summary = FitSummary::new(
        a.obs.display().to_string(),
        input_kind(a.kind),
        obs.masked,
        cfg,
        &result,
        started.elapsed().as_secs_f64(),
    );
    let observed = obs.observed_points();
    fit::write_fit(
        &a.out,
        &result,
        &summary,
        Some(&observed),
        &body,
        fit_outputs(&a),
        &ctx.device,
    )?;
    report_fit(&summary, "mm", 1000.0, &a.out)
}

fn fit_outputs(a: &FitArgs) -> motionkit_humor::fit::FitOutputs {
    motionkit_humor::fit::FitOutputs { gif: !a.no_gif, vertices: a.vertices }
}

fn input_kind(kind: ObsKind) -> motionkit_humor::fit::InputKind {
    use motionkit_humor::fit::InputKind;
    match kind {
        ObsKind::Joints3d => InputKind::Joints3d,
        ObsKind::Keypoints3d => InputKind::Keypoints3d,
        ObsKind::Markers3d => InputKind::Markers3d,
        ObsKind::Joints2d => InputKind::Joints2d,
        ObsKind::Points3d => InputKind::Points3d,
        ObsKind::Points3dJoints2d => InputKind::Points3dJoints2d,
    }
}

/// 2D keypoints (OpenPose JSON) and their camera, checked against each other.
fn read_keypoints_and_camera(
    dir: &std::path::Path,
    camera: Option<&PathBuf>,
    frames: usize,
    kind: ObsKind,
) -> anyhow::Result<(motionkit_humor::fit::camera::Keypoints2d, motionkit_humor::fit::camera::Camera)>
{
    use motionkit_humor::fit::camera::{Camera, read_openpose};
    let camera_path = camera.ok_or_else(|| {
        anyhow::anyhow!("--kind {kind:?} needs --camera FILE (intrinsics and extrinsics, TOML)")
    })?;
    let camera = Camera::read(camera_path)?;
    let mut keypoints = read_openpose(dir, data::clip::FPS)?;
    if frames > 0 {
        keypoints.points.truncate(frames);
        keypoints.confidence.truncate(frames);
    }
    camera.check_frames(keypoints.frames(), &camera_path.display().to_string())?;
    if keypoints.empty_frames > 0 {
        eprintln!(
            "warning: {}: {} frames without a detected person are fitted from the prior alone",
            dir.display(),
            keypoints.empty_frames
        );
    }
    Ok((keypoints, camera))
}

fn run_fit_clouds(a: FitArgs, iterations: [usize; 3], ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::fit::{self, FitSummary, Priors, clouds::PointClouds};
    anyhow::ensure!(a.max_points > 0, "--max-points: expected at least 1");
    let mut clouds = PointClouds::read_dir(&a.obs, data::clip::FPS, a.max_points, ctx.seed)?;
    if a.frames > 0 {
        clouds = clouds.truncated(a.frames);
    }
    let with_2d = match (a.kind, &a.keypoints) {
        (ObsKind::Points3dJoints2d, Some(dir)) => {
            Some(read_keypoints_and_camera(dir, a.camera.as_ref(), a.frames, a.kind)?)
        }
        (ObsKind::Points3dJoints2d, None) => {
            anyhow::bail!("--kind points3d-joints2d needs --keypoints DIR (OpenPose JSON)")
        }
        _ => None,
    };
    if let Some((kp, _)) = &with_2d {
        anyhow::ensure!(
            kp.frames() == clouds.frames(),
            "{}: {} frames of keypoints for {} point clouds in {}",
            a.keypoints.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
            kp.frames(),
            clouds.frames(),
            a.obs.display()
        );
    }
    let body = BodyModel::load(&a.body)?;
    let priors = Priors::load(&a.ckpt, &ctx.device.clone().autodiff())?;
    let cfg = fit_config(fit::config_clouds(), &a, iterations)?;
    let started = std::time::Instant::now();
    let mut bar = ctx.progress();
    let pair = with_2d.as_ref().map(|(k, c)| (k, c));
    let result = fit::fit_clouds(&clouds, pair, &priors, &body, &cfg, &ctx.device, &mut bar)?;
    let summary = FitSummary::new(
        a.obs.display().to_string(),
        input_kind(a.kind),
        0,
        cfg,
        &result,
        started.elapsed().as_secs_f64(),
    );
    fit::write_fit(
        &a.out,
        &result,
        &summary,
        Some(&clouds.frames),
        &body,
        fit_outputs(&a),
        &ctx.device,
    )?;
    if let (Some((keypoints, camera)), false) = (&with_2d, a.no_gif) {
        let fitted = fit::world_keypoints(&result, &body, &ctx.device);
        fit::camera::write_image_plane_gif(
            &a.out.join("image_plane.gif"),
            keypoints,
            camera,
            &fitted,
        )?;
    }
    report_fit(&summary, "mm", 1000.0, &a.out)
}

fn report_fit(
    summary: &motionkit_humor::fit::FitSummary,
    unit: &str,
    scale: f64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    for s in &summary.stages {
        println!(
            "{}: energy {:.4} after {} evaluations in {:.1} s ({})",
            s.stage, s.energy, s.evaluations, s.seconds, s.termination
        );
    }
    println!(
        "fitted {} frames in {:.1} s: {:.1} {unit} RMS from the observed points; wrote {}",
        summary.frames,
        summary.seconds,
        scale * summary.data_rms,
        out.display()
    );
    anyhow::ensure!(
        !summary.diverged,
        "the fit diverged (see {}/fit.json); the written motion is the last finite one",
        out.display()
    );
    Ok(())
}

/// The fit settings `a` asks for, on top of the input type's defaults.
fn fit_config(
    mut cfg: motionkit_humor::fit::FitConfig,
    a: &FitArgs,
    iterations: [usize; 3],
) -> anyhow::Result<motionkit_humor::fit::FitConfig> {
    use motionkit_humor::fit::{MotionPriorMode, Optimizer};
    cfg.iterations = iterations;
    cfg.lbfgs.max_iters = a.inner;
    cfg.skip_motion_prior = a.vposer_t;
    if a.keep_floor {
        cfg.estimate_floor = false;
    }
    if let Some(lr) = a.adam_lr {
        anyhow::ensure!(lr > 0.0 && lr.is_finite(), "--adam-lr: expected a positive number");
        cfg.optimizer = Optimizer::Adam { lr };
    }
    cfg.motion_prior = match a.motion_prior {
        MotionPriorArg::Transitions => MotionPriorMode::Transitions,
        MotionPriorArg::Rollout => MotionPriorMode::Rollout,
    };
    Ok(cfg)
}

fn run_fit_2d(a: FitArgs, iterations: [usize; 3], ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::fit::{self, FitSummary, Priors};
    let (keypoints, camera) =
        read_keypoints_and_camera(&a.obs, a.camera.as_ref(), a.frames, a.kind)?;
    let body = BodyModel::load(&a.body)?;
    let priors = Priors::load(&a.ckpt, &ctx.device.clone().autodiff())?;
    let cfg = fit_config(fit::config_2d(), &a, iterations)?;
    let started = std::time::Instant::now();
    let mut bar = ctx.progress();
    let result = fit::fit_2d(&keypoints, &camera, &priors, &body, &cfg, &ctx.device, &mut bar)?;
    let summary = FitSummary::new(
        a.obs.display().to_string(),
        input_kind(a.kind),
        keypoints.confidence.iter().flatten().filter(|c| **c == 0.0).count(),
        cfg,
        &result,
        started.elapsed().as_secs_f64(),
    );
    fit::write_fit(&a.out, &result, &summary, None, &body, fit_outputs(&a), &ctx.device)?;
    if !a.no_gif {
        let fitted = fit::world_keypoints(&result, &body, &ctx.device);
        fit::camera::write_image_plane_gif(
            &a.out.join("image_plane.gif"),
            &keypoints,
            &camera,
            &fitted,
        )?;
    }
    report_fit(&summary, "px", 1.0, &a.out)
}

fn run_sample(a: SampleArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_core::backend::{tensor_f64, to_vec_f64};
    use motionkit_humor::data::{Clip, clip_path};
    use motionkit_humor::sample::{Feedback, rollout, to_motion};
    anyhow::ensure!(a.samples > 0, "--samples: expected at least 1");
    anyhow::ensure!(
        a.seconds > 0.0 && a.seconds.is_finite(),
        "--seconds: expected a positive number, got {}",
        a.seconds
    );
    let (humor, _) = motionkit_humor::train::load_model(&a.ckpt, &ctx.device)?;
    let body = BodyModel::load(&a.body)?;
    let tensors = motionkit_body::BodyTensors::new(&body, &ctx.device);
    let path = clip_path(&a.data, &a.clip);
    if !path.exists() {
        let names = data::DatasetIndex::read(&a.data)
            .map(|i| i.clips.iter().map(|c| c.name.clone()).collect::<Vec<_>>().join(", "))
            .unwrap_or_default();
        anyhow::bail!("--clip {}: no such clip in {} (clips: {names})", a.clip, a.data.display());
    }
    let clip = Clip::read(&path)?;
    anyhow::ensure!(
        a.frame < clip.frames(),
        "--frame {}: the clip has {} frames",
        a.frame,
        clip.frames()
    );
    let steps = (a.seconds * data::clip::FPS).round() as usize;
    let n = a.samples;
    let start =
        motionkit_humor::state::clip_states(&clip, a.frame, 1, &ctx.device).repeat_dim(0, n);
    let betas = tensor_f64(
        clip.betas.iter().cycle().take(n * clip.betas.len()).copied().collect(),
        [n, clip.betas.len()],
        &ctx.device,
    );
    let feedback = if a.qual { Feedback::BodyModel } else { Feedback::Decoded };
    let mut rng = motionkit_core::rng::Rng::for_item(ctx.seed, &format!("{}:{}", a.clip, a.frame));
    let mut bar = ctx.progress();
    use motionkit_core::progress::Progress;
    bar.start("sample", n as u64);
    let r = rollout(&humor, &tensors, start, betas, steps, feedback, &mut rng);
    for i in 0..n {
        let motion = to_motion(&r, i, &clip.betas, &body, data::clip::FPS);
        let contacts: Vec<[f64; 9]> = r
            .contacts
            .iter()
            .map(|c| {
                let v = to_vec_f64(c.clone().narrow(0, i, 1));
                std::array::from_fn(|k| v[k])
            })
            .collect();
        let mut with_start = vec![[0.0; 9]];
        with_start.extend(contacts.iter().copied());
        let stem = a.out.join(format!("sample_{i:02}"));
        let mut npz = motionkit_body::io::params_npz(&body, &motion)?;
        if !contacts.is_empty() {
            let flat: Vec<f64> = with_start.iter().flatten().copied().collect();
            npz.insert(
                "contact_probabilities".into(),
                motionkit_data::npz::Npy::f64(vec![with_start.len(), 9], flat),
            );
        }
        motionkit_data::npz::write_npz(&stem.with_extension("npz"), &npz)?;
        motionkit_body::io::to_bvh(&body, &motion)?.write(&stem.with_extension("bvh"))?;
        if !a.no_gif {
            let c = (!contacts.is_empty()).then_some(with_start.as_slice());
            motionkit_humor::render::write_gif(
                &stem.with_extension("gif"),
                &body,
                &tensors,
                &motion,
                motionkit_humor::render::Overlay { contacts: c, points: None, path: None },
                &ctx.device,
            )?;
        }
        bar.inc(1);
    }
    bar.finish();
    println!(
        "wrote {n} samples of {:.1} s from {} frame {} into {}",
        a.seconds,
        a.clip,
        a.frame,
        a.out.display()
    );
    Ok(())
}

fn eval_prior(a: EvalPriorArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::eval::{EvalConfig, Method, PriorTally, markdown, tally_clip};
    anyhow::ensure!(a.samples >= 2, "--samples: expected at least 2 (APD needs pairs)");
    let index = data::DatasetIndex::read(&a.data)?;
    let clips = index.load(&a.data, Split::Test)?;
    anyhow::ensure!(!clips.is_empty(), "{}: the test split has no clips", a.data.display());
    let body = BodyModel::load(&a.body)?;
    let tensors = motionkit_body::BodyTensors::new(&body, &ctx.device);
    let cfg = EvalConfig {
        samples: a.samples,
        stride: a.stride.max(1),
        seed: ctx.seed,
        ..Default::default()
    };
    let mut jobs: Vec<(Method, PathBuf)> = Vec::new();
    if a.mvae.as_os_str() != "none" {
        jobs.push((Method::Mvae, a.mvae.clone()));
    }
    jobs.push((Method::Humor, a.ckpt.clone()));
    jobs.push((Method::HumorQual, a.ckpt.clone()));
    let mut bar = ctx.progress();
    use motionkit_core::progress::Progress;
    bar.start("eval", jobs.len() as u64);
    let mut methods = Vec::new();
    let mut notes = Vec::new();
    for (method, ckpt) in &jobs {
        let (model, cfg_model) = motionkit_humor::train::load_model(ckpt, &ctx.device)?;
        // the last training record names the step the checkpoint was written at
        let steps = std::fs::read_to_string(ckpt.join("loss.csv")).ok().and_then(|t| {
            t.lines().last().and_then(|l| l.split(',').next()).and_then(|s| s.parse::<u64>().ok())
        });
        notes.push(format!(
            "{}: {} ({:?} preset, latent {}, {} steps)",
            method.label(),
            ckpt.file_name()
                .map_or_else(|| ckpt.display().to_string(), |n| n.to_string_lossy().into_owned()),
            cfg_model.preset,
            cfg_model.latent,
            steps.map_or("?".to_string(), |s| s.to_string())
        ));
        let mine = a.shard.select(clips.iter().enumerate());
        let t = mine
            .into_iter()
            .map(|(k, c)| (k, tally_clip(&model, *method, &tensors, c, &cfg, &ctx.device)))
            .collect();
        methods.push((*method, t));
        bar.inc(1);
    }
    bar.finish();
    let note = format!(
        "Data: the {} test clips of {} ({:.1} s at 30 fps: {}; DeepMimic motions retargeted onto the anny body, never seen in training). The thesis used 2 s windows of AMASS (about 40 h; its test sets Transitions and HumanEva) and SMPL; its numbers are beside ours, not comparable one to one. {} samples per start, prediction windows every {} frames, seed {}.\n\nModels: {}.",
        clips.len(),
        a.data
            .file_name()
            .map_or_else(|| a.data.display().to_string(), |n| n.to_string_lossy().into_owned()),
        index.seconds(Some(Split::Test)),
        clips.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", "),
        cfg.samples,
        cfg.stride,
        cfg.seed,
        notes.join("; ")
    );
    let tally = PriorTally {
        note,
        clips_total: clips.len(),
        shard: (!a.shard.is_whole()).then_some(a.shard),
        methods,
    };
    tally.write(&a.out)?;
    if a.shard.is_whole() {
        print!("{}", markdown(&tally.rows()?, &tally.note));
    } else {
        println!(
            "shard {}: {} of {} clips; wrote {} (merge the shards with `motionkit merge` for Table 2.1)",
            a.shard,
            a.shard.select(0..clips.len()).len(),
            clips.len(),
            a.out.join("tallies21.json").display()
        );
    }
    Ok(())
}

fn bench(a: BenchArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_humor::bench::{rollout_ms, train_step_ms};
    let index = data::DatasetIndex::read(&a.data)?;
    let clips = index.load(&a.data, Split::Train)?;
    let body = BodyModel::load(&a.body)?;
    let cfg = HumorConfig::preset(a.config);
    let threads = motionkit_core::backend::threads();
    let ms = train_step_ms(&cfg, &body, &clips, 32, a.reps, &ctx.device)?;
    println!("bench humor_train_b32_w10_fwd_bwd      median_ms={ms:>9.3}  ({threads} threads)");
    for batch in [1, 50] {
        let ms = rollout_ms(&cfg, &body, &clips[0], batch, 90, a.reps, &ctx.device)?;
        println!("bench humor_rollout_90_b{batch:<2}             median_ms={ms:>9.3}");
    }
    if a.no_fit {
        return Ok(());
    }
    // fitting 90 frames of noisy joints of a held-out clip with the shipped prior
    use motionkit_humor::fit::{FitConfig, MotionPriorMode, PointLayout, Priors};
    let test = index.load(&a.data, Split::Test)?;
    let clip = test.iter().find(|c| c.frames() >= 90).ok_or_else(|| {
        anyhow::anyhow!("{}: no test clip has 90 frames to fit", a.data.display())
    })?;
    let priors = Priors::load(&crate::ui::shipped(DEFAULT_CKPT), &ctx.device.clone().autodiff())?;
    for mode in [MotionPriorMode::Transitions, MotionPriorMode::Rollout] {
        let mut fit = FitConfig::for_layout(PointLayout::Joints22);
        fit.motion_prior = mode;
        let t = motionkit_humor::bench::fit_timing(&priors, &body, clip, 90, &fit, &ctx.device)?;
        let name = format!("humor_fit_joints3d_90_{mode:?}").to_lowercase();
        println!(
            "bench {name:<36} seconds={:>7.1}  stages={:?}  joint_error_cm={:.2} (observations {:.2}, clip {})",
            t.seconds,
            t.stage_seconds.iter().map(|s| (s * 10.0).round() / 10.0).collect::<Vec<_>>(),
            t.error_cm,
            t.observed_error_cm,
            clip.name
        );
    }
    for (name, rgbd) in [("humor_fit_joints2d_90", false), ("humor_fit_rgbd_90", true)] {
        let t =
            motionkit_humor::bench::rgb_fit_timing(&priors, &body, clip, 90, rgbd, &ctx.device)?;
        println!(
            "bench {name:<36} seconds={:>7.1}  stages={:?}  joint_error_cm={:.2} (global, synthetic camera, clip {})",
            t.seconds,
            t.stage_seconds.iter().map(|s| (s * 10.0).round() / 10.0).collect::<Vec<_>>(),
            t.error_cm,
            clip.name
        );
    }
    Ok(())
}

/// The demo's fit: 1 s of noisy joints of a held-out clip; returns the mean joint error (cm).
pub fn demo_fit(out: &std::path::Path, ctx: &Ctx) -> anyhow::Result<f64> {
    use motionkit_humor::fit::eval::{FitEvalConfig, Window, noisy_joints};
    use motionkit_humor::fit::{self, FitConfig, FitSummary, PointLayout, Priors};
    let data = crate::ui::shipped(DEFAULT_DATA);
    let clip = data::Clip::read(&data::clip_path(&data, "turn_right1"))?;
    let body = BodyModel::load(&model::default_dir())?;
    let priors = Priors::load(&crate::ui::shipped(DEFAULT_CKPT), &ctx.device.clone().autodiff())
        .map_err(|e| anyhow::anyhow!("{e} (the shipped prior lives in models/humor-small)"))?;
    let mut cfg = FitConfig::for_layout(PointLayout::Joints22);
    cfg.iterations = [10, 30, 20];
    let eval = FitEvalConfig { seed: ctx.seed, ..FitEvalConfig::new(30, 1, cfg.clone()) };
    let obs = noisy_joints(&clip, &Window { clip: clip.name.clone(), start: 0 }, &eval);
    let started = std::time::Instant::now();
    let r = fit::fit(&obs, &priors, &body, &cfg, &ctx.device, &mut ctx.progress())?;
    let summary = FitSummary::new(
        "turn_right1 frames 0-29 with 4 cm noise".into(),
        motionkit_humor::fit::InputKind::Joints3d,
        0,
        cfg,
        &r,
        started.elapsed().as_secs_f64(),
    );
    let outputs = fit::FitOutputs { gif: true, vertices: false };
    fit::write_fit(out, &r, &summary, Some(&obs.observed_points()), &body, outputs, &ctx.device)?;
    let d: Vec<f64> = r
        .joints
        .iter()
        .flatten()
        .zip(clip.joints.iter().flatten())
        .map(|(a, b)| motionkit_geometry::rot3::norm(motionkit_geometry::rot3::sub(*a, *b)))
        .collect();
    Ok(100.0 * d.iter().sum::<f64>() / d.len() as f64)
}

/// The demo's part: one 3 s sample of the shipped prior from the first frame of a held-out clip.
pub fn demo(out: &std::path::Path, ctx: &Ctx) -> anyhow::Result<()> {
    let a = SampleArgs {
        ckpt: crate::ui::shipped(DEFAULT_CKPT),
        data: crate::ui::shipped(DEFAULT_DATA),
        clip: "dance_b".to_string(),
        frame: 0,
        seconds: 3.0,
        samples: 1,
        qual: false,
        no_gif: false,
        out: out.to_path_buf(),
        body: model::default_dir(),
    };
    run_sample(a, ctx)
        .map_err(|e| anyhow::anyhow!("{e} (the shipped prior lives in models/humor-small)"))
}
