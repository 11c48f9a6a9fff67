//! Readers of the formats pedestrian datasets come in, into a [`Scene`] resampled to a target
//! rate: the ETH/UCY text format (`frame id x y` per line), the BIWI `obsmat.txt` matrix,
//! trajnet++ ndjson and the Stanford Drone Dataset's `annotations.txt`. Every format becomes
//! the same rows (time, pedestrian, position), checked the same way.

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

/// The file format.
#[derive(Clone, Debug, PartialEq, Default)]
pub enum Format {
    /// `frame id x y` per line (spaces, tabs or commas; extra columns ignored).
    #[default]
    EthUcy,
    /// BIWI `obsmat.txt`: `frame id pos_x pos_z pos_y v_x v_z v_y` per line (metres).
    Obsmat,
    /// trajnet++ ndjson: one JSON object per line, `{"track": {"f", "p", "x", "y"}}` rows
    /// (`{"scene": ...}` lines are skipped).
    Trajnet,
    /// Stanford Drone Dataset `annotations.txt`: `track xmin ymin xmax ymax frame lost occluded
    /// generated "label"` in pixels; the box centre, scaled by `metres_per_pixel` (image y
    /// down becomes world y up), of rows with `label` that are not lost.
    Sdd { metres_per_pixel: f64, label: String },
}

/// How a file is read and resampled.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    pub format: Format,
    /// Frame numbers per second of the file.
    pub fps: f64,
    /// Rate of the resampled tracks.
    pub out_hz: f64,
    /// Agent radius in metres.
    pub radius: f64,
    /// A gap longer than this (seconds) splits a track in two.
    pub max_gap_s: f64,
    pub dedupe: Dedupe,
    pub interpolation: Interpolation,
}

/// How tracks are resampled between the file's samples.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Interpolation {
    /// Straight segments: velocity jumps at every sample, so a 2.5 Hz file resampled to 10 Hz
    /// has acceleration spikes every fourth step that no pedestrian makes.
    Linear,
    /// Cubic Hermite through the samples, each tangent the central difference of its
    /// neighbours (one-sided at a track's ends): continuous velocity, and exact on straight
    /// walks at constant speed.
    #[default]
    Cubic,
}

