//! Rendering a whole dataset directory from a mesh source.

use std::path::Path;

use motionkit_base::{Error, Result, Rng, Shard};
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
#[allow(clippy::too_many_arguments)]
pub fn render_dataset(
    source: &MeshSource,
    source_text: &str,
    config: &DatasetConfig,
    shard: Shard,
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
    // a shard renders the kept objects at positions k with k % N == I; every sequence is drawn
    // from the seed and its object's id, so the shards render what one run renders
    let objects_total = keep.len();
    let keep = shard.select(keep);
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
        shard: (!shard.is_whole()).then_some(shard),
        objects_total: (!shard.is_whole()).then_some(objects_total),
    };
    index.write(out)?;
    Ok(index)
}

/// Merge the shard directories of one `caspr data render --shard I/N` run into `out`: every
/// object's sequences, and the `dataset.json` of the whole run (objects in the run's order).
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> Result<DatasetIndex> {
    let indexes: Vec<DatasetIndex> =
        dirs.iter().map(|d| DatasetIndex::read(d)).collect::<Result<_>>()?;
    let whole = |i: &DatasetIndex| DatasetIndex {
        objects: vec![],
        shard: None,
        objects_total: None,
        ..i.clone()
    };
    let first = &indexes[0];
    let shards: Vec<Option<Shard>> = indexes.iter().map(|i| i.shard).collect();
    let same: Vec<bool> = indexes
        .iter()
        .map(|i| whole(i) == whole(first) && i.objects_total == first.objects_total)
        .collect();
    let by_index = motionkit_base::shard::in_shard_order(dirs, &shards, &same, "dataset.json")?;
    if out.join("dataset.json").exists() {
        return Err(Error::invalid(
            out.display(),
            "already holds a dataset (dataset.json); choose another --out",
        ));
    }
    let parts: Vec<Vec<DatasetObject>> =
        by_index.iter().map(|&d| indexes[d].objects.clone()).collect();
    let objects = Shard::interleave(parts);
    if let Some(total) = first.objects_total.filter(|&t| t != objects.len()) {
        return Err(Error::invalid(
            out.display(),
            format!("the shards hold {} of the run's {total} objects", objects.len()),
        ));
    }
    for (d, ix) in indexes.iter().enumerate() {
        for o in &ix.objects {
            let rel = Path::new(o.split.dir()).join(&o.id);
            copy_dir(&dirs[d].join(&rel), &out.join(&rel))?;
        }
    }
    let index = DatasetIndex { objects, shard: None, objects_total: None, ..first.clone() };
    index.write(out)?;
    Ok(index)
}

/// Copy the files of `from` into `to` (one level: an object's sequence files).
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, "create", e))?;
    for e in std::fs::read_dir(from).map_err(|e| Error::io(from, "list", e))? {
        let e = e.map_err(|e| Error::io(from, "list", e))?;
        let target = to.join(e.file_name());
        if target.exists() {
            return Err(Error::invalid(target.display(), "is in two shards"));
        }
        std::fs::copy(e.path(), &target).map_err(|err| Error::io(e.path(), "copy", err))?;
    }
    Ok(())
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
