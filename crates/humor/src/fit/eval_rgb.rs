//! Tables 2.3 and 2.4 on held-out motion: fitting to RGB (2D keypoints) and RGB-D (2D
//! keypoints plus a depth cloud) observations synthesized by [`super::synth`] from the test
//! clips (there is no i3DB or PROX here), the original clips' windows before the mirrored
//! copies'. Even windows have a static camera, odd ones a moving one; every window has the legs occluded for half its frames and a floor known only
//! roughly, which stage 3 estimates.
//!
//! Table 2.3 (RGB): global and root-aligned joint errors (visible, occluded, all, legs) in the
//! true world, acceleration and ground penetration of the toes, for VPoser-t, MVAE, the four
//! HuMoR ablations and HuMoR. Table 2.4: plausibility (acceleration, penetration) of VPoser-t
//! and HuMoR from RGB and from RGB-D. Both add the error of the estimated floor.

use std::path::Path;

use motionkit_base::Shard;
use motionkit_base::progress::Progress;
use motionkit_body::BodyModel;
use motionkit_core::backend::Device;
use motionkit_geometry::rot3::{self, V3};
use serde::{Deserialize, Serialize};

use super::clouds::DepthSensor;
use super::eval::{FitMethod, Sums, Window, add_window, cell, mean, windows};
use super::synth::{SynthConfig, Synthetic, depth_clouds, synthesize};
use super::{FitConfig, FitResult, Priors, fit_2d, fit_clouds};
use crate::Result;
use crate::data::Clip;

/// What a Table 2.4 row was fitted to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RgbInput {
    Rgb,
    Rgbd,
}

/// Mean joint errors (cm).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointErrors {
    pub vis: Option<f64>,
    pub occ: Option<f64>,
    pub all: Option<f64>,
    pub legs: Option<f64>,
}

/// One row of `table23.json` (cm, m/s^2, fractions, degrees; null where not defined) and, with
/// `input`, of `table24.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RgbRow {
    pub method: FitMethod,
    pub input: RgbInput,
    pub global: JointErrors,
    pub aligned: JointErrors,
    pub accel: Option<f64>,
    pub freq: Option<f64>,
    pub dist: Option<f64>,
    /// Error of the estimated floor: the angle between the normals (degrees) and the height
    /// below the person (cm); null for the thesis.
    pub floor_deg: Option<f64>,
    pub floor_cm: Option<f64>,
}

/// The thesis's rows: Table 2.3 (i3DB, RGB) and Table 2.4 (PROX, plausibility only).
#[allow(clippy::approx_constant)] // 3.14 m/s^2 is a measured acceleration, not pi
pub fn thesis_rows() -> (Vec<RgbRow>, Vec<RgbRow>) {
    let e = |v: [f64; 4]| JointErrors {
        vis: Some(v[0]),
        occ: Some(v[1]),
        all: Some(v[2]),
        legs: Some(v[3]),
    };
    let r23 = |method, g, a, accel, freq, dist| RgbRow {
        method,
        input: RgbInput::Rgb,
        global: e(g),
        aligned: e(a),
        accel: Some(accel),
        freq: Some(freq),
        dist: Some(dist),
        floor_deg: None,
        floor_cm: None,
    };
    let none = JointErrors { vis: None, occ: None, all: None, legs: None };
    let r24 = |method, input, accel, freq, dist| RgbRow {
        method,
        input,
        global: none.clone(),
        aligned: none.clone(),
        accel: Some(accel),
        freq: Some(freq),
        dist: Some(dist),
        floor_deg: None,
        floor_cm: None,
    };
    use FitMethod::*;
    (
        vec![
            r23(
                VposerT,
                [28.33, 40.97, 31.59, 35.06],
                [12.77, 26.48, 16.31, 25.60],
                4.46,
                0.0928,
                2.42,
            ),
            r23(
                Mvae,
                [37.54, 50.63, 40.91, 44.42],
                [16.00, 28.32, 19.17, 26.63],
                4.96,
                0.0743,
                1.55,
            ),
            r23(
                NoDelta,
                [27.55, 35.59, 29.62, 32.14],
                [11.92, 23.10, 14.80, 21.65],
                3.05,
                0.0284,
                0.58,
            ),
            r23(
                NoContacts,
                [26.65, 39.21, 29.89, 35.73],
                [12.24, 23.36, 15.11, 22.25],
                2.43,
                0.0559,
                1.70,
            ),
            r23(
                NoBodyLoss,
                [31.09, 43.67, 34.33, 36.84],
                [12.81, 25.47, 16.07, 23.54],
                3.21,
                0.0412,
                1.31,
            ),
            r23(
                StandardPrior,
                [77.60, 146.76, 95.42, 99.01],
                [18.67, 39.40, 24.01, 34.02],
                5.98,
                0.0830,
                6.47,
            ),
            r23(
                Humor,
                [26.00, 34.36, 28.15, 31.26],
                [12.02, 21.70, 14.51, 20.74],
                2.43,
                0.0212,
                0.68,
            ),
        ],
        vec![
            r24(VposerT, RgbInput::Rgb, 3.14, 0.1338, 2.82),
            r24(Humor, RgbInput::Rgb, 1.73, 0.0999, 1.56),
            r24(VposerT, RgbInput::Rgbd, 3.27, 0.1066, 2.18),
            r24(Humor, RgbInput::Rgbd, 1.61, 0.0519, 0.85),
        ],
    )
}

