//! Observations to fit: per frame a set of 3D points (the 22 SMPL-22 joints, the body
//! model's 23 keypoints or the 43 markers of [`super::markers`]) with a confidence each, read
//! from NPZ, JSON or CSV.
//!
//! - NPZ: `points` (or `joints`, `keypoints`) `[T, P, 3]`; optional `confidence` `[T, P]`,
//!   `visible` `[T, P]` (0/1 or bool) and `fps` (a scalar, 30 when absent).
//! - JSON: `{"fps": 30, "points": [[[x, y, z] | null, ...], ...], "confidence": [[c, ...], ...]}`.
//! - CSV: a header `frame,point,x,y,z[,confidence]`, then one row per observed point; points
//!   without a row are missing.
//!
//! Coordinates are metres in a Z-up world with the floor at z = 0. Missing points and NaN are
//! kept with confidence 0 and counted. Observations at another frame rate are resampled to the
//! prior's 30 fps.

use std::path::Path;

use motionkit_data::npz::read_npz;
use motionkit_geometry::rot3::V3;
use serde::Deserialize;

use crate::{Error, Result};

/// What the points are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointLayout {
    /// The 22 SMPL-22 joints, in SMPL's order.
    Joints22,
    /// The body model's 23 keypoints (17 COCO + 6 foot).
    Keypoints23,
    /// 43 marker-like surface points ([`super::markers::MARKERS`]).
    Markers43,
}

impl PointLayout {
    pub fn count(self) -> usize {
        match self {
            PointLayout::Joints22 => 22,
            PointLayout::Keypoints23 => 23,
            PointLayout::Markers43 => 43,
        }
    }

    pub fn of_count(n: usize) -> Option<PointLayout> {
        match n {
            22 => Some(PointLayout::Joints22),
            23 => Some(PointLayout::Keypoints23),
            43 => Some(PointLayout::Markers43),
            _ => None,
        }
    }
}

/// Points per frame with confidences (0 = not observed).
#[derive(Clone, Debug, PartialEq)]
pub struct Observations {
    pub layout: PointLayout,
    pub fps: f64,
    /// `[T][P]`.
    pub points: Vec<Vec<V3>>,
    /// `[T][P]` in [0, 1].
    pub confidence: Vec<Vec<f64>>,
    /// Points that were NaN or missing in the file (now at confidence 0).
    pub masked: usize,
}

impl Observations {
    /// The observed points (confidence > 0) of every frame.
    pub fn observed_points(&self) -> Vec<Vec<V3>> {
        self.points
            .iter()
            .zip(&self.confidence)
            .map(|(p, c)| p.iter().zip(c).filter(|(_, c)| **c > 0.0).map(|(p, _)| *p).collect())
            .collect()
    }

    pub fn frames(&self) -> usize {
        self.points.len()
    }

    /// Read an observation file by its extension (`.npz`, `.json`, `.csv`).
    pub fn read(path: &Path) -> Result<Observations> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
        let raw = match ext.as_deref() {
            Some("npz") => read_npz_points(path)?,
            Some("json") => read_json_points(path)?,
            Some("csv") => read_csv_points(path)?,
            _ => {
                return Err(Error::invalid(
                    path.display(),
                    "unknown observation format (expected .npz, .json or .csv)",
                ));
            }
        };
        raw.finish(&path.display().to_string())
    }

    /// The first `frames` frames.
    pub fn truncated(&self, frames: usize) -> Observations {
        let n = frames.min(self.frames());
        Observations {
            points: self.points[..n].to_vec(),
            confidence: self.confidence[..n].to_vec(),
            ..self.clone()
        }
    }
}

/// Points as read, before checks: `None` where missing.
struct RawPoints {
    fps: f64,
    points: Vec<Vec<Option<V3>>>,
    confidence: Option<Vec<Vec<f64>>>,
}

