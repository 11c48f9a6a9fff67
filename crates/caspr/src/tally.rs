//! What `caspr eval` measures (`talliescaspr.json`): every evaluated sequence's frame values,
//! by the sequence's position in the evaluated list, and the parts that need the whole set
//! (instance propagation, the pictures). A shard (`--shard I/N`) measures the sequences at
//! positions k with k % N == I; shard 0 also does the whole-set parts. [`EvalTally::tables`]
//! takes the medians over all sequences in order, so `motionkit merge` of the N shards writes
//! the files of one unsharded run.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result, Shard};
use serde::{Deserialize, Serialize};

use crate::eval::{
    AccuracyFrames, ArrowFrames, CanonicalFrames, DeformFrames, ModelInfo, PropagationRow,
    ReconstructionFrames, SequencePose,
};

/// The file a `caspr eval` run keeps its measurements in.
pub const TALLY_FILE: &str = "talliescaspr.json";

/// One evaluated sequence's measurements, one entry per model where a table has several.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SequenceTally {
    /// Position in the evaluated list (what its seed is drawn from).
    pub index: usize,
    pub object_id: String,
    pub sequence: usize,
    /// Table 3.1, per canonicalizer.
    pub canonical: Vec<CanonicalFrames>,
    /// Table 3.3, with the first canonicalizer.
    pub pose: Option<SequencePose>,
    /// Table 3.5's temporal row, with the first canonicalizer.
    pub temporal: Option<AccuracyFrames>,
    /// Table 3.2, per reconstructor.
    pub reconstruction: Vec<ReconstructionFrames>,
    /// The arrow of time, with the CaSPR reconstructor.
    pub arrow: Option<ArrowFrames>,
    /// Table 3.4 (deforming sets), per CaSPR reconstructor.
    pub deform: Vec<DeformFrames>,
}

/// A picture of the run and its caption on the page.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Picture {
    pub file: String,
    pub caption: String,
}

/// What needs the whole evaluated set: Table 3.5's instance row and the pictures (of the
/// first sequence, or across objects), made by the whole run or by shard 0.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct WholeSet {
    pub instance: Option<PropagationRow>,
    pub pictures: Vec<Picture>,
}

/// Everything the tables of one `caspr eval` run are made of.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalTally {
    /// The data note every table carries.
    pub note: String,
    pub category: String,
    pub deforming: bool,
    pub points: usize,
    pub seed: u64,
    /// Sequences and frames of the whole evaluated list.
    pub sequences_total: usize,
    pub frames_total: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub canonicalizers: Vec<ModelInfo>,
    pub reconstructors: Vec<ModelInfo>,
    /// Only in the whole run and in shard 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub whole_set: Option<WholeSet>,
    pub sequences: Vec<SequenceTally>,
}

/// One table: its file name, markdown and JSON rows (fields in their declared order).
pub struct Table {
    pub name: &'static str,
    pub markdown: String,
    pub json: String,
}

fn table<T: Serialize>(name: &'static str, markdown: String, rows: &T) -> Table {
    Table { name, markdown, json: serde_json::to_string_pretty(rows).expect("rows serialize") }
}

impl EvalTally {
    /// The same settings (everything but the shard and the measurements).
    pub fn same_run(&self, other: &EvalTally) -> bool {
        self.note == other.note
            && self.category == other.category
            && self.deforming == other.deforming
            && self.points == other.points
            && self.seed == other.seed
            && self.sequences_total == other.sequences_total
            && self.frames_total == other.frames_total
            && self.canonicalizers == other.canonicalizers
            && self.reconstructors == other.reconstructors
    }

    /// Every sequence's measurements in order, refusing a missing or repeated one.
    fn complete(&self) -> Result<Vec<&SequenceTally>> {
        let mut all: Vec<&SequenceTally> = self.sequences.iter().collect();
        all.sort_by_key(|s| s.index);
        if all.iter().map(|s| s.index).ne(0..self.sequences_total) {
            return Err(Error::Invalid(format!(
                "CaSPR tallies of {} of {} sequences (a shard is missing or repeated)",
                all.len(),
                self.sequences_total
            )));
        }
        Ok(all)
    }

