//! Multi-agent 2D scenes and their on-disk format.
//!
//! # On-disk format
//! A dataset is a directory:
//! ```text
//! DIR/dataset.toml                 generator, seed and parameters (informational)
//! DIR/{train,val,test}/NAME.json   one scene per file (see SceneFile)
//! DIR/{train,val,test}/NAME.map.png occupancy map of the scene, if it has one
//! ```
//! A scene JSON holds `name`, `dt` (seconds between frames), `frames` (frame count), `agents`
//! (each `{id, radius, first_frame, xy: [[x, y], ...]}` with one position per frame from
//! `first_frame` on, metres, world frame, +y up), `obstacles` (polygons as `[[x, y], ...]`,
//! counter-clockwise) and optionally `map` `{origin: [x, y], res, width, height, file}`:
//! the grid of [`motionkit_geometry::Grid`] and the PNG beside the JSON, one byte per pixel,
//! row 0 at the top (max y), 0 (black) = obstacle, anything else = walkable. Users may bring
//! their own maps in this form; scenes without a map have no `map` key.

use std::path::{Path, PathBuf};

use motionkit_geometry::{Grid, P2, Polygon, Raster};
use serde::{Deserialize, Serialize};

use crate::{Result, invalid};

/// One agent's positions at consecutive frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Track {
    pub id: u32,
    /// Radius of the agent's disk (m).
    pub radius: f64,
    /// Frame of `xy[0]`.
    pub first_frame: usize,
    pub xy: Vec<P2>,
}

impl Track {
    /// One past the last frame.
    pub fn end_frame(&self) -> usize {
        self.first_frame + self.xy.len()
    }
    pub fn covers(&self, from: usize, to_excl: usize) -> bool {
        from >= self.first_frame && to_excl <= self.end_frame()
    }
    pub fn at(&self, frame: usize) -> Option<P2> {
        frame.checked_sub(self.first_frame).and_then(|i| self.xy.get(i).copied())
    }
    /// Unicycle states `(x, y, heading, speed)` per frame from backward differences
    /// (`v_t = |p_t - p_{t-1}| / dt`, heading of `p_t - p_{t-1}`, held while nearly still; the
    /// first frame copies the second). With these states the semi-implicit unicycle step
    /// `v' = v + a dt, h' = h + w dt, p' = p + v' (cos h', sin h') dt` reproduces the positions.
    pub fn states(&self, dt: f64) -> Vec<[f64; 4]> {
        let n = self.xy.len();
        let mut out = vec![[0.0; 4]; n];
        let mut heading = None;
        for i in 1..n {
            let d = [self.xy[i][0] - self.xy[i - 1][0], self.xy[i][1] - self.xy[i - 1][1]];
            let s = (d[0] * d[0] + d[1] * d[1]).sqrt() / dt;
            if s > 0.05 || heading.is_none() {
                heading = Some(d[1].atan2(d[0]));
            }
            out[i] = [self.xy[i][0], self.xy[i][1], heading.unwrap_or(0.0), s];
        }
        if n > 0 {
            out[0] = if n > 1 {
                [self.xy[0][0], self.xy[0][1], out[1][2], out[1][3]]
            } else {
                [self.xy[0][0], self.xy[0][1], 0.0, 0.0]
            };
        }
        // unwrap headings so that differences are yaw rates
        for i in 1..n {
            let d = motionkit_geometry::wrap_angle(out[i][2] - out[i - 1][2]);
            out[i][2] = out[i - 1][2] + d;
        }
        out
    }
}

/// Occupancy map of a scene: 1 = obstacle, 0 = walkable.
#[derive(Clone, Debug, PartialEq)]
pub struct MapLayer {
    pub occupancy: Raster,
}

impl MapLayer {
    /// Rasterize obstacle polygons onto `grid`.
    pub fn from_obstacles(grid: Grid, obstacles: &[Polygon]) -> Self {
        let mut r = Raster::new(grid, 0);
        for p in obstacles {
            r.fill_polygon(p, 1);
        }
        Self { occupancy: r }
    }
    /// True where the world point is an obstacle (outside the map counts as walkable).
    pub fn blocked(&self, p: P2) -> bool {
        self.occupancy.at(p, 0) == 1
    }
}

