//! A training run's exact inputs as NumPy arrays, for training TRACE in another framework on
//! the very batches motionkit trains on (the PyTorch twin
//! `bench/pytorch/trace_train_twin.py`, issue 17): every step's samples after classifier-free
//! dropout, its diffusion steps and noise, the validation batch with the noise of the runner's
//! validation stream, and the initial weights.
//!
//! The stream is replayed with the runner's seeding (attempt `k` draws from
//! `Rng::derive(seed, BATCH_KEY + k)`, validation from `Rng::derive(seed, VALIDATION_KEY)`) and
//! the same draw functions as [`crate::train`], so `motionkit trace train` with the same data,
//! preset, seed and batch trains on exactly these arrays (as long as no batch is skipped as
//! non-finite, which the run's `train/state.json` counts).
//!
//! Directory `OUT/`:
//!
//! | file | contents |
//! |---|---|
//! | `train-000.npz`, `train-001.npz`, ... | the stream in step order, [`STEPS_PER_FILE`] steps a file (S = steps x batch rows, below) |
//! | `val.npz` | the validation batch, the same arrays, and `alphas_cumprod` |
//! | `config.toml` | the run's config, the normalization measured as training measures it |
//! | `run.json` | the runner's options (steps, batch, lr, clip norm, EMA) |
//! | `init/` | the initial weights as a checkpoint (`config.toml`, `model.safetensors`) |
//!
//! Arrays (H history frames, K neighbours, P crop pixels, T horizon):
//!
//! | name | shape | meaning |
//! |---|---|---|
//! | `ego_hist` | `[S, H * 8]` f32 | ego history features |
//! | `neigh_hist` | `[S, K, H * 8]` f32 | neighbour histories, nearest first |
//! | `neigh_mask` | `[S, K]` f32 | 1 where a neighbour exists and was not dropped |
//! | `map` | `[S, P, P]` u8 | occupancy code: 0 free, 1 unknown or dropped, 2 blocked (value = code / 2) |
//! | `cur` | `[S, 4]` f32 | current local state `(0, 0, speed, 0)` |
//! | `fut_states` | `[S, T, 4]` f32 | recorded future `(x, y, speed, yaw)` in the ego frame |
//! | `fut_actions` | `[S, T, 2]` f32 | recorded actions `(acceleration, yaw rate)` |
//! | `k` | `[S]` i64 | diffusion step of the sample |
//! | `noise` | `[S, T, 2]` f32 | the noise added to the normalized actions |
//! | `alphas_cumprod` | `[steps]` f64 | the cosine schedule (in `val.npz`) |

use std::path::Path;

use motionkit_core::backend::{Device, Tensor, to_vec};
use motionkit_core::diffusion::Schedule;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_core::train::runner::{BATCH_KEY, VALIDATION_KEY};
use motionkit_data::npz::{Npy, NpyData, Npz, write_npz};
use serde::Serialize;

use crate::TraceConfig;
use crate::features::{Cond, Target};
use crate::model::TraceModel;
use crate::train::{
    Prepared, TraceTrainOptions, diffusion_draws, draw_batch, initial_model, prepare,
};

/// Training steps per stream file (about 1.2 GB at batch 64 of the `small` features; an NPZ
/// member stays well under the 4 GB that a zip without zip64 allows).
pub const STEPS_PER_FILE: usize = 1000;

/// One array per model input, filled batch by batch.
#[derive(Default)]
struct Columns {
    ego_hist: Vec<f32>,
    neigh_hist: Vec<f32>,
    neigh_mask: Vec<f32>,
    map: Vec<u8>,
    cur: Vec<f32>,
    fut_states: Vec<f32>,
    fut_actions: Vec<f32>,
    k: Vec<i64>,
    noise: Vec<f32>,
}

impl Columns {
    fn push(&mut self, cond: &Cond, target: &Target, ks: &[usize], noise: Tensor<3>) {
        self.ego_hist.extend(to_vec(cond.ego_hist.clone()));
        self.neigh_hist.extend(to_vec(cond.neigh_hist.clone()));
        self.neigh_mask.extend(to_vec(cond.neigh_mask.clone()));
        // 0, 0.5, 1 -> 0, 1, 2
        self.map.extend(to_vec(cond.map.clone()).iter().map(|v| (v * 2.0).round() as u8));
        self.cur.extend(to_vec(cond.cur.clone()));
        self.fut_states.extend(to_vec(target.states.clone()));
        self.fut_actions.extend(to_vec(target.actions.clone()));
        self.k.extend(ks.iter().map(|&k| k as i64));
        self.noise.extend(to_vec(noise));
    }

