//! The traffic model, training with resume, the attack pipeline and its outputs, end to end on
//! the committed sample with a tiny model.

use std::path::{Path, PathBuf};

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::{cpu, tensor, to_vec};
use motionkit_core::progress::Silent;
use motionkit_data::roadnet::{Edge, Lane, MapRaster, RoadNet};
use motionkit_data::traffic::TrafficDataset;
use motionkit_geometry::Se2;
use motionkit_strive::attack::AttackConfig;
use motionkit_strive::collision::{env_penalty, env_targets};
use motionkit_strive::config::Preset;
use motionkit_strive::generate::{Method, Selection, generate};
use motionkit_strive::planner::PlannerSpec;
use motionkit_strive::scenario::Status;
use motionkit_strive::train::{default_options, train};
use motionkit_strive::{StriveConfig, load_model};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample")
}

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk_strive_{name}"))
}

#[test]
fn env_penalty_pushes_a_box_back_onto_the_road() {
    // one lane along y = 0, 3.2 m wide: drivable for |y| < 1.6
    let net = RoadNet {
        name: "l".into(),
        lanes: vec![Lane {
            id: "a_0".into(),
            edge: "a".into(),
            index: 0,
            internal: false,
            width: 3.2,
            speed: 10.0,
            cars: true,
            shape: vec![[-50.0, 0.0], [50.0, 0.0]],
            succ: vec![],
        }],
        edges: vec![Edge {
            id: "a".into(),
            from: "x".into(),
            to: "y".into(),
            internal: false,
            lanes: vec![0],
        }],
        junctions: vec![],
    };
    let r = MapRaster::from_net(&net, 4.0, 5.0);
    let dev = cpu().autodiff();
    // a car half off the road to the left (centre at y = 1.5), another fully on it
    let traj = vec![0.0, 1.5, 1.0, 0.0, 10.0, 0.0, 1.0, 0.0];
    let lw = vec![4.5, 1.8, 4.5, 1.8];
    let tg = env_targets(&traj, [1, 2, 1], &[Se2::new(0.0, 0.0, 0.0)], &[&r], &lw, &[1.0, 1.0]);
    assert_eq!(tg.partial, vec![1.0, 0.0]);
    assert!(tg.points[1] > 1.6, "collision point on the off-road side: {:?}", tg.points);
    let pos = tensor(vec![0.0, 1.5, 10.0, 0.0], [1, 2, 1, 2], &dev).require_grad();
    let pen = env_penalty(pos.clone(), tensor(lw, [1, 2, 2], &dev), &tg, &dev);
    let v = to_vec(pen.clone());
    assert!(v[0] > 0.0 && v[1] == 0.0, "{v:?}");
    let g = to_vec(pos.grad(&pen.sum().backward()).unwrap());
    // descending the gradient moves the centre towards the road (-y), along x nothing
    assert!(g[1] > 0.0 && g[0].abs() < 1e-6 && g[3] == 0.0, "{g:?}");
}