/// A multi-agent scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub name: String,
    pub dt: f64,
    pub frames: usize,
    pub agents: Vec<Track>,
    pub obstacles: Vec<Polygon>,
    pub map: Option<MapLayer>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapFile {
    origin: P2,
    res: f64,
    width: usize,
    height: usize,
    file: String,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: String,
    dt: f64,
    frames: usize,
    agents: Vec<Track>,
    #[serde(default)]
    obstacles: Vec<Vec<P2>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    map: Option<MapFile>,
}

fn round_mm(p: P2) -> P2 {
    [(p[0] * 1000.0).round() / 1000.0, (p[1] * 1000.0).round() / 1000.0]
}

impl Scene {
    /// Check invariants; `path` names the file in errors.
    pub fn validate(&self, path: &Path) -> Result<()> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(invalid(
                path,
                format!("field 'dt': expected a positive number of seconds, found {}", self.dt),
            ));
        }
        for (i, a) in self.agents.iter().enumerate() {
            if !(a.radius.is_finite() && a.radius > 0.0) {
                return Err(invalid(
                    path,
                    format!("agents[{i}].radius: expected a positive number, found {}", a.radius),
                ));
            }
            if a.end_frame() > self.frames {
                return Err(invalid(
                    path,
                    format!(
                        "agents[{i}]: first_frame {} + {} positions exceeds 'frames' = {}",
                        a.first_frame,
                        a.xy.len(),
                        self.frames
                    ),
                ));
            }
            if let Some(k) = a.xy.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
                return Err(invalid(
                    path,
                    format!(
                        "agents[{i}].xy[{k}]: expected finite coordinates, found {:?}",
                        a.xy[k]
                    ),
                ));
            }
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            if o.points.len() < 3
                || o.points.iter().any(|p| !(p[0].is_finite() && p[1].is_finite()))
            {
                return Err(invalid(
                    path,
                    format!("obstacles[{i}]: expected a polygon of at least 3 finite points"),
                ));
            }
        }
        Ok(())
    }

    /// Write `DIR/NAME.json` (and `DIR/NAME.map.png`), atomically.
    pub fn save(&self, dir: &Path) -> Result<PathBuf> {
        let json_path = dir.join(format!("{}.json", self.name));
        let map = match &self.map {
            Some(m) => {
                let file = format!("{}.map.png", self.name);
                let g = m.occupancy.grid;
                let px: Vec<u8> =
                    m.occupancy.data.iter().map(|&v| if v == 1 { 0 } else { 255 }).collect();
                let mut png = Vec::new();
                image::ImageEncoder::write_image(
                    image::codecs::png::PngEncoder::new(&mut png),
                    &px,
                    g.width as u32,
                    g.height as u32,
                    image::ExtendedColorType::L8,
                )
                .map_err(|e| invalid(dir.join(&file), format!("cannot encode map PNG: {e}")))?;
                motionkit_base::fs::write_atomic(&dir.join(&file), &png)?;
                Some(MapFile {
                    origin: g.origin,
                    res: g.res,
                    width: g.width,
                    height: g.height,
                    file,
                })
            }
            None => None,
        };
        let f = SceneFile {
            name: self.name.clone(),
            dt: self.dt,
            frames: self.frames,
            agents: self
                .agents
                .iter()
                .map(|a| Track { xy: a.xy.iter().map(|&p| round_mm(p)).collect(), ..a.clone() })
                .collect(),
            obstacles: self
                .obstacles
                .iter()
                .map(|p| p.points.iter().map(|&q| round_mm(q)).collect())
                .collect(),
            map,
        };
        let text = serde_json::to_string(&f).expect("scene serializes");
        motionkit_base::fs::write_atomic(&json_path, text.as_bytes())?;
        Ok(json_path)
    }

    /// Read a scene JSON (and its map PNG) with errors naming the file and field.
    pub fn load(path: &Path) -> Result<Scene> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(path, format!("cannot read scene: {e}")))?;
        let f: SceneFile = serde_json::from_str(&text)
            .map_err(|e| invalid(path, format!("not a valid scene file: {e}")))?;
        let map = match f.map {
            None => None,
            Some(m) => {
                let png = path.parent().unwrap_or(Path::new(".")).join(&m.file);
                let img = image::open(&png)
                    .map_err(|e| {
                        invalid(
                            &png,
                            format!("cannot read the map image named by field 'map.file': {e}"),
                        )
                    })?
                    .to_luma8();
                if img.width() as usize != m.width || img.height() as usize != m.height {
                    return Err(invalid(
                        path,
                        format!(
                            "field 'map': width x height {}x{} but {} is {}x{}",
                            m.width,
                            m.height,
                            m.file,
                            img.width(),
                            img.height()
                        ),
                    ));
                }
                if !(m.res.is_finite() && m.res > 0.0) {
                    return Err(invalid(
                        path,
                        format!(
                            "field 'map.res': expected positive metres per pixel, found {}",
                            m.res
                        ),
                    ));
                }
                let grid = Grid { origin: m.origin, res: m.res, width: m.width, height: m.height };
                let data = img.into_raw().into_iter().map(|v| if v == 0 { 1 } else { 0 }).collect();
                Some(MapLayer { occupancy: Raster { grid, data } })
            }
        };
        let s = Scene {
            name: f.name,
            dt: f.dt,
            frames: f.frames,
            agents: f.agents,
            obstacles: f.obstacles.into_iter().map(Polygon::new).collect(),
            map,
        };
        s.validate(path)?;
        Ok(s)
    }
}

