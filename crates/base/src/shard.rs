//! Shards of a batch command: `--shard I/N` takes every item whose position `k` in the seeded
//! item list has `k % N == I` (0-based `I`, as Kubernetes' completion index; Slurm arrays can
//! start at 0). Each item's randomness comes from the global seed and the item's own id, never
//! from its place in a run, so the N shards together write exactly the files of one run, and
//! `motionkit merge` puts them together.

use serde::{Deserialize, Serialize};

/// Shard `index` of `count` (`0 <= index < count`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard::WHOLE
    }
}

impl Shard {
    /// The whole run (one shard).
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn is_whole(&self) -> bool {
        self.count == 1
    }

    /// Whether the item at position `k` of the item list belongs to this shard.
    pub fn owns(&self, k: usize) -> bool {
        k % self.count == self.index
    }

    /// This shard's items, in order.
    pub fn select<T>(&self, items: impl IntoIterator<Item = T>) -> Vec<T> {
        items.into_iter().enumerate().filter(|(k, _)| self.owns(*k)).map(|(_, x)| x).collect()
    }

    /// Put the shards' item lists (shard `i` at `parts[i]`, each in its own order) back into
    /// the order of the whole list: the inverse of [`Shard::select`] over all shards.
    pub fn interleave<T>(parts: Vec<Vec<T>>) -> Vec<T> {
        let count = parts.len();
        let total: usize = parts.iter().map(Vec::len).sum();
        let mut iters: Vec<_> = parts.into_iter().map(Vec::into_iter).collect();
        (0..total).filter_map(|k| iters[k % count].next()).collect()
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || {
            format!(
                "`{s}`: expected I/N with 0 <= I < N, for example 0/4 (shards are numbered from 0)"
            )
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// Check that the outputs in `dirs` are the N shards of one run and put them in shard order.
/// `shards[i]` is the shard that `dirs[i]` says it holds (`None` for a whole run) and
/// `same_run[i]` whether its settings are those of `dirs[0]`; `manifest` names the file both
/// come from. Refuses a shard of another run, a shard given twice and a missing shard. Returns
/// the positions in `dirs` of shards `0..N`.
pub fn in_shard_order(
    dirs: &[std::path::PathBuf],
    shards: &[Option<Shard>],
    same_run: &[bool],
    manifest: &str,
) -> crate::Result<Vec<usize>> {
    let Some(first) = dirs.first() else {
        return Err(crate::Error::Invalid("merge: no shard directory given".into()));
    };
    let count = shards[0].map_or(1, |s| s.count);
    let mut owner: Vec<Option<usize>> = vec![None; count];
    for (i, dir) in dirs.iter().enumerate() {
        let shard = shards[i].unwrap_or_default();
        if !same_run[i] || shard.count != count {
            return Err(crate::Error::Invalid(format!(
                "{}: is a shard of another run than {} (its settings or shard count differ)",
                dir.join(manifest).display(),
                first.display()
            )));
        }
        if let Some(other) = owner[shard.index] {
            return Err(crate::Error::Invalid(format!(
                "{}: shard {shard} is also given as {}",
                dir.display(),
                dirs[other].display()
            )));
        }
        owner[shard.index] = Some(i);
    }
    owner
        .iter()
        .enumerate()
        .map(|(k, o)| {
            o.ok_or_else(|| {
                crate::Error::Invalid(format!(
                    "shard {k}/{count} is missing from the directories given ({} given)",
                    dirs.len()
                ))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_items_and_interleave_back() {
        let items: Vec<usize> = (0..11).collect();
        for count in 1..=4 {
            let parts: Vec<Vec<usize>> =
                (0..count).map(|index| Shard { index, count }.select(items.clone())).collect();
            let mut all: Vec<usize> = parts.concat();
            all.sort();
            assert_eq!(all, items, "every item in exactly one of {count} shards");
            assert_eq!(Shard::interleave(parts), items);
        }
    }

    #[test]
    fn shard_outputs_are_checked_and_ordered() {
        let dirs: Vec<std::path::PathBuf> = ["a", "b", "c"].iter().map(|d| d.into()).collect();
        let s = |index| Some(Shard { index, count: 3 });
        let order = in_shard_order(&dirs, &[s(2), s(0), s(1)], &[true; 3], "m.json").unwrap();
        assert_eq!(order, vec![1, 2, 0]);
        let e = in_shard_order(&dirs, &[s(2), s(0), s(0)], &[true; 3], "m.json").unwrap_err();
        assert!(e.to_string().contains("shard 0/3 is also given as b"), "{e}");
        let e = in_shard_order(&dirs[..2], &[s(2), s(0)], &[true; 2], "m.json").unwrap_err();
        assert!(e.to_string().contains("shard 1/3 is missing"), "{e}");
        let e =
            in_shard_order(&dirs, &[s(2), s(0), s(1)], &[true, false, true], "m.json").unwrap_err();
        assert!(e.to_string().contains("b/m.json: is a shard of another run"), "{e}");
    }

    #[test]
    fn shard_specs_parse_or_say_what_is_expected() {
        assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
        assert_eq!(Shard { index: 2, count: 3 }.to_string(), "2/3");
        for bad in ["3/3", "1/0", "a/2", "1", "-1/2"] {
            let e = bad.parse::<Shard>().unwrap_err();
            assert!(e.contains(bad) && e.contains("0 <= I < N"), "{e}");
        }
    }
}
