//! `table31..35.md/json`: our CaSPR numbers with the thesis's beside them, and what data and
//! model sizes gave ours.

use std::path::Path;

use motionkit_base::{Result, Shard};
use motionkit_data::objects::ObjectSequence;
use serde::Serialize;

use crate::tally::{EvalTally, Picture, SequenceTally, WholeSet};

use crate::eval::{ArrowOfTime, CanonicalRow, PoseRow, PropagationRow, ReconstructionRow};

/// Thesis Table 3.1: method, category, spatial error, time error.
pub const THESIS_31: [(&str, &str, f64, Option<f64>); 8] = [
    ("MeteorNet", "cars", 0.0633, Some(0.0001)),
    ("PointNet++ No Time", "cars", 0.0530, None),
    ("PointNet++ w/ Time", "cars", 0.0510, Some(0.0005)),
    ("PointNet", "cars", 0.0250, Some(0.0012)),
    ("TPointNet++ No Time", "cars", 0.0122, None),
    ("TPointNet++", "cars", 0.0118, Some(0.0011)),
    ("TPointNet++", "chairs", 0.0102, Some(0.0008)),
    ("TPointNet++", "airplanes", 0.0064, Some(0.0009)),
];

/// Thesis Table 3.2 (x 1000): method, category, CD/EMD for 10 observed, 3 observed and 7
/// unobserved frames. The thesis text lists the rows category by category, the methods in
/// the order PointFlow, CaSPR-Atlas, CaSPR (the reading its discussion confirms: CaSPR's
/// errors stay flat on unobserved frames, PointFlow's rise, Atlas's EMD is the highest).
pub const THESIS_32: [(&str, &str, [f64; 6]); 9] = [
    ("PointFlow-style", "cars", [0.454, 12.838, 0.455, 12.743, 0.525, 13.911]),
    ("CaSPR-Atlas", "cars", [0.492, 19.528, 0.540, 22.099, 0.530, 19.635]),
    ("CaSPR", "cars", [0.566, 10.103, 0.590, 11.464, 0.584, 11.259]),
    ("PointFlow-style", "chairs", [0.799, 17.267, 0.796, 17.294, 0.950, 18.442]),
    ("CaSPR-Atlas", "chairs", [0.706, 48.665, 0.723, 48.912, 0.749, 47.322]),
    ("CaSPR", "chairs", [0.715, 13.009, 0.681, 13.310, 0.683, 13.564]),
    ("PointFlow-style", "airplanes", [0.251, 9.500, 0.252, 9.534, 0.281, 9.814]),
    ("CaSPR-Atlas", "airplanes", [0.237, 18.827, 0.255, 18.525, 0.269, 17.933]),
    ("CaSPR", "airplanes", [0.231, 6.026, 0.215, 6.144, 0.216, 6.175]),
];

/// Thesis Table 3.3: method, category, translation, rotation (degrees), point errors.
pub const THESIS_33: [(&str, &str, [f64; 3]); 6] = [
    ("RPM-Net", "cars", [0.0049, 1.1135, 0.0066]),
    ("CaSPR", "cars", [0.0077, 1.3639, 0.0096]),
    ("RPM-Net", "chairs", [0.0026, 0.4601, 0.0036]),
    ("CaSPR", "chairs", [0.0075, 1.5035, 0.0091]),
    ("RPM-Net", "airplanes", [0.0040, 0.5931, 0.0048]),
    ("CaSPR", "airplanes", [0.0051, 0.9456, 0.0057]),
];

/// Thesis Table 3.4 (Warping Cars): method, CD, EMD (x 1000), correspondence distances at
/// the first and last steps.
pub const THESIS_34: [(&str, [f64; 4]); 2] =
    [("OFlow", [1.512, 20.401, 0.011, 0.031]), ("CaSPR", [0.955, 11.530, 0.013, 0.035])];

/// Thesis Table 3.5: task, category, total and known accuracy.
pub const THESIS_35: [(&str, &str, f64, f64); 4] = [
    ("Temporal propagation", "chairs", 0.9419, 0.9804),
    ("Temporal propagation", "airplanes", 0.9580, 0.9676),
    ("Instance propagation", "chairs", 0.6553, 0.8425),
    ("Instance propagation", "airplanes", 0.7744, 0.8006),
];