    fn into_npz(self, rows: usize, features: &crate::config::FeatureConfig) -> Npz {
        let (h, k, p, t) = (
            features.history * crate::config::FeatureConfig::HIST_FEATS,
            features.max_neighbors,
            features.crop_px,
            features.horizon,
        );
        let f32s = |shape: Vec<usize>, v: Vec<f32>| Npy { shape, data: NpyData::F32(v) };
        let mut out = Npz::new();
        out.insert("ego_hist".into(), f32s(vec![rows, h], self.ego_hist));
        out.insert("neigh_hist".into(), f32s(vec![rows, k, h], self.neigh_hist));
        out.insert("neigh_mask".into(), f32s(vec![rows, k], self.neigh_mask));
        out.insert("map".into(), Npy { shape: vec![rows, p, p], data: NpyData::U8(self.map) });
        out.insert("cur".into(), f32s(vec![rows, 4], self.cur));
        out.insert("fut_states".into(), f32s(vec![rows, t, 4], self.fut_states));
        out.insert("fut_actions".into(), f32s(vec![rows, t, 2], self.fut_actions));
        out.insert("k".into(), Npy::i64(vec![rows], self.k));
        out.insert("noise".into(), f32s(vec![rows, t, 2], self.noise));
        out
    }
}

/// The runner's options the twin needs to train as motionkit trains.
#[derive(Serialize)]
struct RunFile<'a> {
    steps: usize,
    batch: usize,
    seed: u64,
    lr: f64,
    clip_norm: Option<f64>,
    ema: &'a Option<motionkit_core::train::runner::EmaOptions>,
    val_every: usize,
    /// burn's Adam defaults, which the runner uses.
    adam_betas: [f64; 2],
    adam_epsilon: f64,
}

