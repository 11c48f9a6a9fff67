//! Planners on hand-made scenes and the external planner protocol, including its failures.

use std::sync::Arc;

use motionkit_data::roadnet::{Edge, Lane, MapRaster, RoadNet};
use motionkit_data::traffic::TrafficMap;
use motionkit_strive::collision::first_collision;
use motionkit_strive::planner::{
    EgoLimits, Episode, EpisodeStart, PlannerError, PlannerSpec, VehicleTrack, run,
};

/// A straight 400 m road with two eastbound lanes (y = -1.6 and y = 1.6).
fn road() -> (Arc<TrafficMap>, std::path::PathBuf) {
    let lane = |i: usize, y: f64| Lane {
        id: format!("e_{i}"),
        edge: "e".into(),
        index: i,
        internal: false,
        width: 3.2,
        speed: 13.9,
        cars: true,
        shape: vec![[-50.0, y], [350.0, y]],
        succ: vec![],
    };
    let net = RoadNet {
        name: "straight".into(),
        lanes: vec![lane(0, -1.6), lane(1, 1.6)],
        edges: vec![Edge {
            id: "e".into(),
            from: "a".into(),
            to: "b".into(),
            internal: false,
            lanes: vec![0, 1],
        }],
        junctions: vec![],
    };
    // one file that every test of this binary shares (same content, written atomically), kept
    // in the target directory so that runs reuse it
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mk_planner");
    let file = dir.join("straight.json");
    net.save(&file).unwrap();
    let raster = MapRaster::from_net(&net, 4.0, 5.0);
    (Arc::new(TrafficMap { net, raster }), file)
}

fn straight(x0: f64, y: f64, v: f64, frames: usize) -> Vec<[f64; 4]> {
    (0..frames).map(|f| [x0 + v * 0.5 * (f as f64 - 3.0), y, 0.0, v]).collect()
}

fn episode(others: Vec<VehicleTrack>, ego_v: f64) -> Episode {
    episode_on(road(), "straight", straight(0.0, -1.6, ego_v, 16), others)
}

/// An episode on `map` whose ego's past is the first 4 of its 16 states (the rest is its
/// recorded future).
fn episode_on(
    (map, file): (Arc<TrafficMap>, std::path::PathBuf),
    name: &str,
    ego: Vec<[f64; 4]>,
    others: Vec<VehicleTrack>,
) -> Episode {
    Episode {
        start: EpisodeStart {
            map,
            map_file: file,
            map_name: name.into(),
            ego_id: "ego".into(),
            ego_lw: (4.5, 1.8),
            ego_past: ego[..4].to_vec(),
            dt: 0.5,
            steps: 12,
            recorded_future: Some(ego[4..].to_vec()),
            limits: EgoLimits::default(),
        },
        past: 4,
        others,
    }
}

#[test]
fn rule_planner_stops_behind_a_stopped_car_without_changing_lanes() {
    let stopped = VehicleTrack {
        id: "stopped".into(),
        lw: (4.5, 1.8),
        states: straight(40.0, -1.6, 0.0, 16),
    };
    let ep = episode(vec![stopped.clone()], 10.0);
    let mut p = PlannerSpec::parse("rule").unwrap().build();
    let fut = run(p.as_mut(), &ep).unwrap();
    assert_eq!(fut.len(), 12);
    // no collision, comes to a stop behind it, stays in its lane the whole time
    assert_eq!(first_collision(&fut, (4.5, 1.8), &stopped.states[4..], (4.5, 1.8)), None);
    let last = fut.last().unwrap();
    assert!(last[3] < 0.5, "stopped at the end: {last:?}");
    assert!(last[0] < 40.0 - 4.5 && last[0] > 15.0, "stops behind, not far back: {last:?}");
    for s in &fut {
        assert!((s[1] + 1.6).abs() < 1e-6, "never leaves its lane centre: {s:?}");
    }
    // without the obstacle it keeps driving (and accelerates towards smax = 15)
    let ep2 = episode(vec![], 10.0);
    let free = run(p.as_mut(), &ep2).unwrap();
    assert!(free.last().unwrap()[0] > 60.0 && free.last().unwrap()[3] > 12.0, "{:?}", free.last());
}

