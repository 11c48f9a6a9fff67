//! Sampling: DDPM (full or strided) with classifier-free weighting, clean guidance (Eq. 5.8), noisy
//! guidance (Eq. 5.7), filtering, and closed-loop re-planning.

use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::guided::{Conditioning, GuidedSampling, sample};
use motionkit_data::{MapLayer, Scene};
use motionkit_geometry::P2;

pub use crate::config::Sampler;
use crate::config::{FeatureConfig, TraceConfig};
use crate::dynamics::unicycle_states;
use crate::features::{SampleRef, collate, extract};
use crate::guidance::{GuideKind, GuideTerm, SceneGuide, social_groups};
use crate::model::{Context, TraceModel, unnorm_actions};

/// Who to plan for: the agents of a scene at a frame, with their goals (one per agent, for
/// waypoint guidance) when known.
#[derive(Clone, Debug)]
pub struct PlanRequest<'a> {
    pub scene: &'a Scene,
    /// The current frame.
    pub frame: usize,
    /// Indices into `scene.agents`.
    pub agents: &'a [usize],
    pub goals: Option<Vec<P2>>,
}

/// How a closed-loop rollout re-plans.
#[derive(Clone, Copy, Debug)]
pub struct ClosedLoop {
    /// Steps to simulate.
    pub duration: usize,
    /// Re-plan every this many steps.
    pub replan: usize,
}

pub use motionkit_core::guided::GuideMode;

/// Guidance on the clean prediction without a backward pass through the denoiser (`--mode
/// adam`): 5 Adam steps on the prediction itself, as CTG guides, each moving it at most 6 x the
/// step's posterior standard deviation. A denoising step then costs one forward pass, where
/// TRACE's clean guidance ([`GuideMode::Clean`]) costs a forward and a backward.
pub const ADAM_GUIDANCE: GuideMode = GuideMode::CleanAdam { steps: 5, scale: 6.0 };

#[derive(Clone, Debug)]
pub struct SampleOpts {
    /// Samples per agent.
    pub samples: usize,
    /// Classifier-free weight: eps = (1 + w) eps_cond - w eps_uncond.
    pub w: f64,
    /// Denoising steps (the model's K for full DDPM; fewer = strided).
    pub steps: usize,
    pub guide: Vec<GuideTerm>,
    pub mode: GuideMode,
    /// Scale of noisy guidance: mean -= alpha * Sigma_k * grad. The default makes the summed
    /// step sizes over the schedule equal those of clean guidance (alpha = K / sum_k Sigma_k).
    pub noisy_alpha: Option<f64>,
    /// `None`: the sampler the checkpoint is meant for (`diffusion.sampler`).
    pub sampler: Option<Sampler>,
    /// How filtering picks the samples when a term couples agents.
    pub selection: Selection,
    pub seed: u64,
}

/// How filtering picks each agent's sample when a guidance term couples agents (agent
/// avoidance, social groups); with uncoupled terms each agent takes its lowest-loss sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Selection {
    /// One sample index for the whole scene (the reference's filtering): the index whose
    /// loss summed over agents is lowest.
    SceneIndex,
    /// Each agent its own sample: the summed loss with the coupling terms taken between the
    /// chosen samples, minimized by local search ([`choose_coupled`]) from the best shared
    /// index and from every agent's best sample under the uncoupled terms. Never worse than
    /// [`Selection::SceneIndex`] in that loss.
    #[default]
    PerAgent,
}

impl SampleOpts {
    pub fn new(samples: usize, steps: usize, guide: Vec<GuideTerm>, seed: u64) -> Self {
        Self {
            samples,
            w: 0.0,
            steps,
            guide,
            mode: GuideMode::Clean,
            noisy_alpha: None,
            sampler: None,
            selection: Selection::default(),
            seed,
        }
    }
}

