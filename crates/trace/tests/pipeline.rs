//! End-to-end tests of TRACE on a tiny config: features, guidance losses, filtering, sampling
//! determinism, guidance effect, training resume and error paths.

use std::path::Path;

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::{cpu, tensor, to_vec};
use motionkit_core::progress::Silent;
use motionkit_data::orca::{OrcaConfig, generate, generate_scene};
use motionkit_data::{MapLayer, Scene, Track};
use motionkit_geometry::{Grid, Polygon};
use motionkit_trace::TraceConfig;
use motionkit_trace::config::Preset;
use motionkit_trace::features::{SampleRef, extract, training_refs};
use motionkit_trace::guidance::{GuideKind, GuideTerm, SceneGuide, parse_spec};
use motionkit_trace::model::TraceModel;
use motionkit_trace::sample::{
    ADAM_GUIDANCE, GuideMode, PlanRequest, SampleOpts, choose, choose_coupled, sample_scene,
    sdf_tensor,
};
use motionkit_trace::train::{Start, TraceTrainOptions, train};

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk-trace-{name}"))
}

fn walker(id: u32, y: f64, vx: f64, frames: usize) -> Track {
    Track {
        id,
        radius: 0.4,
        first_frame: 0,
        xy: (0..frames).map(|i| [-5.0 + vx * 0.1 * i as f64, y]).collect(),
    }
}

#[test]
fn features_are_in_the_ego_frame_with_oriented_map_crop() {
    let cfg = TraceConfig::tiny().features;
    // ego walks +x along y = 0; an obstacle lies to its left (+y), a neighbour behind it
    let obst = vec![Polygon::new(vec![[-10.0, 2.0], [10.0, 2.0], [10.0, 6.0], [-10.0, 6.0]])];
    let grid = Grid::covering([-20.0, -20.0], [20.0, 20.0], 4.0);
    let scene = Scene {
        name: "s".into(),
        dt: 0.1,
        frames: 90,
        agents: vec![walker(0, 0.0, 1.0, 90), walker(1, -1.0, 1.0, 90)],
        map: Some(MapLayer::from_obstacles(grid, &obst)),
        obstacles: obst,
    };
    let s = extract(std::slice::from_ref(&scene), SampleRef { scene: 0, agent: 0, t: 30 }, &cfg);
    assert!((s.speed - 1.0).abs() < 1e-9 && s.pose.theta.abs() < 1e-9);
    // last history row is the ego at the origin heading +x
    let h = &s.ego_hist[(cfg.history - 1) * 8..cfg.history * 8];
    assert!(h[0].abs() < 1e-6 && h[1].abs() < 1e-6 && (h[2] - 1.0).abs() < 1e-6 && h[7] == 1.0);
    // the neighbour is at local y = -1 (to the right), present
    assert_eq!(s.neigh_mask[0], 1.0);
    let nh = &s.neigh_hist[(cfg.history - 1) * 8..cfg.history * 8];
    assert!((nh[1] + 1.0).abs() < 1e-6, "neighbour local y {}", nh[1]);
    // map: obstacle occupies local y in [2, 6]: rows near the top of the crop (row 0 = +y)
    let p = cfg.crop_px;
    let map = s.map.as_ref().unwrap();
    let row_of = |y: f64| ((p as f64 / 2.0) - y / cfg.crop_res - 0.5).round() as usize;
    assert_eq!(map[row_of(4.0) * p + p / 2], 1.0);
    assert_eq!(map[row_of(-4.0) * p + p / 2], 0.0);
    assert_eq!(map[row_of(0.0) * p + p / 2], 0.0);
    // future: moves +x 0.1 m per step
    let fs = s.fut_states.as_ref().unwrap();
    assert!((fs[0] - 0.1).abs() < 1e-5 && (fs[4 * 9] - 1.0).abs() < 1e-5);
    assert_eq!(training_refs(std::slice::from_ref(&scene), &cfg, 1).len(), 2 * (90 - 31 - 52 + 1));
}

