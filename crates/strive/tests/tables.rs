//! The thesis tables users read: Table 4.1 and 4.2 from attack runs (on hand-built scenarios
//! whose numbers are known) and the Table 4.3 tuning of the rule planner.

use std::path::{Path, PathBuf};

use motionkit_core::progress::Silent;
use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use motionkit_strive::generate::{Method, Summary, SummaryRow};
use motionkit_strive::metrics::local_positions;
use motionkit_strive::planner::State;
use motionkit_strive::planner::mode::{ModeSwitch, logistic};
use motionkit_strive::report::{Run, table41, table42, trajectory_bank};
use motionkit_strive::scenario::{Scenario, Status};
use motionkit_strive::tune::{THESIS_43, TuneCase, table43};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample")
}

/// Straight motion along +x at `y`, starting at `x0` with speeds `v[k]` (dt 0.5 s).
fn straight(x0: f64, y: f64, v: &[f64]) -> Vec<State> {
    let mut x = x0;
    v.iter()
        .map(|&s| {
            x += s * 0.5;
            [x, y, 0.0, s]
        })
        .collect()
}

/// A two-vehicle scenario with the given futures; optimization fields left for the caller.
fn scenario(
    id: &str,
    status: Status,
    fut_init: Vec<Vec<State>>,
    fut_adv: Option<Vec<Vec<State>>>,
) -> Scenario {
    Scenario {
        id: id.into(),
        map: "none".into(),
        planner: "rule".into(),
        status,
        reason: None,
        dt: 0.5,
        n: 2,
        vehicle_ids: vec!["ego".into(), "other".into()],
        lw: vec![[4.5, 1.8]; 2],
        sem: vec!["car".into(); 2],
        past: vec![straight(-20.0, 0.0, &[10.0; 4]), straight(10.0, 0.0, &[0.0; 4])],
        fut_init,
        fut_adv,
        fut_internal_ego: None,
        fut_sol: None,
        attack_agt: None,
        attack_t: None,
        solution_found: None,
        z_adv: None,
        z_sol: None,
        z_prior: vec![vec![0.0; 2]; 2],
        nll_attacker: None,
        adv_iters: 0,
        seconds: 0.0,
        planner_offroad: None,
    }
}

fn run_of(planner: &str, method: Method, scenarios: Vec<Scenario>) -> Run {
    let rows: Vec<SummaryRow> = scenarios
        .iter()
        .map(|s| SummaryRow {
            id: s.id.clone(),
            status: s.status,
            reason: None,
            attack_agt: s.attack_agt,
            attack_t: s.attack_t,
            solution_found: s.solution_found,
            cluster: None,
            label: None,
            seconds: 0.0,
            planner_offroad: None,
        })
        .collect();
    let summary = Summary {
        planner: planner.into(),
        method,
        data: sample().display().to_string(),
        split: "test".into(),
        seed: 0,
        batch: 1,
        attack: None,
        seconds_total: 0.0,
        planned: rows.iter().map(|r| r.id.clone()).collect(),
        shard: None,
        complete: true,
        rows,
    };
    Run { dir: PathBuf::new(), summary, scenarios }
}

#[test]
fn table41_counts_collisions_solutions_and_errors_of_optimized_scenes() {
    // A: the ego (10 m/s) hits a car stopped 30 m ahead at future step 5; the internal ego
    // approximation runs 1 m to the side. B: the ego brakes by 1 m/s per step for six steps.
    // C: filtered. The unmodified scenes hold no collision (the other car is 20 m aside).
    let aside = straight(10.0, 20.0, &[0.0; 12]);
    let ego = straight(0.0, 0.0, &[10.0; 12]);
    let mut a = scenario(
        "a",
        Status::Collision,
        vec![ego.clone(), aside.clone()],
        Some(vec![ego.clone(), straight(30.0, 0.0, &[0.0; 12])]),
    );
    a.attack_agt = Some(1);
    a.attack_t = Some(5);
    a.solution_found = Some(true);
    a.fut_internal_ego = Some(ego.iter().map(|s| [s[0], s[1] + 1.0, s[2], s[3]]).collect());
    let braking: Vec<f64> = (0..12).map(|k| if k < 6 { 9.0 - k as f64 } else { 4.0 }).collect();
    let b = scenario(
        "b",
        Status::NoCollision,
        vec![ego.clone(), aside.clone()],
        Some(vec![straight(0.0, 0.0, &braking), aside.clone()]),
    );
    let c = scenario("c", Status::Filtered, vec![ego, aside], None);
    let rows = table41(&run_of("rule", Method::Strive, vec![a, b, c]));
    assert_eq!(rows.len(), 2, "a closed-loop planner gets a regular and a challenging row");
    let (regular, challenging) = (&rows[0], &rows[1]);
    assert_eq!(
        (regular.scenarios.as_str(), regular.n, regular.collision_rate),
        ("regular", 2, Some(0.0))
    );
    assert_eq!((regular.accel, regular.coll_vel), (Some(0.0), None));
    assert_eq!(
        (challenging.n, challenging.collision_rate, challenging.solution_rate),
        (2, Some(0.5), Some(1.0))
    );
    // accel: 0 for A, (6 changes of 1 m/s over 0.5 s) / 12 steps = 1 for B
    assert!((challenging.accel.unwrap() - 0.5).abs() < 1e-12, "{challenging:?}");
    assert!((challenging.coll_vel.unwrap() - 10.0).abs() < 1e-12);
    assert!(
        (challenging.match_pos_err.unwrap() - 1.0).abs() < 1e-12
            && challenging.match_ang_err == Some(0.0)
    );
    // an open-loop planner has only the challenging row
    assert_eq!(table41(&run_of("replay", Method::Strive, vec![])).len(), 1);
}

