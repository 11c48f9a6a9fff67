//! Reader for the ETH/UCY pedestrian text format (`frame id x y` per line) into a [`Scene`],
//! resampled to a target rate.

use std::collections::BTreeMap;
use std::path::Path;

use crate::scene::{Scene, Track};
use crate::{Result, invalid};

/// What to do with two rows of the same pedestrian at the same frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Dedupe {
    /// Refuse the file, naming the lines (the default: nothing is guessed silently).
    #[default]
    Refuse,
    /// Average the positions of the rows, and say how many there were.
    Mean,
}

/// How a file is read and resampled.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Frame numbers per second of the file.
    pub fps: f64,
    /// Rate of the resampled tracks.
    pub out_hz: f64,
    /// Agent radius in metres.
    pub radius: f64,
    /// A gap longer than this (seconds) splits a track in two.
    pub max_gap_s: f64,
    pub dedupe: Dedupe,
}

impl ImportOptions {
    pub fn new(fps: f64) -> Self {
        Self { fps, out_hz: 10.0, radius: 0.3, max_gap_s: 2.0, dedupe: Dedupe::Refuse }
    }
}

/// A read scene and what the reader noticed on the way.
#[derive(Clone, Debug)]
pub struct Import {
    pub scene: Scene,
    /// Whether the first line was a header (`frame,id,x,y`) and skipped.
    pub header: bool,
    /// Rows averaged into another row of the same pedestrian and frame (`Dedupe::Mean`).
    pub duplicates_averaged: usize,
    /// Median speed over every resampled step of every track, m/s.
    pub median_speed: f64,
}

/// Median walking speeds outside this range (m/s) suggest a wrong `--fps` or unit.
pub const PLAUSIBLE_SPEED: (f64, f64) = (0.2, 3.0);

impl Import {
    /// Warnings for the user: an implausible median speed.
    pub fn warnings(&self, fps: f64) -> Vec<String> {
        let (lo, hi) = PLAUSIBLE_SPEED;
        let v = self.median_speed;
        if (lo..=hi).contains(&v) {
            return vec![];
        }
        vec![format!(
            "the median walking speed is {v:.2} m/s, outside the plausible {lo}-{hi} m/s: \
             check --fps ({fps}; speeds scale with it) and that positions are in metres"
        )]
    }
}

const COLUMNS: [&str; 4] = ["frame", "id", "x", "y"];

/// One row: time (s), position, and its line number for messages.
#[derive(Clone, Copy, Debug)]
struct Row {
    t: f64,
    xy: [f64; 2],
    line: usize,
}

/// Whether `cols` is a header: four leading columns of which none is a number.
fn is_header(cols: &[&str]) -> bool {
    cols.len() >= 4 && cols.iter().take(4).all(|c| c.parse::<f64>().is_err())
}

/// The four numbers of one data line, or a message naming the column and the value.
fn parse_row(cols: &[&str], line: usize) -> std::result::Result<[f64; 4], String> {
    if cols.len() < 4 {
        return Err(format!(
            "line {line}: expected 4 columns 'frame id x y' (separated by spaces, tabs or commas), \
             found {}",
            cols.len()
        ));
    }
    let mut v = [0.0; 4];
    for (k, name) in COLUMNS.iter().enumerate() {
        let value = cols[k].parse::<f64>().map_err(|_| {
            format!("line {line}, column {} ({name}): '{}' is not a number", k + 1, cols[k])
        })?;
        if !value.is_finite() {
            return Err(format!(
                "line {line}, column {} ({name}): '{}' is not a finite number",
                k + 1,
                cols[k]
            ));
        }
        v[k] = value;
    }
    Ok(v)
}

/// Rows of each pedestrian, in the file's order.
fn read_rows(path: &Path, fps: f64) -> Result<(BTreeMap<i64, Vec<Row>>, bool)> {
    let text =
        std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read: {e}")))?;
    let mut by_id: BTreeMap<i64, Vec<Row>> = BTreeMap::new();
    let (mut header, mut first) = (false, true);
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> =
            line.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
        if std::mem::take(&mut first) && is_header(&cols) {
            header = true;
            continue;
        }
        let v = parse_row(&cols, ln + 1).map_err(|m| invalid(path, m))?;
        if v[1].fract() != 0.0 {
            return Err(invalid(
                path,
                format!("line {}, column 2 (id): '{}' is not a whole number", ln + 1, cols[1]),
            ));
        }
        by_id.entry(v[1] as i64).or_default().push(Row {
            t: v[0] / fps,
            xy: [v[2], v[3]],
            line: ln + 1,
        });
    }
    if by_id.is_empty() {
        return Err(invalid(path, "no rows: expected lines of 'frame id x y'"));
    }
    Ok((by_id, header))
}

