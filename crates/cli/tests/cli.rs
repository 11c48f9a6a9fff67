//! The binary as a user runs it: exit codes, one-line errors naming the file/field/option, and a
//! tiny end-to-end data -> train -> sample run.

use motionkit_base::fs::ScratchPath;
use std::path::{Path, PathBuf};
use std::process::Command;

fn mk() -> Command {
    Command::new(env!("CARGO_BIN_EXE_motionkit"))
}

fn run(args: &[&str]) -> (i32, String, String) {
    let o = mk().args(args).arg("-q").output().expect("run motionkit");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk-cli-{name}"))
}

fn one_line_error(stderr: &str) {
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("backtrace"), "{stderr}");
}

#[test]
fn help_doctor_and_usage_errors() {
    let (c, out, _) = run(&["--help"]);
    assert_eq!(c, 0);
    for w in ["demo", "doctor", "trace", "--seed", "--threads"] {
        assert!(out.contains(w), "--help mentions {w}");
    }
    let (c, out, _) = run(&["trace", "sample", "--help"]);
    assert_eq!(c, 0);
    assert!(out.contains("--guide") && out.contains("waypoint"));
    let (c, out, _) = run(&["doctor"]);
    assert_eq!(c, 0, "{out}");
    assert!(out.contains("backend: flex") && out.trim_end().ends_with("ok"));
    let (c, _, err) = run(&["frobnicate"]);
    assert_eq!(c, 2, "{err}");
    let (c, _, err) = run(&["--backend", "tpu", "doctor"]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--backend") && err.contains("tpu"));
}

fn tiny_checkpoint(root: &Path) -> PathBuf {
    let data = root.join("data");
    let (c, _, err) = run(&[
        "--seed",
        "3",
        "trace",
        "data",
        "orca",
        "--out",
        data.to_str().unwrap(),
        "--scenes",
        "10",
    ]);
    assert_eq!(c, 0, "{err}");
    // a second generation into the same directory is refused
    let (c, _, err) =
        run(&["trace", "data", "orca", "--out", data.to_str().unwrap(), "--scenes", "10"]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("already holds a dataset"), "{err}");
    let ck = root.join("ck");
    let (c, out, err) = run(&[
        "trace",
        "train",
        "--data",
        data.to_str().unwrap(),
        "--config",
        "tiny",
        "--steps",
        "2",
        "--batch",
        "4",
        "--out",
        ck.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{out}{err}");
    assert!(ck.join("model.safetensors").is_file() && ck.join("loss.csv").is_file());
    ck
}

#[test]
fn end_to_end_and_bad_input() {
    let root = tmp("e2e");
    let ck = tiny_checkpoint(&root);
    let scene = std::fs::read_dir(root.join("data/test"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "json"))
        .unwrap();
    let out = root.join("s");
    let (c, so, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        ck.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--samples",
        "3",
        "--steps",
        "3",
        "--guide",
        "waypoint,agent,obstacle",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{so}{err}");
    let png = image::open(out.join("scene.png")).unwrap();
    assert_eq!((png.width(), png.height()), (640, 640));
    let plans: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("plans.json")).unwrap()).unwrap();
    assert_eq!(plans["world"][0].as_array().unwrap().len(), 3);
    // under agent guidance `--selection scene` keeps one sample index for the whole scene
    let shared = root.join("s_shared");
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        ck.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--samples",
        "4",
        "--steps",
        "2",
        "--guide",
        "waypoint,agent",
        "--selection",
        "scene",
        "--out",
        shared.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{err}");
    let shared: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shared.join("plans.json")).unwrap()).unwrap();
    let chosen = shared["chosen"].as_array().unwrap();
    assert!(chosen.len() >= 2 && chosen.iter().all(|c| c == &chosen[0]), "{chosen:?}");
    // waypoint guidance late in the scene: no pedestrian has a position 4 s ahead, and the
    // error names them; a --goal serves one, and the error names the others
    let ids: Vec<u64> =
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&scene).unwrap())
            .unwrap()["agents"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| {
                let (first, len) =
                    (a["first_frame"].as_u64().unwrap(), a["xy"].as_array().unwrap().len() as u64);
                first + 30 <= 80 && first + len > 80
            })
            .map(|a| a["id"].as_u64().unwrap())
            .collect();
    assert!(ids.len() >= 2, "{ids:?}");
    let late = |goal: Option<String>| {
        let mut args: Vec<String> = ["trace", "sample", "--ckpt", ck.to_str().unwrap(), "--scene"]
            .map(String::from)
            .to_vec();
        args.extend([scene.display().to_string(), "--t".into(), "80".into(), "--guide".into()]);
        args.extend(["waypoint".into(), "--out".into(), out.display().to_string()]);
        args.extend(goal.map(|g| vec!["--goal".to_string(), g]).unwrap_or_default());
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        run(&refs)
    };
    let (c, _, err) = late(None);
    assert_eq!(c, 1, "{err}");
    one_line_error(&err);
    let listed = ids.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    assert!(err.contains(&format!("pedestrians {listed} of")), "{err}");
    let (c, _, err) = late(Some(format!("{}=1,2", ids[0])));
    assert_eq!(c, 1, "{err}");
    assert!(
        !err.contains(&format!("pedestrians {listed}")) && err.contains(&ids[1].to_string()),
        "{err}"
    );
    // unknown guidance name
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        ck.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--guide",
        "waypiont",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--guide") && err.contains("waypiont"), "{err}");
    // malformed scene file
    let bad = root.join("bad.json");
    std::fs::write(&bad, "{\"name\": \"x\", \"dt\": 0.1, \"frames\": 3, \"agents\": [{\"id\": 0, \"radius\": 0.4, \"first_frame\": 0, \"xy\": [[0, 1], [\"nan\", 2]]}]}").unwrap();
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        ck.to_str().unwrap(),
        "--scene",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("bad.json"), "{err}");
    // a checkpoint whose weights do not match its config
    let other = root.join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(ck.join("model.safetensors"), other.join("model.safetensors")).unwrap();
    let cfg = std::fs::read_to_string(ck.join("config.toml"))
        .unwrap()
        .replace("unet_widths = [\n    16,\n    16,\n]", "unet_widths = [\n    16,\n    32,\n]");
    std::fs::write(other.join("config.toml"), cfg).unwrap();
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        other.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("model.safetensors") && err.contains("shape"), "{err}");
    // missing checkpoint directory
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        "/nonexistent/ck",
        "--scene",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("/nonexistent/ck"), "{err}");
    // training into an existing run without --resume
    let data = root.join("data");
    let (c, _, err) = run(&[
        "trace",
        "train",
        "--data",
        data.to_str().unwrap(),
        "--config",
        "tiny",
        "--steps",
        "2",
        "--out",
        ck.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--resume"), "{err}");
    // ETH/UCY import error names the line
    let eth = root.join("eth.txt");
    std::fs::write(&eth, "0 1 1.0 2.0\n10 1 1.5\n").unwrap();
    let eth_out = root.join("eth");
    let ethucy = |fps: &str| {
        run(&[
            "trace",
            "data",
            "ethucy",
            eth.to_str().unwrap(),
            "--fps",
            fps,
            "--out",
            eth_out.to_str().unwrap(),
        ])
    };
    let (c, _, err) = ethucy("25");
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("eth.txt") && err.contains("line 2"), "{err}");
    // a negative value after a flag and a space reaches the reader as itself
    let (c, _, err) = ethucy("-10");
    assert_eq!(c, 1);
    assert!(err.contains("--fps") && err.contains("found -10"), "{err}");
    // the other formats, through `trace data import`: trajnet++ imports; SDD needs its scale
    let tn = root.join("t.ndjson");
    let rows: String = (0..31)
        .map(|k| {
            format!(
                "{{\"track\": {{\"f\": {}, \"p\": 4, \"x\": {}, \"y\": 0}}}}\n",
                10 * k,
                0.5 * k as f64
            )
        })
        .collect();
    std::fs::write(&tn, rows).unwrap();
    let import = |file: &Path, format: &str| {
        let (f, o) = (file.to_str().unwrap(), eth_out.to_str().unwrap());
        run(&["trace", "data", "import", f, "--format", format, "--fps", "25", "--out", o])
    };
    let (c, out, err) = import(&tn, "trajnet");
    assert_eq!(c, 0, "{err}");
    assert!(out.contains("1 tracks") && out.contains("median speed 1.25"), "{out}");
    let (c, _, err) = import(&tn, "sdd");
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--metres-per-pixel"), "{err}");
    // obstacles without a raster: a wall given as WKT becomes the imported scene's map, and
    // obstacle guidance, which needs a map, samples on it
    let walls = root.join("walls.wkt");
    std::fs::write(&walls, "LINESTRING (1.2 -2, 1.2 2)\nPOLYGON ((-3 1, -1 1, -1 2, -3 2))\n")
        .unwrap();
    let with_map = root.join("eth_map");
    let (c, out, err) = run(&[
        "trace",
        "data",
        "import",
        tn.to_str().unwrap(),
        "--format",
        "trajnet",
        "--fps",
        "25",
        "--obstacles",
        walls.to_str().unwrap(),
        "--out",
        with_map.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{err}");
    assert!(out.contains("2 obstacles rasterized"), "{out}");
    let imported = with_map.join("t.json");
    let scene = motionkit_data::Scene::load(&imported).unwrap();
    assert!(scene.map.as_ref().is_some_and(|m| m.blocked([1.2, 0.0]) && !m.blocked([0.0, 0.0])));
    let (c, _, err) = run(&[
        "trace",
        "sample",
        "--ckpt",
        ck.to_str().unwrap(),
        "--scene",
        imported.to_str().unwrap(),
        "--t",
        "30",
        "--samples",
        "2",
        "--steps",
        "2",
        "--guide",
        "obstacle",
        "--out",
        root.join("s_map").to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "obstacle guidance on the imported map: {err}");
    // trace eval on any directory of scenes: the imported, mapless one has no obstacle rows
    let eval_out = root.join("eval_any");
    let (c, _, err) = run(&[
        "trace",
        "eval",
        "--ckpt",
        ck.to_str().unwrap(),
        "--vae",
        "none",
        "--data",
        eth_out.to_str().unwrap(),
        "--samples",
        "2",
        "--steps",
        "2",
        "--out",
        eval_out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{err}");
    assert!(err.contains("rows obstacle, all skipped") && err.contains("no map"), "{err}");
    let md = std::fs::read_to_string(eval_out.join("table51.md")).unwrap();
    assert!(md.contains("| agent | trace |") && md.contains("| waypoint | trace |"), "{md}");
    assert!(!md.contains("| obstacle |") && md.contains("skipped: scenes without a map"), "{md}");
    // the forecasting protocol on the same imported scenes, the same checkpoint compared beside
    let forecast_out = root.join("forecast");
    let compare = format!("again={}", ck.display());
    let forecast = |compare: &str| {
        run(&[
            "-q",
            "trace",
            "forecast",
            "--ckpt",
            ck.to_str().unwrap(),
            "--compare",
            compare,
            "--vae",
            "none",
            "--data",
            eth_out.to_str().unwrap(),
            "--samples",
            "2",
            "--steps",
            "2",
            "--out",
            forecast_out.to_str().unwrap(),
        ])
    };
    let (c, _, err) = forecast(&compare);
    assert_eq!(c, 0, "{err}");
    let rows: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(forecast_out.join("table_forecast.json")).unwrap(),
    )
    .unwrap();
    let methods: Vec<&str> = (0..8).map(|k| rows[k]["method"].as_str().unwrap()).collect();
    let one = ["recorded", "constant_velocity", "trace", "trace:again"];
    assert_eq!(methods, [one, one].concat());
    assert_eq!(rows[0]["protocol"], "8/12 @ 2.5 Hz");
    assert_eq!(rows[4]["protocol"], "thesis 3.0/5.2 s @ 10 Hz");
    // the imported pedestrian walks straight at constant speed
    assert!(rows[1]["min_ade"].as_f64().unwrap() < 1e-6, "{}", rows[1]);
    assert!(rows[1]["windows"].as_u64().unwrap() >= 1);
    assert_eq!(rows[2]["min_ade"], rows[3]["min_ade"], "one checkpoint, the same seeded windows");
    let (c, _, err) = forecast("again");
    assert_eq!(c, 2);
    assert!(err.contains("LABEL=DIR"), "{err}");
    // two and three shards merge into the table of the whole run, byte for byte (with three,
    // the thesis protocol's one window leaves shards empty)
    for count in [2, 3] {
        let dirs: Vec<PathBuf> =
            (0..count).map(|i| root.join(format!("forecast-{i}of{count}"))).collect();
        for (i, d) in dirs.iter().enumerate() {
            let shard = format!("{i}/{count}");
            let (c, out, err) = run(&[
                "-q",
                "trace",
                "forecast",
                "--ckpt",
                ck.to_str().unwrap(),
                "--compare",
                &compare,
                "--vae",
                "none",
                "--data",
                eth_out.to_str().unwrap(),
                "--samples",
                "2",
                "--steps",
                "2",
                "--shard",
                &shard,
                "--out",
                d.to_str().unwrap(),
            ]);
            assert_eq!(c, 0, "{err}");
            assert!(out.contains(&format!("shard {shard}:")), "{out}");
        }
        let merged = root.join(format!("forecast-merged{count}"));
        let mut args = vec!["merge".to_string(), "--out".into(), merged.display().to_string()];
        args.push("--from".into());
        args.extend(dirs.iter().rev().map(|d| d.display().to_string()));
        let (c, _, err) = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert_eq!(c, 0, "{err}");
        for f in ["table_forecast.md", "table_forecast.json", "talliesforecast.json"] {
            let (a, b) = (std::fs::read(forecast_out.join(f)), std::fs::read(merged.join(f)));
            assert!(
                a.unwrap() == b.unwrap(),
                "{f} differs between {count} merged shards and one run"
            );
        }
    }
    // zero samples or steps are errors, not clamped
    for (flag, what) in [("--samples", "sample"), ("--steps", "denoising step")] {
        let (c, _, err) = run(&[
            "trace",
            "sample",
            "--scene",
            eth.to_str().unwrap(),
            "--guide",
            "obstacle",
            flag,
            "0",
            "--out",
            root.join("s0").to_str().unwrap(),
        ]);
        assert_eq!(c, 1, "{flag} 0");
        assert!(err.contains(flag) && err.contains(what), "{err}");
    }
}

#[test]
fn strive_commands_explain_themselves_and_fail_clearly() {
    let (c, out, _) = run(&["strive", "--help"]);
    assert_eq!(c, 0);
    for w in ["data", "train", "eval-model", "attack", "report", "tune", "bench", "show", "export"]
    {
        assert!(out.contains(w), "strive --help mentions {w}");
    }
    let (c, out, _) = run(&["strive", "attack", "--help"]);
    assert_eq!(c, 0);
    assert!(out.contains("exec:COMMAND") && out.contains("--scenes"));
    // bad planner spec, missing network, missing checkpoint, a file that is not a traffic dataset
    let out_dir = tmp("strive-bad");
    let o = out_dir.display().to_string();
    let (c, _, err) = run(&["strive", "attack", "--planner", "magic", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("unknown planner `magic`"), "{err}");
    // exec: without a command is a command-line mistake; a missing program is found at once
    let (c, _, err) = run(&["strive", "attack", "--planner", "exec:", "--out", &o]);
    assert_eq!(c, 2, "{err}");
    assert!(err.contains("exec: needs a command"), "{err}");
    let (c, _, err) =
        run(&["strive", "attack", "--planner", "exec:no_such_planner_xyz", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("`no_such_planner_xyz` is not a command"), "{err}");
    // a run in which every feasible scene's planner crashes exits non-zero, saying why
    let crash_out = out_dir.join("crash").display().to_string();
    let (c, out, err) = run(&[
        "strive",
        "attack",
        "--planner",
        "exec:exit 3",
        "--scenes",
        "3",
        "--iters",
        "0.02",
        "--out",
        &crash_out,
    ]);
    assert_eq!(c, 1, "{out}{err}");
    one_line_error(&err);
    assert!(err.contains("no scene could be run") && err.contains("the planner crashed"), "{err}");
    assert!(
        out.contains("failed: planner `exit 3` exited or closed its output with exit status 3"),
        "{out}"
    );
    let (c, _, err) =
        run(&["strive", "data", "sumo", "--net", "/nonexistent/x.net.xml", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("/nonexistent/x.net.xml"), "{err}");
    // a trip period twice would repeat its scenes: refused before anything is simulated
    let (c, _, err) = run(&[
        "strive",
        "data",
        "sumo",
        "--net",
        "acosta",
        "--trip-period",
        "1",
        "--trip-period",
        "1",
        "--out",
        &o,
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--trip-period: trip period 1 is listed twice"), "{err}");
    let (c, _, err) = run(&["strive", "attack", "--ckpt", "/nonexistent/ckpt", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("/nonexistent/ckpt"), "{err}");
    let (c, _, err) = run(&["strive", "train", "--data", "/tmp", "--config", "tiny", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("maps/"), "{err}");
    // an unknown preset is a command-line mistake (exit 2, as the README says)
    let (c, _, err) = run(&["strive", "train", "--config", "huge", "--out", &o]);
    assert_eq!(c, 2);
    assert!(err.contains("--config"), "{err}");
    let (c, _, err) = run(&["strive", "train", "--vehicle-weight=-1", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--vehicle-weight: expected a non-negative number"), "{err}");
    // the learning-rate schedule's flags: refused before any data is read
    let (c, _, err) = run(&["strive", "train", "--lr-warmup", "100", "--out", &o]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("need --lr-schedule cosine"), "{err}");
    let (c, _, err) = run(&["strive", "train", "--lr-floor", "0.1", "--out", &o]);
    assert_eq!(c, 1);
    assert!(err.contains("need --lr-schedule cosine"), "{err}");
    let cosine = ["strive", "train", "--lr-schedule", "cosine", "--steps", "50"];
    let (c, _, err) = run(&[&cosine[..], &["--lr-warmup", "50", "--out", &o]].concat());
    assert_eq!(c, 1);
    assert!(err.contains("must end after step 50"), "{err}");
    let (c, _, err) = run(&[&cosine[..], &["--lr-floor", "2", "--out", &o]].concat());
    assert_eq!(c, 1);
    assert!(err.contains("[0, 1]"), "{err}");
    // export writes the model's inputs once, and never over a file
    std::fs::create_dir_all(&out_dir).unwrap();
    let npz = out_dir.join("val.npz").display().to_string();
    let export = ["strive", "export", "--split", "val", "--scenes", "2", "--config", "tiny"];
    let (c, _, err) = run(&[&export[..], &["--out", &npz]].concat());
    assert_eq!(c, 0, "{err}");
    let arrays = motionkit_data::npz::read_npz(Path::new(&npz)).unwrap();
    assert_eq!(arrays["valid"].shape, vec![2, 6]);
    assert_eq!(arrays["crops"].shape, vec![2, 6, 3, 16, 16]);
    let (c, _, err) = run(&[&export[..], &["--out", &npz]].concat());
    assert_eq!(c, 1);
    assert!(err.contains("already exists"), "{err}");
    // show draws sample scenes
    let (c, out, err) = run(&["strive", "show", "--scenes", "1", "--out", &o]);
    assert_eq!(c, 0, "{err}");
    let png = out.lines().next().unwrap().trim().to_string();
    assert!(image::open(&png).unwrap().width() == 512);
}

#[test]
fn humor_importers_fail_clearly_on_bad_files() {
    let dir = tmp("humor-import");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("set").display().to_string();
    // a BVH that is not one names the file and line
    let bad = dir.join("bad.bvh");
    std::fs::write(&bad, "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n").unwrap();
    let (c, _, err) = run(&["humor", "data", "bvh", bad.to_str().unwrap(), "--out", &out]);
    assert_eq!(c, 1, "{err}");
    one_line_error(&err);
    assert!(err.contains("bad.bvh"), "{err}");
    // a skeleton without legs says which bones it lacks
    let legless = dir.join("legless.bvh");
    std::fs::write(
        &legless,
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n End Site\n {\n OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 1\nFrame Time: 0.0333333\n0 0 0 0 0 0\n",
    )
    .unwrap();
    let (c, _, err) = run(&["humor", "data", "bvh", legless.to_str().unwrap(), "--out", &out]);
    assert_eq!(c, 1, "{err}");
    one_line_error(&err);
    assert!(err.contains("legless.bvh") && err.contains("LeftUpLeg"), "{err}");
    // an NPZ that is not an archive
    let npz = dir.join("walk.npz");
    std::fs::write(&npz, "not a zip").unwrap();
    let (c, _, err) = run(&["humor", "data", "amass", npz.to_str().unwrap(), "--out", &out]);
    assert_eq!(c, 1, "{err}");
    one_line_error(&err);
    assert!(err.contains("walk.npz"), "{err}");
    assert!(!dir.join("set").join("dataset.json").exists(), "nothing written");
}

#[test]
fn humor_fit_writes_its_outputs_and_refuses_bad_input() {
    let dir = tmp("humor-fit");
    std::fs::create_dir_all(&dir).unwrap();
    // 10 frames of a standing body's joints (a clip of the shipped dataset) as JSON
    let clip = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/humor-deepmimic/clips/turn_right1.npz");
    let joints = &motionkit_data::npz::read_npz(&clip).unwrap()["joints"];
    let v = joints.as_f64().unwrap();
    let frames: Vec<Vec<Vec<f64>>> = v
        .chunks_exact(66)
        .take(10)
        .map(|f| f.chunks_exact(3).map(|p| p.to_vec()).collect())
        .collect();
    let obs = dir.join("obs.json");
    std::fs::write(&obs, serde_json::json!({ "points": frames }).to_string()).unwrap();
    let out = dir.join("fit");
    let (c, stdout, err) = run(&[
        "humor",
        "fit",
        "--obs",
        obs.to_str().unwrap(),
        "--kind",
        "joints3d",
        "--iterations",
        "3,5,3",
        "--no-gif",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{stdout}{err}");
    for f in ["fit.npz", "fit.bvh", "fit.json"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 10);
    assert_eq!(summary["stages"].as_array().unwrap().len(), 3);
    // the wrong --kind for the file's points, a missing file
    let (c, _, err) = run(&[
        "humor",
        "fit",
        "--obs",
        obs.to_str().unwrap(),
        "--kind",
        "keypoints3d",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("obs.json") && err.contains("expects 23"), "{err}");
    // 2D keypoints need a camera
    let (c, _, err) =
        run(&["humor", "fit", "--obs", dir.to_str().unwrap(), "--kind", "joints2d", "--out", "x"]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--camera"), "{err}");
    let (c, _, err) =
        run(&["humor", "fit", "--obs", "/nonexistent/o.npz", "--kind", "joints3d", "--out", "x"]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("/nonexistent/o.npz"), "{err}");
}

#[test]
fn humor_rgbd_synth_and_fit_run_and_bad_point_clouds_are_refused() {
    let dir = tmp("humor-rgbd");
    std::fs::create_dir_all(&dir).unwrap();
    let syn = dir.join("syn");
    let (c, stdout, err) = run(&[
        "humor",
        "synth",
        "--kind",
        "points3d-joints2d",
        "--frames",
        "6",
        "--moving",
        "--out",
        syn.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{stdout}{err}");
    assert_eq!(std::fs::read_dir(syn.join("clouds")).unwrap().count(), 6);
    assert_eq!(std::fs::read_dir(syn.join("openpose")).unwrap().count(), 6);
    let camera = std::fs::read_to_string(syn.join("camera.toml")).unwrap();
    assert_eq!(camera.matches("[[frames]]").count(), 6, "a moving camera: one extrinsic per frame");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let fit = |out: &std::path::Path, clouds: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "humor".to_string(),
            "fit".into(),
            "--obs".into(),
            s(clouds),
            "--kind".into(),
            "points3d-joints2d".into(),
            "--camera".into(),
            s(&syn.join("camera.toml")),
            "--iterations".into(),
            "2,2,2".into(),
            "--out".into(),
            s(out),
        ];
        args.extend(extra.iter().map(|e| e.to_string()));
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        run(&refs)
    };
    let out = dir.join("fit");
    let kp = s(&syn.join("openpose"));
    let (c, stdout, err) =
        fit(&out, &syn.join("clouds"), &["--keypoints", &kp, "--no-gif", "--vertices"]);
    assert_eq!(c, 0, "{stdout}{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert_eq!(summary["input"], "points3d_joints2d");
    assert_eq!(summary["data_rms_unit"], "m");
    assert!(summary["config"]["estimate_floor"].as_bool().unwrap());
    assert_eq!(summary["floor_plane"].as_array().unwrap().len(), 4);
    let npz = motionkit_data::npz::read_npz(&out.join("fit.npz")).unwrap();
    assert_eq!(npz["floor_to_world"].shape, vec![4, 4]);
    assert_eq!(npz["vertices"].shape[0], 6);
    assert_eq!(npz["vertices"].shape[2], 3);
    let (c, stdout, err) =
        fit(&out, &syn.join("clouds"), &["--keypoints", &kp, "--no-gif", "--keep-floor"]);
    assert_eq!(c, 0, "{stdout}{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert!(!summary["config"]["estimate_floor"].as_bool().unwrap());
    assert_eq!(summary["floor"]["height"], 0.0);
    // without --keypoints; an empty directory; an empty PLY
    let (c, _, err) = fit(&out, &syn.join("clouds"), &[]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("--keypoints"), "{err}");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (c, _, err) = fit(&out, &empty, &["--keypoints", &kp]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("no .ply files"), "{err}");
    std::fs::write(
        empty.join("frame_0.ply"),
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
    )
    .unwrap();
    let (c, _, err) = fit(&out, &empty, &["--keypoints", &kp]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("frame_0.ply") && err.contains("no points"), "{err}");
    // fewer clouds than keypoint frames
    let few = dir.join("few");
    std::fs::create_dir_all(&few).unwrap();
    for f in 0..3 {
        let name = format!("frame_{f:05}.ply");
        std::fs::copy(syn.join("clouds").join(&name), few.join(&name)).unwrap();
    }
    let (c, _, err) = fit(&out, &few, &["--keypoints", &kp]);
    assert_eq!(c, 1);
    one_line_error(&err);
    assert!(err.contains("6 frames of keypoints for 3 point clouds"), "{err}");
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
fn sigterm_ends_the_run_and_every_planner_process() {
    let dir = tmp("sigterm");
    std::fs::create_dir_all(&dir).unwrap();
    let pid_file = dir.join("planner.pid");
    // a planner that starts a process of its own and never answers
    let planner = format!("exec:sleep 300 & echo $! > {}; sleep 300", pid_file.display());
    let out = dir.join("att").display().to_string();
    let mut run = mk()
        .args([
            "-q",
            "strive",
            "attack",
            "--planner",
            &planner,
            "--planner-timeout",
            "120",
            "--scenes",
            "3",
        ])
        .args(["--iters", "0.02", "--out", &out])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while !pid_file.exists() || std::fs::read_to_string(&pid_file).unwrap().trim().is_empty() {
        assert!(started.elapsed().as_secs() < 120, "the planner never started");
        assert!(run.try_wait().unwrap().is_none(), "motionkit ended before its planner started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let grandchild: u32 = std::fs::read_to_string(&pid_file).unwrap().trim().parse().unwrap();
    let kill =
        std::process::Command::new("kill").args(["-TERM", &run.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let status = run.wait().unwrap();
    assert_eq!(status.code(), Some(128 + 15), "{status}");
    assert!(ended(grandchild), "planner process {grandchild} survived motionkit");
}