/// A scenario of a recorded scene: the ego and the nearest other vehicle on their recorded
/// futures, "colliding" at step 4, with `shift` metres added to the attacker's lateral position.
fn recorded_scenario(scene: &TrafficScene, other: usize, shift: f64, nll: f64) -> Scenario {
    let fut = |i: usize| scene.vehicles[i].states[scene.past..].to_vec();
    let past = |i: usize| scene.vehicles[i].states[..scene.past].to_vec();
    let attacker: Vec<State> = fut(other)
        .iter()
        .map(|s| [s[0] - shift * s[2].sin(), s[1] + shift * s[2].cos(), s[2], s[3]])
        .collect();
    let mut s = scenario(
        &scene.id,
        Status::Collision,
        vec![fut(scene.ego), fut(other)],
        Some(vec![fut(scene.ego), attacker]),
    );
    s.map = scene.map.clone();
    s.past = vec![past(scene.ego), past(other)];
    s.attack_agt = Some(1);
    s.attack_t = Some(4);
    s.solution_found = Some(shift == 0.0);
    s.nll_attacker = Some(nll);
    s
}

#[test]
fn table42_compares_adversaries_on_the_scenes_both_methods_made_collide() {
    let ds = TrafficDataset::open(&sample()).unwrap();
    let scenes = ds.load_split("test").unwrap();
    let scene = scenes.iter().find(|s| s.vehicles.len() >= 2).unwrap();
    let other = (0..scene.vehicles.len()).find(|&i| i != scene.ego).unwrap();
    let strive = recorded_scenario(scene, other, 0.0, 12.0);
    let bicycle = recorded_scenario(scene, other, 0.5, 30.0);
    let mut bank = trajectory_bank(&ds, 50).unwrap();
    let adv = &strive.fut_adv.as_ref().unwrap()[1];
    bank.push(local_positions(*strive.past[1].last().unwrap(), adv));
    // a scene only one method made collide is not compared
    let mut lone = strive.clone();
    lone.id = "only-strive".into();
    let rows = table42(
        &run_of("replay", Method::Bicycle, vec![bicycle]),
        &run_of("replay", Method::Strive, vec![strive, lone]),
        &ds,
        &bank,
    )
    .unwrap();
    let (b, s) = (&rows[0], &rows[1]);
    assert_eq!((b.method.as_str(), s.method.as_str(), b.n, s.n), ("bicycle", "strive", 1, 1));
    assert_eq!(s.nn_dist, Some(0.0), "the strive adversary is in the bank");
    assert!(b.nn_dist.unwrap() > 0.0 && b.nn_dist.unwrap() <= 0.5 + 1e-9, "{b:?}");
    assert_eq!((b.nll, s.nll), (Some(30.0), Some(12.0)));
    assert_eq!((b.solution_rate, s.solution_rate), (Some(0.0), Some(1.0)));
    assert_eq!(s.env_coll, Some(0.0), "a recorded vehicle stays on the road");
    assert!(s.accel.unwrap().is_finite());
}

