//! Canonicalizing a sequence with a trained TPointNet++: every point to T-NOCS.
//!
//! Times: the model was trained on world timestamps 0..5 s spanning the sequence, so a user's
//! timestamps are mapped linearly onto 0..5 (first frame 0, last 5); the predicted canonical
//! time is then in 0..1 over the same span. Points: `points` per frame, drawn per frame from
//! the seed and the frame number (with replacement, reported, when a frame has fewer).

use std::path::Path;

use motionkit_base::{Error, Result, Rng};
use motionkit_core::backend::{Device, to_vec, with_seed};
use motionkit_data::mesh::write_ply;
use motionkit_data::npz::{Npy, NpyData, Npz, write_npz};
use motionkit_data::objects::ObjectSequence;
use motionkit_data::objects::frames::ObservedSequence;
use motionkit_data::objects::render::draw_indices;
use serde::Serialize;

use crate::render::{Frame, centre_of, error_color, nocs_color, render_points, tile};
use crate::tpointnet::{SequenceBatch, TPointNet, TPointNetConfig};

/// Load a trained canonicalizer: a TPointNet++ checkpoint, or the TPointNet++ of a full CaSPR
/// checkpoint.
pub fn load(dir: &Path, device: &Device) -> Result<(TPointNet, TPointNetConfig)> {
    if motionkit_core::checkpoint::load_config::<crate::model::CasprConfig>(dir).is_ok() {
        let (model, config) = crate::reconstruct::load(dir, device)?;
        return Ok((model.tpointnet, config.tpointnet));
    }
    let config: TPointNetConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = with_seed(device, 0, || config.init(device));
    Ok((motionkit_core::checkpoint::load_weights(dir, model)?, config))
}

/// A canonicalized sequence.
#[derive(Clone, Debug)]
pub struct Canonicalized {
    /// The points fed to the model: `[T][N]` in the sensor frame.
    pub points: Vec<Vec<[f32; 3]>>,
    /// Predicted T-NOCS per point: `[T][N]` of (x, y, z, t) (t is NaN without time).
    pub tnocs: Vec<Vec<[f32; 4]>>,
    pub times: Vec<f64>,
    /// The timestamps the model saw (0..5).
    pub model_times: Vec<f64>,
    /// Frames that had fewer points than asked (drawn with replacement).
    pub resampled: Vec<usize>,
}

/// A user's sequence drawn down to the same number of points per frame.
#[derive(Clone, Debug)]
pub struct Subsampled {
    /// `[T][N]` in the sensor frame.
    pub points: Vec<Vec<[f32; 3]>>,
    /// The timestamps the model sees (0..5).
    pub model_times: Vec<f64>,
    /// Frames that had fewer points than asked (drawn with replacement).
    pub resampled: Vec<usize>,
}

/// Draw `n` points of each frame (from the seed and the frame number) and map the timestamps
/// onto 0..5.
pub fn subsample(seq: &ObservedSequence, n: usize, seed: u64) -> Result<Subsampled> {
    if n == 0 {
        return Err(Error::invalid("--points", "must be at least 1"));
    }
    let (first, last) = (seq.times[0], *seq.times.last().unwrap());
    let model_times = seq.times.iter().map(|t| 5.0 * (t - first) / (last - first)).collect();
    let mut points = Vec::with_capacity(seq.frames.len());
    let mut resampled = Vec::new();
    for (k, frame) in seq.frames.iter().enumerate() {
        let mut rng = Rng::for_item(seed, &format!("frame{k}"));
        if frame.len() < n {
            resampled.push(k);
        }
        points.push(draw_indices(frame.len(), n, &mut rng).into_iter().map(|i| frame[i]).collect());
    }
    Ok(Subsampled { points, model_times, resampled })
}

/// Draw `n` points of each frame and canonicalize them.
pub fn canonicalize(
    model: &TPointNet,
    seq: &ObservedSequence,
    n: usize,
    seed: u64,
) -> Result<Canonicalized> {
    let Subsampled { points, model_times, resampled } = subsample(seq, n, seed)?;
    let tnocs = predict(model, &points, &model_times);
    Ok(Canonicalized { points, tnocs, times: seq.times.clone(), model_times, resampled })
}

