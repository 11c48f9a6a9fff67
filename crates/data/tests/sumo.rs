//! SUMO conversion: network parsing, FCD reading, scene cutting, the committed sample.

use std::path::{Path, PathBuf};

use motionkit_base::Shard;
use motionkit_data::roadnet::{MapRaster, RoadNet};
use motionkit_data::sumo::{SumoConfig, cut_scenes, parse_fcd};
use motionkit_data::traffic::{TrafficDataset, read_scenes};
use motionkit_geometry::wrap_angle;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

#[test]
fn network_parses_into_a_connected_lane_graph_and_rasterizes() {
    let net = RoadNet::from_sumo_net(&fixture("small.net.xml")).unwrap();
    assert!(net.lanes.len() > 40 && !net.junctions.is_empty(), "{} lanes", net.lanes.len());
    // normal lanes lead somewhere through junction-internal lanes
    let normal_with_succ = net.lanes.iter().filter(|l| !l.internal && !l.succ.is_empty()).count();
    assert!(normal_with_succ > net.lanes.iter().filter(|l| !l.internal).count() / 2);
    assert!(
        net.lanes
            .iter()
            .filter(|l| l.internal)
            .all(|l| l.succ.iter().all(|&s| s < net.lanes.len()))
    );
    let r = MapRaster::from_net(&net, 4.0, 10.0);
    assert_eq!(r.grid.res, 0.25);
    for l in &net.lanes {
        let m = l.shape.len() / 2;
        let p = if l.shape.len() > 1 {
            [(l.shape[m - 1][0] + l.shape[m][0]) / 2.0, (l.shape[m - 1][1] + l.shape[m][1]) / 2.0]
        } else {
            l.shape[0]
        };
        assert!(r.drivable(p), "lane {} centre off the drivable area", l.id);
    }
    // JSON round trip
    let dir = motionkit_base::fs::ScratchPath::new("mk_net");
    net.save(&dir.join("n.json")).unwrap();
    assert_eq!(RoadNet::load(&dir.join("n.json")).unwrap(), net);
}

#[test]
fn fcd_becomes_consistent_scenes() {
    let cfg = SumoConfig { warmup: 10.0, ..Default::default() };
    let tracks = parse_fcd(&fixture("small.fcd.xml"), cfg.dt, cfg.warmup).unwrap();
    assert!(tracks.len() > 20);
    let scenes = cut_scenes(
        &tracks,
        "small",
        "small",
        &SumoConfig { stride: 4, min_agents: 2, ..cfg.clone() },
        3,
    );
    assert!(scenes.len() > 5, "{} scenes", scenes.len());
    assert_eq!(
        cut_scenes(
            &tracks,
            "small",
            "small",
            &SumoConfig { stride: 4, min_agents: 2, ..cfg.clone() },
            3
        )
        .len(),
        scenes.len()
    );
    let net = RoadNet::from_sumo_net(&fixture("small.net.xml")).unwrap();
    let r = MapRaster::from_net(&net, 4.0, 10.0);
    let (mut on, mut all, mut aligned, mut moving) = (0, 0, 0, 0);
    for (_, s) in &scenes {
        s.validate("test").unwrap();
        assert_eq!(s.frames(), 16);
        let e = s.vehicles[0].states[s.past - 1];
        for v in &s.vehicles[1..] {
            let p = v.states[s.past - 1];
            assert!((p[0] - e[0]).hypot(p[1] - e[1]) <= cfg.radius + 1e-6);
        }
        for v in &s.vehicles {
            for w in v.states.windows(2) {
                all += 1;
                on += r.drivable([w[0][0], w[0][1]]) as usize;
                let d = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
                let dist = d[0].hypot(d[1]);
                // displacement matches the speeds, and the heading points along it
                assert!(dist <= w[0][3].max(w[1][3]) * 0.5 * 1.5 + 1.0, "jump {dist} in {}", s.id);
                if dist > 2.0 {
                    moving += 1;
                    aligned += (wrap_angle(d[1].atan2(d[0]) - w[1][2]).abs() < 0.35) as usize;
                }
            }
        }
    }
    assert!(on as f64 / all as f64 > 0.97, "box centres on the road: {on}/{all}");
    assert!(
        moving > 50 && aligned as f64 / moving as f64 > 0.9,
        "heading follows motion: {aligned}/{moving}"
    );
}

#[test]
fn malformed_networks_are_clear_errors() {
    let dir = motionkit_base::fs::ScratchPath::new("mk_badnet");
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        ("garbage.net.xml", "this is not xml <", "not a valid XML network file"),
        ("root.net.xml", "<routes></routes>", "expected a SUMO <net>"),
        (
            "noshape.net.xml",
            "<net><edge id=\"e\"><lane id=\"e_0\" index=\"0\"/></edge></net>",
            "lane `e_0`: no `shape`",
        ),
        (
            "badpt.net.xml",
            "<net><edge id=\"e\"><lane id=\"e_0\" shape=\"0,0 1;2\"/></edge></net>",
            "shape point `1;2`",
        ),
        (
            "width.net.xml",
            "<net><edge id=\"e\"><lane id=\"e_0\" width=\"-3\" shape=\"0,0 1,2\"/></edge></net>",
            "`width`=\"-3\"",
        ),
        ("empty.net.xml", "<net></net>", "no lane open to road vehicles"),
    ];
    for (name, text, want) in cases {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        let e = RoadNet::from_sumo_net(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{name}: {e}");
    }
    let e = RoadNet::from_sumo_net(&dir.join("missing.net.xml")).unwrap_err().to_string();
    assert!(e.contains("missing.net.xml") && e.contains("cannot read"), "{e}");
}

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample")
}

