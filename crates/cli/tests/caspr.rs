//! `motionkit caspr` as a user runs it: render a dataset from their own meshes, train tiny
//! models, canonicalize and reconstruct their own point cloud files, and the errors bad input
//! gets.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::tree;
use motionkit_base::fs::ScratchPath;

fn run(args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_motionkit"))
        .args(args)
        .arg("-q")
        .output()
        .expect("run motionkit");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk-caspr-{name}"))
}

fn ok(args: &[&str]) -> String {
    let (c, out, err) = run(args);
    assert_eq!(c, 0, "motionkit {args:?} failed: {err}");
    out
}

fn fails(args: &[&str], expect: &[&str]) {
    let (c, _, err) = run(args);
    assert_eq!(c, 1, "motionkit {args:?} should fail: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error: ")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    for e in expect {
        assert!(err.contains(e), "{err} should mention {e}");
    }
}

/// A box-and-legs "table" as OBJ, with two groups, in a mesh directory.
fn write_meshes(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    for (name, height) in [("low", 0.4), ("mid", 0.7), ("tall", 1.0)] {
        let mut obj = String::new();
        let mut boxes = vec![(-0.5, 0.5, height - 0.1, height, -0.4, 0.4, "top")];
        for (x, z) in [(-0.45, -0.35), (0.45, -0.35), (-0.45, 0.35), (0.45, 0.35)] {
            boxes.push((x - 0.05, x + 0.05, 0.0, height - 0.1, z - 0.05, z + 0.05, "leg"));
        }
        for (k, (x0, x1, y0, y1, z0, z1, group)) in boxes.iter().enumerate() {
            obj.push_str(&format!("g {group}\n"));
            for i in 0..8 {
                let x = if i & 1 == 0 { x0 } else { x1 };
                let y = if i & 2 == 0 { y0 } else { y1 };
                let z = if i & 4 == 0 { z0 } else { z1 };
                obj.push_str(&format!("v {x} {y} {z}\n"));
            }
            let b = k * 8 + 1;
            for q in
                [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
            {
                obj.push_str(&format!("f {} {} {} {}\n", b + q[0], b + q[1], b + q[2], b + q[3]));
            }
        }
        std::fs::write(dir.join(format!("{name}.obj")), obj).unwrap();
    }
}

#[test]
fn render_train_canonicalize_and_reconstruct_a_users_own_data() {
    let root = tmp("e2e");
    let meshes = root.join("meshes");
    write_meshes(&meshes);
    let data = root.join("data");
    let d = data.to_str().unwrap();
    let out = ok(&[
        "caspr",
        "data",
        "render",
        "--meshes",
        meshes.to_str().unwrap(),
        "--out",
        d,
        "--sequences",
        "2",
        "--frames",
        "4",
        "--points",
        "256",
    ]);
    assert!(out.contains("3 objects (1 train, 1 val, 1 test)"), "{out}");
    let index = std::fs::read_to_string(data.join("dataset.json")).unwrap();
    assert!(index.contains("\"top\"") && index.contains("\"leg\""), "part groups are recorded");
    // rendering again into the same directory is refused
    fails(
        &["caspr", "data", "render", "--meshes", meshes.to_str().unwrap(), "--out", d],
        &["already holds a dataset", "--overwrite"],
    );

    let model = root.join("caspr");
    let m = model.to_str().unwrap();
    let common = [
        "--data",
        d,
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--batch",
        "2",
        "--frames",
        "3",
        "--points",
        "64",
        "--val-every",
        "2",
    ];
    let out = ok(&[&["caspr", "train", "--out", m][..], &common].concat());
    assert!(out.contains("4 steps") && out.contains("val_nll"), "{out}");
    fails(&[&["caspr", "train", "--out", m][..], &common].concat(), &["--resume"]);
    let tnocs = root.join("tpointnet");
    ok(&[
        &[
            "caspr",
            "train",
            "--model",
            "tpointnet",
            "--variant",
            "pointnet",
            "--out",
            tnocs.to_str().unwrap(),
        ][..],
        &common,
    ]
    .concat());
    fails(
        &[
            &[
                "caspr",
                "train",
                "--variant",
                "meteornet",
                "--out",
                root.join("x").to_str().unwrap(),
            ][..],
            &common,
        ]
        .concat(),
        &["--variant", "meteornet"],
    );

    // a user's own frames: xyz text and ply, one NaN point, with timestamps
    let frames = root.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let seq = std::fs::read_dir(data.join("test"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path()
        .join("seq_000.npz");
    let rendered = motionkit_data::objects::ObjectSequence::read(&seq, 0).unwrap();
    for f in 0..3 {
        let mut text = String::from("nan 0 0\n");
        for i in 0..100 {
            let p = rendered.point(f, i);
            text.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
        }
        std::fs::write(frames.join(format!("f{f}.xyz")), text).unwrap();
    }
    std::fs::write(frames.join("timestamps.txt"), "0.0\n0.5\n1.0\n").unwrap();
    let canon = root.join("canon");
    let (c, out, err) = run(&[
        "caspr",
        "canonicalize",
        "--model",
        m,
        "--input",
        frames.to_str().unwrap(),
        "--points",
        "128",
        "--out",
        canon.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{err}");
    assert!(out.contains("3 frames x 128 points"), "{out}");
    assert!(
        err.contains("non-finite points dropped") && err.contains("drawn with replacement"),
        "{err}"
    );
    for f in [
        "tnocs.npz",
        "canonicalize.png",
        "canonicalize.json",
        "frames/frame_002.ply",
        "canonical/frame_000.ply",
    ] {
        assert!(canon.join(f).is_file(), "{f}");
    }
    // the rendered sequence is scored against its labels
    let out = ok(&[
        "caspr",
        "canonicalize",
        "--model",
        tnocs.to_str().unwrap(),
        "--sequence",
        seq.to_str().unwrap(),
        "--points",
        "64",
        "--out",
        root.join("canon2").to_str().unwrap(),
    ]);
    assert!(out.contains("mean spatial error"), "{out}");
    let out = ok(&[
        "caspr",
        "pose",
        "--model",
        m,
        "--sequence",
        seq.to_str().unwrap(),
        "--points",
        "64",
        "--out",
        root.join("pose").to_str().unwrap(),
    ]);
    assert!(out.contains("frames posed") && root.join("pose/pose.json").is_file(), "{out}");
    let out = ok(&[
        "caspr",
        "propagate",
        "--model",
        m,
        "--sequence",
        seq.to_str().unwrap(),
        "--points",
        "64",
        "--out",
        root.join("prop").to_str().unwrap(),
    ]);
    assert!(
        out.contains("carried to 3 frames") && root.join("prop/propagate.png").is_file(),
        "{out}"
    );
    let rec = root.join("rec");
    let out = ok(&[
        "caspr",
        "reconstruct",
        "--model",
        m,
        "--sequence",
        seq.to_str().unwrap(),
        "--observe",
        "0,3",
        "--input-points",
        "64",
        "--points",
        "50",
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(out.contains("4 frames x 50 points") && out.contains("Chamfer"), "{out}");
    for f in ["reconstruct.png", "reconstruct.gif", "reconstruct.json", "reconstruct/frame_003.ply"]
    {
        assert!(rec.join(f).is_file(), "{f}");
    }
    let out = ok(&[
        "caspr",
        "reconstruct",
        "--model",
        m,
        "--input",
        frames.to_str().unwrap(),
        "--frames",
        "7",
        "--points",
        "30",
        "--out",
        root.join("rec2").to_str().unwrap(),
    ]);
    assert!(out.contains("7 frames x 30 points"), "{out}");
    let out = ok(&[
        "caspr",
        "interpolate",
        "--model",
        m,
        "--sequence",
        seq.to_str().unwrap(),
        "--observe",
        "0,3",
        "--input-points",
        "64",
        "--points",
        "20",
        "--out",
        root.join("interp").to_str().unwrap(),
    ]);
    assert!(out.contains("30 frames x 20 points"), "{out}");

    // the baselines and the thesis tables
    let atlas = root.join("atlas");
    let pointflow = root.join("pointflow");
    for (kind, dir) in [("atlas", &atlas), ("pointflow", &pointflow)] {
        let out = ok(&[
            &["caspr", "train", "--model", kind, "--out", dir.to_str().unwrap()][..],
            &common,
        ]
        .concat());
        assert!(out.contains("4 steps") && out.contains("val_loss"), "{out}");
    }
    fails(
        &[
            &["caspr", "train", "--model", "atlas", "--variant", "pointnet", "--out", "x"][..],
            &common,
        ]
        .concat(),
        &["--variant", "only --model tpointnet"],
    );
    let tables = root.join("tables");
    let eval = [
        "caspr",
        "eval",
        "--data",
        d,
        "--canonicalizer",
        tnocs.to_str().unwrap(),
        "--canonicalizer",
        m,
        "--caspr",
        m,
        "--atlas",
        atlas.to_str().unwrap(),
        "--pointflow",
        pointflow.to_str().unwrap(),
        "--points",
        "64",
    ];
    let out = ok(&[&eval[..], &["--out", tables.to_str().unwrap()]].concat());
    assert!(out.contains("5 tables") && out.contains("from 2 sequences, 8 frames"), "{out}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tables.join("table31.json")).unwrap())
            .unwrap();
    assert_eq!(rows[0]["method"], "PointNet");
    assert_eq!(rows[1]["method"], "TPointNet++");
    assert_eq!(rows[1]["steps"], 4);
    assert!(rows[0]["spatial_err"].as_f64().unwrap() > 0.0);
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tables.join("table32.json")).unwrap())
            .unwrap();
    let methods: Vec<&str> = (0..3).map(|k| rows[k]["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["CaSPR", "CaSPR-Atlas", "PointFlow-style"]);
    for key in ["cd_10obs", "emd_10obs", "cd_3obs", "emd_3obs", "cd_7unobs", "emd_7unobs"] {
        assert!(rows[2][key].as_f64().unwrap() > 0.0, "{key}");
    }
    let md = std::fs::read_to_string(tables.join("table33.md")).unwrap();
    assert!(md.contains("ICP on true canonical points") && md.contains("| custom |"), "{md}");
    for f in ["table35.md", "table35.json", "arrow_of_time.md", "arrow_of_time.json"] {
        assert!(tables.join(f).is_file(), "{f}");
    }
    // shard 2 of 3 holds no sequence of the two
    eval_shards_merge_into_one_run(&eval, &tables, &[2, 3]);
    fails(
        &["caspr", "eval", "--data", d, "--points", "100000", "--out", tables.to_str().unwrap()],
        &["--points 100000", "points per frame"],
    );

    // a deforming set: render, train (no T-NOCS labels), Table 3.4
    let deforming = root.join("deforming");
    let dd = deforming.to_str().unwrap();
    ok(&[
        "caspr",
        "data",
        "render",
        "--deform",
        "--meshes",
        meshes.to_str().unwrap(),
        "--out",
        dd,
        "--sequences",
        "2",
        "--frames",
        "4",
        "--points",
        "128",
    ]);
    let index = std::fs::read_to_string(deforming.join("dataset.json")).unwrap();
    assert!(index.contains("\"deform\"") && index.contains("\"amplitude\""), "{index}");
    let dm = root.join("caspr-deforming");
    let mut args = vec!["caspr", "train", "--out", dm.to_str().unwrap()];
    args.extend(common.iter().map(|a| if *a == d { dd } else { a }));
    ok(&args);
    let config = std::fs::read_to_string(dm.join("config.toml")).unwrap();
    assert!(config.contains("regress_tnocs = false"), "{config}");
    let t34 = root.join("tables34");
    let eval34 = ["caspr", "eval", "--data", dd, "--caspr", dm.to_str().unwrap(), "--points", "64"];
    let out = ok(&[&eval34[..], &["--out", t34.to_str().unwrap()]].concat());
    assert!(out.contains("1 tables (table34)"), "{out}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t34.join("table34.json")).unwrap()).unwrap();
    assert!(rows[0]["dist_t10"].as_f64().unwrap() > 0.0 && rows[0]["cd"].as_f64().unwrap() > 0.0);
    eval_shards_merge_into_one_run(&eval34, &t34, &[2]);

    // bad input
    std::fs::write(frames.join("timestamps.txt"), "0.0\n1.0\n1.0\n").unwrap();
    fails(
        &[
            "caspr",
            "canonicalize",
            "--model",
            m,
            "--input",
            frames.to_str().unwrap(),
            "--out",
            root.join("bad").to_str().unwrap(),
        ],
        &["timestamps.txt", "increase strictly"],
    );
    std::fs::write(frames.join("f1.xyz"), "nan nan nan\n").unwrap();
    fails(
        &[
            "caspr",
            "canonicalize",
            "--model",
            m,
            "--input",
            frames.to_str().unwrap(),
            "--out",
            root.join("bad").to_str().unwrap(),
        ],
        &["f1.xyz", "NaN"],
    );
    let empty_meshes = root.join("no-meshes");
    std::fs::create_dir_all(&empty_meshes).unwrap();
    std::fs::write(empty_meshes.join("flat.off"), "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n").unwrap();
    fails(
        &[
            "caspr",
            "data",
            "render",
            "--meshes",
            empty_meshes.to_str().unwrap(),
            "--out",
            root.join("bad-data").to_str().unwrap(),
        ],
        &["flat.off", "no faces"],
    );
    fails(
        &[
            "caspr",
            "data",
            "render",
            "--meshes",
            "debian:boats",
            "--out",
            root.join("bad-data").to_str().unwrap(),
        ],
        &["boats"],
    );
}

/// The Debian categories end to end (CI installs the packages; a category whose package is
/// missing is skipped). Chairs are CC0/CC-BY; airplanes and cars are GPL data, rendered here
/// and never committed.
#[test]
fn debian_categories_render_from_their_packages() {
    let categories = [
        (
            "chairs",
            "/usr/share/sweethome3d/furniture",
            "sweethome3d-furniture",
            "Sweet Home 3D catalog",
        ),
        (
            "airplanes",
            "/usr/share/games/flightgear/AI/Aircraft",
            "flightgear-data-ai",
            "FlightGear",
        ),
        ("cars", "/usr/share/games/torcs/cars", "torcs-data", "TORCS"),
    ];
    for (category, dir, package, source) in categories {
        if !Path::new(dir).is_dir() {
            eprintln!("skipped debian:{category}: {package} is not installed");
            continue;
        }
        let out_dir = tmp(&format!("debian-{category}"));
        let out = ok(&[
            "caspr",
            "data",
            "render",
            "--meshes",
            &format!("debian:{category}"),
            "--max-objects",
            "3",
            "--sequences",
            "1",
            "--frames",
            "3",
            "--points",
            "200",
            "--out",
            out_dir.to_str().unwrap(),
        ]);
        assert!(out.contains("3 objects"), "{category}: {out}");
        let index = std::fs::read_to_string(out_dir.join("dataset.json")).unwrap();
        assert!(
            index.contains(source) && index.contains(&format!("\"{category}\"")),
            "{category}: {index}"
        );
    }
}

/// The shipped CaSPR models and the committed chair data are found from any working
/// directory, as the other methods' defaults are.
#[test]
fn shipped_defaults_are_found_from_any_directory() {
    let root = tmp("defaults");
    let frames = root.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let mut rng = motionkit_base::rng::Rng::new(5);
    for f in 0..2 {
        let text: String = (0..64)
            .map(|_| {
                let p: Vec<f64> = (0..3).map(|_| rng.uniform(-0.3, 0.3)).collect();
                format!("{} {} {}\n", p[0], p[1], p[2])
            })
            .collect();
        std::fs::write(frames.join(format!("f{f}.xyz")), text).unwrap();
    }
    std::fs::write(frames.join("timestamps.txt"), "0.0\n1.0\n").unwrap();
    let out_dir = root.join("canon");
    let o = Command::new(env!("CARGO_BIN_EXE_motionkit"))
        .current_dir(&root)
        .args(["-q", "caspr", "canonicalize", "--input", "frames", "--points", "64", "--out"])
        .arg(&out_dir)
        .output()
        .expect("run motionkit");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(out_dir.join("tnocs.npz").is_file());
}

/// `caspr eval` (`args` without `--out`) in `count` shards, merged (given in reverse order),
/// writes the files of the whole run in `whole`, byte for byte; merging a shard twice or
/// without shard 0 is refused.
fn eval_shards_merge_into_one_run(args: &[&str], whole: &Path, counts: &[usize]) {
    let reference = tree(whole);
    for &count in counts {
        let shards: Vec<PathBuf> = (0..count)
            .map(|i| whole.with_file_name(format!("{}-s{i}of{count}", whole.display())))
            .collect();
        for (i, s) in shards.iter().enumerate() {
            let shard = format!("{i}/{count}");
            let out = ok(&[args, &["--shard", &shard, "--out", s.to_str().unwrap()]].concat());
            assert!(out.contains(&format!("shard {shard}:")), "{out}");
            assert!(!s.join("index.html").exists(), "a shard writes no tables");
        }
        let merged = whole.with_file_name(format!("{}-merged{count}", whole.display()));
        let dirs: Vec<&str> = shards.iter().rev().map(|s| s.to_str().unwrap()).collect();
        ok(&[&["merge", "--out", merged.to_str().unwrap(), "--from"][..], &dirs].concat());
        let got = tree(&merged);
        assert_eq!(got.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
        for (name, bytes) in &reference {
            assert!(
                bytes == &got[name],
                "{name} differs between {count} merged shards and one run"
            );
        }
        let again = merged.with_file_name(format!("{}-again", merged.display()));
        fails(
            &["merge", "--out", again.to_str().unwrap(), "--from", dirs[0], dirs[0]],
            &["is also given as"],
        );
        fails(&["merge", "--out", again.to_str().unwrap(), "--from", dirs[0]], &["missing"]);
    }
}

#[test]
fn render_shards_merge_into_the_bytes_of_one_render() {
    let root = tmp("shards");
    let meshes = root.join("meshes");
    write_meshes(&meshes);
    let render = |out: &Path, shard: &str| {
        ok(&[
            "caspr",
            "data",
            "render",
            "--meshes",
            meshes.to_str().unwrap(),
            "--sequences",
            "2",
            "--frames",
            "3",
            "--points",
            "128",
            "--shard",
            shard,
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let whole = root.join("whole");
    render(&whole, "0/1");
    let reference = tree(&whole);
    for count in [2, 3] {
        let shards: Vec<PathBuf> =
            (0..count).map(|i| root.join(format!("s{i}of{count}"))).collect();
        for (i, s) in shards.iter().enumerate() {
            render(s, &format!("{i}/{count}"));
        }
        let merged = root.join(format!("merged{count}"));
        let mut args = vec![
            "merge".to_string(),
            "--out".into(),
            merged.display().to_string(),
            "--from".into(),
        ];
        args.extend(shards.iter().rev().map(|s| s.display().to_string()));
        ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
        let got = tree(&merged);
        assert_eq!(got.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
        for (name, bytes) in &reference {
            assert!(
                bytes == &got[name],
                "{name} differs between {count} merged shards and one render"
            );
        }
    }
}