/// Plans for the agents of one scene.
#[derive(Clone, Debug)]
pub struct Plans {
    /// Planning frame (the current frame of every agent).
    pub t: usize,
    pub agents: Vec<usize>,
    pub samples: usize,
    pub horizon: usize,
    /// World positions `[agent][sample][step]`.
    pub world: Vec<Vec<Vec<P2>>>,
    /// Speeds `[agent][sample][step]`.
    pub speed: Vec<Vec<Vec<f64>>>,
    /// Weighted guidance loss per agent and sample.
    pub loss: Vec<Vec<f64>>,
    /// Chosen sample per agent (filtering).
    pub chosen: Vec<usize>,
}

/// Signed distance field of a scene map, as a `[1, 1, H, W]` tensor.
pub fn sdf_tensor(map: &MapLayer, device: &Device) -> Tensor<4> {
    sdf_values_tensor(&map.occupancy.signed_distance(1), map, device)
}

/// The same from signed distances already computed for `map` (row-major, metres).
pub fn sdf_values_tensor(sdf: &[f64], map: &MapLayer, device: &Device) -> Tensor<4> {
    let g = map.occupancy.grid;
    tensor(sdf.iter().map(|&v| v as f32).collect(), [1, 1, g.height, g.width], device)
}

/// Agents of `scene` that can be planned at frame `t` (present with their current state).
pub fn plannable(scene: &Scene, t: usize) -> Vec<usize> {
    (0..scene.agents.len())
        .filter(|&a| scene.agents[a].at(t).is_some() && t > scene.agents[a].first_frame)
        .collect()
}

/// World-frame positions `[A, S, T, 2]` and speeds `[A, S, T]` of local states `[B, T, 4]`.
fn to_world(
    states: Tensor<3>,
    cos: &Tensor<3>,
    sin: &Tensor<3>,
    origin: &Tensor<3>,
    a: usize,
    s: usize,
) -> (Tensor<4>, Tensor<3>) {
    let t = states.dims()[1];
    let x = states.clone().narrow(2, 0, 1);
    let y = states.clone().narrow(2, 1, 1);
    let wx = x.clone() * cos.clone() - y.clone() * sin.clone();
    let wy = x * sin.clone() + y * cos.clone();
    let pos = Tensor::cat(vec![wx, wy], 2) + origin.clone();
    (pos.reshape([a, s, t, 2]), states.narrow(2, 2, 1).reshape([a, s, t]))
}

/// What sampling any model for the agents of one scene needs: features (rows repeated per
/// sample, agent-major), the local->world transform per row, and the guidance losses.
pub struct SceneBatch {
    pub samples: Vec<crate::features::Sample>,
    pub cond: crate::features::Cond,
    pub guide: SceneGuide,
    /// The requested terms that apply (obstacle needs a map, waypoint needs goals).
    pub terms: Vec<GuideTerm>,
    cos: Tensor<3>,
    sin: Tensor<3>,
    origin: Tensor<3>,
}

impl SceneBatch {
    pub fn new(
        request: &PlanRequest,
        per_agent: usize,
        terms: &[GuideTerm],
        cfg: &FeatureConfig,
        dev: &Device,
    ) -> Self {
        let PlanRequest { scene, frame: t, agents, .. } = *request;
        let goals = request.goals.clone();
        let (a, s) = (agents.len(), per_agent);
        let b = a * s;
        let scenes = std::slice::from_ref(scene);
        let samples: Vec<_> = agents
            .iter()
            .map(|&ag| extract(scenes, SampleRef { scene: 0, agent: ag, t }, cfg))
            .collect();
        let (cond, _) = collate(&samples, cfg, dev, None);
        let cond = cond.repeat_each(s);
        let rep = |f: &dyn Fn(&crate::features::Sample) -> f32| -> Vec<f32> {
            samples.iter().flat_map(|x| std::iter::repeat_n(f(x), s)).collect()
        };
        let cos = tensor(rep(&|x| x.pose.theta.cos() as f32), [b, 1, 1], dev);
        let sin = tensor(rep(&|x| x.pose.theta.sin() as f32), [b, 1, 1], dev);
        let origin = tensor(
            samples
                .iter()
                .flat_map(|x| std::iter::repeat_n([x.pose.x as f32, x.pose.y as f32], s))
                .flatten()
                .collect(),
            [b, 1, 2],
            dev,
        );
        let pos: Vec<P2> = samples.iter().map(|x| [x.pose.x, x.pose.y]).collect();
        let hd: Vec<f64> = samples.iter().map(|x| x.pose.theta).collect();
        let now = AgentsNow {
            position: pos,
            heading: hd,
            radius: samples.iter().map(|x| x.radius).collect(),
        };
        let guide = scene_guide(scene, now, s, goals, terms, dev);
        let terms = applicable(terms, &guide);
        Self { samples, cond, guide, terms, cos, sin, origin }
    }