#[test]
fn tiny_model_trains_resumes_exactly_and_attacks() {
    let dev = cpu();
    let cfg = StriveConfig::preset(Preset::Tiny);
    let opts = motionkit_core::train::runner::RunOptions {
        steps: 4,
        batch: 2,
        lr: 1e-3,
        seed: 3,
        val_every: 2,
        ckpt_every: 2,
        ..default_options()
    };
    let a = tmp("a");
    let r = train(&sample(), cfg.clone(), opts.clone(), &a, false, &dev, &mut Silent).unwrap();
    assert_eq!(r.state.step, 4);
    assert!(r.state.history.iter().all(|h| h.get("val_loss").is_some_and(f64::is_finite)));
    assert!(a.join("model.safetensors").exists() && a.join("loss.csv").exists());
    // resume: 2 steps, then 2 more, equals 4 straight
    let b = tmp("b");
    train(
        &sample(),
        cfg.clone(),
        motionkit_core::train::runner::RunOptions { steps: 2, ..opts.clone() },
        &b,
        false,
        &dev,
        &mut Silent,
    )
    .unwrap();
    let e = train(&sample(), cfg.clone(), opts.clone(), &b, false, &dev, &mut Silent)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
    train(&sample(), cfg.clone(), opts.clone(), &b, true, &dev, &mut Silent).unwrap();
    let wa =
        motionkit_core::checkpoint::read_weights(&a.join("model.safetensors")).unwrap().tensors;
    let wb =
        motionkit_core::checkpoint::read_weights(&b.join("model.safetensors")).unwrap().tensors;
    assert_eq!(wa.len(), wb.len());
    for (k, (sa, va)) in &wa {
        let (sb, vb) = &wb[k];
        assert!(sa == sb && va == vb, "resumed weights differ in {k}");
    }
    // a checkpoint whose config does not match its weights is a clear error
    let c = tmp("c");
    std::fs::create_dir_all(&c).unwrap();
    std::fs::copy(a.join("model.safetensors"), c.join("model.safetensors")).unwrap();
    let small = toml::to_string(&StriveConfig::preset(Preset::Small)).unwrap();
    std::fs::write(c.join("config.toml"), small).unwrap();
    let e = load_model(&c, &dev).err().unwrap().to_string();
    assert!(e.contains("model.safetensors") && e.contains("shape"), "{e}");

    // attack: a handful of iterations on 2 scenes against each planner kind
    let (model, mcfg) = load_model(&a, &dev.clone().autodiff()).unwrap();
    let ds = TrafficDataset::open(&sample()).unwrap();
    // every scene with a vehicle in front passes the feasibility test, so the pipeline runs
    let attack_cfg = AttackConfig { feasibility_radius: 1e6, ..AttackConfig::scaled(0.02) };
    let runs: Vec<(&str, Method, PlannerSpec)> = [
        ("rule", Method::Strive),
        ("replay", Method::Strive),
        ("replay", Method::Bicycle),
        ("rule", Method::Bicycle),
    ]
    .into_iter()
    .map(|(s, m)| (s, m, PlannerSpec::parse(s).unwrap()))
    .collect();
    let crashing = PlannerSpec::Exec { cmd: "echo broken >&2; exit 1".into(), timeout_s: 5.0 };
    let replay = PlannerSpec::parse("replay").unwrap();
    let job = |spec| motionkit_strive::attack::Job {
        model: &model,
        cfg: &mcfg,
        attack_cfg: &attack_cfg,
        ds: &ds,
        spec,
        device: &dev,
    };
    for (spec, method, planner) in &runs {
        let (spec, method) = (*spec, *method);
        let out = tmp(&format!("att_{spec}_{method:?}"));
        let selection = |seed| Selection {
            split: "test".into(),
            method,
            scenes: 2,
            batch: 2,
            seed,
            fail_fast: false,
            resume: false,
            shard: motionkit_base::Shard::WHOLE,
        };
        let s = generate(job(planner), &selection(1), &out, &mut Silent).unwrap();
        assert_eq!(s.rows.len(), 2);
        assert!(
            s.rows.iter().any(|r| r.status != Status::Filtered),
            "{spec}: every scene was filtered"
        );
        for r in &s.rows {
            assert!(
                [Status::Collision, Status::NoCollision, Status::Filtered].contains(&r.status),
                "{}",
                r.status
            );
            let j: serde_json::Value = serde_json::from_slice(
                &std::fs::read(out.join("scenarios").join(format!("{}.json", r.id))).unwrap(),
            )
            .unwrap();
            for k in [
                "N",
                "dt",
                "map",
                "lw",
                "sem",
                "past",
                "fut_init",
                "fut_adv",
                "fut_internal_ego",
                "fut_sol",
                "attack_agt",
                "attack_t",
                "z_adv",
                "z_sol",
                "z_prior",
                "planner_offroad",
            ] {
                assert!(j.get(k).is_some(), "{spec}: field {k} missing");
            }
            assert_eq!(j["past"][0].as_array().unwrap().len(), 4);
            assert_eq!(j["fut_init"][0].as_array().unwrap().len(), 12);
            let png = image::open(out.join("img").join(format!("{}.png", r.id))).unwrap();
            assert!(png.width() >= 420);
        }
        let page = std::fs::read_to_string(out.join("index.html")).unwrap();
        assert!(page.contains("Collision clusters"));
        for r in &s.rows {
            assert!(
                page.contains(&format!("img/{}.png", r.id)),
                "{spec}: {} not on the page",
                r.id
            );
        }
        assert!(s.complete && s.planned.len() == 2 && s.partial_note().is_none());
        assert!(image::open(out.join("clusters.png")).is_ok());
        // never overwrites a finished run
        let e = generate(job(planner), &selection(1), &out, &mut Silent).err().unwrap().to_string();
        assert!(e.contains("already holds") && e.contains("--resume"), "{e}");
    }
    // a crashing external planner fails its scenarios with the reason; the run still finishes
    let out = tmp("att_exec");
    let strive_selection = |seed| Selection {
        split: "test".into(),
        method: Method::Strive,
        scenes: 2,
        batch: 2,
        seed,
        fail_fast: false,
        resume: false,
        shard: motionkit_base::Shard::WHOLE,
    };
    let s = generate(job(&crashing), &strive_selection(1), &out, &mut Silent).unwrap();
    assert!(s.rows.iter().any(|r| r.status != Status::Filtered));
    for r in s.rows.iter().filter(|r| r.status != Status::Filtered) {
        assert_eq!(r.status, Status::Failed);
        assert!(r.reason.as_ref().unwrap().contains("broken"), "{:?}", r.reason);
    }
    assert!(out.join("summary.json").exists());
    assert_eq!(s.failure_causes(), vec![("the planner crashed", s.attempted())]);
    // with --fail-fast the run stops with the first failure, naming it
    let e = generate(
        job(&crashing),
        &Selection { fail_fast: true, ..strive_selection(1) },
        &tmp("att_fail_fast"),
        &mut Silent,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("--fail-fast") && e.contains("broken") && e.contains("exit status 1"),
        "{e}"
    );
    // a planner program that does not exist is found before any optimization
    let missing = PlannerSpec::Exec { cmd: "no_such_planner_xyz --fast".into(), timeout_s: 5.0 };
    let e = generate(job(&missing), &strive_selection(1), &tmp("att_missing"), &mut Silent)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("`no_such_planner_xyz` is not a command"), "{e}");
    // the same seed gives the same scenarios
    let o1 = tmp("det1");
    let o2 = tmp("det2");
    for o in [&o1, &o2] {
        generate(job(&replay), &strive_selection(9), o, &mut Silent).unwrap();
    }
    let ids: Vec<_> =
        std::fs::read_dir(o1.join("scenarios")).unwrap().map(|e| e.unwrap().file_name()).collect();
    for id in ids {
        let strip = |p: PathBuf| {
            let mut v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        };
        assert_eq!(strip(o1.join("scenarios").join(&id)), strip(o2.join("scenarios").join(&id)));
    }
    // a scene's attack does not depend on its batch: scenes leave the batch as they stop, and
    // the rest go on in a batch built on exactly them
    let (batched, single, subset) = (tmp("det_batched"), tmp("det_single"), tmp("det_subset"));
    for (o, scenes, batch) in [(&batched, 6, 6), (&single, 6, 1), (&subset, 2, 2)] {
        let selection = Selection { scenes, batch, ..strive_selection(1) };
        generate(job(&replay), &selection, o, &mut Silent).unwrap();
    }
    assert!(same_per_scene(&batched, &single) == 6 && same_per_scene(&batched, &subset) == 2);
    // with the real feasibility test, which filters scenes: the same scenes are filtered in a
    // batch of 6, one by one and in a run of 2 (the first 2 of the same shuffle)
    let filtering = AttackConfig::scaled(0.02);
    let job_filtering = motionkit_strive::attack::Job { attack_cfg: &filtering, ..job(&replay) };
    let (batched, single, subset) = (tmp("feas_batched"), tmp("feas_single"), tmp("feas_subset"));
    for (o, scenes, batch) in [(&batched, 6, 6), (&single, 6, 1), (&subset, 2, 2)] {
        let selection = Selection { scenes, batch, ..strive_selection(1) };
        let summary = generate(job_filtering, &selection, o, &mut Silent).unwrap();
        if batch == 6 {
            let filtered = summary.rows.iter().filter(|r| r.status == Status::Filtered).count();
            assert!((1..6).contains(&filtered), "{filtered} of 6 filtered: nothing to compare");
        }
    }
    assert!(same_per_scene(&batched, &single) == 6 && same_per_scene(&batched, &subset) == 2);
    resume_gives_the_files_of_an_uninterrupted_run(|| job(&replay), strive_selection(1));
    shards_merge_into_the_files_of_one_run(|| job(&replay), strive_selection(1));
}

