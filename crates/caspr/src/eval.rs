//! The thesis's CaSPR evaluations (section 3.5) on a rendered dataset's test split: Table 3.1
//! canonicalization, 3.2 reconstruction against the baselines, 3.3 pose, 3.5 label
//! propagation, and the arrow-of-time check. Every number is a median over all test frames
//! (the thesis's choice: outlier shapes make means less informative). [`crate::report`] writes
//! the tables.
//!
//! Each evaluation is split in two: a per-sequence measurement (`*_frames`: the values of each
//! frame that a table takes its medians over) and a row built from the measurements of every
//! sequence. [`crate::tally`] keeps the measurements, so the sequences can be measured in
//! shards (`caspr eval --shard I/N`) and the tables made from all of them.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result};
use motionkit_core::backend::Device;
use motionkit_data::objects::{DatasetIndex, ObjectSequence, Split};
use serde::{Deserialize, Deserializer, Serialize};

use crate::baselines::{atlas, pointflow};
use crate::batch::Sequences;
use crate::reconstruct::{self, Reconstruction};
use crate::tpointnet::TPointNet;

/// What to evaluate on and how much.
#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub data: PathBuf,
    pub split: Split,
    /// Points per frame given to the models and reconstructed (the dataset's frames hold
    /// this many or more).
    pub points: usize,
    /// Evaluate at most this many sequences (evenly spread over the split).
    pub max_sequences: Option<usize>,
    pub seed: u64,
}

/// The median of `v` (NaN when empty).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| !x.is_nan());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// The evaluated sequences and the dataset's category.
pub struct TestSet {
    pub category: String,
    /// A deforming set (Table 3.4): full clouds, corresponding by index.
    pub deforming: bool,
    pub sequences: Vec<ObjectSequence>,
}

impl TestSet {
    pub fn load(config: &EvalConfig) -> Result<TestSet> {
        let index = DatasetIndex::read(&config.data)?;
        let mut sequences = Sequences::load(&config.data, config.split)?.items;
        if let Some(m) = config.max_sequences {
            let n = sequences.len();
            if m < n {
                let keep: Vec<usize> = (0..m).map(|i| i * n / m).collect();
                sequences = keep.into_iter().map(|i| sequences[i].clone()).collect();
            }
        }
        if let Some(s) = sequences.iter().find(|s| s.points_per_frame < config.points) {
            return Err(Error::invalid(
                config.data.display(),
                format!(
                    "sequence {} of '{}' stores {} points per frame, fewer than --points {}",
                    s.sequence, s.object_id, s.points_per_frame, config.points
                ),
            ));
        }
        Ok(TestSet {
            category: index.category.name().to_string(),
            deforming: index.deform.is_some(),
            sequences,
        })
    }

    pub fn frames(&self) -> usize {
        self.sequences.iter().map(|s| s.frames).sum()
    }
}

/// What a table row says of its model: the method label, the checkpoint as shown in written
/// files, its optimizer steps and (Table 3.1 only) whether it regresses canonical time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub method: String,
    pub checkpoint: String,
    pub steps: Option<usize>,
    #[serde(default)]
    pub regresses_time: bool,
}

impl ModelInfo {
    pub fn of(method: &str, checkpoint: &Path) -> ModelInfo {
        ModelInfo {
            method: method.to_string(),
            checkpoint: motionkit_base::assets::shown(checkpoint),
            steps: trained_steps(checkpoint),
            regresses_time: false,
        }
    }
}

