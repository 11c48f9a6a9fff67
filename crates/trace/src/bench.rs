//! Benchmarks of TRACE: latency of one guided plan for a 20-agent scene (full and strided), one
//! guided denoising step, and training throughput.

use std::time::Instant;

use motionkit_core::backend::{Device, scalar};
use motionkit_core::diffusion::Schedule;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::{AdamConfig, Stepper};
use motionkit_data::orca::{OrcaConfig, generate_scene};

use crate::config::{LossConfig, TraceConfig};
use crate::features::{collate, extract, training_refs};
use crate::guidance::parse_spec;
use crate::model::TraceModel;
use crate::sample::{GuideMode, PlanRequest, SampleOpts, plannable, sample_scene};
use crate::train::loss;

/// One measured quantity.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Measure {
    pub name: String,
    pub value: f64,
    pub unit: String,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The bench's 20-pedestrian ORCA-Maps scene.
fn planning_scene() -> motionkit_data::Scene {
    let mut oc = OrcaConfig::maps();
    oc.min_agents = 20;
    oc.max_agents = 20;
    generate_scene(&oc, 7, 0)
}

/// Median seconds of one guided plan (waypoint, obstacle and agent guidance; 20 samples for
/// every pedestrian of the bench scene) at `steps` denoising steps, with the checkpoint's own
/// sampler and guidance entering as `mode`.
pub fn plan_latency(
    model: &TraceModel,
    cfg: &TraceConfig,
    steps: usize,
    mode: GuideMode,
    reps: usize,
    device: &Device,
) -> f64 {
    let scene = planning_scene();
    let t = cfg.features.history - 1;
    let agents = plannable(&scene, t);
    let goals: Vec<_> = agents.iter().map(|&a| scene.agents[a].at(t + 40).unwrap()).collect();
    let guide = parse_spec("waypoint,obstacle,agent").expect("static spec");
    let times: Vec<f64> = (0..reps.max(1))
        .map(|r| {
            let o = SampleOpts { mode, ..SampleOpts::new(20, steps, guide.clone(), r as u64) };
            let request = PlanRequest {
                scene: &scene,
                frame: t,
                agents: &agents,
                goals: Some(goals.clone()),
            };
            let s = Instant::now();
            let _ = sample_scene(model, cfg, &request, &o, device);
            s.elapsed().as_secs_f64()
        })
        .collect();
    median(times)
}

/// What [`run`] measures.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Denoising steps of the full plan (the model's own).
    pub steps_full: usize,
    /// Steps of the strided plan.
    pub steps_few: usize,
    /// Repetitions of each measure (median reported).
    pub reps: usize,
    /// Whether to time the two plans (most of the bench's minute); the denoising and training
    /// steps are always timed.
    pub plans: bool,
}