/// Write the first `options.run.steps` batches of a fresh TRACE run on `data` (see the module
/// docs) into the new directory `out`.
pub fn export_stream(
    data: &[std::path::PathBuf],
    preset: TraceConfig,
    options: &TraceTrainOptions,
    out: &Path,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<()> {
    let Prepared { scenes, refs, config, validation } =
        prepare::<TraceModel>(data, preset, None, options, device)?;
    let run = &options.run;
    let features = &config.features;
    let sched = Schedule::cosine_default(config.diffusion.steps);
    std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, "create", e))?;
    let mut stream = Columns::default();
    progress.start("export", run.steps as u64);
    for step in 0..run.steps {
        let mut rng = Rng::derive(run.seed, BATCH_KEY + step as u64);
        let (cond, target) = draw_batch(
            &scenes.train,
            &refs,
            run.batch,
            (features, &config.dropout),
            device,
            &mut rng,
        );
        let (ks, noise) = diffusion_draws(&mut rng, run.batch, features.horizon, &sched, device);
        stream.push(&cond, &target, &ks, noise);
        progress.inc(1);
        let done = step + 1;
        if done % STEPS_PER_FILE == 0 || done == run.steps {
            let file = out.join(format!("train-{:03}.npz", step / STEPS_PER_FILE));
            let steps_here = done - step / STEPS_PER_FILE * STEPS_PER_FILE;
            let columns = std::mem::take(&mut stream);
            write_npz(&file, &columns.into_npz(steps_here * run.batch, features))?;
        }
    }
    progress.finish();
    let mut rng = Rng::derive(run.seed, VALIDATION_KEY);
    let (cond, target) = &validation;
    let rows = cond.cur.dims()[0];
    let (ks, noise) = diffusion_draws(&mut rng, rows, features.horizon, &sched, device);
    let mut val = Columns::default();
    val.push(cond, target, &ks, noise);
    let mut val = val.into_npz(rows, features);
    val.insert(
        "alphas_cumprod".into(),
        Npy::f64(vec![sched.steps()], sched.alphas_cumprod.clone()),
    );
    write_npz(&out.join("val.npz"), &val)?;
    let autodiff = device.clone().autodiff();
    let init = initial_model::<TraceModel>(&config, run.seed, &autodiff);
    motionkit_core::checkpoint::save(&out.join("init"), &init, &config)?;
    let toml = toml::to_string_pretty(&config)
        .map_err(|e| crate::Error::Encode(format!("config: {e}")))?;
    motionkit_core::checkpoint::write_atomic(&out.join("config.toml"), toml.as_bytes())?;
    let file = RunFile {
        steps: run.steps,
        batch: run.batch,
        seed: run.seed,
        lr: run.lr,
        clip_norm: run.clip_norm,
        ema: &run.ema,
        val_every: run.val_every,
        adam_betas: [0.9, 0.999],
        adam_epsilon: 1e-5,
    };
    let json = serde_json::to_string_pretty(&file)
        .map_err(|e| crate::Error::Encode(format!("run options: {e}")))?;
    motionkit_core::checkpoint::write_atomic(&out.join("run.json"), json.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::train::{Start, loss_at, train};
    use motionkit_core::backend::{cpu, scalar, tensor};
    use motionkit_core::progress::Silent;
    use motionkit_data::npz::read_npz;

    fn f32s(npz: &Npz, name: &str, lo: usize, hi: usize) -> Vec<f32> {
        let a = &npz[name];
        let row: usize = a.shape[1..].iter().product();
        let v = a.as_f64().unwrap();
        v[lo * row..hi * row].iter().map(|x| *x as f32).collect()
    }

    /// Rows `lo..hi` of exported arrays as the batch, steps and noise the loss takes.
    fn batch_of(
        npz: &Npz,
        (lo, hi): (usize, usize),
        cfg: &TraceConfig,
        dev: &Device,
    ) -> (Cond, Target, Vec<usize>, Tensor<3>) {
        let f = &cfg.features;
        let (b, h, k, p, t) = (hi - lo, f.history * 8, f.max_neighbors, f.crop_px, f.horizon);
        let map: Vec<f32> = f32s(npz, "map", lo, hi).iter().map(|c| c / 2.0).collect();
        let cond = Cond {
            ego_hist: tensor(f32s(npz, "ego_hist", lo, hi), [b, h], dev),
            neigh_hist: tensor(f32s(npz, "neigh_hist", lo, hi), [b * k, h], dev),
            neigh_mask: tensor(f32s(npz, "neigh_mask", lo, hi), [b, k], dev),
            map: tensor(map, [b, 1, p, p], dev),
            cur: tensor(f32s(npz, "cur", lo, hi), [b, 4], dev),
        };
        let target = Target {
            states: tensor(f32s(npz, "fut_states", lo, hi), [b, t, 4], dev),
            actions: tensor(f32s(npz, "fut_actions", lo, hi), [b, t, 2], dev),
            map_seen: vec![false; b],
            radius: vec![0.0; b],
        };
        let ks = f32s(npz, "k", lo, hi).iter().map(|k| *k as usize).collect();
        (cond, target, ks, tensor(f32s(npz, "noise", lo, hi), [b, t, 2], dev))
    }

    fn tmp(name: &str) -> motionkit_base::fs::ScratchPath {
        motionkit_base::fs::ScratchPath::new(&format!("mk-trace-export-{name}"))
    }

    #[test]
    fn the_exported_stream_is_the_batches_a_run_trains_on() {
        let data_dir = tmp("data");
        let data = vec![data_dir.to_path_buf()];
        motionkit_data::orca::generate(
            &motionkit_data::orca::OrcaConfig::maps(),
            10,
            5,
            motionkit_base::Shard::WHOLE,
            &data[0],
            &mut Silent,
        )
        .unwrap();
        let mut opts = TraceTrainOptions::for_preset(Preset::Tiny);
        (opts.run.batch, opts.run.steps, opts.run.val_every, opts.run.seed) = (6, 3, 1, 5);
        let dev = cpu();
        let (stream, run) = (tmp("stream"), tmp("run"));
        export_stream(&data, TraceConfig::tiny(), &opts, &stream, &dev, &mut Silent).unwrap();
        let report = train::<TraceModel>(
            &data,
            TraceConfig::tiny(),
            opts.clone(),
            &run,
            Start::New,
            &dev,
            &mut Silent,
        )
        .unwrap();
        let history = &report.state.history;
        assert_eq!(history.len(), 3);
        let sched = Schedule::cosine_default(TraceConfig::tiny().diffusion.steps);
        // step 0: the initial weights on the first exported rows give the run's first loss
        let (init, cfg) = crate::load_model(&stream.join("init"), &dev).unwrap();
        let train0 = read_npz(&stream.join("train-000.npz")).unwrap();
        assert_eq!(train0["k"].shape, vec![18]);
        let (cond, target, ks, noise) = batch_of(&train0, (0, 6), &cfg, &dev);
        let first = scalar(loss_at(&init, (&cond, &target), &cfg, &sched, (&ks, noise)));
        let want = history[0].train_loss;
        assert!((first - want).abs() < 1e-5 * want.abs().max(1.0), "{first} vs {want}");
        // a later step's rows are not step 0's
        let (c2, ..) = batch_of(&train0, (12, 18), &cfg, &dev);
        assert!(scalar((c2.ego_hist - cond.ego_hist).abs().sum()) > 1e-3);
        // the run's last validation loss is its weights' loss on the exported validation batch
        let (last, _) = crate::load_model(&run, &dev).unwrap();
        let val = read_npz(&stream.join("val.npz")).unwrap();
        let rows = val["k"].shape[0];
        let (cond, target, ks, noise) = batch_of(&val, (0, rows), &cfg, &dev);
        let v = scalar(loss_at(&last, (&cond, &target), &cfg, &sched, (&ks, noise)));
        let want = history[2].validation[0].value;
        assert!((v - want).abs() < 1e-5 * want.abs().max(1.0), "{v} vs {want}");
    }
}
