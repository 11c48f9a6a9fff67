//! Scene sampling: every vehicle of a scene denoised jointly, `S` samples each, with the rules'
//! smooth robustness as the guidance loss on the clean prediction (CTG's Adam steps on the
//! clean sample, `core::guided::GuideMode::CleanAdam`), then filtering: the scene sample whose exact rule loss is lowest.
//! Rules that couple vehicles (`no_collision`, `gap_ahead`) see sample `s` of every vehicle as
//! one scene.

use motionkit_core::backend::{Device, Tensor, to_vec};
use motionkit_core::guided::{Conditioning, GuideMode, GuidedSampling, Sampler, sample};
use motionkit_core::rng::Rng;
use motionkit_core::stl::Semantics;
use motionkit_data::roadnet::MapRaster;
use motionkit_data::traffic::TrafficScene;
use serde::Serialize;

use crate::config::CtgConfig;
use crate::features::{SampleRef, collate, extract};
use crate::model::{CtgModel, unnorm_actions};
use crate::rules::{Rule, SceneRules};

/// How to sample.
#[derive(Clone, Debug)]
pub struct SampleOptions {
    /// Samples per vehicle (scene samples).
    pub samples: usize,
    /// Denoising steps (`None`: the model's K).
    pub steps: Option<usize>,
    pub sampler: Option<Sampler>,
    /// Apply the rules during denoising (CTG); `false`: unguided, filtering still picks a sample.
    pub guided: bool,
    /// Guidance strength: each denoising step's clean prediction may move by at most
    /// `weight * sigma_k` (`core::guided::GuideMode::CleanAdam`).
    pub weight: f64,
    /// Adam steps on the clean prediction per denoising step.
    pub guide_steps: usize,
    /// Temperature of the smooth (log-sum-exp) robustness used for guidance.
    pub temperature: f64,
    pub seed: u64,
}

impl SampleOptions {
    pub fn new(samples: usize, seed: u64) -> SampleOptions {
        SampleOptions {
            samples,
            steps: None,
            sampler: None,
            guided: true,
            weight: 5.0,
            guide_steps: 5,
            temperature: 0.2,
            seed,
        }
    }
}

/// The samples of one scene.
#[derive(Clone, Debug, Serialize)]
pub struct ScenePlans {
    pub scene: String,
    pub vehicles: Vec<String>,
    /// World states `[sample][vehicle][step]` `(x, y, h, s)`.
    pub states: Vec<Vec<Vec<[f64; 4]>>>,
    /// Exact robustness `[rule][sample][vehicle]`.
    pub robustness: Vec<Vec<Vec<f64>>>,
    /// `[rule][vehicle]`: which vehicles each rule constrains.
    pub applies: Vec<Vec<bool>>,
    /// Exact weighted rule loss per scene sample.
    pub loss: Vec<f64>,
    /// The sample filtering keeps.
    pub chosen: usize,
}

/// World states `[S, A, T, 4]` of local states `[A * S, T, 4]` (row `a * S + s`) of vehicles
/// whose current world poses are `poses[a]`.
pub fn to_world(local: Tensor<3>, poses: &[[f64; 3]], samples: usize) -> Tensor<4> {
    let [_, t, _] = local.dims();
    let a = poses.len();
    let dev = local.device();
    let col = |f: &dyn Fn(&[f64; 3]) -> f64| {
        let v: Vec<f32> =
            poses.iter().flat_map(|p| std::iter::repeat_n(f(p) as f32, samples)).collect();
        motionkit_core::backend::tensor(v, [a * samples, 1], &dev)
    };
    let (px, py, th) = (col(&|p| p[0]), col(&|p| p[1]), col(&|p| p[2]));
    let (c, s) = (th.clone().cos(), th.clone().sin());
    let x = local.clone().narrow(2, 0, 1).reshape([a * samples, t]);
    let y = local.clone().narrow(2, 1, 1).reshape([a * samples, t]);
    let wx = x.clone() * c.clone() - y.clone() * s.clone() + px;
    let wy = x * s + y * c + py;
    let h = local.clone().narrow(2, 2, 1).reshape([a * samples, t]) + th;
    let sp = local.narrow(2, 3, 1).reshape([a * samples, t]);
    Tensor::stack::<3>(vec![wx, wy, h, sp], 2).reshape([a, samples, t, 4]).swap_dims(0, 1)
}