/// A JSON `null` (what serde_json writes for NaN) read back as NaN.
fn nan_from_null<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// [`nan_from_null`] for every value of a list.
fn nans_from_nulls<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Vec<f64>, D::Error> {
    let values = Vec::<Option<f64>>::deserialize(d)?;
    Ok(values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

/// Every value of one field over the sequences' measurements, in sequence order.
fn gather<T>(tallies: &[&T], field: impl Fn(&T) -> &Vec<f64>) -> Vec<f64> {
    tallies.iter().flat_map(|t| field(t).iter().copied()).collect()
}

/// Table 3.1 on one sequence: each frame's spatial error and, where the variant regresses
/// it, its time error.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct CanonicalFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub spatial: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub time: Vec<f64>,
}

impl CanonicalFrames {
    fn of(errors: crate::canonicalize::TruthErrors) -> CanonicalFrames {
        CanonicalFrames {
            spatial: errors.spatial,
            time: errors.time.into_iter().flatten().collect(),
        }
    }
}

pub fn canonical_frames(model: &TPointNet, seq: &ObjectSequence, points: usize) -> CanonicalFrames {
    CanonicalFrames::of(crate::canonicalize::canonicalize_rendered(model, seq, points).1)
}

/// What the first canonicalizer gives on one sequence, from one canonicalization: its Table
/// 3.1 errors, Table 3.3 (beside the ICP baseline), Table 3.5's temporal row, and the
/// coordinates instance propagation carries labels through.
pub struct FirstCanonicalizer {
    pub canonical: CanonicalFrames,
    pub pose: SequencePose,
    pub temporal: AccuracyFrames,
    pub coordinates: Canonical,
}

pub fn first_canonicalizer_frames(
    model: &TPointNet,
    seq: &ObjectSequence,
    points: usize,
    seed: u64,
) -> FirstCanonicalizer {
    let (c, errors, truth) = crate::canonicalize::canonicalize_rendered(model, seq, points);
    let pose = SequencePose {
        ours: PoseFrames::of(crate::pose::pose_canonicalized(&c, &truth, seq, seed)),
        icp: PoseFrames::of(crate::pose::icp_rendered(seq, points)),
    };
    let coordinates = Canonical::of(&c, truth);
    let p = crate::propagate::propagate_canonicalized(c, seq);
    let temporal = AccuracyFrames {
        total: p.accuracy[1..].iter().map(|a| a.accuracy).collect(),
        known: p.accuracy[1..].iter().map(known_accuracy).collect(),
    };
    FirstCanonicalizer { canonical: CanonicalFrames::of(errors), pose, temporal, coordinates }
}

/// A row of Table 3.1.
#[derive(Clone, Debug, Serialize)]
pub struct CanonicalRow {
    pub method: String,
    pub category: String,
    pub spatial_err: f64,
    /// None for the variants that do not regress time.
    pub time_err: Option<f64>,
    pub frames: usize,
    pub checkpoint: String,
    pub steps: Option<usize>,
}

/// Table 3.1 for one canonicalizer from its measurements of every sequence (`frames` frames
/// in all).
pub fn canonical_row(
    model: &ModelInfo,
    category: &str,
    frames: usize,
    tallies: &[&CanonicalFrames],
) -> CanonicalRow {
    CanonicalRow {
        method: model.method.clone(),
        category: category.to_string(),
        spatial_err: median(gather(tallies, |t| &t.spatial)),
        time_err: model.regresses_time.then(|| median(gather(tallies, |t| &t.time))),
        frames,
        checkpoint: model.checkpoint.clone(),
        steps: model.steps,
    }
}

/// A canonicalizer checkpoint and what its rows say of it.
pub fn load_canonicalizer(checkpoint: &Path, device: &Device) -> Result<(TPointNet, ModelInfo)> {
    let (model, config) = crate::canonicalize::load(checkpoint, device)?;
    let mut info = ModelInfo::of(config.variant.label(), checkpoint);
    info.regresses_time = config.variant.regresses_time();
    Ok((model, info))
}

/// Optimizer steps of a checkpoint: from its training state, else the last row of its
/// `loss.csv` (what a shipped checkpoint keeps).
pub fn trained_steps(checkpoint: &Path) -> Option<usize> {
    if let Ok(text) = std::fs::read_to_string(checkpoint.join("train").join("state.json")) {
        let value: serde_json::Value = serde_json::from_str(&text).ok()?;
        return value["step"].as_u64().map(|s| s as usize);
    }
    let text = std::fs::read_to_string(checkpoint.join("loss.csv")).ok()?;
    text.lines().last()?.split(',').next()?.parse().ok()
}

/// A reconstruction model of Table 3.2.
pub enum Reconstructor {
    Caspr(Box<crate::model::Caspr>),
    Atlas(Box<atlas::CasprAtlas>),
    PointFlow(Box<pointflow::PointFlow>),
}

impl Reconstructor {
    pub fn label(&self) -> &'static str {
        match self {
            Reconstructor::Caspr(_) => "CaSPR",
            Reconstructor::Atlas(_) => "CaSPR-Atlas",
            Reconstructor::PointFlow(_) => "PointFlow-style",
        }
    }

    /// Reconstruct the frames `observed` of `seq` (their first `points` points) at every
    /// frame's canonical time.
    pub fn reconstruct(
        &self,
        seq: &ObjectSequence,
        observed: &[usize],
        points: usize,
        seed: u64,
    ) -> Result<Reconstruction> {
        let frame_points = |f: usize, nocs: bool| -> Vec<[f32; 3]> {
            (0..points).map(|i| if nocs { seq.nocs_of(f, i) } else { seq.point(f, i) }).collect()
        };
        let raw: Vec<Vec<[f32; 3]>> = observed.iter().map(|&f| frame_points(f, false)).collect();
        let world: Vec<f64> = observed.iter().map(|&f| seq.world_time[f]).collect();
        let times = &seq.canonical_time;
        match self {
            Reconstructor::Caspr(m) => {
                reconstruct::reconstruct(m, &raw, &world, times, points, seed)
            }
            Reconstructor::Atlas(m) => atlas::reconstruct(m, &raw, &world, times, points, seed),
            Reconstructor::PointFlow(m) => {
                let canonical: Vec<Vec<[f32; 3]>> =
                    observed.iter().map(|&f| frame_points(f, true)).collect();
                let at: Vec<f64> = observed.iter().map(|&f| seq.canonical_time[f]).collect();
                pointflow::reconstruct(m, &canonical, &at, times, points, seed)
            }
        }
    }
}

