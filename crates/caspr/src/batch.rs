//! Batches of rendered sequences for training and evaluation (the reference's
//! `DynamicPCLDataset`): each item is a sequence with `frames` of its frames (sorted, chosen at
//! random: non-uniform steps) and `points` points per frame, drawn without replacement (with
//! replacement when a frame stores fewer).

use std::path::Path;

use motionkit_base::{Error, Result, Rng};
use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_data::objects::render::draw_indices;
use motionkit_data::objects::{DatasetIndex, ObjectSequence, Split};

use crate::tpointnet::SequenceBatch;

/// The sequences of one split, in memory.
pub struct Sequences {
    pub items: Vec<ObjectSequence>,
}

/// How frames and points are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sampling {
    pub frames: usize,
    pub points: usize,
}

/// One batch item: a sequence (index into [`Sequences::items`]) and the frames it takes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pick {
    pub sequence: usize,
    pub frames: Vec<usize>,
}

/// A batch and its T-NOCS targets.
pub struct LabelledBatch {
    pub input: SequenceBatch,
    /// `[B * T * N * 4]`: NOCS xyz and canonical time.
    pub tnocs: Vec<f32>,
    /// Which sequence and frames each item took.
    pub picks: Vec<Pick>,
}

impl LabelledBatch {
    /// Targets as `[B, T * N, width]` (width 3 drops time).
    pub fn targets(&self, width: usize, device: &Device) -> Tensor<3> {
        let b = self.input.batch;
        let tn = self.input.frames * self.input.points;
        let all = tensor(self.tnocs.clone(), [b, tn, 4], device);
        if width == 4 { all } else { all.slice([0..b, 0..tn, 0..width]) }
    }
}

impl LabelledBatch {
    /// Each item's canonical frame times `[B][T]`.
    pub fn canonical_times(&self, sequences: &Sequences) -> Vec<Vec<f64>> {
        self.picks
            .iter()
            .map(|p| {
                let seq = &sequences.items[p.sequence];
                p.frames.iter().map(|&f| seq.canonical_time[f]).collect()
            })
            .collect()
    }

    /// The true NOCS xyz of the first `m` points of every frame: `[B * T * m * 3]`.
    pub fn frame_nocs(&self, m: usize) -> Vec<f32> {
        let (frames, n) = (self.input.batch * self.input.frames, self.input.points);
        let m = m.min(n);
        let mut nocs = Vec::with_capacity(frames * m * 3);
        for frame in 0..frames {
            for i in 0..m {
                let at = (frame * n + i) * 4;
                nocs.extend_from_slice(&self.tnocs[at..at + 3]);
            }
        }
        nocs
    }
}

impl Sequences {
    /// Read every sequence of `split` in the dataset directory `dir`.
    pub fn load(dir: &Path, split: Split) -> Result<Sequences> {
        let index = DatasetIndex::read(dir)?;
        let mut items = Vec::new();
        for (path, k) in index.files(dir, split) {
            items.push(ObjectSequence::read(&path, k)?);
        }
        if items.is_empty() {
            return Err(Error::invalid(dir.display(), format!("no {} sequences", split.dir())));
        }
        Ok(Sequences { items })
    }

    /// Check every sequence has at least `frames` frames.
    pub fn check(&self, sampling: Sampling, at: &str) -> Result<()> {
        if let Some(s) = self.items.iter().find(|s| s.frames < sampling.frames) {
            return Err(Error::invalid(
                at,
                format!(
                    "sequence {} of '{}' has {} frames, fewer than the {} asked for",
                    s.sequence, s.object_id, s.frames, sampling.frames
                ),
            ));
        }
        Ok(())
    }

    /// A training batch: `batch` sequences at random, each with random frames and points.
    pub fn sample(&self, batch: usize, sampling: Sampling, rng: &mut Rng) -> LabelledBatch {
        let picks: Vec<Pick> = (0..batch)
            .map(|_| {
                let s = rng.int(0, self.items.len() as i64 - 1) as usize;
                let mut frames: Vec<usize> = (0..self.items[s].frames).collect();
                rng.shuffle(&mut frames);
                frames.truncate(sampling.frames);
                frames.sort_unstable();
                Pick { sequence: s, frames }
            })
            .collect();
        self.assemble(&picks, sampling.points, rng)
    }

    /// Fixed items, with points drawn from `rng`.
    pub fn assemble(&self, picks: &[Pick], points: usize, rng: &mut Rng) -> LabelledBatch {
        let frames = picks[0].frames.len();
        let mut xyz = Vec::with_capacity(picks.len() * frames * points * 3);
        let mut time = Vec::with_capacity(picks.len() * frames);
        let mut tnocs = Vec::with_capacity(picks.len() * frames * points * 4);
        for pick in picks {
            let seq = &self.items[pick.sequence];
            for &f in &pick.frames {
                let order = draw_indices(seq.points_per_frame, points, rng);
                for &i in &order {
                    xyz.extend_from_slice(&seq.point(f, i));
                    tnocs.extend_from_slice(&seq.nocs_of(f, i));
                    tnocs.push(seq.canonical_time[f] as f32);
                }
                time.push(seq.world_time[f] as f32);
            }
        }
        LabelledBatch {
            input: SequenceBatch { batch: picks.len(), frames, points, xyz, time },
            tnocs,
            picks: picks.to_vec(),
        }
    }
}