/// The thesis's arrow-of-time numbers (one car, camera always counter-clockwise): CD and EMD
/// forward, then reversed.
pub const THESIS_ARROW: [f64; 4] = [0.298, 7.114, 1.225, 88.938];

fn same(a: &str, b: &str) -> bool {
    a.eq_ignore_ascii_case(b)
}

fn num(v: f64, digits: usize) -> String {
    if v.is_nan() { "-".to_string() } else { format!("{v:.digits$}") }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("—".to_string(), |x| num(x, digits))
}

fn steps(s: Option<usize>) -> String {
    s.map_or("-".to_string(), |s| s.to_string())
}

pub fn table31_md(rows: &[CanonicalRow], note: &str) -> String {
    let mut s = String::from("# Table 3.1: canonicalization\n\n");
    s.push_str(&format!("{note}\n\nMedians over all test frames. Ours, then the thesis's (\"—\": not regressed; \"n/a\": not in the thesis).\n\n"));
    s.push_str("| Method | Category | Spatial err | Time err | Thesis spatial | Thesis time | Steps | Frames |\n|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let t = THESIS_31.iter().find(|t| same(t.0, &r.method) && same(t.1, &r.category));
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.method,
            r.category,
            num(r.spatial_err, 4),
            opt(r.time_err, 4),
            t.map_or("n/a".to_string(), |t| num(t.2, 4)),
            t.map_or("n/a".to_string(), |t| opt(t.3, 4)),
            steps(r.steps),
            r.frames
        ));
    }
    s.push_str("\nThe thesis's ablations are on cars; its chairs row is TPointNet++ only. MeteorNet is not reimplemented.\n");
    s
}

pub fn table32_md(rows: &[ReconstructionRow], note: &str) -> String {
    let mut s = String::from("# Table 3.2: partial surface sequence reconstruction\n\n");
    s.push_str(&format!("{note}\n\nChamfer (eq. 3.3) and EMD (auction, eq. 3.4) x 1000, medians over test frames. *10 obs*: all frames given and reconstructed; *3 obs* / *7 unobs*: frames 0, 5, 9 given, all 10 reconstructed. Thesis numbers in brackets.\n\n"));
    s.push_str("| Method | Category | CD 10 obs | EMD 10 obs | CD 3 obs | EMD 3 obs | CD 7 unobs | EMD 7 unobs | Steps |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let t = THESIS_32.iter().find(|t| same(t.0, &r.method) && same(t.1, &r.category));
        let ours = [r.cd_10obs, r.emd_10obs, r.cd_3obs, r.emd_3obs, r.cd_7unobs, r.emd_7unobs];
        let cells: Vec<String> = ours
            .iter()
            .enumerate()
            .map(|(k, v)| match t {
                Some(t) => format!("{} ({})", num(*v, 3), num(t.2[k], 3)),
                None => num(*v, 3),
            })
            .collect();
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            r.method,
            r.category,
            cells.join(" | "),
            steps(r.steps)
        ));
    }
    s.push_str("\nThe PointFlow-style baseline gets the *true canonical* points of the observed frames (an easier problem, as in the thesis); CaSPR and CaSPR-Atlas get the raw points in the sensor frame.\n");
    s
}

pub fn table33_md(rows: &[PoseRow], note: &str) -> String {
    let mut s = String::from("# Table 3.3: rigid pose from T-NOCS\n\n");
    s.push_str(&format!("{note}\n\nMedians over test frames: translation (distance of the NOCS centre), rotation (degrees) and point error (per-frame median distance of the true canonical points placed by the estimated and the true pose). Thesis numbers in brackets; RPM-Net is not available, so our baseline is multi-start ICP with scale on the true canonical points (no correspondences).\n\n"));
    s.push_str("| Method | Category | Trans err | Rot err (deg) | Point err | Frames | No fit |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let key = if r.method.starts_with("CaSPR") { "CaSPR" } else { "RPM-Net" };
        let t = THESIS_33.iter().find(|t| same(t.0, key) && same(t.1, &r.category));
        let cell = |v: f64, k: usize, d: usize| match t {
            Some(t) => format!(
                "{} ({}{})",
                num(v, d),
                if key == "RPM-Net" { "RPM-Net " } else { "" },
                num(t.2[k], d)
            ),
            None => num(v, d),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            r.method,
            r.category,
            cell(r.trans_err, 0, 4),
            cell(r.rot_err_degrees, 1, 2),
            cell(r.point_err, 2, 4),
            r.frames,
            r.failed
        ));
    }
    s
}