/// Settings of the evaluation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RgbEvalConfig {
    /// Frames per window (the thesis: 90).
    pub window: usize,
    pub windows: usize,
    pub seed: u64,
    pub synth: SynthConfig,
    pub sensor: DepthSensor,
    /// Settings of the RGB fits (the reference's `fit_rgb` weights) and the RGB-D ones
    /// (`fit_proxd`).
    pub fit_rgb: FitConfig,
    pub fit_rgbd: FitConfig,
    /// Also fit RGB-D (Table 2.4's lower half).
    pub rgbd: bool,
}

/// One case's sums over windows (so that windows add up in any split).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RgbSums {
    base: Sums,
    global: [(f64, f64); 2],
    aligned: [(f64, f64); 4],
    floor_deg: (f64, f64),
    floor_cm: (f64, f64),
}

impl RgbSums {
    fn add_sums(&mut self, o: &RgbSums) {
        self.base.add(&o.base);
        let pairs =
            self.global.iter_mut().zip(&o.global).chain(self.aligned.iter_mut().zip(&o.aligned));
        for (a, b) in
            pairs.chain([(&mut self.floor_deg, &o.floor_deg), (&mut self.floor_cm, &o.floor_cm)])
        {
            a.0 += b.0;
            a.1 += b.1;
        }
    }
}

const LEGS: [usize; 6] = [4, 5, 7, 8, 10, 11];

fn add(sums: &mut RgbSums, result: &FitResult, truth: &[Vec<V3>], s: &Synthetic) {
    // fitted joints in the true world (and in the rough world the floor is measured in)
    let rough = result.world_joints();
    let joints: Vec<Vec<V3>> =
        rough.iter().map(|f| f.iter().map(|p| s.rough_floor.to_floor(*p)).collect()).collect();
    add_window(&mut sums.base, &joints, truth, (&[], &[]), &[], &[]);
    for (f, (fit, t)) in joints.iter().zip(truth).enumerate() {
        for j in 0..22 {
            let e = rot3::norm(rot3::sub(fit[j], t[j]));
            let a = rot3::norm(rot3::sub(rot3::sub(fit[j], fit[0]), rot3::sub(t[j], t[0])));
            let hidden = s.occluded[f][j] as usize;
            sums.global[hidden].0 += e;
            sums.global[hidden].1 += 1.0;
            for (k, on) in [hidden == 0, hidden == 1, true, LEGS.contains(&j)].iter().enumerate() {
                if *on {
                    sums.aligned[k].0 += a;
                    sums.aligned[k].1 += 1.0;
                }
            }
        }
    }
    let (est, ideal) = (result.floor.plane(), s.rough_floor.plane());
    let cos = (est[0] * ideal[0] + est[1] * ideal[1] + est[2] * ideal[2]).clamp(-1.0, 1.0);
    sums.floor_deg.0 += cos.acos().to_degrees();
    sums.floor_deg.1 += 1.0;
    // heights of the two floors below the person's mean pelvis (rough world)
    let centre = rot3::scale(
        rough.iter().fold([0.0; 3], |a, f| rot3::add(a, f[0])),
        1.0 / joints.len() as f64,
    );
    let below = |p: [f64; 4]| (p[3] - p[0] * centre[0] - p[1] * centre[1]) / p[2];
    sums.floor_cm.0 += 100.0 * (below(est) - below(ideal)).abs();
    sums.floor_cm.1 += 1.0;
}