fn shards_merge_into_the_files_of_one_run<'a>(
    job: impl Fn() -> motionkit_strive::attack::Job<'a>,
    selection: Selection,
) {
    use motionkit_base::Shard;
    use motionkit_strive::generate::merge_shards;
    let whole = tmp("shard_whole");
    let five = Selection { scenes: 5, batch: 2, ..selection };
    generate(job(), &five, &whole, &mut Silent).unwrap();
    let reference = run_files(&whole);
    for count in 1..=3 {
        let scratch: Vec<ScratchPath> = (0..count)
            .map(|index| {
                let dir = tmp(&format!("shard_{index}_of_{count}"));
                let shard = Shard { index, count };
                let s = generate(job(), &Selection { shard, ..five.clone() }, &dir, &mut Silent)
                    .unwrap();
                // batches of 2: [0 1] [2 3] [4]
                let batches: Vec<Vec<usize>> = vec![vec![0, 1], vec![2, 3], vec![4]];
                assert_eq!(s.rows.len(), shard.select(batches).concat().len());
                dir
            })
            .collect();
        let dirs: Vec<PathBuf> = scratch.iter().map(|d| d.to_path_buf()).collect();
        let merged = tmp(&format!("shard_merged_{count}"));
        // any order of the shard directories
        let reversed: Vec<PathBuf> = dirs.iter().rev().cloned().collect();
        let s = merge_shards(&reversed, &merged).unwrap();
        assert!(s.complete && s.shard.is_none() && s.rows.len() == 5);
        let files = run_files(&merged);
        assert_eq!(files.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
        for (name, bytes) in &reference {
            assert!(
                bytes == &files[name],
                "{name} differs between {count} merged shards and one run"
            );
        }
        if count == 3 {
            // a missing shard, a shard given twice, a run that is no shard of this one
            let e = merge_shards(&dirs[..2], &tmp("shard_bad")).unwrap_err().to_string();
            assert!(e.contains("shard 2/3 is missing"), "{e}");
            let twice = vec![dirs[0].clone(), dirs[1].clone(), dirs[1].clone()];
            let e = merge_shards(&twice, &tmp("shard_bad")).unwrap_err().to_string();
            assert!(e.contains("shard 1/3 is also given"), "{e}");
            let e = merge_shards(&[dirs[0].clone(), whole.to_path_buf()], &tmp("shard_bad"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("another run"), "{e}");
            let e = merge_shards(&dirs, &merged).unwrap_err().to_string();
            assert!(e.contains("already holds"), "{e}");
        }
    }
}

/// Check that every scene of run `b` has the result it has in run `a` (statuses and attackers
/// equal, latents and solutions within float tolerance); returns how many scenes were compared.
fn same_per_scene(a: &Path, b: &Path) -> usize {
    let read = |o: &Path, id: &std::ffi::OsStr| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(o.join("scenarios").join(id)).unwrap()).unwrap()
    };
    let flat = |v: &serde_json::Value| -> Vec<f64> {
        serde_json::to_string(v)
            .unwrap()
            .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e'))
            .filter_map(|t| t.parse().ok())
            .collect()
    };
    let mut compared = 0;
    for e in std::fs::read_dir(b.join("scenarios")).unwrap() {
        let id = e.unwrap().file_name();
        let (x, y) = (read(a, &id), read(b, &id));
        for k in ["attack_agt", "attack_t", "status", "reason"] {
            assert_eq!(x.get(k), y.get(k), "{id:?}: {k} differs between {a:?} and {b:?}");
        }
        for key in ["z_adv", "z_sol", "fut_sol"] {
            let (zx, zy) = (flat(&x[key]), flat(&y[key]));
            assert_eq!(zx.len(), zy.len(), "{id:?}: {key}");
            let worst = zx.iter().zip(&zy).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-3, "{id:?}: {key} differs by {worst} between {a:?} and {b:?}");
        }
        compared += 1;
    }
    compared
}