/// Sorts one pedestrian's rows by time and resolves rows at the same frame. Returns the number
/// of rows averaged away, or the duplicates found when refusing.
fn resolve_duplicates(
    rows: &mut Vec<Row>,
    dedupe: Dedupe,
) -> std::result::Result<usize, Vec<(usize, usize)>> {
    rows.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.line.cmp(&b.line)));
    let mut out: Vec<(Row, usize)> = Vec::with_capacity(rows.len());
    let mut clashes = Vec::new();
    for r in rows.iter() {
        match out.last_mut() {
            Some((prev, n)) if (r.t - prev.t).abs() < 1e-9 => {
                clashes.push((prev.line, r.line));
                // running mean of the positions
                *n += 1;
                let k = *n as f64;
                for i in 0..2 {
                    prev.xy[i] += (r.xy[i] - prev.xy[i]) / k;
                }
            }
            _ => out.push((*r, 1)),
        }
    }
    if !clashes.is_empty() && dedupe == Dedupe::Refuse {
        return Err(clashes);
    }
    *rows = out.into_iter().map(|(r, _)| r).collect();
    Ok(clashes.len())
}

/// Read an ETH/UCY-style file: `frame ped_id x y` rows separated by spaces, tabs or commas
/// (extra columns ignored, `#` comments and one header line allowed). `fps` converts frame
/// numbers to seconds; every track is linearly resampled onto a common grid of `1/out_hz` s; a
/// gap longer than `max_gap_s` splits a track in two. Two rows of one pedestrian at one frame
/// are refused (or averaged, [`Dedupe::Mean`]); a file that yields no track of two or more
/// resampled steps is refused.
pub fn read(path: &Path, o: &ImportOptions) -> Result<Import> {
    let fps = o.fps;
    if !(fps.is_finite() && fps > 0.0) {
        return Err(invalid(path, format!("--fps: expected a positive frame rate, found {fps}")));
    }
    let (mut by_id, header) = read_rows(path, fps)?;
    let mut averaged = 0;
    for (id, rows) in by_id.iter_mut() {
        averaged += resolve_duplicates(rows, o.dedupe).map_err(|clashes| {
            let (a, b) = clashes[0];
            let more = if clashes.len() > 1 {
                format!(" (and {} more for this pedestrian)", clashes.len() - 1)
            } else {
                String::new()
            };
            invalid(
                path,
                format!(
                    "pedestrian {id} has two rows at the same frame: lines {a} and {b}{more}; \
                     fix the file or pass --dedupe mean to average them"
                ),
            )
        })?;
    }
    let t0 = by_id.values().flat_map(|v| v.iter().map(|r| r.t)).fold(f64::INFINITY, f64::min);
    let dt = 1.0 / o.out_hz;
    let mut agents = Vec::new();
    let mut frames = 0;
    for (id, rows) in by_id {
        for piece in split_at_gaps(rows, o.max_gap_s).into_iter().filter(|p| p.len() >= 2) {
            let first = ((piece[0].t - t0) / dt - 1e-9).ceil() as usize;
            let last = ((piece[piece.len() - 1].t - t0) / dt + 1e-9).floor() as usize;
            if last <= first {
                continue;
            }
            frames = frames.max(last + 1);
            let xy = resample(&piece, t0, dt, first, last);
            agents.push(Track { id: id as u32, radius: o.radius, first_frame: first, xy });
        }
    }
    if agents.is_empty() {
        return Err(invalid(
            path,
            format!(
                "no usable track: no pedestrian has two samples at most {} s apart that span a \
                 {dt} s step at --fps {fps}; check --fps (frames per second of the frame numbers)",
                o.max_gap_s
            ),
        ));
    }
    let median_speed = median_speed(&agents, dt);
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "ethucy".into());
    let scene = Scene { name, dt, frames, agents, obstacles: vec![], map: None };
    scene.validate(path)?;
    Ok(Import { scene, header, duplicates_averaged: averaged, median_speed })
}

fn split_at_gaps(rows: Vec<Row>, max_gap_s: f64) -> Vec<Vec<Row>> {
    let mut pieces: Vec<Vec<Row>> = vec![vec![]];
    for r in rows {
        if let Some(prev) = pieces.last().unwrap().last()
            && r.t - prev.t > max_gap_s
        {
            pieces.push(vec![]);
        }
        pieces.last_mut().unwrap().push(r);
    }
    pieces
}