fn row(method: FitMethod, input: RgbInput, s: &RgbSums) -> RgbRow {
    let cm = |p| mean(p).map(|v| 100.0 * v);
    RgbRow {
        method,
        input,
        global: JointErrors {
            vis: cm(s.global[0]),
            occ: cm(s.global[1]),
            all: cm(s.base.joints),
            legs: cm(s.base.legs),
        },
        aligned: JointErrors {
            vis: cm(s.aligned[0]),
            occ: cm(s.aligned[1]),
            all: cm(s.aligned[2]),
            legs: cm(s.aligned[3]),
        },
        accel: mean(s.base.accel),
        freq: Some(s.base.penetration_frequency()),
        dist: cm(s.base.depth),
        floor_deg: mean(s.floor_deg),
        floor_cm: mean(s.floor_cm),
    }
}

/// The fits of one case.
struct Case<'a> {
    method: FitMethod,
    input: RgbInput,
    priors: &'a Priors,
}

/// Fit every window with every method from RGB (and, with `rgbd`, VPoser-t and HuMoR from
/// RGB-D); rows of Table 2.3 (RGB, every method) and of Table 2.4 (VPoser-t and HuMoR).
pub fn evaluate(
    clips: &[Clip],
    methods: &[(FitMethod, &Priors)],
    model: &BodyModel,
    cfg: &RgbEvalConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Vec<RgbRow>, Vec<RgbRow>, Vec<Window>)> {
    let (tally, wins) = tally_windows(clips, methods, model, cfg, Shard::WHOLE, device, progress)?;
    let (t23, t24) = tally.tables()?;
    Ok((t23, t24, wins))
}

/// What Tables 2.3 and 2.4 are made of, window by window (`tallies23.json`); the tables sum the
/// windows in order, so merged shards give exactly the tables of one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RgbTally {
    /// Notes of Table 2.3 and of Table 2.4.
    pub notes: (String, String),
    pub cases: Vec<(FitMethod, RgbInput)>,
    pub windows_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub windows: Vec<(usize, Vec<RgbSums>)>,
    pub seconds: f64,
}

impl RgbTally {
    /// Tables 2.3 and 2.4, the windows summed in order; an error when windows are missing.
    pub fn tables(&self) -> Result<(Vec<RgbRow>, Vec<RgbRow>)> {
        let mut wins: Vec<&(usize, Vec<RgbSums>)> = self.windows.iter().collect();
        wins.sort_by_key(|w| w.0);
        if wins.iter().map(|w| w.0).ne(0..self.windows_total) {
            return Err(crate::Error::Invalid(format!(
                "Tables 2.3/2.4 tallies of {} of {} windows (a shard is missing or repeated)",
                wins.len(),
                self.windows_total
            )));
        }
        let mut sums = vec![RgbSums::default(); self.cases.len()];
        for (_, w) in wins {
            for (s, x) in sums.iter_mut().zip(w) {
                s.add_sums(x);
            }
        }
        let rows: Vec<RgbRow> =
            self.cases.iter().zip(&sums).map(|((m, i), s)| row(*m, *i, s)).collect();
        let t23 = rows.iter().filter(|r| r.input == RgbInput::Rgb).cloned().collect();
        let t24 = rows
            .iter()
            .filter(|r| matches!(r.method, FitMethod::VposerT | FitMethod::Humor))
            .cloned()
            .collect();
        Ok((t23, t24))
    }