#[test]
fn table43_tunes_on_one_half_and_reports_on_the_other() {
    let ds = TrafficDataset::open(&sample()).unwrap();
    let scenes = ds.load_split("test").unwrap();
    let picked: Vec<&TrafficScene> =
        scenes.iter().filter(|s| s.vehicles.len() >= 2).take(6).collect();
    let regular: Vec<TuneCase> =
        picked[..4].iter().map(|s| TuneCase::from_scene(s, &ds).unwrap()).collect();
    // challenging: a car stopped in the ego's path, where the ego is recorded 3 s into the future
    let challenging: Vec<TuneCase> = picked[4..]
        .iter()
        .map(|sc| {
            let fut = |i: usize| sc.vehicles[i].states[sc.past..].to_vec();
            let other = (0..sc.vehicles.len()).find(|&i| i != sc.ego).unwrap();
            let block = fut(sc.ego)[5];
            let mut s = scenario(
                &sc.id,
                Status::Collision,
                vec![fut(sc.ego), fut(other)],
                Some(vec![fut(sc.ego), vec![[block[0], block[1], block[2], 0.0]; 12]]),
            );
            s.map = sc.map.clone();
            s.past = vec![
                sc.vehicles[sc.ego].states[..sc.past].to_vec(),
                vec![[block[0], block[1], block[2], 0.0]; sc.past],
            ];
            s.attack_agt = Some(1);
            s.attack_t = Some(5);
            TuneCase::from_scenario(&s, &ds)
                .unwrap()
                .expect("a collision scenario is a tuning case")
        })
        .collect();
    assert_eq!(challenging[0].collision_time, Some(3.0));
    let rows = table43(&regular, &challenging, &mut Silent);
    let names: Vec<&str> = rows.iter().map(|r| r.improvement.as_str()).collect();
    assert_eq!(names, THESIS_43.iter().map(|t| t.0).collect::<Vec<_>>());
    for r in &rows {
        assert_eq!((r.reg.n, r.coll.n), (2, 1), "reported on the held-out halves");
        for v in [r.reg.collision, r.coll.collision] {
            assert!((0.0..=1.0).contains(&v));
        }
        assert!(r.reg.accel.is_finite() && r.coll.accel.is_finite());
    }
    assert!(rows[0].config.accident.is_none() && rows[1].config.accident.is_none());
    match &rows[2].config.switch {
        ModeSwitch::Learned { weights, bias, threshold } => {
            assert_eq!(weights.len(), 7);
            assert!(weights.iter().all(|w| w.is_finite()) && bias.is_finite() && *threshold == 0.5);
            let p = logistic(weights, *bias, &[0.0; 7]);
            assert!(p > 0.0 && p < 1.0);
        }
        other => panic!("the learned-mode row has switch {other:?}"),
    }
    assert!(
        matches!(rows[3].config.switch, ModeSwitch::Oracle { .. })
            && rows[3].config.accident.is_some()
    );
    // the accident parameters of both mode rows are the same grid search's
    assert_eq!(rows[2].config.accident, rows[3].config.accident);
}

#[test]
fn feasibility_depends_on_the_scene_and_the_seed_not_on_its_batch() {
    use motionkit_strive::attack::feasibility::feasible;
    use motionkit_strive::attack::setup::Setup;
    use motionkit_strive::batch::Batch;
    let dev = motionkit_core::backend::cpu();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/strive-small");
    let (model, cfg) = motionkit_strive::load_model(&shipped, &dev).unwrap();
    let ds = TrafficDataset::open(&sample()).unwrap();
    let scenes = ds.load_split("test").unwrap();
    let picked = motionkit_strive::generate::pick_scenes(&scenes, 6, 3);
    let run = |scenes: &[&TrafficScene]| {
        feasible(
            &Setup::new(&model, &cfg, Batch::new(scenes, &ds, &cfg).unwrap(), &dev),
            11,
            20,
            10.0,
        )
    };
    let together = run(&picked);
    let alone: Vec<bool> = picked.iter().map(|s| run(std::slice::from_ref(s))[0]).collect();
    let reversed: Vec<bool> =
        run(&picked.iter().rev().copied().collect::<Vec<_>>()).into_iter().rev().collect();
    assert!(
        together.contains(&true) && together.contains(&false),
        "a mix of outcomes: {together:?}"
    );
    assert_eq!(together, alone);
    assert_eq!(together, reversed);
}

/// A straight two-lane road along y = 0 from x = -100 to 200.
fn straight_map() -> motionkit_data::roadnet::MapRaster {
    use motionkit_data::roadnet::{Edge, Lane, MapRaster, RoadNet};
    let lane = |i: usize, y: f64| Lane {
        id: format!("a_{i}"),
        edge: "a".into(),
        index: i,
        internal: false,
        width: 3.2,
        speed: 13.9,
        cars: true,
        shape: vec![[-100.0, y], [200.0, y]],
        succ: vec![],
    };
    let net = RoadNet {
        name: "straight".into(),
        lanes: vec![lane(0, -1.6), lane(1, 1.6)],
        edges: vec![Edge {
            id: "a".into(),
            from: "x".into(),
            to: "y".into(),
            internal: false,
            lanes: vec![0, 1],
        }],
        junctions: vec![],
    };
    MapRaster::from_net(&net, 4.0, 5.0)
}

