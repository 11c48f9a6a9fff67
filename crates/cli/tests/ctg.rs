//! `motionkit ctg` as a user runs it: train a tiny model, sample a scene of the committed SUMO
//! data under a rule file (pictures, plans and per-rule satisfaction), evaluate with the STRIVE
//! latent baseline, and the one-line errors bad rules get.

use motionkit_base::fs::ScratchPath;
use std::path::PathBuf;
use std::process::Command;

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
    ScratchPath::new(&format!("mk-ctg-{name}"))
}

fn ok(args: &[&str]) -> String {
    let (c, out, err) = run(args);
    assert_eq!(c, 0, "motionkit {args:?} failed: {err}");
    out
}

fn repo(p: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(p).display().to_string()
}

#[test]
fn train_sample_and_evaluate_with_rules() {
    let ckpt = tmp("ckpt");
    let c = ckpt.display().to_string();
    ok(&["ctg", "train", "--config", "tiny", "--steps", "10", "--out", &c]);
    let rules = tmp("rules.toml");
    std::fs::write(
        &rules,
        "[[rule]]\nname = \"slow\"\nformula = \"always(speed <= 5)\"\n\n[[rule]]\nformula = \"always(gap_ahead >= 2 * speed)\"\nvehicles = \"ego\"\n",
    )
    .unwrap();
    let out = tmp("sample");
    let text = ok(&[
        "ctg",
        "sample",
        "--ckpt",
        &c,
        "--scene",
        &repo("data/strive-sample/test.jsonl"),
        "--index",
        "3",
        "--rules",
        &rules.display().to_string(),
        "--samples",
        "2",
        "--steps",
        "4",
        "--out",
        &out.display().to_string(),
    ]);
    assert!(text.contains("slow (`always(speed <= 5)`)"), "{text}");
    assert!(text.contains("`always(gap_ahead >= 2 * speed)`"), "{text}");
    for f in ["scene.png", "rollout.gif", "plans.json", "satisfaction.md"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let plans: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("plans.json")).unwrap()).unwrap();
    assert_eq!(plans["plans"]["states"].as_array().unwrap().len(), 2);
    // the ego rule constrains exactly one vehicle
    let applies = plans["plans"]["applies"][1].as_array().unwrap();
    assert_eq!(applies.iter().filter(|v| v.as_bool() == Some(true)).count(), 1);

    let report = tmp("eval");
    let text = ok(&[
        "ctg",
        "eval",
        "--ckpt",
        &c,
        "--scenes",
        "1",
        "--samples",
        "2",
        "--steps",
        "2",
        "--latent-steps",
        "2",
        "--tradeoff",
        "1",
        "--out",
        &report.display().to_string(),
    ]);
    assert!(text.contains("cvae-latent"), "{text}");
    let rows: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("tablectg.json")).unwrap()).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 6 * 5);
    assert!(report.join("tradeoff.png").is_file());
}

#[test]
fn bad_rules_and_scenes_are_one_line_errors() {
    let rules = tmp("bad.txt");
    let out_dir = tmp("bad-out");
    let out = out_dir.display().to_string();
    let scene = repo("data/strive-sample/test.jsonl");
    let fails = |text: &str, extra: &[&str], expect: &[&str]| {
        std::fs::write(&rules, text).unwrap();
        let r = rules.display().to_string();
        let mut args = vec![
            "ctg",
            "sample",
            "--scene",
            scene.as_str(),
            "--rules",
            r.as_str(),
            "--out",
            out.as_str(),
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = run(&args);
        assert_eq!(code, 1, "{err}");
        assert_eq!(err.lines().filter(|l| l.starts_with("error: ")).count(), 1, "{err}");
        for e in expect {
            assert!(err.contains(e), "{err} should mention {e}");
        }
    };
    fails("always(speed <=)", &[], &[":1: rule", "column 16", "expected a signal"]);
    fails("always(lane_change <= 1)", &[], &["unknown signal `lane_change`"]);
    fails("always[0,30](speed <= 15)", &[], &["past the horizon"]);
    fails("always(speed <= 15)", &["--index", "100000"], &["--index 100000"]);
    fails("always(speed <= 15)", &["--id", "nope"], &["no scene with id `nope`"]);
}