#[test]
fn rule_planner_follows_a_slow_leader() {
    let mut p = PlannerSpec::parse("rule").unwrap().build();
    let leader =
        VehicleTrack { id: "lead".into(), lw: (4.5, 1.8), states: straight(25.0, -1.6, 5.0, 16) };
    let ep = episode(vec![leader.clone()], 10.0);
    let fut = run(p.as_mut(), &ep).unwrap();
    assert_eq!(first_collision(&fut, (4.5, 1.8), &leader.states[4..], (4.5, 1.8)), None);
    assert!(fut.last().unwrap()[3] < 8.0, "slows down behind a 5 m/s leader: {:?}", fut.last());
    // a leader pulling away fast does not slow it down
    let fast =
        VehicleTrack { id: "fast".into(), lw: (4.5, 1.8), states: straight(30.0, -1.6, 20.0, 16) };
    let fut = run(p.as_mut(), &episode(vec![fast], 10.0)).unwrap();
    assert!(fut.last().unwrap()[3] > 12.0, "{:?}", fut.last());
}

/// A road that turns left by 90 degrees at a kink: 100 m east to the origin, then north.
fn corner() -> (Arc<TrafficMap>, std::path::PathBuf) {
    let lane = |id: &str, shape: Vec<[f64; 2]>, succ: Vec<usize>| Lane {
        id: format!("{id}_0"),
        edge: id.into(),
        index: 0,
        internal: false,
        width: 3.2,
        speed: 13.9,
        cars: true,
        shape,
        succ,
    };
    let edge = |id: &str, lane: usize| Edge {
        id: id.into(),
        from: "a".into(),
        to: "b".into(),
        internal: false,
        lanes: vec![lane],
    };
    let net = RoadNet {
        name: "corner".into(),
        lanes: vec![
            lane("east", vec![[-100.0, 0.0], [0.0, 0.0]], vec![1]),
            lane("north", vec![[0.0, 0.0], [0.0, 200.0]], vec![]),
        ],
        edges: vec![edge("east", 0), edge("north", 1)],
        junctions: vec![],
    };
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mk_planner_corner");
    let file = dir.join("corner.json");
    net.save(&file).unwrap();
    let raster = MapRaster::from_net(&net, 4.0, 5.0);
    (Arc::new(TrafficMap { net, raster }), file)
}

#[test]
fn rule_planner_slows_for_a_kink_in_its_lane_and_turns_smoothly() {
    let ep = episode_on(corner(), "corner", straight(-25.0, 0.0, 10.0, 16), vec![]);
    let mut p = PlannerSpec::parse("rule").unwrap().build();
    // without the smoothing and the curvature speed limit this fails: the heading jumps by
    // pi/2 within one 0.2 s step, which `run` refuses as a state no vehicle can reach
    let fut = run(p.as_mut(), &ep).unwrap();
    let last = fut.last().unwrap();
    assert!(last[1] > 5.0 && last[0].abs() < 0.5, "turned into the north lane: {last:?}");
    for s in &fut {
        // close to the centreline of one of the two lanes (the corner cut by the smoothing)
        let off =
            if s[0] < 0.0 && s[1] < 0.0 + 1e-9 { s[1].abs() } else { s[0].abs().min(s[1].abs()) };
        assert!(off < 1.0, "near the lane centreline: {s:?}");
        let in_curve = s[2] > 0.3 && s[2] < 1.27;
        assert!(!in_curve || s[3] < 4.5, "slow in the curve (5.5 m/s^2 on a ~2.4 m radius): {s:?}");
    }
    let top = fut.iter().map(|s| s[3]).fold(0.0, f64::max);
    assert!(top > 9.0, "keeps its speed before the curve: {top}");
}

#[test]
fn replay_planner_plays_back_the_recording() {
    let ep = episode(vec![], 7.0);
    let mut p = PlannerSpec::parse("replay").unwrap().build();
    let fut = run(p.as_mut(), &ep).unwrap();
    let rec = ep.start.recorded_future.as_ref().unwrap();
    for (a, b) in fut.iter().zip(rec) {
        assert!((a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9);
    }
}

fn python() -> Option<&'static str> {
    std::process::Command::new("python3")
        .arg("--version")
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|_| "python3")
}

#[test]
fn external_python_planner_speaks_the_protocol() {
    let Some(py) = python() else {
        eprintln!("python3 not found; skipping the Python example planner");
        return;
    };
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/planners/cautious.py");
    let stopped = VehicleTrack {
        id: "stopped".into(),
        lw: (4.5, 1.8),
        states: straight(40.0, -1.6, 0.0, 16),
    };
    let ep = episode(vec![stopped.clone()], 10.0);
    let mut p = PlannerSpec::parse(&format!("exec:{py} {script}")).unwrap().build();
    let fut = run(p.as_mut(), &ep).unwrap();
    assert_eq!(first_collision(&fut, (4.5, 1.8), &stopped.states[4..], (4.5, 1.8)), None);
    assert!(
        fut.last().unwrap()[3] < 1.0,
        "the example brakes for the stopped car: {:?}",
        fut.last()
    );
    // the same process serves a second episode
    let fut2 = run(p.as_mut(), &episode(vec![], 10.0)).unwrap();
    assert!(fut2.last().unwrap()[0] > 50.0);
}