/// Run the benchmarks with `model` (a trained one gives realistic guidance work).
pub fn run(
    model: &TraceModel,
    cfg: &TraceConfig,
    bench: &BenchConfig,
    device: &Device,
    mut log: impl FnMut(&Measure),
) -> Vec<Measure> {
    let reps = bench.reps;
    let mut out = Vec::new();
    let mut push = |m: Measure| {
        log(&m);
        out.push(m);
    };
    let scene = planning_scene();
    let t = cfg.features.history - 1;
    let agents = plannable(&scene, t);
    if bench.plans {
        for (label, steps) in [("full", bench.steps_full), ("strided", bench.steps_few)] {
            push(Measure {
                name: format!(
                    "guided plan, {} agents x 20 samples, {steps} steps ({label})",
                    agents.len()
                ),
                value: plan_latency(model, cfg, steps, GuideMode::Clean, reps, device),
                unit: "s".into(),
            });
        }
    }
    // one guided denoising step at batch 400 (forward + backward to the input)
    let dev = device.clone().autodiff();
    let samples: Vec<_> = agents
        .iter()
        .map(|&a| {
            extract(
                std::slice::from_ref(&scene),
                crate::features::SampleRef { scene: 0, agent: a, t },
                &cfg.features,
            )
        })
        .collect();
    let (cond, _) = collate(&samples, &cfg.features, &dev, None);
    let cond = cond.repeat_each(20);
    let ctx = model.context(&cond).detach();
    let b = cond.cur.dims()[0];
    let mut rng = Rng::new(1);
    let times: Vec<f64> = (0..(reps * 3).max(3))
        .map(|_| {
            let x = rng.normal_tensor([b, cfg.features.horizon, 2], &dev).require_grad();
            let s = Instant::now();
            let y = model.forward(x.clone(), &vec![50; b], &ctx, cfg);
            let g = x.grad(&y.powi_scalar(2).sum().backward()).unwrap();
            let _ = scalar(g.slice([0..1, 0..1, 0..1]).reshape([1]));
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    push(Measure {
        name: format!("denoiser forward+backward to input, batch {b}"),
        value: median(times),
        unit: "ms".into(),
    });
    // the reference's loss, which the PyTorch twin computes, then the checkpoint's own when it
    // adds the obstacle term
    let scenes: Vec<_> = (0..24).map(|i| generate_scene(&OrcaConfig::maps(), 3, i)).collect();
    let reference = TraceConfig { loss: LossConfig::default(), ..cfg.clone() };
    let step = training_step(&scenes, &reference, reps, &dev);
    push(Measure {
        name: format!("training step fwd+bwd+Adam, batch {TRAINING_BATCH} (model only)"),
        value: step.model_ms,
        unit: "ms".into(),
    });
    push(Measure {
        name: format!(
            "training throughput incl. features, batch {TRAINING_BATCH} ({} preset)",
            cfg.preset
        ),
        value: step.samples_per_second,
        unit: "samples/s".into(),
    });
    if cfg.loss.obstacle_weight > 0.0 {
        push(Measure {
            name: format!(
                "the same step with the obstacle term (loss.obstacle_weight {})",
                cfg.loss.obstacle_weight
            ),
            value: training_step(&scenes, cfg, reps, &dev).model_ms,
            unit: "ms".into(),
        });
    }
    out
}

/// What [`training_step`] measures.
struct TrainingStep {
    /// Median ms of the loss, its backward and the Adam step.
    model_ms: f64,
    /// Samples per second, including their feature extraction and collation.
    samples_per_second: f64,
}

/// Batch of the timed training steps.
const TRAINING_BATCH: usize = 64;

/// Training steps at [`TRAINING_BATCH`] on `scenes`, from a fresh model of `cfg`, with `cfg`'s
/// loss.
fn training_step(
    scenes: &[motionkit_data::Scene],
    cfg: &TraceConfig,
    reps: usize,
    dev: &Device,
) -> TrainingStep {
    let refs = training_refs(scenes, &cfg.features, 1);
    let sched = Schedule::cosine_default(cfg.diffusion.steps);
    let init = motionkit_core::backend::with_seed(dev, 0, || TraceModel::new(cfg, dev));
    let mut st = Stepper::new(init, AdamConfig::new().init(), 2e-4, Some(10.0));
    let batch = TRAINING_BATCH;
    let n = (reps * 5).max(5);
    let (mut total, mut model) = (Vec::new(), Vec::new());
    for k in 0..n + 2 {
        let mut r = Rng::derive(0, k as u64);
        let s0 = Instant::now();
        let smp: Vec<_> =
            (0..batch).map(|_| extract(scenes, *r.pick(&refs), &cfg.features)).collect();
        let (c, tg) = collate(&smp, &cfg.features, dev, Some((&mut r, &cfg.dropout)));
        let s1 = Instant::now();
        let l = loss(st.model(), &c, &tg.expect("training targets"), cfg, &sched, &mut r);
        st.step(l);
        if k >= 2 {
            total.push(s0.elapsed().as_secs_f64());
            model.push(s1.elapsed().as_secs_f64() * 1e3);
        }
    }
    TrainingStep { model_ms: median(model), samples_per_second: batch as f64 / median(total) }
}
