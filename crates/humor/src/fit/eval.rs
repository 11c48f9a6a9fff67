//! Table 2.2 on held-out motion: the observations are synthesized from the test clips (there
//! is no AMASS here) and fitted with VPoser-t (stages 1-2), MVAE as the motion prior and
//! HuMoR. Inputs: the 43 markers of [`super::markers`] with those below 0.9 m occluded, and
//! the 22 joints with 4 cm Gaussian noise (seeded per window). Positional errors are w.r.t.
//! the input: markers (visible, occluded, all) or joints.
//!
//! Metrics as the reference's `eval_utils`: global joint error (all joints; the legs are
//! knees, ankles and toes), vertex error, contact accuracy, acceleration
//! `|x_{t-1} - 2 x_t + x_{t+1}| * 30^2`, and ground penetration of the toe joints: the
//! frequency of heights below `-tau` averaged over `tau` in 0, 3, ..., 15 cm, and the mean
//! penetration depth (frames above the floor count 0).

use std::path::Path;

use motionkit_base::Shard;
use motionkit_base::progress::Progress;
use motionkit_body::io::Motion;
use motionkit_body::{BodyModel, BodyTensors};
use motionkit_core::backend::Device;
use motionkit_core::rng::Rng;
use motionkit_geometry::rot3::{self, V3};
use serde::{Deserialize, Serialize};

use super::{FitConfig, Observations, PointLayout, Priors, fit};
use crate::Result;
use crate::data::Clip;

/// A method of Table 2.2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitMethod {
    VposerT,
    Mvae,
    /// HuMoR ablations as the motion prior (Table 2.3).
    NoDelta,
    NoContacts,
    NoBodyLoss,
    StandardPrior,
    Humor,
}

impl FitMethod {
    pub fn label(self) -> &'static str {
        match self {
            FitMethod::VposerT => "VPoser-t",
            FitMethod::Mvae => "MVAE",
            FitMethod::NoDelta => "No Delta",
            FitMethod::NoContacts => "No Contacts",
            FitMethod::NoBodyLoss => "No body loss",
            FitMethod::StandardPrior => "Standard Prior",
            FitMethod::Humor => "HuMoR",
        }
    }
}

/// The input of a row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitInput {
    OccKeypoints,
    NoisyJoints,
}

/// One row of `table22.json` (cm, m/s^2, fractions; null where not defined).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Table22Row {
    pub method: FitMethod,
    pub input: FitInput,
    pub vis: Option<f64>,
    pub occ: Option<f64>,
    pub all: Option<f64>,
    pub legs: Option<f64>,
    pub vtx: Option<f64>,
    pub contact: Option<f64>,
    pub accel: Option<f64>,
    pub freq: Option<f64>,
    pub dist: Option<f64>,
}

/// The thesis's rows (Table 2.2).
pub fn thesis_rows() -> Vec<Table22Row> {
    let occ = |method, vis, occ, all, legs, vtx, contact, accel, freq, dist| Table22Row {
        method,
        input: FitInput::OccKeypoints,
        vis: Some(vis),
        occ: Some(occ),
        all: Some(all),
        legs: Some(legs),
        vtx: Some(vtx),
        contact,
        accel: Some(accel),
        freq: Some(freq),
        dist: Some(dist),
    };
    let row = |method, all, legs, vtx, contact, accel, freq, dist| Table22Row {
        method,
        input: FitInput::NoisyJoints,
        vis: None,
        occ: None,
        all: Some(all),
        legs: Some(legs),
        vtx: Some(vtx),
        contact,
        accel: Some(accel),
        freq: Some(freq),
        dist: Some(dist),
    };
    vec![
        occ(FitMethod::VposerT, 0.67, 20.76, 9.22, 21.08, 7.95, None, 5.71, 0.1677, 2.28),
        occ(FitMethod::Mvae, 2.39, 19.15, 9.52, 16.86, 8.90, None, 7.12, 0.0315, 0.30),
        occ(FitMethod::Humor, 1.46, 17.40, 8.24, 15.42, 7.56, Some(0.89), 5.38, 0.0331, 0.26),
        row(FitMethod::VposerT, 3.67, 4.47, 4.98, None, 4.61, 0.0135, 0.07),
        row(FitMethod::Mvae, 2.68, 3.21, 4.42, None, 6.5, 0.0175, 0.11),
        row(FitMethod::Humor, 2.27, 2.61, 3.55, Some(0.97), 5.23, 0.0118, 0.05),
    ]
}

