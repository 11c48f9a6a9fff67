//! `tablectg`: for each rule family, the rule violation rate and robustness, realism (EMD of
//! speed, longitudinal and lateral acceleration against the held-out logged futures of the same
//! scenes), off-road and collision rates, of unguided diffusion, diffusion + filtering, CTG
//! guidance (+ filtering) and a CVAE latent-optimization baseline, with the logged futures as a
//! reference row; and the controllability-realism trade-off over the guidance weight.

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::optim::HostAdam;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_core::stl::Semantics;
use motionkit_data::roadnet::MapRaster;
use motionkit_data::traffic::{TrafficScene, env_collision, first_collision};
use motionkit_eval::{kinematics, realism_emd};
use serde::Serialize;

use crate::config::CtgConfig;
use crate::model::CtgModel;
use crate::rules::{Rule, SceneRules, parse_rules};
use crate::sample::{SampleOptions, ScenePlans, plans_of, sample_scene};

/// A traffic model with a latent space to optimize (STRIVE's CVAE, given by the caller: method
/// crates do not depend on each other).
pub trait LatentModel {
    fn name(&self) -> String;
    /// Encode one scene (its history and map) for decoding.
    fn encode<'a>(
        &'a self,
        scene: &'a TrafficScene,
        device: &Device,
    ) -> crate::Result<Box<dyn LatentScene + 'a>>;
}

/// One encoded scene of a [`LatentModel`].
pub trait LatentScene {
    /// Prior mean and standard deviation of every vehicle's latent, `[A * Z]` (the scene's
    /// vehicle order).
    fn prior(&self) -> (Vec<f32>, Vec<f32>);
    /// World states `[A, T, 4]` `(x, y, h, s)` decoded from latents `[A, Z]`, differentiable.
    fn decode(&self, z: Tensor<2>) -> Tensor<3>;
}

/// The evaluated methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The logged futures (reference).
    Logged,
    /// One unguided sample.
    Unguided,
    /// The best of the unguided samples by the exact rule loss.
    Filtering,
    /// Guided by the rules' smooth robustness, then filtered.
    Ctg,
    /// STRIVE's CVAE, its latents optimized under the same rule loss.
    CvaeLatent,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Logged => "logged",
            Method::Unguided => "unguided",
            Method::Filtering => "filtering",
            Method::Ctg => "ctg",
            Method::CvaeLatent => "cvae-latent",
        }
    }
}

/// A named set of rules evaluated together.
#[derive(Clone, Debug)]
pub struct RuleFamily {
    pub name: String,
    pub rules: Vec<Rule>,
}

/// The six families of the table (speed limit, target speed, goal, no collision, on road, and
/// speed limit + no collision), for a horizon of `future` steps. The speed limit holds from a
/// third of the horizon on (2 s at 2 Hz): a vehicle cannot shed 8 m/s in its first step; the
/// target speed and the goal are asked for in the last third.
pub fn rule_families(future: usize) -> Vec<RuleFamily> {
    let last = future - 1;
    let late = future * 2 / 3;
    let settle = future / 3;
    let family = |name: &str, text: &str| RuleFamily {
        name: name.to_string(),
        rules: parse_rules(text, name, future).expect("the built-in rules parse"),
    };
    vec![
        family("speed limit", &format!("always[{settle},{last}](speed <= 6)")),
        family("target speed", &format!("always[{late},{last}](speed >= 5 and speed <= 8)")),
        family("goal", &format!("eventually[{late},{last}](dist(goal) <= 2)")),
        family("no collision", "always(no_collision >= 0)"),
        family("on road", "always(on_road >= 0)"),
        family(
            "speed limit + no collision",
            &format!("always[{settle},{last}](speed <= 6)\nalways(no_collision >= 0)"),
        ),
    ]
}

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub samples: usize,
    pub steps: Option<usize>,
    pub weight: f64,
    pub temperature: f64,
    /// Adam steps of the latent baseline.
    pub latent_steps: usize,
    pub latent_lr: f64,
    /// Weight of the latent prior's negative log-likelihood in the baseline's loss.
    pub prior_weight: f64,
    /// Guidance weights of the trade-off curve (on the last family).
    pub tradeoff_weights: Vec<f64>,
    pub seed: u64,
}

