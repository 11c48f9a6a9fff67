//! Table 5.1 on held-out ORCA-Maps scenes: guidance error, obstacle and agent collision rates and
//! realism EMDs, for VAE, TRACE-Filter, TRACE-Noisy and TRACE under each guidance setting.

pub mod forecast;
pub mod tally;

use std::path::Path;

use motionkit_base::Shard;
use motionkit_base::fs::write_atomic;
use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_data::Scene;
use motionkit_eval as ev;
use motionkit_geometry::P2;
use serde::{Deserialize, Serialize};

use self::tally::{Acc, SceneTally, Tally51};

use crate::config::TraceConfig;
use crate::guidance::{GuideKind, GuideTerm};
use crate::model::TraceModel;
use crate::sample::{
    GuideMode, PlanRequest, Plans, SampleOpts, Selection, plannable, rescore, sample_scene,
    sdf_values_tensor,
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

impl Row {
    /// The six measured columns, in table order.
    pub fn values(&self) -> [Option<f64>; 6] {
        [
            self.guidance_error,
            self.obstacle_collision,
            self.agent_collision,
            self.emd_vel,
            self.emd_lon_acc,
            self.emd_lat_acc,
        ]
    }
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
    /// Only TRACE's own rows (clean guidance): no TRACE-Filter or TRACE-Noisy rows.
    pub clean_only: bool,
    /// How guidance enters the "trace" rows (the thesis: [`GuideMode::Clean`]).
    pub mode: GuideMode,
    /// Override of the checkpoint's sampler (e.g. DDIM on a DDPM-trained model).
    pub sampler: Option<crate::config::Sampler>,
    /// Only the scenes of this shard (their position `k` in the list has `k % N == I`).
    pub shard: Shard,
    /// How filtering picks the samples when a term couples agents.
    pub selection: Selection,
    /// Classifier-free weight of every TRACE row: eps = (1 + w) eps_cond - w eps_uncond (0:
    /// the conditional model alone, the default).
    pub w: f64,
}

/// The models a Table 5.1 run compares: TRACE, and the VAE baseline when given.
pub struct Models<'a> {
    pub trace: &'a TraceModel,
    pub trace_config: &'a TraceConfig,
    pub vae: Option<(&'a VaeModel, &'a VaeConfig)>,
}

fn accumulate(
    acc: &mut Acc,
    scene: &Scene,
    plans: &Plans,
    chosen: &[usize],
    goals: &[P2],
    sdf: Option<&[f64]>,
) {
    let trajs: Vec<Vec<P2>> = plans.world.iter().zip(chosen).map(|(s, &c)| s[c].clone()).collect();
    acc.realism(scene, (plans.t, &plans.agents), &trajs, sdf);
    for (tr, &goal) in trajs.iter().zip(goals) {
        acc.waypoint.push(ev::waypoint_error(tr, goal));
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
    let (tally, examples) = tally51(models, scenes, o, "", device, progress);
    (tally.rows().expect("a whole run tallies every scene"), examples)
}

/// The methods a run compares, in table order.
fn methods(models: &Models) -> Vec<String> {
    let mut methods: Vec<&str> = Vec::new();
    if models.vae.is_some() {
        methods.push("vae");
    }
    methods.extend(["trace_filter", "trace_noisy", "trace"]);
    methods.into_iter().map(String::from).collect()
}

/// Measure the scenes of `o.shard` (all, for a whole run), scene by scene: the tallies Table 5.1
/// is made of ([`Tally51::rows`]), and the example plans of the first `o.examples` scenes.
pub fn tally51(
    models: &Models,
    scenes: &[Scene],
    o: &EvalOpts,
    header: &str,
    device: &Device,
    progress: &mut dyn Progress,
) -> (Tally51, Vec<Example>) {
    let t0 = std::time::Instant::now();
    let n = o.scenes.min(scenes.len());
    let mine: Vec<usize> = o.shard.select(0..n);
    let mut table = Table51 { models, opts: o, device, examples: Vec::new() };
    progress.start("eval", mine.len() as u64);
    let mut tallies = vec![];
    for si in mine {
        tallies.push(table.scene(si, &scenes[si]));
        progress.inc(1);
    }
    progress.finish();
    let tally = Tally51 {
        header: header.to_string(),
        methods: methods(models),
        guides: o.guides.clone(),
        scenes_total: n,
        shard: (!o.shard.is_whole()).then_some(o.shard),
        scenes: tallies,
        examples: vec![],
        seconds: t0.elapsed().as_secs_f64(),
    };
    (tally, table.examples)
}

fn row_key(guide: &str, method: &str) -> String {
    format!("{guide}/{method}")
}

/// Table 5.1 while it is being measured, scene by scene.
struct Table51<'a> {
    models: &'a Models<'a>,
    opts: &'a EvalOpts,
    device: &'a Device,
    examples: Vec<Example>,
}

/// What one evaluated scene's rows are measured against.
struct SceneTruth<'a> {
    scene: &'a Scene,
    goals: Vec<P2>,
    sdf: Option<Vec<f64>>,
}

