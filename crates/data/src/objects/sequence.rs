//! One rendered sequence as a record and an NPZ file, and the dataset directory.
//!
//! A sequence file (`<split>/<object>/seq_<k>.npz`) holds, for T frames of N points:
//! `points` f32 [T, N, 3] (in the frame `dataset.json` names), `nocs` f32 [T, N, 3],
//! `parts` u8 [T, N] (index into `part_names`), `world_time` and `canonical_time` f64 [T],
//! `unique_points` i64 [T], `camera_to_world` and `nocs_to_points` f64 [T, 4, 4], and
//! `object_id` and `part_names` as strings.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result};
use serde::{Deserialize, Serialize};

use super::catalog::Category;
use super::nocs::AxisRule;
use super::render::RenderConfig;
use crate::npz::{self, Npy, NpyData, Npz};

/// A rendered sequence of one object.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectSequence {
    pub object_id: String,
    pub sequence: usize,
    pub frames: usize,
    pub points_per_frame: usize,
    /// [T * N * 3]
    pub points: Vec<f32>,
    /// [T * N * 3], the NOCS coordinate of each point.
    pub nocs: Vec<f32>,
    /// [T * N]
    pub parts: Vec<u8>,
    pub part_names: Vec<String>,
    /// [T] seconds
    pub world_time: Vec<f64>,
    /// [T] in [0, 1]
    pub canonical_time: Vec<f64>,
    /// [T] distinct points per frame (< N when points were drawn with replacement).
    pub unique_points: Vec<usize>,
    pub camera_to_world: Vec<[[f64; 4]; 4]>,
    /// [T] the similarity taking NOCS coordinates to `points`' frame (the object pose).
    pub nocs_to_points: Vec<[[f64; 4]; 4]>,
}

impl ObjectSequence {
    pub fn empty(object_id: &str, sequence: usize, frames: usize, points_per_frame: usize) -> Self {
        let n = frames * points_per_frame;
        ObjectSequence {
            object_id: object_id.to_string(),
            sequence,
            frames,
            points_per_frame,
            points: vec![0.0; n * 3],
            nocs: vec![0.0; n * 3],
            parts: vec![0; n],
            part_names: Vec::new(),
            world_time: vec![0.0; frames],
            canonical_time: vec![0.0; frames],
            unique_points: vec![0; frames],
            camera_to_world: vec![[[0.0; 4]; 4]; frames],
            nocs_to_points: vec![[[0.0; 4]; 4]; frames],
        }
    }

    /// The file name of sequence `k` of an object.
    pub fn file_name(sequence: usize) -> String {
        format!("seq_{sequence:03}.npz")
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let (t, n) = (self.frames, self.points_per_frame);
        let mats = |m: &[[[f64; 4]; 4]]| {
            Npy::f64(vec![t, 4, 4], m.iter().flat_map(|x| x.iter().flatten().copied()).collect())
        };
        let mut z = Npz::new();
        z.insert(
            "points".into(),
            Npy { shape: vec![t, n, 3], data: NpyData::F32(self.points.clone()) },
        );
        z.insert(
            "nocs".into(),
            Npy { shape: vec![t, n, 3], data: NpyData::F32(self.nocs.clone()) },
        );
        z.insert("parts".into(), Npy { shape: vec![t, n], data: NpyData::U8(self.parts.clone()) });
        z.insert(
            "part_names".into(),
            Npy { shape: vec![self.part_names.len()], data: NpyData::Str(self.part_names.clone()) },
        );
        z.insert(
            "object_id".into(),
            Npy { shape: vec![], data: NpyData::Str(vec![self.object_id.clone()]) },
        );
        z.insert("world_time".into(), Npy::f64(vec![t], self.world_time.clone()));
        z.insert("canonical_time".into(), Npy::f64(vec![t], self.canonical_time.clone()));
        z.insert(
            "unique_points".into(),
            Npy::i64(vec![t], self.unique_points.iter().map(|&u| u as i64).collect()),
        );
        z.insert("camera_to_world".into(), mats(&self.camera_to_world));
        z.insert("nocs_to_points".into(), mats(&self.nocs_to_points));
        npz::write_npz(path, &z)
    }

