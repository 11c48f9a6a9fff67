//! Pictures of traffic scenes: the road map layers (drivable area, lane and road dividers)
//! under the vehicles' boxes, their past in grey and sets of futures in colour (STRIVE's
//! scenarios, CTG's samples).

use motionkit_data::roadnet::{DRIVABLE, LANE_DIVIDER, MapRaster, ROAD_DIVIDER};
use motionkit_data::traffic::TrafficScene;
use motionkit_geometry::{OrientedBox, P2};

use crate::{Canvas, Rgb, View};

/// One set of future trajectories to draw (`[vehicle][t] = [x, y, heading, speed]`).
pub struct FutureSet<'a> {
    pub label: &'a str,
    pub color: Rgb,
    pub futures: &'a [Vec<[f64; 4]>],
    /// Draw boxes at this future step (for example the collision step).
    pub box_at: Option<usize>,
}

pub const EGO: Rgb = Rgb(220, 40, 40);
pub const ATTACKER: Rgb = Rgb(250, 150, 20);

/// Paint the map layers (drivable grey, lane dividers white, road dividers yellow, off-road
/// green) under the whole canvas.
pub fn paint_map(c: &mut Canvas, map: &MapRaster) {
    let (w, h) = (c.width(), c.height());
    let view = c.view;
    for y in 0..h {
        for x in 0..w {
            let p = view.world([x as f64 + 0.5, y as f64 + 0.5]);
            let v = map.at(p);
            let col = if v & ROAD_DIVIDER != 0 {
                Rgb(230, 200, 60)
            } else if v & LANE_DIVIDER != 0 {
                Rgb(250, 250, 250)
            } else if v & DRIVABLE != 0 {
                Rgb(150, 155, 165)
            } else {
                Rgb(70, 95, 70)
            };
            c.blend(x as i64, y as i64, col, 1.0);
        }
    }
}

/// A square view of `half` metres around the ego at the last past frame.
pub fn view_around(scene: &TrafficScene, half: f64, px: usize) -> View {
    let e = scene.vehicles[scene.ego].states[scene.past - 1];
    View::new([e[0] - half, e[1] - half], [e[0] + half, e[1] + half], px, px)
}

/// Which vehicles a picture highlights in every set (the others take the set's colour).
#[derive(Clone, Copy, Debug, Default)]
pub struct Highlight {
    /// Drawn red (STRIVE's planner-controlled ego).
    pub ego: Option<usize>,
    /// Drawn orange (STRIVE's adversary).
    pub attacker: Option<usize>,
}

/// Draw the map, every vehicle's past (grey) and boxes at the last past frame, then each
/// future set.
pub fn scenario(
    map: &MapRaster,
    scene: &TrafficScene,
    sets: &[FutureSet],
    highlight: Highlight,
    title: &str,
    view: View,
) -> Canvas {
    let Highlight { ego, attacker } = highlight;
    let mut c = Canvas::new(view, Rgb(70, 95, 70));
    paint_map(&mut c, map);
    let bx = |s: &[f64; 4], i: usize| {
        OrientedBox::new([s[0], s[1]], s[2], scene.vehicles[i].length, scene.vehicles[i].width)
    };
    for (i, v) in scene.vehicles.iter().enumerate() {
        let past: Vec<P2> = v.states[..scene.past].iter().map(|s| [s[0], s[1]]).collect();
        c.polyline(&past, Rgb(40, 40, 40), 2.0, 0.8);
        let fill = if Some(i) == ego {
            EGO
        } else if Some(i) == attacker {
            ATTACKER
        } else {
            Rgb(60, 110, 220)
        };
        c.oriented_box(&bx(&v.states[scene.past - 1], i), fill, 0.6, Rgb(20, 20, 20));
    }
    for set in sets {
        for (i, f) in set.futures.iter().enumerate() {
            let mut pts: Vec<P2> = vec![[
                scene.vehicles[i].states[scene.past - 1][0],
                scene.vehicles[i].states[scene.past - 1][1],
            ]];
            pts.extend(f.iter().map(|s| [s[0], s[1]]));
            let (col, w) = if Some(i) == ego {
                (EGO, 3.0)
            } else if Some(i) == attacker {
                (ATTACKER, 3.0)
            } else {
                (set.color, 2.0)
            };
            c.polyline(&pts, col, w, 0.9);
            if let Some(t) = set.box_at
                && let Some(s) = f.get(t)
            {
                c.oriented_box(&bx(s, i), col, 0.35, set.color);
            }
        }
    }
    c.text(6, 6, title, Rgb(255, 255, 255), 2);
    let mut y = 26;
    for set in sets {
        c.text(6, y, set.label, set.color, 1);
        y += 12;
    }
    c
}

/// Place canvases side by side (same height).
pub fn hstack(panels: &[Canvas]) -> Canvas {
    // a dark gap between panels, so that neighbouring maps do not run into each other
    const GAP: usize = 3;
    let h = panels.iter().map(|p| p.height()).max().unwrap_or(1);
    let w: usize =
        panels.iter().map(|p| p.width()).sum::<usize>() + GAP * panels.len().saturating_sub(1);
    let mut out = Canvas::new(View::new([0.0, 0.0], [w as f64, h as f64], w, h), Rgb(0, 0, 0));
    let mut x0 = 0;
    for p in panels {
        for y in 0..p.height() {
            for x in 0..p.width() {
                let s = (y * p.width() + x) * 4;
                let d = (y * w + x0 + x) * 4;
                out.rgba[d..d + 4].copy_from_slice(&p.rgba[s..s + 4]);
            }
        }
        x0 += p.width() + GAP;
    }
    out
}