/// Settings of the evaluation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FitEvalConfig {
    /// Frames per window (the reference's AMASS fits use 60).
    pub window: usize,
    /// Windows at most (taken in order from the test clips, not overlapping).
    pub windows: usize,
    /// Standard deviation of the joint noise (m).
    pub noise: f64,
    /// Markers below this height are occluded (m).
    pub occlusion_height: f64,
    pub inputs: Vec<FitInput>,
    pub seed: u64,
    pub fit: FitConfig,
}

impl FitEvalConfig {
    /// The thesis's inputs: 4 cm joint noise, markers occluded below 0.9 m; seed 0.
    pub fn new(window: usize, windows: usize, fit: FitConfig) -> FitEvalConfig {
        FitEvalConfig {
            window,
            windows,
            noise: 0.04,
            occlusion_height: 0.9,
            inputs: vec![FitInput::OccKeypoints, FitInput::NoisyJoints],
            seed: 0,
            fit,
        }
    }
}

/// A test window: the clip it comes from and its first frame.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Window {
    pub clip: String,
    pub start: usize,
}

/// The windows of `clips`, not overlapping, taken round-robin (the first window of every
/// clip, then the second, ...) so that a few windows cover every clip.
pub fn windows(clips: &[Clip], window: usize, count: usize) -> Vec<Window> {
    let mut out = Vec::new();
    let most = clips.iter().map(|c| c.frames() / window.max(1)).max().unwrap_or(0);
    for k in 0..most {
        for c in clips {
            let start = k * window;
            if start + window <= c.frames() && out.len() < count {
                out.push(Window { clip: c.name.clone(), start });
            }
        }
    }
    out
}

/// Noisy joint observations of a window (noise drawn from the seed and the window's id).
pub fn noisy_joints(clip: &Clip, w: &Window, cfg: &FitEvalConfig) -> Observations {
    let mut rng = Rng::for_item(cfg.seed, &format!("noisy_joints:{}:{}", w.clip, w.start));
    let points = clip.joints[w.start..w.start + cfg.window]
        .iter()
        .map(|f| {
            f.iter().map(|p| std::array::from_fn(|k| p[k] + cfg.noise * rng.normal())).collect()
        })
        .collect();
    Observations {
        layout: PointLayout::Joints22,
        fps: crate::data::clip::FPS,
        points,
        confidence: vec![vec![1.0; 22]; cfg.window],
        masked: 0,
    }
}

/// Occluded markers of a window: the 43 markers of the true motion, those below
/// `occlusion_height` unobserved (no noise, as the reference).
pub fn occluded_markers(markers: &[Vec<V3>], cfg: &FitEvalConfig) -> Observations {
    Observations {
        layout: PointLayout::Markers43,
        fps: crate::data::clip::FPS,
        points: markers.to_vec(),
        confidence: markers
            .iter()
            .map(|f| f.iter().map(|p| (p[2] >= cfg.occlusion_height) as u8 as f64).collect())
            .collect(),
        masked: 0,
    }
}

/// Accumulated errors of one method (sums and counts, so that windows add up in any split).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sums {
    pub(super) visible: (f64, f64),
    pub(super) occluded: (f64, f64),
    pub(super) points: (f64, f64),
    pub(super) joints: (f64, f64),
    pub(super) legs: (f64, f64),
    pub(super) vertices: (f64, f64),
    pub(super) contact: (f64, f64),
    pub(super) accel: (f64, f64),
    pub(super) below: Vec<(f64, f64)>,
    pub(super) depth: (f64, f64),
}

impl Sums {
    /// Add another window's (or shard's) sums.
    pub fn add(&mut self, o: &Sums) {
        let pairs = [
            (&mut self.visible, &o.visible),
            (&mut self.occluded, &o.occluded),
            (&mut self.points, &o.points),
            (&mut self.joints, &o.joints),
            (&mut self.legs, &o.legs),
            (&mut self.vertices, &o.vertices),
            (&mut self.contact, &o.contact),
            (&mut self.accel, &o.accel),
            (&mut self.depth, &o.depth),
        ];
        for (a, b) in pairs {
            a.0 += b.0;
            a.1 += b.1;
        }
        if self.below.len() < o.below.len() {
            self.below.resize(o.below.len(), (0.0, 0.0));
        }
        for (a, b) in self.below.iter_mut().zip(&o.below) {
            a.0 += b.0;
            a.1 += b.1;
        }
    }

