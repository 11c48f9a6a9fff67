//! What users rely on beyond sampling: Table 5.1 evaluation, the VAE baseline (training through
//! the shared runner, loading, latent optimization) and the closed-loop rollout.

use std::path::Path;

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::{cpu, with_seed};
use motionkit_core::progress::Silent;
use motionkit_data::orca::{OrcaConfig, generate, generate_scene};
use motionkit_data::{Scene, scene::Track};
use motionkit_trace::TraceConfig;
use motionkit_trace::config::Preset;
use motionkit_trace::eval::{EvalOpts, GUIDES, Models, table51};
use motionkit_trace::guidance::{GuideKind, GuideTerm};
use motionkit_trace::model::TraceModel;
use motionkit_trace::sample::{
    ClosedLoop, GuideMode, PlanRequest, SampleOpts, Selection, closed_loop, plannable,
};
use motionkit_trace::train::{Start, TraceTrainOptions, train};
use motionkit_trace::vae::{LatentOpts, VaeConfig, VaeModel, plan_scene};

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk-trace-base-{name}"))
}

/// A tiny TRACE model, untrained: the pipelines run the same whatever the weights.
fn tiny_trace() -> (TraceModel, TraceConfig) {
    let cfg = TraceConfig::tiny();
    let dev = cpu().autodiff();
    (with_seed(&dev, 3, || TraceModel::new(&cfg, &dev)), cfg)
}