pub fn table34_md(rows: &[crate::eval::DeformRow], note: &str) -> String {
    let mut s = String::from("# Table 3.4: deforming sequences\n\n");
    s.push_str(&format!("{note}\n\nReconstruction of all observed steps (Chamfer and EMD x 1000) and temporal correspondences (mean distance of samples flowed from the same base points to the true points they started on, at the first and last step), medians over sequences. Our deforming set bends each mesh with a smooth random field (Warping Cars style, `caspr data render --deform`), not ShapeNet cars. Thesis numbers in brackets; Occupancy Flow is not reimplemented (thesis: OFlow CD 1.512, EMD 20.401, 0.011, 0.031).\n\n"));
    s.push_str("| Method | Category | CD | EMD | Dist t1 | Dist t10 | Sequences | Steps |\n|---|---|---|---|---|---|---|---|\n");
    let t = THESIS_34[1].1;
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} ({}) | {} ({}) | {} ({}) | {} ({}) | {} | {} |\n",
            r.method,
            r.category,
            num(r.cd, 3),
            t[0],
            num(r.emd, 3),
            t[1],
            num(r.dist_t1, 4),
            t[2],
            num(r.dist_t10, 4),
            t[3],
            r.sequences,
            steps(r.steps)
        ));
    }
    s
}

pub fn table35_md(rows: &[PropagationRow], note: &str) -> String {
    let mut s = String::from("# Table 3.5: label propagation through canonicalization\n\n");
    s.push_str(&format!("{note}\n\nLabels are carried by the nearest labelled point in predicted T-NOCS (unknown beyond 0.05). Medians over frames; thesis numbers in brackets.\n\n"));
    s.push_str("| Task | Category | Total acc | Known acc | Frames |\n|---|---|---|---|---|\n");
    for r in rows {
        let t = THESIS_35.iter().find(|t| same(t.0, &r.task) && same(t.1, &r.category));
        let cell = |v: f64, tv: Option<f64>| match tv {
            Some(x) => format!("{} ({})", num(v, 4), num(x, 4)),
            None => num(v, 4),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            r.task,
            r.category,
            cell(r.total_acc, t.map(|t| t.2)),
            cell(r.known_acc, t.map(|t| t.3)),
            r.frames
        ));
    }
    s.push_str("\n*Temporal*: the parts are the mesh's own groups, carried from each sequence's first frame to its later frames. *Instance*: the thesis's ShapeNet semantic parts are not in the open chairs (their modellers' groups, \"Zitting_Plane.082\", \"Legs_Cube\", name different things in every file), so each chair's legs, seat, back and arms are found by a written rule from its own seat height and depth (`caspr::parts`); a seeded third of the sequences are labelled sources, and every other sequence takes labels from the first frame of a source showing a different chair. Accuracy over all target frames. Only for chairs.\n");
    s
}

pub fn arrow_md(a: &ArrowOfTime, note: &str) -> String {
    let t = THESIS_ARROW;
    format!(
        "# Arrow of time\n\n{note}\n\nCaSPR reconstructing the {} test sequences played forward and backward (frames in reverse order at the same timestamps), all frames observed; medians x 1000.\n\n| | CD | EMD | Thesis CD | Thesis EMD |\n|---|---|---|---|---|\n| Forward | {} | {} | {} | {} |\n| Reversed | {} | {} | {} | {} |\n\nThe thesis trained on one car with the camera always turning counter-clockwise, so a reversed sequence is a motion it never saw. By default our renderer turns the camera either way at random, so reversed sequences are as likely as forward ones and a model trained on them should show no arrow of time; this row then checks that the latent ODE does not depend on the order beyond what the data taught it. The thesis's setting is `caspr data render --direction ccw` (one object, many sequences) and a model trained on it.\n",
        a.sequences,
        num(a.cd_forward, 3),
        num(a.emd_forward, 3),
        t[0],
        t[1],
        num(a.cd_reversed, 3),
        num(a.emd_reversed, 3),
        t[2],
        t[3]
    )
}