    /// The frequency of toe heights below `-tau`, averaged over the thresholds.
    pub(super) fn penetration_frequency(&self) -> f64 {
        self.below.iter().map(|b| mean(*b).unwrap_or(0.0)).sum::<f64>()
            / self.below.len().max(1) as f64
    }
}

pub(super) fn mean(p: (f64, f64)) -> Option<f64> {
    (p.1 > 0.0).then(|| p.0 / p.1)
}

const LEGS: [usize; 6] = [4, 5, 7, 8, 10, 11];
const TOES: [usize; 2] = [10, 11];

pub(super) fn add_window(
    sums: &mut Sums,
    joints: &[Vec<V3>],
    truth: &[Vec<V3>],
    vertices: (&[f32], &[f32]),
    contacts: &[[f64; 9]],
    true_contacts: &[[f64; 9]],
) {
    for (f, t) in joints.iter().zip(truth) {
        for j in 0..22 {
            let e = rot3::norm(rot3::sub(f[j], t[j]));
            sums.joints.0 += e;
            sums.joints.1 += 1.0;
            if LEGS.contains(&j) {
                sums.legs.0 += e;
                sums.legs.1 += 1.0;
            }
        }
    }
    for (a, b) in vertices.0.chunks_exact(3).zip(vertices.1.chunks_exact(3)) {
        let d: f64 = (0..3).map(|k| (a[k] as f64 - b[k] as f64).powi(2)).sum();
        sums.vertices.0 += d.sqrt();
        sums.vertices.1 += 1.0;
    }
    for (c, t) in contacts.iter().zip(true_contacts) {
        for k in 0..9 {
            sums.contact.0 += ((c[k] > 0.5) == (t[k] > 0.5)) as u8 as f64;
            sums.contact.1 += 1.0;
        }
    }
    for f in 1..joints.len().saturating_sub(1) {
        for j in 0..22 {
            let a = rot3::add(
                rot3::sub(joints[f - 1][j], rot3::scale(joints[f][j], 2.0)),
                joints[f + 1][j],
            );
            sums.accel.0 += rot3::norm(a) * 900.0;
            sums.accel.1 += 1.0;
        }
    }
    sums.below.resize(6, (0.0, 0.0));
    for f in joints {
        for &j in &TOES {
            let z = f[j][2];
            for (k, b) in sums.below.iter_mut().enumerate() {
                b.0 += (z < -0.03 * k as f64) as u8 as f64;
                b.1 += 1.0;
            }
            sums.depth.0 += (-z).max(0.0);
            sums.depth.1 += 1.0;
        }
    }
}

/// Errors of the fitted points against the true ones, split by whether they were observed.
fn add_points(sums: &mut Sums, fitted: &[Vec<V3>], truth: &[Vec<V3>], obs: &Observations) {
    for f in 0..fitted.len() {
        for j in 0..fitted[f].len() {
            let e = rot3::norm(rot3::sub(fitted[f][j], truth[f][j]));
            let part =
                if obs.confidence[f][j] > 0.0 { &mut sums.visible } else { &mut sums.occluded };
            part.0 += e;
            part.1 += 1.0;
            sums.points.0 += e;
            sums.points.1 += 1.0;
        }
    }
}

fn row(method: FitMethod, input: FitInput, s: &Sums) -> Table22Row {
    let cm = |p| mean(p).map(|v| 100.0 * v);
    let freq = s.penetration_frequency();
    let markers = input == FitInput::OccKeypoints;
    Table22Row {
        method,
        input,
        vis: if markers { cm(s.visible) } else { None },
        occ: if markers { cm(s.occluded) } else { None },
        all: if markers { cm(s.points) } else { cm(s.joints) },
        legs: cm(s.legs),
        vtx: cm(s.vertices),
        contact: mean(s.contact),
        accel: mean(s.accel),
        freq: Some(freq),
        dist: cm(s.depth),
    }
}

pub(super) fn vertices(model: &BodyModel, motion: &Motion, device: &Device) -> Result<Vec<f32>> {
    let body = BodyTensors::new(model, device);
    Ok(motionkit_body::io::posed_vertices(model, &body, motion, device)?.concat())
}

