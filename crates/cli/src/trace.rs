//! `motionkit trace ...`: argument parsing and printing for the TRACE crate.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use motionkit_data::orca::{self, OrcaConfig};
use motionkit_trace::TraceConfig;
use motionkit_trace::train::{self, TrainOpts};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum TraceCmd {
    /// Make or import pedestrian datasets.
    #[command(subcommand)]
    Data(DataCmd),
    /// Train a TRACE model (or continue one with --resume).
    Train(TrainArgs),
}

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
    },
    /// Convert an ETH/UCY text file (`frame id x y` per line) into a scene JSON.
    Ethucy {
        /// Input text file.
        file: PathBuf,
        /// Frame numbers per second of the file (ETH/UCY annotations: 25, with a frame step of 10).
        #[arg(long)]
        fps: f64,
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
    /// Model size: small (CPU, minutes) or paper (reference sizes).
    #[arg(long, default_value = "small")]
    config: String,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the checkpoint in --out.
    #[arg(long)]
    resume: bool,
    /// Optimizer steps (default: 20000 small, 100000 paper).
    #[arg(long)]
    steps: Option<usize>,
    /// Batch size (default: 64 small, 400 paper).
    #[arg(long)]
    batch: Option<usize>,
    /// Stop (with a checkpoint) after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Load at most this many scenes per dataset split.
    #[arg(long)]
    limit_scenes: Option<usize>,
}

pub fn run(cmd: TraceCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        TraceCmd::Data(DataCmd::Orca { out, scenes, maps: _, interact }) => {
            if out.join("dataset.toml").exists() {
                anyhow::bail!("{}: already holds a dataset (dataset.toml); choose another --out", out.display());
            }
            let cfg = if interact { OrcaConfig::interact() } else { OrcaConfig::maps() };
            let t = std::time::Instant::now();
            let [a, b, c] = orca::generate(&cfg, scenes, ctx.seed, &out, &mut ctx.progress())?;
            println!(
                "wrote {scenes} ORCA-{} scenes to {} (train {a}, val {b}, test {c}) in {:.1} s",
                if interact { "Interact" } else { "Maps" },
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        TraceCmd::Data(DataCmd::Ethucy { file, fps, out, radius }) => {
            let s = motionkit_data::ethucy::read(&file, fps, 10.0, radius, 2.0)?;
            std::fs::create_dir_all(&out)?;
            let p = s.save(&out)?;
            println!("wrote {} ({} tracks, {} frames at 10 Hz)", p.display(), s.agents.len(), s.frames);
            Ok(())
        }
        TraceCmd::Train(a) => {
            let cfg = TraceConfig::preset(&a.config)
                .ok_or_else(|| anyhow::anyhow!("--config: unknown preset '{}', expected small or paper", a.config))?;
            let mut opts = TrainOpts::for_preset(&a.config);
            opts.seed = ctx.seed;
            if let Some(s) = a.steps {
                opts.steps = s;
            }
            if let Some(b) = a.batch {
                opts.batch = b;
            }
            opts.max_seconds = a.minutes.map(|m| m * 60.0).unwrap_or(0.0);
            opts.limit_scenes = a.limit_scenes;
            let r = train::train(&a.data, cfg, opts, &a.out, a.resume, &ctx.device, &mut ctx.progress())?;
            let last = r.state.history.last();
            println!(
                "trained to step {} in {:.1} min ({:.0} samples/s this run, {} non-finite batches skipped); last train loss {}, val loss {}; checkpoint in {}",
                r.state.step,
                r.state.seconds / 60.0,
                r.samples_per_s,
                r.state.skipped,
                last.map(|l| format!("{:.4}", l.1)).unwrap_or_else(|| "-".into()),
                last.and_then(|l| l.2).map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into()),
                r.out.display()
            );
            Ok(())
        }
    }
}
