//! The binary outside the checkout: shipped models and data found in MOTIONKIT_HOME and beside
//! the executable, `motionkit models`, and no build path in what it prints or writes.

use motionkit_base::fs::ScratchPath;
use std::path::Path;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_motionkit");

fn tmp(name: &str) -> ScratchPath {
    let d = ScratchPath::new(&format!("mk-install-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The checkout, as the binary would have compiled it in.
fn build_tree() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
        .display()
        .to_string()
}

fn output(mut cmd: Command) -> (i32, String, String) {
    // A freshly copied binary can be briefly "busy": another test thread that forks between our
    // copy's write and its close holds the write descriptor until its child execs (ETXTBSY).
    let mut tries = 0;
    let o = loop {
        match cmd.output() {
            Err(e) if e.kind() == std::io::ErrorKind::ExecutableFileBusy && tries < 50 => {
                tries += 1;
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            other => break other.unwrap(),
        }
    };
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

fn assert_no_build_path(what: &str, text: &str) {
    for needle in [build_tree().as_str(), env!("CARGO_MANIFEST_DIR"), "/../../"] {
        assert!(!text.contains(needle), "{what} shows the build path {needle}:\n{text}");
    }
}

/// The subcommands listed under "Commands:" in a help text.
fn subcommands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next().map(String::from))
        .filter(|c| c != "help")
        .collect()
}

#[test]
fn no_help_text_shows_the_build_path() {
    let mut families = vec![vec![]];
    let (_, top, _) = output({
        let mut c = Command::new(BIN);
        c.arg("--help");
        c
    });
    let mut checked = 0;
    while let Some(prefix) = families.pop() {
        let mut c = Command::new(BIN);
        c.args(&prefix).arg("--help");
        let (code, help, err) = output(c);
        assert_eq!(code, 0, "{prefix:?} --help: {err}");
        assert_no_build_path(&format!("motionkit {} --help", prefix.join(" ")), &help);
        checked += 1;
        for sub in subcommands(&help) {
            let mut next = prefix.clone();
            next.push(sub);
            families.push(next);
        }
    }
    assert!(subcommands(&top).len() >= 8 && checked > 40, "{checked} help texts");
}

#[test]
fn a_copied_binary_finds_installed_models_anywhere() {
    let root = tmp("copy");
    let (bin_dir, home, work) = (root.join("bin"), root.join("home"), root.join("work"));
    for d in [&bin_dir, &work] {
        std::fs::create_dir_all(d).unwrap();
    }
    let bin = bin_dir.join("motionkit");
    std::fs::copy(BIN, &bin).unwrap();
    let mk = |home: &Path| {
        let mut c = Command::new(&bin);
        c.current_dir(&work).env("MOTIONKIT_HOME", home).env_remove("MOTIONKIT_BODY");
        c
    };
    // install from the checkout into MOTIONKIT_HOME
    let mut c = mk(&home);
    c.args(["models", "install"]);
    let (code, out, err) = output(c);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("installed") && out.contains(&home.display().to_string()), "{out}");
    for name in [
        "models/trace-small/config.toml",
        "models/body",
        "data/strive-sample",
        "examples/rules/city.toml",
    ] {
        assert!(home.join(name).exists(), "{name} was not installed");
    }
    // a second install keeps what is there
    let mut c = mk(&home);
    c.args(["models", "install"]);
    let (code, out, _) = output(c);
    assert!(code == 0 && out.contains("kept") && out.contains("--force"), "{out}");
    // MOTIONKIT_HOME comes first
    let mut c = mk(&home);
    c.args(["models", "path", "trace-small"]);
    let (code, out, err) = output(c);
    assert_eq!(code, 0, "{err}");
    assert_eq!(Path::new(out.trim()), home.join("models/trace-small"));
    let mut c = mk(&home);
    c.args(["models", "list"]);
    let (_, out, _) = output(c);
    assert!(
        out.lines().any(|l| l.starts_with("models/strive-small") && l.ends_with("MOTIONKIT_HOME")),
        "{out}"
    );
    assert_no_build_path("models list", &out);
    // the demo in an empty directory, on the installed models
    let mut c = mk(&home);
    c.args(["-q", "demo", "--steps", "2", "--no-strive", "--no-ctg", "--no-pacer"]);
    let (code, out, err) = output(c);
    assert_eq!(code, 0, "{out}{err}");
    assert!(work.join("out/demo/guided.png").exists() && work.join("out/demo/humor").is_dir());
    assert_no_build_path("demo", &out);
    // beside the executable: ../share/motionkit of an unpacked archive
    let share = root.join("share/motionkit");
    let mut c = mk(&home);
    c.arg("models").arg("install").arg("--from").arg(&home).arg("--to").arg(&share);
    assert_eq!(output(c).0, 0);
    let empty = root.join("empty-home");
    let mut c = mk(&empty);
    c.args(["models", "path", "data/strive-sample"]);
    let (code, out, err) = output(c);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        Path::new(out.trim()).canonicalize().unwrap(),
        share.join("data/strive-sample").canonicalize().unwrap()
    );
    // what is found nowhere is a clear error, naming the places and the way out
    let mut c = mk(&home);
    c.args(["models", "path", "no-such-model"]);
    let (code, _, err) = output(c);
    assert_eq!(code, 1);
    assert!(err.contains("models/no-such-model") && err.contains("models install"), "{err}");
    assert_no_build_path("the error", &err);
    let mut c = mk(&home);
    c.args(["models", "install", "--from"]).arg(&work);
    let (code, _, err) = output(c);
    assert!(code == 1 && err.contains("holds no models/"), "{err}");
}