/// One row of `tablectg`.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub rule: String,
    pub method: Method,
    /// Fraction of constrained vehicles whose exact robustness is negative.
    pub violation: f64,
    /// Mean exact robustness over constrained vehicles (per rule, then averaged over rules).
    pub robustness: f64,
    pub emd_speed: f64,
    pub emd_lon_acc: f64,
    pub emd_lat_acc: f64,
    /// Fraction of vehicles whose box leaves the road (drivable fraction < 0.95) at some step.
    pub offroad: f64,
    /// Fraction of vehicles whose box overlaps another's (IoU > 0.02) at some step.
    pub collision: f64,
    pub scenes: usize,
    pub vehicles: usize,
    /// Guidance weight (CTG rows).
    pub weight: Option<f64>,
}

/// A scene of the evaluation with its map.
pub struct EvalScene<'a> {
    pub scene: &'a TrafficScene,
    pub map: &'a MapRaster,
}

/// Trajectories of one method on one scene: `[vehicle][step]` world states and their rule
/// robustness `[rule][vehicle]`.
struct Outcome {
    states: Vec<Vec<[f64; 4]>>,
    robustness: Vec<Vec<f64>>,
    applies: Vec<Vec<bool>>,
}

fn chosen(p: &ScenePlans, index: usize) -> Outcome {
    Outcome {
        states: p.states[index].clone(),
        robustness: p.robustness.iter().map(|r| r[index].clone()).collect(),
        applies: p.applies.clone(),
    }
}

/// The logged future of a scene as world states `[1, A, T, 4]`.
fn logged_states(scene: &TrafficScene, future: usize, device: &Device) -> Tensor<4> {
    let c = scene.past - 1;
    let a = scene.vehicles.len();
    let v: Vec<f32> = scene
        .vehicles
        .iter()
        .flat_map(|v| v.states[c + 1..c + 1 + future].iter().flat_map(|s| s.map(|x| x as f32)))
        .collect();
    tensor(v, [1, a, future, 4], device)
}

/// Kinematics of the rows' trajectories, each from the vehicle's current position.
fn realism(outcomes: &[(&TrafficScene, &Outcome)], dt: f64) -> [Vec<f64>; 3] {
    let mut out = [Vec::new(), Vec::new(), Vec::new()];
    for (scene, o) in outcomes {
        let c = scene.past - 1;
        for (v, traj) in scene.vehicles.iter().zip(&o.states) {
            let mut pts = vec![[v.states[c][0], v.states[c][1]]];
            pts.extend(traj.iter().map(|s| [s[0], s[1]]));
            let k = kinematics(&pts, dt, 1);
            out[0].extend(k.speed);
            out[1].extend(k.lon_acc);
            out[2].extend(k.lat_acc);
        }
    }
    out
}

fn row(
    rule: &str,
    method: Method,
    outcomes: &[(&TrafficScene, &Outcome)],
    maps: &[&MapRaster],
    reference: &[Vec<f64>; 3],
    dt: f64,
) -> Row {
    let (mut violated, mut constrained, mut rob_sum) = (0usize, 0usize, 0.0);
    let (mut offroad, mut collided, mut vehicles) = (0usize, 0usize, 0usize);
    for ((scene, o), map) in outcomes.iter().zip(maps) {
        for (r, rob) in o.robustness.iter().enumerate() {
            for (&x, _) in rob.iter().zip(&o.applies[r]).filter(|(_, applies)| **applies) {
                constrained += 1;
                violated += (x < 0.0) as usize;
                rob_sum += x;
            }
        }
        let lw: Vec<(f64, f64)> = scene.vehicles.iter().map(|v| (v.length, v.width)).collect();
        for i in 0..o.states.len() {
            vehicles += 1;
            offroad += env_collision(&o.states[i], lw[i], map) as usize;
            collided += (0..o.states.len()).any(|j| {
                j != i && first_collision(&o.states[i], lw[i], &o.states[j], lw[j]).is_some()
            }) as usize;
        }
    }
    let generated = realism(outcomes, dt);
    let n = constrained.max(1) as f64;
    Row {
        rule: rule.to_string(),
        method,
        violation: violated as f64 / n,
        robustness: rob_sum / n,
        emd_speed: realism_emd(&generated[0], &reference[0], 0.0, 30.0),
        emd_lon_acc: realism_emd(&generated[1], &reference[1], -6.0, 6.0),
        emd_lat_acc: realism_emd(&generated[2], &reference[2], -6.0, 6.0),
        offroad: offroad as f64 / vehicles.max(1) as f64,
        collision: collided as f64 / vehicles.max(1) as f64,
        scenes: outcomes.len(),
        vehicles,
        weight: None,
    }
}