fn guide_for(a: usize, s: usize) -> SceneGuide {
    SceneGuide {
        agents: a,
        samples: s,
        radius: vec![0.4; a],
        goals: None,
        sdf: None,
        social: None,
        device: cpu(),
    }
}

#[test]
fn guidance_losses_respond_to_what_they_measure() {
    let dev = cpu();
    let t = 5;
    // two agents, one sample each, along y = 0 and y = d
    let traj = |d: f32| {
        let mut v = Vec::new();
        for a in 0..2 {
            for k in 0..t {
                v.extend_from_slice(&[k as f32, if a == 1 { d } else { 0.0 }]);
            }
        }
        tensor(v, [2, 1, t, 2], &dev)
    };
    let speed = tensor(vec![1.0; 2 * t], [2, 1, t], &dev);
    let g = guide_for(2, 1);
    let close = to_vec(g.term(&GuideKind::Agent, &traj(0.3), &speed));
    let far = to_vec(g.term(&GuideKind::Agent, &traj(3.0), &speed));
    assert!(close[0] > 1.0 && close[1] > 1.0, "overlapping agents are penalized: {close:?}");
    assert_eq!(far, vec![0.0, 0.0]);
    // waypoint: the goal on the path costs ~0, a goal 2 m off costs ~4
    let mut gw = guide_for(2, 1);
    gw.goals = Some(vec![[2.0, 0.0], [2.0, 5.0]]);
    let w = to_vec(gw.term(&GuideKind::Waypoint, &traj(3.0), &speed));
    let d: Vec<f64> = (0..t).map(|k| ((k as f64 - 2.0).powi(2) + 4.0).sqrt()).collect();
    let e: Vec<f64> =
        d.iter().map(|x| (-x / motionkit_trace::guidance::WAYPOINT_TEMPERATURE).exp()).collect();
    let want = d.iter().zip(&e).map(|(x, w)| w * x * x).sum::<f64>() / e.iter().sum::<f64>();
    assert!(w[0] < 0.05 && (w[1] as f64 - want).abs() < 1e-3, "{w:?} vs {want}");
    // obstacle: a wall at y >= 2.5 hits the second agent (y = 3) only
    let grid = Grid::covering([-10.0, -10.0], [10.0, 10.0], 5.0);
    let map = MapLayer::from_obstacles(
        grid,
        &[Polygon::new(vec![[-10.0, 2.5], [10.0, 2.5], [10.0, 10.0], [-10.0, 10.0]])],
    );
    let mut go = guide_for(2, 1);
    go.sdf = Some((sdf_tensor(&map, &dev), grid));
    let o = to_vec(go.term(&GuideKind::Obstacle, &traj(3.0), &speed));
    assert!(o[0] == 0.0 && o[1] > 0.5 * t as f32, "{o:?}");
    // speed
    let s = to_vec(g.term(&GuideKind::Speed { target: 1.5 }, &traj(3.0), &speed));
    assert!((s[0] - 0.25).abs() < 1e-6);
    // social: agent 1 follows agent 0 at 1.5 m
    let mut gs = guide_for(2, 1);
    gs.social = Some(vec![Some((1, true)), Some((0, false))]);
    let soc = to_vec(gs.term(&GuideKind::Social, &traj(1.5), &speed));
    assert!(soc[0] == 0.0 && soc[1] < 1e-4, "{soc:?}");
    let soc = to_vec(gs.term(&GuideKind::Social, &traj(3.5), &speed));
    assert!((soc[1] - 4.0).abs() < 1e-3, "{soc:?}");
}