/// Load the model of `kind` from `dir`.
pub fn load_reconstructor(kind: &str, dir: &Path, device: &Device) -> Result<Reconstructor> {
    Ok(match kind {
        "caspr" => Reconstructor::Caspr(Box::new(reconstruct::load(dir, device)?.0)),
        "atlas" => Reconstructor::Atlas(Box::new(atlas::load(dir, device)?)),
        "pointflow" => Reconstructor::PointFlow(Box::new(pointflow::load(dir, device)?)),
        other => return Err(Error::invalid("reconstructor", format!("unknown kind '{other}'"))),
    })
}

/// A row of Table 3.2 (x 1000, medians over test frames).
#[derive(Clone, Debug, Serialize)]
pub struct ReconstructionRow {
    pub method: String,
    pub category: String,
    pub cd_10obs: f64,
    pub emd_10obs: f64,
    pub cd_3obs: f64,
    pub emd_3obs: f64,
    pub cd_7unobs: f64,
    pub emd_7unobs: f64,
    pub sequences: usize,
    pub points: usize,
    pub checkpoint: String,
    pub steps: Option<usize>,
}

/// The observed frames of the split setting (the reference's 0, 5, 9 of 10).
/// Shorter sequences observe what they have of these.
pub fn sparse_frames(frames: usize) -> Vec<usize> {
    let mut f = vec![0, frames / 2, frames.saturating_sub(1)];
    f.dedup();
    f
}

/// Table 3.2 on one sequence: each frame's Chamfer and EMD (x 1000) with all frames observed;
/// then with the sparse frames observed, apart for the observed and the unobserved frames.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ReconstructionFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd_10obs: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd_10obs: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd_3obs: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd_3obs: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd_7unobs: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd_7unobs: Vec<f64>,
}

/// The true canonical points `[T][points]` of a sequence.
fn true_frames(seq: &ObjectSequence, points: usize) -> Vec<Vec<[f32; 3]>> {
    (0..seq.frames).map(|f| (0..points).map(|i| seq.nocs_of(f, i)).collect()).collect()
}

/// The observed points `[T][points]` of a sequence.
fn raw_frames(seq: &ObjectSequence, points: usize) -> Vec<Vec<[f32; 3]>> {
    (0..seq.frames).map(|f| (0..points).map(|i| seq.point(f, i)).collect()).collect()
}