/// A directory of scenes split into train/val/test.
pub struct Dataset;

impl Dataset {
    pub const SPLITS: [&'static str; 3] = ["train", "val", "test"];

    /// Scene files of a split, sorted by name.
    pub fn scene_files(dir: &Path, split: &str) -> Result<Vec<PathBuf>> {
        let d = dir.join(split);
        json_files(&d).map_err(|e| {
            invalid(&d, format!("cannot list split '{split}': {e} (expected a dataset made by `motionkit trace data`)"))
        })
    }

    /// The scenes to evaluate in `path`, and how to name them: the `test` split of a dataset,
    /// else the scene JSONs of a directory (in name order), else one scene file; at most
    /// `limit`.
    pub fn load_eval_scenes(path: &Path, limit: Option<usize>) -> Result<(Vec<Scene>, String)> {
        let shown = motionkit_base::assets::shown(path);
        if path.is_file() {
            return Ok((vec![Scene::load(path)?], shown));
        }
        if path.join("test").is_dir() {
            return Ok((
                Self::load_split(path, "test", limit)?,
                format!("the test split of {shown}"),
            ));
        }
        let files = json_files(path).map_err(|e| {
            invalid(path, format!("cannot list: {e} (expected a dataset with a test/ split, a directory of scene JSONs or a scene file)"))
        })?;
        if files.is_empty() {
            return Err(invalid(path, "holds no test/ split and no scene JSON"));
        }
        Ok((load_all(&files, limit)?, shown))
    }

    /// Load every scene of a split (at most `limit`).
    pub fn load_split(dir: &Path, split: &str, limit: Option<usize>) -> Result<Vec<Scene>> {
        load_all(&Self::scene_files(dir, split)?, limit)
    }

    /// 80/10/10 split of `n` scene indices, shuffled by `seed`.
    pub fn split_indices(n: usize, seed: u64) -> [Vec<usize>; 3] {
        let mut idx: Vec<usize> = (0..n).collect();
        motionkit_base::Rng::derive(seed, 0x5911).shuffle(&mut idx);
        let n_train = (n * 8).div_ceil(10);
        let n_val = (n - n_train) / 2;
        let (a, rest) = idx.split_at(n_train);
        let (b, c) = rest.split_at(n_val);
        let mut s = [a.to_vec(), b.to_vec(), c.to_vec()];
        for v in &mut s {
            v.sort();
        }
        s
    }
}

/// The `.json` files of a directory, sorted by name.
fn json_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    v.sort();
    Ok(v)
}

