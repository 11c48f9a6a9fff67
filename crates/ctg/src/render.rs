//! Pictures of sampled scenes: the map, every vehicle's past, the other samples faint, and the
//! filtered sample in green where a vehicle satisfies every rule and red where it violates one;
//! an animation of the filtered sample.

use motionkit_data::roadnet::MapRaster;
use motionkit_data::traffic::TrafficScene;
use motionkit_geometry::{OrientedBox, P2};
use motionkit_viz::traffic::{FutureSet, Highlight, paint_map, scenario, view_around};
use motionkit_viz::{Canvas, Rgb};

use crate::sample::ScenePlans;

pub const SATISFIED: Rgb = Rgb(40, 200, 90);
/// Magenta, apart from the ego's red box.
pub const VIOLATED: Rgb = Rgb(225, 60, 225);
const OTHER_SAMPLES: Rgb = Rgb(180, 200, 255);
/// Half side of the pictured square around the ego vehicle (m).
const HALF_VIEW: f64 = 45.0;

/// Whether vehicle `a` of the chosen sample satisfies every rule that constrains it.
pub fn satisfied(plans: &ScenePlans, a: usize) -> bool {
    (0..plans.robustness.len())
        .all(|r| !plans.applies[r][a] || plans.robustness[r][plans.chosen][a] >= 0.0)
}

/// The scene with its samples; `goals` are drawn as rings.
pub fn scene_picture(
    map: &MapRaster,
    scene: &TrafficScene,
    plans: &ScenePlans,
    goals: &[P2],
    title: &str,
    px: usize,
) -> Canvas {
    let chosen = &plans.states[plans.chosen];
    let pick = |want: bool| -> Vec<Vec<[f64; 4]>> {
        (0..chosen.len())
            .map(|a| if satisfied(plans, a) == want { chosen[a].clone() } else { Vec::new() })
            .collect()
    };
    let (good, bad) = (pick(true), pick(false));
    // boxes where the vehicles end up
    let last = chosen.first().map(|t| t.len().saturating_sub(1));
    let sets = [
        FutureSet { label: "satisfies the rules", color: SATISFIED, futures: &good, box_at: last },
        FutureSet { label: "violates a rule", color: VIOLATED, futures: &bad, box_at: last },
    ];
    let mut c =
        scenario(map, scene, &sets, Highlight::default(), title, view_around(scene, HALF_VIEW, px));
    let c0 = scene.past - 1;
    let others = plans.states.iter().enumerate().filter(|(s, _)| *s != plans.chosen);
    for (_, sample) in others {
        for (a, traj) in sample.iter().enumerate() {
            let mut pts = vec![[scene.vehicles[a].states[c0][0], scene.vehicles[a].states[c0][1]]];
            pts.extend(traj.iter().map(|x| [x[0], x[1]]));
            c.polyline(&pts, OTHER_SAMPLES, 1.0, 0.35);
        }
    }
    for g in goals {
        c.circle(*g, 2.0, 4.0, Rgb(255, 230, 0), 0.8);
    }
    c
}

/// Frames of the filtered sample: boxes moving along it, trails behind them.
pub fn animation(
    map: &MapRaster,
    scene: &TrafficScene,
    plans: &ScenePlans,
    px: usize,
) -> Vec<Canvas> {
    let view = view_around(scene, HALF_VIEW, px);
    let mut base = Canvas::new(view, Rgb(70, 95, 70));
    paint_map(&mut base, map);
    let chosen = &plans.states[plans.chosen];
    let c0 = scene.past - 1;
    let steps = chosen.first().map(|t| t.len()).unwrap_or(0);
    (0..=steps)
        .map(|t| {
            let mut c = base.clone();
            for (a, v) in scene.vehicles.iter().enumerate() {
                let col = if satisfied(plans, a) { SATISFIED } else { VIOLATED };
                let mut pts: Vec<P2> = v.states[..=c0].iter().map(|s| [s[0], s[1]]).collect();
                pts.extend(chosen[a][..t].iter().map(|s| [s[0], s[1]]));
                c.polyline(&pts, col, 2.0, 0.8);
                let s = if t == 0 { v.states[c0] } else { chosen[a][t - 1] };
                c.oriented_box(
                    &OrientedBox::new([s[0], s[1]], s[2], v.length, v.width),
                    col,
                    0.7,
                    Rgb(20, 20, 20),
                );
            }
            c.text(
                6,
                6,
                &format!("{} t = {:.1} s", scene.id, t as f64 * scene.dt),
                Rgb(255, 255, 255),
                2,
            );
            c
        })
        .collect()
}