pub fn reconstruction_frames(
    model: &Reconstructor,
    seq: &ObjectSequence,
    points: usize,
    seed: u64,
) -> Result<ReconstructionFrames> {
    let mut t = ReconstructionFrames::default();
    let truth = true_frames(seq, points);
    let all: Vec<usize> = (0..seq.frames).collect();
    for e in reconstruct::score(&model.reconstruct(seq, &all, points, seed)?, &truth) {
        t.cd_10obs.push(e.chamfer_x1000);
        t.emd_10obs.push(e.emd_x1000);
    }
    let sparse = sparse_frames(seq.frames);
    let scores = reconstruct::score(&model.reconstruct(seq, &sparse, points, seed)?, &truth);
    for (f, e) in scores.into_iter().enumerate() {
        let (cd, emd) = if sparse.contains(&f) {
            (&mut t.cd_3obs, &mut t.emd_3obs)
        } else {
            (&mut t.cd_7unobs, &mut t.emd_7unobs)
        };
        cd.push(e.chamfer_x1000);
        emd.push(e.emd_x1000);
    }
    Ok(t)
}

/// Table 3.2 for one model from its measurements of every sequence.
pub fn reconstruction_row(
    model: &ModelInfo,
    category: &str,
    points: usize,
    tallies: &[&ReconstructionFrames],
) -> ReconstructionRow {
    ReconstructionRow {
        method: model.method.clone(),
        category: category.to_string(),
        cd_10obs: median(gather(tallies, |t| &t.cd_10obs)),
        emd_10obs: median(gather(tallies, |t| &t.emd_10obs)),
        cd_3obs: median(gather(tallies, |t| &t.cd_3obs)),
        emd_3obs: median(gather(tallies, |t| &t.emd_3obs)),
        cd_7unobs: median(gather(tallies, |t| &t.cd_7unobs)),
        emd_7unobs: median(gather(tallies, |t| &t.emd_7unobs)),
        sequences: tallies.len(),
        points,
        checkpoint: model.checkpoint.clone(),
        steps: model.steps,
    }
}

/// A row of Table 3.3 (medians over test frames).
#[derive(Clone, Debug, Serialize)]
pub struct PoseRow {
    pub method: String,
    pub category: String,
    pub trans_err: f64,
    pub rot_err_degrees: f64,
    pub point_err: f64,
    pub frames: usize,
    /// Frames without a fit.
    pub failed: usize,
}

/// One method's Table 3.3 errors on one sequence's frames, and its frames without a fit.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct PoseFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub translation: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub rotation_degrees: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub point: Vec<f64>,
    pub failed: usize,
}

impl PoseFrames {
    fn of((errors, failed): (Vec<crate::pose::PoseErrors>, usize)) -> PoseFrames {
        PoseFrames {
            translation: errors.iter().map(|e| e.translation).collect(),
            rotation_degrees: errors.iter().map(|e| e.rotation_degrees).collect(),
            point: errors.iter().map(|e| e.point).collect(),
            failed,
        }
    }
}

/// Table 3.3 on one sequence: RANSAC + Umeyama on predicted T-NOCS (`ours`), and
/// multi-start ICP on the true canonical points.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SequencePose {
    pub ours: PoseFrames,
    pub icp: PoseFrames,
}

fn pose_row(method: &str, category: &str, tallies: &[&PoseFrames]) -> PoseRow {
    let translation = gather(tallies, |t| &t.translation);
    let failed: usize = tallies.iter().map(|t| t.failed).sum();
    PoseRow {
        method: method.to_string(),
        category: category.to_string(),
        frames: translation.len() + failed,
        trans_err: median(translation),
        rot_err_degrees: median(gather(tallies, |t| &t.rotation_degrees)),
        point_err: median(gather(tallies, |t| &t.point)),
        failed,
    }
}

/// Table 3.3 from the measurements of every sequence.
pub fn pose_rows(category: &str, tallies: &[&SequencePose]) -> Vec<PoseRow> {
    let ours: Vec<&PoseFrames> = tallies.iter().map(|t| &t.ours).collect();
    let icp: Vec<&PoseFrames> = tallies.iter().map(|t| &t.icp).collect();
    vec![
        pose_row("CaSPR (T-NOCS + RANSAC)", category, &ours),
        pose_row("ICP on true canonical points", category, &icp),
    ]
}