/// The scenes of the first `limit` files (all when `None`), loaded in parallel.
fn load_all(files: &[PathBuf], limit: Option<usize>) -> Result<Vec<Scene>> {
    use rayon::prelude::*;
    let n = limit.unwrap_or(files.len()).min(files.len());
    files[..n].par_iter().map(|p| Scene::load(p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        let grid = Grid::covering([-5.0, -5.0], [5.0, 5.0], 4.0);
        let obstacles = vec![Polygon::new(vec![[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]])];
        Scene {
            name: "s0".into(),
            dt: 0.1,
            frames: 5,
            agents: vec![Track {
                id: 3,
                radius: 0.4,
                first_frame: 1,
                xy: vec![[0.0, 0.0], [0.1, 0.0], [0.2, 0.1], [0.3, 0.2]],
            }],
            map: Some(MapLayer::from_obstacles(grid, &obstacles)),
            obstacles,
        }
    }

    #[test]
    fn scene_round_trips_through_disk() {
        let dir = motionkit_base::fs::ScratchPath::new("mk-scene");
        let s = scene();
        let p = s.save(&dir).unwrap();
        let back = Scene::load(&p).unwrap();
        assert_eq!(back, s);
        assert!(back.map.as_ref().unwrap().blocked([2.0, 2.0]));
        assert!(!back.map.as_ref().unwrap().blocked([-2.0, 2.0]));
    }

    #[test]
    fn bad_files_name_file_and_field() {
        let dir = motionkit_base::fs::ScratchPath::new("mk-scene-bad");
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.json");
        std::fs::write(&p, r#"{"name":"x","dt":0.1,"frames":2,"agents":[{"id":1,"radius":0.4,"first_frame":0,"xy":[[0,0],[1,1],[2,2]]}]}"#).unwrap();
        let e = Scene::load(&p).unwrap_err().to_string();
        assert!(e.contains("x.json") && e.contains("agents[0]") && e.contains("frames"), "{e}");
        std::fs::write(&p, r#"{"name":"x","dt":-1,"frames":2,"agents":[]}"#).unwrap();
        let e = Scene::load(&p).unwrap_err().to_string();
        assert!(e.contains("'dt'"), "{e}");
        std::fs::write(&p, r#"{"name":"x","dt":0.1,"frames":2,"agents":[{"id":1,"radius":0.4,"first_frame":0,"xy":[[0,"a"]]}]}"#).unwrap();
        let e = Scene::load(&p).unwrap_err().to_string();
        assert!(e.contains("not a valid scene file") && e.contains("line"), "{e}");
        std::fs::write(&p, r#"{"name":"x","dt":0.1,"frames":2,"agents":[],"map":{"origin":[0,0],"res":0.1,"width":4,"height":4,"file":"nope.png"}}"#).unwrap();
        let e = Scene::load(&p).unwrap_err().to_string();
        assert!(e.contains("nope.png") && e.contains("map.file"), "{e}");
    }

    #[test]
    fn states_reproduce_positions_under_unicycle_steps() {
        let t = Track {
            id: 0,
            radius: 0.4,
            first_frame: 0,
            xy: (0..20)
                .map(|i| {
                    let a = i as f64 * 0.2;
                    [3.0 * a.cos(), 3.0 * a.sin()]
                })
                .collect(),
        };
        let s = t.states(0.1);
        for i in 1..19 {
            let (a, w) = ((s[i + 1][3] - s[i][3]) / 0.1, (s[i + 1][2] - s[i][2]) / 0.1);
            let v = s[i][3] + a * 0.1;
            let h = s[i][2] + w * 0.1;
            let p = [s[i][0] + v * h.cos() * 0.1, s[i][1] + v * h.sin() * 0.1];
            assert!((p[0] - t.xy[i + 1][0]).abs() < 1e-9 && (p[1] - t.xy[i + 1][1]).abs() < 1e-9);
        }
    }

    #[test]
    fn split_is_80_10_10_and_deterministic() {
        let [a, b, c] = Dataset::split_indices(1000, 4);
        assert_eq!((a.len(), b.len(), c.len()), (800, 100, 100));
        assert_eq!(Dataset::split_indices(1000, 4)[2], c);
        assert_ne!(Dataset::split_indices(1000, 5)[2], c);
        let mut all: Vec<usize> = a.iter().chain(&b).chain(&c).copied().collect();
        all.sort();
        assert_eq!(all, (0..1000).collect::<Vec<_>>());
    }
}
