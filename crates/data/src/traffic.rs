//! Vehicle traffic scenes (STRIVE) and their on-disk format.
//!
//! # On-disk format
//! ```text
//! DIR/dataset.toml               how the data was made (informational)
//! DIR/maps/NAME.json             road networks (see crate::roadnet), rasterized on load
//! DIR/{train,val,test}.jsonl     one scene per line
//! ```
//! A scene line is `{"id": str, "map": NAME, "dt": s, "past": int, "future": int, "ego": int,
//! "vehicles": [{"id": str, "class": "car"|"truck", "length": m, "width": m,
//! "states": [[x, y, heading, speed], ...]}]}`: every vehicle has `past + future` states, one
//! per `dt`, of its bounding-box centre in the map's coordinates (m, +y up), heading in radians
//! counter-clockwise from +x, speed in m/s. `ego` indexes the vehicle the planner controls.
//! The thesis setting is `dt = 0.5`, `past = 4`, `future = 12` (2 s past, 6 s future).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use motionkit_geometry::OrientedBox;

use crate::roadnet::{MapRaster, RoadNet};
use crate::{Result, invalid};

/// Semantic class of a vehicle (the one-hot `s` of the traffic model).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VehicleClass {
    Car,
    Truck,
}

impl VehicleClass {
    pub fn one_hot(self) -> [f32; 2] {
        match self {
            VehicleClass::Car => [1.0, 0.0],
            VehicleClass::Truck => [0.0, 1.0],
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    pub id: String,
    pub class: VehicleClass,
    pub length: f64,
    pub width: f64,
    /// `[x, y, heading, speed]` per frame.
    pub states: Vec<[f64; 4]>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrafficScene {
    pub id: String,
    pub map: String,
    pub dt: f64,
    pub past: usize,
    pub future: usize,
    pub ego: usize,
    pub vehicles: Vec<Vehicle>,
}

impl TrafficScene {
    pub fn frames(&self) -> usize {
        self.past + self.future
    }

    /// Check the invariants above; `at` names the file and line for the message.
    pub fn validate(&self, at: &str) -> std::result::Result<(), String> {
        let bad = |m: String| Err(format!("{at}: {m}"));
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return bad(format!(
                "field `dt`: expected a positive number of seconds, got {}",
                self.dt
            ));
        }
        if self.past < 2 || self.future < 1 {
            return bad(format!(
                "fields `past`/`future`: expected past >= 2 and future >= 1, got {}/{}",
                self.past, self.future
            ));
        }
        if self.vehicles.is_empty() {
            return bad("field `vehicles`: expected at least one vehicle".into());
        }
        if self.ego >= self.vehicles.len() {
            return bad(format!(
                "field `ego`: {} is not a vehicle index (there are {})",
                self.ego,
                self.vehicles.len()
            ));
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            if !(v.length.is_finite() && v.length > 0.0 && v.width.is_finite() && v.width > 0.0) {
                return bad(format!("vehicles[{i}]: `length` and `width` must be positive metres"));
            }
            if v.states.len() != self.frames() {
                return bad(format!(
                    "vehicles[{i}].states: expected past + future = {} states, got {}",
                    self.frames(),
                    v.states.len()
                ));
            }
            if v.states.iter().flatten().any(|x| !x.is_finite()) {
                return bad(format!("vehicles[{i}].states: non-finite value"));
            }
        }
        Ok(())
    }
}

/// A map loaded from a dataset: the network and its raster.
#[derive(Clone)]
pub struct TrafficMap {
    pub net: RoadNet,
    pub raster: MapRaster,
}

/// Pixels per metre of the map rasters (thesis: 4).
pub const PX_PER_M: f64 = 4.0;

/// A traffic dataset directory with lazily loaded, shared maps.
pub struct TrafficDataset {
    pub dir: PathBuf,
    maps: std::sync::Mutex<HashMap<String, Arc<TrafficMap>>>,
}

impl TrafficDataset {
    pub fn open(dir: &Path) -> Result<TrafficDataset> {
        if !dir.is_dir() {
            return Err(invalid(
                dir,
                "not a directory (expected a traffic dataset with maps/ and train.jsonl, ...)",
            ));
        }
        if !dir.join("maps").is_dir() {
            return Err(invalid(
                dir,
                "no maps/ directory: not a traffic dataset (make one with `motionkit strive data sumo`)",
            ));
        }
        Ok(TrafficDataset { dir: dir.to_path_buf(), maps: Default::default() })
    }

    pub fn split_path(&self, split: &str) -> PathBuf {
        self.dir.join(format!("{split}.jsonl"))
    }

    /// Read all scenes of a split (`train`, `val`, `test`).
    pub fn load_split(&self, split: &str) -> Result<Vec<TrafficScene>> {
        read_scenes(&self.split_path(split))
    }

    pub fn map(&self, name: &str) -> Result<Arc<TrafficMap>> {
        let mut maps = self.maps.lock().unwrap();
        if let Some(m) = maps.get(name) {
            return Ok(m.clone());
        }
        let path = self.dir.join("maps").join(format!("{name}.json"));
        if !path.exists() {
            return Err(invalid(
                &path,
                format!("map `{name}` is referenced by a scene but its file does not exist"),
            ));
        }
        let net = RoadNet::load(&path)?;
        let raster = MapRaster::from_net(&net, PX_PER_M, 20.0);
        let m = Arc::new(TrafficMap { net, raster });
        maps.insert(name.to_string(), m.clone());
        Ok(m)
    }
}

/// Read a JSON-lines scene file, validating each line.
pub fn read_scenes(path: &Path) -> Result<Vec<TrafficScene>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| invalid(path, format!("cannot read scene file: {e}")))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = format!("{}:{}", path.display(), i + 1);
        let s: TrafficScene = serde_json::from_str(line)
            .map_err(|e| crate::Error::invalid(&at, format!("not a traffic scene: {e}")))?;
        s.validate(&at).map_err(|m| {
            crate::Error::invalid(&at, m.split_once(": ").map(|x| x.1.to_string()).unwrap_or(m))
        })?;
        out.push(s);
    }
    Ok(out)
}