#[test]
fn guidance_gradients_point_downhill() {
    // one gradient step on positions lowers each loss
    let dev = cpu().autodiff();
    let t = 4;
    let mut gw = SceneGuide {
        agents: 2,
        samples: 1,
        radius: vec![0.4; 2],
        goals: Some(vec![[1.0, 1.0], [0.0, -2.0]]),
        sdf: None,
        social: None,
        device: dev.clone(),
    };
    let grid = Grid::covering([-10.0, -10.0], [10.0, 10.0], 5.0);
    let map = MapLayer::from_obstacles(
        grid,
        &[Polygon::new(vec![[-10.0, 0.3], [10.0, 0.3], [10.0, 10.0], [-10.0, 10.0]])],
    );
    gw.sdf = Some((sdf_tensor(&map, &dev), grid));
    gw.social = Some(vec![Some((1, false)), Some((0, true))]);
    let pos0: Vec<f32> = (0..2 * t).flat_map(|i| [0.1 * i as f32, 0.05 * (i % t) as f32]).collect();
    let speed0 = vec![1.0f32; 2 * t];
    for kind in [
        GuideKind::Waypoint,
        GuideKind::Agent,
        GuideKind::Obstacle,
        GuideKind::Social,
        GuideKind::Speed { target: 1.4 },
    ] {
        let terms = [GuideTerm { kind: kind.clone(), weight: 1.0 }];
        let p = tensor(pos0.clone(), [2, 1, t, 2], &dev).require_grad();
        let v = tensor(speed0.clone(), [2, 1, t], &dev).require_grad();
        let (_, obj) = gw.total(&terms, &p, &v);
        let before = motionkit_core::backend::scalar(obj.clone());
        let grads = obj.backward();
        let gp = p.grad(&grads).unwrap_or_else(|| p.zeros_like());
        let gv = v.grad(&grads).unwrap_or_else(|| v.zeros_like());
        let p2 = tensor(pos0.clone(), [2, 1, t, 2], &dev) - gp * 0.01;
        let v2 = tensor(speed0.clone(), [2, 1, t], &dev) - gv * 0.01;
        let after = motionkit_core::backend::scalar(gw.total(&terms, &p2, &v2).1);
        assert!(before > 0.0 && after < before, "{kind:?}: {before} -> {after}");
    }
}

#[test]
fn spec_parsing_and_filtering() {
    let v = parse_spec("waypoint:0.5, agent,speed=1.2:3").unwrap();
    assert_eq!(v.len(), 3);
    assert_eq!(v[0], GuideTerm { kind: GuideKind::Waypoint, weight: 0.5 });
    assert_eq!(v[2], GuideTerm { kind: GuideKind::Speed { target: 1.2 }, weight: 3.0 });
    assert!(parse_spec("none").unwrap().is_empty());
    let e = parse_spec("wayp").unwrap_err().to_string();
    assert!(e.contains("unknown guidance 'wayp'"), "{e}");
    assert!(parse_spec("agent:x").unwrap_err().to_string().contains("not a number"));
    let loss = vec![vec![3.0, 1.0, 2.0], vec![0.0, 5.0, 0.5]];
    assert_eq!(choose(&loss, false), vec![1, 0]);
    // scene level: sums per sample index [3, 6, 2.5]
    assert_eq!(choose(&loss, true), vec![2, 2]);
}

