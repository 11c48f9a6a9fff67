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
use motionkit_eval::{bin_of, emd_1d, kinematics, normalized};
use serde::{Deserialize, Serialize};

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
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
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
/// Bins and ranges of the realism histograms (m/s, m/s^2).
const BINS: usize = 40;
const RANGES: [(f64, f64); 3] = [(0.0, 30.0), (-6.0, 6.0), (-6.0, 6.0)];

/// One row's measurements over one scene (or summed over scenes): rule violations and
/// robustness of constrained vehicles, off-road and collision counts, and histogram counts of
/// speed, longitudinal and lateral acceleration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowTally {
    pub violated: usize,
    pub constrained: usize,
    pub robustness_sum: f64,
    pub offroad: usize,
    pub collided: usize,
    pub vehicles: usize,
    pub scenes: usize,
    /// `[speed, lon, lat]` counts, `BINS` each.
    pub realism: [Vec<u64>; 3],
}

impl Default for RowTally {
    fn default() -> Self {
        RowTally {
            violated: 0,
            constrained: 0,
            robustness_sum: 0.0,
            offroad: 0,
            collided: 0,
            vehicles: 0,
            scenes: 0,
            realism: [vec![0; BINS], vec![0; BINS], vec![0; BINS]],
        }
    }
}

impl RowTally {
    /// The measurements of one scene's outcome.
    fn of(scene: &TrafficScene, o: &Outcome, map: &MapRaster, dt: f64) -> RowTally {
        let mut t = RowTally { scenes: 1, ..RowTally::default() };
        for (r, rob) in o.robustness.iter().enumerate() {
            for (&x, _) in rob.iter().zip(&o.applies[r]).filter(|(_, applies)| **applies) {
                t.constrained += 1;
                t.violated += (x < 0.0) as usize;
                t.robustness_sum += x;
            }
        }
        let lw: Vec<(f64, f64)> = scene.vehicles.iter().map(|v| (v.length, v.width)).collect();
        for i in 0..o.states.len() {
            t.vehicles += 1;
            t.offroad += env_collision(&o.states[i], lw[i], map) as usize;
            t.collided += (0..o.states.len()).any(|j| {
                j != i && first_collision(&o.states[i], lw[i], &o.states[j], lw[j]).is_some()
            }) as usize;
        }
        let c = scene.past - 1;
        for (v, traj) in scene.vehicles.iter().zip(&o.states) {
            let mut pts = vec![[v.states[c][0], v.states[c][1]]];
            pts.extend(traj.iter().map(|s| [s[0], s[1]]));
            let k = kinematics(&pts, dt, 1);
            for (bins, (values, (lo, hi))) in
                t.realism.iter_mut().zip([&k.speed, &k.lon_acc, &k.lat_acc].into_iter().zip(RANGES))
            {
                for &x in values {
                    if let Some(b) = bin_of(x, lo, hi, BINS) {
                        bins[b] += 1;
                    }
                }
            }
        }
        t
    }

    fn add(&mut self, o: &RowTally) {
        self.violated += o.violated;
        self.constrained += o.constrained;
        self.robustness_sum += o.robustness_sum;
        self.offroad += o.offroad;
        self.collided += o.collided;
        self.vehicles += o.vehicles;
        self.scenes += o.scenes;
        for (a, b) in self.realism.iter_mut().zip(&o.realism) {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
    }

    /// The table row, the realism measured against the logged futures' `reference` counts.
    fn row(&self, rule: &str, method: Method, reference: &RowTally) -> Row {
        let n = self.constrained.max(1) as f64;
        let emd =
            |k: usize| emd_1d(&normalized(&self.realism[k]), &normalized(&reference.realism[k]));
        Row {
            rule: rule.to_string(),
            method,
            violation: self.violated as f64 / n,
            robustness: self.robustness_sum / n,
            emd_speed: emd(0),
            emd_lon_acc: emd(1),
            emd_lat_acc: emd(2),
            offroad: self.offroad as f64 / self.vehicles.max(1) as f64,
            collision: self.collided as f64 / self.vehicles.max(1) as f64,
            scenes: self.scenes,
            vehicles: self.vehicles,
            weight: None,
        }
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

/// One scene's measurements: the logged futures without rules (the realism reference), every
/// (family, method) row, and CTG at each trade-off weight on the last family.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneTally {
    /// The scene's position in the evaluated list.
    pub index: usize,
    pub reference: RowTally,
    pub rows: Vec<(String, Method, RowTally)>,
    pub tradeoff: Vec<(f64, RowTally)>,
}

/// What `tablectg` is made of (`talliesctg.json`): every scene's tallies, for the whole run or
/// one shard of it. The tables sum the scenes in order, so merged shards give the tables of one
/// run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CtgTally {
    pub note: String,
    pub scenes_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<motionkit_base::Shard>,
    /// CTG's guidance weight (the table's CTG rows).
    pub weight: f64,
    pub scenes: Vec<SceneTally>,
    /// Example pictures drawn (`examples/ID.png`), by scene index.
    pub examples: Vec<(usize, String)>,
}

impl CtgTally {
    /// `tablectg` rows and the trade-off rows, the scenes summed in order; an error when scenes
    /// are missing.
    pub fn tables(&self) -> crate::Result<(Vec<Row>, Vec<Row>)> {
        let mut scenes: Vec<&SceneTally> = self.scenes.iter().collect();
        scenes.sort_by_key(|s| s.index);
        if scenes.iter().map(|s| s.index).ne(0..self.scenes_total) || scenes.is_empty() {
            return Err(crate::Error::invalid(
                "tablectg",
                format!(
                    "tallies of {} of {} scenes (a shard is missing or repeated)",
                    scenes.len(),
                    self.scenes_total
                ),
            ));
        }
        let mut reference = RowTally::default();
        let mut rows: Vec<(String, Method, RowTally)> =
            scenes[0].rows.iter().map(|(r, m, _)| (r.clone(), *m, RowTally::default())).collect();
        let mut trade: Vec<(f64, RowTally)> =
            scenes[0].tradeoff.iter().map(|(w, _)| (*w, RowTally::default())).collect();
        for s in &scenes {
            reference.add(&s.reference);
            for ((_, _, acc), (_, _, t)) in rows.iter_mut().zip(&s.rows) {
                acc.add(t);
            }
            for ((_, acc), (_, t)) in trade.iter_mut().zip(&s.tradeoff) {
                acc.add(t);
            }
        }
        let last = rows.last().map(|r| r.0.clone()).unwrap_or_default();
        let mut table = Vec::new();
        let mut tradeoff = Vec::new();
        for (rule, m, t) in &rows {
            let mut r = t.row(rule, *m, &reference);
            if *m == Method::Ctg {
                r.weight = Some(self.weight);
            }
            if *rule == last && matches!(m, Method::Unguided | Method::Filtering) {
                tradeoff.push(r.clone());
            }
            table.push(r);
        }
        for (w, t) in &trade {
            let mut r = t.row(&last, Method::Ctg, &reference);
            r.weight = Some(*w);
            tradeoff.push(r);
        }
        Ok((table, tradeoff))
    }