#[test]
fn the_protocol_sends_what_its_docs_say() {
    let Some(py) = python() else {
        eprintln!("python3 not found; skipping the protocol recorder");
        return;
    };
    // a planner that records every message and its answer (driving straight at 10 m/s)
    let dir = motionkit_base::fs::ScratchPath::new("mk_protocol");
    std::fs::create_dir_all(&dir).unwrap();
    let (script, log) = (dir.join("recorder.py"), dir.join("log.jsonl"));
    let _ = std::fs::remove_file(&log);
    std::fs::write(
        &script,
        r#"import json, math, sys
log = open(sys.argv[1], "a")
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        a = {"type": "ready"}
        dt = m["dt"]
    elif m["type"] == "step":
        x, y, h, v = m["ego"]
        a = {"state": [x + 10 * dt * math.cos(h), y + 10 * dt * math.sin(h), h, 10.0]}
    else:
        a = None
    log.write(json.dumps({"msg": m, "answer": a}) + "\n")
    log.flush()
    if a is not None:
        print(json.dumps(a), flush=True)
"#,
    )
    .unwrap();
    let other =
        VehicleTrack { id: "o".into(), lw: (4.5, 1.8), states: straight(30.0, 1.6, 8.0, 16) };
    let ep = episode(vec![other], 10.0);
    let cmd = format!("exec:{py} {} {}", script.display(), log.display());
    let mut p = PlannerSpec::parse(&cmd).unwrap().build();
    run(p.as_mut(), &ep).unwrap();
    // the same process serves the next episode, after an `end`
    run(p.as_mut(), &ep).unwrap();
    drop(p);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let reset = &lines[0]["msg"];
    assert_eq!((reset["type"].as_str(), reset["version"].as_u64()), (Some("reset"), Some(1)));
    assert_eq!((reset["dt"].as_f64(), reset["steps"].as_u64()), (Some(0.2), Some(30)));
    // the ego's past at the scene rate, the last state now
    assert_eq!(reset["past_dt"].as_f64(), Some(0.5));
    let past = reset["ego"]["past"].as_array().unwrap();
    assert_eq!(past.len(), 4);
    assert_eq!(past[3][0].as_f64(), Some(ep.start.ego_past[3][0]));
    assert_eq!(lines[31]["msg"]["type"], "end");
    assert_eq!(lines[32]["msg"]["type"], "reset");
    let steps: Vec<&serde_json::Value> =
        lines[..31].iter().filter(|l| l["msg"]["type"] == "step").collect();
    assert_eq!(steps.len(), 30);
    assert_eq!(steps[0]["msg"]["ego"], reset["ego"]["past"][3], "step 0's ego is the past's last");
    for (k, pair) in steps.windows(2).enumerate() {
        // the next step's ego is the planner's previous answer
        assert_eq!(pair[1]["msg"]["ego"], pair[0]["answer"]["state"], "step {}", k + 1);
    }
    for (k, st) in steps.iter().enumerate() {
        let m = &st["msg"];
        assert_eq!(m["step"].as_u64(), Some(k as u64));
        assert!((m["time"].as_f64().unwrap() - 0.2 * k as f64).abs() < 1e-9);
        // history every 0.2 s over the last 2 s, no further back than the 1.5 s past
        let h = m["agents"][0]["history"].as_array().unwrap();
        assert_eq!(h.len(), (8 + k).min(11), "step {k}");
        let now = 30.0 + 8.0 * 0.2 * k as f64;
        assert!(
            (h[h.len() - 1][0].as_f64().unwrap() - now).abs() < 1e-6,
            "step {k}: the last is now"
        );
    }
}

/// Whether process `pid` is gone (or a zombie waiting to be reaped), waiting up to 2 s.
fn ended(pid: u32) -> bool {
    (0..200).any(|_| {
        let gone = match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
            Err(_) => true,
            Ok(stat) => {
                stat.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z'))
            }
        };
        if !gone {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        gone
    })
}

