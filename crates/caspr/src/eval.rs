//! The thesis's CaSPR evaluations (section 3.5) on a rendered dataset's test split: Table 3.1
//! canonicalization, 3.2 reconstruction against the baselines, 3.3 pose, 3.5 label
//! propagation, and the arrow-of-time check. Every number is a median over all test frames
//! (the thesis's choice: outlier shapes make means less informative). [`crate::report`] writes
//! the tables.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result};
use motionkit_core::backend::Device;
use motionkit_data::objects::{DatasetIndex, ObjectSequence, Split};
use serde::Serialize;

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

/// Table 3.1 for one canonicalizer (a TPointNet++ or ablation checkpoint, or a full model's).
pub fn canonicalization(
    checkpoint: &Path,
    test: &TestSet,
    config: &EvalConfig,
    device: &Device,
) -> Result<CanonicalRow> {
    let (model, model_config) = crate::canonicalize::load(checkpoint, device)?;
    let (mut spatial, mut time) = (Vec::new(), Vec::new());
    for seq in &test.sequences {
        let (_, errors, _) = crate::canonicalize::canonicalize_rendered(&model, seq, config.points);
        spatial.extend(errors.spatial);
        time.extend(errors.time.into_iter().flatten());
    }
    Ok(CanonicalRow {
        method: model_config.variant.label().to_string(),
        category: test.category.clone(),
        spatial_err: median(spatial),
        time_err: model_config.variant.regresses_time().then(|| median(time)),
        frames: test.frames(),
        checkpoint: motionkit_base::assets::shown(checkpoint),
        steps: trained_steps(checkpoint),
    })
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

/// Table 3.2 for one model: all frames observed and reconstructed; then the sparse frames
/// observed and every frame reconstructed, scored apart for observed and unobserved frames.
pub fn reconstruction(
    model: &Reconstructor,
    checkpoint: &Path,
    test: &TestSet,
    config: &EvalConfig,
) -> Result<ReconstructionRow> {
    let (mut cd10, mut emd10, mut cd3, mut emd3, mut cd7, mut emd7) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for (k, seq) in test.sequences.iter().enumerate() {
        let seed = config.seed.wrapping_add(k as u64);
        let truth: Vec<Vec<[f32; 3]>> = (0..seq.frames)
            .map(|f| (0..config.points).map(|i| seq.nocs_of(f, i)).collect())
            .collect();
        let all: Vec<usize> = (0..seq.frames).collect();
        for e in reconstruct::score(&model.reconstruct(seq, &all, config.points, seed)?, &truth) {
            cd10.push(e.chamfer_x1000);
            emd10.push(e.emd_x1000);
        }
        let sparse = sparse_frames(seq.frames);
        let scores =
            reconstruct::score(&model.reconstruct(seq, &sparse, config.points, seed)?, &truth);
        for (f, e) in scores.into_iter().enumerate() {
            let (cd, emd) =
                if sparse.contains(&f) { (&mut cd3, &mut emd3) } else { (&mut cd7, &mut emd7) };
            cd.push(e.chamfer_x1000);
            emd.push(e.emd_x1000);
        }
    }
    Ok(ReconstructionRow {
        method: model.label().to_string(),
        category: test.category.clone(),
        cd_10obs: median(cd10),
        emd_10obs: median(emd10),
        cd_3obs: median(cd3),
        emd_3obs: median(emd3),
        cd_7unobs: median(cd7),
        emd_7unobs: median(emd7),
        sequences: test.sequences.len(),
        points: config.points,
        checkpoint: motionkit_base::assets::shown(checkpoint),
        steps: trained_steps(checkpoint),
    })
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

fn pose_row(
    method: &str,
    test: &TestSet,
    errors: Vec<crate::pose::PoseErrors>,
    failed: usize,
) -> PoseRow {
    PoseRow {
        method: method.to_string(),
        category: test.category.clone(),
        trans_err: median(errors.iter().map(|e| e.translation).collect()),
        rot_err_degrees: median(errors.iter().map(|e| e.rotation_degrees).collect()),
        point_err: median(errors.iter().map(|e| e.point).collect()),
        frames: errors.len() + failed,
        failed,
    }
}

/// Table 3.3: RANSAC + Umeyama on predicted T-NOCS, and multi-start ICP on the true canonical
/// points.
pub fn pose(model: &TPointNet, test: &TestSet, config: &EvalConfig) -> Vec<PoseRow> {
    let (mut ours, mut icp) = ((Vec::new(), 0), (Vec::new(), 0));
    for (k, seq) in test.sequences.iter().enumerate() {
        let (e, f) = crate::pose::pose_rendered(
            model,
            seq,
            config.points,
            config.seed.wrapping_add(k as u64),
        );
        ours.0.extend(e);
        ours.1 += f;
        let (e, f) = crate::pose::icp_rendered(seq, config.points);
        icp.0.extend(e);
        icp.1 += f;
    }
    vec![
        pose_row("CaSPR (T-NOCS + RANSAC)", test, ours.0, ours.1),
        pose_row("ICP on true canonical points", test, icp.0, icp.1),
    ]
}

/// A row of Table 3.5.
#[derive(Clone, Debug, Serialize)]
pub struct PropagationRow {
    pub task: String,
    pub category: String,
    /// Median over frames of the fraction of points labelled correctly.
    pub total_acc: f64,
    /// Median over frames of the fraction of labelled points labelled correctly.
    pub known_acc: f64,
    pub frames: usize,
}

/// Table 3.5, temporal propagation: the true part labels of each sequence's first frame
/// carried to its later frames.
pub fn temporal_propagation(
    model: &TPointNet,
    test: &TestSet,
    config: &EvalConfig,
) -> PropagationRow {
    let (mut total, mut known) = (Vec::new(), Vec::new());
    for seq in &test.sequences {
        let p = crate::propagate::propagate_rendered(model, seq, config.points);
        for a in &p.accuracy[1..] {
            total.push(a.accuracy);
            known.push(if a.unknown < 1.0 { a.accuracy / (1.0 - a.unknown) } else { f64::NAN });
        }
    }
    PropagationRow {
        task: "Temporal propagation".to_string(),
        category: test.category.clone(),
        frames: total.len(),
        total_acc: median(total),
        known_acc: median(known),
    }
}

/// Table 3.5, instance propagation (chairs only, where [`crate::parts`] gives parts that mean
/// the same across objects): a seeded third of the test sequences are sources, whose first
/// frame carries its true parts; each other sequence (a target) takes labels from the next
/// source of a *different* object through predicted T-NOCS. Medians over all target frames.
/// `None` for other categories or when the split holds fewer than two objects.
pub fn instance_propagation(
    model: &TPointNet,
    test: &TestSet,
    config: &EvalConfig,
) -> Option<InstancePropagation> {
    if !test.category.eq_ignore_ascii_case("chairs") || test.sequences.len() < 2 {
        return None;
    }
    let canonical: Vec<Canonical> = test
        .sequences
        .iter()
        .map(|seq| {
            let (c, _, truth) =
                crate::canonicalize::canonicalize_rendered(model, seq, config.points);
            let xyz = c.tnocs.iter().map(|f| f.iter().map(|p| [p[0], p[1], p[2]]).collect());
            Canonical { predicted: xyz.collect(), truth }
        })
        .collect();
    instance_propagation_of(test, &canonical, config.seed)
}

/// One sequence's canonical coordinates `[T][N]`: predicted and true.
pub struct Canonical {
    pub predicted: Vec<Vec<[f32; 3]>>,
    pub truth: Vec<Vec<[f32; 3]>>,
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
            known.push(if a.unknown < 1.0 { a.accuracy / (1.0 - a.unknown) } else { f64::NAN });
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
    let row = PropagationRow {
        task: "Instance propagation".to_string(),
        category: test.category.clone(),
        frames: total.len(),
        total_acc: median(total),
        known_acc: median(known),
    };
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

pub fn arrow_of_time(
    model: &crate::model::Caspr,
    test: &TestSet,
    config: &EvalConfig,
) -> Result<ArrowOfTime> {
    let (mut cdf, mut emdf, mut cdr, mut emdr) = (vec![], vec![], vec![], vec![]);
    for (k, seq) in test.sequences.iter().enumerate() {
        let seed = config.seed.wrapping_add(k as u64);
        let n = config.points;
        for reversed in [false, true] {
            let order: Vec<usize> =
                if reversed { (0..seq.frames).rev().collect() } else { (0..seq.frames).collect() };
            let raw: Vec<Vec<[f32; 3]>> =
                order.iter().map(|&f| (0..n).map(|i| seq.point(f, i)).collect()).collect();
            let truth: Vec<Vec<[f32; 3]>> =
                order.iter().map(|&f| (0..n).map(|i| seq.nocs_of(f, i)).collect()).collect();
            let rec = reconstruct::reconstruct(
                model,
                &raw,
                &seq.world_time,
                &seq.canonical_time,
                n,
                seed,
            )?;
            let (cd, emd) = if reversed { (&mut cdr, &mut emdr) } else { (&mut cdf, &mut emdf) };
            for e in reconstruct::score(&rec, &truth) {
                cd.push(e.chamfer_x1000);
                emd.push(e.emd_x1000);
            }
        }
    }
    Ok(ArrowOfTime {
        cd_forward: median(cdf),
        emd_forward: median(emdf),
        cd_reversed: median(cdr),
        emd_reversed: median(emdr),
        sequences: test.sequences.len(),
    })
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

pub fn deforming(
    model: &crate::model::Caspr,
    checkpoint: &Path,
    test: &TestSet,
    config: &EvalConfig,
) -> Result<DeformRow> {
    use motionkit_geometry::kdtree::KdTree;
    let (mut cd, mut emd, mut d1, mut d10) = (vec![], vec![], vec![], vec![]);
    let n = config.points;
    for (k, seq) in test.sequences.iter().enumerate() {
        let seed = config.seed.wrapping_add(k as u64);
        let truth: Vec<Vec<[f32; 3]>> =
            (0..seq.frames).map(|f| (0..n).map(|i| seq.nocs_of(f, i)).collect()).collect();
        let raw: Vec<Vec<[f32; 3]>> =
            (0..seq.frames).map(|f| (0..n).map(|i| seq.point(f, i)).collect()).collect();
        let rec =
            reconstruct::reconstruct(model, &raw, &seq.world_time, &seq.canonical_time, n, seed)?;
        for e in reconstruct::score(&rec, &truth) {
            cd.push(e.chamfer_x1000);
            emd.push(e.emd_x1000);
        }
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
        d1.push(s1 / n as f64);
        d10.push(s10 / n as f64);
    }
    Ok(DeformRow {
        method: "CaSPR".to_string(),
        category: test.category.clone(),
        cd: median(cd),
        emd: median(emd),
        dist_t1: median(d1),
        dist_t10: median(d10),
        sequences: test.sequences.len(),
        checkpoint: motionkit_base::assets::shown(checkpoint),
        steps: trained_steps(checkpoint),
    })
}