/// Positions of `piece` at grid steps `first..=last` (time `t0 + f dt`), linearly interpolated.
fn resample(piece: &[Row], t0: f64, dt: f64, first: usize, last: usize) -> Vec<[f64; 2]> {
    let mut xy = Vec::with_capacity(last - first + 1);
    let mut k = 0;
    for f in first..=last {
        let t = t0 + f as f64 * dt;
        while k + 2 < piece.len() && piece[k + 1].t < t {
            k += 1;
        }
        let (a, b) = (piece[k], piece[k + 1]);
        let u = ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0);
        xy.push([a.xy[0] + u * (b.xy[0] - a.xy[0]), a.xy[1] + u * (b.xy[1] - a.xy[1])]);
    }
    xy
}

fn median_speed(agents: &[Track], dt: f64) -> f64 {
    let mut speeds: Vec<f64> = agents
        .iter()
        .flat_map(|a| a.xy.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / dt))
        .collect();
    speeds.sort_by(|a, b| a.total_cmp(b));
    speeds.get(speeds.len() / 2).copied().unwrap_or(0.0)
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
        let sc = read(&p, &ImportOptions::new(25.0)).unwrap().scene;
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
        let e = read(&p, &ImportOptions::new(25.0)).unwrap_err().to_string();
        assert!(e.contains("biwi_eth.txt") && e.contains("line 2, column 3 (x): 'x'"), "{e}");
        std::fs::write(&p, "0 1 0.0 0.0\n10 1 NaN 0.0\n").unwrap();
        let e = read(&p, &ImportOptions::new(25.0)).unwrap_err().to_string();
        assert!(e.contains("line 2, column 3 (x): 'NaN' is not a finite number"), "{e}");
    }

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("mk-eth2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// 2.5 Hz rows of one pedestrian walking +x at `speed` m/s, frame step 10 at 25 fps.
    fn walk(sep: &str, speed: f64) -> String {
        (0..6)
            .map(|k| format!("{}{sep}1{sep}{:.3}{sep}0.0\n", 10 * k, 0.4 * speed * k as f64))
            .collect()
    }

    #[test]
    fn headers_and_separators_are_accepted() {
        for (name, text) in [
            ("comma.csv", format!("frame,id,x,y\n{}", walk(",", 1.0))),
            ("tab.txt", format!("frame\tped\tx\ty\n{}", walk("\t", 1.0))),
            ("plain.txt", walk(" ", 1.0)),
        ] {
            let imp = read(&write(name, &text), &ImportOptions::new(25.0)).unwrap();
            assert_eq!(imp.header, name != "plain.txt", "{name}");
            assert_eq!(imp.scene.agents.len(), 1, "{name}");
            assert!((imp.median_speed - 1.0).abs() < 1e-6, "{name}: {}", imp.median_speed);
            assert!(imp.warnings(25.0).is_empty());
        }
        // a header anywhere but first is a bad row, named
        let e = read(
            &write("late.csv", &format!("{}frame,id,x,y\n", walk(",", 1.0))),
            &ImportOptions::new(25.0),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line 7, column 1 (frame): 'frame' is not a number"), "{e}");
    }

    #[test]
    fn duplicate_rows_are_refused_or_averaged() {
        let text = format!("{}20 1 5.0 0.0\n", walk(" ", 1.0));
        let p = write("dup.txt", &text);
        let e = read(&p, &ImportOptions::new(25.0)).unwrap_err().to_string();
        assert!(
            e.contains("pedestrian 1")
                && e.contains("lines 3 and 7")
                && e.contains("--dedupe mean"),
            "{e}"
        );
        let o = ImportOptions { dedupe: Dedupe::Mean, ..ImportOptions::new(25.0) };
        let imp = read(&p, &o).unwrap();
        assert_eq!(imp.duplicates_averaged, 1);
        // frame 20 (t = 0.8 s, step 8 at 10 Hz): the mean of x = 0.8 and x = 5.0
        assert!(
            (imp.scene.agents[0].xy[8][0] - 2.9).abs() < 1e-9,
            "{:?}",
            imp.scene.agents[0].xy[8]
        );
    }

    #[test]
    fn frame_rates_that_cannot_be_right_are_caught() {
        let p = write("rate.txt", &walk(" ", 1.0));
        // 0.001 fps: samples 10 000 s apart, every track split at the 2 s gaps
        let e = read(&p, &ImportOptions::new(0.001)).unwrap_err().to_string();
        assert!(e.contains("no usable track") && e.contains("--fps"), "{e}");
        let e = read(&p, &ImportOptions::new(-10.0)).unwrap_err().to_string();
        assert!(e.contains("found -10"), "{e}");
        // frame numbers at 25 fps read as 62.5: every speed 2.5x too high (1.4 -> 3.5 m/s),
        // warned with the measured value
        let imp = read(&write("fast.txt", &walk(" ", 1.4)), &ImportOptions::new(62.5)).unwrap();
        let w = imp.warnings(62.5);
        assert!(w.len() == 1 && w[0].contains("3.50 m/s"), "{w:?}");
    }
}