#[test]
fn committed_sample_is_valid_and_on_the_road() {
    let ds = TrafficDataset::open(&sample()).unwrap();
    let mut total = 0;
    for split in ["train", "val", "test"] {
        let scenes = ds.load_split(split).unwrap();
        assert!(!scenes.is_empty(), "{split}");
        total += scenes.len();
        let (mut on, mut all) = (0, 0);
        for s in scenes.iter().step_by(7) {
            assert_eq!((s.past, s.future, s.dt), (4, 12, 0.5));
            let m = ds.map(&s.map).unwrap();
            for v in &s.vehicles {
                all += 1;
                let p = v.states[s.past - 1];
                on += m.raster.drivable([p[0], p[1]]) as usize;
            }
        }
        assert!(on as f64 / all as f64 > 0.97, "{split}: {on}/{all} vehicles on the road");
    }
    assert!(total > 1000);
    let e = read_scenes(&sample().join("nope.jsonl")).unwrap_err().to_string();
    assert!(e.contains("nope.jsonl"));
    assert!(TrafficDataset::open(Path::new("/nonexistent")).is_err());
}

#[test]
fn sumo_runs_are_deterministic_when_sumo_is_installed() {
    if motionkit_data::sumo::check_tool("sumo").is_err()
        || motionkit_data::sumo::check_tool("netgenerate").is_err()
    {
        eprintln!("SUMO is not installed; skipping the end-to-end SUMO run");
        return;
    }
    let base = motionkit_base::fs::ScratchPath::new("mk_sumo");
    let cfg =
        SumoConfig { duration: 60.0, warmup: 30.0, stride: 4, min_agents: 2, ..Default::default() };
    let nets = vec![fixture("small.net.xml").display().to_string()];
    let a =
        motionkit_data::sumo::generate(&nets, None, &base.join("a"), &cfg, 5, Shard::WHOLE, |_| {})
            .unwrap();
    let b =
        motionkit_data::sumo::generate(&nets, None, &base.join("b"), &cfg, 5, Shard::WHOLE, |_| {})
            .unwrap();
    assert!(a.scenes["train"] > 0);
    for f in ["train.jsonl", "val.jsonl", "test.jsonl", "maps/small.json"] {
        assert_eq!(
            std::fs::read(base.join("a").join(f)).unwrap(),
            std::fs::read(base.join("b").join(f)).unwrap(),
            "{f}"
        );
    }
    assert_eq!(a.scenes, b.scenes);
    // never overwrites
    let e =
        motionkit_data::sumo::generate(&nets, None, &base.join("a"), &cfg, 5, Shard::WHOLE, |_| {})
            .unwrap_err()
            .to_string();
    assert!(e.contains("already holds a dataset"), "{e}");
    // two networks in shards of 1, 2 and 3 (the third owns none) merge into the one run's
    // files, byte for byte
    let two = vec![nets[0].clone(), nets[0].clone()];
    let whole = base.join("whole");
    motionkit_data::sumo::generate(&two, None, &whole, &cfg, 5, Shard::WHOLE, |_| {}).unwrap();
    let files = [
        "train.jsonl",
        "val.jsonl",
        "test.jsonl",
        "maps/small.json",
        "maps/small_.json",
        "dataset.toml",
    ];
    for count in 1..=3 {
        let dirs: Vec<PathBuf> = (0..count)
            .map(|index| {
                let d = base.join(format!("s{index}of{count}"));
                let shard = Shard { index, count };
                motionkit_data::sumo::generate(&two, None, &d, &cfg, 5, shard, |_| {}).unwrap();
                d
            })
            .collect();
        let merged = base.join(format!("merged{count}"));
        motionkit_data::sumo::merge_shards(&dirs, &merged).unwrap();
        for f in files {
            assert!(
                std::fs::read(whole.join(f)).unwrap() == std::fs::read(merged.join(f)).unwrap(),
                "{f} of {count} merged shards differs from one run"
            );
        }
        if count == 2 {
            let e = motionkit_data::sumo::merge_shards(&dirs[..1], &base.join("bad"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("shard 1/2 is missing"), "{e}");
        }
    }
    several_trip_periods_make_one_dataset_with_distinct_ids(&base, &nets, &cfg);
}

/// Two densities of one network: the first simulation is the one-period run's (same seed),
/// renamed; the denser one has more vehicles; ids never collide; shards merge byte for byte.
fn several_trip_periods_make_one_dataset_with_distinct_ids(
    base: &Path,
    nets: &[String],
    cfg: &SumoConfig,
) {
    use motionkit_data::sumo::generate;
    let mixed = SumoConfig { trip_periods: vec![2.0, 0.5], ..cfg.clone() };
    let dir = base.join("mixed");
    generate(nets, None, &dir, &mixed, 5, Shard::WHOLE, |_| {}).unwrap();
    let single = read_scenes(&base.join("a/train.jsonl")).unwrap();
    let scenes = read_scenes(&dir.join("train.jsonl")).unwrap();
    let (sparse, dense): (Vec<_>, Vec<_>) =
        scenes.iter().partition(|s| s.id.starts_with("small_tp2_"));
    assert!(dense.iter().all(|s| s.id.starts_with("small_tp0p5_")));
    assert_eq!(sparse.len(), single.len());
    for (m, s) in sparse.iter().zip(&single) {
        assert_eq!(m.id, s.id.replacen("small_", "small_tp2_", 1));
        assert_eq!(m.vehicles, s.vehicles);
    }
    let mut ids: Vec<&str> = scenes.iter().map(|s| s.id.as_str()).collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), scenes.len(), "scene ids repeat");
    let mean_vehicles = |v: &[&motionkit_data::traffic::TrafficScene]| -> f64 {
        v.iter().map(|s| s.vehicles.len()).sum::<usize>() as f64 / v.len().max(1) as f64
    };
    assert!(
        !dense.is_empty() && mean_vehicles(&dense) > mean_vehicles(&sparse),
        "a trip every 0.5 s: {} scenes of {:.1} vehicles; every 2 s: {:.1}",
        dense.len(),
        mean_vehicles(&dense),
        mean_vehicles(&sparse)
    );
    // shards own simulation units, not networks: 2 shards split the two densities
    let dirs: Vec<PathBuf> = (0..2)
        .map(|index| {
            let d = base.join(format!("mixed{index}of2"));
            generate(nets, None, &d, &mixed, 5, Shard { index, count: 2 }, |_| {}).unwrap();
            d
        })
        .collect();
    motionkit_data::sumo::merge_shards(&dirs, &base.join("mixed_merged")).unwrap();
    for f in ["train.jsonl", "val.jsonl", "test.jsonl", "maps/small.json", "dataset.toml"] {
        assert!(
            std::fs::read(dir.join(f)).unwrap()
                == std::fs::read(base.join("mixed_merged").join(f)).unwrap(),
            "{f} of the merged densities differs from one run"
        );
    }
    // a generated network is made once, with the network's seed: both densities' scenes lie
    // on the one saved map (random networks differ by seed)
    let rand = base.join("mixed_rand");
    let spec = vec!["netgenerate:rand".to_string()];
    generate(&spec, None, &rand, &mixed, 5, Shard::WHOLE, |_| {}).unwrap();
    let map = motionkit_data::traffic::TrafficDataset::open(&rand).unwrap();
    let raster = &map.map("netgenerate_rand").unwrap().raster;
    for tag in ["_tp2_", "_tp0p5_"] {
        let (mut on, mut all) = (0, 0);
        for sc in
            read_scenes(&rand.join("train.jsonl")).unwrap().iter().filter(|s| s.id.contains(tag))
        {
            for v in &sc.vehicles {
                all += 1;
                on += raster.drivable([v.states[0][0], v.states[0][1]]) as usize;
            }
        }
        assert!(all > 0 && on as f64 / all as f64 > 0.97, "{tag}: {on}/{all} on the saved map");
    }
    // a route file fixes the traffic, so it takes one period; a period twice is refused
    let routes = base.join("routes.xml");
    let e = generate(nets, Some(&routes), &base.join("r"), &mixed, 5, Shard::WHOLE, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("one trip period"), "{e}");
    let twice = SumoConfig { trip_periods: vec![2.0, 2.0], ..cfg.clone() };
    let e = generate(nets, None, &base.join("t"), &twice, 5, Shard::WHOLE, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("listed twice"), "{e}");
}

#[test]
fn dataset_configs_name_one_trip_period_or_several() {
    let base = toml::to_string(&SumoConfig::default()).unwrap();
    assert!(base.contains("trip_periods = [2.0]"), "{base}");
    let old = base.replace("trip_periods = [2.0]", "trip_period = 1.5");
    let read: SumoConfig = toml::from_str(&old).unwrap();
    assert_eq!(read.trip_periods, vec![1.5]);
    let cfg = SumoConfig { trip_periods: vec![1.0, 1.5], ..Default::default() };
    assert_eq!(toml::from_str::<SumoConfig>(&toml::to_string(&cfg).unwrap()).unwrap(), cfg);
    assert_eq!(cfg.scene_id_prefix("acosta", 1), "acosta_tp1p5");
    assert_eq!(SumoConfig::default().scene_id_prefix("acosta", 0), "acosta");
    for bad in [vec![], vec![0.0], vec![f64::NAN], vec![1.0, 1.0]] {
        assert!(
            SumoConfig { trip_periods: bad.clone(), ..cfg.clone() }.check_trip_periods().is_err(),
            "{bad:?}"
        );
    }
}