#[test]
fn failing_external_planners_give_clear_errors() {
    let ep = episode(vec![], 10.0);
    let spec = |cmd: &str, timeout_s: f64| PlannerSpec::Exec { cmd: cmd.into(), timeout_s };
    // exits at once
    let e = run(spec("exit 3", 5.0).build().as_mut(), &ep).unwrap_err();
    assert!(matches!(e, PlannerError::Crashed(..)), "{e}");
    // crashes mid-episode, with a message on stderr
    let crash = "read l; echo '{\"type\":\"ready\"}'; read l; echo 'boom: planner bug' >&2; exit 1";
    let e = run(spec(crash, 5.0).build().as_mut(), &ep).unwrap_err();
    assert!(matches!(e, PlannerError::Crashed(..)) && e.to_string().contains("boom"), "{e}");
    assert!(e.to_string().contains("with exit status 1"), "the crash names the exit status: {e}");
    // hangs
    let e = run(spec("sleep 30", 0.5).build().as_mut(), &ep).unwrap_err();
    assert!(matches!(e, PlannerError::Timeout(..)) && e.to_string().contains("0.5"), "{e}");
    // hangs after starting a process of its own: ending the planner ends that one too
    let pid_file = std::env::temp_dir().join(format!("mk_planner_child_{}", std::process::id()));
    let forks = format!("sleep 300 & echo $! > {}; sleep 300", pid_file.display());
    let e = run(spec(&forks, 0.5).build().as_mut(), &ep).unwrap_err();
    assert!(matches!(e, PlannerError::Timeout(..)), "{e}");
    let child: u32 = std::fs::read_to_string(&pid_file).unwrap().trim().parse().unwrap();
    std::fs::remove_file(&pid_file).unwrap();
    assert!(ended(child), "the planner's own child {child} survived it");
    // garbage
    let e = run(spec("while read l; do echo 'hello there'; done", 5.0).build().as_mut(), &ep)
        .unwrap_err();
    assert!(matches!(e, PlannerError::Protocol(..)) && e.to_string().contains("not JSON"), "{e}");
    // an answer no vehicle can reach fails the episode, naming the step
    let far = "read l; echo '{\"type\":\"ready\"}'; while read l; do echo '{\"state\": [1e300, 0, 0, 10]}'; done";
    let e = run(spec(far, 5.0).build().as_mut(), &ep).unwrap_err();
    assert!(matches!(e, PlannerError::Impossible(..)) && e.to_string().contains("step 0"), "{e}");
    let ego = *ep.start.ego_past.last().unwrap();
    let limits = EgoLimits::default();
    assert!(limits.violation(ego, [ego[0] + 2.0, ego[1], ego[2], ego[3]], 0.2).is_none());
    assert!(
        limits
            .violation(ego, [ego[0] + 2.0, ego[1], ego[2] + 1.0, ego[3]], 0.2)
            .unwrap()
            .contains("heading")
    );
    assert!(
        limits
            .violation(ego, [ego[0] + 2.0, ego[1], ego[2], ego[3] + 5.0], 0.2)
            .unwrap()
            .contains("speed changed")
    );
    // valid JSON, wrong content
    let wrong =
        "read l; echo '{\"type\":\"ready\"}'; while read l; do echo '{\"state\": [1, 2]}'; done";
    let e = run(spec(wrong, 5.0).build().as_mut(), &ep).unwrap_err();
    assert!(e.to_string().contains("[x, y, heading, speed]"), "{e}");
    // bad specs
    assert!(PlannerSpec::parse("magic").unwrap_err().to_string().contains("unknown planner"));
    assert!(
        PlannerSpec::parse("rule:/nonexistent.toml")
            .unwrap_err()
            .to_string()
            .contains("/nonexistent.toml")
    );
}

#[test]
fn the_example_rule_config_is_the_default_and_bad_configs_are_named() {
    let p = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../examples/planners/rule.toml"
    ));
    let c = motionkit_strive::planner::rule::RuleConfig::load(p).unwrap();
    assert_eq!(c, motionkit_strive::planner::rule::RuleConfig::default());
    let dir = motionkit_base::fs::ScratchPath::new("mk_rulecfg");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[regular]\nsmax = -1.0\naccmax = 3.0\nwmin = 0.7\nwfac = 0.05\npmax = 0.1\n",
    )
    .unwrap();
    let e = motionkit_strive::planner::rule::RuleConfig::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("smax"), "{e}");
    std::fs::write(&bad, "horizn = 3\n").unwrap();
    let e = motionkit_strive::planner::rule::RuleConfig::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("horizn"), "{e}");
}
