//! The Rust example planner driven through motionkit's protocol client: on a hand-made road,
//! and under attack by STRIVE with the shipped traffic model on the sample scenes.

use std::path::Path;
use std::sync::Arc;

use motionkit_data::roadnet::{Edge, Lane, MapRaster, RoadNet};
use motionkit_data::traffic::{TrafficDataset, TrafficMap};
use motionkit_strive::planner::{EgoLimits, Episode, EpisodeStart, PlannerSpec, VehicleTrack, run};

const PLANNER: &str = env!("CARGO_BIN_EXE_idm-planner");

/// A straight 400 m road with one eastbound lane along y = 0, limit 13.9 m/s.
fn road(name: &str) -> (Arc<TrafficMap>, std::path::PathBuf) {
    let net = RoadNet {
        name: "straight".into(),
        lanes: vec![Lane {
            id: "e_0".into(),
            edge: "e".into(),
            index: 0,
            internal: false,
            width: 3.2,
            speed: 13.9,
            cars: true,
            shape: vec![[-50.0, 0.0], [350.0, 0.0]],
            succ: vec![],
        }],
        edges: vec![Edge {
            id: "e".into(),
            from: "a".into(),
            to: "b".into(),
            internal: false,
            lanes: vec![0],
        }],
        junctions: vec![],
    };
    // written atomically and read by the planner, in the target directory so that runs reuse it
    let file = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("mk_idm_{name}"))
        .join("straight.json");
    net.save(&file).unwrap();
    let raster = MapRaster::from_net(&net, 4.0, 5.0);
    (Arc::new(TrafficMap { net, raster }), file)
}

/// States at 2 Hz, frame 3 at time 0.
fn straight(x0: f64, v: f64) -> Vec<[f64; 4]> {
    (0..16).map(|f| [x0 + v * 0.5 * (f as f64 - 3.0), 0.0, 0.0, v]).collect()
}

fn episode(name: &str, others: Vec<VehicleTrack>, ego_v: f64) -> Episode {
    let (map, map_file) = road(name);
    let ego = straight(0.0, ego_v);
    Episode {
        start: EpisodeStart {
            map,
            map_file,
            map_name: "straight".into(),
            ego_id: "ego".into(),
            ego_lw: (4.5, 1.8),
            ego_past: ego[..4].to_vec(),
            dt: 0.5,
            steps: 12,
            recorded_future: None,
            limits: EgoLimits::default(),
        },
        past: 4,
        others,
    }
}

/// Smallest bumper-to-bumper gap to `other` over the future (both 4.5 m long, same lane).
fn min_gap(future: &[[f64; 4]], other: &VehicleTrack) -> f64 {
    future
        .iter()
        .zip(&other.states[4..])
        .map(|(e, o)| (o[0] - e[0]).abs() - 4.5)
        .fold(f64::MAX, f64::min)
}

#[test]
fn idm_planner_keeps_its_lane_stops_and_follows() {
    let mut p = PlannerSpec::parse(&format!("exec:{PLANNER}")).unwrap().build();
    // free road: accelerates from 8 m/s towards the 13.9 m/s limit, never beyond, on the lane
    let free = run(p.as_mut(), &episode("free", vec![], 8.0)).unwrap();
    let last = free.last().unwrap();
    assert!(last[3] > 11.0 && free.iter().all(|s| s[3] <= 13.9 + 1e-9), "{last:?}");
    assert!(free.iter().all(|s| s[1].abs() < 1e-6 && s[2].abs() < 1e-6), "leaves the lane centre");
    // a car stopped 40 m ahead: it all but stops behind it (IDM closes the last metres slowly)
    let stopped =
        VehicleTrack { id: "stopped".into(), lw: (4.5, 1.8), states: straight(40.0, 0.0) };
    let fut = run(p.as_mut(), &episode("stop", vec![stopped.clone()], 10.0)).unwrap();
    assert!(fut.last().unwrap()[3] < 1.5, "{:?}", fut.last());
    assert!(min_gap(&fut, &stopped) > 1.0, "gap {}", min_gap(&fut, &stopped));
    // a 5 m/s leader 20 m ahead: it slows down to follow without closing in
    let slow = VehicleTrack { id: "slow".into(), lw: (4.5, 1.8), states: straight(20.0, 5.0) };
    let fut = run(p.as_mut(), &episode("follow", vec![slow.clone()], 10.0)).unwrap();
    assert!(fut.last().unwrap()[3] < 7.0, "{:?}", fut.last());
    assert!(min_gap(&fut, &slow) > 2.0, "gap {}", min_gap(&fut, &slow));
}

#[test]
fn strive_attacks_the_idm_planner_end_to_end() {
    use motionkit_strive::attack::{AttackConfig, Job};
    use motionkit_strive::generate::{Method, Selection, generate};
    use motionkit_strive::scenario::Status;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../..");
    let device = motionkit_core::backend::cpu();
    let (model, cfg) =
        motionkit_strive::load_model(&root.join("models/strive-small"), &device.clone().autodiff())
            .unwrap();
    let ds = TrafficDataset::open(&root.join("data/strive-sample")).unwrap();
    let spec = PlannerSpec::parse(&format!("exec:{PLANNER}")).unwrap();
    // every scene with a vehicle in front is attacked, with a few iterations
    let attack_cfg = AttackConfig { feasibility_radius: 1e6, ..AttackConfig::scaled(0.02) };
    let job = Job {
        model: &model,
        cfg: &cfg,
        attack_cfg: &attack_cfg,
        ds: &ds,
        spec: &spec,
        device: &device,
    };
    let out = std::env::temp_dir().join(format!("mk_idm_attack_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let selection = Selection {
        split: "test".into(),
        method: Method::Strive,
        scenes: 2,
        batch: 2,
        seed: 1,
        fail_fast: true,
        resume: false,
        shard: Default::default(),
    };
    let summary = generate(job, &selection, &out, &mut motionkit_core::progress::Silent).unwrap();
    assert!(summary.complete && summary.attempted() > 0, "{:?}", summary.rows);
    for r in &summary.rows {
        assert!(
            [Status::Collision, Status::NoCollision, Status::Filtered].contains(&r.status),
            "{r:?}"
        );
    }
    let _ = std::fs::remove_dir_all(out);
}
