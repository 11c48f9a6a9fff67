//! Table 5.1 on held-out ORCA-Maps scenes: guidance error, obstacle and agent collision rates and
//! realism EMDs, for VAE, TRACE-Filter, TRACE-Noisy and TRACE under each guidance setting.

use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_data::Scene;
use motionkit_eval as ev;
use motionkit_geometry::P2;
use serde::Serialize;

use crate::config::TraceConfig;
use crate::guidance::{GuideKind, GuideTerm};
use crate::model::TraceModel;
use crate::sample::{
    GuideMode, PlanRequest, Plans, SampleOpts, plannable, rescore, sample_scene, sdf_values_tensor,
};
use crate::vae::{LatentOpts, VaeConfig, VaeModel, plan_scene};

/// Guidance settings of the table's row groups.
pub const GUIDES: [&str; 5] = ["none", "obstacle", "agent", "waypoint", "all"];

/// The guidance terms of a row group, with the given weights for waypoint/obstacle/agent.
pub fn guide_terms(name: &str, w: [f64; 3]) -> Vec<GuideTerm> {
    let wp = GuideTerm { kind: GuideKind::Waypoint, weight: w[0] };
    let ob = GuideTerm { kind: GuideKind::Obstacle, weight: w[1] };
    let ag = GuideTerm { kind: GuideKind::Agent, weight: w[2] };
    match name {
        "obstacle" => vec![ob],
        "agent" => vec![ag],
        "waypoint" => vec![wp],
        "all" => vec![wp, ob, ag],
        _ => vec![],
    }
}

/// One row of Table 5.1 (`null` where a column does not apply).
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub guide: String,
    pub method: String,
    pub guidance_error: Option<f64>,
    pub obstacle_collision: Option<f64>,
    pub agent_collision: Option<f64>,
    pub emd_vel: Option<f64>,
    pub emd_lon_acc: Option<f64>,
    pub emd_lat_acc: Option<f64>,
}

#[derive(Clone, Debug)]
pub struct EvalOpts {
    pub scenes: usize,
    pub samples: usize,
    pub steps: usize,
    pub weights: [f64; 3],
    pub vae_iters: usize,
    pub seed: u64,
    /// Goal = ground-truth position this many steps ahead (40 = 4 s).
    pub goal_step: usize,
    /// Row groups to evaluate (a subset of [`GUIDES`]).
    pub guides: Vec<String>,
    /// Scenes whose plans are kept as examples for pictures.
    pub examples: usize,
}

/// The models a Table 5.1 run compares: TRACE, and the VAE baseline when given.
pub struct Models<'a> {
    pub trace: &'a TraceModel,
    pub trace_config: &'a TraceConfig,
    pub vae: Option<(&'a VaeModel, &'a VaeConfig)>,
}

/// Collected chosen futures and collision flags of one method in one guidance setting.
#[derive(Default)]
struct Acc {
    obstacle: Vec<f64>,
    agent: Vec<f64>,
    waypoint: Vec<f64>,
    speed: Vec<f64>,
    lon: Vec<f64>,
    lat: Vec<f64>,
}

const TOL: f64 = 0.1;

