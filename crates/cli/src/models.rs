//! `motionkit models list | install | path`: the shipped checkpoints, sample datasets and
//! examples, and where this binary finds them (`motionkit_base::assets`).

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use motionkit_base::assets::{self, ROOT_DIRS, RootKind};

#[derive(Subcommand, Debug)]
pub enum ModelsCmd {
    /// Every shipped model, dataset and example directory, and where it is found.
    List,
    /// Copy the shipped models, datasets and examples into MOTIONKIT_HOME (or --to), from a
    /// checkout or an unpacked release archive (--from), so that the binary works anywhere.
    Install(InstallArgs),
    /// Print where a shipped asset is found: `trace-small`, `models/trace-small`,
    /// `data/strive-sample`.
    Path {
        /// The asset's name.
        name: String,
    },
}

#[derive(Args, Debug)]
pub struct InstallArgs {
    /// A directory holding `models/`, `data/` and `examples/`: a motionkit checkout or an
    /// unpacked release archive's `share/motionkit` (`tools/release.sh` builds one). Default: the first
    /// root other than the target that has them.
    #[arg(long)]
    from: Option<PathBuf>,
    /// Where to install (default: MOTIONKIT_HOME, else the platform's data directory).
    #[arg(long)]
    to: Option<PathBuf>,
    /// Replace assets already installed there (otherwise they are kept and reported).
    #[arg(long)]
    force: bool,
}

pub fn run(cmd: ModelsCmd) -> anyhow::Result<()> {
    match cmd {
        ModelsCmd::List => list(),
        ModelsCmd::Install(a) => install(a),
        ModelsCmd::Path { name } => {
            let name = if assets::is_asset_name(Path::new(&name)) {
                name
            } else {
                format!("models/{name}")
            };
            println!("{}", assets::locate(&name)?.display());
            Ok(())
        }
    }
}

/// The asset directories a root holds (`models/x`, `data/y`, `examples`), sorted.
fn entries(root: &Path) -> Vec<String> {
    let mut v = vec![];
    for top in ROOT_DIRS {
        let dir = root.join(top);
        if top == "examples" {
            if dir.is_dir() {
                v.push(top.to_string());
            }
            continue;
        }
        let Ok(rd) = std::fs::read_dir(&dir) else { continue };
        for e in rd.flatten().filter(|e| e.path().is_dir()) {
            v.push(format!("{top}/{}", e.file_name().to_string_lossy()));
        }
    }
    v.sort();
    v
}

fn dir_bytes(p: &Path) -> u64 {
    match std::fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => std::fs::read_dir(p)
            .map(|rd| rd.flatten().map(|e| dir_bytes(&e.path())).sum())
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}

fn list() -> anyhow::Result<()> {
    let roots = assets::roots();
    println!("search order:");
    for r in &roots {
        let state = if r.dir.is_dir() { "" } else { " (absent)" };
        let dir = if r.kind == RootKind::SourceTree {
            "the checkout it was built from".into()
        } else {
            r.dir.display().to_string()
        };
        println!("  {}: {dir}{state}", r.kind);
    }
    let mut names: Vec<String> = roots.iter().flat_map(|r| entries(&r.dir)).collect();
    names.sort();
    names.dedup();
    if names.is_empty() {
        println!("no shipped asset found: run `motionkit models install --from DIR`");
        return Ok(());
    }
    for name in names {
        let (root, path) = assets::find(&name).expect("listed from a root");
        println!("{name:<32} {:>7.1} MB  {}", dir_bytes(&path) as f64 / 1e6, root.kind);
    }
    Ok(())
}

/// Copy a file or directory tree to `to` through a temporary sibling, renamed at the end. A
/// checkpoint's `train/` directory (optimizer snapshots of a local training run) is left out.
fn copy_tree(from: &Path, to: &Path, is_model: bool) -> anyhow::Result<()> {
    fn copy(from: &Path, to: &Path, is_model: bool) -> std::io::Result<()> {
        if from.is_dir() {
            std::fs::create_dir_all(to)?;
            for e in std::fs::read_dir(from)? {
                let e = e?;
                if is_model && e.file_name() == "train" && e.path().is_dir() {
                    continue;
                }
                copy(&e.path(), &to.join(e.file_name()), is_model)?;
            }
            Ok(())
        } else {
            std::fs::copy(from, to).map(|_| ())
        }
    }
    let name = to.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = to.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    copy(from, &tmp, is_model).map_err(|e| {
        anyhow::anyhow!("{}: cannot copy to {}: {e}", from.display(), tmp.display())
    })?;
    std::fs::rename(&tmp, to)
        .map_err(|e| anyhow::anyhow!("{}: cannot rename into place: {e}", to.display()))?;
    Ok(())
}

fn install(a: InstallArgs) -> anyhow::Result<()> {
    let to = a.to.unwrap_or_else(assets::home);
    let from = match a.from {
        Some(f) => f,
        None => assets::roots()
            .into_iter()
            .map(|r| r.dir)
            .find(|d| !entries(d).is_empty() && !same_dir(d, &to))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "no shipped assets to install from: pass --from DIR (a motionkit checkout or \
                     an unpacked release archive)"
                )
            })?,
    };
    let names = entries(&from);
    if names.is_empty() {
        anyhow::bail!(
            "{}: holds no models/, data/ or examples/ directory; expected a motionkit checkout or an unpacked release archive",
            from.display()
        );
    }
    if same_dir(&from, &to) {
        anyhow::bail!("--from and --to are the same directory ({})", to.display());
    }
    let (mut copied, mut kept) = (0, vec![]);
    for name in &names {
        let target = to.join(name);
        if target.exists() && !a.force {
            kept.push(name.clone());
            continue;
        }
        std::fs::create_dir_all(target.parent().expect("asset names have a parent"))?;
        if target.exists() {
            std::fs::remove_dir_all(&target)?;
        }
        copy_tree(&from.join(name), &target, name.starts_with("models/"))?;
        copied += 1;
    }
    println!("installed {copied} of {} assets into {}", names.len(), to.display());
    if !kept.is_empty() {
        println!("kept {} already there (--force replaces them): {}", kept.len(), kept.join(", "));
    }
    Ok(())
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}
