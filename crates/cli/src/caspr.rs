//! `motionkit caspr ...`: CaSPR's data (rendered partial point cloud sequences of objects).

use std::path::PathBuf;
use std::sync::Mutex;

use clap::{Args, Subcommand};
use motionkit_core::progress::Progress;
use motionkit_data::objects::render::{Direction, PointFrame};
use motionkit_data::objects::{AxisRule, DatasetConfig, MeshSource, SignedAxis, render_dataset};

use motionkit_caspr::baselines::atlas::{AtlasConfig, train_atlas};
use motionkit_caspr::baselines::pointflow::{PointFlowConfig, train_pointflow};
use motionkit_caspr::model::CasprConfig;
use motionkit_caspr::tpointnet::{TPointNetConfig, Variant};
use motionkit_caspr::train::{CasprTrainOptions, train_canonicalizer, train_caspr};
use motionkit_core::train::runner::RunOptions;

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum CasprCmd {
    /// Build CaSPR datasets: render partial point cloud sequences of objects.
    #[command(subcommand)]
    Data(DataCmd),
    /// Train a model on a rendered dataset (or continue one with --resume): the full CaSPR
    /// model (--model caspr), or TPointNet++ alone on T-NOCS regression (--model tpointnet,
    /// the reference's --pretrain-tnocs, for Table 3.1).
    Train(TrainArgs),
    /// Map every point of a sequence to T-NOCS with a trained TPointNet++: a directory of one
    /// point cloud per frame (.ply, .xyz/.txt, .npy; timestamps from --timestamps or
    /// timestamps.txt, else 0..5 s), or a rendered sequence (--sequence, scored against its
    /// labels). Writes tnocs.npz, frames/*.ply and canonical/*.ply (coloured by canonical
    /// coordinate), canonicalize.png and canonicalize.json.
    Canonicalize(CanonicalizeArgs),
    /// Reconstruct a sequence's canonical surface at any times and density with a trained
    /// CaSPR model: the observed frames (default), --frames K evenly over 0..1 (interpolation),
    /// or --times (past 1 extrapolates). A rendered --sequence can observe only some frames
    /// (--observe 0,5,9) and is scored (Chamfer and EMD x 1000) at its frames. Writes
    /// reconstruct/*.ply, reconstruct.png, reconstruct.gif and reconstruct.json.
    Reconstruct(ReconstructArgs),
    /// Densify a sequence in time and space: reconstruct --frames K (default 30) evenly over
    /// the observed span from any frames given (e.g. --observe 0,5,9 of a rendered sequence),
    /// at --points per frame. The same outputs as reconstruct.
    Interpolate(InterpolateArgs),
    /// The thesis tables on a rendered dataset's test split: table31 (canonicalization, one
    /// row per --canonicalizer), table32 (reconstruction, --caspr, --atlas, --pointflow),
    /// table33 (pose, with an ICP baseline), table35 (label propagation) and arrow_of_time,
    /// each as .md (thesis numbers beside ours) and .json.
    Eval(EvalArgs),
    /// Object pose per frame of a rendered sequence from predicted T-NOCS correspondences
    /// (RANSAC + Umeyama, threshold 0.015), scored against the true pose: pose.json.
    Pose(RenderedArgs),
    /// Propagate the part labels of a rendered sequence's first frame to its other frames
    /// through canonical space (nearest labelled point within 0.05, else unknown), scored
    /// against the true labels: propagate.json and propagate.png.
    Propagate(RenderedArgs),
    /// Time FPS + ball query on 4096 points, a TPointNet++ forward + backward, a CNF
    /// log-likelihood step with the exact trace and sampling 2048 points (median of --reps).
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[arg(long, default_value = "small")]
    preset: motionkit_core::preset::Preset,
    #[arg(long, default_value_t = 5)]
    frames: usize,
    #[arg(long, default_value_t = 1024)]
    points: usize,
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Also write the rows as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct RenderedArgs {
    /// Checkpoint directory (TPointNet++ or full CaSPR).
    #[arg(long, default_value = DEFAULT_CANONICALIZER, value_parser = crate::ui::asset_path)]
    model: PathBuf,
    /// A rendered sequence NPZ (from `caspr data render`).
    #[arg(long)]
    sequence: PathBuf,
    /// Points per frame.
    #[arg(long, default_value_t = 2048)]
    points: usize,
    #[arg(long)]
    out: PathBuf,
}

/// Where a sequence comes from: a user's frames or a rendered sequence.
#[derive(Args, Debug)]
pub struct SequenceSource {
    /// A directory of per-frame point clouds.
    #[arg(long, conflicts_with = "sequence")]
    input: Option<PathBuf>,
    /// Timestamps file (one per frame, seconds) for --input.
    #[arg(long, requires = "input")]
    timestamps: Option<PathBuf>,
    /// A rendered sequence NPZ (from `caspr data render`), scored against its labels.
    #[arg(long)]
    sequence: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ReconstructArgs {
    /// Checkpoint directory (from `caspr train --model caspr`).
    #[arg(long, default_value = DEFAULT_CASPR, value_parser = crate::ui::asset_path)]
    model: PathBuf,
    #[command(flatten)]
    source: SequenceSource,
    /// With --sequence: the frames the model observes (default all).
    #[arg(long, value_delimiter = ',', requires = "sequence")]
    observe: Vec<usize>,
    /// Points fed per observed frame.
    #[arg(long, default_value_t = 1024)]
    input_points: usize,
    /// Points sampled per reconstructed frame.
    #[arg(long, default_value_t = 2048)]
    points: usize,
    /// Reconstruct K frames evenly over canonical time 0..1.
    #[arg(long, conflicts_with = "times")]
    frames: Option<usize>,
    /// Canonical times to reconstruct (0..1 spans the sequence).
    #[arg(long, value_delimiter = ',')]
    times: Vec<f64>,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct InterpolateArgs {
    /// Checkpoint directory (from `caspr train --model caspr`).
    #[arg(long, default_value = DEFAULT_CASPR, value_parser = crate::ui::asset_path)]
    model: PathBuf,
    #[command(flatten)]
    source: SequenceSource,
    /// With --sequence: the frames the model observes (default all).
    #[arg(long, value_delimiter = ',', requires = "sequence")]
    observe: Vec<usize>,
    /// Points fed per observed frame.
    #[arg(long, default_value_t = 1024)]
    input_points: usize,
    /// Points sampled per interpolated frame.
    #[arg(long, default_value_t = 2048)]
    points: usize,
    /// Frames, evenly over canonical time 0..1.
    #[arg(long, default_value_t = 30)]
    frames: usize,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Rendered dataset (from `caspr data render`).
    #[arg(long, default_value = DEFAULT_CHAIRS, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Split to evaluate: test or val.
    #[arg(long, default_value = "test")]
    split: String,
    /// Canonicalizers for Table 3.1 (TPointNet++ or ablation checkpoints, repeatable); the
    /// first also gives Tables 3.3 and 3.5.
    #[arg(long = "canonicalizer", default_value = DEFAULT_CANONICALIZER, value_parser = crate::ui::asset_path)]
    canonicalizers: Vec<PathBuf>,
    /// CaSPR checkpoint for Table 3.2 and the arrow of time ("none" to skip).
    #[arg(long, default_value = DEFAULT_CASPR, value_parser = crate::ui::asset_path)]
    caspr: PathBuf,
    /// CaSPR-Atlas checkpoint (from `caspr train --model atlas`).
    #[arg(long)]
    atlas: Option<PathBuf>,
    /// PointFlow-style checkpoint (from `caspr train --model pointflow`).
    #[arg(long)]
    pointflow: Option<PathBuf>,
    /// Points per frame given and reconstructed.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    /// At most this many test sequences (evenly spread).
    #[arg(long)]
    sequences: Option<usize>,
    /// Measure only shard I of N (0-based) of the evaluated sequences: those at positions k
    /// with k % N == I. Shard 0 also does what needs the whole set (instance propagation,
    /// the pictures). `motionkit merge` makes the tables of the N shards.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
    #[arg(long)]
    out: PathBuf,
}

/// The committed chair dataset.
const DEFAULT_CHAIRS: &str = "data/caspr-chairs";

/// The shipped chairs CaSPR model.
const DEFAULT_CASPR: &str = "models/caspr-chairs";

#[derive(Args, Debug)]
pub struct CanonicalizeArgs {
    /// Checkpoint directory (from `caspr train --model tpointnet`).
    #[arg(long, default_value = DEFAULT_CANONICALIZER, value_parser = crate::ui::asset_path)]
    model: PathBuf,
    #[command(flatten)]
    source: SequenceSource,
    /// Points per frame.
    #[arg(long, default_value_t = 2048)]
    points: usize,
    #[arg(long)]
    out: PathBuf,
}

/// The shipped chairs canonicalizer.
const DEFAULT_CANONICALIZER: &str = "models/caspr-tpointnet-chairs";

/// Which model `caspr train` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelKind {
    /// TPointNet++ (or a Table 3.1 ablation with --variant) on T-NOCS regression alone.
    Tpointnet,
    /// The full model: TPointNet++, the latent ODE and the reconstruction CNF (L_r + L_c).
    Caspr,
    /// Table 3.2's CaSPR-Atlas: CaSPR with a 64-patch AtlasNet decoder, Chamfer + L_c.
    Atlas,
    /// Table 3.2's PointFlow-style baseline: a per-frame autoencoder of the true canonical
    /// points with a CNF decoder (codes interpolated linearly in time).
    Pointflow,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[arg(long, value_enum, default_value = "caspr")]
    model: ModelKind,
    /// The canonicalization network (Table 3.1's rows): tpointnet2, tpointnet2-no-time,
    /// pointnet2-no-time, pointnet2-time, pointnet.
    #[arg(long, default_value = "tpointnet2")]
    variant: String,
    /// Dataset directory (from `caspr data render`).
    #[arg(long, default_value = DEFAULT_CHAIRS, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// Output checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// Model size: small (CPU) or paper (the reference's).
    #[arg(long, default_value = "small")]
    preset: motionkit_core::preset::Preset,
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Sequences per batch (the reference: 5).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Frames drawn per sequence (the thesis: 5 of 10).
    #[arg(long, default_value_t = 5)]
    frames: usize,
    /// Points drawn per frame (the thesis: 1024).
    #[arg(long, default_value_t = 1024)]
    points: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    #[arg(long, default_value_t = 100)]
    val_every: usize,
    /// Stop after this many minutes (a checkpoint is written; continue with --resume).
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long)]
    resume: bool,
}

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Normalize each mesh to NOCS and render sequences seen from random smooth camera paths:
    /// per sequence an NPZ of points (camera frame), T-NOCS labels, parts, times and poses,
    /// split by object instance (train/, val/, test/, dataset.json).
    Render(RenderArgs),
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// A directory of meshes (.ply .obj .ac .acc .off) or debian:chairs, debian:airplanes,
    /// debian:cars (from the Debian packages sweethome3d-furniture, flightgear-data-ai,
    /// torcs-data).
    #[arg(long)]
    meshes: String,
    /// Where the Debian packages are installed (another root for unpacked .deb files).
    #[arg(long, default_value = "/")]
    debian_root: PathBuf,
    /// For a mesh directory: the file's up and forward axes (+x, -y, ...).
    #[arg(long, default_value = "+y")]
    up: String,
    #[arg(long, default_value = "+z")]
    forward: String,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Sequences per object.
    #[arg(long, default_value_t = 5)]
    sequences: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// Points stored per frame.
    #[arg(long, default_value_t = 4096)]
    points: usize,
    /// Use only the first N objects (by id).
    #[arg(long)]
    max_objects: Option<usize>,
    /// Store points in the fixed world frame instead of each frame's camera frame.
    #[arg(long)]
    world_frame: bool,
    /// Replace a dataset already in --out.
    #[arg(long)]
    overwrite: bool,
    /// Render only shard I of N (0-based): the objects at positions k with k % N == I.
    /// `motionkit merge` puts the N shard directories together into the one-run dataset.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
    /// A deforming set (Table 3.4, in the manner of Warping Cars) instead of depth renders:
    /// full point clouds of each mesh bent over time by a smooth random field, point i of
    /// every frame the same surface point.
    #[arg(long, conflicts_with = "world_frame")]
    deform: bool,
    /// Which way the camera turns around each object: either (at random), ccw or cw (seen
    /// from above; the thesis's arrow-of-time set turns counter-clockwise only).
    #[arg(long, default_value = "either", value_parser = ["either", "ccw", "cw"])]
    direction: String,
    /// With --deform: the peak displacement of each of the field's bumps (NOCS units).
    #[arg(long, default_value_t = 0.1, requires = "deform")]
    deform_amplitude: f64,
}

