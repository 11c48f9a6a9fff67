//! Pictures of TRACE scenes: map, obstacles, pasts, sampled futures (faint), chosen futures (bold),
//! goals; and GIF frames of closed-loop rollouts.

use motionkit_data::Scene;
use motionkit_geometry::P2;
use motionkit_viz::{Canvas, Rgb, View, palette};

use crate::sample::Plans;

/// A view covering the agents' pasts and plans with a margin.
pub fn scene_view(scene: &Scene, plans: Option<&Plans>, t: usize, px: usize) -> View {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut add = |p: P2| {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    };
    for a in &scene.agents {
        for f in t.saturating_sub(30)..=t {
            if let Some(p) = a.at(f) {
                add(p);
            }
        }
    }
    if let Some(pl) = plans {
        for a in &pl.world {
            for s in a {
                for p in s {
                    add(*p);
                }
            }
        }
    }
    if !lo[0].is_finite() {
        lo = [-10.0, -10.0];
        hi = [10.0, 10.0];
    }
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0 + 3.0).max(8.0);
    View::new([c[0] - half, c[1] - half], [c[0] + half, c[1] + half], px, px)
}

/// Draw the static map and obstacles.
pub fn draw_map(c: &mut Canvas, scene: &Scene) {
    if let Some(m) = &scene.map {
        c.draw_raster(&m.occupancy, |v| (v == 1).then_some((Rgb(70, 70, 70), 1.0)));
    }
    for o in &scene.obstacles {
        c.stroke_polygon(o, Rgb(30, 30, 30), 1.0, 1.0);
    }
}

/// Render a scene at frame `t` with plans (faint samples, bold chosen) and optional goals.
pub fn render_plans(
    scene: &Scene,
    t: usize,
    plans: &Plans,
    goals: Option<&[P2]>,
    title: &str,
    px: usize,
) -> Canvas {
    let view = scene_view(scene, Some(plans), t, px);
    let mut c = Canvas::new(view, Rgb(250, 250, 248));
    draw_map(&mut c, scene);
    for (i, &ag) in plans.agents.iter().enumerate() {
        let col = palette(i);
        for (si, s) in plans.world[i].iter().enumerate() {
            if si != plans.chosen[i] {
                c.polyline(s, col, 1.0, 0.25);
            }
        }
        let tr = &scene.agents[ag];
        let past: Vec<P2> = (t.saturating_sub(30)..=t).filter_map(|f| tr.at(f)).collect();
        c.polyline(&past, Rgb(20, 20, 20), 2.0, 0.8);
        let mut chosen = vec![past.last().copied().unwrap_or([0.0, 0.0])];
        chosen.extend_from_slice(&plans.world[i][plans.chosen[i]]);
        c.polyline(&chosen, col, 2.5, 1.0);
        // the pedestrian's id beside it and beside its goal, so that each goal can be matched
        // to its pedestrian however many there are
        let label = tr.id.to_string();
        if let Some(p) = past.last() {
            c.circle(*p, tr.radius, 3.0, col, 0.9);
            // beside the disc, however large the zoom draws it
            let (q, r) = (c.view.px(*p), (tr.radius * c.view.scale()).max(3.0) as i64);
            c.text(q[0] as i64 + r + 2, q[1] as i64 - r - 8, &label, col, 1);
        }
        if let Some(g) = goals {
            let p = g[i];
            c.polyline(&[[p[0] - 0.5, p[1] - 0.5], [p[0] + 0.5, p[1] + 0.5]], col, 2.0, 1.0);
            c.polyline(&[[p[0] - 0.5, p[1] + 0.5], [p[0] + 0.5, p[1] - 0.5]], col, 2.0, 1.0);
            let (q, half) = (c.view.px(p), (0.5 * c.view.scale()).max(3.0) as i64);
            c.text(q[0] as i64 + half + 2, q[1] as i64 + half - 4, &label, col, 1);
        }
    }
    c.text(6, 6, title, Rgb(0, 0, 0), 1);
    let m = view.scale();
    let bar = 5.0 * m;
    let y = px as i64 - 12;
    c.polyline(
        &[view.world([8.0, y as f64]), view.world([8.0 + bar, y as f64])],
        Rgb(0, 0, 0),
        2.0,
        1.0,
    );
    c.text(12 + bar as i64, y - 4, "5 m", Rgb(0, 0, 0), 1);
    c
}

/// Frames of an executed rollout (every frame from `t0`), agents as discs with trails.
pub fn rollout_frames(
    scene: &Scene,
    agents: &[usize],
    t0: usize,
    t1: usize,
    px: usize,
) -> Vec<Canvas> {
    let view = scene_view(scene, None, t1, px);
    let mut base = Canvas::new(view, Rgb(250, 250, 248));
    draw_map(&mut base, scene);
    (t0..=t1)
        .map(|t| {
            let mut c = base.clone();
            for (i, &ag) in agents.iter().enumerate() {
                let tr = &scene.agents[ag];
                let trail: Vec<P2> = (t.saturating_sub(30)..=t).filter_map(|f| tr.at(f)).collect();
                c.polyline(&trail, palette(i), 2.0, 0.6);
                if let Some(p) = tr.at(t) {
                    c.circle(p, tr.radius, 3.0, palette(i), 1.0);
                }
            }
            c.text(6, 6, &format!("t = {:.1} s", t as f64 * scene.dt), Rgb(0, 0, 0), 1);
            c
        })
        .collect()
}