    pub fn load(dir: &Path) -> Result<RgbTally> {
        let path = dir.join("tallies23.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the RGB tallies of `humor eval-fit`: {e}",
                path.display()
            ))
        })
    }

    /// Write `tallies23.json` and, for a whole run, Tables 2.3 and 2.4.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self).expect("tallies serialize");
        motionkit_base::fs::write_atomic(&dir.join("tallies23.json"), &bytes)?;
        if self.shard.is_none() {
            let (t23, t24) = self.tables()?;
            write_tables(dir, &t23, &t24, (&self.notes.0, &self.notes.1))?;
        }
        Ok(())
    }
}

/// Merge the `tallies23.json` of the N shards of one run into `dir`'s Tables 2.3 and 2.4.
pub fn merge_shards(dirs: &[std::path::PathBuf], dir: &Path) -> Result<RgbTally> {
    let tallies: Vec<RgbTally> = dirs.iter().map(|d| RgbTally::load(d)).collect::<Result<_>>()?;
    let first = &tallies[0];
    let shards: Vec<Option<Shard>> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies
        .iter()
        .map(|t| {
            t.notes == first.notes
                && t.cases == first.cases
                && t.windows_total == first.windows_total
        })
        .collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "tallies23.json")?;
    let mut windows: Vec<(usize, Vec<RgbSums>)> =
        tallies.iter().flat_map(|t| t.windows.clone()).collect();
    windows.sort_by_key(|w| w.0);
    let merged = RgbTally {
        shard: None,
        windows,
        seconds: tallies.iter().map(|t| t.seconds).sum(),
        ..first.clone()
    };
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, "create", e))?;
    merged.write(dir)?;
    Ok(merged)
}