#[test]
fn vae_trains_through_the_runner_and_latent_optimization_serves_the_guide() {
    let data = tmp("vae-data");
    generate(&OrcaConfig::maps(), 10, 5, motionkit_base::Shard::WHOLE, &data, &mut Silent).unwrap();
    let mut opts = TraceTrainOptions::for_preset(Preset::Tiny);
    opts.run.steps = 30;
    opts.run.batch = 16;
    opts.run.val_every = 15;
    opts.run.ckpt_every = 15;
    let out = tmp("vae");
    let dev = cpu();
    let vae_cfg = VaeConfig::from_trace(&TraceConfig::tiny());
    let report = train::<VaeModel>(
        &[data.to_path_buf()],
        vae_cfg,
        opts,
        &out,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    assert_eq!(report.state.step, 30);
    assert!(report.state.history.iter().all(|r| r.get("val_loss").is_some_and(f64::is_finite)));
    let (_, trained) = motionkit_trace::vae::load(&out, &dev).unwrap();
    assert_ne!(
        trained.features.normalization,
        Default::default(),
        "the normalization is measured on the data"
    );
    // a few steps leave the latent unused: latent optimization is checked on the shipped model.
    // Waypoint goals 3.6 m from each agent: optimizing the latents under the guide brings the
    // samples closer than the prior samples.
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/trace-vae-small");
    let (model, cfg) = motionkit_trace::vae::load(&shipped, &dev).unwrap();
    let scene = generate_scene(&OrcaConfig::maps(), 4, 0);
    let t = cfg.features.history - 1;
    let agents: Vec<usize> = plannable(&scene, t).into_iter().take(3).collect();
    let goals: Vec<_> = agents
        .iter()
        .map(|&a| scene.agents[a].at(t).map(|p| [p[0] + 3.0, p[1] - 2.0]).unwrap())
        .collect();
    let request =
        PlanRequest { scene: &scene, frame: t, agents: &agents, goals: Some(goals.clone()) };
    let guide = vec![GuideTerm { kind: GuideKind::Waypoint, weight: 1.0 }];
    let opts = |iters| LatentOpts {
        samples: 4,
        iters,
        lr: 0.05,
        prior_weight: 0.01,
        guide: guide.clone(),
        selection: Selection::PerAgent,
        seed: 2,
    };
    let mean_loss = |p: &motionkit_trace::sample::Plans| {
        p.loss.iter().flatten().sum::<f64>() / (p.agents.len() * p.samples) as f64
    };
    let prior = plan_scene(&model, &cfg, &request, &opts(0), &dev);
    let optimized = plan_scene(&model, &cfg, &request, &opts(40), &dev);
    assert_eq!(prior.world.len(), agents.len());
    assert!(
        mean_loss(&optimized) < 0.9 * mean_loss(&prior),
        "waypoint loss {} -> {}",
        mean_loss(&prior),
        mean_loss(&optimized)
    );
    // the same seed gives the same plans
    assert_eq!(
        plan_scene(&model, &cfg, &request, &opts(5), &dev).world,
        plan_scene(&model, &cfg, &request, &opts(5), &dev).world
    );
}

#[test]
fn closed_loop_executes_the_chosen_plans_from_where_each_agent_is() {
    let (model, cfg) = tiny_trace();
    let dev = cpu();
    let scene = generate_scene(&OrcaConfig::maps(), 11, 0);
    let t0 = cfg.features.history - 1;
    let agents = plannable(&scene, t0);
    assert!(!agents.is_empty());
    let request = PlanRequest { scene: &scene, frame: t0, agents: &agents, goals: None };
    let opts = SampleOpts::new(3, 4, vec![], 1);
    let (executed, history) =
        closed_loop(&model, &cfg, &request, ClosedLoop { duration: 12, replan: 5 }, &opts, &dev);
    // re-planned at t0, t0 + 5 and t0 + 10 (the last plan runs 2 steps)
    assert_eq!(history.iter().map(|h| h.0).collect::<Vec<_>>(), vec![t0, t0 + 5, t0 + 10]);
    assert_eq!(executed.frames, t0 + 1 + 12);
    for (i, &ag) in agents.iter().enumerate() {
        let track = &executed.agents[ag];
        // the past is kept up to t0, then 12 executed steps
        assert_eq!(track.end_frame(), t0 + 13);
        assert_eq!(track.at(t0), scene.agents[ag].at(t0));
        let plans = &history[0].1;
        let chosen = plans.chosen[i];
        for k in 0..5 {
            assert_eq!(
                track.at(t0 + 1 + k),
                Some(plans.world[i][chosen][k]),
                "agent {ag} step {k}"
            );
        }
        // the second plan starts where the first left the agent, at its speed: its first step is
        // no longer than the last executed one plus what the acceleration limit allows
        let second = &history[1].1;
        let j = second.agents.iter().position(|&a| a == ag).unwrap();
        let first_new = second.world[j][second.chosen[j]][0];
        let (before, from) = (track.at(t0 + 4).unwrap(), track.at(t0 + 5).unwrap());
        let dt = cfg.features.dt;
        let last_step = (from[0] - before[0]).hypot(from[1] - before[1]);
        let step = (first_new[0] - from[0]).hypot(first_new[1] - from[1]);
        assert!(
            step <= last_step + cfg.features.limits.acc_max * dt * dt + 0.05,
            "agent {ag}: step {step} m after {last_step} m"
        );
    }
}

#[test]
fn table51_has_every_row_and_the_ground_truth_matches_itself() {
    let (model, cfg) = tiny_trace();
    let dev = cpu().autodiff();
    let vae_cfg = VaeConfig::from_trace(&cfg);
    let vae = with_seed(&dev, 4, || VaeModel::new(&vae_cfg, &dev));
    let data = tmp("t51-data");
    generate(&OrcaConfig::maps(), 20, 8, motionkit_base::Shard::WHOLE, &data, &mut Silent).unwrap();
    let scenes = motionkit_data::Dataset::load_split(&data, "test", Some(2)).unwrap();
    let opts = EvalOpts {
        scenes: 2,
        samples: 3,
        steps: 3,
        weights: [1.0, 1.0, 1.0],
        vae_iters: 2,
        seed: 0,
        goal_step: 40,
        guides: GUIDES.iter().map(|g| g.to_string()).collect(),
        examples: 1,
        clean_only: false,
        mode: GuideMode::Clean,
        sampler: None,
        shard: motionkit_base::Shard::WHOLE,
        selection: Selection::PerAgent,
        w: 0.0,
    };
    let models = Models { trace: &model, trace_config: &cfg, vae: Some((&vae, &vae_cfg)) };
    let (rows, examples) = table51(&models, &scenes, &opts, &cpu(), &mut Silent);
    let has = |g: &str, m: &str| rows.iter().any(|r| r.guide == g && r.method == m);
    assert!(has("none", "ground_truth") && has("none", "trace") && has("none", "vae"));
    for g in &GUIDES[1..] {
        for m in ["vae", "trace_filter", "trace_noisy", "trace"] {
            assert!(has(g, m), "row {g}/{m} missing");
        }
    }
    assert_eq!(rows.len(), 3 + 4 * 4);
    let gt = &rows[0];
    assert_eq!((gt.guide.as_str(), gt.method.as_str()), ("none", "ground_truth"));
    assert_eq!((gt.emd_vel, gt.emd_lon_acc, gt.emd_lat_acc), (Some(0.0), Some(0.0), Some(0.0)));
    for r in &rows {
        for v in [r.obstacle_collision, r.agent_collision].into_iter().flatten() {
            assert!((0.0..=1.0).contains(&v), "{r:?}");
        }
        assert_eq!(r.guidance_error.is_some(), r.guide != "none", "{r:?}");
        assert!(r.emd_vel.is_some_and(|v| v >= 0.0 && v.is_finite()), "{r:?}");
    }
    // examples of the first scene: unguided plus one per guided setting
    assert_eq!(examples.len(), 1 + 4);
    // TRACE's own rows only (what the few-step comparison reports): ground truth and trace
    let trace_only = Models { vae: None, ..models };
    let (clean, _) = table51(
        &trace_only,
        &scenes,
        &EvalOpts { clean_only: true, ..opts.clone() },
        &cpu(),
        &mut Silent,
    );
    assert_eq!(clean.len(), 1 + GUIDES.len(), "{clean:?}");
    assert!(clean.iter().skip(1).all(|r| r.method == "trace"), "{clean:?}");
    let out = tmp("t51-out");
    let md =
        motionkit_trace::eval::write_outputs(&out, "# test", &rows, &examples, &scenes).unwrap();
    assert_eq!(md.lines().filter(|l| l.starts_with("| ")).count(), 1 + rows.len());
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("table51.json")).unwrap()).unwrap();
    assert_eq!(json.as_array().unwrap().len(), rows.len());
    assert!(
        std::fs::read_to_string(out.join("index.html"))
            .unwrap()
            .contains("img/scene0_none_trace.png")
    );
    assert!(out.join("img").join("scene0_none_trace.png").is_file());
}