#[test]
fn per_agent_selection_beats_one_shared_index_under_coupling() {
    // agent 0 is best at sample 0, agent 1 at sample 2, but those two collide (10 each way);
    // any shared index costs at least 5, the per-agent optimum (0, 1) costs 1
    let unary = vec![vec![0.0, 5.0, 5.0], vec![6.0, 1.0, 0.0]];
    let pair = |i: usize, si: usize, _j: usize, sj: usize| {
        let (a, b) = if i == 0 { (si, sj) } else { (sj, si) };
        if (a, b) == (0, 2) { 10.0 } else { 0.0 }
    };
    assert_eq!(choose_coupled(&unary, pair), vec![0, 1]);
    // on random problems the local search never ends above the best shared index
    let mut rng = motionkit_base::Rng::new(11);
    for _ in 0..40 {
        let (a, s) = (rng.int(2, 6) as usize, rng.int(2, 8) as usize);
        let unary: Vec<Vec<f64>> =
            (0..a).map(|_| (0..s).map(|_| rng.uniform(0.0, 3.0)).collect()).collect();
        let table: Vec<f64> = (0..a * s * a * s).map(|_| rng.uniform(0.0, 1.0).powi(4)).collect();
        let pair =
            |i: usize, si: usize, j: usize, sj: usize| table[((i * s + si) * a + j) * s + sj];
        let objective = |c: &[usize]| {
            let u: f64 = (0..a).map(|i| unary[i][c[i]]).sum();
            let p: f64 = (0..a)
                .flat_map(|i| (0..a).filter(move |&j| j != i).map(move |j| (i, j)))
                .map(|(i, j)| pair(i, c[i], j, c[j]))
                .sum();
            u + p
        };
        let shared = (0..s).map(|k| objective(&vec![k; a])).fold(f64::INFINITY, f64::min);
        let c = choose_coupled(&unary, pair);
        assert!(objective(&c) <= shared + 1e-12, "{} > {shared}", objective(&c));
    }
    // the host coupling loss is the agent term between the chosen samples: at one shared index
    // it sums to the tensor term
    let dev = cpu();
    let (a, s, t) = (3, 2, 4);
    let world: Vec<Vec<Vec<[f64; 2]>>> = (0..a)
        .map(|i| {
            (0..s)
                .map(|k| {
                    (0..t).map(|x| [x as f64 * 0.3, (i as f64) * 0.5 + k as f64 * 0.2]).collect()
                })
                .collect()
        })
        .collect();
    let flat: Vec<f32> =
        world.iter().flatten().flatten().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
    let pos = tensor(flat, [a, s, t, 2], &dev);
    let speed = tensor(vec![1.0; a * s * t], [a, s, t], &dev);
    let mut g = guide_for(a, s);
    g.social = Some(vec![None, Some((0, false)), Some((1, true))]);
    for kind in [GuideKind::Agent, GuideKind::Social] {
        let terms = [GuideTerm { kind: kind.clone(), weight: 2.0 }];
        let want = to_vec(g.term(&kind, &pos, &speed));
        for i in 0..a {
            for k in 0..s {
                let got: f64 = (0..a).map(|j| g.coupling(&terms, &world, (i, k), (j, k))).sum();
                let w = 2.0 * want[i * s + k] as f64;
                assert!((got - w).abs() < 1e-4 * (1.0 + w.abs()), "{kind:?} {i} {k}: {got} vs {w}");
            }
        }
    }
}

fn tiny_data(n: usize) -> ScratchPath {
    let d = tmp(&format!("data{n}"));
    generate(&OrcaConfig::maps(), n, 5, motionkit_base::Shard::WHOLE, &d, &mut Silent).unwrap();
    d
}

#[test]
fn an_obstacle_weight_reaches_the_config_and_the_validation_columns_and_survives_resume() {
    let data = tiny_data(14);
    let mut opts = TraceTrainOptions::for_preset(Preset::Tiny);
    opts.run.batch = 8;
    (opts.run.ckpt_every, opts.run.val_every, opts.run.steps) = (2, 2, 2);
    opts.obstacle_weight = Some(3.0);
    let dev = cpu();
    let out = tmp("obstacle-run");
    let run = |opts: &TraceTrainOptions, start| {
        let cfg = TraceConfig::tiny();
        train::<TraceModel>(
            &[data.to_path_buf()],
            cfg,
            opts.clone(),
            &out,
            start,
            &dev,
            &mut Silent,
        )
    };
    run(&opts, Start::New).unwrap();
    let config = motionkit_core::checkpoint::load_config::<TraceConfig>(&out).unwrap();
    assert_eq!(config.loss.obstacle_weight, 3.0);
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert_eq!(header, "step,train_loss,val_loss,val_denoising,val_obstacle");
    // the parts add up to the loss with the weight
    let row: Vec<f64> =
        csv.lines().nth(1).unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    assert!((row[2] - (row[3] + 3.0 * row[4])).abs() < 1e-5, "{row:?}");
    // a resumed run keeps the saved weight
    opts.run.steps = 4;
    run(&opts, Start::Resume).unwrap();
    let config = motionkit_core::checkpoint::load_config::<TraceConfig>(&out).unwrap();
    assert_eq!(config.loss.obstacle_weight, 3.0);
    // the VAE baseline has no such term
    let vae = motionkit_trace::vae::VaeConfig::from_trace(&TraceConfig::tiny());
    let e = train::<motionkit_trace::vae::VaeModel>(
        &[data.to_path_buf()],
        vae,
        opts.clone(),
        &tmp("obstacle-vae"),
        Start::New,
        &dev,
        &mut Silent,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("--obstacle-weight"), "{e}");
}

