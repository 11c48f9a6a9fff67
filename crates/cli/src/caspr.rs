//! `motionkit caspr ...`: CaSPR's data (rendered partial point cloud sequences of objects).

use std::path::PathBuf;
use std::sync::Mutex;

use clap::{Args, Subcommand};
use motionkit_core::progress::Progress;
use motionkit_data::objects::render::PointFrame;
use motionkit_data::objects::{AxisRule, DatasetConfig, MeshSource, SignedAxis, render_dataset};

use motionkit_caspr::tpointnet::{TPointNetConfig, Variant};
use motionkit_caspr::train::{CanonTrainOptions, train_canonicalizer};
use motionkit_core::train::runner::RunOptions;

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum CasprCmd {
    /// Build CaSPR datasets: render partial point cloud sequences of objects.
    #[command(subcommand)]
    Data(DataCmd),
    /// Train a model on a rendered dataset (or continue one with --resume). `--model
    /// tpointnet` trains TPointNet++ alone on T-NOCS regression (L1), as the reference's
    /// --pretrain-tnocs and Table 3.1.
    Train(TrainArgs),
    /// Map every point of a sequence to T-NOCS with a trained TPointNet++: a directory of one
    /// point cloud per frame (.ply, .xyz/.txt, .npy; timestamps from --timestamps or
    /// timestamps.txt, else 0..5 s), or a rendered sequence (--sequence, scored against its
    /// labels). Writes tnocs.npz, frames/*.ply and canonical/*.ply (coloured by canonical
    /// coordinate), canonicalize.png and canonicalize.json.
    Canonicalize(CanonicalizeArgs),
}

#[derive(Args, Debug)]
pub struct CanonicalizeArgs {
    /// Checkpoint directory (from `caspr train --model tpointnet`).
    #[arg(long, default_value = DEFAULT_CANONICALIZER)]
    model: PathBuf,
    /// A directory of per-frame point clouds.
    #[arg(long, conflicts_with = "sequence")]
    input: Option<PathBuf>,
    /// Timestamps file (one per frame, seconds) for --input.
    #[arg(long, requires = "input")]
    timestamps: Option<PathBuf>,
    /// A rendered sequence NPZ (from `caspr data render`), scored against its NOCS labels.
    #[arg(long)]
    sequence: Option<PathBuf>,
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
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[arg(long, value_enum, default_value = "tpointnet")]
    model: ModelKind,
    /// The canonicalization network (Table 3.1's rows): tpointnet2, tpointnet2-no-time,
    /// pointnet2-no-time, pointnet2-time, pointnet.
    #[arg(long, default_value = "tpointnet2")]
    variant: String,
    /// Dataset directory (from `caspr data render`).
    #[arg(long, default_value = "data/caspr-chairs")]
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
}

pub fn run(cmd: CasprCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        CasprCmd::Data(DataCmd::Render(a)) => run_render(a, ctx),
        CasprCmd::Train(a) => run_train(a, ctx),
        CasprCmd::Canonicalize(a) => run_canonicalize(a, ctx),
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
    let objects = source.list()?.len().min(a.max_objects.unwrap_or(usize::MAX));
    let bar = Mutex::new(ctx.progress());
    bar.lock().expect("progress").start("render", objects as u64);
    let index = render_dataset(&source, &a.meshes, &config, &a.out, a.overwrite, &|_| {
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
    let ModelKind::Tpointnet = a.model;
    let config = TPointNetConfig::preset(a.preset, variant);
    let options = CanonTrainOptions {
        run: RunOptions {
            steps: a.steps,
            batch: a.batch,
            lr: a.lr,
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
    let r = train_canonicalizer(
        &a.data,
        config,
        options,
        &a.out,
        a.resume,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    let last = r.state.history.last();
    let v = |name: &str| last.and_then(|h| h.get(name)).unwrap_or(f64::NAN);
    println!(
        "{} steps ({:.1} sequences/s); val T-NOCS L1 {:.4}, spatial error {:.4}, time error {:.4}; checkpoint in {}",
        r.state.step,
        r.items_per_second,
        v("val_loss"),
        v("val_spatial_err"),
        v("val_time_err"),
        r.out.display()
    );
    Ok(())
}

fn run_canonicalize(a: CanonicalizeArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use motionkit_caspr::canonicalize;
    let (model, _) = canonicalize::load(&a.model, &ctx.device)?;
    let summary = match (&a.input, &a.sequence) {
        (Some(dir), None) => {
            let seq = motionkit_data::objects::frames::read_sequence(dir, a.timestamps.as_deref())?;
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