impl RawPoints {
    fn finish(self, at: &str) -> Result<Observations> {
        let t = self.points.len();
        if t == 0 {
            return Err(Error::invalid(at, "no frames"));
        }
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(Error::invalid(at, format!("fps {}, expected > 0", self.fps)));
        }
        let p = self.points[0].len();
        let layout = PointLayout::of_count(p).ok_or_else(|| {
            Error::invalid(
                at,
                format!(
                    "{p} points per frame match no known layout (22 SMPL-22 joints, 23 keypoints or 43 markers)"
                ),
            )
        })?;
        if let Some(f) = self.points.iter().position(|f| f.len() != p) {
            return Err(Error::invalid(
                at,
                format!("frame {f} has {} points, frame 0 has {p}", self.points[f].len()),
            ));
        }
        let mut masked = 0;
        let mut points = Vec::with_capacity(t);
        let mut confidence = Vec::with_capacity(t);
        for f in 0..t {
            let mut pf = Vec::with_capacity(p);
            let mut cf = Vec::with_capacity(p);
            for j in 0..p {
                let c = match &self.confidence {
                    Some(c) => c[f][j],
                    None => 1.0,
                };
                if !(0.0..=1.0).contains(&c) {
                    return Err(Error::invalid(
                        at,
                        format!("confidence of frame {f} point {j} is {c}, expected 0 to 1"),
                    ));
                }
                match self.points[f][j].filter(|q| q.iter().all(|v| v.is_finite())) {
                    Some(q) => {
                        pf.push(q);
                        cf.push(c);
                    }
                    None => {
                        masked += 1;
                        pf.push([0.0; 3]);
                        cf.push(0.0);
                    }
                }
            }
            points.push(pf);
            confidence.push(cf);
        }
        if confidence.iter().flatten().all(|c| *c == 0.0) {
            return Err(Error::invalid(
                at,
                "no point is observed (all missing, NaN or confidence 0)",
            ));
        }
        let obs = Observations { layout, fps: self.fps, points, confidence, masked };
        Ok(obs.resampled(crate::data::clip::FPS))
    }
}

impl Observations {
    /// The observations at `fps` (the prior's 30): points interpolated linearly between
    /// neighbouring frames where both observe them (confidence the lower of the two), unobserved
    /// otherwise.
    pub fn resampled(&self, fps: f64) -> Observations {
        let t = self.frames();
        if (self.fps - fps).abs() < 1e-6 || t < 2 {
            return Observations { fps, ..self.clone() };
        }
        let n = ((t - 1) as f64 / self.fps * fps + 1e-9).floor() as usize + 1;
        let (mut points, mut confidence) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for k in 0..n {
            let x = k as f64 / fps * self.fps;
            let i = (x.floor() as usize).min(t - 2);
            let a = (x - i as f64).clamp(0.0, 1.0);
            let (pf, cf): (Vec<V3>, Vec<f64>) = (0..self.layout.count())
                .map(|j| {
                    let (c0, c1) = (self.confidence[i][j], self.confidence[i + 1][j]);
                    let (p0, p1) = (self.points[i][j], self.points[i + 1][j]);
                    if a < 1e-9 {
                        (p0, c0)
                    } else if a > 1.0 - 1e-9 {
                        (p1, c1)
                    } else if c0 > 0.0 && c1 > 0.0 {
                        (std::array::from_fn(|d| p0[d] + a * (p1[d] - p0[d])), c0.min(c1))
                    } else {
                        ([0.0; 3], 0.0)
                    }
                })
                .unzip();
            points.push(pf);
            confidence.push(cf);
        }
        Observations { fps, points, confidence, ..self.clone() }
    }
}