/// T-NOCS of fixed points `[T][N]` at model times `[T]`.
pub fn predict(
    model: &TPointNet,
    points: &[Vec<[f32; 3]>],
    model_times: &[f64],
) -> Vec<Vec<[f32; 4]>> {
    let n = points[0].len();
    let input = SequenceBatch::single(points, model_times);
    let out = to_vec(model.forward(&input).tnocs);
    let w = model.config.tnocs_width();
    out.chunks_exact(n * w)
        .map(|f| {
            f.chunks_exact(w)
                .map(|p| [p[0], p[1], p[2], if w == 4 { p[3] } else { f32::NAN }])
                .collect()
        })
        .collect()
}

/// Errors against a rendered sequence's truth (same points, in order).
#[derive(Clone, Debug, Serialize)]
pub struct TruthErrors {
    /// Per frame: mean L2 distance in NOCS.
    pub spatial: Vec<f64>,
    /// Per frame: mean absolute canonical-time error (None without time).
    pub time: Vec<Option<f64>>,
}

/// Canonicalize every frame of a rendered sequence with its own points (the first `n`, or all)
/// and score against its NOCS labels.
pub fn canonicalize_rendered(
    model: &TPointNet,
    seq: &ObjectSequence,
    n: usize,
) -> (Canonicalized, TruthErrors, Vec<Vec<[f32; 3]>>) {
    let n = n.min(seq.points_per_frame);
    let points: Vec<Vec<[f32; 3]>> =
        (0..seq.frames).map(|f| (0..n).map(|i| seq.point(f, i)).collect()).collect();
    let truth: Vec<Vec<[f32; 3]>> =
        (0..seq.frames).map(|f| (0..n).map(|i| seq.nocs_of(f, i)).collect()).collect();
    let model_times: Vec<f64> = seq.world_time.clone();
    let tnocs = predict(model, &points, &model_times);
    let mut errors = TruthErrors { spatial: Vec::new(), time: Vec::new() };
    for f in 0..seq.frames {
        let spatial = tnocs[f]
            .iter()
            .zip(&truth[f])
            .map(|(p, t)| ((0..3).map(|k| (p[k] - t[k]).powi(2)).sum::<f32>() as f64).sqrt())
            .sum::<f64>()
            / n as f64;
        let time = tnocs[f][0][3].is_finite().then(|| {
            tnocs[f].iter().map(|p| (p[3] as f64 - seq.canonical_time[f]).abs()).sum::<f64>()
                / n as f64
        });
        errors.spatial.push(spatial);
        errors.time.push(time);
    }
    let c = Canonicalized {
        points,
        tnocs,
        times: seq.world_time.clone(),
        model_times,
        resampled: Vec::new(),
    };
    (c, errors, truth)
}

/// What `canonicalize.json` holds.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub frames: usize,
    pub points_per_frame: usize,
    pub times: Vec<f64>,
    /// Mean predicted canonical time per frame.
    pub predicted_time: Vec<Option<f64>>,
    pub resampled_frames: Vec<usize>,
    pub truth: Option<TruthErrors>,
}