#[test]
fn training_resumes_exactly_and_refuses_to_overwrite() {
    let data = tiny_data(10);
    let mut opts = TraceTrainOptions::for_preset(Preset::Tiny);
    opts.run.batch = 8;
    opts.run.ckpt_every = 3;
    opts.run.val_every = 3;
    let ema = opts.run.ema.as_mut().unwrap();
    ema.start = 2;
    ema.every = 1;
    opts.run.steps = 6;
    let dev = cpu();
    let a = tmp("run-a");
    let ra = train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        opts.clone(),
        &a,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    assert_eq!(ra.state.step, 6);
    let b = tmp("run-b");
    let mut o3 = opts.clone();
    o3.run.steps = 3;
    train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        o3,
        &b,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    let e = train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        opts.clone(),
        &b,
        Start::New,
        &dev,
        &mut Silent,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("already holds a training checkpoint"), "{e}");
    let rb = train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        opts.clone(),
        &b,
        Start::Resume,
        &dev,
        &mut Silent,
    )
    .unwrap();
    assert_eq!(rb.state.step, 6);
    let wa = motionkit_core::checkpoint::read_weights(&a.join("model.safetensors")).unwrap();
    let wb = motionkit_core::checkpoint::read_weights(&b.join("model.safetensors")).unwrap();
    for (k, (_, va)) in &wa.tensors {
        let vb = &wb.tensors[k].1;
        let d = va.iter().zip(vb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(d < 1e-5, "{k}: resumed run differs by {d}");
    }
    // the loss curve continues: same history as the uninterrupted run
    assert_eq!(ra.state.history.len(), rb.state.history.len());
    for (x, y) in ra.state.history.iter().zip(&rb.state.history) {
        assert_eq!(x.step, y.step);
        assert!((x.train_loss - y.train_loss).abs() < 1e-4, "{x:?} vs {y:?}");
    }
    let e = train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        opts.clone(),
        &tmp("nothing"),
        Start::Resume,
        &dev,
        &mut Silent,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("no checkpoint to resume"), "{e}");

    // fine-tuning starts from the checkpoint: its config (normalization included) and, with
    // a zero learning rate, exactly its weights; a new run from the preset does not
    let mut ft = TraceTrainOptions::for_preset(Preset::Tiny).fine_tune(&a);
    assert_eq!((ft.run.steps, ft.run.ema.as_ref().unwrap().start), (2000, 0));
    ft.run.steps = 2;
    ft.run.batch = 8;
    ft.run.lr = 0.0;
    ft.run.seed = 99;
    let f = tmp("fine-tuned");
    let mut preset = TraceConfig::tiny();
    preset.denoiser.unet_widths = vec![8, 8];
    let data2 = tiny_data(12);
    train::<TraceModel>(
        &[data2.to_path_buf()],
        preset,
        ft,
        &f,
        Start::FineTune(&a),
        &dev,
        &mut Silent,
    )
    .unwrap();
    let config = |d: &Path| std::fs::read_to_string(d.join("config.toml")).unwrap();
    assert_eq!(config(&f), config(&a), "the fine-tuned run keeps the checkpoint's config");
    let state = std::fs::read_to_string(f.join("train").join("state.json")).unwrap();
    assert!(state.contains("init_from"), "{state}");
    let wf = motionkit_core::checkpoint::read_weights(&f.join("model.safetensors")).unwrap();
    let fresh = tmp("fresh");
    let mut o2 = opts.clone();
    o2.run.steps = 2;
    o2.run.seed = 99;
    train::<TraceModel>(
        &[data2.to_path_buf()],
        TraceConfig::tiny(),
        o2,
        &fresh,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    let wn = motionkit_core::checkpoint::read_weights(&fresh.join("model.safetensors")).unwrap();
    let max_diff = |w: &motionkit_core::checkpoint::Weights| {
        (wa.tensors.iter())
            .map(|(k, (_, va))| {
                let v = &w.tensors[k].1;
                va.iter().zip(v).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
            })
            .fold(0f32, f32::max)
    };
    assert!(max_diff(&wf) < 1e-6, "fine-tuning at lr 0 moved the weights by {}", max_diff(&wf));
    assert!(max_diff(&wn) > 1e-2, "a fresh model should differ from the trained one");
}