impl SceneTruth<'_> {
    fn add(&self, acc: &mut Acc, plans: &Plans, chosen: &[usize]) {
        accumulate(acc, self.scene, plans, chosen, &self.goals, self.sdf.as_deref());
    }
}

impl Table51<'_> {
    /// Evaluate every row group on scene `si` (nothing when no agent has a full future).
    fn scene(&mut self, si: usize, scene: &Scene) -> SceneTally {
        let mut tally = SceneTally { index: si, ..SceneTally::default() };
        let Models { trace: model, trace_config: cfg, vae } = *self.models;
        let o = self.opts;
        let t = cfg.features.history - 1;
        let agents: Vec<usize> = plannable(scene, t)
            .into_iter()
            .filter(|&a| scene.agents[a].end_frame() > t + cfg.features.horizon)
            .collect();
        if agents.is_empty() {
            return tally;
        }
        let goals: Vec<P2> =
            agents.iter().map(|&a| scene.agents[a].at(t + o.goal_step).unwrap()).collect();
        let truth = SceneTruth {
            scene,
            goals: goals.clone(),
            sdf: scene.map.as_ref().map(|m| m.occupancy.signed_distance(1)),
        };
        // ground truth futures as a reference row and for the realism histograms
        let gt_plans = ground_truth_plans(scene, t, &agents, cfg.features.horizon);
        truth.add(&mut tally.truth, &gt_plans, &gt_plans.chosen);
        let seed = o.seed.wrapping_add(si as u64 * 7919);
        let base = SampleOpts {
            samples: o.samples,
            w: o.w,
            steps: o.steps,
            guide: vec![],
            mode: GuideMode::Off,
            noisy_alpha: None,
            sampler: o.sampler,
            selection: o.selection,
            seed,
        };
        let request = PlanRequest { scene, frame: t, agents: &agents, goals: Some(goals) };
        // unguided samples: the None rows, and TRACE-Filter by rescoring them
        let free = sample_scene(model, cfg, &request, &base, self.device);
        let first = vec![0; agents.len()];
        truth.add(tally.rows.entry(row_key("none", "trace")).or_default(), &free, &first);
        let example = si < o.examples;
        if example {
            self.examples.push((si, "none".to_string(), "trace".to_string(), free.clone()));
        }
        let dev = self.device.clone().autodiff();
        let sdf_t =
            scene.map.as_ref().zip(truth.sdf.as_ref()).map(|(m, v)| sdf_values_tensor(v, m, &dev));
        for g in GUIDES[1..].iter().filter(|g| o.guides.iter().any(|x| x == *g)) {
            let terms = guide_terms(g, o.weights);
            if !o.clean_only {
                let (_, chosen) = rescore(
                    &free,
                    scene,
                    &terms,
                    request.goals.clone(),
                    sdf_t.as_ref(),
                    o.selection,
                    &dev,
                );
                truth.add(
                    tally.rows.entry(row_key(g, "trace_filter")).or_default(),
                    &free,
                    &chosen,
                );
            }
            let modes = [(GuideMode::Noisy, "trace_noisy"), (o.mode, "trace")];
            for (mode, name) in modes.into_iter().filter(|m| !o.clean_only || m.1 == "trace") {
                let so = SampleOpts { guide: terms.clone(), mode, ..base.clone() };
                let p = sample_scene(model, cfg, &request, &so, self.device);
                truth.add(tally.rows.entry(row_key(g, name)).or_default(), &p, &p.chosen);
                if example && name == "trace" {
                    self.examples.push((si, g.to_string(), name.to_string(), p));
                }
            }
        }
        if let Some((vm, vc)) = vae {
            for g in GUIDES.iter().filter(|g| o.guides.iter().any(|x| x == *g)) {
                let guide = guide_terms(g, o.weights);
                let lo = LatentOpts {
                    samples: o.samples,
                    iters: o.vae_iters,
                    lr: 0.05,
                    prior_weight: 0.01,
                    guide,
                    selection: o.selection,
                    seed,
                };
                let p = plan_scene(vm, vc, &request, &lo, self.device);
                let chosen = if *g == "none" { first.clone() } else { p.chosen.clone() };
                truth.add(tally.rows.entry(row_key(g, "vae")).or_default(), &p, &chosen);
            }
        }
        tally
    }
}

