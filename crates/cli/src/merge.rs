//! `motionkit merge --from DIR... --out DIR`: the outputs of the N shards of one batch command
//! (`--shard I/N`) put together into what one unsharded run writes.

use std::path::{Path, PathBuf};

use clap::Args;

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// The shard output directories (all N of them, any order).
    #[arg(long, required = true, num_args = 1..)]
    from: Vec<PathBuf>,
    /// Where the merged run goes (must not hold one).
    #[arg(long)]
    out: PathBuf,
}

/// What a shard directory holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ShardKind {
    /// `trace data orca`: `dataset.toml` and split folders.
    OrcaDataset,
    /// `strive data sumo`: `dataset.toml`, `{train,val,test}.jsonl`, `maps/`.
    SumoDataset,
    /// `strive attack`: `summary.json`, `scenarios/`, `img/`.
    StriveAttack,
    /// `strive eval-model`: `tallies45.json`.
    StriveEvalModel,
    /// `trace eval`: `tallies51.json`, `img/`.
    TraceEval,
    /// `humor eval-fit`: `tallies22.json` (Table 2.2) and/or `tallies23.json` (Tables 2.3, 2.4).
    HumorEvalFit,
    /// `humor eval-prior`: `tallies21.json`.
    HumorEvalPrior,
    /// `caspr data render`: `dataset.json` (format motionkit-caspr-objects) and split folders.
    CasprDataset,
    /// `ctg eval`: `talliesctg.json`, `examples/`.
    CtgEval,
    /// `caspr eval`: `talliescaspr.json` (and shard 0's pictures).
    CasprEval,
    /// `trace forecast`: `talliesforecast.json`.
    TraceForecast,
    /// `pacer eval`: `eval.json` with its episode tallies.
    PacerEval,
}

impl std::fmt::Display for ShardKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ShardKind::OrcaDataset => "a `trace data orca` dataset",
            ShardKind::SumoDataset => "a `strive data sumo` dataset",
            ShardKind::StriveAttack => "a `strive attack` run",
            ShardKind::StriveEvalModel => "a `strive eval-model` evaluation",
            ShardKind::TraceEval => "a `trace eval` evaluation",
            ShardKind::HumorEvalFit => "a `humor eval-fit` evaluation",
            ShardKind::HumorEvalPrior => "a `humor eval-prior` evaluation",
            ShardKind::CasprDataset => "a `caspr data render` dataset",
            ShardKind::CtgEval => "a `ctg eval` evaluation",
            ShardKind::CasprEval => "a `caspr eval` evaluation",
            ShardKind::TraceForecast => "a `trace forecast` evaluation",
            ShardKind::PacerEval => "a `pacer eval` evaluation",
        })
    }
}

fn kind_of(dir: &Path) -> anyhow::Result<ShardKind> {
    if dir.join("summary.json").is_file() {
        Ok(ShardKind::StriveAttack)
    } else if dir.join("tallies45.json").is_file() {
        Ok(ShardKind::StriveEvalModel)
    } else if dir.join("tallies51.json").is_file() {
        Ok(ShardKind::TraceEval)
    } else if std::fs::read_to_string(dir.join("dataset.json"))
        .is_ok_and(|t| t.contains("motionkit-caspr-objects"))
    {
        Ok(ShardKind::CasprDataset)
    } else if dir.join(motionkit_trace::eval::forecast::TALLY_FILE).is_file() {
        Ok(ShardKind::TraceForecast)
    } else if dir.join(motionkit_caspr::tally::TALLY_FILE).is_file() {
        Ok(ShardKind::CasprEval)
    } else if dir.join("talliesctg.json").is_file() {
        Ok(ShardKind::CtgEval)
    } else if motionkit_pacer::eval::is_eval_dir(dir) {
        Ok(ShardKind::PacerEval)
    } else if dir.join("tallies21.json").is_file() {
        Ok(ShardKind::HumorEvalPrior)
    } else if dir.join("tallies22.json").is_file() || dir.join("tallies23.json").is_file() {
        Ok(ShardKind::HumorEvalFit)
    } else if dir.join("dataset.toml").is_file() {
        let text = std::fs::read_to_string(dir.join("dataset.toml")).unwrap_or_default();
        if text.contains("strive data sumo") {
            Ok(ShardKind::SumoDataset)
        } else {
            Ok(ShardKind::OrcaDataset)
        }
    } else {
        anyhow::bail!(
            "{}: not the output of a command motionkit can merge (expected the dataset of \
             `trace data orca`, `strive data sumo` or `caspr data render`, the summary.json of `strive attack`, or the \
             tallies of `strive eval-model`, `trace eval`, `trace forecast`, `humor eval-prior`, `humor eval-fit`, `ctg eval`, `caspr eval` or `pacer eval`)",
            dir.display()
        )
    }
}

