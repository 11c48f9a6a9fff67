//! Pictures of traffic scenes and scenarios: the map layers under the vehicles' boxes, their
//! past in grey and one or more futures in colour.

use motionkit_data::roadnet::MapRaster;
use motionkit_geometry::{OrientedBox, P2};
pub use motionkit_viz::traffic::{
    ATTACKER, EGO, FutureSet, hstack, paint_map, scenario, view_around,
};
use motionkit_viz::{Canvas, Rgb, View};

/// What every panel of a scenario shares: the map, the vehicles' past and sizes, the view.
pub struct PanelBase<'a> {
    pub map: &'a MapRaster,
    pub past: &'a [Vec<[f64; 4]>],
    pub lw: &'a [[f64; 2]],
    pub view: View,
}

/// One panel: the map, every vehicle's past (grey) and `future` (ego red, attacker orange,
/// others blue), boxes at the last past frame and, if given, at future frame `box_at`.
pub fn panel(
    base: &PanelBase,
    future: &[Vec<[f64; 4]>],
    attacker: Option<usize>,
    box_at: Option<usize>,
    title: &str,
) -> Canvas {
    let PanelBase { map, past, lw, view } = *base;
    let mut c = Canvas::new(view, Rgb(70, 95, 70));
    paint_map(&mut c, map);
    let bx = |s: &[f64; 4], i: usize| OrientedBox::new([s[0], s[1]], s[2], lw[i][0], lw[i][1]);
    for (i, p) in past.iter().enumerate() {
        let col = if i == 0 {
            EGO
        } else if Some(i) == attacker {
            ATTACKER
        } else {
            Rgb(60, 110, 220)
        };
        let pts: Vec<P2> = p.iter().map(|s| [s[0], s[1]]).collect();
        c.polyline(&pts, Rgb(40, 40, 40), 2.0, 0.8);
        if let Some(f) = future.get(i) {
            let mut pts: Vec<P2> = vec![[p[p.len() - 1][0], p[p.len() - 1][1]]];
            pts.extend(f.iter().map(|s| [s[0], s[1]]));
            c.polyline(&pts, col, if i == 0 || Some(i) == attacker { 3.0 } else { 2.0 }, 0.9);
            if let Some(t) = box_at
                && let Some(s) = f.get(t)
            {
                c.oriented_box(&bx(s, i), col, 0.8, Rgb(255, 255, 255));
            }
        }
        c.oriented_box(&bx(&p[p.len() - 1], i), col, 0.5, Rgb(20, 20, 20));
    }
    c.text(6, 6, title, Rgb(255, 255, 255), 2);
    c
}

/// The picture of a generated scenario: initial | adversarial | solution.
pub fn scenario_picture(map: &MapRaster, s: &crate::scenario::Scenario) -> Canvas {
    let e = s.past[0][s.past[0].len() - 1];
    let half = 40.0;
    let view = View::new([e[0] - half, e[1] - half], [e[0] + half, e[1] + half], 420, 420);
    let base = PanelBase { map, past: &s.past, lw: &s.lw, view };
    let mut panels = vec![panel(&base, &s.fut_init, None, None, "initial")];
    if let Some(adv) = &s.fut_adv {
        let title = match s.attack_t {
            Some(t) => format!("adversarial: hit at {:.1}s", (t + 1) as f64 * s.dt),
            None => "adversarial: no collision".to_string(),
        };
        panels.push(panel(&base, adv, s.attack_agt, s.attack_t, &title));
    }
    if let Some(sol) = &s.fut_sol {
        let title =
            if s.solution_found == Some(true) { "solution" } else { "solution: none found" };
        panels.push(panel(&base, sol, s.attack_agt, s.attack_t, title));
    }
    hstack(&panels)
}
