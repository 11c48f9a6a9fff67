//! Traffic model prediction metrics (Tables 4.4/4.5): minADE/minFDE over K prior samples,
//! environment collision rate (a predicted trajectory whose box is ever more than 5% off the
//! drivable area) and vehicle collision rate (an agent whose box ever overlaps another's with
//! IoU > 0.02), both over every agent of every scene and all K samples.

use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::TrafficDataset;
use serde::{Deserialize, Serialize};

use crate::attack::setup::Setup;
use crate::batch::Batch;
use crate::collision::{env_collision, first_collision};
use crate::config::StriveConfig;
use crate::model::TrafficModel;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelEval {
    pub model: String,
    pub ade: f64,
    pub fde: f64,
    pub env_coll: f64,
    pub veh_coll: f64,
    /// ADE of the decoded posterior mean (the decoder's reconstruction, independent of the prior).
    pub post_ade: f64,
    pub scenes: usize,
    pub agents: usize,
    pub samples: usize,
    pub seconds: f64,
}

/// Which scenes Table 4.5 is measured on and how.
#[derive(Clone, Debug)]
pub struct Protocol {
    pub split: String,
    /// Scenes (a seeded shuffle of the split).
    pub scenes: usize,
    /// Prior samples per scene (K of minADE/minFDE).
    pub samples: usize,
    pub seed: u64,
}

/// Table 4.5 metrics of one traffic model.
pub fn eval_model(
    model: &TrafficModel,
    cfg: &StriveConfig,
    name: &str,
    ds: &TrafficDataset,
    protocol: &Protocol,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<ModelEval> {
    let Protocol { split, scenes: n, samples: k, seed } = protocol.clone();
    let t0 = std::time::Instant::now();
    let scenes = ds.load_split(&split)?;
    let picked = crate::generate::pick_scenes(&scenes, n, seed);
    let (mut ade, mut fde, mut agents) = (0.0, 0.0, 0usize);
    let (mut env, mut veh, mut trajs) = (0usize, 0usize, 0usize);
    let mut post = 0.0;
    progress.start("eval-model", picked.len() as u64);
    for chunk in picked.chunks(8) {
        let batch = Batch::new(chunk, ds, cfg)?;
        let setup = Setup::new(model, cfg, batch, device);
        // each scene's samples from its own stream: results do not depend on the chunking
        let mut streams = setup.scene_streams(Rng::derive(seed, 5150).next_u64());
        let batch = &setup.batch;
        let (b, nn) = (batch.b, batch.n);
        let mut best = vec![(f64::INFINITY, f64::INFINITY); b * nn];
        let sq = setup.decode_states(setup.post_mean_host.clone());
        for bi in 0..b {
            for i in 0..nn {
                if batch.is_valid(bi, i) {
                    post += sq[bi][i]
                        .iter()
                        .zip(&batch.future_states[bi][i])
                        .map(|(p, g)| (p[0] - g[0]).hypot(p[1] - g[1]))
                        .sum::<f64>()
                        / batch.future as f64;
                }
            }
        }
        for _ in 0..k {
            let st = setup.decode_states(setup.sample_prior(&mut streams));
            for bi in 0..b {
                for i in 0..nn {
                    if !batch.is_valid(bi, i) {
                        continue;
                    }
                    let gt = &batch.future_states[bi][i];
                    let errs: Vec<f64> = st[bi][i]
                        .iter()
                        .zip(gt)
                        .map(|(p, g)| (p[0] - g[0]).hypot(p[1] - g[1]))
                        .collect();
                    let a = errs.iter().sum::<f64>() / errs.len() as f64;
                    let f = *errs.last().unwrap();
                    let e = &mut best[bi * nn + i];
                    e.0 = e.0.min(a);
                    e.1 = e.1.min(f);
                    trajs += 1;
                    let lw = (batch.length(bi, i), batch.width(bi, i));
                    if env_collision(&batch.to_world(bi, &st[bi][i]), lw, &batch.maps[bi].raster) {
                        env += 1;
                    }
                    let hit = (0..nn).any(|j| {
                        j != i
                            && batch.is_valid(bi, j)
                            && first_collision(
                                &st[bi][i],
                                lw,
                                &st[bi][j],
                                (batch.length(bi, j), batch.width(bi, j)),
                            )
                            .is_some()
                    });
                    veh += hit as usize;
                }
            }
        }
        for (r, e) in best.iter().enumerate() {
            if batch.valid[r] > 0.0 {
                ade += e.0;
                fde += e.1;
                agents += 1;
            }
        }
        progress.inc(chunk.len() as u64);
    }
    progress.finish();
    let a = agents.max(1) as f64;
    Ok(ModelEval {
        model: name.to_string(),
        ade: ade / a,
        fde: fde / a,
        env_coll: env as f64 / trajs.max(1) as f64,
        veh_coll: veh as f64 / trajs.max(1) as f64,
        post_ade: post / a,
        scenes: picked.len(),
        agents,
        samples: k,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
