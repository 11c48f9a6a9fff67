//! Reconstructing a sequence with a trained CaSPR model: encode the observed frames, advect the
//! latent state to any canonical times (observed, in between, or past 1), and sample any number
//! of canonical surface points at each with the CNF. Base samples draw from the seed and the
//! time's index, so a frame does not depend on which other times are asked.

use std::path::Path;

use motionkit_base::{Error, Result, Rng};
use motionkit_core::backend::{Device, tensor, to_vec, with_seed};
use motionkit_data::mesh::write_ply;
use motionkit_eval::pointsets::{chamfer, emd_auction};
use serde::Serialize;

use crate::model::{Caspr, CasprConfig};
use crate::render::{Frame, nocs_color, render_points, tile};
use crate::tpointnet::SequenceBatch;

/// Load a trained CaSPR model.
pub fn load(dir: &Path, device: &Device) -> Result<(Caspr, CasprConfig)> {
    let config: CasprConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = with_seed(device, 0, || config.init(device));
    Ok((motionkit_core::checkpoint::load_weights(dir, model)?, config))
}

/// Reconstructed frames: canonical points `[K][M]` at canonical `times` `[K]`.
#[derive(Clone, Debug)]
pub struct Reconstruction {
    pub times: Vec<f64>,
    pub points: Vec<Vec<[f32; 3]>>,
}

/// Which base samples the CNF flows at each requested time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Base {
    /// Fresh samples per time index (from the seed and the index).
    PerTime,
    /// The same samples at every time: sample `i` of every frame is the same Gaussian point,
    /// so it traces one surface point through time (correspondences, Table 3.4).
    Shared,
}

impl Reconstruction {
    /// From flat points `[K * count * 3]` at `times` `[K]`, keeping the first `keep` of each
    /// frame's `count`.
    pub fn from_flat_keep(times: &[f64], flat: &[f32], count: usize, keep: usize) -> Self {
        let points = flat
            .chunks_exact(count * 3)
            .map(|f| f.chunks_exact(3).take(keep).map(|p| [p[0], p[1], p[2]]).collect())
            .collect();
        Reconstruction { times: times.to_vec(), points }
    }

    /// From flat points `[K * count * 3]` at `times` `[K]`.
    pub fn from_flat(times: &[f64], flat: &[f32], count: usize) -> Self {
        Self::from_flat_keep(times, flat, count, count)
    }
}

/// Reconstruct `count` points at each canonical time from observed points `[T][N]` at model
/// times `[T]` (world seconds mapped to 0..5), with fresh base samples per time.
pub fn reconstruct(
    model: &Caspr,
    observed: &[Vec<[f32; 3]>],
    model_times: &[f64],
    times: &[f64],
    count: usize,
    seed: u64,
) -> Result<Reconstruction> {
    reconstruct_with(model, observed, model_times, times, count, seed, Base::PerTime)
}

/// [`reconstruct`] with the choice of base samples.
pub fn reconstruct_with(
    model: &Caspr,
    observed: &[Vec<[f32; 3]>],
    model_times: &[f64],
    times: &[f64],
    count: usize,
    seed: u64,
    base: Base,
) -> Result<Reconstruction> {
    if times.is_empty() || count == 0 {
        return Err(Error::invalid("reconstruct", "ask for at least one time and one point"));
    }
    let encoded = model.encode(&SequenceBatch::single(observed, model_times));
    sample_at(model, &encoded, times, count, seed, base)
}

/// Flow base samples to `count` points at each of `times` under an encoded sequence's codes.
fn sample_at(
    model: &Caspr,
    encoded: &crate::model::Encoded,
    times: &[f64],
    count: usize,
    seed: u64,
    base: Base,
) -> Result<Reconstruction> {
    let device = model.tpointnet.head1.weight.device();
    let codes = model.codes(encoded, &[times.to_vec()])?;
    let k = times.len();
    let z = match base {
        Base::PerTime => per_time_draws(seed, k, count * 3, Draw::Normal),
        Base::Shared => per_time_draws(seed, 1, count * 3, Draw::Normal).repeat(k),
    };
    let sampled = to_vec(model.reconstruct(codes, tensor(z, [k, count, 3], &device))?);
    Ok(Reconstruction::from_flat(times, &sampled, count))
}

