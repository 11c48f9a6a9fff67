//! The traffic model's inputs as NumPy arrays: every scene of a split turned into the tensors
//! the model sees ([`Inputs`]), padded to `max_agents` vehicles, so that another framework (the
//! PyTorch twin in `bench/pytorch/strive_train_twin.py`, or a user's own model) trains on
//! exactly what motionkit trains on.
//!
//! Arrays (S scenes, N = `max_agents` vehicles, T future steps, C px crops):
//!
//! | name | shape | meaning |
//! |---|---|---|
//! | `past_feat` | `[S, N, PAST_FEAT]` | past in the vehicle's frame, steering, class, size |
//! | `fut_feat` | `[S, N, FUT_FEAT]` | recorded future in the vehicle's frame |
//! | `crops` | `[S, N, 3, C, C]` u8 | map layers x 255, heading-aligned at the last past frame |
//! | `class`, `lw` | `[S, N, 2]` | class one-hot; length and width (m) |
//! | `valid` | `[S, N]` | 1 for a vehicle, 0 for padding |
//! | `init` | `[S, N, 5]` | bicycle state `(x, y, h, s, k)` at the last past frame, scene frame |
//! | `length` | `[S, N]` | lengths the bicycle model uses (>= 1 m; 1 on padding) |
//! | `future` | `[S, N, T, 4]` | recorded future `(x, y, cos h, sin h)`, scene frame (m) |
//! | `dt` | `[1]` | step (s) |
//!
//! The input noise of training is not in the arrays; the twin adds its own.

use motionkit_core::backend::{Device, to_vec};
use motionkit_data::npz::{Npy, NpyData, Npz};
use motionkit_data::traffic::{TrafficDataset, TrafficScene};

use crate::Result;
use crate::batch::{Batch, Inputs};
use crate::config::{FUT_FEAT, PAST_FEAT, StriveConfig};

/// Scenes turned into model inputs per chunk (bounds the memory of one [`Batch`]).
const CHUNK: usize = 64;

/// Per-vehicle rows of one array, filled scene by scene (padding rows stay zero).
struct Column {
    name: &'static str,
    shape: Vec<usize>,
    values: Vec<f32>,
}

impl Column {
    /// A column whose padding rows hold `fill`.
    fn new(name: &'static str, scenes: usize, n: usize, fill: f32, row: &[usize]) -> Column {
        let mut shape = vec![scenes, n];
        shape.extend_from_slice(row);
        let len = shape.iter().product();
        Column { name, shape, values: vec![fill; len] }
    }

    fn row_len(&self) -> usize {
        self.shape[2..].iter().product()
    }

    /// Copy `[b, n_batch, row]` values of a batch into scenes `first..`.
    fn put(&mut self, first: usize, values: &[f32], b: usize, n_batch: usize) {
        let (row, n) = (self.row_len(), self.shape[1]);
        for bi in 0..b {
            for i in 0..n_batch.min(n) {
                let src = &values[(bi * n_batch + i) * row..(bi * n_batch + i + 1) * row];
                let at = ((first + bi) * n + i) * row;
                self.values[at..at + row].copy_from_slice(src);
            }
        }
    }
}

