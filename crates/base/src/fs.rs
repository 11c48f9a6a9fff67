//! Files written so that a reader never sees half of one and nothing a user wrote is replaced
//! by a partial file: a temporary file in the same directory, fsync, then rename. And scratch
//! paths that go away with their owner ([`ScratchPath`]).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Write `bytes` to `path` atomically, creating the parent directory if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create directory", e))?;
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    // unique per call, so that threads writing one file at once do not share a temporary
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.{}.{call}.tmp", std::process::id()));
    let written = (|| {
        let mut file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, "create", e))?;
        file.write_all(bytes).map_err(|e| Error::io(&tmp, "write", e))?;
        file.sync_all().map_err(|e| Error::io(&tmp, "sync", e))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, "rename into place", e))
    })();
    if written.is_err() {
        // a failed write leaves no temporary behind (each call's has its own name)
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Read a whole file as text, with an error naming it.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, "read", e))
}

/// A scratch path under the system's temporary directory, named by a prefix and the process id
/// (so two processes never share one), for a directory or a file that goes away with its owner:
/// whatever was written there is removed when this is dropped. [`ScratchPath::new`] creates
/// nothing (whoever writes there does) and removes a leftover of the same name first. When it is dropped while the
/// thread panics (a failing test), what is there is kept and its path printed, to be looked at.
#[derive(Debug)]
pub struct ScratchPath {
    /// What is removed: the path itself, or the directory made for a file ([`Self::file`]).
    root: PathBuf,
    path: PathBuf,
}

impl ScratchPath {
    /// `<temp>/<prefix>-<pid>`, with nothing there.
    pub fn new(prefix: &str) -> Self {
        let path = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
        remove(&path);
        Self { root: path.clone(), path }
    }

    /// The file `name` holding `bytes`, alone in a scratch directory of its own
    /// (`<temp>/<prefix>-<name>-<pid>/<name>`), for readers that go by the file's name. The
    /// path is the file's; the directory goes with it.
    pub fn file(prefix: &str, name: &str, bytes: &[u8]) -> Result<Self> {
        let mut scratch = Self::new(&format!("{prefix}-{name}"));
        scratch.path = scratch.root.join(name);
        write_atomic(&scratch.path, bytes)?;
        Ok(scratch)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl std::ops::Deref for ScratchPath {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for ScratchPath {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl Drop for ScratchPath {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if self.root.exists() {
                eprintln!("kept the scratch path {} for inspection", self.root.display());
            }
        } else {
            remove(&self.root);
        }
    }
}

/// Removes the directory (with everything in it) or file at `path`, if there is one.
fn remove(path: &Path) {
    let _ = match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.is_dir() => std::fs::remove_dir_all(path),
        Ok(_) => std::fs::remove_file(path),
        Err(_) => Ok(()),
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_whole_files_and_leaves_no_temporary() {
        let dir = ScratchPath::new("motionkit-base-fs");
        let path = dir.join("sub").join("a.txt");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(read_text(&path).unwrap(), "second");
        let names: Vec<_> =
            std::fs::read_dir(dir.join("sub")).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
        // a write that cannot rename into place (a directory is there) leaves no temporary
        let blocked = dir.join("sub").join("blocked");
        std::fs::create_dir_all(blocked.join("inside")).unwrap();
        assert!(write_atomic(&blocked, b"x").is_err());
        let names: Vec<_> =
            std::fs::read_dir(dir.join("sub")).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
        let err = read_text(&dir.join("missing.txt")).unwrap_err().to_string();
        assert!(err.contains("missing.txt") && err.contains("cannot read"), "{err}");
    }

    /// Threads writing one file at once each rename a whole file into place: the file ends as
    /// one of them wrote it, and no temporary is left.
    #[test]
    fn concurrent_atomic_writes_of_one_file_leave_one_whole_file() {
        let dir = ScratchPath::new("motionkit-base-fs-concurrent");
        let path = dir.join("shared.txt");
        let texts: Vec<String> = (0..8).map(|t| format!("{t}").repeat(100_000)).collect();
        std::thread::scope(|scope| {
            for text in &texts {
                let path = &path;
                scope.spawn(move || {
                    for _ in 0..5 {
                        write_atomic(path, text.as_bytes()).unwrap();
                    }
                });
            }
        });
        assert!(texts.contains(&read_text(&path).unwrap()), "a torn file");
        assert_eq!(std::fs::read_dir(&*dir).unwrap().count(), 1, "a temporary was left");
    }

    /// A scratch directory is removed with its files when dropped, and a scratch file (alone or
    /// in a directory of its own) too; they are kept when dropped during a panic; and two made with one prefix in turn do not see
    /// each other's files.
    #[test]
    fn scratch_paths_go_away_with_their_owner_unless_panicking() {
        let dir = ScratchPath::new("motionkit-base-scratch");
        let file = dir.join("a").join("b.txt");
        write_atomic(&file, b"x").unwrap();
        let path = dir.path().to_path_buf();
        drop(dir);
        assert!(!path.exists(), "{} still exists", path.display());
        let file = ScratchPath::new("motionkit-base-scratch-file");
        write_atomic(&file, b"w").unwrap();
        let path = file.path().to_path_buf();
        drop(file);
        assert!(!path.exists(), "{} still exists", path.display());
        let named = ScratchPath::file("motionkit-base-scratch", "named.txt", b"v").unwrap();
        assert_eq!(named.file_name().unwrap(), "named.txt");
        assert_eq!(read_text(&named).unwrap(), "v");
        let parent = named.parent().unwrap().to_path_buf();
        drop(named);
        assert!(!parent.exists(), "{} still exists", parent.display());

        let kept = std::panic::catch_unwind(|| {
            let dir = ScratchPath::new("motionkit-base-scratch-panic");
            write_atomic(&dir.join("c.txt"), b"y").unwrap();
            let path = dir.path().to_path_buf();
            std::panic::panic_any(path);
        })
        .unwrap_err()
        .downcast::<PathBuf>()
        .unwrap();
        assert!(kept.join("c.txt").exists());
        std::fs::remove_dir_all(&*kept).unwrap();

        let first = ScratchPath::new("motionkit-base-scratch-again");
        write_atomic(&first.join("old.txt"), b"z").unwrap();
        // never dropped, as if its process had been killed
        std::mem::forget(first);
        let second = ScratchPath::new("motionkit-base-scratch-again");
        assert!(!second.join("old.txt").exists(), "a leftover was not removed");
    }
}