pub fn run(cmd: CasprCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        CasprCmd::Data(DataCmd::Render(a)) => run_render(a, ctx),
        CasprCmd::Train(a) => run_train(a, ctx),
        CasprCmd::Canonicalize(a) => run_canonicalize(a, ctx),
        CasprCmd::Reconstruct(a) => run_reconstruct(a, ctx),
        CasprCmd::Interpolate(a) => run_reconstruct(
            ReconstructArgs {
                model: a.model,
                source: a.source,
                observe: a.observe,
                input_points: a.input_points,
                points: a.points,
                frames: Some(a.frames),
                times: Vec::new(),
                out: a.out,
            },
            ctx,
        ),
        CasprCmd::Eval(a) => run_eval(a, ctx),
        CasprCmd::Pose(a) => run_pose(a, ctx),
        CasprCmd::Propagate(a) => run_propagate(a, ctx),
        CasprCmd::Bench(a) => run_bench(a, ctx),
    }
}

fn axis(flag: &str, text: &str) -> anyhow::Result<SignedAxis> {
    SignedAxis::parse(text).ok_or_else(|| {
        anyhow::anyhow!("{flag}: '{text}' is not an axis (expected +x, -x, +y, -y, +z or -z)")
    })
}

fn run_render(a: RenderArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let axes = AxisRule { up: axis("--up", &a.up)?, forward: axis("--forward", &a.forward)? };
    let mut source = MeshSource::parse(&a.meshes, axes)?;
    if let MeshSource::Debian { root, .. } = &mut source {
        *root = a.debian_root.clone();
    }
    let mut config = DatasetConfig {
        sequences_per_object: a.sequences,
        max_objects: a.max_objects,
        seed: ctx.seed,
        ..Default::default()
    };
    config.render.frames = a.frames;
    config.render.points_per_frame = a.points;
    if a.world_frame {
        config.render.frame = PointFrame::World;
    }
    config.render.direction = match a.direction.as_str() {
        "ccw" => Direction::Counterclockwise,
        "cw" => Direction::Clockwise,
        _ => Direction::Either,
    };
    if a.deform {
        config.deform = Some(motionkit_data::objects::deform::DeformConfig {
            amplitude: a.deform_amplitude,
            ..Default::default()
        });
    }
    let objects =
        source.list()?.len().min(a.max_objects.unwrap_or(usize::MAX)).div_ceil(a.shard.count);
    let bar = Mutex::new(ctx.progress());
    bar.lock().expect("progress").start("render", objects as u64);
    let index = render_dataset(&source, &a.meshes, &config, a.shard, &a.out, a.overwrite, &|_| {
        bar.lock().expect("progress").inc(1)
    })?;
    bar.lock().expect("progress").finish();
    let count = |s| index.objects.iter().filter(|o| o.split == s).count();
    use motionkit_data::objects::Split;
    println!(
        "{} objects ({} train, {} val, {} test), {} sequences each, in {}",
        index.objects.len(),
        count(Split::Train),
        count(Split::Val),
        count(Split::Test),
        config.sequences_per_object,
        a.out.display()
    );
    Ok(())
}

