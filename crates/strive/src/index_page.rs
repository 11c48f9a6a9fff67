//! The page over an attack run's output directory: the collision-cluster histogram (Fig. 4.6)
//! and every scene's picture, filtered and failed scenes included with their reason.

use crate::cluster::label;
use crate::generate::{Summary, SummaryRow};
use crate::scenario::Status;

/// Bar chart of scenarios per cluster: solvable (green) and unsolvable (red), as Fig. 4.6.
pub fn histogram(s: &Summary, centres: &[[f64; 4]]) -> motionkit_viz::Canvas {
    use motionkit_geometry::Polygon;
    use motionkit_viz::{Canvas, Rgb, View};
    let (w, h) = (640usize, 300usize);
    let mut c = Canvas::new(View::new([0.0, 0.0], [w as f64, h as f64], w, h), Rgb(255, 255, 255));
    let counts: Vec<(usize, usize)> = (0..centres.len())
        .map(|k| {
            let m: Vec<&SummaryRow> = s.rows.iter().filter(|r| r.cluster == Some(k)).collect();
            (m.iter().filter(|r| r.solution_found == Some(true)).count(), m.len())
        })
        .collect();
    let max = counts.iter().map(|c| c.1).max().unwrap_or(1).max(1) as f64;
    let bw = (w as f64 - 40.0) / centres.len().max(1) as f64;
    let rect = |x0: f64, y0: f64, x1: f64, y1: f64| {
        Polygon::new(vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    };
    for (k, (solved, total)) in counts.iter().enumerate() {
        let x0 = 20.0 + k as f64 * bw + 4.0;
        let x1 = x0 + bw - 8.0;
        let base = 70.0;
        let hs = (h as f64 - 100.0) * *solved as f64 / max;
        let ht = (h as f64 - 100.0) * *total as f64 / max;
        c.fill_polygon(&rect(x0, base, x1, base + hs), Rgb(60, 170, 80), 1.0);
        c.fill_polygon(&rect(x0, base + hs, x1, base + ht), Rgb(210, 60, 60), 1.0);
        let px = c.view.px([x0, base]);
        let lab = label(&centres[k]);
        for (li, part) in lab.split([' ', ',']).filter(|p| !p.is_empty()).enumerate() {
            c.text(px[0] as i64, px[1] as i64 + 4 + 10 * li as i64, part, Rgb(0, 0, 0), 1);
        }
        let top = c.view.px([x0, base + ht]);
        c.text(top[0] as i64, top[1] as i64 - 10, &format!("{total}"), Rgb(0, 0, 0), 1);
    }
    c.text(
        8,
        6,
        &format!("collision clusters vs {} (green: solvable, red: not)", s.planner),
        Rgb(0, 0, 0),
        1,
    );
    c
}

/// The run's page: counts, the cluster table and histogram, and every finished scene.
pub fn html(s: &Summary, centres: &[[f64; 4]]) -> String {
    let mut page = motionkit_viz::html::Page::new(&format!(
        "STRIVE scenarios against the {} planner",
        s.planner
    ));
    let n = s.rows.len();
    let coll = s.rows.iter().filter(|r| r.status == Status::Collision).count();
    let filt = s.rows.iter().filter(|r| r.status == Status::Filtered).count();
    let failed = s.rows.iter().filter(|r| r.status == Status::Failed).count();
    let sol = s.rows.iter().filter(|r| r.solution_found == Some(true)).count();
    if let Some(note) = s.partial_note() {
        page.paragraph(&note);
    }
    // no timings on the page: a resumed run writes the same page as an uninterrupted one
    page.paragraph(&format!(
        "{n} scenes ({:?} method, seed {}, batches of {}): {filt} filtered out, {failed} failed, {coll} of {} optimized scenes made the planner collide, {sol} of those with a solution.",
        s.method,
        s.seed,
        s.batch,
        n - filt - failed,
    ));
    page.heading(2, "Collision clusters (k-means, k = 10, labelled by geometry)");
    let mut rows = vec![];
    for (c, centre) in centres.iter().enumerate() {
        let members: Vec<&SummaryRow> = s.rows.iter().filter(|r| r.cluster == Some(c)).collect();
        let solved = members.iter().filter(|r| r.solution_found == Some(true)).count();
        let bar = "#".repeat(members.len());
        rows.push(vec![
            c.to_string(),
            label(centre).to_string(),
            members.len().to_string(),
            solved.to_string(),
            bar,
        ]);
    }
    page.table(
        &[
            "cluster".into(),
            "label".into(),
            "scenarios".into(),
            "solvable".into(),
            "histogram".into(),
        ],
        &rows,
    );
    page.image_grid(&[("clusters.png".to_string(), "scenarios per cluster".to_string())], 640);
    page.heading(2, "Optimized scenes");
    let optimized: Vec<&SummaryRow> =
        s.rows.iter().filter(|r| !matches!(r.status, Status::Filtered | Status::Failed)).collect();
    page.image_grid(&captioned(&optimized), 900);
    for (status, title) in [
        (Status::Failed, "Scenes whose planner failed"),
        (Status::Filtered, "Scenes filtered out by the feasibility test"),
    ] {
        let rows: Vec<&SummaryRow> = s.rows.iter().filter(|r| r.status == status).collect();
        if !rows.is_empty() {
            page.heading(2, &format!("{title} ({})", rows.len()));
            page.image_grid(&captioned(&rows), 900);
        }
    }
    page.render()
}

/// Each scene's picture with a caption: its cluster and solution, or its status and reason.
fn captioned(rows: &[&SummaryRow]) -> Vec<(String, String)> {
    rows.iter()
        .map(|r| {
            let cap = match (&r.label, r.solution_found) {
                (Some(l), Some(f)) => {
                    format!("{}: {l}, solution {}", r.id, if f { "found" } else { "not found" })
                }
                _ => format!(
                    "{}: {}{}",
                    r.id,
                    r.status,
                    r.reason.as_ref().map(|x| format!(" ({x})")).unwrap_or_default()
                ),
            };
            let offroad =
                if r.planner_offroad == Some(true) { "; the planner left the road" } else { "" };
            (format!("img/{}.png", r.id), format!("{cap}{offroad}"))
        })
        .collect()
}