fn read_npz_points(path: &Path) -> Result<RawPoints> {
    let z = read_npz(path)?;
    let at = |f: &str| format!("{}: field '{f}'", path.display());
    let name = ["points", "joints", "keypoints"].into_iter().find(|n| z.contains_key(*n));
    let Some(name) = name else {
        return Err(Error::invalid(
            at("points"),
            "missing (also looked for 'joints', 'keypoints')",
        ));
    };
    let a = &z[name];
    if a.shape.len() != 3 || a.shape[2] != 3 {
        return Err(Error::invalid(at(name), format!("shape {:?}, expected [T, P, 3]", a.shape)));
    }
    let (t, p) = (a.shape[0], a.shape[1]);
    let v = a.as_f64().ok_or_else(|| Error::invalid(at(name), "expected numbers"))?;
    let per_point = |field: &str| -> Result<Option<Vec<Vec<f64>>>> {
        let Some(c) = z.get(field) else { return Ok(None) };
        if c.shape != [t, p] {
            return Err(Error::invalid(
                at(field),
                format!("shape {:?}, expected [{t}, {p}] like '{name}'", c.shape),
            ));
        }
        let v = c.as_f64().ok_or_else(|| Error::invalid(at(field), "expected numbers"))?;
        Ok(Some(v.chunks_exact(p.max(1)).map(|r| r.to_vec()).collect()))
    };
    let mut confidence = per_point("confidence")?;
    if let Some(visible) = per_point("visible")? {
        let c = confidence.get_or_insert_with(|| vec![vec![1.0; p]; t]);
        for (cf, vf) in c.iter_mut().zip(&visible) {
            for (c, v) in cf.iter_mut().zip(vf) {
                if *v == 0.0 {
                    *c = 0.0;
                }
            }
        }
    }
    let fps = match z.get("fps").and_then(|a| a.as_f64()) {
        Some(v) if v.len() == 1 => v[0],
        Some(_) => return Err(Error::invalid(at("fps"), "expected one number")),
        None => crate::data::clip::FPS,
    };
    let points = v
        .chunks_exact((p * 3).max(1))
        .take(t)
        .map(|f| f.chunks_exact(3).map(|q| Some([q[0], q[1], q[2]])).collect())
        .collect();
    Ok(RawPoints { fps, points, confidence })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonPoints {
    #[serde(default = "default_fps")]
    fps: f64,
    points: Vec<Vec<Option<Vec<f64>>>>,
    #[serde(default)]
    confidence: Option<Vec<Vec<f64>>>,
}

fn default_fps() -> f64 {
    crate::data::clip::FPS
}

fn read_json_points(path: &Path) -> Result<RawPoints> {
    let at = path.display().to_string();
    let raw: JsonPoints = serde_json::from_str(&motionkit_base::fs::read_text(path)?)
        .map_err(|e| Error::invalid(&at, format!("not an observation file: {e}")))?;
    let mut points = Vec::with_capacity(raw.points.len());
    for (f, frame) in raw.points.iter().enumerate() {
        let mut pf = Vec::with_capacity(frame.len());
        for (j, q) in frame.iter().enumerate() {
            pf.push(match q {
                None => None,
                Some(q) if q.len() == 3 => Some([q[0], q[1], q[2]]),
                Some(q) => {
                    return Err(Error::invalid(
                        &at,
                        format!("field 'points'[{f}][{j}]: {} numbers, expected 3", q.len()),
                    ));
                }
            });
        }
        points.push(pf);
    }
    if let Some(c) = &raw.confidence {
        let shape_ok =
            c.len() == points.len() && c.iter().zip(&points).all(|(a, b)| a.len() == b.len());
        if !shape_ok {
            return Err(Error::invalid(&at, "field 'confidence': expected one number per point"));
        }
    }
    Ok(RawPoints { fps: raw.fps, points, confidence: raw.confidence })
}

fn read_csv_points(path: &Path) -> Result<RawPoints> {
    let at = path.display().to_string();
    let text = motionkit_base::fs::read_text(path)?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<String> = match lines.next() {
        Some((_, h)) => h.split(',').map(|s| s.trim().to_ascii_lowercase()).collect(),
        None => return Err(Error::invalid(&at, "empty file")),
    };
    let has_conf = match header.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["frame", "point", "x", "y", "z"] => false,
        ["frame", "point", "x", "y", "z", "confidence"] => true,
        _ => {
            return Err(Error::invalid(
                format!("{at}:1"),
                "header must be frame,point,x,y,z[,confidence]",
            ));
        }
    };
    let mut rows = Vec::new();
    for (i, line) in lines {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != header.len() {
            return Err(Error::invalid(
                format!("{at}:{}", i + 1),
                format!("{} values, expected {}", cells.len(), header.len()),
            ));
        }
        let num = |k: usize| -> Result<f64> {
            cells[k].parse::<f64>().map_err(|_| {
                Error::invalid(
                    format!("{at}:{}", i + 1),
                    format!("'{}' in column {} is not a number", cells[k], header[k]),
                )
            })
        };
        let index = |k: usize| -> Result<usize> {
            cells[k].parse::<usize>().map_err(|_| {
                Error::invalid(
                    format!("{at}:{}", i + 1),
                    format!("'{}' in column {} is not a whole number", cells[k], header[k]),
                )
            })
        };
        let c = if has_conf { num(5)? } else { 1.0 };
        rows.push((index(0)?, index(1)?, [num(2)?, num(3)?, num(4)?], c));
    }
    let t = rows.iter().map(|r| r.0 + 1).max().unwrap_or(0);
    let p = rows.iter().map(|r| r.1 + 1).max().unwrap_or(0);
    let mut points = vec![vec![None; p]; t];
    let mut confidence = vec![vec![0.0; p]; t];
    for (f, j, q, c) in rows {
        points[f][j] = Some(q);
        confidence[f][j] = c;
    }
    Ok(RawPoints { fps: crate::data::clip::FPS, points, confidence: Some(confidence) })
}