    /// Read a sequence file, checking every array's shape.
    pub fn read(path: &Path, sequence: usize) -> Result<ObjectSequence> {
        let z = npz::read_npz(path)?;
        let at = path.display().to_string();
        let field = |name: &str| {
            z.get(name).ok_or_else(|| Error::invalid(&at, format!("missing array '{name}'")))
        };
        let points = field("points")?;
        let [t, n, 3] = points.shape[..] else {
            return Err(Error::invalid(
                &at,
                format!("'points' has shape {:?}, expected [T, N, 3]", points.shape),
            ));
        };
        let numbers = |name: &str, shape: &[usize]| -> Result<Vec<f64>> {
            let a = field(name)?;
            if a.shape != shape {
                return Err(Error::invalid(
                    &at,
                    format!("'{name}' has shape {:?}, expected {shape:?}", a.shape),
                ));
            }
            a.as_f64().ok_or_else(|| Error::invalid(&at, format!("'{name}' is not numeric")))
        };
        let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        let mats = |v: Vec<f64>| {
            v.chunks_exact(16)
                .map(|c| std::array::from_fn(|r| std::array::from_fn(|k| c[r * 4 + k])))
                .collect::<Vec<[[f64; 4]; 4]>>()
        };
        let strings = |name: &str| match &field(name)?.data {
            NpyData::Str(s) => Ok(s.clone()),
            _ => Err(Error::invalid(&at, format!("'{name}' is not a string array"))),
        };
        let points = f32s(numbers("points", &[t, n, 3])?);
        if let Some(i) = points.iter().position(|x| !x.is_finite()) {
            return Err(Error::invalid(&at, format!("'points' value {i} is not finite")));
        }
        let part_names = strings("part_names")?;
        let parts: Vec<u8> = numbers("parts", &[t, n])?.into_iter().map(|x| x as u8).collect();
        if parts.iter().any(|&p| p as usize >= part_names.len().max(1)) {
            return Err(Error::invalid(&at, "'parts' indexes past 'part_names'"));
        }
        Ok(ObjectSequence {
            object_id: strings("object_id")?.into_iter().next().unwrap_or_default(),
            sequence,
            frames: t,
            points_per_frame: n,
            points,
            nocs: f32s(numbers("nocs", &[t, n, 3])?),
            parts,
            part_names,
            world_time: numbers("world_time", &[t])?,
            canonical_time: numbers("canonical_time", &[t])?,
            unique_points: numbers("unique_points", &[t])?
                .into_iter()
                .map(|x| x as usize)
                .collect(),
            camera_to_world: mats(numbers("camera_to_world", &[t, 4, 4])?),
            nocs_to_points: mats(numbers("nocs_to_points", &[t, 4, 4])?),
        })
    }

    /// Point `i` of frame `f` (stored frame).
    pub fn point(&self, f: usize, i: usize) -> [f32; 3] {
        let at = (f * self.points_per_frame + i) * 3;
        [self.points[at], self.points[at + 1], self.points[at + 2]]
    }

    /// The NOCS coordinate of point `i` of frame `f`.
    pub fn nocs_of(&self, f: usize, i: usize) -> [f32; 3] {
        let at = (f * self.points_per_frame + i) * 3;
        [self.nocs[at], self.nocs[at + 1], self.nocs[at + 2]]
    }
}

/// Which part of a dataset an object belongs to (split by object instance).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn dir(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// One object of a dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetObject {
    pub id: String,
    pub name: String,
    pub license: String,
    pub split: Split,
    pub sequences: usize,
    pub parts: Vec<String>,
    pub dropped_triangles: usize,
}

/// `dataset.json`: what was rendered, from what, and how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    pub format: String,
    pub category: Category,
    /// `debian:<category>` or the mesh directory.
    pub source: String,
    pub axes: AxisRule,
    pub nocs_rule: String,
    pub render: RenderConfig,
    pub seed: u64,
    pub objects: Vec<DatasetObject>,
    /// Set for deforming sets: full point clouds, corresponding by index, no sensor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deform: Option<super::deform::DeformConfig>,
    /// A shard of a `--shard I/N` render: `objects` holds the shard's objects only, of
    /// `objects_total` in the whole run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<motionkit_base::Shard>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objects_total: Option<usize>,
}