/// Model inputs of `scenes` (in order) as NPZ arrays.
pub fn model_inputs(
    scenes: &[TrafficScene],
    ds: &TrafficDataset,
    cfg: &StriveConfig,
    device: &Device,
) -> Result<Npz> {
    let (s, n, c) = (scenes.len(), cfg.max_agents, cfg.crop_px);
    let t = scenes.first().map_or(0, |sc| sc.future);
    let mut columns = [
        Column::new("past_feat", s, n, 0.0, &[PAST_FEAT]),
        Column::new("fut_feat", s, n, 0.0, &[FUT_FEAT]),
        Column::new("class", s, n, 0.0, &[2]),
        Column::new("lw", s, n, 0.0, &[2]),
        Column::new("valid", s, n, 0.0, &[]),
        Column::new("init", s, n, 0.0, &[5]),
        // padding keeps the bicycle model finite, as in a batch
        Column::new("length", s, n, 1.0, &[]),
        Column::new("future", s, n, 0.0, &[t, 4]),
    ];
    let mut crops = vec![0u8; s * n * 3 * c * c];
    let mut dt = 0.0;
    for (k, chunk) in scenes.chunks(CHUNK).enumerate() {
        let first = k * CHUNK;
        let refs: Vec<&TrafficScene> = chunk.iter().collect();
        let batch = Batch::new(&refs, ds, cfg)?;
        let inp = Inputs::new(&batch, cfg, device, None);
        dt = inp.dt;
        let (b, nb) = (inp.b, inp.n);
        let i = &inp.init;
        let init: Vec<Vec<f32>> =
            [&i.x, &i.y, &i.h, &i.s, &i.k].into_iter().map(|v| to_vec(v.clone())).collect();
        let init: Vec<f32> = (0..b * nb).flat_map(|r| init.iter().map(move |v| v[r])).collect();
        let parts = [
            to_vec(inp.past_feat),
            to_vec(inp.fut_feat),
            to_vec(inp.class),
            to_vec(inp.lw),
            to_vec(inp.valid),
            init,
            to_vec(inp.length),
            to_vec(inp.future),
        ];
        for (col, values) in columns.iter_mut().zip(&parts) {
            col.put(first, values, b, nb);
        }
        let plane = 3 * c * c;
        for bi in 0..b {
            for v in 0..nb.min(n) {
                let src = &batch.crops[(bi * nb + v) * plane..(bi * nb + v + 1) * plane];
                let at = ((first + bi) * n + v) * plane;
                for (d, x) in crops[at..at + plane].iter_mut().zip(src) {
                    *d = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        }
    }
    let mut out = Npz::new();
    for col in columns {
        out.insert(col.name.into(), Npy { shape: col.shape, data: NpyData::F32(col.values) });
    }
    out.insert("crops".into(), Npy { shape: vec![s, n, 3, c, c], data: NpyData::U8(crops) });
    out.insert("dt".into(), Npy { shape: vec![1], data: NpyData::F32(vec![dt as f32]) });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FUTURE_STEPS, Preset};

    #[test]
    fn exported_rows_are_the_model_inputs_of_each_scene() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample");
        let ds = TrafficDataset::open(&dir).unwrap();
        let scenes: Vec<TrafficScene> = ds.load_split("val").unwrap().into_iter().take(3).collect();
        let cfg = StriveConfig::preset(Preset::Tiny);
        let dev = motionkit_core::backend::cpu();
        let npz = model_inputs(&scenes, &ds, &cfg, &dev).unwrap();
        let n = cfg.max_agents;
        assert_eq!(npz["future"].shape, vec![3, n, FUTURE_STEPS, 4]);
        // scene 1 alone: its inputs are the exported rows of scene 1
        let one = Batch::new(&[&scenes[1]], &ds, &cfg).unwrap();
        let inp = Inputs::new(&one, &cfg, &dev, None);
        let past = to_vec(inp.past_feat);
        let got = npz["past_feat"].as_f64().unwrap();
        let row = n * PAST_FEAT;
        let nb = inp.n.min(n);
        for (a, b) in got[row..row + nb * PAST_FEAT].iter().zip(&past) {
            assert!((a - *b as f64).abs() < 1e-6);
        }
        let valid = npz["valid"].as_f64().unwrap();
        let count = one.valid.iter().filter(|v| **v > 0.0).count();
        assert_eq!(valid[n..2 * n].iter().filter(|v| **v > 0.0).count(), count.min(n));
        let crops = match &npz["crops"].data {
            NpyData::U8(c) => c.clone(),
            _ => panic!("crops are u8"),
        };
        let plane = 3 * cfg.crop_px * cfg.crop_px;
        let first = &crops[n * plane..(n + 1) * plane];
        for (q, x) in first.iter().zip(&one.crops[..plane]) {
            assert!((*q as f32 / 255.0 - x).abs() <= 0.5 / 255.0 + 1e-6);
        }
        assert!(first.iter().any(|q| *q > 0), "the ego's crop has road on it");
        let length = npz["length"].as_f64().unwrap();
        assert!(
            length.iter().all(|l| *l >= 1.0),
            "padding and real lengths keep the bicycle finite"
        );
    }
}