    /// The tables, in page order: 3.1, 3.3, 3.5, the arrow of time, 3.2; or 3.4 alone.
    pub fn tables(&self) -> Result<Vec<Table>> {
        use crate::eval;
        use crate::report::{arrow_md, table31_md, table32_md, table33_md, table34_md, table35_md};
        let all = self.complete()?;
        let (note, category) = (&self.note, self.category.as_str());
        let mut tables = Vec::new();
        if self.deforming {
            let rows: Vec<_> = (self.reconstructors.iter().enumerate())
                .map(|(k, m)| {
                    let t: Vec<_> = all.iter().map(|s| &s.deform[k]).collect();
                    eval::deform_row(m, category, &t)
                })
                .collect();
            tables.push(table("table34", table34_md(&rows, note), &rows));
            return Ok(tables);
        }
        if !self.canonicalizers.is_empty() {
            let rows: Vec<_> = (self.canonicalizers.iter().enumerate())
                .map(|(k, m)| {
                    let t: Vec<_> = all.iter().map(|s| &s.canonical[k]).collect();
                    eval::canonical_row(m, category, self.frames_total, &t)
                })
                .collect();
            tables.push(table("table31", table31_md(&rows, note), &rows));
            let pose: Vec<_> = all.iter().filter_map(|s| s.pose.as_ref()).collect();
            let rows = eval::pose_rows(category, &pose);
            tables.push(table("table33", table33_md(&rows, note), &rows));
            let temporal: Vec<_> = all.iter().filter_map(|s| s.temporal.as_ref()).collect();
            let mut rows = vec![eval::propagation_row("Temporal propagation", category, &temporal)];
            rows.extend(self.whole_set.as_ref().and_then(|w| w.instance.clone()));
            tables.push(table("table35", table35_md(&rows, note), &rows));
        }
        if all.iter().any(|s| s.arrow.is_some()) {
            let arrow: Vec<_> = all.iter().filter_map(|s| s.arrow.as_ref()).collect();
            let a = eval::arrow_of_time(&arrow);
            tables.push(table("arrow_of_time", arrow_md(&a, note), &a));
        }
        if !self.reconstructors.is_empty() {
            let rows: Vec<_> = (self.reconstructors.iter().enumerate())
                .map(|(k, m)| {
                    let t: Vec<_> = all.iter().map(|s| &s.reconstruction[k]).collect();
                    eval::reconstruction_row(m, category, self.points, &t)
                })
                .collect();
            tables.push(table("table32", table32_md(&rows, note), &rows));
        }
        Ok(tables)
    }

    pub fn load(dir: &Path) -> Result<EvalTally> {
        let path = dir.join(TALLY_FILE);
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            Error::Invalid(format!("{}: not the tallies of `caspr eval`: {e}", path.display()))
        })
    }

    /// Write `talliescaspr.json` and, for a whole run, every table (`.md` and `.json`) and
    /// `index.html`. Returns the names of the tables written, sorted.
    pub fn write(&self, dir: &Path) -> Result<Vec<String>> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create", e))?;
        let bytes = serde_json::to_vec(self).expect("tallies serialize");
        motionkit_base::fs::write_atomic(&dir.join(TALLY_FILE), &bytes)?;
        if self.shard.is_some() {
            return Ok(Vec::new());
        }
        let tables = self.tables()?;
        for t in &tables {
            motionkit_base::fs::write_atomic(
                &dir.join(format!("{}.md", t.name)),
                t.markdown.as_bytes(),
            )?;
            motionkit_base::fs::write_atomic(
                &dir.join(format!("{}.json", t.name)),
                t.json.as_bytes(),
            )?;
        }
        let pictures = self.whole_set.as_ref().map(|w| w.pictures.clone()).unwrap_or_default();
        let pages: Vec<String> = tables.iter().map(|t| t.markdown.clone()).collect();
        crate::report::write_index(dir, &pages, &pictures)?;
        let mut names: Vec<String> = tables.iter().map(|t| t.name.to_string()).collect();
        names.sort();
        Ok(names)
    }
}

/// Merge the N shards of one `caspr eval --shard I/N` run into `out`: the tallies of every
/// sequence, shard 0's whole-set parts and pictures, the tables and the page.
pub fn merge_shards(dirs: &[PathBuf], out: &Path) -> Result<EvalTally> {
    let tallies: Vec<EvalTally> = dirs.iter().map(|d| EvalTally::load(d)).collect::<Result<_>>()?;
    let first = &tallies[0];
    let shards: Vec<Option<Shard>> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies.iter().map(|t| t.same_run(first)).collect();
    let order = motionkit_base::shard::in_shard_order(dirs, &shards, &same, TALLY_FILE)?;
    if out.join(TALLY_FILE).exists() {
        return Err(Error::Invalid(format!("{}: already holds an evaluation", out.display())));
    }
    let zero = &tallies[order[0]];
    let whole_set = zero.whole_set.clone().ok_or_else(|| {
        Error::Invalid(format!(
            "{}: shard 0 holds no whole-set results (instance propagation, pictures)",
            dirs[order[0]].join(TALLY_FILE).display()
        ))
    })?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, "create", e))?;
    for p in &whole_set.pictures {
        let from = dirs[order[0]].join(&p.file);
        let bytes = std::fs::read(&from).map_err(|e| Error::io(&from, "read", e))?;
        motionkit_base::fs::write_atomic(&out.join(&p.file), &bytes)?;
    }
    let mut sequences: Vec<SequenceTally> =
        tallies.iter().flat_map(|t| t.sequences.iter().cloned()).collect();
    sequences.sort_by_key(|s| s.index);
    let merged = EvalTally { shard: None, whole_set: Some(whole_set), sequences, ..first.clone() };
    merged.write(out)?;
    Ok(merged)
}