/// Write scenes as JSON lines (atomically).
pub fn write_scenes(path: &Path, scenes: &[TrafficScene]) -> Result<()> {
    let mut buf = Vec::new();
    for s in scenes {
        serde_json::to_writer(&mut buf, s).map_err(|e| invalid(path, e.to_string()))?;
        buf.push(b'\n');
    }
    motionkit_base::fs::write_atomic(path, &buf)?;
    Ok(())
}

/// IoU above which two boxes collide.
pub const COLLISION_IOU: f64 = 0.02;
/// Drivable fraction below which a box is in an environment collision.
pub const ENV_DRIVABLE: f64 = 0.95;

/// Box of a vehicle state `[x, y, h, _]`.
pub fn state_box(s: &[f64; 4], length: f64, width: f64) -> OrientedBox {
    OrientedBox::new([s[0], s[1]], s[2], length, width)
}

/// First step at which two trajectories' boxes overlap with IoU > 0.02.
pub fn first_collision(
    a: &[[f64; 4]],
    alw: (f64, f64),
    b: &[[f64; 4]],
    blw: (f64, f64),
) -> Option<usize> {
    a.iter().zip(b).position(|(sa, sb)| {
        let (pa, pb) = ([sa[0], sa[1]], [sb[0], sb[1]]);
        // cheap reject: farther apart than both half-diagonals
        let reach = 0.5 * (alw.0.hypot(alw.1) + blw.0.hypot(blw.1));
        if (pa[0] - pb[0]).hypot(pa[1] - pb[1]) > reach {
            return false;
        }
        state_box(sa, alw.0, alw.1).iou(&state_box(sb, blw.0, blw.1)) > COLLISION_IOU
    })
}

/// Whether a trajectory ever leaves the road (drivable fraction < 0.95 at some step), in world
/// coordinates.
pub fn env_collision(traj: &[[f64; 4]], lw: (f64, f64), map: &MapRaster) -> bool {
    traj.iter().any(|s| map.drivable_fraction(&state_box(s, lw.0, lw.1), 6) < ENV_DRIVABLE)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> TrafficScene {
        TrafficScene {
            id: "s".into(),
            map: "m".into(),
            dt: 0.5,
            past: 4,
            future: 12,
            ego: 0,
            vehicles: vec![Vehicle {
                id: "a".into(),
                class: VehicleClass::Car,
                length: 4.5,
                width: 1.8,
                states: vec![[0.0, 0.0, 0.0, 5.0]; 16],
            }],
        }
    }

    #[test]
    fn bad_scene_lines_name_line_and_field() {
        let dir = motionkit_base::fs::ScratchPath::new("mk_traffic");
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.jsonl");
        let mut s = scene();
        write_scenes(&p, &[s.clone()]).unwrap();
        assert_eq!(read_scenes(&p).unwrap(), vec![s.clone()]);
        s.vehicles[0].states.pop();
        let mut text = serde_json::to_string(&scene()).unwrap();
        text.push('\n');
        text.push_str(&serde_json::to_string(&s).unwrap());
        std::fs::write(&p, text).unwrap();
        let e = read_scenes(&p).unwrap_err().to_string();
        assert!(
            e.contains("x.jsonl:2") && e.contains("vehicles[0].states") && e.contains("16"),
            "{e}"
        );
        std::fs::write(&p, "{\"id\": 3}\n").unwrap();
        let e = read_scenes(&p).unwrap_err().to_string();
        assert!(e.contains("x.jsonl:1") && e.contains("not a traffic scene"), "{e}");
    }
}