#[test]
fn scenario_pictures_frame_and_mark_a_collision_far_from_the_ego() {
    use motionkit_strive::render::{COLLISION, scenario_picture, scenario_view};
    // the ego drives +x at 10 m/s from x = -5; an oncoming attacker meets it at frame 9,
    // about 50 m ahead: outside a fixed 40 m view around the ego
    let ego_fut = straight(-5.0, 0.0, &[10.0; 12]);
    let attacker_fut: Vec<State> =
        (0..12).map(|k| [100.0 - 5.0 * (k + 1) as f64, 0.0, std::f64::consts::PI, 10.0]).collect();
    let mut s = scenario(
        "far",
        Status::Collision,
        vec![ego_fut.clone(), attacker_fut.clone()],
        Some(vec![ego_fut.clone(), attacker_fut.clone()]),
    );
    s.past[1] = (0..4).map(|k| [120.0 - 5.0 * k as f64, 0.0, std::f64::consts::PI, 10.0]).collect();
    (s.attack_agt, s.attack_t) = (Some(1), Some(9));
    let hit = [0.5 * (ego_fut[9][0] + attacker_fut[9][0]), 0.0];
    let view = scenario_view(&s, 420);
    let inside = |p: [f64; 2]| {
        let q = view.px(p);
        (0.0..420.0).contains(&q[0]) && (0.0..420.0).contains(&q[1])
    };
    for slot in 0..2 {
        for st in s.past[slot].iter().chain(&s.fut_init[slot]) {
            assert!(inside([st[0], st[1]]), "slot {slot} at {st:?} is outside the frame");
        }
    }
    assert!(inside(hit));
    let pic = scenario_picture(&straight_map(), &s);
    assert!(pic.width() >= 2 * 420, "initial and adversarial panels");
    // the ring around the collision point in the adversarial panel (the second), not in the
    // initial one
    let ring_near = |panel: usize| {
        let q = view.px(hit);
        let x0 = panel * (420 + 3);
        (-12i64..=12).any(|dy| {
            (-12i64..=12).any(|dx| {
                let (x, y) = (x0 as i64 + q[0] as i64 + dx, q[1] as i64 + dy);
                (0..pic.height() as i64).contains(&y)
                    && pic.pixel(x as usize, y as usize) == COLLISION
            })
        })
    };
    assert!(ring_near(1), "no collision marker at the hit");
    assert!(!ring_near(0), "the initial panel has no collision");
}

#[test]
fn the_attack_differentiates_latents_only_with_the_same_latent_gradients() {
    use motionkit_core::backend::{tensor, to_vec};
    use motionkit_strive::attack::setup::Setup;
    use motionkit_strive::batch::Batch;
    let dev = motionkit_core::backend::cpu().autodiff();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/strive-small");
    let (model, cfg) = motionkit_strive::load_model(&shipped, &dev).unwrap();
    let ds = TrafficDataset::open(&sample()).unwrap();
    let scenes = ds.load_split("test").unwrap();
    let picked: Vec<&TrafficScene> = scenes.iter().take(2).collect();
    let setup = Setup::new(&model, &cfg, Batch::new(&picked, &ds, &cfg).unwrap(), &dev);
    let z = setup.prior_mean_host.clone();
    // the frozen setup's latent gradient
    let (zt, decoded) = setup.decode(&z);
    let loss = decoded.states.clone().powi_scalar(2).sum();
    let grads = loss.backward();
    let frozen = to_vec(zt.grad(&grads).unwrap());
    let weight = setup.model.dec_head.weight.val();
    assert!(weight.grad(&grads).is_none(), "the attack computed a weight gradient");
    // the same loss through the trainable model: the same latent gradient, and weight gradients
    let zt = tensor(z, [setup.rows(), cfg.latent], &dev).require_grad();
    let d = model.decode(&setup.ctx, zt.clone(), &setup.inp, &cfg, setup.batch.future);
    let grads = d.states.powi_scalar(2).sum().backward();
    assert!(model.dec_head.weight.val().grad(&grads).is_some());
    let tracked = to_vec(zt.grad(&grads).unwrap());
    for (a, b) in frozen.iter().zip(&tracked) {
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
    }
}