/// Optimize the latent model's latents of one scene under the rules: Adam on
/// `rule loss + prior_weight * 0.5 |(z - mu) / sigma|^2` from a prior draw.
fn latent_outcome(
    latent: &dyn LatentModel,
    scene: &TrafficScene,
    rules: &SceneRules,
    opts: &EvalOptions,
    device: &Device,
) -> crate::Result<Outcome> {
    let dev = device.clone().autodiff();
    let encoded = latent.encode(scene, &dev)?;
    let (mean, std) = encoded.prior();
    let a = scene.vehicles.len();
    let zdim = mean.len() / a.max(1);
    let mut rng = Rng::for_item(opts.seed, &scene.id);
    let mut z: Vec<f32> = mean.iter().zip(&std).map(|(m, s)| m + s * rng.normal() as f32).collect();
    let mu = tensor(mean.clone(), [a, zdim], &dev);
    let sigma = tensor(std.clone(), [a, zdim], &dev);
    let mut adam = HostAdam::new(z.len(), opts.latent_lr);
    let ones = vec![1.0f32; z.len()];
    let semantics = Semantics::Smooth { temperature: opts.temperature };
    for _ in 0..opts.latent_steps {
        let zt = tensor(z.clone(), [a, zdim], &dev).require_grad();
        let states = encoded.decode(zt.clone()).unsqueeze_dim::<4>(0);
        let prior = ((zt.clone() - mu.clone()) / sigma.clone()).powi_scalar(2).sum()
            * (0.5 * opts.prior_weight);
        let loss = rules.loss(&states, semantics, 1.0)?.sum() + prior;
        let g =
            motionkit_core::backend::to_vec(zt.grad(&loss.backward()).expect("latent gradient"));
        adam.step(&mut z, &g, &ones);
    }
    let states = encoded.decode(tensor(z, [a, zdim], &dev)).unsqueeze_dim::<4>(0);
    let p = plans_of(scene, rules, states)?;
    Ok(chosen(&p, 0))
}

/// Each scene with its outcome.
fn pairs<'a>(
    scenes: &[EvalScene<'a>],
    outcomes: &'a [Outcome],
) -> Vec<(&'a TrafficScene, &'a Outcome)> {
    scenes.iter().map(|s| s.scene).zip(outcomes).collect()
}