/// Stops a run by panicking after `.0` batches have been written (an interruption at a batch
/// boundary; a kill inside a batch loses only that batch, whose files are rewritten).
struct StopAfterBatches(usize);

impl motionkit_core::progress::Progress for StopAfterBatches {
    fn start(&mut self, _: &str, _: u64) {}
    fn inc(&mut self, _: u64) {}
    fn message(&mut self, msg: &str) {
        if msg.ends_with(" scenarios") && msg.contains(" / ") {
            self.0 -= 1;
            assert!(self.0 > 0, "interrupted (on purpose, by the test)");
        }
    }
}

/// Every file under `dir` (relative path, contents), JSON with its timings removed.
fn run_files(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.remove("seconds");
                m.remove("seconds_total");
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut files = std::collections::BTreeMap::new();
    for sub in ["", "scenarios", "img"] {
        for e in std::fs::read_dir(dir.join(sub)).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                continue;
            }
            let mut bytes = std::fs::read(&path).unwrap();
            if path.extension().is_some_and(|x| x == "json") {
                let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                strip(&mut v);
                bytes = serde_json::to_vec(&v).unwrap();
            }
            files.insert(path.strip_prefix(dir).unwrap().display().to_string(), bytes);
        }
    }
    files
}

fn resume_gives_the_files_of_an_uninterrupted_run<'a>(
    job: impl Fn() -> motionkit_strive::attack::Job<'a>,
    selection: Selection,
) {
    let (whole, parts) = (tmp("resume_whole"), tmp("resume_parts"));
    let five = Selection { scenes: 5, batch: 2, ..selection };
    generate(job(), &five, &whole, &mut Silent).unwrap();
    // interrupted after its first batch of 2
    let interrupted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        generate(job(), &five, &parts, &mut StopAfterBatches(1))
    }));
    assert!(interrupted.is_err());
    let partial = motionkit_strive::report::Run::load(&parts).unwrap();
    assert!(!partial.summary.complete);
    assert_eq!((partial.summary.rows.len(), partial.scenarios.len()), (2, 2));
    let note = partial.summary.partial_note().unwrap();
    assert!(note.contains("2 of 5"), "{note}");
    let page = std::fs::read_to_string(parts.join("index.html")).unwrap();
    assert!(page.contains("2 of 5 scenes finished"), "the partial page says so");
    // report tables work on the partial run
    assert!(!motionkit_strive::report::table41(&partial).is_empty());
    // without --resume the directory is refused; --resume with other settings too
    let e = generate(job(), &five, &parts, &mut Silent).err().unwrap().to_string();
    assert!(e.contains("already holds") && e.contains("--resume"), "{e}");
    let other = Selection { seed: 2, resume: true, ..five.clone() };
    let e = generate(job(), &other, &parts, &mut Silent).err().unwrap().to_string();
    assert!(e.contains("summary.json") && e.contains("`seed` is `1`"), "{e}");
    let nothing = tmp("resume_nothing");
    let e = generate(job(), &Selection { resume: true, ..five.clone() }, &nothing, &mut Silent)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nothing to resume"), "{e}");
    // a second interruption, after one more batch, then the rest
    let resumed = Selection { resume: true, ..five };
    let again = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        generate(job(), &resumed, &parts, &mut StopAfterBatches(1))
    }));
    assert!(again.is_err());
    assert_eq!(motionkit_strive::report::Run::load(&parts).unwrap().summary.rows.len(), 4);
    let s = generate(job(), &resumed, &parts, &mut Silent).unwrap();
    assert!(s.complete && s.rows.len() == 5);
    let (a, b) = (run_files(&whole), run_files(&parts));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (name, bytes) in &a {
        assert!(bytes == &b[name], "{name} differs between the resumed and the uninterrupted run");
    }
    // resuming a complete run changes nothing
    let s2 = generate(job(), &resumed, &parts, &mut Silent).unwrap();
    assert_eq!(s2.rows, s.rows);
}
