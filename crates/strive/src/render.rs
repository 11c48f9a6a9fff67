//! Pictures of traffic scenes and scenarios: the map layers under the vehicles' boxes, their
//! past in grey and one or more futures in colour.
//!
//! A scenario's panels share one view, framed around everything a reader needs to see who hit
//! whom: the ego's and the attacker's past and every future drawn, and the collision point
//! (marked with a ring). The ego's and the attacker's futures carry a tick every second.

use motionkit_data::roadnet::MapRaster;
use motionkit_geometry::{OrientedBox, P2};
pub use motionkit_viz::traffic::{
    ATTACKER, EGO, FutureSet, hstack, paint_map, scenario, view_around,
};
use motionkit_viz::{Canvas, Rgb, View};

use crate::scenario::Scenario;

/// Colour of the collision marker.
pub const COLLISION: Rgb = Rgb(255, 235, 40);
/// Pixels of a scenario panel's side.
const PANEL_PX: usize = 420;
/// Metres of margin around the framed points, and the smallest half side of the view.
const MARGIN: f64 = 8.0;
const MIN_HALF: f64 = 20.0;

/// What every panel of a scenario shares: the map, the vehicles' past and sizes, the view.
pub struct PanelBase<'a> {
    pub map: &'a MapRaster,
    pub past: &'a [Vec<[f64; 4]>],
    pub lw: &'a [[f64; 2]],
    pub view: View,
    /// Frames between time ticks on the ego's and the attacker's futures (0: none).
    pub tick_every: usize,
    /// Seconds per frame (for the tick labels).
    pub dt: f64,
}

/// What one panel shows on top of the shared base.
pub struct PanelContent<'a> {
    pub future: &'a [Vec<[f64; 4]>],
    pub attacker: Option<usize>,
    /// Future frame at which boxes are drawn (the collision).
    pub box_at: Option<usize>,
    /// Where to draw the collision ring.
    pub collision: Option<P2>,
    pub title: &'a str,
}

fn colour(i: usize, attacker: Option<usize>) -> Rgb {
    if i == 0 {
        EGO
    } else if Some(i) == attacker {
        ATTACKER
    } else {
        Rgb(60, 110, 220)
    }
}

/// One panel: the map, every vehicle's past (grey) and future (ego red, attacker orange,
/// others blue), boxes at the last past frame and at `box_at`, ticks and the collision ring.
pub fn panel(base: &PanelBase, content: &PanelContent) -> Canvas {
    let PanelBase { map, past, lw, view, .. } = *base;
    let PanelContent { future, attacker, box_at, collision, title } = *content;
    let mut c = Canvas::new(view, Rgb(70, 95, 70));
    paint_map(&mut c, map);
    let bx = |s: &[f64; 4], i: usize| OrientedBox::new([s[0], s[1]], s[2], lw[i][0], lw[i][1]);
    // others first, so the ego and the attacker are drawn on top
    let mut order: Vec<usize> =
        (0..past.len()).filter(|&i| i != 0 && Some(i) != attacker).collect();
    order.extend(attacker);
    order.push(0);
    for i in order {
        let (p, col) = (&past[i], colour(i, attacker));
        let main = i == 0 || Some(i) == attacker;
        let pts: Vec<P2> = p.iter().map(|s| [s[0], s[1]]).collect();
        c.polyline(&pts, Rgb(40, 40, 40), 2.0, 0.8);
        if let Some(f) = future.get(i) {
            let mut pts: Vec<P2> = vec![[p[p.len() - 1][0], p[p.len() - 1][1]]];
            pts.extend(f.iter().map(|s| [s[0], s[1]]));
            c.polyline(&pts, col, if main { 3.0 } else { 2.0 }, 0.9);
            if main {
                ticks(&mut c, f, col, base);
            }
            if let Some(s) = box_at.and_then(|t| f.get(t)) {
                c.oriented_box(&bx(s, i), col, 0.8, Rgb(255, 255, 255));
            }
        }
        c.oriented_box(&bx(&p[p.len() - 1], i), col, 0.5, Rgb(20, 20, 20));
    }
    if let Some(at) = collision {
        ring(&mut c, at, 3.5, COLLISION);
    }
    c.text(6, 6, title, Rgb(255, 255, 255), 2);
    c
}

