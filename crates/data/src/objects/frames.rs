//! A user's own point cloud sequence: a directory of one file per frame (`.ply`, `.xyz` /
//! `.txt` with `x y z` per line (further columns ignored), or `.npy` `[N, >=3]`), in file-name
//! order, with timestamps from `--timestamps FILE` (one number per line), a
//! `timestamps.txt` in the directory, or 0..5 s evenly when neither exists.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result};

use crate::mesh::read_ply;
use crate::npz::read_npy;

/// Frames as read.
#[derive(Clone, Debug, PartialEq)]
pub struct ObservedSequence {
    pub files: Vec<PathBuf>,
    pub frames: Vec<Vec<[f32; 3]>>,
    /// Seconds, strictly increasing.
    pub times: Vec<f64>,
    /// Non-finite points dropped per frame.
    pub dropped: Vec<usize>,
}

fn is_frame(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "ply" | "xyz" | "txt" | "npy"))
        && p.file_name().is_some_and(|n| n != "timestamps.txt")
}

/// Read one frame file (non-finite points kept; the caller drops them).
pub fn read_frame(path: &Path) -> Result<Vec<[f32; 3]>> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "ply" => Ok(read_ply(path)?.vertices),
        "npy" => {
            let a = read_npy(path)?;
            let values =
                a.as_f64().ok_or_else(|| Error::invalid(path.display(), "not a numeric array"))?;
            let [n, c] = a.shape[..] else {
                return Err(Error::invalid(
                    path.display(),
                    format!("shape {:?}, expected [N, 3] (or more columns)", a.shape),
                ));
            };
            if c < 3 {
                return Err(Error::invalid(
                    path.display(),
                    format!("shape [{n}, {c}]: needs at least 3 columns"),
                ));
            }
            Ok((0..n).map(|i| [0, 1, 2].map(|k| values[i * c + k] as f32)).collect())
        }
        _ => {
            let text = motionkit_base::fs::read_text(path)?;
            let mut out = Vec::new();
            for (no, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let v: Vec<f32> = line
                    .split(|c: char| c.is_whitespace() || c == ',')
                    .filter(|w| !w.is_empty())
                    .take(3)
                    .map(|w| w.parse().unwrap_or(f32::NAN))
                    .collect();
                if v.len() < 3 {
                    return Err(Error::invalid(
                        format!("{}:{}", path.display(), no + 1),
                        "expected 'x y z'",
                    ));
                }
                out.push([v[0], v[1], v[2]]);
            }
            Ok(out)
        }
    }
}

/// Read a sequence directory (see the module docs).
pub fn read_sequence(dir: &Path, timestamps: Option<&Path>) -> Result<ObservedSequence> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, "list", e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| is_frame(p))
        .collect();
    files.sort();
    if files.len() < 2 {
        return Err(Error::invalid(
            dir.display(),
            format!(
                "{} frame files (.ply, .xyz, .txt, .npy); a sequence needs at least 2",
                files.len()
            ),
        ));
    }
    let mut frames = Vec::with_capacity(files.len());
    let mut dropped = Vec::with_capacity(files.len());
    for f in &files {
        let points = read_frame(f)?;
        let finite: Vec<[f32; 3]> =
            points.iter().copied().filter(|p| p.iter().all(|c| c.is_finite())).collect();
        if finite.is_empty() {
            return Err(Error::invalid(
                f.display(),
                if points.is_empty() {
                    "the frame has no points"
                } else {
                    "every point of the frame is NaN or infinite"
                },
            ));
        }
        dropped.push(points.len() - finite.len());
        frames.push(finite);
    }
    let stamp_file = timestamps
        .map(Path::to_path_buf)
        .or_else(|| Some(dir.join("timestamps.txt")).filter(|p| p.is_file()));
    let times = match stamp_file {
        Some(p) => {
            let text = motionkit_base::fs::read_text(&p)?;
            let mut times = Vec::new();
            for (no, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
                let t: f64 =
                    line.trim().parse().ok().filter(|t: &f64| t.is_finite()).ok_or_else(|| {
                        Error::invalid(
                            format!("{}:{}", p.display(), no + 1),
                            format!("'{}' is not a time in seconds", line.trim()),
                        )
                    })?;
                times.push(t);
            }
            if times.len() != files.len() {
                return Err(Error::invalid(
                    p.display(),
                    format!("{} timestamps for {} frames", times.len(), files.len()),
                ));
            }
            if let Some(k) = (1..times.len()).find(|&k| times[k] <= times[k - 1]) {
                return Err(Error::invalid(
                    p.display(),
                    format!(
                        "timestamps must increase strictly (frame {k}: {} after {}); sort the frames or fix duplicates",
                        times[k],
                        times[k - 1]
                    ),
                ));
            }
            times
        }
        None => (0..files.len()).map(|k| 5.0 * k as f64 / (files.len() - 1) as f64).collect(),
    };
    Ok(ObservedSequence { files, frames, times, dropped })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_read_in_name_order_with_timestamps_and_bad_input_is_named() {
        let dir = motionkit_base::fs::ScratchPath::new("motionkit-frames");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("b.xyz"), "1 2 3\nnan 0 0\n4,5,6\n").unwrap();
        crate::mesh::write_ply(&dir.join("a.ply"), &[0.0, 0.0, 1.0], None, &[]).unwrap();
        let s = read_sequence(&dir, None).unwrap();
        assert_eq!(s.frames[0], vec![[0.0, 0.0, 1.0]]);
        assert_eq!(s.frames[1], vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(s.dropped, vec![0, 1]);
        assert_eq!(s.times, vec![0.0, 5.0]);
        std::fs::write(dir.join("timestamps.txt"), "0.5\n0.5\n").unwrap();
        let err = read_sequence(&dir, None).unwrap_err().to_string();
        assert!(err.contains("increase strictly"), "{err}");
        std::fs::write(dir.join("timestamps.txt"), "0.1\n0.3\n").unwrap();
        assert_eq!(read_sequence(&dir, None).unwrap().times, vec![0.1, 0.3]);
        std::fs::write(dir.join("c.txt"), "nan nan nan\n").unwrap();
        let err = read_sequence(&dir, None).unwrap_err().to_string();
        assert!(err.contains("c.txt") && err.contains("NaN"), "{err}");
    }
}