/// What `caspr eval` evaluates.
#[derive(Clone, Debug)]
pub struct ReportPlan {
    pub config: crate::eval::EvalConfig,
    pub out: std::path::PathBuf,
    /// Canonicalizers for Table 3.1 (TPointNet++ and ablation checkpoints); the first also
    /// gives Tables 3.3 and 3.5.
    pub canonicalizers: Vec<std::path::PathBuf>,
    /// Reconstruction models for Table 3.2: kind (`caspr`, `atlas`, `pointflow`) and
    /// checkpoint; a `caspr` one also gives the arrow of time.
    pub reconstructors: Vec<(String, std::path::PathBuf)>,
}

/// Which tables were written (none by a shard) and how much was measured.
#[derive(Clone, Debug, Serialize)]
pub struct ReportSummary {
    pub tables: Vec<String>,
    /// Sequences and frames of the evaluated list.
    pub sequences: usize,
    pub frames: usize,
    /// Sequences this run measured (all, or its shard's).
    pub measured: usize,
}

/// The data note every table carries.
fn data_note(plan: &ReportPlan, test: &crate::eval::TestSet) -> String {
    let objects: std::collections::BTreeSet<&str> =
        test.sequences.iter().map(|s| s.object_id.as_str()).collect();
    format!(
        "Data: motionkit's rendered {} (`{}`, {} split: {} sequences of {} objects, {} frames, {} points per frame; {}, not the thesis's ShapeNet). Models: the checkpoints named in each row's JSON, trained on CPU for the steps shown (the thesis: ~5 GPU-days at the paper size).",
        test.category,
        plan.config.data.display(),
        plan.config.split.dir(),
        test.sequences.len(),
        objects.len(),
        test.frames(),
        plan.config.points,
        if test.deforming {
            "full point clouds of open meshes bent by smooth random fields"
        } else {
            "depth renders of open meshes"
        },
    )
}

/// A row of canonical-frame pictures of one sequence's frames.
fn canonical_row(
    title: String,
    frames: &[Vec<[f32; 3]>],
) -> (String, Vec<motionkit_viz::canvas::Canvas>) {
    use crate::render::{Frame, nocs_color, render_points};
    let cells = frames
        .iter()
        .map(|p| {
            let colors: Vec<_> = p.iter().map(|&q| nocs_color(q)).collect();
            render_points(p, &colors, Frame::Canonical, 35.0, Some([0.0; 3]), 120)
        })
        .collect();
    (title, cells)
}

/// `canonical.png`: the first test sequence as the sensor saw it, its predicted and its true
/// T-NOCS (colour = true canonical coordinate, so a right prediction keeps colours in place).
fn canonical_picture(
    model: &crate::tpointnet::TPointNet,
    seq: &motionkit_data::objects::ObjectSequence,
    points: usize,
    out: &Path,
) -> Result<()> {
    use crate::render::{Frame, centre_of, nocs_color, render_points, tile};
    let (c, _, truth) = crate::canonicalize::canonicalize_rendered(model, seq, points);
    let centre = centre_of(&c.points.iter().flatten().copied().collect::<Vec<_>>(), Frame::Sensor);
    let sensor = c
        .points
        .iter()
        .zip(&truth)
        .map(|(p, t)| {
            let colors: Vec<_> = t.iter().map(|&q| nocs_color(q)).collect();
            render_points(p, &colors, Frame::Sensor, 0.0, Some(centre), 120)
        })
        .collect();
    let predicted: Vec<Vec<[f32; 3]>> =
        c.tnocs.iter().map(|f| f.iter().map(|p| [p[0], p[1], p[2]]).collect()).collect();
    let mut rows = vec![("input frames (sensor), coloured by true NOCS".to_string(), sensor)];
    let (_, mut pred_cells) = canonical_row(String::new(), &predicted);
    // colour the predictions by the truth too
    for (cell, (p, t)) in pred_cells.iter_mut().zip(predicted.iter().zip(&truth)) {
        let colors: Vec<_> = t.iter().map(|&q| nocs_color(q)).collect();
        *cell = render_points(p, &colors, Frame::Canonical, 35.0, Some([0.0; 3]), 120);
    }
    rows.push(("predicted T-NOCS".to_string(), pred_cells));
    rows.push(canonical_row("true NOCS".to_string(), &truth));
    tile(&rows).save_png(&out.join("canonical.png"))
}

