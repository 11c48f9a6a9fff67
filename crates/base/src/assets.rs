//! Where the shipped models, sample datasets and examples are found, wherever the binary is.
//!
//! A shipped asset has a name relative to an asset root: `models/trace-small`,
//! `data/strive-sample`, `examples/rules/city.toml`. The roots, searched in this order:
//!
//! 1. `$MOTIONKIT_HOME`, by default the platform's data directory (`$XDG_DATA_HOME/motionkit`,
//!    else `~/.local/share/motionkit`; `~/Library/Application Support/motionkit` on macOS),
//!    where `motionkit models install` copies them;
//! 2. next to the executable: `motionkit-assets/` beside it, then `../share/motionkit` (an
//!    unpacked release archive, a container image);
//! 3. the source tree the binary was built from, if it still exists (`cargo run`, `cargo
//!    install --path crates/cli` from a checkout).
//!
//! Paths shown to a user (help, messages, written files) never contain the build path: a
//! shipped default is shown by its name ([`shown`]).

use std::path::{Path, PathBuf};

/// The top-level directories of an asset root.
pub const ROOT_DIRS: [&str; 3] = ["models", "data", "examples"];

/// Which kind of root an asset was found in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RootKind {
    Home,
    BesideExecutable,
    SourceTree,
}

impl std::fmt::Display for RootKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RootKind::Home => "MOTIONKIT_HOME",
            RootKind::BesideExecutable => "beside the executable",
            RootKind::SourceTree => "source tree",
        })
    }
}

/// One place assets are looked up.
#[derive(Clone, Debug)]
pub struct Root {
    pub kind: RootKind,
    pub dir: PathBuf,
}

/// The source tree the binary was built from (this crate is `crates/base` in it).
fn source_tree() -> PathBuf {
    let tree = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    tree.canonicalize().unwrap_or(tree)
}

/// `$MOTIONKIT_HOME`, or the platform's data directory for motionkit.
pub fn home() -> PathBuf {
    if let Some(h) = std::env::var_os("MOTIONKIT_HOME").filter(|h| !h.is_empty()) {
        return PathBuf::from(h);
    }
    let user_home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(|| ".".into());
    if cfg!(target_os = "macos") {
        return user_home.join("Library/Application Support/motionkit");
    }
    match std::env::var_os("XDG_DATA_HOME").filter(|d| !d.is_empty()) {
        Some(d) => PathBuf::from(d).join("motionkit"),
        None => user_home.join(".local/share/motionkit"),
    }
}

/// The roots in search order (those that do not exist included, except the source tree).
pub fn roots() -> Vec<Root> {
    let mut roots = vec![Root { kind: RootKind::Home, dir: home() }];
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.canonicalize().ok())
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        let share = exe_dir.parent().map(|p| p.join("share/motionkit"));
        for dir in std::iter::once(exe_dir.join("motionkit-assets")).chain(share) {
            roots.push(Root { kind: RootKind::BesideExecutable, dir });
        }
    }
    let tree = source_tree();
    if tree.join("Cargo.toml").is_file() {
        roots.push(Root { kind: RootKind::SourceTree, dir: tree });
    }
    roots
}

/// Whether `name` names a shipped asset (starts with one of [`ROOT_DIRS`]).
pub fn is_asset_name(name: &Path) -> bool {
    name.is_relative()
        && name.components().next().is_some_and(|c| ROOT_DIRS.iter().any(|d| c.as_os_str() == *d))
}

/// The first root holding `name`, with the path there.
pub fn find(name: &str) -> Option<(Root, PathBuf)> {
    roots().into_iter().find_map(|r| {
        let p = r.dir.join(name);
        p.exists().then_some((r, p))
    })
}

/// The path of shipped asset `name`; a clear error naming where it was looked for when no
/// root has it.
pub fn locate(name: &str) -> crate::Result<PathBuf> {
    find(name).map(|(_, p)| p).ok_or_else(|| {
        let looked: Vec<String> = roots()
            .iter()
            .filter(|r| r.kind != RootKind::SourceTree)
            .map(|r| r.dir.display().to_string())
            .collect();
        crate::Error::Invalid(format!(
            "{name}: not found in {} (nor in the source tree motionkit was built from); run \
             `motionkit models install --from DIR` with a checkout or an unpacked release \
             archive, or set MOTIONKIT_HOME",
            looked.join(", ")
        ))
    })
}

/// A path as the user gave it, or, when it does not exist as given and names a shipped asset
/// (`models/...`, `data/...`, `examples/...`), where that asset is found. A missing path that
/// is no asset name comes back unchanged, for the command to report.
pub fn resolve(path: &Path) -> PathBuf {
    if path.exists() || !is_asset_name(path) {
        return path.to_path_buf();
    }
    find(&path.to_string_lossy()).map(|(_, p)| p).unwrap_or_else(|| path.to_path_buf())
}

/// How to show `path` to a user: a path inside an asset root by its asset name
/// (`models/trace-small`), anything else as it is.
pub fn shown(path: &Path) -> String {
    let canonical = path.canonicalize().ok();
    for r in roots() {
        let Ok(dir) = r.dir.canonicalize() else { continue };
        let rel = canonical.as_deref().and_then(|c| c.strip_prefix(&dir).ok());
        if let Some(rel) = rel.filter(|rel| is_asset_name(rel)) {
            return rel.display().to_string();
        }
    }
    path.display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn asset_names_are_relative_paths_under_the_root_dirs() {
        assert!(is_asset_name(Path::new("models/trace-small")));
        assert!(is_asset_name(Path::new("data/strive-sample")));
        assert!(is_asset_name(Path::new("examples/rules/city.toml")));
        assert!(!is_asset_name(Path::new("/models/trace-small")));
        assert!(!is_asset_name(Path::new("mymodels/x")));
        assert!(!is_asset_name(Path::new("out/att")));
    }

    #[test]
    fn the_source_tree_is_a_root_and_shown_paths_carry_no_build_path() {
        let (root, p) = find("models/trace-small").expect("the checkout ships trace-small");
        assert!(p.join("config.toml").exists(), "{root:?}");
        assert_eq!(shown(&p), "models/trace-small");
        assert_eq!(
            resolve(Path::new("models/trace-small")).canonicalize().unwrap(),
            p.canonicalize().unwrap()
        );
        // a path that exists as given is kept; a missing non-asset path too
        assert_eq!(resolve(Path::new("/nonexistent/x")), PathBuf::from("/nonexistent/x"));
        let e = locate("models/no-such-model").unwrap_err().to_string();
        assert!(e.contains("models/no-such-model") && e.contains("models install"), "{e}");
        assert!(!e.contains(env!("CARGO_MANIFEST_DIR")), "{e}");
    }
}