/// The recorded futures of `agents` after frame `t` as one-sample plans.
fn ground_truth_plans(scene: &Scene, t: usize, agents: &[usize], horizon: usize) -> Plans {
    Plans {
        t,
        agents: agents.to_vec(),
        samples: 1,
        horizon,
        world: agents
            .iter()
            .map(|&a| vec![(1..=horizon).map(|k| scene.agents[a].at(t + k).unwrap()).collect()])
            .collect(),
        speed: vec![vec![vec![0.0; horizon]]; agents.len()],
        loss: vec![vec![0.0]; agents.len()],
        chosen: vec![0; agents.len()],
    }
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

/// The table's columns, in order (markdown and HTML).
const COLUMNS: [&str; 8] = [
    "Guide",
    "Method",
    "Guidance error",
    "Obstacle coll.",
    "Agent coll.",
    "EMD vel",
    "EMD lon acc",
    "EMD lat acc",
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
    let mut s =
        format!("{header}\n\n| {} |\n|{}\n", COLUMNS.join(" | "), "---|".repeat(COLUMNS.len()));
    for r in rows {
        let cells: Vec<String> = r
            .values()
            .iter()
            .enumerate()
            .map(|(i, v)| format!("{} ({})", f(*v), th(&r.guide, &r.method, i)))
            .collect();
        s.push_str(&format!("| {} | {} | {} |\n", r.guide, r.method, cells.join(" | ")));
    }
    s.push_str("\nEach cell: ours (thesis). Thesis values from Table 5.1 of the thesis.\n");
    s
}

/// Draw the example plans into `out/img/` (`img/scene{i}_{guide}_{method}.png`); returns each
/// picture's (scene index, path, caption) for the page.
pub fn render_examples(
    out: &Path,
    examples: &[Example],
    scenes: &[Scene],
) -> crate::Result<Vec<(usize, String, String)>> {
    let mut imgs = Vec::new();
    for (si, g, m, p) in examples {
        let scene = &scenes[*si];
        let goals: Vec<_> = p
            .agents
            .iter()
            .map(|&ag| scene.agents[ag].at(p.t + 40).unwrap_or([0.0, 0.0]))
            .collect();
        let name = format!("img/scene{si}_{g}_{m}.png");
        let title = format!("{} guide={g}", scene.name);
        crate::render::render_plans(scene, p.t, p, Some(&goals), &title, 360)
            .save_png(&out.join(&name))?;
        imgs.push((*si, name, format!("scene {si}, guide {g}")));
    }
    Ok(imgs)
}

/// Write `tallies51.json` and, for a whole run (not a shard), Table 5.1 from it:
/// `table51.md`, `table51.json` and `index.html` over the example pictures already drawn.
/// Returns the markdown (empty for a shard).
pub fn write_tally(out: &Path, tally: &Tally51) -> crate::Result<String> {
    let bytes = serde_json::to_vec(tally)
        .map_err(|e| crate::Error::Encode(format!("tallies51.json: {e}")))?;
    write_atomic(&out.join("tallies51.json"), &bytes)?;
    if tally.shard.is_some() {
        return Ok(String::new());
    }
    write_table(out, &tally.header, &tally.rows()?, &tally.examples)
}

/// Write `table51.md`, `table51.json`, `index.html` and the example pictures (`img/`) into
/// `out`; returns the markdown.
pub fn write_outputs(
    out: &Path,
    header: &str,
    rows: &[Row],
    examples: &[Example],
    scenes: &[Scene],
) -> crate::Result<String> {
    let imgs = render_examples(out, examples, scenes)?;
    write_table(out, header, rows, &imgs)
}

fn write_table(
    out: &Path,
    header: &str,
    rows: &[Row],
    imgs: &[(usize, String, String)],
) -> crate::Result<String> {
    let md = markdown(rows, header);
    write_atomic(&out.join("table51.md"), md.as_bytes())?;
    let json = serde_json::to_string_pretty(rows)
        .map_err(|e| crate::Error::Encode(format!("table51.json: {e}")))?;
    write_atomic(&out.join("table51.json"), json.as_bytes())?;
    let mut page = motionkit_viz::html::Page::new("motionkit TRACE: Table 5.1");
    page.heading(1, "TRACE guidance evaluation (Table 5.1)").paragraph(header);
    let head: Vec<String> = COLUMNS.iter().map(|s| s.to_string()).collect();
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into());
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| [r.guide.clone(), r.method.clone()].into_iter().chain(r.values().map(f)).collect())
        .collect();
    page.table(&head, &body);
    let grid: Vec<(String, String)> = imgs.iter().map(|(_, p, c)| (p.clone(), c.clone())).collect();
    page.heading(2, "Example scenes (TRACE, 20 samples faint, chosen bold, goals as crosses)")
        .image_grid(&grid, 360);
    write_atomic(&out.join("index.html"), page.render().as_bytes())?;
    Ok(md)
}

/// Merge the output directories of the N shards of one `trace eval --shard I/N` run into
/// `out`: the example pictures of every shard and Table 5.1 of the whole run.
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> crate::Result<String> {
    if out.join("tallies51.json").exists() {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds an evaluation; choose another --out",
            out.display()
        )));
    }
    let tally = tally::merge(dirs)?;
    for dir in dirs {
        let t = Tally51::load(dir)?;
        for (_, path, _) in &t.examples {
            let from = dir.join(path);
            let bytes = std::fs::read(&from).map_err(|e| crate::Error::io(&from, "read", e))?;
            write_atomic(&out.join(path), &bytes)?;
        }
    }
    write_tally(out, &tally)
}
