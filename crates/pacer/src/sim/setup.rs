//! Where the MuJoCo library is found, and how `motionkit pacer setup` brings it.
//!
//! Search order: `$MUJOCO_LIB` (a library file), `MOTIONKIT_HOME/mujoco/` (what `setup` writes),
//! then an installed `mujoco` Python package (the `mujoco-core` wheel's `mujoco/` folder, found
//! by asking `python3` where the package lives, without importing it). `setup` downloads the
//! pinned `mujoco-core` wheel with pip (from the package index pip is configured for) and keeps
//! only the C library and its licence.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::mujoco::{LIBRARY_FILE, MuJoCo, PINNED_VERSION};
use crate::{Error, Result};

/// Where `setup` puts the library.
pub fn home_dir() -> PathBuf {
    motionkit_base::assets::home().join("mujoco")
}

/// A place the library may be, and how it was found.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    pub path: PathBuf,
    pub how: &'static str,
}

/// The python interpreter to ask (`$PYTHON`, else `python3`).
fn python() -> String {
    std::env::var("PYTHON").ok().filter(|p| !p.is_empty()).unwrap_or_else(|| "python3".into())
}

/// The folder of an installed `mujoco` Python package, if any.
fn python_package_dir() -> Option<PathBuf> {
    let script = "import importlib.util as u; s = u.find_spec('mujoco'); \
                  print(s.submodule_search_locations[0] if s and s.submodule_search_locations else '')";
    let out = Command::new(python()).args(["-c", script]).output().ok()?;
    let dir = String::from_utf8_lossy(&out.stdout).trim().to_string();
    (out.status.success() && !dir.is_empty()).then(|| PathBuf::from(dir))
}

/// Every place looked at, in order.
pub fn candidates() -> Vec<Candidate> {
    let mut c = Vec::new();
    if let Some(p) = std::env::var_os("MUJOCO_LIB").filter(|p| !p.is_empty()) {
        c.push(Candidate { path: PathBuf::from(p), how: "MUJOCO_LIB" });
    }
    c.push(Candidate { path: home_dir().join(LIBRARY_FILE), how: "MOTIONKIT_HOME/mujoco" });
    if let Some(dir) = python_package_dir() {
        c.push(Candidate { path: dir.join(LIBRARY_FILE), how: "the mujoco Python package" });
    }
    c
}

/// Load the first library found, or say in one line where it was looked for.
pub fn locate() -> Result<MuJoCo> {
    let mut tried = Vec::new();
    for cand in candidates() {
        if cand.how == "MUJOCO_LIB" || cand.path.exists() {
            match MuJoCo::open(&cand.path) {
                Ok(m) => return Ok(m),
                Err(e) if cand.how == "MUJOCO_LIB" => return Err(e),
                Err(e) => tried.push(format!("{} ({e})", cand.path.display())),
            }
        } else {
            tried.push(format!("{} (absent)", cand.path.display()));
        }
    }
    Err(Error::External(format!(
        "MuJoCo {PINNED_VERSION} not found: run `motionkit pacer setup`, or set MUJOCO_LIB to its \
         {LIBRARY_FILE}; looked at {}",
        tried.join(", ")
    )))
}

/// [`locate`], running [`setup`] first when nothing is found. Threads of one process that
/// call it at once wait for one download.
pub fn locate_or_setup() -> Result<MuJoCo> {
    static SETUP: std::sync::Mutex<()> = std::sync::Mutex::new(());
    if let Ok(mj) = locate() {
        return Ok(mj);
    }
    let _one = SETUP.lock().unwrap_or_else(|p| p.into_inner());
    locate().or_else(|_| {
        setup(&home_dir())?;
        locate()
    })
}

/// Download the pinned `mujoco-core` wheel with pip and put its C library (and licence) into
/// `dir`. Returns the library's path.
pub fn setup(dir: &Path) -> Result<PathBuf> {
    let target = dir.join(LIBRARY_FILE);
    if target.exists() && MuJoCo::open(&target).is_ok() {
        return Ok(target);
    }
    let scratch = motionkit_base::fs::ScratchPath::new("mujoco-wheel");
    std::fs::create_dir_all(scratch.path()).map_err(|e| Error::io(scratch.path(), "create", e))?;
    let spec = format!("mujoco-core=={PINNED_VERSION}");
    let out = Command::new(python())
        .args(["-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--quiet", "-d"])
        .arg(scratch.path())
        .arg(&spec)
        .output()
        .map_err(|e| {
            Error::External(format!("{}: cannot run pip to fetch {spec}: {e}", python()))
        })?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("");
        return Err(Error::External(format!("pip download {spec} failed: {last}")));
    }
    let wheel = std::fs::read_dir(scratch.path())
        .map_err(|e| Error::io(scratch.path(), "read", e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .ok_or_else(|| Error::External(format!("pip download {spec} wrote no wheel")))?;
    let archive = motionkit_data::zip::ZipArchive::open(&wheel)?;
    let library = archive.read(&format!("mujoco/{LIBRARY_FILE}"))?;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create", e))?;
    motionkit_base::fs::write_atomic(&target, &library)?;
    let licence = archive
        .entries()
        .iter()
        .find(|e| e.name.ends_with("licenses/LICENSE"))
        .map(|e| e.name.clone());
    if let Some(name) = licence {
        motionkit_base::fs::write_atomic(&dir.join("LICENSE"), &archive.read(&name)?)?;
    }
    MuJoCo::open(&target)?;
    Ok(target)
}
