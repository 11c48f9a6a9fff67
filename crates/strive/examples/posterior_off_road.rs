//! Where the decoded posterior means leave the road (reports/strive/fidelity/step-map).
//!
//! ```sh
//! cargo run --release -p motionkit-strive --example posterior_off_road -- CKPT OUT [DATA]
//! ```
//!
//! On the first 200 test scenes of DATA (default `data/strive-sample`), over the agents whose
//! recorded future stays on the road: how many decoded posterior means leave it, split by
//! turning (recorded heading change > 20 degrees) and straight agents, the step at which each
//! first does, its errors along and across the recorded heading there, and the quantiles of
//! the lateral error over every step. Writes `OUT/off*.png`: the first 8 straight agents that
//! leave, recorded future beside the decoded one, boxes at the step they leave.

use std::path::{Path, PathBuf};

use motionkit_core::backend::cpu;
use motionkit_data::traffic::{ENV_DRIVABLE, TrafficDataset, env_collision, state_box};
use motionkit_geometry::wrap_angle;
use motionkit_strive::attack::setup::Setup;
use motionkit_strive::batch::Batch;
use motionkit_strive::evaluate::TURNING_RAD;
use motionkit_strive::render::{PanelBase, PanelContent, hstack, panel};
use motionkit_strive::{StriveConfig, TrafficModel};

const SCENES: usize = 200;
const PICTURES: usize = 8;

#[derive(Default)]
struct Counts {
    agents: usize,
    off: usize,
    turning: usize,
    turning_off: usize,
    first_off_step: Vec<usize>,
    along: f64,
    across: f64,
    heading_deg: f64,
    lateral: Vec<f64>,
    pictures: usize,
}

/// Errors of `decoded` along and across the recorded heading at one step.
fn errors(recorded: [f64; 4], decoded: [f64; 4]) -> (f64, f64) {
    let (s, c) = recorded[2].sin_cos();
    let (ex, ey) = (decoded[0] - recorded[0], decoded[1] - recorded[1]);
    (c * ex + s * ey, -s * ex + c * ey)
}

fn picture(
    batch: &Batch,
    b: usize,
    i: usize,
    rec: &[[f64; 4]],
    dec: &[[f64; 4]],
    step: usize,
    out: &Path,
) -> motionkit_strive::Result<()> {
    let past = vec![batch.to_world(b, &batch.past_states[b][i])];
    let lw = [[batch.length(b, i), batch.width(b, i)]];
    let c = rec[step];
    let view =
        motionkit_viz::View::new([c[0] - 25.0, c[1] - 25.0], [c[0] + 25.0, c[1] + 25.0], 400, 400);
    let map = &batch.maps[b].raster;
    let base = PanelBase { map, past: &past, lw: &lw, view, tick_every: 2, dt: batch.dt };
    let content = |future: &[Vec<[f64; 4]>], title: &str| {
        panel(
            &base,
            &PanelContent { future, attacker: None, box_at: Some(step), collision: None, title },
        )
    };
    let left = content(&[rec.to_vec()], "recorded");
    let right = content(&[dec.to_vec()], &format!("posterior, off at step {step}"));
    hstack(&[left, right]).save_png(out)
}

fn main() -> motionkit_strive::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, ckpt, out, ..] = args.as_slice() else {
        eprintln!("usage: posterior_off_road CKPT OUT [DATA]");
        std::process::exit(2);
    };
    let data = PathBuf::from(args.get(3).map(String::as_str).unwrap_or("data/strive-sample"));
    let (ckpt, out) = (Path::new(ckpt), Path::new(out));
    std::fs::create_dir_all(out).map_err(|e| motionkit_strive::Error::invalid(out.display(), e))?;
    let dev = cpu();
    let cfg: StriveConfig = motionkit_core::checkpoint::load_config(ckpt)?;
    let model: TrafficModel = motionkit_core::checkpoint::load_weights(ckpt, cfg.init(&dev))?;
    let ds = TrafficDataset::open(&data)?;
    let scenes = ds.load_split("test")?;
    let scenes: Vec<_> = scenes.iter().take(SCENES).collect();
    let mut n = Counts { first_off_step: vec![0; 12], ..Counts::default() };
    for chunk in scenes.chunks(8) {
        let batch = Batch::new(chunk, &ds, &cfg)?;
        let setup = Setup::new(&model, &cfg, batch.clone(), &dev);
        let states = setup.decode_states(setup.post_mean_host.clone());
        for b in 0..batch.b {
            for i in (0..batch.n).filter(|&i| batch.is_valid(b, i)) {
                let (l, w) = (batch.length(b, i), batch.width(b, i));
                let rec = batch.to_world(b, &batch.future_states[b][i]);
                let dec = batch.to_world(b, &states[b][i]);
                let map = &batch.maps[b].raster;
                if env_collision(&rec, (l, w), map) {
                    continue;
                }
                n.agents += 1;
                let last = batch.to_world(b, &[batch.past_states[b][i][batch.past - 1]])[0];
                let turning = wrap_angle(rec[rec.len() - 1][2] - last[2]).abs() > TURNING_RAD;
                n.turning += turning as usize;
                n.lateral.extend(rec.iter().zip(&dec).map(|(r, d)| errors(*r, *d).1.abs()));
                let off =
                    |s: &[f64; 4]| map.drivable_fraction(&state_box(s, l, w), 6) < ENV_DRIVABLE;
                let Some(step) = dec.iter().position(off) else { continue };
                n.off += 1;
                n.turning_off += turning as usize;
                n.first_off_step[step] += 1;
                let (along, across) = errors(rec[step], dec[step]);
                n.along += along.abs();
                n.across += across.abs();
                n.heading_deg += wrap_angle(dec[step][2] - rec[step][2]).abs().to_degrees();
                if n.pictures < PICTURES && !turning {
                    n.pictures += 1;
                    picture(
                        &batch,
                        b,
                        i,
                        &rec,
                        &dec,
                        step,
                        &out.join(format!("off{}.png", n.pictures)),
                    )?;
                }
            }
        }
    }
    n.lateral.sort_by(f64::total_cmp);
    let q = |p: f64| n.lateral[(p * (n.lateral.len() - 1) as f64) as usize];
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    let k = n.off.max(1) as f64;
    println!(
        "agents on the road as recorded: {}; decoded posterior means off it: {} ({:.1}%)",
        n.agents,
        n.off,
        pct(n.off, n.agents)
    );
    println!(
        "turning agents: {}, off {:.1}%; straight agents off {:.1}%",
        n.turning,
        pct(n.turning_off, n.turning),
        pct(n.off - n.turning_off, n.agents - n.turning)
    );
    println!("first step off the road (0-11): {:?}", n.first_off_step);
    println!(
        "there: |along| {:.2} m, |across| {:.2} m, |heading| {:.1} deg",
        n.along / k,
        n.across / k,
        n.heading_deg / k
    );
    println!(
        "|across| over every step: median {:.2} m, 75% {:.2}, 90% {:.2}, 95% {:.2}",
        q(0.5),
        q(0.75),
        q(0.9),
        q(0.95)
    );
    Ok(())
}