#[test]
fn sampling_is_seeded_and_guidance_reaches_goals() {
    // a briefly trained tiny model: guidance acts through the network, so it needs one that
    // maps noisy inputs to plausible walking
    let data = tiny_data(12);
    let mut topts = TraceTrainOptions::for_preset(Preset::Tiny);
    topts.run.batch = 32;
    topts.run.steps = 150;
    topts.run.lr = 2e-3;
    topts.run.ema.as_mut().unwrap().start = 10_000;
    topts.run.val_every = 150;
    topts.run.ckpt_every = 150;
    let dev = cpu();
    let ck = tmp("sampling-model");
    train::<TraceModel>(
        &[data.to_path_buf()],
        TraceConfig::tiny(),
        topts,
        &ck,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    let (model, cfg) = motionkit_trace::load_model(&ck, &dev).unwrap();
    let scene = generate_scene(&OrcaConfig::maps(), 9, 0);
    let agents: Vec<usize> = (0..scene.agents.len().min(3)).collect();
    let t = cfg.features.history - 1;
    let goals: Vec<_> = agents
        .iter()
        .map(|&a| {
            let p = scene.agents[a].at(t).unwrap();
            [p[0] + 3.0, p[1] + 3.0]
        })
        .collect();
    let mut o = SampleOpts::new(4, 8, vec![], 3);
    o.mode = GuideMode::Off;
    let request =
        PlanRequest { scene: &scene, frame: t, agents: &agents, goals: Some(goals.clone()) };
    let p1 = sample_scene(&model, &cfg, &request, &o, &dev);
    let p2 = sample_scene(&model, &cfg, &request, &o, &dev);
    assert_eq!(p1.world, p2.world, "same seed, same samples");
    let p3 = sample_scene(&model, &cfg, &request, &SampleOpts { seed: 4, ..o.clone() }, &dev);
    assert_ne!(p1.world, p3.world);
    assert_eq!(
        (p1.world.len(), p1.world[0].len(), p1.world[0][0].len()),
        (agents.len(), 4, cfg.features.horizon)
    );
    // waypoint guidance (both formulations) brings samples closer to the goals than unguided
    // sampling
    let err = |p: &motionkit_trace::sample::Plans| -> f64 {
        let mut s = 0.0;
        for (a, g) in goals.iter().enumerate() {
            for smp in &p.world[a] {
                s += motionkit_eval::waypoint_error(smp, *g);
            }
        }
        s / (goals.len() * 4) as f64
    };
    let guided_terms = vec![GuideTerm { kind: GuideKind::Waypoint, weight: 0.05 }];
    let noisy = sample_scene(
        &model,
        &cfg,
        &request,
        &SampleOpts { guide: guided_terms.clone(), mode: GuideMode::Noisy, ..o.clone() },
        &dev,
    );
    let clean = sample_scene(
        &model,
        &cfg,
        &request,
        &SampleOpts { guide: guided_terms.clone(), mode: GuideMode::Clean, ..o.clone() },
        &dev,
    );
    let adam = sample_scene(
        &model,
        &cfg,
        &request,
        &SampleOpts { guide: guided_terms, mode: ADAM_GUIDANCE, ..o.clone() },
        &dev,
    );
    let (e0, en, ec, ea) = (err(&p1), err(&noisy), err(&clean), err(&adam));
    assert!(
        en < e0 && ec < e0 && ea < e0,
        "waypoint error unguided {e0:.3}, noisy {en:.3}, clean {ec:.3}, adam {ea:.3}"
    );
}

#[test]
fn distillation_writes_a_few_step_ddim_student_and_resumes() {
    use motionkit_trace::distill::{DistillOptions, distill};
    use motionkit_trace::sample::Sampler;
    let data = tmp("distill-data"); // its own directory: tests run in parallel
    generate(&OrcaConfig::maps(), 10, 5, motionkit_base::Shard::WHOLE, &data, &mut Silent).unwrap();
    let mut topts = TraceTrainOptions::for_preset(Preset::Tiny);
    topts.run.batch = 8;
    topts.run.steps = 4;
    topts.run.val_every = 4;
    topts.run.ckpt_every = 4;
    let dev = cpu();
    let teacher = tmp("distill-teacher");
    let data = vec![data.to_path_buf()];
    train::<TraceModel>(
        &data,
        TraceConfig::tiny(),
        topts.clone(),
        &teacher,
        Start::New,
        &dev,
        &mut Silent,
    )
    .unwrap();
    let options = |steps| DistillOptions {
        run: motionkit_core::train::runner::RunOptions {
            steps,
            ckpt_every: 2,
            val_every: 2,
            ..topts.run.clone()
        },
        teacher: teacher.to_path_buf(),
        teacher_steps: 5,
        student_steps: 3,
        limit_scenes: None,
    };
    let (a, b) = (tmp("distill-a"), tmp("distill-b"));
    let ra = distill(&data, options(4), &a, false, &dev, &mut Silent).unwrap();
    assert_eq!(ra.state.step, 4);
    assert!(ra.state.history.iter().all(|h| h.get("val_loss").is_some_and(f64::is_finite)));
    let (student, cfg) = motionkit_trace::load_model(&a, &dev).unwrap();
    assert_eq!((cfg.diffusion.sampler, cfg.diffusion.sample_steps), (Sampler::Ddim, Some(3)));
    assert_eq!(cfg.default_sample_steps(), 3);
    // 2 steps, then resumed to 4: the same student as 4 straight
    distill(&data, options(2), &b, false, &dev, &mut Silent).unwrap();
    let e = distill(&data, options(4), &b, false, &dev, &mut Silent).err().unwrap().to_string();
    assert!(e.contains("already holds a training checkpoint"), "{e}");
    distill(&data, options(4), &b, true, &dev, &mut Silent).unwrap();
    let wa = motionkit_core::checkpoint::read_weights(&a.join("model.safetensors")).unwrap();
    let wb = motionkit_core::checkpoint::read_weights(&b.join("model.safetensors")).unwrap();
    for (k, (_, va)) in &wa.tensors {
        let d = va.iter().zip(&wb.tensors[k].1).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(d < 1e-5, "{k}: resumed distillation differs by {d}");
    }
    // the student samples deterministically given the seed (DDIM adds no noise after x_K)
    let scene = generate_scene(&OrcaConfig::maps(), 9, 0);
    let agents: Vec<usize> = (0..scene.agents.len().min(2)).collect();
    let t = cfg.features.history - 1;
    let request = PlanRequest { scene: &scene, frame: t, agents: &agents, goals: None };
    let mut o = SampleOpts::new(3, cfg.default_sample_steps(), vec![], 5);
    o.mode = GuideMode::Off;
    let p1 = sample_scene(&student, &cfg, &request, &o, &dev);
    assert_eq!(p1.world, sample_scene(&student, &cfg, &request, &o, &dev).world);
    let ddpm = SampleOpts { sampler: Some(Sampler::Ddpm), ..o.clone() };
    assert_ne!(p1.world, sample_scene(&student, &cfg, &request, &ddpm, &dev).world);
    // steps that do not nest are refused with the fix
    let bad = DistillOptions { teacher_steps: 6, ..options(2) };
    let e = distill(&data, bad, &tmp("distill-bad"), false, &dev, &mut Silent)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--teacher-steps 5"), "{e}");
}