/// `parts.png` (Fig. 3.12): the labelled source frame, then the target chair's frames coloured
/// by the labels carried to them and by their own true parts, all drawn at true NOCS.
fn parts_picture(example: &crate::eval::PropagationExample, out: &Path) -> Result<()> {
    use crate::propagate::Label;
    use crate::render::{Frame, render_points, tile};
    use motionkit_viz::canvas::Rgb;
    const COLORS: [Rgb; 4] =
        [Rgb(214, 39, 40), Rgb(31, 119, 180), Rgb(44, 160, 44), Rgb(255, 127, 14)];
    let color = |l: u8| COLORS[(l as usize).min(3)];
    let draw = |p: &[[f32; 3]], c: Vec<Rgb>| {
        render_points(p, &c, Frame::Canonical, 35.0, Some([0.0; 3]), 120)
    };
    let source =
        draw(&example.source_points, example.source_labels.iter().map(|&l| color(l)).collect());
    let carried = example
        .target_points
        .iter()
        .zip(&example.propagated)
        .map(|(p, l)| {
            let c = l.iter().map(|l| match l {
                Label::Part(k) => color(*k),
                Label::Unknown => Rgb(170, 170, 170),
            });
            draw(p, c.collect())
        })
        .collect();
    let truth = example
        .target_points
        .iter()
        .zip(&example.target_truth)
        .map(|(p, l)| draw(p, l.iter().map(|&k| color(k)).collect()))
        .collect();
    let rows = [
        (format!("labelled source: {}, first frame", example.source_object), vec![source]),
        (format!("carried to {} through predicted T-NOCS", example.target_object), carried),
        ("its own parts (the rule on its true NOCS)".to_string(), truth),
    ];
    tile(&rows).save_png(&out.join("parts.png"))
}

/// `reconstruction.png`: the first test sequence's true canonical frames, then each model's
/// reconstruction of all 10 frames from the sparse frames (0, 5, 9).
fn reconstruction_picture(
    models: &[crate::eval::Reconstructor],
    seq: &motionkit_data::objects::ObjectSequence,
    points: usize,
    seed: u64,
    out: &Path,
) -> Result<()> {
    let truth: Vec<Vec<[f32; 3]>> =
        (0..seq.frames).map(|f| (0..points).map(|i| seq.nocs_of(f, i)).collect()).collect();
    let mut rows = vec![canonical_row("true canonical frames".to_string(), &truth)];
    let sparse = crate::eval::sparse_frames(seq.frames);
    for m in models {
        let rec = m.reconstruct(seq, &sparse, points, seed)?;
        rows.push(canonical_row(format!("{} from frames {sparse:?}", m.label()), &rec.points));
    }
    crate::render::tile(&rows).save_png(&out.join("reconstruction.png"))
}

/// `transfer.png` (thesis Fig. 3.11): the first test sequence's shape with the motion of the
/// first sequence of another object (or its own next sequence where there is one object).
fn transfer_picture(
    model: &crate::model::Caspr,
    test: &crate::eval::TestSet,
    points: usize,
    seed: u64,
    out: &Path,
) -> Result<bool> {
    let shape = &test.sequences[0];
    let Some(motion) = test
        .sequences
        .iter()
        .find(|s| s.object_id != shape.object_id)
        .or_else(|| test.sequences.get(1))
    else {
        return Ok(false);
    };
    let raw = |s: &motionkit_data::objects::ObjectSequence| -> Vec<Vec<[f32; 3]>> {
        (0..s.frames).map(|f| (0..points).map(|i| s.point(f, i)).collect()).collect()
    };
    let truth = |s: &motionkit_data::objects::ObjectSequence| -> Vec<Vec<[f32; 3]>> {
        (0..s.frames).map(|f| (0..points).map(|i| s.nocs_of(f, i)).collect()).collect()
    };
    let (a, b) = (raw(shape), raw(motion));
    let mixed = crate::reconstruct::transfer(
        model,
        (&a, &shape.world_time),
        (&b, &motion.world_time),
        &motion.canonical_time,
        points,
        seed,
    )?;
    let rows = vec![
        canonical_row(format!("shape: {} (true canonical frames)", shape.object_id), &truth(shape)),
        canonical_row(
            format!("motion: {} (true canonical frames)", motion.object_id),
            &truth(motion),
        ),
        canonical_row(
            "CaSPR: the shape's static code with the motion's dynamic code".to_string(),
            &mixed.points,
        ),
    ];
    crate::render::tile(&rows).save_png(&out.join("transfer.png"))?;
    Ok(true)
}