    /// World positions `[A, S, T, 2]` and speeds `[A, S, T]` of local states `[B, T, 4]`.
    pub fn world(&self, states: Tensor<3>) -> (Tensor<4>, Tensor<3>) {
        to_world(states, &self.cos, &self.sin, &self.origin, self.guide.agents, self.guide.samples)
    }

    /// Plans (host arrays, filtered choice by `selection`) from final local states.
    pub fn plans(
        &self,
        t: usize,
        agents: &[usize],
        states: Tensor<3>,
        selection: Selection,
    ) -> Plans {
        let (a, s) = (self.guide.agents, self.guide.samples);
        let h = states.dims()[1];
        let (pos, sp) = self.world(states);
        let (per, _) = self.guide.total(&self.terms, &pos, &sp);
        let (pv, sv, lv) = (to_vec(pos.clone()), to_vec(sp.clone()), to_vec(per));
        let world: Vec<Vec<Vec<P2>>> = (0..a)
            .map(|ai| {
                (0..s)
                    .map(|si| {
                        (0..h)
                            .map(|ti| {
                                let k = ((ai * s + si) * h + ti) * 2;
                                [pv[k] as f64, pv[k + 1] as f64]
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let speed = (0..a)
            .map(|ai| {
                (0..s)
                    .map(|si| (0..h).map(|ti| sv[(ai * s + si) * h + ti] as f64).collect())
                    .collect()
            })
            .collect();
        let loss: Vec<Vec<f64>> =
            (0..a).map(|ai| (0..s).map(|si| lv[ai * s + si] as f64).collect()).collect();
        let chosen = filter(&self.guide, &self.terms, (&pos, &sp), &world, &loss, selection);
        Plans { t, agents: agents.to_vec(), samples: s, horizon: h, world, speed, loss, chosen }
    }
}

/// The planned agents at the current frame.
struct AgentsNow {
    position: Vec<P2>,
    heading: Vec<f64>,
    radius: Vec<f64>,
}

/// Guidance context for the agents x `samples` of a scene.
fn scene_guide(
    scene: &Scene,
    agents: AgentsNow,
    samples: usize,
    goals: Option<Vec<P2>>,
    terms: &[GuideTerm],
    dev: &Device,
) -> SceneGuide {
    let has = |f: fn(&GuideKind) -> bool| terms.iter().any(|g| f(&g.kind));
    SceneGuide {
        agents: agents.position.len(),
        samples,
        goals,
        sdf: if has(|k| matches!(k, GuideKind::Obstacle)) {
            scene.map.as_ref().map(|m| (sdf_tensor(m, dev), m.occupancy.grid))
        } else {
            None
        },
        social: has(|k| matches!(k, GuideKind::Social))
            .then(|| social_groups(&agents.position, &agents.heading, 3.0)),
        radius: agents.radius,
        device: dev.clone(),
    }
}

/// The terms that can be evaluated: obstacle guidance needs a map, waypoint guidance goals.
fn applicable(terms: &[GuideTerm], guide: &SceneGuide) -> Vec<GuideTerm> {
    terms
        .iter()
        .filter(|g| !matches!(g.kind, GuideKind::Obstacle) || guide.sdf.is_some())
        .filter(|g| !matches!(g.kind, GuideKind::Waypoint) || guide.goals.is_some())
        .cloned()
        .collect()
}

/// Sample `opts.samples` futures for each agent in `agents` at frame `t` of `scene`, all agents
/// denoised jointly in one batch. `goals` (per agent in `agents`) are used by waypoint guidance.
pub fn sample_scene(
    model: &TraceModel,
    cfg: &TraceConfig,
    request: &PlanRequest,
    opts: &SampleOpts,
    device: &Device,
) -> Plans {
    let dev = device.clone().autodiff();
    let (a, s, h) = (request.agents.len(), opts.samples, cfg.features.horizon);
    let b = a * s;
    let batch = SceneBatch::new(request, s, &opts.guide, &cfg.features, &dev);
    let cond = &batch.cond;
    let ctx_c: Context = model.context(cond).detach();
    let ctx_u = (opts.w != 0.0).then(|| model.context(&cond.unconditional()).detach());
    let terms = &batch.terms;
    // the summed guidance loss of clean normalized actions
    let objective = |x0n: Tensor<3>| -> Tensor<1> {
        let (pos, sp) = batch.world(unicycle_states(
            ctx_c.cur.clone(),
            unnorm_actions(x0n, &cfg.features),
            &cfg.features,
        ));
        batch.guide.total(terms, &pos, &sp).1
    };
    let settings = GuidedSampling {
        schedule_steps: cfg.diffusion.steps,
        steps: opts.steps,
        sampler: opts.sampler.unwrap_or(cfg.diffusion.sampler),
        cfg_weight: if ctx_u.is_some() { opts.w } else { 0.0 },
        mode: opts.mode,
        noisy_alpha: opts.noisy_alpha,
        seed: opts.seed,
    };
    let predict = |xk: Tensor<3>, ks: &[usize], c: Conditioning| {
        let ctx = match (c, &ctx_u) {
            (Conditioning::Dropped, Some(cu)) => cu,
            _ => &ctx_c,
        };
        model.forward(xk, ks, ctx, cfg)
    };
    let objective: Option<&dyn Fn(Tensor<3>) -> Tensor<1>> =
        (!terms.is_empty()).then_some(&objective);
    let x = sample(&settings, [b, h, 2], &predict, objective, &dev);
    // final trajectories and per-sample losses (all requested terms, for filtering)
    batch.plans(
        request.frame,
        request.agents,
        unicycle_states(ctx_c.cur.clone(), unnorm_actions(x, &cfg.features), &cfg.features),
        opts.selection,
    )
}

/// The filtered choice of every agent's sample: [`choose`] without coupling terms or with
/// [`Selection::SceneIndex`], else [`choose_coupled`] on the uncoupled terms' losses and the
/// coupling terms between samples. `pos` `[A, S, T, 2]` and `speed` `[A, S, T]` are the plans'
/// tensors, `world` the same positions on the host, `loss` every term's loss per agent and
/// sample.
fn filter(
    guide: &SceneGuide,
    terms: &[GuideTerm],
    (pos, speed): (&Tensor<4>, &Tensor<3>),
    world: &[Vec<Vec<P2>>],
    loss: &[Vec<f64>],
    selection: Selection,
) -> Vec<usize> {
    let coupled = terms.iter().any(|g| g.kind.scene_level());
    if !coupled || selection == Selection::SceneIndex {
        return choose(loss, coupled);
    }
    let uncoupled: Vec<GuideTerm> =
        terms.iter().filter(|g| !g.kind.scene_level()).cloned().collect();
    let (a, s) = (loss.len(), loss.first().map_or(0, Vec::len));
    let unary: Vec<Vec<f64>> = if uncoupled.is_empty() {
        vec![vec![0.0; s]; a]
    } else {
        let v = to_vec(guide.total(&uncoupled, pos, speed).0);
        (0..a).map(|ai| (0..s).map(|si| v[ai * s + si] as f64).collect()).collect()
    };
    choose_coupled(&unary, |i, si, j, sj| guide.coupling(terms, world, (i, si), (j, sj)))
}

/// Per-agent samples `c` minimizing `sum_i unary[i][c_i] + sum_{i != j} pair(i, c_i, j, c_j)`
/// (`pair(i, si, j, sj)`: the coupling loss on agent `i` taking sample `si` from agent `j`
/// taking `sj`): local search by single-agent moves (the best move first) from the best shared
/// index and from each agent's own best unary sample, the lower of the two kept (ties: the
/// shared start).
pub fn choose_coupled(
    unary: &[Vec<f64>],
    pair: impl Fn(usize, usize, usize, usize) -> f64,
) -> Vec<usize> {
    let a = unary.len();
    let s = unary.first().map_or(0, Vec::len);
    if a == 0 || s == 0 {
        return vec![0; a];
    }
    // every pair cost once (the search below looks each up many times)
    let mut table = vec![0.0; a * s * a * s];
    for i in 0..a {
        for si in 0..s {
            for j in (0..a).filter(|&j| j != i) {
                for sj in 0..s {
                    table[((i * s + si) * a + j) * s + sj] = pair(i, si, j, sj);
                }
            }
        }
    }
    let pair = |i: usize, si: usize, j: usize, sj: usize| table[((i * s + si) * a + j) * s + sj];
    let objective = |c: &[usize]| {
        let mut total: f64 = (0..a).map(|i| unary[i][c[i]]).sum();
        for i in 0..a {
            for j in (0..a).filter(|&j| j != i) {
                total += pair(i, c[i], j, c[j]);
            }
        }
        total
    };
    let argmin = |f: &dyn Fn(usize) -> f64| {
        (0..s).map(|k| (k, f(k))).min_by(|x, y| x.1.total_cmp(&y.1)).map_or(0, |x| x.0)
    };
    let shared = argmin(&|k| objective(&vec![k; a]));
    let own: Vec<usize> = unary.iter().map(|u| argmin(&|k| u[k])).collect();
    // best improvement: the single agent move that lowers the objective most, until none does
    let descend = |mut c: Vec<usize>| {
        for _move in 0..(4 * a * s) {
            let mut best: Option<(usize, usize, f64)> = None;
            for i in 0..a {
                let cost = |k: usize| {
                    let mut v = unary[i][k];
                    for j in (0..a).filter(|&j| j != i) {
                        v += pair(i, k, j, c[j]) + pair(j, c[j], i, k);
                    }
                    v
                };
                let now = cost(c[i]);
                let k = argmin(&cost);
                let gain = now - cost(k);
                if gain > 1e-12 && best.is_none_or(|b| gain > b.2) {
                    best = Some((i, k, gain));
                }
            }
            let Some((i, k, _)) = best else { break };
            c[i] = k;
        }
        c
    };
    let from_shared = descend(vec![shared; a]);
    let from_own = descend(own);
    if objective(&from_own) < objective(&from_shared) { from_own } else { from_shared }
}

/// Filtering: the lowest-loss sample per agent, or one sample index for the whole scene when
/// a term couples agents (its loss summed over agents). Ties keep the first sample.
pub fn choose(loss: &[Vec<f64>], scene_level: bool) -> Vec<usize> {
    let argmin = |v: &[f64]| {
        v.iter().enumerate().min_by(|x, y| x.1.total_cmp(y.1)).map(|x| x.0).unwrap_or(0)
    };
    if scene_level {
        let s = loss.first().map(|v| v.len()).unwrap_or(0);
        let tot: Vec<f64> = (0..s).map(|j| loss.iter().map(|v| v[j]).sum()).collect();
        vec![argmin(&tot); loss.len()]
    } else {
        loss.iter().map(|v| argmin(v)).collect()
    }
}

/// Closed-loop rollout of the request's agents: starting at its frame `t0`, plan every `replan`
/// steps for `duration` steps, executing the chosen plan and feeding it back as history. Returns
/// the scene with the executed motion (frames after `t0` replaced) and the plans made.
pub fn closed_loop(
    model: &TraceModel,
    cfg: &TraceConfig,
    request: &PlanRequest,
    rollout_cfg: ClosedLoop,
    opts: &SampleOpts,
    device: &Device,
) -> (Scene, Vec<(usize, Plans)>) {
    let PlanRequest { scene, frame: t0, agents, .. } = *request;
    let ClosedLoop { duration, replan } = rollout_cfg;
    let goals = &request.goals;
    let mut sc = scene.clone();
    for tr in &mut sc.agents {
        let keep = (t0 + 1).saturating_sub(tr.first_frame).min(tr.xy.len());
        tr.xy.truncate(keep);
    }
    sc.frames = t0 + 1 + duration;
    let mut history = Vec::new();
    let mut t = t0;
    let mut round = 0u64;
    while t < t0 + duration {
        let live: Vec<usize> =
            agents.iter().copied().filter(|&ag| sc.agents[ag].at(t).is_some()).collect();
        if live.is_empty() {
            break;
        }
        let g = goals.as_ref().map(|g| {
            live.iter().map(|&ag| g[agents.iter().position(|&x| x == ag).unwrap()]).collect()
        });
        let o = SampleOpts { seed: opts.seed.wrapping_add(round), ..opts.clone() };
        let plans = sample_scene(
            model,
            cfg,
            &PlanRequest { scene: &sc, frame: t, agents: &live, goals: g },
            &o,
            device,
        );
        let n = replan.min(t0 + duration - t);
        for (i, &ag) in live.iter().enumerate() {
            let c = plans.chosen[i];
            for k in 0..n {
                sc.agents[ag].xy.push(plans.world[i][c][k]);
            }
        }
        history.push((t, plans));
        t += n;
        round += 1;
    }
    (sc, history)
}

/// Guidance losses of finished plans under other terms (filtering unguided samples by any
/// objective without sampling again). Returns per-agent-sample losses and the filtered choice.
pub fn rescore(
    plans: &Plans,
    scene: &Scene,
    terms: &[GuideTerm],
    goals: Option<Vec<P2>>,
    sdf: Option<&Tensor<4>>,
    selection: Selection,
    device: &Device,
) -> (Vec<Vec<f64>>, Vec<usize>) {
    let (a, s, h) = (plans.agents.len(), plans.samples, plans.horizon);
    let pos = tensor(
        plans.world.iter().flatten().flatten().flat_map(|p| [p[0] as f32, p[1] as f32]).collect(),
        [a, s, h, 2],
        device,
    );
    let sp = tensor(
        plans.speed.iter().flatten().flatten().map(|&v| v as f32).collect(),
        [a, s, h],
        device,
    );
    let t = plans.t;
    let p: Vec<P2> =
        plans.agents.iter().map(|&ag| scene.agents[ag].at(t).unwrap_or([0.0, 0.0])).collect();
    let hd: Vec<f64> = plans
        .agents
        .iter()
        .map(|&ag| {
            let tr = &scene.agents[ag];
            tr.states(scene.dt)[t - tr.first_frame][2]
        })
        .collect();
    let radius = plans.agents.iter().map(|&ag| scene.agents[ag].radius).collect();
    let now = AgentsNow { position: p.clone(), heading: hd.clone(), radius };
    let mut guide = scene_guide(scene, now, s, goals, &[], device);
    if terms.iter().any(|g| matches!(g.kind, GuideKind::Social)) {
        guide.social = Some(social_groups(&p, &hd, 3.0));
    }
    guide.sdf = match (sdf, &scene.map) {
        (Some(t), Some(m)) => Some((t.clone(), m.occupancy.grid)),
        _ => None,
    };
    let terms = applicable(terms, &guide);
    let (per, _) = guide.total(&terms, &pos, &sp);
    let v = to_vec(per);
    let loss: Vec<Vec<f64>> =
        (0..a).map(|ai| (0..s).map(|si| v[ai * s + si] as f64).collect()).collect();
    let chosen = filter(&guide, &terms, (&pos, &sp), &plans.world, &loss, selection);
    (loss, chosen)
}