/// Write `tnocs.npz`, `frames/frame_XXX.ply` (input points coloured by predicted NOCS),
/// `canonical/frame_XXX.ply` (the predicted NOCS points), `canonicalize.png` and
/// `canonicalize.json` into `out`.
pub fn write_outputs(
    out: &Path,
    c: &Canonicalized,
    truth: Option<(&TruthErrors, &[Vec<[f32; 3]>])>,
) -> Result<Summary> {
    for sub in ["frames", "canonical"] {
        std::fs::create_dir_all(out.join(sub))
            .map_err(|e| Error::io(out.join(sub), "create", e))?;
    }
    let (t, n) = (c.points.len(), c.points[0].len());
    for f in 0..t {
        let xyz: Vec<f32> = c.points[f].iter().flatten().copied().collect();
        let nocs: Vec<f32> = c.tnocs[f].iter().flat_map(|p| [p[0], p[1], p[2]]).collect();
        let rgb: Vec<u8> = c.tnocs[f]
            .iter()
            .flat_map(|p| {
                let k = nocs_color([p[0], p[1], p[2]]);
                [k.0, k.1, k.2]
            })
            .collect();
        write_ply(&out.join("frames").join(format!("frame_{f:03}.ply")), &xyz, Some(&rgb), &[])?;
        write_ply(
            &out.join("canonical").join(format!("frame_{f:03}.ply")),
            &nocs,
            Some(&rgb),
            &[],
        )?;
    }
    let mut z = Npz::new();
    z.insert(
        "points".into(),
        Npy {
            shape: vec![t, n, 3],
            data: NpyData::F32(c.points.iter().flatten().flatten().copied().collect()),
        },
    );
    z.insert(
        "tnocs".into(),
        Npy {
            shape: vec![t, n, 4],
            data: NpyData::F32(c.tnocs.iter().flatten().flatten().copied().collect()),
        },
    );
    z.insert("times".into(), Npy::f64(vec![t], c.times.clone()));
    z.insert("model_times".into(), Npy::f64(vec![t], c.model_times.clone()));
    write_npz(&out.join("tnocs.npz"), &z)?;
    render_picture(&out.join("canonicalize.png"), c, truth.map(|t| t.1))?;
    let summary = Summary {
        frames: t,
        points_per_frame: n,
        times: c.times.clone(),
        predicted_time: c
            .tnocs
            .iter()
            .map(|f| {
                f[0][3].is_finite().then(|| f.iter().map(|p| p[3] as f64).sum::<f64>() / n as f64)
            })
            .collect(),
        resampled_frames: c.resampled.clone(),
        truth: truth.map(|t| t.0.clone()),
    };
    let json = serde_json::to_string_pretty(&summary).expect("summary serializes");
    motionkit_base::fs::write_atomic(&out.join("canonicalize.json"), json.as_bytes())?;
    Ok(summary)
}

fn render_picture(path: &Path, c: &Canonicalized, truth: Option<&[Vec<[f32; 3]>]>) -> Result<()> {
    let all: Vec<[f32; 3]> = c.points.iter().flatten().copied().collect();
    let centre = centre_of(&all, Frame::Sensor);
    let color_of =
        |f: &[[f32; 4]]| f.iter().map(|p| nocs_color([p[0], p[1], p[2]])).collect::<Vec<_>>();
    let frames: Vec<_> = (0..c.points.len())
        .map(|f| {
            render_points(
                &c.points[f],
                &color_of(&c.tnocs[f]),
                Frame::Sensor,
                0.0,
                Some(centre),
                150,
            )
        })
        .collect();
    let predicted: Vec<[f32; 3]> = c.tnocs.iter().flatten().map(|p| [p[0], p[1], p[2]]).collect();
    let colors: Vec<_> = c.tnocs.iter().flat_map(|f| color_of(f)).collect();
    let mut canonical = vec![
        render_points(&predicted, &colors, Frame::Canonical, 35.0, Some([0.0; 3]), 150),
        render_points(&predicted, &colors, Frame::Canonical, 215.0, Some([0.0; 3]), 150),
    ];
    let mut caption = "predicted T-NOCS of all frames, two views".to_string();
    if let Some(truth) = truth {
        let t: Vec<[f32; 3]> = truth.iter().flatten().copied().collect();
        let truth_colors: Vec<_> = t.iter().map(|&p| nocs_color(p)).collect();
        let errors: Vec<_> = predicted
            .iter()
            .zip(&t)
            .map(|(p, q)| {
                error_color(((0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>()).sqrt(), 0.1)
            })
            .collect();
        canonical.push(render_points(
            &t,
            &truth_colors,
            Frame::Canonical,
            35.0,
            Some([0.0; 3]),
            150,
        ));
        canonical.push(render_points(&t, &errors, Frame::Canonical, 35.0, Some([0.0; 3]), 150));
        caption.push_str("; true NOCS; error on the truth (blue 0, red >= 0.1)");
    }
    let picture = tile(&[
        ("input frames coloured by predicted NOCS".to_string(), frames),
        (caption, canonical),
    ]);
    picture.save_png(path)
}