/// The current `dataset.json` format tag.
pub const DATASET_FORMAT: &str = "motionkit-caspr-objects-1";

/// The NOCS rule, as stored in every `dataset.json`.
pub const NOCS_RULE: &str = "up axis -> +Y, forward axis -> +Z, X = Y x Z; bounding-box centre at (0.5, 0.5, 0.5); uniform scale to a unit bounding-box diagonal; world = NOCS - 0.5";

impl DatasetIndex {
    pub fn read(dir: &Path) -> Result<DatasetIndex> {
        let path = dir.join("dataset.json");
        let text = motionkit_base::fs::read_text(&path)?;
        let index: DatasetIndex = serde_json::from_str(&text).map_err(|e| {
            Error::invalid(path.display(), format!("not a CaSPR dataset index: {e}"))
        })?;
        if index.format != DATASET_FORMAT {
            return Err(Error::invalid(
                path.display(),
                format!("format '{}', expected '{DATASET_FORMAT}'", index.format),
            ));
        }
        Ok(index)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("index serializes");
        motionkit_base::fs::write_atomic(&dir.join("dataset.json"), text.as_bytes())
    }

    /// The sequence files of a split, in object then sequence order.
    pub fn files(&self, dir: &Path, split: Split) -> Vec<(PathBuf, usize)> {
        self.objects
            .iter()
            .filter(|o| o.split == split)
            .flat_map(|o| {
                (0..o.sequences).map(move |k| {
                    (dir.join(split.dir()).join(&o.id).join(ObjectSequence::file_name(k)), k)
                })
            })
            .collect()
    }
}

/// Split `ids` by instance: seeded shuffle, then `test` and `val` counts of
/// `round(fraction * n)` (at least one test object when there are two or more, and one val
/// object when there are three or more, so that training can validate).
pub fn split_objects(
    ids: &[String],
    val_fraction: f64,
    test_fraction: f64,
    seed: u64,
) -> Vec<Split> {
    let n = ids.len();
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = motionkit_base::Rng::for_item(seed, "caspr-split");
    rng.shuffle(&mut order);
    let mut test = (test_fraction * n as f64).round() as usize;
    if n >= 2 {
        test = test.max(1);
    }
    let mut val = (val_fraction * n as f64).round() as usize;
    if n >= 3 && val_fraction > 0.0 {
        val = val.max(1);
    }
    let val = val.min(n - test.min(n));
    let mut out = vec![Split::Train; n];
    for (rank, &i) in order.iter().enumerate() {
        out[i] = if rank < test {
            Split::Test
        } else if rank < test + val {
            Split::Val
        } else {
            Split::Train
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_by_instance_and_seeded() {
        let ids: Vec<String> = (0..20).map(|i| format!("o{i}")).collect();
        let s = split_objects(&ids, 0.1, 0.1, 7);
        assert_eq!(s.iter().filter(|&&x| x == Split::Test).count(), 2);
        assert_eq!(s.iter().filter(|&&x| x == Split::Val).count(), 2);
        assert_eq!(s, split_objects(&ids, 0.1, 0.1, 7));
        assert_ne!(s, split_objects(&ids, 0.1, 0.1, 8));
        assert_eq!(
            split_objects(&ids[..3], 0.1, 0.1, 7).iter().filter(|&&x| x == Split::Test).count(),
            1
        );
    }

    #[test]
    fn sequences_round_trip_and_bad_files_are_named() {
        let dir = motionkit_base::fs::ScratchPath::new("motionkit-seq");
        std::fs::create_dir_all(&dir).unwrap();
        let mut s = ObjectSequence::empty("chair", 0, 2, 3);
        s.points[4] = 1.5;
        s.parts[5] = 1;
        s.part_names = vec!["seat".into(), "leg".into()];
        s.world_time = vec![0.0, 5.0];
        let p = dir.join("s.npz");
        s.write(&p).unwrap();
        assert_eq!(ObjectSequence::read(&p, 0).unwrap(), s);
        s.points[0] = f32::NAN;
        s.write(&p).unwrap();
        let err = ObjectSequence::read(&p, 0).unwrap_err().to_string();
        assert!(err.contains("s.npz") && err.contains("not finite"), "{err}");
    }
}