/// Table 2.2 over the windows of `clips`: every method fitted to every input of every window.
pub fn evaluate(
    clips: &[Clip],
    methods: &[(FitMethod, &Priors)],
    model: &BodyModel,
    cfg: &FitEvalConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Vec<Table22Row>, Vec<Window>)> {
    let (tally, wins) = tally_windows(clips, methods, model, cfg, Shard::WHOLE, device, progress)?;
    Ok((tally.rows()?, wins))
}

/// What Table 2.2 is made of, window by window: each case's (input, method) sums. A sharded
/// evaluation writes it (`tallies22.json`); the table sums the windows in order, so merged
/// shards give exactly the table of one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitTally {
    /// The table's notes (data, windows, methods, iterations).
    pub notes: String,
    pub cases: Vec<(FitInput, FitMethod)>,
    pub windows_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    /// (window index, per-case sums).
    pub windows: Vec<(usize, Vec<Sums>)>,
    pub seconds: f64,
}

impl FitTally {
    /// The rows, the windows summed in order; an error when windows are missing.
    pub fn rows(&self) -> Result<Vec<Table22Row>> {
        let mut wins: Vec<&(usize, Vec<Sums>)> = self.windows.iter().collect();
        wins.sort_by_key(|w| w.0);
        if wins.iter().map(|w| w.0).ne(0..self.windows_total) {
            return Err(crate::Error::Invalid(format!(
                "Table 2.2 tallies of {} of {} windows (a shard is missing or repeated)",
                wins.len(),
                self.windows_total
            )));
        }
        let mut sums = vec![Sums::default(); self.cases.len()];
        for (_, w) in wins {
            for (s, x) in sums.iter_mut().zip(w) {
                s.add(x);
            }
        }
        Ok(self.cases.iter().zip(&sums).map(|((i, m), s)| row(*m, *i, s)).collect())
    }

    pub fn load(dir: &Path) -> Result<FitTally> {
        let path = dir.join("tallies22.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the tallies of `humor eval-fit`: {e}",
                path.display()
            ))
        })
    }

    /// Write `tallies22.json` and, for a whole run, `table22.md` and `table22.json`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self).expect("tallies serialize");
        motionkit_base::fs::write_atomic(&dir.join("tallies22.json"), &bytes)?;
        if self.shard.is_none() {
            write_table(dir, &self.rows()?, &self.notes)?;
        }
        Ok(())
    }
}