impl ImportOptions {
    pub fn new(fps: f64) -> Self {
        Self {
            format: Format::EthUcy,
            fps,
            out_hz: 10.0,
            radius: 0.3,
            max_gap_s: 2.0,
            dedupe: Dedupe::Refuse,
            interpolation: Interpolation::default(),
        }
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

/// A parsed data line: frame number, pedestrian id, position.
type Sample = (f64, f64, [f64; 2]);

/// Rows of each pedestrian, in the file's order, and whether a header line was skipped.
fn read_rows(path: &Path, o: &ImportOptions) -> Result<(BTreeMap<i64, Vec<Row>>, bool)> {
    let text =
        std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read: {e}")))?;
    let mut by_id: BTreeMap<i64, Vec<Row>> = BTreeMap::new();
    let (mut header, mut first) = (false, true);
    let mut labels = std::collections::BTreeSet::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let sample = match &o.format {
            Format::Trajnet => trajnet_row(line, ln + 1),
            Format::EthUcy | Format::Obsmat | Format::Sdd { .. } => {
                let cols: Vec<&str> = line
                    .split(|c: char| c.is_whitespace() || c == ',')
                    .filter(|s| !s.is_empty())
                    .collect();
                if std::mem::take(&mut first) && is_header(&cols) {
                    header = true;
                    continue;
                }
                match &o.format {
                    Format::Obsmat => obsmat_row(&cols, ln + 1),
                    Format::Sdd { metres_per_pixel, label } => {
                        sdd_row(&cols, ln + 1, *metres_per_pixel, label, &mut labels)
                    }
                    _ => parse_row(&cols, ln + 1).map(|v| Some((v[0], v[1], [v[2], v[3]]))),
                }
            }
        }
        .map_err(|m| invalid(path, m))?;
        let Some((frame, id, xy)) = sample else { continue };
        if id.fract() != 0.0 {
            return Err(invalid(
                path,
                format!("line {}: pedestrian id {id} is not a whole number", ln + 1),
            ));
        }
        by_id.entry(id as i64).or_default().push(Row { t: frame / o.fps, xy, line: ln + 1 });
    }
    if by_id.is_empty() {
        let what = match &o.format {
            Format::EthUcy => "lines of 'frame id x y'".to_string(),
            Format::Obsmat => "lines of 'frame id pos_x pos_z pos_y v_x v_z v_y'".to_string(),
            Format::Trajnet => "lines of {\"track\": {\"f\", \"p\", \"x\", \"y\"}}".to_string(),
            Format::Sdd { label, .. } => format!(
                "rows labelled \"{label}\" that are not lost (labels found: {})",
                labels.into_iter().collect::<Vec<_>>().join(", ")
            ),
        };
        return Err(invalid(path, format!("no rows: expected {what}")));
    }
    Ok((by_id, header))
}

/// A finite number from column `k` (1-based in messages) named `name`.
fn number(cols: &[&str], k: usize, name: &str, line: usize) -> std::result::Result<f64, String> {
    let v = cols[k].parse::<f64>().map_err(|_| {
        format!("line {line}, column {} ({name}): '{}' is not a number", k + 1, cols[k])
    })?;
    if !v.is_finite() {
        return Err(format!(
            "line {line}, column {} ({name}): '{}' is not a finite number",
            k + 1,
            cols[k]
        ));
    }
    Ok(v)
}

fn obsmat_row(cols: &[&str], line: usize) -> std::result::Result<Option<Sample>, String> {
    const NAMES: [&str; 8] = ["frame", "id", "pos_x", "pos_z", "pos_y", "v_x", "v_z", "v_y"];
    if cols.len() != 8 {
        return Err(format!(
            "line {line}: expected the 8 columns of obsmat.txt ({}), found {}",
            NAMES.join(" "),
            cols.len()
        ));
    }
    let v = |k: usize| number(cols, k, NAMES[k], line);
    Ok(Some((v(0)?, v(1)?, [v(2)?, v(4)?])))
}

fn sdd_row(
    cols: &[&str],
    line: usize,
    metres_per_pixel: f64,
    label: &str,
    labels: &mut std::collections::BTreeSet<String>,
) -> std::result::Result<Option<Sample>, String> {
    const NAMES: [&str; 9] =
        ["track", "xmin", "ymin", "xmax", "ymax", "frame", "lost", "occluded", "generated"];
    if cols.len() < 10 {
        return Err(format!(
            "line {line}: expected the 10 columns of an SDD annotations.txt ({} \"label\"), found {}",
            NAMES.join(" "),
            cols.len()
        ));
    }
    let found = cols[9..].join(" ").trim_matches('"').to_string();
    let v = |k: usize| number(cols, k, NAMES[k], line);
    let (lost, frame, id) = (v(6)?, v(5)?, v(0)?);
    if found != label {
        labels.insert(found);
        return Ok(None);
    }
    if lost != 0.0 {
        return Ok(None);
    }
    let (x, y) = (0.5 * (v(1)? + v(3)?), 0.5 * (v(2)? + v(4)?));
    Ok(Some((frame, id, [x * metres_per_pixel, -y * metres_per_pixel])))
}

fn trajnet_row(line_text: &str, line: usize) -> std::result::Result<Option<Sample>, String> {
    let v: serde_json::Value = serde_json::from_str(line_text)
        .map_err(|e| format!("line {line}: not a JSON object ({e})"))?;
    if v.get("scene").is_some() {
        return Ok(None);
    }
    let track = v.get("track").ok_or_else(|| {
        format!(
            "line {line}: expected {{\"track\": ...}} or {{\"scene\": ...}}, found {}",
            line_text.chars().take(80).collect::<String>()
        )
    })?;
    let field = |k: &str| -> std::result::Result<f64, String> {
        track.get(k).and_then(serde_json::Value::as_f64).filter(|x| x.is_finite()).ok_or_else(
            || {
                format!(
                    "line {line}: track field \"{k}\": expected a finite number, found {}",
                    track.get(k).map_or("nothing".into(), |x| x.to_string())
                )
            },
        )
    };
    Ok(Some((field("f")?, field("p")?, [field("x")?, field("y")?])))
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
    if let Format::Sdd { metres_per_pixel, .. } = &o.format
        && !(metres_per_pixel.is_finite() && *metres_per_pixel > 0.0)
    {
        return Err(invalid(
            path,
            format!("--metres-per-pixel: expected a positive scale, found {metres_per_pixel}"),
        ));
    }
    let (mut by_id, header) = read_rows(path, o)?;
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
            let xy = resample(&piece, t0, dt, first..=last, o.interpolation);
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

/// Positions of `piece` at grid steps `frames` (time `t0 + f dt`), interpolated as `how` says.
fn resample(
    piece: &[Row],
    t0: f64,
    dt: f64,
    frames: std::ops::RangeInclusive<usize>,
    how: Interpolation,
) -> Vec<[f64; 2]> {
    let samples: Vec<(f64, [f64; 2])> = piece.iter().map(|r| (r.t, r.xy)).collect();
    interpolate(&samples, frames.map(|f| t0 + f as f64 * dt), how)
}

/// Positions at `times` of a track known at `samples` (time, position; at least two, times
/// increasing), interpolated as `how` says; times outside the samples are held at the ends.
pub fn interpolate(
    samples: &[(f64, [f64; 2])],
    times: impl Iterator<Item = f64>,
    how: Interpolation,
) -> Vec<[f64; 2]> {
    let n = samples.len();
    assert!(n >= 2, "interpolation needs two samples");
    // tangent (velocity) at sample k: central difference, one-sided at the ends
    let tangent = |k: usize| {
        let (a, b) = (samples[k.saturating_sub(1)], samples[(k + 1).min(n - 1)]);
        [(b.1[0] - a.1[0]) / (b.0 - a.0), (b.1[1] - a.1[1]) / (b.0 - a.0)]
    };
    let mut k = 0;
    times
        .map(|t| {
            while k + 2 < n && samples[k + 1].0 < t {
                k += 1;
            }
            let ((ta, pa), (tb, pb)) = (samples[k], samples[k + 1]);
            let h = tb - ta;
            let u = ((t - ta) / h).clamp(0.0, 1.0);
            match how {
                Interpolation::Linear => std::array::from_fn(|c| pa[c] + u * (pb[c] - pa[c])),
                Interpolation::Cubic => {
                    let (ma, mb) = (tangent(k), tangent(k + 1));
                    let (u2, u3) = (u * u, u * u * u);
                    let (h00, h10) = (2.0 * u3 - 3.0 * u2 + 1.0, u3 - 2.0 * u2 + u);
                    let (h01, h11) = (-2.0 * u3 + 3.0 * u2, u3 - u2);
                    std::array::from_fn(|c| {
                        h00 * pa[c] + h10 * h * ma[c] + h01 * pb[c] + h11 * h * mb[c]
                    })
                }
            }
        })
        .collect()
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
        let dir = motionkit_base::fs::ScratchPath::new("mk-eth");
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

    #[test]
    fn cubic_resampling_passes_the_samples_without_acceleration_spikes() {
        // 2.5 Hz samples of a walk around a circle of radius 4 m at 1.2 m/s
        let rows: String = (0..20)
            .map(|k| {
                let a = 1.2 * 0.4 * k as f64 / 4.0;
                format!("{} 1 {:.6} {:.6}\n", 10 * k, 4.0 * a.cos(), 4.0 * a.sin())
            })
            .collect();
        let p = write("circle.txt", &rows);
        let track = |how| {
            let o = ImportOptions { interpolation: how, ..ImportOptions::new(25.0) };
            read(&p, &o).unwrap().scene.agents.remove(0).xy
        };
        let (cubic, linear) = (track(Interpolation::Cubic), track(Interpolation::Linear));
        for k in 0..20 {
            let a = 1.2 * 0.4 * k as f64 / 4.0;
            let want = [4.0 * a.cos(), 4.0 * a.sin()];
            for xy in [&cubic[4 * k], &linear[4 * k]] {
                assert!((xy[0] - want[0]).abs() < 1e-5 && (xy[1] - want[1]).abs() < 1e-5);
            }
        }
        // the largest acceleration (second difference at 10 Hz) away from the ends: the walk's
        // own is v^2 / r = 0.36 m/s^2
        let peak = |xy: &[[f64; 2]]| {
            (8..xy.len() - 8)
                .map(|i| {
                    let a = [0, 1].map(|c| (xy[i + 1][c] - 2.0 * xy[i][c] + xy[i - 1][c]) / 0.01);
                    a[0].hypot(a[1])
                })
                .fold(0.0, f64::max)
        };
        assert!(peak(&cubic) < 0.5, "cubic peak {}", peak(&cubic));
        assert!(peak(&linear) > 1.0, "linear peak {}", peak(&linear));
    }

    fn write(name: &str, text: &str) -> motionkit_base::fs::ScratchPath {
        motionkit_base::fs::ScratchPath::file("mk-eth2", name, text.as_bytes()).unwrap()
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

    /// Two pedestrians walking +x at 1.25 m/s for 2 s, as (frame at 25 fps, id, x, y).
    fn two_walkers() -> Vec<(u32, u32, f64, f64)> {
        (0..6)
            .flat_map(|k| [(10 * k, 1, 0.5 * k as f64, 0.0), (10 * k, 2, 0.5 * k as f64, 3.0)])
            .collect()
    }

    fn check_walkers(import: &Import) {
        let s = &import.scene;
        assert_eq!(s.agents.iter().map(|a| a.id).collect::<Vec<_>>(), vec![1, 2]);
        assert!((import.median_speed - 1.25).abs() < 1e-6, "{}", import.median_speed);
        let last = s.agents[1].xy.last().unwrap();
        assert!((last[0] - 2.5).abs() < 1e-9 && (last[1] - 3.0).abs() < 1e-9, "{last:?}");
    }

    fn read_as(format: Format, name: &str, text: &str) -> Result<Import> {
        read(&write(name, text), &ImportOptions { format, ..ImportOptions::new(25.0) })
    }

    #[test]
    fn biwi_obsmat_is_read() {
        // frame id pos_x pos_z pos_y v_x v_z v_y, in the file's scientific notation
        let text: String = two_walkers()
            .iter()
            .map(|(f, id, x, y)| {
                format!(
                    "{:.7e} {:.7e} {:.7e} 0.0000000e+00 {:.7e} 1.25 0 0\n",
                    *f as f64, *id as f64, x, y
                )
            })
            .collect();
        check_walkers(&read_as(Format::Obsmat, "obsmat.txt", &text).unwrap());
        let e = read_as(Format::Obsmat, "bad_obsmat.txt", "780 1 1.5 0.0 2.0\n").unwrap_err();
        assert!(e.to_string().contains("line 1") && e.to_string().contains("8 columns"), "{e}");
        let e = read_as(Format::Obsmat, "bad2.txt", "780 1 1.5 0.0 nan 0 0 0\n").unwrap_err();
        assert!(e.to_string().contains("column 5 (pos_y)"), "{e}");
    }

    #[test]
    fn trajnet_ndjson_is_read() {
        let mut text = String::from(
            "{\"scene\": {\"id\": 0, \"p\": 1, \"s\": 0, \"e\": 50, \"fps\": 2.5, \"tag\": [1, []]}}\n",
        );
        for (f, id, x, y) in two_walkers() {
            text.push_str(&format!(
                "{{\"track\": {{\"f\": {f}, \"p\": {id}, \"x\": {x}, \"y\": {y}}}}}\n"
            ));
        }
        check_walkers(&read_as(Format::Trajnet, "t.ndjson", &text).unwrap());
        let e = read_as(
            Format::Trajnet,
            "bad.ndjson",
            "{\"track\": {\"f\": 0, \"p\": 1, \"x\": 0.5}}\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("line 1") && e.to_string().contains("\"y\""), "{e}");
        let e = read_as(Format::Trajnet, "bad2.ndjson", "{\"person\": 3}\n").unwrap_err();
        assert!(e.to_string().contains("expected {\"track\""), "{e}");
    }

    #[test]
    fn sdd_annotations_are_read_scaled_and_filtered() {
        // boxes 20 px wide around the walkers at 0.05 m per pixel; image y down
        let px = |m: f64| m / 0.05;
        let mut text = String::new();
        for (f, id, x, y) in two_walkers() {
            let (cx, cy) = (px(x), px(-y));
            text.push_str(&format!(
                "{id} {} {} {} {} {f} 0 0 0 \"Pedestrian\"\n",
                cx - 10.0,
                cy - 10.0,
                cx + 10.0,
                cy + 10.0
            ));
        }
        // a lost row far away and a cyclist: both left out
        text.push_str("1 900 900 910 910 25 1 0 0 \"Pedestrian\"\n");
        text.push_str("7 0 0 10 10 0 0 0 0 \"Biker\"\n7 50 0 60 10 10 0 0 0 \"Biker\"\n");
        let sdd = |label: &str| Format::Sdd { metres_per_pixel: 0.05, label: label.into() };
        check_walkers(&read_as(sdd("Pedestrian"), "annotations.txt", &text).unwrap());
        let bikes = read_as(sdd("Biker"), "annotations.txt", &text).unwrap();
        assert_eq!(bikes.scene.agents.iter().map(|a| a.id).collect::<Vec<_>>(), vec![7]);
        let e = read_as(sdd("Car"), "annotations.txt", &text).unwrap_err().to_string();
        assert!(e.contains("labels found: Biker, Pedestrian"), "{e}");
        let e = read_as(
            Format::Sdd { metres_per_pixel: 0.0, label: "Pedestrian".into() },
            "annotations.txt",
            &text,
        )
        .unwrap_err();
        assert!(e.to_string().contains("--metres-per-pixel"), "{e}");
    }
}