/// A row of Table 3.5.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PropagationRow {
    pub task: String,
    pub category: String,
    /// Median over frames of the fraction of points labelled correctly.
    #[serde(deserialize_with = "nan_from_null")]
    pub total_acc: f64,
    /// Median over frames of the fraction of labelled points labelled correctly.
    #[serde(deserialize_with = "nan_from_null")]
    pub known_acc: f64,
    pub frames: usize,
}

/// Label accuracy of each later frame: of all points and of the points given a label.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct AccuracyFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub total: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub known: Vec<f64>,
}

/// The accuracy over the points given a label (NaN where none was).
fn known_accuracy(a: &crate::propagate::FrameAccuracy) -> f64 {
    if a.unknown < 1.0 { a.accuracy / (1.0 - a.unknown) } else { f64::NAN }
}

/// A Table 3.5 row from the measurements of every sequence.
pub fn propagation_row(task: &str, category: &str, tallies: &[&AccuracyFrames]) -> PropagationRow {
    let total = gather(tallies, |t| &t.total);
    PropagationRow {
        task: task.to_string(),
        category: category.to_string(),
        frames: total.len(),
        total_acc: median(total),
        known_acc: median(gather(tallies, |t| &t.known)),
    }
}

/// Table 3.5, instance propagation (chairs only, where [`crate::parts`] gives parts that mean
/// the same across objects): a seeded third of the test sequences are sources, whose first
/// frame carries its true parts; each other sequence (a target) takes labels from the next
/// source of a *different* object through predicted T-NOCS. Medians over all target frames.
/// `None` for other categories or when the split holds fewer than two objects. `known[k]`
/// holds the canonicalization of sequence `k` where the caller has made it already; the others
/// are made here.
pub fn instance_propagation(
    model: &TPointNet,
    test: &TestSet,
    config: &EvalConfig,
    known: Vec<Option<Canonical>>,
) -> Option<InstancePropagation> {
    if !test.category.eq_ignore_ascii_case("chairs") || test.sequences.len() < 2 {
        return None;
    }
    let canonical: Vec<Canonical> = (test.sequences.iter().zip(known))
        .map(|(seq, known)| {
            known.unwrap_or_else(|| {
                let (c, _, truth) =
                    crate::canonicalize::canonicalize_rendered(model, seq, config.points);
                Canonical::of(&c, truth)
            })
        })
        .collect();
    instance_propagation_of(test, &canonical, config.seed)
}

/// One sequence's canonical coordinates `[T][N]`: predicted and true.
pub struct Canonical {
    pub predicted: Vec<Vec<[f32; 3]>>,
    pub truth: Vec<Vec<[f32; 3]>>,
}

impl Canonical {
    /// The predicted T-NOCS of `c` (without time) beside the true NOCS of its points.
    pub fn of(c: &crate::canonicalize::Canonicalized, truth: Vec<Vec<[f32; 3]>>) -> Canonical {
        let xyz = c.tnocs.iter().map(|f| f.iter().map(|p| [p[0], p[1], p[2]]).collect());
        Canonical { predicted: xyz.collect(), truth }
    }
}

/// Table 3.5's instance row and its first target, for a picture.
pub struct InstancePropagation {
    pub row: PropagationRow,
    pub example: PropagationExample,
}

/// One source frame and one target sequence, in true NOCS, with their labels.
pub struct PropagationExample {
    pub source_object: String,
    pub target_object: String,
    pub source_points: Vec<[f32; 3]>,
    pub source_labels: Vec<u8>,
    pub target_points: Vec<Vec<[f32; 3]>>,
    pub propagated: Vec<Vec<crate::propagate::Label>>,
    pub target_truth: Vec<Vec<u8>>,
}