/// The windows of `shard` (all, for a whole run): every case fitted on each. The windows of
/// the whole run come back beside the tally (whose notes are left empty).
#[allow(clippy::too_many_arguments)]
pub fn tally_windows(
    clips: &[Clip],
    methods: &[(FitMethod, &Priors)],
    model: &BodyModel,
    cfg: &RgbEvalConfig,
    shard: Shard,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(RgbTally, Vec<Window>)> {
    let t0 = std::time::Instant::now();
    // the original clips before their mirrored copies: a few windows see different motions
    let (mirrored, originals): (Vec<Clip>, Vec<Clip>) =
        clips.iter().cloned().partition(|c| c.name.ends_with("_mirror"));
    let wins = windows(&[originals, mirrored].concat(), cfg.window, cfg.windows);
    let mut cases: Vec<Case> =
        methods.iter().map(|(m, p)| Case { method: *m, input: RgbInput::Rgb, priors: p }).collect();
    if cfg.rgbd {
        cases.extend(
            methods
                .iter()
                .filter(|(m, _)| matches!(m, FitMethod::VposerT | FitMethod::Humor))
                .map(|(m, p)| Case { method: *m, input: RgbInput::Rgbd, priors: p }),
        );
    }
    let mine: Vec<(usize, &Window)> = shard.select(wins.iter().enumerate());
    progress.start("eval-fit rgb", (mine.len() * cases.len()) as u64);
    let mut tallies = vec![];
    for (k, w) in mine {
        let mut sums = vec![RgbSums::default(); cases.len()];
        let clip = clips.iter().find(|c| c.name == w.clip).expect("window of a clip");
        let range = w.start..w.start + cfg.window;
        let truth = &clip.joints[range.clone()];
        let motion = super::motion_of_frames(clip, range, model);
        let keypoints = super::keypoints_of_motion(&motion, model, device);
        let id = format!("{}:{}", w.clip, w.start);
        let synthetic =
            synthesize(&motion, &keypoints, truth, k % 2 == 1, &cfg.synth, (cfg.seed, &id));
        let clouds = if cfg.rgbd {
            Some(depth_clouds(
                &motion,
                model,
                &synthetic,
                &cfg.sensor,
                &cfg.synth,
                (cfg.seed, &id),
                device,
            )?)
        } else {
            None
        };
        for (case, sum) in cases.iter().zip(sums.iter_mut()) {
            let skip = case.method == FitMethod::VposerT;
            let silent = &mut motionkit_base::progress::Silent;
            let pair = (&synthetic.keypoints, &synthetic.camera);
            let r = match (case.input, &clouds) {
                (RgbInput::Rgbd, Some(c)) => {
                    let fit_cfg = FitConfig { skip_motion_prior: skip, ..cfg.fit_rgbd.clone() };
                    fit_clouds(c, Some(pair), case.priors, model, &fit_cfg, device, silent)?
                }
                _ => {
                    let fit_cfg = FitConfig { skip_motion_prior: skip, ..cfg.fit_rgb.clone() };
                    fit_2d(pair.0, pair.1, case.priors, model, &fit_cfg, device, silent)?
                }
            };
            add(sum, &r, truth, &synthetic);
            progress.inc(1);
        }
        tallies.push((k, sums));
    }
    progress.finish();
    let tally = RgbTally {
        notes: (String::new(), String::new()),
        cases: cases.iter().map(|c| (c.method, c.input)).collect(),
        windows_total: wins.len(),
        shard: (!shard.is_whole()).then_some(shard),
        windows: tallies,
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((tally, wins))
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |f| format!("{:.2}%", 100.0 * f))
}

/// `table23.md`: ours beside the thesis.
pub fn markdown23(rows: &[RgbRow], notes: &str) -> String {
    let mut s = String::from(
        "| Method | Global Vis | Occ | All | Legs | Aligned Vis | Occ | All | Legs | Accel | Pen. freq | Pen. dist | Floor deg | Floor cm |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let (thesis, _) = thesis_rows();
    let line = |r: &RgbRow, who: &str| {
        let e = |j: &JointErrors| [j.vis, j.occ, j.all, j.legs].map(|v| cell(v, 2)).join(" | ");
        format!(
            "| {} ({who}) | {} | {} | {} | {} | {} | {} | {} |\n",
            r.method.label(),
            e(&r.global),
            e(&r.aligned),
            cell(r.accel, 2),
            pct(r.freq),
            cell(r.dist, 2),
            cell(r.floor_deg, 2),
            cell(r.floor_cm, 2),
        )
    };
    for r in rows {
        s += &line(r, "ours");
        if let Some(t) = thesis.iter().find(|t| t.method == r.method) {
            s += &line(t, "thesis");
        }
    }
    s + "\n" + notes
}

/// `table24.md`: ours beside the thesis.
pub fn markdown24(rows: &[RgbRow], notes: &str) -> String {
    let mut s = String::from(
        "| Method | Input | Accel (m/s^2) | Pen. freq | Pen. dist (cm) | Global all (cm) | Floor deg | Floor cm |\n|---|---|---|---|---|---|---|---|\n",
    );
    let (_, thesis) = thesis_rows();
    let line = |r: &RgbRow, who: &str| {
        format!(
            "| {} ({who}) | {} | {} | {} | {} | {} | {} | {} |\n",
            r.method.label(),
            match r.input {
                RgbInput::Rgb => "RGB",
                RgbInput::Rgbd => "RGB-D",
            },
            cell(r.accel, 2),
            pct(r.freq),
            cell(r.dist, 2),
            cell(r.global.all, 2),
            cell(r.floor_deg, 2),
            cell(r.floor_cm, 2),
        )
    };
    for r in rows {
        s += &line(r, "ours");
        if let Some(t) = thesis.iter().find(|t| t.method == r.method && t.input == r.input) {
            s += &line(t, "thesis");
        }
    }
    s + "\n" + notes
}

/// Write `table23.md/json` and `table24.md/json` into `dir`.
pub fn write_tables(dir: &Path, t23: &[RgbRow], t24: &[RgbRow], notes: (&str, &str)) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, "create", e))?;
    let write = |name: &str, bytes: &[u8]| motionkit_base::fs::write_atomic(&dir.join(name), bytes);
    write("table23.md", markdown23(t23, notes.0).as_bytes())?;
    write("table23.json", serde_json::to_string_pretty(t23).expect("rows").as_bytes())?;
    write("table24.md", markdown24(t24, notes.1).as_bytes())?;
    write("table24.json", serde_json::to_string_pretty(t24).expect("rows").as_bytes())
}