/// `index.html`: every table and picture on one page.
pub(crate) fn write_index(out: &Path, pages: &[String], pictures: &[Picture]) -> Result<()> {
    let mut page = motionkit_viz::html::Page::new("CaSPR evaluation");
    for md in pages {
        page.markdown(md);
    }
    if !pictures.is_empty() {
        page.heading(1, "Pictures");
        let grid: Vec<(String, String)> =
            pictures.iter().map(|p| (p.file.clone(), p.caption.clone())).collect();
        page.image_grid(&grid, 1200);
    }
    motionkit_base::fs::write_atomic(&out.join("index.html"), page.render().as_bytes())
}

/// The sequences a run measures, each with its position in the evaluated list.
struct Measured<'a> {
    test: &'a crate::eval::TestSet,
    tallies: Vec<SequenceTally>,
    seed: u64,
}

impl Measured<'_> {
    /// Run `measure` on each measured sequence with its seed (the run's seed plus its
    /// position) and keep what `keep` makes of the result.
    fn each<T>(
        &mut self,
        mut measure: impl FnMut(&ObjectSequence, u64) -> Result<T>,
        mut keep: impl FnMut(&mut SequenceTally, T),
    ) -> Result<()> {
        for t in &mut self.tallies {
            let value =
                measure(&self.test.sequences[t.index], self.seed.wrapping_add(t.index as u64))?;
            keep(t, value);
        }
        Ok(())
    }
}

/// Measure the plan's sequences (those of `shard`), do the whole-set parts when the run is
/// whole or shard 0 (the pictures are written into the plan's `out`), and write the tallies
/// and, for a whole run, the tables and the page. `log` hears progress.
pub fn write_report(
    plan: &ReportPlan,
    shard: Shard,
    device: &motionkit_core::backend::Device,
    log: &mut dyn FnMut(&str),
) -> Result<ReportSummary> {
    use crate::eval;
    std::fs::create_dir_all(&plan.out)
        .map_err(|e| motionkit_base::Error::io(&plan.out, "create", e))?;
    let test = eval::TestSet::load(&plan.config)?;
    if test.sequences.is_empty() {
        return Err(motionkit_base::Error::invalid(
            plan.config.data.display(),
            format!("the {} split holds no sequences", plan.config.split.dir()),
        ));
    }
    let tallies = shard
        .select(test.sequences.iter().enumerate())
        .into_iter()
        .map(|(index, s)| SequenceTally {
            index,
            object_id: s.object_id.clone(),
            sequence: s.sequence,
            ..SequenceTally::default()
        })
        .collect();
    let mut measured = Measured { test: &test, tallies, seed: plan.config.seed };
    let mut whole_set = (shard.index == 0).then(WholeSet::default);
    let mut tally = EvalTally {
        note: data_note(plan, &test),
        category: test.category.clone(),
        deforming: test.deforming,
        points: plan.config.points,
        seed: plan.config.seed,
        sequences_total: test.sequences.len(),
        frames_total: test.frames(),
        shard: (!shard.is_whole()).then_some(shard),
        canonicalizers: Vec::new(),
        reconstructors: Vec::new(),
        whole_set: None,
        sequences: Vec::new(),
    };
    if test.deforming {
        // full clouds without canonical labels: only Table 3.4 applies
        for (kind, dir) in plan.reconstructors.iter().filter(|(k, _)| k == "caspr") {
            log(&format!("table 3.4: deforming sequences with {kind} from {}", dir.display()));
            let (model, _) = crate::reconstruct::load(dir, device)?;
            tally.reconstructors.push(eval::ModelInfo::of("CaSPR", dir));
            let points = plan.config.points;
            measured.each(
                |s, seed| eval::deform_frames(&model, s, points, seed),
                |t, v| t.deform.push(v),
            )?;
        }
    } else {
        tally.canonicalizers =
            measure_canonicalizers(plan, &mut measured, &mut whole_set, device, log)?;
        tally.reconstructors =
            measure_reconstructors(plan, &mut measured, &mut whole_set, device, log)?;
    }
    tally.whole_set = whole_set;
    tally.sequences = measured.tallies;
    let tables = tally.write(&plan.out)?;
    Ok(ReportSummary {
        tables,
        sequences: test.sequences.len(),
        frames: test.frames(),
        measured: tally.sequences.len(),
    })
}