fn accumulate(
    acc: &mut Acc,
    scene: &Scene,
    plans: &Plans,
    chosen: &[usize],
    goals: &[P2],
    sdf: Option<&[f64]>,
) {
    let trajs: Vec<Vec<P2>> = plans.world.iter().zip(chosen).map(|(s, &c)| s[c].clone()).collect();
    let radius: Vec<f64> = plans.agents.iter().map(|&a| scene.agents[a].radius).collect();
    acc.agent.push(ev::rate(&ev::agent_collisions(&trajs, &radius, TOL)));
    if let (Some(sdf), Some(m)) = (sdf, &scene.map) {
        let g = m.occupancy.grid;
        let look = |p: P2| g.cell(p).map(|(r, c)| sdf[r * g.width + c]).unwrap_or(f64::INFINITY);
        acc.obstacle.push(ev::rate(&ev::obstacle_collisions(&trajs, &radius, TOL, look)));
    }
    for (tr, (&ag, &goal)) in trajs.iter().zip(plans.agents.iter().zip(goals)) {
        acc.waypoint.push(ev::waypoint_error(tr, goal));
        let mut full = vec![scene.agents[ag].at(plans.t).unwrap_or(tr[0])];
        full.extend_from_slice(tr);
        let k = ev::kinematics(&full, scene.dt, 5);
        acc.speed.extend(k.speed);
        acc.lon.extend(k.lon_acc);
        acc.lat.extend(k.lat_acc);
    }
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn row(guide: &str, method: &str, a: &Acc, gt: &Acc) -> Row {
    let obstacle = mean(&a.obstacle);
    let agent = mean(&a.agent);
    let gerr = match guide {
        "obstacle" => obstacle,
        "agent" => agent,
        "waypoint" | "all" => mean(&a.waypoint),
        _ => None,
    };
    Row {
        guide: guide.into(),
        method: method.into(),
        guidance_error: gerr,
        obstacle_collision: obstacle,
        agent_collision: agent,
        emd_vel: Some(ev::realism_emd(&a.speed, &gt.speed, 0.0, 2.0)),
        emd_lon_acc: Some(ev::realism_emd(&a.lon, &gt.lon, -1.0, 1.0)),
        emd_lat_acc: Some(ev::realism_emd(&a.lat, &gt.lat, -1.0, 1.0)),
    }
}

/// Example plans kept for pictures: (scene index, guide, method, plans).
pub type Example = (usize, String, String, Plans);

/// Evaluate on `scenes` (ORCA-Maps test split). Returns the rows (ground truth first) and examples
/// of the first `n_examples` scenes.
pub fn table51(
    models: &Models,
    scenes: &[Scene],
    o: &EvalOpts,
    device: &Device,
    progress: &mut dyn Progress,
) -> (Vec<Row>, Vec<Example>) {
    let Models { trace: model, trace_config: cfg, vae } = *models;
    let n_examples = o.examples;
    let mut methods: Vec<&str> = Vec::new();
    if vae.is_some() {
        methods.push("vae");
    }
    methods.extend(["trace_filter", "trace_noisy", "trace"]);
    let key = |g: &str, m: &str| format!("{g}/{m}");
    let mut accs: std::collections::BTreeMap<String, Acc> = Default::default();
    let mut gt = Acc::default();
    let mut examples = Vec::new();
    let n = o.scenes.min(scenes.len());
    progress.start("eval", n as u64);
    let dev = device.clone().autodiff();
    for (si, scene) in scenes[..n].iter().enumerate() {
        let t = cfg.features.history - 1;
        let agents: Vec<usize> = plannable(scene, t)
            .into_iter()
            .filter(|&a| scene.agents[a].end_frame() > t + cfg.features.horizon)
            .collect();
        if agents.is_empty() {
            progress.inc(1);
            continue;
        }
        let goals: Vec<P2> =
            agents.iter().map(|&a| scene.agents[a].at(t + o.goal_step).unwrap()).collect();
        let sdf_host = scene.map.as_ref().map(|m| m.occupancy.signed_distance(1));
        let sdf_t =
            scene.map.as_ref().zip(sdf_host.as_ref()).map(|(m, v)| sdf_values_tensor(v, m, &dev));
        // ground truth futures as a reference row and for the realism histograms
        let gt_plans = Plans {
            t,
            agents: agents.clone(),
            samples: 1,
            horizon: cfg.features.horizon,
            world: agents
                .iter()
                .map(|&a| {
                    vec![
                        (1..=cfg.features.horizon)
                            .map(|k| scene.agents[a].at(t + k).unwrap())
                            .collect(),
                    ]
                })
                .collect(),
            speed: vec![vec![vec![0.0; cfg.features.horizon]]; agents.len()],
            loss: vec![vec![0.0]; agents.len()],
            chosen: vec![0; agents.len()],
        };
        accumulate(&mut gt, scene, &gt_plans, &gt_plans.chosen, &goals, sdf_host.as_deref());
        let seed = o.seed.wrapping_add(si as u64 * 7919);
        // unguided samples: the None rows, and TRACE-Filter by rescoring them
        let base = SampleOpts {
            samples: o.samples,
            w: 0.0,
            steps: o.steps,
            guide: vec![],
            mode: GuideMode::Off,
            noisy_alpha: None,
            seed,
        };
        let request = PlanRequest { scene, frame: t, agents: &agents, goals: Some(goals.clone()) };
        let free = sample_scene(model, cfg, &request, &base, device);
        let first = vec![0; agents.len()];
        accumulate(
            accs.entry(key("none", "trace")).or_default(),
            scene,
            &free,
            &first,
            &goals,
            sdf_host.as_deref(),
        );
        if si < n_examples {
            examples.push((si, "none".to_string(), "trace".to_string(), free.clone()));
        }
        for g in GUIDES[1..].iter().filter(|g| o.guides.iter().any(|x| x == *g)) {
            let terms = guide_terms(g, o.weights);
            let (_, chosen) =
                rescore(&free, scene, &terms, Some(goals.clone()), sdf_t.as_ref(), &dev);
            accumulate(
                accs.entry(key(g, "trace_filter")).or_default(),
                scene,
                &free,
                &chosen,
                &goals,
                sdf_host.as_deref(),
            );
            for (mode, name) in [(GuideMode::Noisy, "trace_noisy"), (GuideMode::Clean, "trace")] {
                let so = SampleOpts { guide: terms.clone(), mode, ..base.clone() };
                let p = sample_scene(model, cfg, &request, &so, device);
                accumulate(
                    accs.entry(key(g, name)).or_default(),
                    scene,
                    &p,
                    &p.chosen.clone(),
                    &goals,
                    sdf_host.as_deref(),
                );
                if si < n_examples && name == "trace" {
                    examples.push((si, g.to_string(), name.to_string(), p));
                }
            }
        }
        if let Some((vm, vc)) = vae {
            for g in GUIDES.iter().filter(|g| o.guides.iter().any(|x| x == *g)) {
                let terms = guide_terms(g, o.weights);
                let lo = LatentOpts {
                    samples: o.samples,
                    iters: o.vae_iters,
                    lr: 0.05,
                    prior_weight: 0.01,
                    guide: terms,
                    seed,
                };
                let p = plan_scene(vm, vc, &request, &lo, device);
                let chosen = if *g == "none" { first.clone() } else { p.chosen.clone() };
                accumulate(
                    accs.entry(key(g, "vae")).or_default(),
                    scene,
                    &p,
                    &chosen,
                    &goals,
                    sdf_host.as_deref(),
                );
            }
        }
        progress.inc(1);
    }
    progress.finish();
    let mut rows = vec![row("none", "ground_truth", &gt, &gt)];
    for g in GUIDES {
        for m in &methods {
            if g == "none" && (*m == "trace_filter" || *m == "trace_noisy") {
                continue;
            }
            if let Some(a) = accs.get(&key(g, m)) {
                rows.push(row(g, m, a, &gt));
            }
        }
    }
    (rows, examples)
}

/// The thesis's Table 5.1 (ORCA-Maps), for side-by-side reporting: (guide, method, [err, obs, agt,
/// vel, lon, lat]).
pub const THESIS: [(&str, &str, [f64; 6]); 18] = [
    ("none", "vae", [f64::NAN, 0.076, 0.118, 0.038, 0.039, 0.040]),
    ("none", "trace", [f64::NAN, 0.050, 0.132, 0.029, 0.008, 0.009]),
    ("obstacle", "vae", [0.018, 0.018, 0.116, 0.040, 0.036, 0.039]),
    ("obstacle", "trace_filter", [0.018, 0.018, 0.123, 0.019, 0.011, 0.015]),
    ("obstacle", "trace_noisy", [0.015, 0.015, 0.125, 0.021, 0.012, 0.017]),
    ("obstacle", "trace", [0.014, 0.014, 0.124, 0.020, 0.011, 0.017]),
    ("agent", "vae", [0.010, 0.075, 0.010, 0.041, 0.038, 0.039]),
    ("agent", "trace_filter", [0.049, 0.050, 0.049, 0.031, 0.012, 0.013]),
    ("agent", "trace_noisy", [0.000, 0.056, 0.000, 0.035, 0.013, 0.012]),
    ("agent", "trace", [0.000, 0.058, 0.000, 0.025, 0.010, 0.012]),
    ("waypoint", "vae", [0.078, 0.051, 0.092, 0.070, 0.031, 0.033]),
    ("waypoint", "trace_filter", [0.333, 0.046, 0.112, 0.044, 0.013, 0.013]),
    ("waypoint", "trace_noisy", [0.129, 0.052, 0.110, 0.067, 0.038, 0.033]),
    ("waypoint", "trace", [0.105, 0.048, 0.093, 0.057, 0.013, 0.014]),
    ("all", "vae", [0.207, 0.021, 0.015, 0.053, 0.032, 0.032]),
    ("all", "trace_filter", [0.527, 0.023, 0.096, 0.025, 0.014, 0.016]),
    ("all", "trace_noisy", [0.236, 0.022, 0.017, 0.057, 0.025, 0.022]),
    ("all", "trace", [0.211, 0.021, 0.009, 0.036, 0.007, 0.009]),
];

/// Markdown of the rows with the thesis values beside ours.
pub fn markdown(rows: &[Row], header: &str) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into());
    let th = |g: &str, m: &str, i: usize| {
        THESIS
            .iter()
            .find(|r| r.0 == g && r.1 == m)
            .map(|r| r.2[i])
            .filter(|v| v.is_finite())
            .map(|v| format!("{v:.3}"))
            .unwrap_or_else(|| "-".into())
    };
    let mut s = format!(
        "{header}\n\n| Guide | Method | Guidance error | Obstacle coll. | Agent coll. | EMD vel | EMD lon acc | EMD lat acc |\n|---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let vals = [
            r.guidance_error,
            r.obstacle_collision,
            r.agent_collision,
            r.emd_vel,
            r.emd_lon_acc,
            r.emd_lat_acc,
        ];
        let cells: Vec<String> = vals
            .iter()
            .enumerate()
            .map(|(i, v)| format!("{} ({})", f(*v), th(&r.guide, &r.method, i)))
            .collect();
        s.push_str(&format!("| {} | {} | {} |\n", r.guide, r.method, cells.join(" | ")));
    }
    s.push_str("\nEach cell: ours (thesis). Thesis values from Table 5.1 of the thesis.\n");
    s
}