/// [`instance_propagation`] from given canonical coordinates, one per test sequence.
pub fn instance_propagation_of(
    test: &TestSet,
    canonical: &[Canonical],
    seed: u64,
) -> Option<InstancePropagation> {
    use crate::parts::ChairPartRule;
    use crate::propagate::{accuracy, propagate_from};
    let mut rules = std::collections::BTreeMap::new();
    for seq in &test.sequences {
        if rules.contains_key(&seq.object_id) {
            continue;
        }
        let all: Vec<[f32; 3]> = test
            .sequences
            .iter()
            .filter(|s| s.object_id == seq.object_id)
            .flat_map(|s| s.nocs.chunks_exact(3).map(|p| [p[0], p[1], p[2]]))
            .collect();
        rules.insert(seq.object_id.clone(), ChairPartRule::fit(&all));
    }
    let mut order: Vec<usize> = (0..test.sequences.len()).collect();
    motionkit_base::rng::Rng::new(seed ^ 0x35).shuffle(&mut order);
    let (sources, targets) = order.split_at((order.len() / 3).max(1));
    let (mut total, mut known, mut example) = (Vec::new(), Vec::new(), None);
    for (k, &t) in targets.iter().enumerate() {
        let target = &test.sequences[t];
        let source = (0..sources.len())
            .map(|j| sources[(k + j) % sources.len()])
            .find(|&s| test.sequences[s].object_id != target.object_id);
        let (Some(s), Some(Some(rule_t))) = (source, rules.get(&target.object_id)) else {
            continue;
        };
        let Some(Some(rule_s)) = rules.get(&test.sequences[s].object_id) else { continue };
        let source_labels: Vec<u8> =
            canonical[s].truth[0].iter().map(|&p| rule_s.label(p) as u8).collect();
        let labels =
            propagate_from(&canonical[s].predicted[0], &source_labels, &canonical[t].predicted);
        let truth: Vec<Vec<u8>> = canonical[t]
            .truth
            .iter()
            .map(|f| f.iter().map(|&p| rule_t.label(p) as u8).collect())
            .collect();
        for a in accuracy(&labels, &truth) {
            total.push(a.accuracy);
            known.push(known_accuracy(&a));
        }
        example.get_or_insert_with(|| PropagationExample {
            source_object: test.sequences[s].object_id.clone(),
            target_object: target.object_id.clone(),
            source_points: canonical[s].truth[0].clone(),
            source_labels,
            target_points: canonical[t].truth.clone(),
            propagated: labels,
            target_truth: truth,
        });
    }
    let frames = AccuracyFrames { total, known };
    let row = propagation_row("Instance propagation", &test.category, &[&frames]);
    example.map(|example| InstancePropagation { row, example })
}

/// The arrow of time: CaSPR's reconstruction of the test sequences played forward and
/// backward (frames in reverse order at the same timestamps), all frames observed.
#[derive(Clone, Debug, Serialize)]
pub struct ArrowOfTime {
    pub cd_forward: f64,
    pub emd_forward: f64,
    pub cd_reversed: f64,
    pub emd_reversed: f64,
    pub sequences: usize,
}

/// The arrow of time on one sequence: each frame's Chamfer and EMD (x 1000), forward and
/// reversed.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ArrowFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd_forward: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd_forward: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd_reversed: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd_reversed: Vec<f64>,
}

pub fn arrow_frames(
    model: &crate::model::Caspr,
    seq: &ObjectSequence,
    points: usize,
    seed: u64,
) -> Result<ArrowFrames> {
    let mut t = ArrowFrames::default();
    for reversed in [false, true] {
        let order: Vec<usize> =
            if reversed { (0..seq.frames).rev().collect() } else { (0..seq.frames).collect() };
        let raw: Vec<Vec<[f32; 3]>> =
            order.iter().map(|&f| (0..points).map(|i| seq.point(f, i)).collect()).collect();
        let truth: Vec<Vec<[f32; 3]>> =
            order.iter().map(|&f| (0..points).map(|i| seq.nocs_of(f, i)).collect()).collect();
        let times = (&seq.world_time, &seq.canonical_time);
        let rec = reconstruct::reconstruct(model, &raw, times.0, times.1, points, seed)?;
        let (cd, emd) = if reversed {
            (&mut t.cd_reversed, &mut t.emd_reversed)
        } else {
            (&mut t.cd_forward, &mut t.emd_forward)
        };
        for e in reconstruct::score(&rec, &truth) {
            cd.push(e.chamfer_x1000);
            emd.push(e.emd_x1000);
        }
    }
    Ok(t)
}