fn run_train(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let variant = Variant::parse(&a.variant).ok_or_else(|| {
        let names: Vec<&str> = Variant::ALL.iter().map(|v| v.name()).collect();
        anyhow::anyhow!("--variant: unknown '{}' (expected {})", a.variant, names.join(", "))
    })?;
    let options = CasprTrainOptions {
        run: RunOptions {
            steps: a.steps,
            batch: a.batch,
            lr: a.lr,
            lr_schedule: a.lr_schedule.schedule(a.steps)?,
            clip_norm: Some(10.0),
            seed: ctx.seed,
            val_every: a.val_every,
            ckpt_every: a.val_every,
            ema: None,
            max_seconds: a.minutes.map(|m| m * 60.0).unwrap_or(0.0),
        },
        frames: a.frames,
        points: a.points,
    };
    anyhow::ensure!(
        a.model == ModelKind::Tpointnet || variant == Variant::TPointNet2,
        "--variant: only --model tpointnet trains the Table 3.1 ablations"
    );
    let progress = &mut ctx.progress();
    let r = match a.model {
        ModelKind::Tpointnet => {
            let config = TPointNetConfig::preset(a.preset, variant);
            train_canonicalizer(&a.data, config, options, &a.out, a.resume, &ctx.device, progress)?
        }
        ModelKind::Caspr => {
            let config = CasprConfig::preset(a.preset);
            train_caspr(&a.data, config, options, &a.out, a.resume, &ctx.device, progress)?
        }
        ModelKind::Atlas => {
            let config = AtlasConfig::preset(a.preset);
            train_atlas(&a.data, config, options, &a.out, a.resume, &ctx.device, progress)?
        }
        ModelKind::Pointflow => {
            let config = PointFlowConfig::preset(a.preset);
            train_pointflow(&a.data, config, options, &a.out, a.resume, &ctx.device, progress)?
        }
    };
    let metrics = r
        .state
        .history
        .last()
        .map(|h| {
            let parts: Vec<String> =
                h.validation.iter().map(|m| format!("{} {:.4}", m.name, m.value)).collect();
            format!("; {}", parts.join(", "))
        })
        .unwrap_or_default();
    println!(
        "{} steps ({:.1} sequences/s){metrics}; checkpoint in {}",
        r.state.step,
        r.items_per_second,
        r.out.display()
    );
    Ok(())
}

