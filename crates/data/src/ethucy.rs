//! Reader for the ETH/UCY pedestrian text format (`frame id x y` per line) into a [`Scene`],
//! resampled to a target rate.

use std::collections::BTreeMap;
use std::path::Path;

use crate::scene::{Scene, Track};
use crate::{Result, invalid};

/// Read an ETH/UCY-style file: whitespace- or comma-separated `frame ped_id x y` rows (extra
/// columns ignored, `#` comments allowed). `fps` converts frame numbers to seconds; every track
/// is linearly resampled onto a common grid of `1/out_hz` s; a gap longer than `max_gap_s`
/// splits a track in two.
pub fn read(path: &Path, fps: f64, out_hz: f64, radius: f64, max_gap_s: f64) -> Result<Scene> {
    if !(fps.is_finite() && fps > 0.0) {
        return Err(invalid(path, format!("--fps: expected a positive frame rate, found {fps}")));
    }
    let text =
        std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read: {e}")))?;
    let mut by_id: BTreeMap<i64, Vec<(f64, [f64; 2])>> = BTreeMap::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> =
            line.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
        let nums: Option<Vec<f64>> =
            cols.iter().take(4).map(|c| c.parse::<f64>().ok().filter(|v| v.is_finite())).collect();
        match nums {
            Some(v) if v.len() == 4 => {
                by_id.entry(v[1] as i64).or_default().push((v[0] / fps, [v[2], v[3]]))
            }
            _ => {
                return Err(invalid(
                    path,
                    format!(
                        "line {}: expected 4 numeric columns 'frame id x y', found '{}'",
                        ln + 1,
                        line.chars().take(60).collect::<String>()
                    ),
                ));
            }
        }
    }
    if by_id.is_empty() {
        return Err(invalid(path, "no rows: expected lines of 'frame id x y'"));
    }
    let t0 = by_id.values().flat_map(|v| v.iter().map(|r| r.0)).fold(f64::INFINITY, f64::min);
    let dt = 1.0 / out_hz;
    let mut agents = Vec::new();
    let mut frames = 0;
    for (id, mut rows) in by_id {
        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
        rows.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
        // split at long gaps
        let mut pieces: Vec<Vec<(f64, [f64; 2])>> = vec![vec![]];
        for r in rows {
            if let Some(&(tp, _)) = pieces.last().unwrap().last()
                && r.0 - tp > max_gap_s
            {
                pieces.push(vec![]);
            }
            pieces.last_mut().unwrap().push(r);
        }
        for piece in pieces.into_iter().filter(|p| p.len() >= 2) {
            let first = ((piece[0].0 - t0) / dt - 1e-9).ceil() as usize;
            let last = ((piece[piece.len() - 1].0 - t0) / dt + 1e-9).floor() as usize;
            if last < first {
                continue;
            }
            let mut xy = Vec::with_capacity(last - first + 1);
            let mut k = 0;
            for f in first..=last {
                let t = t0 + f as f64 * dt;
                while k + 2 < piece.len() && piece[k + 1].0 < t {
                    k += 1;
                }
                let (ta, a) = piece[k];
                let (tb, b) = piece[k + 1];
                let u = ((t - ta) / (tb - ta)).clamp(0.0, 1.0);
                xy.push([a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])]);
            }
            frames = frames.max(last + 1);
            agents.push(Track { id: id as u32, radius, first_frame: first, xy });
        }
    }
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "ethucy".into());
    let s = Scene { name, dt, frames, agents, obstacles: vec![], map: None };
    s.validate(path)?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_and_resamples_eth_format() {
        let dir = std::env::temp_dir().join(format!("mk-eth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("biwi_eth.txt");
        // 2.5 Hz annotation (frame step 10 at fps 25): ped 1 walks +x at 1 m/s, ped 2 starts later
        let mut s = String::from("# frame id x y\n");
        for k in 0..5 {
            s.push_str(&format!("{}\t1.0\t{:.2}\t0.0\n", 10 * k, 0.4 * k as f64));
        }
        for k in 2..5 {
            s.push_str(&format!("{} 2 5.0 {:.2}\n", 10 * k, -0.4 * (k - 2) as f64));
        }
        std::fs::write(&p, s).unwrap();
        let sc = read(&p, 25.0, 10.0, 0.3, 2.0).unwrap();
        assert_eq!(sc.agents.len(), 2);
        let a = &sc.agents[0];
        assert_eq!((a.first_frame, a.xy.len()), (0, 17)); // 1.6 s at 10 Hz
        assert!((a.xy[5][0] - 0.5).abs() < 1e-9 && a.xy[5][1].abs() < 1e-12);
        let b = &sc.agents[1];
        assert_eq!(b.first_frame, 8);
        assert!((b.xy[4][1] + 0.4).abs() < 1e-9);
        assert!((sc.dt - 0.1).abs() < 1e-12);
        // bad row
        std::fs::write(&p, "0 1 0.0 0.0\n10 1 x 0.0\n").unwrap();
        let e = read(&p, 25.0, 10.0, 0.3, 2.0).unwrap_err().to_string();
        assert!(e.contains("biwi_eth.txt") && e.contains("line 2"), "{e}");
    }
}