/// Tables 3.1, 3.3 and 3.5: each canonicalizer on every measured sequence, the first also
/// for pose and label propagation; with `whole_set`, instance propagation and the pictures.
fn measure_canonicalizers(
    plan: &ReportPlan,
    measured: &mut Measured,
    whole_set: &mut Option<WholeSet>,
    device: &motionkit_core::backend::Device,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<crate::eval::ModelInfo>> {
    use crate::eval;
    let points = plan.config.points;
    let mut infos = Vec::new();
    for (k, dir) in plan.canonicalizers.iter().enumerate() {
        log(&format!("table 3.1: canonicalizing with {}", dir.display()));
        let (model, info) = eval::load_canonicalizer(dir, device)?;
        infos.push(info);
        let m = &model;
        if k > 0 {
            measured.each(
                |s, _| Ok(eval::canonical_frames(m, s, points)),
                |t, v| t.canonical.push(v),
            )?;
            continue;
        }
        log("tables 3.3 and 3.5: pose from T-NOCS and ICP, label propagation");
        // the first canonicalizer's coordinates, kept for instance propagation
        let mut known: Vec<Option<eval::Canonical>> =
            (0..measured.test.sequences.len()).map(|_| None).collect();
        let keep_coordinates = whole_set.is_some();
        measured.each(
            |s, seed| Ok(eval::first_canonicalizer_frames(m, s, points, seed)),
            |t, v| {
                t.canonical.push(v.canonical);
                t.pose = Some(v.pose);
                t.temporal = Some(v.temporal);
                if keep_coordinates {
                    known[t.index] = Some(v.coordinates);
                }
            },
        )?;
        let Some(whole) = whole_set.as_mut() else { continue };
        if let Some(i) = eval::instance_propagation(m, measured.test, &plan.config, known) {
            parts_picture(&i.example, &plan.out)?;
            whole.pictures.push(Picture {
                file: "parts.png".to_string(),
                caption: format!(
                    "chair parts carried from {} to {} through T-NOCS (legs red, seat blue, back green, arms orange; unknown grey)",
                    i.example.source_object, i.example.target_object
                ),
            });
            whole.instance = Some(i.row);
        }
        canonical_picture(m, &measured.test.sequences[0], points, &plan.out)?;
        whole.pictures.push(Picture {
            file: "canonical.png".to_string(),
            caption: format!("canonicalization by {}", motionkit_base::assets::shown(dir)),
        });
    }
    Ok(infos)
}

/// Table 3.2 and the arrow of time: each reconstructor on every measured sequence; with
/// `whole_set`, the transfer and reconstruction pictures.
fn measure_reconstructors(
    plan: &ReportPlan,
    measured: &mut Measured,
    whole_set: &mut Option<WholeSet>,
    device: &motionkit_core::backend::Device,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<crate::eval::ModelInfo>> {
    use crate::eval;
    let (points, seed) = (plan.config.points, plan.config.seed);
    let (mut infos, mut models) = (Vec::new(), Vec::new());
    for (kind, dir) in &plan.reconstructors {
        log(&format!("table 3.2: reconstructing with {kind} from {}", dir.display()));
        let model = eval::load_reconstructor(kind, dir, device)?;
        infos.push(eval::ModelInfo::of(model.label(), dir));
        let m = &model;
        measured.each(
            |s, seed| eval::reconstruction_frames(m, s, points, seed),
            |t, v| t.reconstruction.push(v),
        )?;
        if let eval::Reconstructor::Caspr(caspr) = &model {
            log("arrow of time");
            measured.each(
                |s, seed| eval::arrow_frames(caspr, s, points, seed),
                |t, v| t.arrow = Some(v),
            )?;
            if let Some(whole) = whole_set.as_mut()
                && transfer_picture(caspr, measured.test, points, seed, &plan.out)?
            {
                whole.pictures.push(Picture {
                    file: "transfer.png".to_string(),
                    caption: "shape and motion transfer".to_string(),
                });
            }
        }
        models.push(model);
    }
    if let Some(whole) = whole_set.as_mut()
        && !models.is_empty()
    {
        reconstruction_picture(&models, &measured.test.sequences[0], points, seed, &plan.out)?;
        whole.pictures.push(Picture {
            file: "reconstruction.png".to_string(),
            caption: "reconstruction from 3 frames".to_string(),
        });
    }
    Ok(infos)
}