    pub fn load(dir: &std::path::Path) -> crate::Result<CtgTally> {
        let path = dir.join("talliesctg.json");
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::invalid(path.display(), format!("not the tallies of `ctg eval`: {e}"))
        })
    }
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
    let tallies = tally_scenes(
        model,
        cfg,
        scenes,
        motionkit_base::Shard::WHOLE,
        latent,
        opts,
        device,
        progress,
    )?;
    let tally = CtgTally {
        note: String::new(),
        scenes_total: scenes.len(),
        shard: None,
        weight: opts.weight,
        scenes: tallies,
        examples: vec![],
    };
    tally.tables()
}

/// Measure the scenes of `shard` (all, for the whole run): every family's methods and the
/// trade-off weights on each.
#[allow(clippy::too_many_arguments)]
pub fn tally_scenes(
    model: &CtgModel,
    cfg: &CtgConfig,
    scenes: &[EvalScene],
    shard: motionkit_base::Shard,
    latent: Option<&dyn LatentModel>,
    opts: &EvalOptions,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<Vec<SceneTally>> {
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
    let logged_outcome = |scene: &TrafficScene, rules: &SceneRules| -> crate::Result<Outcome> {
        Ok(chosen(&plans_of(scene, rules, logged_states(scene, f.future, device))?, 0))
    };
    let mut sample_opts = SampleOptions::new(opts.samples, opts.seed);
    sample_opts.steps = opts.steps;
    sample_opts.temperature = opts.temperature;
    sample_opts.weight = opts.weight;
    let mine: Vec<(usize, &EvalScene)> = shard.select(scenes.iter().enumerate());
    let units = mine.len() * (1 + families.len() + opts.tradeoff_weights.len());
    progress.start("ctg eval", units as u64);
    let mut out = Vec::new();
    for (index, s) in mine {
        let tally = |o: &Outcome| RowTally::of(s.scene, o, s.map, f.dt);
        // the unguided samples do not depend on the rules: drawn once per scene
        progress.message("unguided samples");
        progress.inc(1);
        let off = SampleOptions { guided: false, ..sample_opts.clone() };
        let unguided_plans = sample_scene(model, cfg, s.scene, s.map, &[], &off, device)?;
        let no_rules = SceneRules::new(s.scene, Some(s.map), &[], s.scene.past - 1)?;
        let reference = tally(&logged_outcome(s.scene, &no_rules)?);
        let mut rows = Vec::new();
        for fam in &families {
            progress.message(&fam.name);
            progress.inc(1);
            let rules = SceneRules::new(s.scene, Some(s.map), &fam.rules, s.scene.past - 1)?;
            let scored = plans_of(s.scene, &rules, unguided_tensor(&unguided_plans, device))?;
            let p = sample_scene(model, cfg, s.scene, s.map, &fam.rules, &sample_opts, device)?;
            let mut by_method = vec![
                (Method::Logged, logged_outcome(s.scene, &rules)?),
                (Method::Unguided, chosen(&scored, 0)),
                (Method::Filtering, chosen(&scored, scored.chosen)),
                (Method::Ctg, chosen(&p, p.chosen)),
            ];
            if let Some(l) = latent {
                by_method
                    .push((Method::CvaeLatent, latent_outcome(l, s.scene, &rules, opts, device)?));
            }
            rows.extend(by_method.iter().map(|(m, o)| (fam.name.clone(), *m, tally(o))));
        }
        let fam = families.last().expect("families");
        let mut tradeoff = Vec::new();
        for &w in &opts.tradeoff_weights {
            progress.message(&format!("trade-off weight {w}"));
            progress.inc(1);
            let so = SampleOptions { weight: w, ..sample_opts.clone() };
            let p = sample_scene(model, cfg, s.scene, s.map, &fam.rules, &so, device)?;
            tradeoff.push((w, tally(&chosen(&p, p.chosen))));
        }
        out.push(SceneTally { index, reference, rows, tradeoff });
    }
    progress.finish();
    Ok(out)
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