/// Shape and motion transfer (thesis Fig. 3.11): the static code of the `shape` sequence with
/// the dynamic code of the `motion` sequence (each observed points `[T][N]` at model times),
/// sampled at canonical `times`.
pub fn transfer(
    model: &Caspr,
    shape: (&[Vec<[f32; 3]>], &[f64]),
    motion: (&[Vec<[f32; 3]>], &[f64]),
    times: &[f64],
    count: usize,
    seed: u64,
) -> Result<Reconstruction> {
    if times.is_empty() || count == 0 {
        return Err(Error::invalid("transfer", "ask for at least one time and one point"));
    }
    let a = model.encode(&SequenceBatch::single(shape.0, shape.1));
    let b = model.encode(&SequenceBatch::single(motion.0, motion.1));
    let mixed = crate::model::Encoded { z_dynamic: b.z_dynamic, ..a };
    sample_at(model, &mixed, times, count, seed, Base::PerTime)
}

/// The distribution of [`per_time_draws`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Draw {
    /// Uniform in 0..1.
    Uniform,
    /// Standard normal.
    Normal,
}

/// Per requested time `k`, `count` draws from the seed and `k`: a frame gets the same base
/// samples whichever other times are asked.
pub fn per_time_draws(seed: u64, times: usize, count: usize, draw: Draw) -> Vec<f32> {
    let mut out = Vec::with_capacity(times * count);
    for k in 0..times {
        let mut rng = Rng::for_item(seed, &format!("time{k}"));
        out.extend((0..count).map(|_| match draw {
            Draw::Uniform => rng.uniform(0.0, 1.0) as f32,
            Draw::Normal => rng.normal() as f32,
        }));
    }
    out
}

/// Reconstruction errors against true canonical points (x 1000, as the thesis reports them).
#[derive(Clone, Debug, Serialize)]
pub struct FrameErrors {
    pub time: f64,
    pub chamfer_x1000: f64,
    pub emd_x1000: f64,
}

/// Chamfer and (auction) EMD of each reconstructed frame against `truth` (same sizes).
pub fn score(rec: &Reconstruction, truth: &[Vec<[f32; 3]>]) -> Vec<FrameErrors> {
    rec.points
        .iter()
        .zip(truth)
        .zip(&rec.times)
        .map(|((p, t), &time)| {
            let m = p.len().min(t.len());
            FrameErrors {
                time,
                chamfer_x1000: 1000.0 * chamfer(p, t),
                emd_x1000: 1000.0 * emd_auction(&p[..m], &t[..m], 1e-5),
            }
        })
        .collect()
}

/// Write `reconstruct/frame_XXX.ply`, `reconstruct.png` and an animated `reconstruct.gif`.
pub fn write_outputs(
    out: &Path,
    rec: &Reconstruction,
    truth: Option<&[Vec<[f32; 3]>]>,
) -> Result<()> {
    let dir = out.join("reconstruct");
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, "create", e))?;
    let mut cells = Vec::new();
    for (k, p) in rec.points.iter().enumerate() {
        let xyz: Vec<f32> = p.iter().flatten().copied().collect();
        let colors: Vec<_> = p.iter().map(|&q| nocs_color(q)).collect();
        let rgb: Vec<u8> = colors.iter().flat_map(|c| [c.0, c.1, c.2]).collect();
        write_ply(&dir.join(format!("frame_{k:03}.ply")), &xyz, Some(&rgb), &[])?;
        cells.push(render_points(p, &colors, Frame::Canonical, 35.0, Some([0.0; 3]), 150));
    }
    motionkit_viz::canvas::save_gif(&out.join("reconstruct.gif"), &cells, 20)?;
    let mut rows = vec![(
        format!(
            "CNF samples at canonical times {:.2} .. {:.2}",
            rec.times[0],
            rec.times[rec.times.len() - 1]
        ),
        cells,
    )];
    if let Some(truth) = truth {
        let t: Vec<_> = truth
            .iter()
            .map(|p| {
                render_points(
                    p,
                    &p.iter().map(|&q| nocs_color(q)).collect::<Vec<_>>(),
                    Frame::Canonical,
                    35.0,
                    Some([0.0; 3]),
                    150,
                )
            })
            .collect();
        rows.push(("true canonical points".to_string(), t));
    }
    tile(&rows).save_png(&out.join("reconstruct.png"))
}