pub fn arrow_of_time(tallies: &[&ArrowFrames]) -> ArrowOfTime {
    ArrowOfTime {
        cd_forward: median(gather(tallies, |t| &t.cd_forward)),
        emd_forward: median(gather(tallies, |t| &t.emd_forward)),
        cd_reversed: median(gather(tallies, |t| &t.cd_reversed)),
        emd_reversed: median(gather(tallies, |t| &t.emd_reversed)),
        sequences: tallies.len(),
    }
}

/// Table 3.4 (deforming sequences): reconstruction of the observed frames and temporal
/// correspondences. Correspondences, as the thesis: sample at the first frame's time, find
/// each sample's closest true point, flow the *same* base samples to the last frame's time
/// and measure the distance to those true points there; medians over sequences.
#[derive(Clone, Debug, Serialize)]
pub struct DeformRow {
    pub method: String,
    pub category: String,
    pub cd: f64,
    pub emd: f64,
    pub dist_t1: f64,
    pub dist_t10: f64,
    pub sequences: usize,
    pub checkpoint: String,
    pub steps: Option<usize>,
}

/// Table 3.4 on one sequence: each frame's Chamfer and EMD (x 1000), and the mean
/// correspondence distances at the first and the last frame.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct DeformFrames {
    #[serde(deserialize_with = "nans_from_nulls")]
    pub cd: Vec<f64>,
    #[serde(deserialize_with = "nans_from_nulls")]
    pub emd: Vec<f64>,
    #[serde(deserialize_with = "nan_from_null")]
    pub dist_t1: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub dist_t10: f64,
}

pub fn deform_frames(
    model: &crate::model::Caspr,
    seq: &ObjectSequence,
    n: usize,
    seed: u64,
) -> Result<DeformFrames> {
    use motionkit_geometry::kdtree::KdTree;
    let truth = true_frames(seq, n);
    let raw = raw_frames(seq, n);
    let rec = reconstruct::reconstruct(model, &raw, &seq.world_time, &seq.canonical_time, n, seed)?;
    let (cd, emd) = reconstruct::score(&rec, &truth)
        .into_iter()
        .map(|e| (e.chamfer_x1000, e.emd_x1000))
        .unzip();
    let last = seq.frames - 1;
    let ends = [seq.canonical_time[0], seq.canonical_time[last]];
    let traced = reconstruct::reconstruct_with(
        model,
        &raw,
        &seq.world_time,
        &ends,
        n,
        seed,
        reconstruct::Base::Shared,
    )?;
    let first: Vec<[f64; 3]> = truth[0].iter().map(|p| p.map(f64::from)).collect();
    let tree = KdTree::new(&first);
    let dist = |a: [f32; 3], b: [f32; 3]| {
        ((0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f32>() as f64).sqrt()
    };
    let (mut s1, mut s10) = (0.0, 0.0);
    for (p1, p10) in traced.points[0].iter().zip(&traced.points[1]) {
        let (j, _) = tree.nearest(p1.map(f64::from)).expect("a non-empty frame");
        s1 += dist(*p1, truth[0][j]);
        s10 += dist(*p10, truth[last][j]);
    }
    Ok(DeformFrames { cd, emd, dist_t1: s1 / n as f64, dist_t10: s10 / n as f64 })
}

/// Table 3.4 for one model from its measurements of every sequence.
pub fn deform_row(model: &ModelInfo, category: &str, tallies: &[&DeformFrames]) -> DeformRow {
    DeformRow {
        method: model.method.clone(),
        category: category.to_string(),
        cd: median(gather(tallies, |t| &t.cd)),
        emd: median(gather(tallies, |t| &t.emd)),
        dist_t1: median(tallies.iter().map(|t| t.dist_t1).collect()),
        dist_t10: median(tallies.iter().map(|t| t.dist_t10).collect()),
        sequences: tallies.len(),
        checkpoint: model.checkpoint.clone(),
        steps: model.steps,
    }
}