/// The whole evaluation: rows of `tablectg` and the trade-off rows (CTG at each weight on the
/// last family, plus its unguided and filtering rows).
pub fn evaluate(
    model: &CtgModel,
    cfg: &CtgConfig,
    scenes: &[EvalScene],
    latent: Option<&dyn LatentModel>,
    opts: &EvalOptions,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<(Vec<Row>, Vec<Row>)> {
    let f = &cfg.features;
    if let Some(s) = scenes.iter().find(|s| s.scene.future < f.future) {
        return Err(crate::Error::invalid(
            format!("scene `{}`", s.scene.id),
            format!(
                "holds {} future frames; the evaluation compares {} with the model's",
                s.scene.future, f.future
            ),
        ));
    }
    let families = rule_families(f.future);
    let maps: Vec<&MapRaster> = scenes.iter().map(|s| s.map).collect();
    let logged_outcome = |scene: &TrafficScene, rules: &SceneRules| -> crate::Result<Outcome> {
        Ok(chosen(&plans_of(scene, rules, logged_states(scene, f.future, device))?, 0))
    };
    // the unguided samples do not depend on the rules: drawn once per scene
    let mut sample_opts = SampleOptions::new(opts.samples, opts.seed);
    sample_opts.steps = opts.steps;
    sample_opts.temperature = opts.temperature;
    sample_opts.weight = opts.weight;
    let units = scenes.len() * (1 + families.len() + opts.tradeoff_weights.len());
    progress.start("ctg eval", units as u64);
    let mut unguided_plans = Vec::new();
    for s in scenes {
        progress.message("unguided samples");
        progress.inc(1);
        let off = SampleOptions { guided: false, ..sample_opts.clone() };
        unguided_plans.push(sample_scene(model, cfg, s.scene, s.map, &[], &off, device)?);
    }
    let reference_outcomes: Vec<Outcome> = scenes
        .iter()
        .map(|s| {
            logged_outcome(s.scene, &SceneRules::new(s.scene, Some(s.map), &[], s.scene.past - 1)?)
        })
        .collect::<crate::Result<_>>()?;
    let reference = realism(&pairs(scenes, &reference_outcomes), f.dt);
    let mut rows = Vec::new();
    let mut tradeoff = Vec::new();
    for (fi, fam) in families.iter().enumerate() {
        let mut by_method: Vec<(Method, Vec<Outcome>)> = Vec::new();
        let mut logged = Vec::new();
        let (mut unguided, mut filtering, mut ctg, mut cvae) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (i, s) in scenes.iter().enumerate() {
            progress.message(&fam.name);
            progress.inc(1);
            let rules = SceneRules::new(s.scene, Some(s.map), &fam.rules, s.scene.past - 1)?;
            logged.push(logged_outcome(s.scene, &rules)?);
            let states = unguided_tensor(&unguided_plans[i], device);
            let scored = plans_of(s.scene, &rules, states)?;
            unguided.push(chosen(&scored, 0));
            filtering.push(chosen(&scored, scored.chosen));
            let p = sample_scene(model, cfg, s.scene, s.map, &fam.rules, &sample_opts, device)?;
            ctg.push(chosen(&p, p.chosen));
            if let Some(l) = latent {
                cvae.push(latent_outcome(l, s.scene, &rules, opts, device)?);
            }
        }
        by_method.push((Method::Logged, logged));
        by_method.push((Method::Unguided, unguided));
        by_method.push((Method::Filtering, filtering));
        by_method.push((Method::Ctg, ctg));
        if latent.is_some() {
            by_method.push((Method::CvaeLatent, cvae));
        }
        for (m, o) in &by_method {
            let mut r = row(&fam.name, *m, &pairs(scenes, o), &maps, &reference, f.dt);
            if *m == Method::Ctg {
                r.weight = Some(opts.weight);
            }
            if fi + 1 == families.len() && matches!(m, Method::Unguided | Method::Filtering) {
                tradeoff.push(r.clone());
            }
            rows.push(r);
        }
    }
    let fam = families.last().expect("families");
    for &w in &opts.tradeoff_weights {
        let mut o = Vec::new();
        for s in scenes {
            progress.message(&format!("trade-off weight {w}"));
            progress.inc(1);
            let p = sample_scene(
                model,
                cfg,
                s.scene,
                s.map,
                &fam.rules,
                &SampleOptions { weight: w, ..sample_opts.clone() },
                device,
            )?;
            o.push(chosen(&p, p.chosen));
        }
        let mut r = row(&fam.name, Method::Ctg, &pairs(scenes, &o), &maps, &reference, f.dt);
        r.weight = Some(w);
        tradeoff.push(r);
    }
    progress.finish();
    Ok((rows, tradeoff))
}

/// World states `[S, A, T, 4]` of host plans.
fn unguided_tensor(p: &ScenePlans, device: &Device) -> Tensor<4> {
    let (s, a, t) = (p.states.len(), p.states[0].len(), p.states[0][0].len());
    let v: Vec<f32> =
        p.states.iter().flatten().flatten().flat_map(|x| x.map(|y| y as f32)).collect();
    tensor(v, [s, a, t, 4], device)
}

/// The trade-off picture: realism EMDs against the violation rate of the CTG rows, one point
/// per guidance weight (labelled on the speed curve).
pub fn tradeoff_chart(tradeoff: &[Row]) -> motionkit_viz::Canvas {
    use motionkit_viz::chart::{ChartLabels, Series, line_chart};
    let ctg: Vec<&Row> = tradeoff.iter().filter(|r| r.weight.is_some()).collect();
    let series = |name: &str, y: &dyn Fn(&Row) -> f64, labelled: bool| Series {
        name: name.into(),
        points: ctg.iter().map(|r| [r.violation, y(r)]).collect(),
        labels: if labelled {
            ctg.iter().filter_map(|r| r.weight).map(|w| format!("w={w}")).collect()
        } else {
            Vec::new()
        },
    };
    let labels = ChartLabels {
        title: format!("CTG trade-off: {}", ctg.last().map(|r| r.rule.as_str()).unwrap_or("")),
        x: "violation rate (the weight grows to the left)".into(),
        y: "realism EMD".into(),
    };
    let curves = [
        series("EMD speed", &|r| r.emd_speed, true),
        series("EMD lon acc", &|r| r.emd_lon_acc, false),
        series("EMD lat acc", &|r| r.emd_lat_acc, false),
    ];
    line_chart(&curves, &labels, 640, 420)
}

/// `tablectg.md`: the rows, with what they were measured on.
pub fn table_markdown(rows: &[Row], note: &str) -> String {
    let mut s = String::from("# CTG: rule satisfaction and realism (tablectg)\n\n");
    s.push_str(note);
    s.push_str("\n\n| rule | method | violation | robustness | EMD speed | EMD lon acc | EMD lat acc | off-road | collision |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} | {:.4} | {:.4} | {:.4} | {:.3} | {:.3} |\n",
            r.rule,
            r.method.name(),
            r.violation,
            r.robustness,
            r.emd_speed,
            r.emd_lon_acc,
            r.emd_lat_acc,
            r.offroad,
            r.collision
        ));
    }
    s
}