/// A pedestrian walking along +x at `speed` from frame 0, stopping dead at frame `stop`.
fn stopping_walker(id: u32, y: f64, speed: f64, stop: usize, frames: usize) -> Track {
    let x = |i: usize| -5.0 + speed * 0.1 * i.min(stop) as f64;
    Track { id, radius: 0.3, first_frame: 0, xy: (0..frames).map(|i| [x(i), y]).collect() }
}

fn scene_of(name: &str, agents: Vec<Track>) -> Scene {
    Scene {
        name: name.into(),
        dt: 0.1,
        frames: agents.iter().map(Track::end_frame).max().unwrap(),
        agents,
        obstacles: vec![],
        map: None,
    }
}

#[test]
fn forecasting_scores_constant_velocity_exactly_and_every_method_on_the_same_windows() {
    use motionkit_trace::eval::forecast::{
        ForecastOpts, Forecaster, Method, Protocol, forecast, observed_scene,
    };
    let (model, cfg) = tiny_trace();
    let dev = cpu().autodiff();
    let vae_cfg = VaeConfig::from_trace(&cfg);
    let vae = with_seed(&dev, 4, || VaeModel::new(&vae_cfg, &dev));
    // the 8/12 window is 28 past + 48 future frames: one window at t = 28 in 80 frames;
    // walker 0 walks on, walker 1 stops at the current frame, walker 2 arrives too late
    let mut late = stopping_walker(2, 4.0, 1.0, 200, 80);
    late.first_frame = 10;
    late.xy.truncate(70);
    let scene = scene_of(
        "walkers",
        vec![stopping_walker(0, 0.0, 1.2, 200, 80), stopping_walker(1, 2.0, 1.0, 28, 80), late],
    );
    let methods = [
        Method { label: "cv".into(), forecaster: Forecaster::ConstantVelocity },
        Method { label: "vae".into(), forecaster: Forecaster::Vae(&vae, &vae_cfg) },
        Method { label: "trace".into(), forecaster: Forecaster::Trace(&model, &cfg) },
    ];
    let o = ForecastOpts {
        protocols: vec![Protocol::EthUcy],
        samples: 3,
        steps: Some(2),
        stride: None,
        max_windows: None,
        seed: 5,
        shard: motionkit_base::Shard::WHOLE,
    };
    let rows = forecast("walkers", std::slice::from_ref(&scene), &methods, &o, &cpu(), &mut Silent)
        .unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r.method.as_str()).collect();
    assert_eq!(names, ["recorded", "cv", "vae", "trace"]);
    for r in &rows {
        assert_eq!((r.windows, r.agents, r.protocol.as_str()), (1, 2, "8/12 @ 2.5 Hz"), "{r:?}");
        assert!(r.emd_vel.is_some_and(f64::is_finite), "{r:?}");
    }
    assert_eq!((rows[0].min_ade, rows[0].emd_vel), (None, Some(0.0)));
    // walker 0 is predicted exactly; walker 1 overshoots by 0.4 m per protocol step after
    // stopping: ADE = 0.4 * (1 + ... + 12) / 12 = 2.6 m, FDE = 4.8 m; averaged over both
    let cv = &rows[1];
    assert!((cv.min_ade.unwrap() - 1.3).abs() < 1e-9, "{cv:?}");
    assert!((cv.min_fde.unwrap() - 2.4).abs() < 1e-9, "{cv:?}");
    assert_eq!(cv.agent_collision, Some(0.0));
    assert_eq!(cv.obstacle_collision, None, "no map, no obstacle column");
    // a wall across walker 0's path: it and its constant-velocity future hit it
    let grid = motionkit_geometry::Grid::covering([-10.0, -6.0], [10.0, 6.0], 10.0);
    let wall =
        motionkit_geometry::Polygon::new(vec![[2.0, -0.5], [3.0, -0.5], [3.0, 0.5], [2.0, 0.5]]);
    let map = motionkit_data::MapLayer::from_obstacles(grid, &[wall]);
    let walled = [Scene { map: Some(map), ..scene.clone() }];
    let walled_rows = forecast("walled", &walled, &methods[..2], &o, &cpu(), &mut Silent).unwrap();
    let hits: Vec<Option<f64>> = walled_rows.iter().map(|r| r.obstacle_collision).collect();
    assert_eq!(hits[..2], [Some(0.5), Some(0.5)], "{walled_rows:?}");
    let e = forecast("walled", &walled, &methods[..1], &o, &cpu(), &mut Silent).unwrap_err();
    assert!(e.to_string().contains("no TRACE or VAE model"), "{e}");
    // the models forecast something, from the same seeded windows every time
    assert!(rows[3].min_ade.unwrap() > 0.0);
    let again =
        forecast("walkers", std::slice::from_ref(&scene), &methods, &o, &cpu(), &mut Silent)
            .unwrap();
    assert_eq!(rows, again);

    // the models see only the observed points, every 4 frames, interpolated between them
    let mut zigzag = stopping_walker(0, 0.0, 1.0, 200, 80);
    for (i, p) in zigzag.xy.iter_mut().enumerate() {
        p[1] = if i % 4 == 0 { 0.0 } else { 1.0 };
    }
    let window = Protocol::EthUcy.window(&cfg.features).unwrap();
    let seen = observed_scene(&scene_of("zigzag", vec![zigzag.clone()]), 40, window);
    let track = &seen.agents[0];
    assert_eq!((track.first_frame, track.end_frame(), seen.frames), (12, 41, 41));
    for f in 12..=40 {
        let p = track.at(f).unwrap();
        assert!(p[1].abs() < 1e-12 && (p[0] - zigzag.xy[f][0]).abs() < 1e-12, "frame {f}: {p:?}");
    }
    // the thesis window sees every frame of the history, and nothing after the current one
    let window = Protocol::Thesis.window(&cfg.features).unwrap();
    let seen = observed_scene(&scene_of("zigzag", vec![zigzag.clone()]), 40, window);
    assert_eq!((seen.agents[0].first_frame, seen.agents[0].end_frame()), (10, 41));
    assert_eq!(seen.agents[0].at(39), Some(zigzag.xy[39]));

    // scenes at another rate are refused, naming the scene
    let slow = Scene { dt: 0.4, ..scene_of("slow", vec![stopping_walker(0, 0.0, 1.0, 99, 80)]) };
    let e = forecast("x", &[slow], &methods, &o, &cpu(), &mut Silent).unwrap_err().to_string();
    assert!(e.contains("slow") && e.contains("0.4"), "{e}");
}
