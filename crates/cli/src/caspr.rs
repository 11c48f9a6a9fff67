//! `motionkit caspr ...`: CaSPR's data (rendered partial point cloud sequences of objects).

use std::path::PathBuf;
use std::sync::Mutex;

use clap::{Args, Subcommand};
use motionkit_core::progress::Progress;
use motionkit_data::objects::render::PointFrame;
use motionkit_data::objects::{AxisRule, DatasetConfig, MeshSource, SignedAxis, render_dataset};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum CasprCmd {
    /// Build CaSPR datasets: render partial point cloud sequences of objects.
    #[command(subcommand)]
    Data(DataCmd),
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