pub fn run(a: MergeArgs) -> anyhow::Result<()> {
    let kind = kind_of(&a.from[0])?;
    for d in &a.from[1..] {
        let k = kind_of(d)?;
        if k != kind {
            anyhow::bail!("{}: holds {k}, but {} holds {kind}", d.display(), a.from[0].display());
        }
    }
    match kind {
        ShardKind::OrcaDataset => {
            let n = motionkit_data::orca::merge_shards(&a.from, &a.out)?;
            println!("merged {} shards: {n} scenes in {}", a.from.len(), a.out.display());
        }
        ShardKind::SumoDataset => {
            let info = motionkit_data::sumo::merge_shards(&a.from, &a.out)?;
            let total: usize = info.scenes.values().sum();
            println!(
                "merged {} shards: {total} scenes of {} networks in {}",
                a.from.len(),
                info.nets.len(),
                a.out.display()
            );
        }
        ShardKind::StriveAttack => {
            let s = motionkit_strive::generate::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: {} scenarios against {} in {}",
                a.from.len(),
                s.rows.len(),
                s.planner,
                a.out.join("index.html").display()
            );
        }
        ShardKind::TraceEval => {
            motionkit_trace::eval::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: Table 5.1 in {}",
                a.from.len(),
                a.out.join("table51.md").display()
            );
        }
        ShardKind::CtgEval => {
            crate::ctg::merge_eval(&a.from, &a.out)?;
            println!("merged {} shards: {}", a.from.len(), a.out.join("tablectg.md").display());
        }
        ShardKind::TraceForecast => {
            motionkit_trace::eval::forecast::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: {}",
                a.from.len(),
                a.out.join("table_forecast.md").display()
            );
        }
        ShardKind::CasprEval => {
            let t = motionkit_caspr::tally::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: CaSPR tables of {} sequences in {}",
                a.from.len(),
                t.sequences.len(),
                a.out.join("index.html").display()
            );
        }
        ShardKind::CasprDataset => {
            let index = motionkit_data::objects::dataset::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: {} objects in {}",
                a.from.len(),
                index.objects.len(),
                a.out.display()
            );
        }
        ShardKind::HumorEvalPrior => {
            motionkit_humor::eval::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: Table 2.1 in {}",
                a.from.len(),
                a.out.join("table21.md").display()
            );
        }
        ShardKind::HumorEvalFit => {
            let has = |f: &str| a.from.iter().all(|d| d.join(f).is_file());
            let mut tables = vec![];
            if has("tallies22.json") {
                motionkit_humor::fit::eval::merge_shards(&a.from, &a.out)?;
                tables.push("table22.md");
            }
            if has("tallies23.json") {
                motionkit_humor::fit::eval_rgb::merge_shards(&a.from, &a.out)?;
                tables.extend(["table23.md", "table24.md"]);
            }
            anyhow::ensure!(
                !tables.is_empty(),
                "the shards hold different tables (tallies22.json or tallies23.json in some only)"
            );
            println!(
                "merged {} shards: {} in {}",
                a.from.len(),
                tables.join(", "),
                a.out.display()
            );
        }
        ShardKind::PacerEval => {
            let r = motionkit_pacer::eval::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: {} episodes, fail rate {:.3} in {}",
                a.from.len(),
                r.episodes,
                r.fail_rate,
                a.out.join("eval.md").display()
            );
        }
        ShardKind::StriveEvalModel => {
            let rows = motionkit_strive::evaluate::merge_shards(&a.from, &a.out)?;
            println!(
                "merged {} shards: Table 4.5 of {} models in {}",
                a.from.len(),
                rows.len(),
                a.out.join("table45.md").display()
            );
        }
    }
    Ok(())
}
