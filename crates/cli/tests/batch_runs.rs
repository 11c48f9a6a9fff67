//! Batch commands as a user drives them at scale: a `strive attack` interrupted, reported while
//! partial and resumed; every sharded command's shards merged into the files of one run; the
//! scale-out examples (Slurm, Kubernetes, Ray) run locally.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::tree;
use motionkit_base::fs::ScratchPath;

fn mk() -> Command {
    Command::new(env!("CARGO_BIN_EXE_motionkit"))
}

fn tmp(name: &str) -> ScratchPath {
    let d = ScratchPath::new(&format!("mk-batch-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

fn has_python() -> bool {
    Command::new("python3").arg("--version").output().is_ok_and(|o| o.status.success())
}

#[test]
fn an_interrupted_attack_is_reported_partial_and_resumed() {
    if !has_python() {
        eprintln!("python3 not found; skipping (the test drives the Python example planner)");
        return;
    }
    let dir = tmp("resume");
    let (out, counter) = (dir.join("att"), dir.join("planners_started"));
    // the Python example planner; the second planner process started (the second optimized
    // scene) sends SIGTERM to motionkit, its ancestor, as a user's Ctrl-C would
    let script = dir.join("planner.sh");
    std::fs::write(
        &script,
        format!(
            "n=$(cat {c} 2>/dev/null || echo 0); n=$((n+1)); echo $n > {c}\n\
             p=$PPID; while [ $p -gt 1 ] && [ \"$(cat /proc/$p/comm)\" != motionkit ]; do \
             p=$(cut -d' ' -f4 /proc/$p/stat); done\n\
             if [ $n = 2 ]; then kill -TERM $p; sleep 30; fi\n\
             exec python3 {py}\n",
            c = counter.display(),
            py = repo().join("examples/planners/cautious.py").display()
        ),
    )
    .unwrap();
    let planner = format!("exec:sh {}", script.display());
    // seed 2: with the shipped traffic model, the first scene fails the feasibility test and
    // the next two pass it, so the interruption comes in the third scene, after two finished
    let args = |resume: bool| {
        let mut v: Vec<String> =
            ["-q", "strive", "attack", "--seed", "2", "--planner", &planner, "--scenes", "4"]
                .iter()
                .map(|s| s.to_string())
                .collect();
        v.extend(["--batch", "1", "--iters", "0.02", "--out"].map(String::from));
        v.push(out.display().to_string());
        if resume {
            v.push("--resume".into());
        }
        v
    };
    let o = mk().args(args(false)).output().unwrap();
    assert_eq!(o.status.code(), Some(128 + 15), "{}", String::from_utf8_lossy(&o.stderr));
    let partial = summary(&out);
    assert_eq!(partial["complete"], false);
    let finished = partial["rows"].as_array().unwrap().len();
    assert!((1..4).contains(&finished), "{partial}");
    // the page and the report work on the partial run and say so
    let page = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(page.contains(&format!("{finished} of 4 scenes finished")), "{page}");
    let report = dir.join("report");
    let o = mk()
        .args(["-q", "strive", "report", "--run"])
        .arg(&out)
        .arg("--out")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(report.join("table41.md")).unwrap();
    assert!(md.contains(&format!("partial run: {finished} of 4 scenes")), "{md}");
    // running again without --resume is refused, naming the way out
    let o = mk().args(args(false)).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    // --resume finishes it
    let o = mk().args(args(true)).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let done = summary(&out);
    assert_eq!(done["complete"], true);
    assert_eq!(done["rows"].as_array().unwrap().len(), 4);
    // the finished scenes were kept (their clusters may change with the new collisions)
    for (a, b) in done["rows"].as_array().unwrap().iter().zip(partial["rows"].as_array().unwrap()) {
        assert_eq!((&a["id"], &a["status"]), (&b["id"], &b["status"]));
    }
    for r in done["rows"].as_array().unwrap() {
        let id = r["id"].as_str().unwrap();
        assert!(out.join("scenarios").join(format!("{id}.json")).exists());
        assert!(out.join("img").join(format!("{id}.png")).exists());
    }
}

/// A JSON file with every `seconds` field removed (timings differ between runs).
fn without_seconds(path: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.remove("seconds");
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    strip(&mut v);
    v
}

/// `motionkit merge --out OUT --from SHARDS...`, which must succeed.
fn merge_ok(shards: &[PathBuf], out: &Path) {
    let o =
        mk().args(["-q", "merge", "--out"]).arg(out).arg("--from").args(shards).output().unwrap();
    assert!(o.status.success(), "merge: {}", String::from_utf8_lossy(&o.stderr));
}

/// Run `one(DIR, "I/N")` for each of `count` shards (into `dir/sIofN`) and merge them, in
/// reverse order, into `dir/mergedN`; returns the shard directories and the merged one.
fn shard_and_merge(dir: &Path, count: usize, one: &dyn Fn(&Path, &str)) -> (Vec<PathBuf>, PathBuf) {
    let shards: Vec<PathBuf> = (0..count).map(|i| dir.join(format!("s{i}of{count}"))).collect();
    for (i, s) in shards.iter().enumerate() {
        one(s, &format!("{i}/{count}"));
    }
    let merged = dir.join(format!("merged{count}"));
    let reversed: Vec<PathBuf> = shards.iter().rev().cloned().collect();
    merge_ok(&reversed, &merged);
    (shards, merged)
}

/// `got` holds the same files as `want`, byte for byte (only `names`, when given).
fn assert_same_files(want: &Path, got: &Path, names: &[&str]) {
    let (a, b) = (tree(want), tree(got));
    if names.is_empty() {
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>(), "{got:?}");
    }
    for (name, bytes) in a.iter().filter(|(n, _)| names.is_empty() || names.contains(&n.as_str())) {
        assert!(b.get(name) == Some(bytes), "{name} differs between {got:?} and one run {want:?}");
    }
}

fn orca(out: &Path, shard: Option<&str>) -> (i32, String, String) {
    let mut c = mk();
    c.args(["-q", "--seed", "4", "trace", "data", "orca", "--scenes", "7", "--out"]).arg(out);
    if let Some(s) = shard {
        c.args(["--shard", s]);
    }
    let o = c.output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

#[test]
fn orca_shards_merge_into_the_bytes_of_one_run() {
    let dir = tmp("orca-shards");
    let whole = dir.join("whole");
    assert_eq!(orca(&whole, None).0, 0);
    assert_eq!(tree(&whole).keys().filter(|k| k.ends_with(".json")).count(), 7);
    for count in 1..=3 {
        let one = |s: &Path, shard: &str| {
            let (code, out, err) = orca(s, Some(shard));
            assert_eq!(code, 0, "{err}");
            assert!(count == 1 || out.contains(&format!("shard {shard}")), "{out}");
        };
        let (shards, merged) = shard_and_merge(&dir, count, &one);
        assert_same_files(&whole, &merged, &[]);
        if count == 3 {
            let bad = |from: &[&Path], out: &str| {
                let o = mk()
                    .args(["-q", "merge", "--out"])
                    .arg(dir.join(out))
                    .arg("--from")
                    .args(from)
                    .output()
                    .unwrap();
                assert_eq!(o.status.code(), Some(1));
                String::from_utf8_lossy(&o.stderr).to_string()
            };
            let e = bad(&[&shards[0], &shards[2]], "m1");
            assert!(e.contains("shard 1/3 is missing"), "{e}");
            let e = bad(&[&shards[0], &shards[1], &shards[1]], "m2");
            assert!(e.contains("shard 1/3 is also given"), "{e}");
            let e = bad(&[&shards[0], &shards[1], &shards[2]], "merged3");
            assert!(e.contains("already holds"), "{e}");
            let e = bad(&[&dir], "m3");
            assert!(e.contains("not the output of a command motionkit can merge"), "{e}");
        }
    }
    // a shard spec that cannot be is a command-line mistake
    let (code, _, err) = orca(&dir.join("bad"), Some("3/3"));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("0 <= I < N"), "{err}");
}

/// A merged `strive attack` run of 4 scenes: complete, every scene once.
fn assert_merged_attack(dir: &Path) {
    let s = summary(dir);
    assert_eq!(s["complete"], true, "{s}");
    assert!(s.get("shard").is_none());
    let ids: std::collections::BTreeSet<&str> =
        s["rows"].as_array().unwrap().iter().map(|r| r["id"].as_str().unwrap()).collect();
    assert_eq!(ids.len(), 4);
    assert!(dir.join("index.html").exists());
}

/// Stand-ins for the examples' real settings: 4 scenes, 2% of the iterations, batches of 2.
const SMALL: &str = "--iters 0.02 --batch 2";

#[test]
fn the_scale_out_examples_run_locally_and_merge() {
    let dir = tmp("scale-out");
    let examples = repo().join("examples/scale-out");
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_motionkit")).parent().unwrap().to_path_buf();
    let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap_or_default());
    let merge = |shards: &[PathBuf], out: &Path| {
        let o = mk()
            .args(["-q", "merge", "--out"])
            .arg(out)
            .arg("--from")
            .args(shards)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    // Slurm: each array task by hand
    let slurm = dir.join("slurm");
    for i in 0..2 {
        let o = Command::new("bash")
            .arg(examples.join("slurm-attack.sbatch"))
            .env("SLURM_ARRAY_TASK_ID", i.to_string())
            .env("SLURM_ARRAY_TASK_COUNT", "2")
            .env("MOTIONKIT", env!("CARGO_BIN_EXE_motionkit"))
            .env("OUT", &slurm)
            .env("SCENES", "4")
            .env("EXTRA", SMALL)
            .output()
            .unwrap();
        assert!(o.status.success(), "slurm task {i}: {}", String::from_utf8_lossy(&o.stderr));
    }
    merge(&[slurm.join("shard-0"), slurm.join("shard-1")], &slurm.join("all"));
    assert_merged_attack(&slurm.join("all"));
    // a requeued task resumes its finished shard: nothing to redo, still complete
    let o = Command::new("bash")
        .arg(examples.join("slurm-attack.sbatch"))
        .envs([
            ("SLURM_ARRAY_TASK_ID", "0"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
            ("SCENES", "4"),
            ("EXTRA", SMALL),
        ])
        .env("MOTIONKIT", env!("CARGO_BIN_EXE_motionkit"))
        .env("OUT", &slurm)
        .output()
        .unwrap();
    assert!(o.status.success(), "requeued: {}", String::from_utf8_lossy(&o.stderr));
    // Kubernetes: the Indexed Job's container command for each completion index
    let manifest = std::fs::read_to_string(examples.join("k8s-attack-job.yaml")).unwrap();
    let completions: usize = manifest
        .lines()
        .find_map(|l| l.trim().strip_prefix("completions:"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let script: String = manifest
        .lines()
        .skip_while(|l| !l.trim_start().starts_with("- >-"))
        .skip(1)
        .take_while(|l| l.starts_with("              "))
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(" ");
    assert!(script.contains(&format!("--shard $JOB_COMPLETION_INDEX/{completions}")), "{script}");
    let k8s = dir.join("k8s");
    let local = script
        .replace("/out/", &format!("{}/", k8s.display()))
        .replace("--scenes 200", &format!("--scenes 4 {SMALL}"));
    for i in 0..completions {
        let o = Command::new("sh")
            .args(["-c", &local])
            .env("JOB_COMPLETION_INDEX", i.to_string())
            .env("PATH", &path)
            .output()
            .unwrap();
        assert!(o.status.success(), "pod {i}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let pods: Vec<PathBuf> =
        (0..completions).map(|i| k8s.join(format!("attack/shard-{i}"))).collect();
    merge(&pods, &k8s.join("attack/all"));
    assert_merged_attack(&k8s.join("attack/all"));
    // Ray, with its local process pool
    if has_python() {
        let ray = dir.join("ray");
        let o = Command::new("python3")
            .arg(examples.join("ray_attack.py"))
            .args(["--local", "--shards", "3", "--scenes", "4", "--threads", "1", "--out"])
            .arg(&ray)
            .arg("--motionkit")
            .arg(env!("CARGO_BIN_EXE_motionkit"))
            .arg("--")
            .args(SMALL.split(' '))
            .output()
            .unwrap();
        assert!(o.status.success(), "ray: {}", String::from_utf8_lossy(&o.stderr));
        assert_merged_attack(&ray.join("all"));
    }
}

#[test]
fn eval_model_shards_sum_into_the_table_of_one_run() {
    let dir = tmp("eval-shards");
    let eval = |out: &Path, shard: &str| {
        let o = mk()
            .args([
                "-q",
                "--seed",
                "2",
                "strive",
                "eval-model",
                "--ckpt",
                "small=models/strive-small",
            ])
            .args(["--ckpt", "again=models/strive-small", "--scenes", "20", "--samples", "2"])
            .args(["--shard", shard, "--out"])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shard}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let whole = dir.join("whole");
    eval(&whole, "0/1");
    for count in 2..=3 {
        let (shards, merged) = shard_and_merge(&dir, count, &eval);
        assert!(shards.iter().all(|s| !s.join("table45.md").exists()), "a shard writes no table");
        for f in ["tallies45.json", "table45.json"] {
            assert_eq!(without_seconds(&merged.join(f)), without_seconds(&whole.join(f)), "{f}");
        }
        assert_same_files(&whole, &merged, &["table45.md"]);
        if count == 3 {
            let o = mk()
                .args(["-q", "merge", "--out"])
                .arg(dir.join("bad"))
                .arg("--from")
                .args(&shards[1..])
                .output()
                .unwrap();
            assert!(String::from_utf8_lossy(&o.stderr).contains("shard 0/3 is missing"));
        }
    }
}

#[test]
fn trace_eval_shards_merge_into_the_table_of_one_run() {
    let dir = tmp("trace-eval-shards");
    // 30 scenes: a test split of 3
    let data = dir.join("data30");
    let o = mk()
        .args(["-q", "--seed", "4", "trace", "data", "orca", "--scenes", "30", "--out"])
        .arg(&data)
        .output()
        .unwrap();
    assert!(o.status.success());
    let eval = |out: &Path, shard: &str| {
        let o = mk()
            .args([
                "-q",
                "trace",
                "eval",
                "--vae",
                "none",
                "--scenes",
                "3",
                "--samples",
                "2",
                "--steps",
                "2",
            ])
            .args(["--guides", "none,obstacle,agent", "--shard", shard, "--data"])
            .arg(&data)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shard}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let whole = dir.join("whole");
    eval(&whole, "0/1");
    let reference = tree(&whole);
    assert!(
        reference.contains_key("table51.md") && reference.keys().any(|k| k.starts_with("img/"))
    );
    let untimed: Vec<&str> =
        reference.keys().map(String::as_str).filter(|k| *k != "tallies51.json").collect();
    for count in 2..=3 {
        let (shards, merged) = shard_and_merge(&dir, count, &eval);
        assert!(shards.iter().all(|s| !s.join("table51.md").exists()), "a shard writes no table");
        assert_eq!(tree(&merged).keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
        // every file the same; the tallies apart from their seconds
        assert_same_files(&whole, &merged, &untimed);
        let t = "tallies51.json";
        assert_eq!(without_seconds(&merged.join(t)), without_seconds(&whole.join(t)));
    }
}

#[test]
fn humor_eval_fit_shards_sum_into_the_tables_of_one_run() {
    let dir = tmp("eval-fit-shards");
    let eval = |out: &Path, shard: &str| {
        let o = mk()
            .args(["-q", "humor", "eval-fit", "--clips", "3", "--window", "10", "--rgb-clips", "3"])
            .args(["--rgb-window", "10", "--iterations", "2,2,2", "--inner", "2", "--shard", shard])
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shard}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let whole = dir.join("whole");
    eval(&whole, "0/1");
    let tables =
        ["table22.md", "table22.json", "table23.md", "table23.json", "table24.md", "table24.json"];
    for count in [2, 3] {
        let (shards, merged) = shard_and_merge(&dir, count, &eval);
        assert!(
            shards.iter().all(|s| !s.join("table22.md").exists() && !s.join("table23.md").exists())
        );
        assert_same_files(&whole, &merged, &tables);
    }
}

#[test]
fn humor_eval_prior_shards_sum_into_table_21_of_one_run() {
    let dir = tmp("eval-prior-shards");
    let eval = |out: &Path, shard: &str| {
        let o = mk()
            .args([
                "-q",
                "humor",
                "eval-prior",
                "--samples",
                "3",
                "--stride",
                "90",
                "--shard",
                shard,
            ])
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shard}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let whole = dir.join("whole");
    eval(&whole, "0/1");
    for count in [2, 3] {
        let (shards, merged) = shard_and_merge(&dir, count, &eval);
        assert!(shards.iter().all(|s| !s.join("table21.md").exists()));
        assert_same_files(&whole, &merged, &["table21.md", "table21.json", "tallies21.json"]);
    }
}

#[test]
fn ctg_eval_shards_merge_into_the_tables_of_one_run() {
    let dir = tmp("ctg-eval-shards");
    let eval = |out: &Path, shard: &str| {
        let o = mk()
            .args(["-q", "ctg", "eval", "--scenes", "4", "--samples", "2", "--steps", "2"])
            .args(["--latent-steps", "2", "--tradeoff", "1,10", "--shard", shard, "--out"])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shard}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let whole = dir.join("whole");
    eval(&whole, "0/1");
    assert!(tree(&whole).keys().filter(|k| k.starts_with("examples/")).count() == 3);
    for count in [2, 3] {
        let (shards, merged) = shard_and_merge(&dir, count, &eval);
        assert!(shards.iter().all(|s| !s.join("tablectg.md").exists()));
        assert_same_files(&whole, &merged, &[]);
    }
}