fn run_canonicalize(a: CanonicalizeArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::canonicalize;
    let (model, _) = canonicalize::load(&a.model, &ctx.device)?;
    let summary = match (&a.source.input, &a.source.sequence) {
        (Some(dir), None) => {
            let seq = motionkit_data::objects::frames::read_sequence(
                dir,
                a.source.timestamps.as_deref(),
            )?;
            for (f, d) in seq.files.iter().zip(&seq.dropped).filter(|(_, d)| **d > 0) {
                eprintln!("note: {}: {d} non-finite points dropped", f.display());
            }
            let c = canonicalize::canonicalize(&model, &seq, a.points, ctx.seed)?;
            for &k in &c.resampled {
                eprintln!(
                    "note: {} has {} points, fewer than --points {}: drawn with replacement",
                    seq.files[k].display(),
                    seq.frames[k].len(),
                    a.points
                );
            }
            canonicalize::write_outputs(&a.out, &c, None)?
        }
        (None, Some(path)) => {
            let seq = motionkit_data::objects::ObjectSequence::read(path, 0)?;
            if seq.points_per_frame < a.points {
                eprintln!(
                    "note: the sequence stores {} points per frame; using all of them",
                    seq.points_per_frame
                );
            }
            let (c, errors, truth) = canonicalize::canonicalize_rendered(&model, &seq, a.points);
            canonicalize::write_outputs(&a.out, &c, Some((&errors, &truth)))?
        }
        _ => anyhow::bail!("give --input DIR (per-frame point clouds) or --sequence FILE.npz"),
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    match &summary.truth {
        Some(t) => {
            let time: Vec<f64> = t.time.iter().flatten().copied().collect();
            println!(
                "{} frames x {} points: mean spatial error {:.4}, time error {:.4}; outputs in {}",
                summary.frames,
                summary.points_per_frame,
                mean(&t.spatial),
                mean(&time),
                a.out.display()
            )
        }
        None => println!(
            "{} frames x {} points canonicalized into {}",
            summary.frames,
            summary.points_per_frame,
            a.out.display()
        ),
    }
    Ok(())
}

fn run_reconstruct(a: ReconstructArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::reconstruct;
    let (model, _) = reconstruct::load(&a.model, &ctx.device)?;
    // observed points [T][N], their model times (0..5) and canonical times, and the truth
    let (observed, model_times, frame_times, truth) = match (&a.source.input, &a.source.sequence) {
        (Some(dir), None) => {
            let seq = motionkit_data::objects::frames::read_sequence(
                dir,
                a.source.timestamps.as_deref(),
            )?;
            let c = motionkit_caspr::canonicalize::subsample(&seq, a.input_points, ctx.seed)?;
            let canonical: Vec<f64> = c.model_times.iter().map(|t| t / 5.0).collect();
            (c.points, c.model_times, canonical, None)
        }
        (None, Some(path)) => {
            let seq = motionkit_data::objects::ObjectSequence::read(path, 0)?;
            let observe: Vec<usize> =
                if a.observe.is_empty() { (0..seq.frames).collect() } else { a.observe.clone() };
            if let Some(&f) = observe.iter().find(|&&f| f >= seq.frames) {
                anyhow::bail!("--observe: frame {f} is past the sequence's {} frames", seq.frames);
            }
            let n = a.input_points.min(seq.points_per_frame);
            let points =
                observe.iter().map(|&f| (0..n).map(|i| seq.point(f, i)).collect()).collect();
            let model_times = observe.iter().map(|&f| seq.world_time[f]).collect();
            let m = a.points.min(seq.points_per_frame);
            let truth: Vec<Vec<[f32; 3]>> =
                (0..seq.frames).map(|f| (0..m).map(|i| seq.nocs_of(f, i)).collect()).collect();
            (
                points,
                model_times,
                seq.canonical_time.clone(),
                Some((truth, seq.canonical_time.clone())),
            )
        }
        _ => anyhow::bail!("give --input DIR (per-frame point clouds) or --sequence FILE.npz"),
    };
    let times: Vec<f64> = match (a.frames, a.times.is_empty()) {
        (Some(k), _) => (0..k).map(|i| i as f64 / (k.max(2) - 1) as f64).collect(),
        (None, false) => a.times.clone(),
        (None, true) => frame_times,
    };
    let rec =
        reconstruct::reconstruct(&model, &observed, &model_times, &times, a.points, ctx.seed)?;
    // score at the sequence's frames when the asked times are frame times
    let scored = truth.as_ref().map(|(truth, canonical)| {
        let matched: Vec<Option<usize>> =
            rec.times.iter().map(|t| canonical.iter().position(|c| (c - t).abs() < 1e-9)).collect();
        (matched, truth)
    });
    let mut errors = Vec::new();
    let mut truth_frames = Vec::new();
    if let Some((matched, truth)) = &scored
        && matched.iter().all(Option::is_some)
    {
        truth_frames = matched.iter().map(|m| truth[m.unwrap()].clone()).collect();
        errors = reconstruct::score(&rec, &truth_frames);
    }
    reconstruct::write_outputs(
        &a.out,
        &rec,
        (!truth_frames.is_empty()).then_some(&truth_frames[..]),
    )?;
    let json = serde_json::json!({ "times": rec.times, "points_per_frame": a.points, "observed_frames": observed.len(), "errors": errors });
    motionkit_base::fs::write_atomic(
        &a.out.join("reconstruct.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    if errors.is_empty() {
        println!(
            "{} frames x {} points reconstructed into {}",
            rec.times.len(),
            a.points,
            a.out.display()
        );
    } else {
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!(
            "{} frames x {} points: median Chamfer x1000 {:.3}, EMD x1000 {:.3}; outputs in {}",
            rec.times.len(),
            a.points,
            median(errors.iter().map(|e| e.chamfer_x1000).collect()),
            median(errors.iter().map(|e| e.emd_x1000).collect()),
            a.out.display()
        );
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

fn write_json(path: &std::path::Path, value: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    motionkit_base::fs::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())?;
    Ok(())
}

fn run_eval(a: EvalArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::report::{ReportPlan, write_report};
    let split = match a.split.as_str() {
        "test" => motionkit_data::objects::Split::Test,
        "val" => motionkit_data::objects::Split::Val,
        other => anyhow::bail!("--split: unknown '{other}' (expected test or val)"),
    };
    let mut reconstructors = Vec::new();
    if a.caspr.as_os_str() != "none" {
        reconstructors.push(("caspr".to_string(), a.caspr.clone()));
    }
    reconstructors.extend(a.atlas.iter().map(|d| ("atlas".to_string(), d.clone())));
    reconstructors.extend(a.pointflow.iter().map(|d| ("pointflow".to_string(), d.clone())));
    let plan = ReportPlan {
        config: motionkit_caspr::eval::EvalConfig {
            data: a.data.clone(),
            split,
            points: a.points,
            max_sequences: a.sequences,
            seed: ctx.seed,
        },
        out: a.out.clone(),
        canonicalizers: a.canonicalizers.clone(),
        reconstructors,
    };
    let quiet = ctx.quiet;
    let summary = write_report(&plan, a.shard, &ctx.device, &mut |m| {
        if !quiet {
            eprintln!("{m}");
        }
    })?;
    if !a.shard.is_whole() {
        println!(
            "shard {}: {} of {} sequences measured; wrote {} (merge the shards with `motionkit merge` for the tables)",
            a.shard,
            summary.measured,
            summary.sequences,
            a.out.join(motionkit_caspr::tally::TALLY_FILE).display()
        );
        return Ok(());
    }
    println!(
        "{} tables ({}) from {} sequences, {} frames, in {}",
        summary.tables.len(),
        summary.tables.join(", "),
        summary.sequences,
        summary.frames,
        a.out.display()
    );
    Ok(())
}

fn run_pose(a: RenderedArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::{canonicalize, pose};
    let (model, _) = canonicalize::load(&a.model, &ctx.device)?;
    let seq = motionkit_data::objects::ObjectSequence::read(&a.sequence, 0)?;
    let (errors, failed) = pose::pose_rendered(&model, &seq, a.points, ctx.seed);
    if failed > 0 {
        eprintln!("note: RANSAC found no pose in {failed} frames");
    }
    let summary = serde_json::json!({
        "sequence": a.sequence.display().to_string(),
        "frames": errors,
        "median_translation": median(errors.iter().map(|e| e.translation).collect()),
        "median_rotation_degrees": median(errors.iter().map(|e| e.rotation_degrees).collect()),
        "median_point": median(errors.iter().map(|e| e.point).collect()),
    });
    write_json(&a.out.join("pose.json"), &summary)?;
    println!(
        "{} of {} frames posed: median translation error {:.4}, rotation {:.2} deg, point {:.4}; pose.json in {}",
        errors.len(),
        seq.frames,
        summary["median_translation"].as_f64().unwrap_or(f64::NAN),
        summary["median_rotation_degrees"].as_f64().unwrap_or(f64::NAN),
        summary["median_point"].as_f64().unwrap_or(f64::NAN),
        a.out.display()
    );
    Ok(())
}

fn run_propagate(a: RenderedArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::propagate::{self, Label};
    use motionkit_caspr::render::{Frame, centre_of, render_points, tile};
    use motionkit_viz::canvas::{Rgb, palette};
    let (model, _) = motionkit_caspr::canonicalize::load(&a.model, &ctx.device)?;
    let seq = motionkit_data::objects::ObjectSequence::read(&a.sequence, 0)?;
    let propagate::Propagated { canonicalized: c, labels, truth, accuracy } =
        propagate::propagate_rendered(&model, &seq, a.points);
    let later = &accuracy[1..];
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let summary = serde_json::json!({
        "sequence": a.sequence.display().to_string(),
        "parts": seq.part_names,
        "frames": accuracy,
        "mean_accuracy_after_first": mean(later.iter().map(|f| f.accuracy).collect()),
        "mean_unknown_after_first": mean(later.iter().map(|f| f.unknown).collect()),
    });
    write_json(&a.out.join("propagate.json"), &summary)?;
    let centre = centre_of(&c.points.iter().flatten().copied().collect::<Vec<_>>(), Frame::Sensor);
    let color = |l: &Label| match l {
        Label::Part(p) => palette(*p as usize),
        Label::Unknown => Rgb(40, 40, 40),
    };
    let row = |lab: &dyn Fn(usize) -> Vec<Rgb>| {
        (0..seq.frames)
            .map(|f| render_points(&c.points[f], &lab(f), Frame::Sensor, 0.0, Some(centre), 150))
            .collect::<Vec<_>>()
    };
    let propagated = row(&|f| labels[f].iter().map(color).collect());
    let true_row = row(&|f| truth[f].iter().map(|&p| palette(p as usize)).collect());
    tile(&[
        ("labels propagated from the first frame (dark: unknown)".to_string(), propagated),
        ("true part labels".to_string(), true_row),
    ])
    .save_png(&a.out.join("propagate.png"))?;
    println!(
        "labels of frame 0 carried to {} frames: accuracy {:.3}, unknown {:.3}; propagate.json and propagate.png in {}",
        later.len(),
        summary["mean_accuracy_after_first"].as_f64().unwrap_or(f64::NAN),
        summary["mean_unknown_after_first"].as_f64().unwrap_or(f64::NAN),
        a.out.display()
    );
    Ok(())
}

fn run_bench(a: BenchArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let rows =
        motionkit_caspr::bench::run(a.preset, a.frames, a.points, a.reps.max(1), &ctx.device)?;
    println!(
        "caspr bench ({} threads, backend {})",
        motionkit_core::backend::threads(),
        ctx.kind.name()
    );
    for r in &rows {
        println!("{:>10.1} ms  {}", r.median_ms, r.name);
    }
    if let Some(path) = &a.json {
        write_json(path, &serde_json::to_value(&rows)?)?;
    }
    Ok(())
}

/// What the demo measured.
pub struct DemoNumbers {
    pub spatial_error: f64,
    pub time_error: f64,
    pub chamfer_x1000: f64,
}

/// The held-out chair of `data/caspr-chairs`, canonicalized with the shipped CaSPR model's
/// TPointNet++ and reconstructed at its 10 frames (scored) and at 30 times in between.
pub fn demo(out: &std::path::Path, ctx: &Ctx) -> anyhow::Result<DemoNumbers> {
    use motionkit_caspr::{canonicalize, reconstruct};
    let sequence = crate::ui::shipped(DEMO_SEQUENCE);
    let (model, _) = reconstruct::load(&crate::ui::shipped(DEFAULT_CASPR), &ctx.device)?;
    let seq = motionkit_data::objects::ObjectSequence::read(&sequence, 0)?;
    let (c, errors, truth) = canonicalize::canonicalize_rendered(&model.tpointnet, &seq, 1024);
    canonicalize::write_outputs(&out.join("canonicalize"), &c, Some((&errors, &truth)))?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let time: Vec<f64> = errors.time.iter().flatten().copied().collect();
    let observed = reconstruct::reconstruct(
        &model,
        &c.points,
        &c.model_times,
        &seq.canonical_time,
        1024,
        ctx.seed,
    )?;
    let scores = reconstruct::score(&observed, &truth);
    reconstruct::write_outputs(&out.join("observed"), &observed, Some(&truth))?;
    let times: Vec<f64> = (0..30).map(|i| i as f64 / 29.0).collect();
    let interpolated =
        reconstruct::reconstruct(&model, &c.points, &c.model_times, &times, 512, ctx.seed)?;
    reconstruct::write_outputs(&out.join("interpolated"), &interpolated, None)?;
    Ok(DemoNumbers {
        spatial_error: mean(&errors.spatial),
        time_error: mean(&time),
        chamfer_x1000: median(scores.iter().map(|s| s.chamfer_x1000).collect()),
    })
}

/// The demo's held-out sequence.
const DEMO_SEQUENCE: &str = "data/caspr-chairs/test/BlendSwap-CC-0-designChair/seq_000.npz";
