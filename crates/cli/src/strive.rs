//! `motionkit strive ...`: thin wrappers over motionkit-strive.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use motionkit_data::sumo::{self, SumoConfig};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum StriveCmd {
    /// Make traffic data.
    #[command(subcommand)]
    Data(DataCmd),
    /// Draw scenes of a dataset (map layers, past in grey, recorded future) as PNGs.
    Show(ShowArgs),
}

#[derive(Args, Debug)]
pub struct ShowArgs {
    /// Traffic dataset directory.
    #[arg(long, default_value = DEFAULT_DATA)]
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

/// The committed sample dataset (made by `motionkit strive data sumo`, see data/README.md).
pub const DEFAULT_DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/strive-sample");

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Simulate random car and truck trips with SUMO on road networks and cut 8 s scenes at 2 Hz
    /// (2 s past, 6 s future). Needs SUMO (`apt-get install sumo sumo-tools`).
    Sumo(SumoArgs),
}

#[derive(Args, Debug)]
pub struct SumoArgs {
    /// Road network: a .net.xml path, a network bundled with SUMO (acosta, pasubio,
    /// bologna-joined, rilsa, a10kw, cross, highway, square, grid6) or netgenerate:grid|spider|rand.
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
    /// Mean seconds between random trip departures (smaller = denser traffic).
    #[arg(long, default_value_t = 1.0)]
    trip_period: f64,
    /// Frames between scene window starts (2 Hz frames).
    #[arg(long, default_value_t = 8)]
    stride: usize,
}

pub fn run(cmd: StriveCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        StriveCmd::Data(DataCmd::Sumo(a)) => {
            let cfg = SumoConfig { duration: a.duration, trip_period: a.trip_period, stride: a.stride, ..Default::default() };
            let t = std::time::Instant::now();
            let info = sumo::generate(&a.net, a.routes.as_deref(), &a.out, &cfg, ctx.seed, |m| {
                if !ctx.quiet {
                    eprintln!("{m}")
                }
            })?;
            println!(
                "wrote {} (train {}, val {}, test {} scenes) in {:.1} s",
                a.out.display(),
                info.scenes["train"],
                info.scenes["val"],
                info.scenes["test"],
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        StriveCmd::Show(a) => {
            let ds = motionkit_data::traffic::TrafficDataset::open(&a.data)?;
            let scenes = ds.load_split(&a.split)?;
            std::fs::create_dir_all(&a.out)?;
            for s in scenes.iter().take(a.scenes) {
                let map = ds.map(&s.map)?;
                let fut: Vec<Vec<[f64; 4]>> = s.vehicles.iter().map(|v| v.states[s.past..].to_vec()).collect();
                let sets = [motionkit_strive::render::FutureSet { label: "recorded future", color: motionkit_viz::Rgb(60, 110, 220), futures: &fut, box_at: None }];
                let view = motionkit_strive::render::view_around(s, 45.0, 512);
                let c = motionkit_strive::render::scenario(&map.raster, s, &sets, None, &s.id, view);
                let p = a.out.join(format!("{}.png", s.id));
                c.save_png(&p)?;
                println!("{}", p.display());
            }
            Ok(())
        }
    }
}
