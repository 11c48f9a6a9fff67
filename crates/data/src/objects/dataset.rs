//! Rendering a whole dataset directory from a mesh source.

use std::path::Path;

use motionkit_base::{Error, Result, Rng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::catalog::MeshSource;
use super::deform::{DeformConfig, deform_sequence};
use super::nocs::{nocs_transform, to_nocs};
use super::render::{RenderConfig, render_sequence};
use super::sequence::{
    DATASET_FORMAT, DatasetIndex, DatasetObject, NOCS_RULE, ObjectSequence, Split, split_objects,
};

/// What to render.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    pub render: RenderConfig,
    pub sequences_per_object: usize,
    /// Use only the first objects (by id), for small sets; all when None.
    pub max_objects: Option<usize>,
    pub val_fraction: f64,
    pub test_fraction: f64,
    pub seed: u64,
    /// Deforming full point clouds instead of rigid depth renders (the render config gives
    /// frames, points and duration).
    pub deform: Option<DeformConfig>,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            render: RenderConfig::default(),
            sequences_per_object: 5,
            max_objects: None,
            val_fraction: 0.1,
            test_fraction: 0.1,
            seed: 0,
            deform: None,
        }
    }
}

/// The objects kept under `max_objects`: the split is made over the whole source (so an
/// object's split does not change with the limit); then a proportional share of test and val
/// objects (at least one each where there are any) and the rest from train, in id order.
fn select(splits: &[Split], max_objects: usize) -> Vec<usize> {
    if max_objects >= splits.len() {
        return (0..splits.len()).collect();
    }
    let of = |s: Split| (0..splits.len()).filter(move |&i| splits[i] == s);
    let share = |s: Split| {
        let n = of(s).count();
        ((n * max_objects).div_ceil(splits.len())).max((n > 0) as usize).min(n)
    };
    let test = share(Split::Test).min(max_objects);
    let val = share(Split::Val).min(max_objects - test);
    let mut keep: Vec<usize> = of(Split::Test).take(test).chain(of(Split::Val).take(val)).collect();
    keep.extend(of(Split::Train).take(max_objects - keep.len()));
    keep.sort_unstable();
    keep
}

/// Render every object of `source` into `out` (`<split>/<id>/seq_<k>.npz`, then
/// `dataset.json`). Each sequence draws from the seed and `<id>/<k>` alone, so a dataset does
/// not depend on thread count or on which other objects it holds. `out` must not already hold
/// a dataset unless `overwrite`.
pub fn render_dataset(
    source: &MeshSource,
    source_text: &str,
    config: &DatasetConfig,
    out: &Path,
    overwrite: bool,
    on_object: &(dyn Fn(&str) + Sync),
) -> Result<DatasetIndex> {
    config.render.validate().map_err(|m| Error::invalid("render config", m))?;
    if config.sequences_per_object == 0 {
        return Err(Error::invalid("--sequences", "must be at least 1"));
    }
    if out.join("dataset.json").exists() && !overwrite {
        return Err(Error::invalid(
            out.display(),
            "already holds a dataset (dataset.json); pass --overwrite to replace it",
        ));
    }
    let all = source.list()?;
    let ids: Vec<String> = all.iter().map(|e| e.id.clone()).collect();
    let all_splits = split_objects(&ids, config.val_fraction, config.test_fraction, config.seed);
    let keep = select(&all_splits, config.max_objects.unwrap_or(usize::MAX));
    let entries: Vec<_> = keep.iter().map(|&i| all[i].clone()).collect();
    let splits: Vec<_> = keep.iter().map(|&i| all_splits[i]).collect();
    let axes = source.axes();
    let objects: Vec<DatasetObject> = entries
        .par_iter()
        .zip(splits.par_iter())
        .map(|(entry, &split)| {
            let object = entry.load()?;
            let at = format!("object '{}'", entry.id);
            let t = nocs_transform(&object.mesh, axes)
                .ok_or_else(|| Error::invalid(&at, "the mesh is flat or empty"))?;
            let mesh = to_nocs(&object.mesh, &t);
            let dir = out.join(split.dir()).join(&entry.id);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, "create", e))?;
            for k in 0..config.sequences_per_object {
                let mut rng = Rng::for_item(config.seed, &format!("{}/{k}", entry.id));
                let seq = match &config.deform {
                    Some(d) => deform_sequence(&mesh, &config.render, d, &entry.id, k, &mut rng)?,
                    None => render_sequence(&mesh, &config.render, &entry.id, k, &mut rng)?,
                };
                seq.write(&dir.join(ObjectSequence::file_name(k)))?;
            }
            on_object(&entry.id);
            Ok(DatasetObject {
                id: entry.id.clone(),
                name: entry.name.clone(),
                license: entry.license.clone(),
                split,
                sequences: config.sequences_per_object,
                parts: if mesh.groups.is_empty() {
                    vec![String::new()]
                } else {
                    mesh.groups.clone()
                },
                dropped_triangles: object.dropped_triangles,
            })
        })
        .collect::<Result<_>>()?;
    let index = DatasetIndex {
        format: DATASET_FORMAT.into(),
        category: source.category(),
        source: source_text.to_string(),
        axes,
        nocs_rule: NOCS_RULE.into(),
        render: config.render.clone(),
        seed: config.seed,
        objects,
        deform: config.deform.clone(),
    };
    index.write(out)?;
    Ok(index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_limited_dataset_keeps_test_and_val_objects_and_their_splits() {
        let mut splits = vec![Split::Train; 20];
        splits[3] = Split::Test;
        splits[17] = Split::Test;
        splits[9] = Split::Val;
        let keep = select(&splits, 5);
        assert_eq!(keep.len(), 5);
        assert!(keep.contains(&3) && keep.contains(&9));
        assert_eq!(keep.iter().filter(|&&i| splits[i] == Split::Train).count(), 3);
        assert_eq!(select(&splits, 50).len(), 20);
    }
}
