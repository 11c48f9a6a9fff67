//! `motionkit caspr bench`: the kernels CaSPR runs thousands of times, timed on synthetic
//! inputs of the thesis' sizes: farthest point sampling and ball query on 4096 points, a
//! TPointNet++ forward and backward pass, a CNF log-likelihood step with the exact trace
//! (forward and backward), and sampling 2048 points from the CNF.

use std::time::Instant;

use motionkit_base::Rng;
use motionkit_core::backend::{Device, scalar, tensor, with_seed};
use motionkit_core::preset::Preset;
use serde::Serialize;

use crate::Result;
use crate::model::CasprConfig;
use crate::points::{ball_query, farthest_point_sample};
use crate::tpointnet::SequenceBatch;

/// One timed row.
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    /// Short name shared with the PyTorch twin (bench/pytorch/caspr_cnf.py).
    pub key: &'static str,
    pub name: String,
    pub median_ms: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut times = Vec::new();
    for r in 0..reps + 1 {
        let t = Instant::now();
        f()?;
        if r > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(times))
}

/// A partial-cloud-like input: points on a sphere patch 2 m in front of the sensor.
fn cloud(n: usize, rng: &mut Rng) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            let (a, b) = (rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2));
            [(0.5 * a.sin()) as f32, (0.5 * b.sin()) as f32, (2.0 - 0.5 * a.cos() * b.cos()) as f32]
        })
        .collect()
}

/// Run every row with the `preset` model, `frames` x `points` per sequence.
pub fn run(
    preset: Preset,
    frames: usize,
    points: usize,
    reps: usize,
    device: &Device,
) -> Result<Vec<BenchRow>> {
    let mut rng = Rng::new(0);
    let mut rows = Vec::new();
    let big = cloud(4096, &mut rng);
    rows.push(BenchRow {
        key: "caspr_fps_ball_query",
        name: "FPS 4096 -> 1024 + ball query (r 0.1, 32)".into(),
        median_ms: time(reps, || {
            let centres: Vec<[f32; 3]> =
                farthest_point_sample(&big, 1024).into_iter().map(|i| big[i]).collect();
            std::hint::black_box(ball_query(&big, &centres, 0.1, 32));
            Ok(())
        })?,
    });
    let ad = device.clone().autodiff();
    let config = CasprConfig::preset(preset);
    let model = with_seed(&ad, 0, || config.init(&ad));
    let xyz: Vec<f32> = (0..frames).flat_map(|_| cloud(points, &mut rng)).flatten().collect();
    let input = SequenceBatch {
        batch: 1,
        frames,
        points,
        xyz,
        time: (0..frames).map(|f| 5.0 * f as f32 / (frames - 1).max(1) as f32).collect(),
    };
    rows.push(BenchRow {
        key: "caspr_tpointnet_fwd_bwd",
        name: format!("TPointNet++ ({preset}) forward + backward, {frames} x {points} points"),
        median_ms: time(reps, || {
            let out = model.tpointnet.forward(&input);
            let loss = out.tnocs.mean() + out.z0.mean();
            let _ = loss.clone().backward();
            let _ = scalar(loss);
            Ok(())
        })?,
    });
    let code_width = config.tpointnet.latent;
    let codes: Vec<f32> = (0..frames * code_width).map(|_| rng.normal() as f32 * 0.1).collect();
    let targets: Vec<f32> =
        (0..frames * points * 3).map(|_| rng.uniform(-0.4, 0.4) as f32).collect();
    rows.push(BenchRow {
        key: "caspr_cnf_ll_exact_fwd_bwd",
        name: format!("CNF ({preset}) log-likelihood, exact trace, forward + backward, {frames} x {points} points"),
        median_ms: time(reps, || {
            let ll = model.cnf.log_likelihood(tensor(targets.clone(), [frames, points, 3], &ad), tensor(codes.clone(), [frames, code_width], &ad), None)?;
            let loss = -ll.log_p.mean();
            let _ = loss.clone().backward();
            let _ = scalar(loss);
            Ok(())
        })?,
    });
    let plain = with_seed(device, 0, || config.init(device));
    let base: Vec<f32> = (0..2048 * 3).map(|_| rng.normal() as f32).collect();
    let code: Vec<f32> = codes[..code_width].to_vec();
    rows.push(BenchRow {
        key: "caspr_cnf_sample_2048",
        name: format!("CNF ({preset}) sampling 2048 points"),
        median_ms: time(reps, || {
            let x = plain.reconstruct(
                tensor(code.clone(), [1, code_width], device),
                tensor(base.clone(), [1, 2048, 3], device),
            )?;
            let _ = scalar(x.mean());
            Ok(())
        })?,
    });
    Ok(rows)
}