/// Host copy `[S][A][T]` of world states `[S, A, T, 4]`.
pub fn host_states(states: Tensor<4>) -> Vec<Vec<Vec<[f64; 4]>>> {
    let [s, a, t, _] = states.dims();
    let v = to_vec(states);
    (0..s)
        .map(|si| {
            (0..a)
                .map(|ai| {
                    (0..t)
                        .map(|ti| {
                            let o = ((si * a + ai) * t + ti) * 4;
                            [v[o] as f64, v[o + 1] as f64, v[o + 2] as f64, v[o + 3] as f64]
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// The index of the lowest loss (ties keep the first).
pub fn choose(loss: &[f64]) -> usize {
    (0..loss.len()).fold(0, |best, i| if loss[i] < loss[best] { i } else { best })
}

/// Sample every vehicle of `scene` from its current frame (`past - 1`) on `map` under `rules`.
pub fn sample_scene(
    model: &CtgModel,
    cfg: &CtgConfig,
    scene: &TrafficScene,
    map: &MapRaster,
    rules: &[Rule],
    opts: &SampleOptions,
    device: &Device,
) -> crate::Result<ScenePlans> {
    let dev = device.clone().autodiff();
    let f = &cfg.features;
    if (scene.dt - f.dt).abs() > 1e-9 {
        return Err(crate::Error::invalid(
            format!("scene `{}`", scene.id),
            format!("frames are {} s apart; the model was trained on {} s frames", scene.dt, f.dt),
        ));
    }
    let frame = scene.past - 1;
    let (a, s) = (scene.vehicles.len(), opts.samples.max(1));
    let samples: Vec<_> = (0..a)
        .flat_map(|v| {
            let one = extract(scene, map, SampleRef { scene: 0, vehicle: v, frame }, f);
            std::iter::repeat_n(one, s)
        })
        .collect();
    let poses: Vec<[f64; 3]> =
        samples.iter().step_by(s).map(|x| [x.pose.x, x.pose.y, x.pose.theta]).collect();
    let (cond, _) = collate(&samples, f, &dev);
    let ctx = model.context(&cond).detach();
    let scene_rules = SceneRules::new(scene, Some(map), rules, frame)?;
    let semantics = Semantics::Smooth { temperature: opts.temperature };
    let world = |x0n: Tensor<3>| {
        to_world(ctx.current.rollout(unnorm_actions(x0n, &f.normalization), f.dt), &poses, s)
    };
    // a bad rule surfaces here, before sampling starts
    scene_rules.loss(&world(Tensor::zeros([a * s, f.future, 2], &dev)), semantics, 1.0)?;
    let objective = |x0n: Tensor<3>| -> Tensor<1> {
        scene_rules
            .loss(&world(x0n), semantics, opts.weight)
            .expect("rules checked before sampling")
    };
    let settings = GuidedSampling {
        schedule_steps: cfg.diffusion.steps,
        steps: opts.steps.unwrap_or(cfg.diffusion.steps),
        sampler: opts.sampler.unwrap_or(cfg.diffusion.sampler),
        cfg_weight: 0.0,
        mode: if opts.guided {
            GuideMode::CleanAdam { steps: opts.guide_steps, scale: opts.weight }
        } else {
            GuideMode::Off
        },
        noisy_alpha: None,
        seed: Rng::for_item(opts.seed, &scene.id).next_u64(),
    };
    let predict = |xk: Tensor<3>, ks: &[usize], _: Conditioning| model.forward(xk, ks, &ctx, cfg);
    let guided: Option<&dyn Fn(Tensor<3>) -> Tensor<1>> = (!rules.is_empty()).then_some(&objective);
    let x0 = sample(&settings, [a * s, f.future, 2], &predict, guided, &dev);
    let states = world(x0);
    plans_of(scene, &scene_rules, states)
}

/// Score world states `[S, A, T, 4]` of a scene under its rules and pick the filtered sample.
pub fn plans_of(
    scene: &TrafficScene,
    rules: &SceneRules,
    states: Tensor<4>,
) -> crate::Result<ScenePlans> {
    let [s, a, _, _] = states.dims();
    let exact = rules.exact(&states)?;
    let loss: Vec<f64> = (0..s)
        .map(|si| {
            (0..rules.rules.len())
                .map(|r| {
                    (0..a)
                        .filter(|&ai| rules.applies[r][ai])
                        .map(|ai| rules.rules[r].weight * (-exact[r][si * a + ai]).max(0.0))
                        .sum::<f64>()
                })
                .sum()
        })
        .collect();
    Ok(ScenePlans {
        scene: scene.id.clone(),
        vehicles: scene.vehicles.iter().map(|v| v.id.clone()).collect(),
        states: host_states(states),
        robustness: exact
            .iter()
            .map(|r| (0..s).map(|si| r[si * a..(si + 1) * a].to_vec()).collect())
            .collect(),
        applies: rules.applies.clone(),
        chosen: choose(&loss),
        loss,
    })
}