/// A dot every `tick_every` frames of `future`, labelled with its time in seconds.
fn ticks(c: &mut Canvas, future: &[[f64; 4]], col: Rgb, base: &PanelBase) {
    if base.tick_every == 0 {
        return;
    }
    let mut labelled: Option<P2> = None;
    for f in (base.tick_every - 1..future.len()).step_by(base.tick_every) {
        let s = future[f];
        c.circle([s[0], s[1]], 0.0, 3.5, Rgb(255, 255, 255), 1.0);
        c.circle([s[0], s[1]], 0.0, 2.0, col, 1.0);
        // a vehicle that stands still piles its ticks up: label only ticks 12 px apart
        let px = c.view.px([s[0], s[1]]);
        if labelled.is_some_and(|q| (q[0] - px[0]).hypot(q[1] - px[1]) < 12.0) {
            continue;
        }
        labelled = Some(px);
        let label = format!("{}", ((f + 1) as f64 * base.dt).round());
        c.text(px[0] as i64 + 5, px[1] as i64 - 4, &label, Rgb(255, 255, 255), 1);
    }
}

/// A ring of radius `r` metres (at least 7 px) around `at`, in `col` with a dark outline.
fn ring(c: &mut Canvas, at: P2, r: f64, col: Rgb) {
    let r = r.max(7.0 / c.view.scale());
    let pts = |r: f64| -> Vec<P2> {
        (0..=32)
            .map(|k| {
                let a = k as f64 / 32.0 * std::f64::consts::TAU;
                [at[0] + r * a.cos(), at[1] + r * a.sin()]
            })
            .collect()
    };
    c.polyline(&pts(r), Rgb(20, 20, 20), 5.0, 0.9);
    c.polyline(&pts(r), col, 3.0, 1.0);
}

/// Where the ego and the attacker meet: the midpoint of their centres at the collision frame.
pub fn collision_point(s: &Scenario) -> Option<P2> {
    let (a, t) = (s.attack_agt?, s.attack_t?);
    let adv = s.fut_adv.as_ref()?;
    let (e, o) = (adv.first()?.get(t)?, adv.get(a)?.get(t)?);
    Some([0.5 * (e[0] + o[0]), 0.5 * (e[1] + o[1])])
}

/// The view shared by a scenario's panels: a square around the ego's and the attacker's past
/// and every future drawn, and the collision point, with a margin.
pub fn scenario_view(s: &Scenario, px: usize) -> View {
    let mut pts: Vec<P2> = vec![];
    let slots: Vec<usize> = std::iter::once(0).chain(s.attack_agt).collect();
    let futures = [Some(&s.fut_init), s.fut_adv.as_ref(), s.fut_sol.as_ref()];
    for &i in &slots {
        pts.extend(s.past.get(i).into_iter().flatten().map(|st| [st[0], st[1]]));
        for f in futures.iter().flatten() {
            pts.extend(f.get(i).into_iter().flatten().map(|st| [st[0], st[1]]));
        }
    }
    pts.extend(collision_point(s));
    let lo = pts.iter().fold([f64::MAX; 2], |m, p| [m[0].min(p[0]), m[1].min(p[1])]);
    let hi = pts.iter().fold([f64::MIN; 2], |m, p| [m[0].max(p[0]), m[1].max(p[1])]);
    let centre = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let half = (0.5 * (hi[0] - lo[0]).max(hi[1] - lo[1]) + MARGIN).max(MIN_HALF);
    View::new([centre[0] - half, centre[1] - half], [centre[0] + half, centre[1] + half], px, px)
}

/// The picture of a generated scenario: initial | adversarial | solution.
pub fn scenario_picture(map: &MapRaster, s: &Scenario) -> Canvas {
    let base = PanelBase {
        map,
        past: &s.past,
        lw: &s.lw,
        view: scenario_view(s, PANEL_PX),
        tick_every: (1.0 / s.dt).round().max(1.0) as usize,
        dt: s.dt,
    };
    let hit = collision_point(s);
    let attacker = s.attack_agt;
    let initial = PanelContent {
        future: &s.fut_init,
        attacker,
        box_at: None,
        collision: None,
        title: "initial",
    };
    let mut panels = vec![panel(&base, &initial)];
    if let Some(adv) = &s.fut_adv {
        let title = match s.attack_t {
            Some(t) => format!("adversarial: hit at {:.1}s", (t + 1) as f64 * s.dt),
            None => "adversarial: no collision".to_string(),
        };
        let content = PanelContent {
            future: adv,
            attacker,
            box_at: s.attack_t,
            collision: hit,
            title: &title,
        };
        panels.push(panel(&base, &content));
    }
    if let Some(sol) = &s.fut_sol {
        let title =
            if s.solution_found == Some(true) { "solution" } else { "solution: none found" };
        // the solution's boxes at the time of the adversarial collision, which it avoids
        let content =
            PanelContent { future: sol, attacker, box_at: s.attack_t, collision: None, title };
        panels.push(panel(&base, &content));
    }
    hstack(&panels)
}