/// The windows of `shard` (all, for a whole run): every case fitted on each, the per-window
/// sums returned with the windows of the whole run. The tally's notes are left empty.
#[allow(clippy::too_many_arguments)]
pub fn tally_windows(
    clips: &[Clip],
    methods: &[(FitMethod, &Priors)],
    model: &BodyModel,
    cfg: &FitEvalConfig,
    shard: Shard,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(FitTally, Vec<Window>)> {
    let t0 = std::time::Instant::now();
    let wins = windows(clips, cfg.window, cfg.windows);
    let cases: Vec<(FitInput, FitMethod, &Priors)> =
        cfg.inputs.iter().flat_map(|i| methods.iter().map(move |(m, p)| (*i, *m, *p))).collect();
    let mine: Vec<(usize, &Window)> = shard.select(wins.iter().enumerate());
    progress.start("eval-fit", (mine.len() * cases.len()) as u64);
    let mut tallies = vec![];
    for (index, w) in mine {
        let mut sums = vec![Sums::default(); cases.len()];
        let clip = clips.iter().find(|c| c.name == w.clip).expect("window of a clip");
        let truth = &clip.joints[w.start..w.start + cfg.window];
        let truth_motion = super::motion_of_frames(clip, w.start..w.start + cfg.window, model);
        let true_vertices = vertices(model, &truth_motion, device)?;
        let true_markers = super::markers_of(&truth_motion, model, device);
        let true_contacts = &clip.contacts[w.start..w.start + cfg.window];
        for (k, (input, method, priors)) in cases.iter().enumerate() {
            let obs = match input {
                FitInput::NoisyJoints => noisy_joints(clip, w, cfg),
                FitInput::OccKeypoints => occluded_markers(&true_markers, cfg),
            };
            let mut fit_cfg =
                FitConfig { skip_motion_prior: *method == FitMethod::VposerT, ..cfg.fit.clone() };
            fit_cfg.weights = FitConfig::for_layout(obs.layout).weights;
            let r =
                fit(&obs, priors, model, &fit_cfg, device, &mut motionkit_base::progress::Silent)?;
            let v = vertices(model, &r.motion, device)?;
            add_window(
                &mut sums[k],
                &r.joints,
                truth,
                (&v, &true_vertices),
                &r.contacts,
                true_contacts,
            );
            if *input == FitInput::OccKeypoints {
                add_points(
                    &mut sums[k],
                    &super::markers_of(&r.motion, model, device),
                    &true_markers,
                    &obs,
                );
            }
            progress.inc(1);
        }
        tallies.push((index, sums));
    }
    progress.finish();
    let tally = FitTally {
        notes: String::new(),
        cases: cases.iter().map(|(i, m, _)| (*i, *m)).collect(),
        windows_total: wins.len(),
        shard: (!shard.is_whole()).then_some(shard),
        windows: tallies,
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((tally, wins))
}

/// Merge the output directories of the N shards of one `humor eval-fit --shard I/N` run into
/// `dir`: Table 2.2 of the whole run.
pub fn merge_shards(dirs: &[std::path::PathBuf], dir: &Path) -> Result<FitTally> {
    let tallies: Vec<FitTally> = dirs.iter().map(|d| FitTally::load(d)).collect::<Result<_>>()?;
    let shards: Vec<Option<Shard>> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies
        .iter()
        .map(|t| {
            t.notes == tallies[0].notes
                && t.cases == tallies[0].cases
                && t.windows_total == tallies[0].windows_total
        })
        .collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "tallies22.json")?;
    if dir.join("tallies22.json").exists() {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds an evaluation; choose another --out",
            dir.display()
        )));
    }
    let mut windows: Vec<(usize, Vec<Sums>)> =
        tallies.iter().flat_map(|t| t.windows.clone()).collect();
    windows.sort_by_key(|w| w.0);
    let merged = FitTally {
        shard: None,
        windows,
        seconds: tallies.iter().map(|t| t.seconds).sum(),
        ..tallies[0].clone()
    };
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, "create", e))?;
    merged.write(dir)?;
    Ok(merged)
}

/// Accel of the ground truth of the windows (the reference value for the Accel column).
pub fn truth_accel(clips: &[Clip], wins: &[Window], window: usize) -> f64 {
    let mut s = Sums::default();
    for w in wins {
        let clip = clips.iter().find(|c| c.name == w.clip).expect("window of a clip");
        let j = &clip.joints[w.start..w.start + window];
        add_window(&mut s, j, j, (&[], &[]), &[], &[]);
    }
    mean(s.accel).unwrap_or(f64::NAN)
}

pub(super) fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// `table22.md`: ours beside the thesis.
pub fn markdown(rows: &[Table22Row], notes: &str) -> String {
    let mut s = String::from(
        "| Method | Input | Vis (cm) | Occ (cm) | All (cm) | Legs (cm) | Vtx (cm) | Contact | Accel (m/s^2) | Pen. freq | Pen. dist (cm) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let line = |r: &Table22Row, who: &str| {
        format!(
            "| {} ({who}) | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.method.label(),
            match r.input {
                FitInput::OccKeypoints => "occluded markers",
                FitInput::NoisyJoints => "noisy joints",
            },
            cell(r.vis, 2),
            cell(r.occ, 2),
            cell(r.all, 2),
            cell(r.legs, 2),
            cell(r.vtx, 2),
            cell(r.contact, 2),
            cell(r.accel, 2),
            r.freq.map_or("-".into(), |f| format!("{:.2}%", 100.0 * f)),
            cell(r.dist, 2),
        )
    };
    for r in rows {
        s += &line(r, "ours");
        if let Some(t) = thesis_rows().iter().find(|t| t.method == r.method && t.input == r.input) {
            s += &line(t, "thesis");
        }
    }
    s += "\n";
    s += notes;
    s
}

/// Write `table22.md` and `table22.json` into `dir`.
pub fn write_table(dir: &Path, rows: &[Table22Row], notes: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, "create", e))?;
    motionkit_base::fs::write_atomic(&dir.join("table22.md"), markdown(rows, notes).as_bytes())?;
    let json = serde_json::to_string_pretty(rows).expect("rows serialize");
    motionkit_base::fs::write_atomic(&dir.join("table22.json"), json.as_bytes())
}
