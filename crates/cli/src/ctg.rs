//! `motionkit ctg`: controllable traffic generation with STL rules (train, sample, eval).

use std::path::PathBuf;

use clap::{Args, Subcommand};
use motionkit_core::backend::{Device, Tensor};
use motionkit_core::checkpoint::write_atomic;
use motionkit_ctg::CtgConfig;
use motionkit_ctg::config::Preset;
use motionkit_ctg::eval::{EvalOptions, EvalScene, LatentModel, LatentScene};
use motionkit_ctg::rules::{Goal, load_rules};
use motionkit_ctg::sample::{SampleOptions, ScenePlans, sample_scene};
use motionkit_ctg::train::CtgTrainOptions;
use motionkit_data::traffic::{TrafficDataset, TrafficScene, read_scenes};

use crate::ui::Ctx;

/// The shipped CTG model (see models/README.md).
pub const DEFAULT_CKPT: &str = "models/ctg-small";

#[derive(Subcommand, Debug)]
pub enum CtgCmd {
    /// Train the trajectory diffuser on SUMO traffic datasets (`motionkit strive data sumo`).
    Train(TrainArgs),
    /// Sample every vehicle of a scene under STL rules: scene.png, rollout.gif, plans.json and
    /// the per-rule satisfaction (satisfaction.md/json).
    Sample(SampleArgs),
    /// tablectg on a dataset's test scenes: rule violation and robustness, realism, off-road
    /// and collision rates of unguided, filtering, CTG and CVAE latent optimization, and the
    /// trade-off over the guidance weight.
    Eval(EvalArgs),
}

#[derive(Args, Debug)]
pub struct GuideArgs {
    /// Samples per vehicle (filtering keeps the scene sample with the lowest rule loss).
    #[arg(long, default_value_t = 8)]
    samples: usize,
    /// Denoising steps (default: the model's full schedule; fewer = strided DDPM).
    #[arg(long)]
    steps: Option<usize>,
    /// Guidance strength: each denoising step may move the clean prediction by at most this
    /// many posterior standard deviations toward satisfying the rules.
    #[arg(long, default_value_t = 5.0)]
    weight: f64,
    /// Temperature of the smooth robustness used for guidance.
    #[arg(long, default_value_t = 0.2)]
    temperature: f64,
}

impl GuideArgs {
    fn options(&self, seed: u64) -> anyhow::Result<SampleOptions> {
        anyhow::ensure!(self.samples >= 1, "--samples: expected at least 1, got {}", self.samples);
        anyhow::ensure!(
            self.weight.is_finite() && self.weight >= 0.0,
            "--weight: expected a non-negative number, got {}",
            self.weight
        );
        anyhow::ensure!(
            self.temperature.is_finite() && self.temperature > 0.0,
            "--temperature: expected a positive number, got {}",
            self.temperature
        );
        let mut o = SampleOptions::new(self.samples, seed);
        o.steps = self.steps;
        o.weight = self.weight;
        o.temperature = self.temperature;
        Ok(o)
    }
}

#[derive(Args, Debug)]
pub struct SampleArgs {
    /// A traffic scene file: one scene as JSON, or a JSON-lines split (pick with --index / --id);
    /// its maps are read from maps/ beside it.
    #[arg(long)]
    scene: PathBuf,
    /// Which line of a JSON-lines file.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// The scene with this id instead of --index.
    #[arg(long)]
    id: Option<String>,
    /// Rule file: TOML `[[rule]]` tables (formula, vehicles, weight, goal) or one STL formula
    /// per line, e.g. `always(speed <= 8)`.
    #[arg(long)]
    rules: PathBuf,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// CTG checkpoint.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Sample without guidance (filtering only).
    #[arg(long)]
    unguided: bool,
    #[command(flatten)]
    guide: GuideArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Traffic dataset (its test split is evaluated).
    #[arg(long, default_value = crate::strive::DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: PathBuf,
    /// CTG checkpoint.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// STRIVE traffic model whose latents the CVAE baseline optimizes ("none" to skip it).
    #[arg(long, default_value = crate::strive::DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    strive_ckpt: PathBuf,
    /// Test scenes (the first N).
    #[arg(long, default_value_t = 20)]
    scenes: usize,
    #[command(flatten)]
    guide: GuideArgs,
    /// Adam steps of the latent baseline.
    #[arg(long, default_value_t = 50)]
    latent_steps: usize,
    /// Guidance weights of the trade-off curve (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0.3,1,3,10,30")]
    tradeoff: Vec<f64>,
    /// Output directory (tablectg.md/json, tradeoff.json/png, examples/).
    #[arg(long)]
    out: PathBuf,
    /// Evaluate only shard I of N (0-based) of the test scenes: those at positions k with
    /// k % N == I. `motionkit merge` sums the N shards into the tables.
    #[arg(long, default_value = "0/1")]
    shard: motionkit_base::Shard,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Traffic dataset directories (repeat or comma-separate).
    #[arg(long, value_delimiter = ',', default_value = crate::strive::DEFAULT_DATA, value_parser = crate::ui::asset_path)]
    data: Vec<PathBuf>,
    /// Model size: small (CPU, under 45 min) or paper (reference sizes); tiny is for tests.
    #[arg(long, default_value = "small")]
    config: Preset,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the checkpoint in --out.
    #[arg(long)]
    resume: bool,
    /// Optimizer steps (default: 8000 small, 100000 paper).
    #[arg(long)]
    steps: Option<usize>,
    /// Batch size (default: 64 small, 100 paper).
    #[arg(long)]
    batch: Option<usize>,
    #[command(flatten)]
    lr_schedule: crate::ui::LrScheduleArgs,
    /// Stop (with a checkpoint) after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
}

pub fn run(cmd: CtgCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        CtgCmd::Train(a) => train(a, ctx),
        CtgCmd::Sample(a) => sample(a, ctx),
        CtgCmd::Eval(a) => eval(a, ctx),
    }
}

fn train(a: TrainArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let mut opts = CtgTrainOptions::for_preset(a.config);
    opts.run.seed = ctx.seed;
    if let Some(s) = a.steps {
        opts.run.steps = s;
    }
    if let Some(b) = a.batch {
        opts.run.batch = b;
    }
    opts.run.max_seconds = a.minutes.map(|m| m * 60.0).unwrap_or(0.0);
    opts.run.lr_schedule = a.lr_schedule.schedule(opts.run.steps)?;
    let r = motionkit_ctg::train::train(
        &a.data,
        CtgConfig::preset(a.config),
        opts,
        &a.out,
        a.resume,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    crate::ui::print_trained(&r);
    Ok(())
}

/// The scene a user named, and the dataset its maps come from.
fn pick_scene(a: &SampleArgs) -> anyhow::Result<(TrafficScene, TrafficDataset)> {
    let scenes = read_scenes(&a.scene)?;
    let scene = match &a.id {
        Some(id) => scenes
            .into_iter()
            .find(|s| &s.id == id)
            .ok_or_else(|| anyhow::anyhow!("{}: no scene with id `{id}`", a.scene.display()))?,
        None => {
            let n = scenes.len();
            scenes.into_iter().nth(a.index).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: --index {} but the file holds {n} scenes",
                    a.scene.display(),
                    a.index
                )
            })?
        }
    };
    let dir = a.scene.parent().map(|p| p.to_path_buf()).unwrap_or_else(|| PathBuf::from("."));
    Ok((scene, TrafficDataset::open(&dir)?))
}

fn satisfaction_markdown(plans: &ScenePlans, names: &[String]) -> String {
    let mut s = format!(
        "# Rule satisfaction: scene {}, sample {} of {}\n\n| rule | vehicles | satisfied | min robustness |\n|---|---|---|---|\n",
        plans.scene,
        plans.chosen,
        plans.states.len()
    );
    for (r, name) in names.iter().enumerate() {
        let rob: Vec<f64> = (0..plans.vehicles.len())
            .filter(|&a| plans.applies[r][a])
            .map(|a| plans.robustness[r][plans.chosen][a])
            .collect();
        let ok = rob.iter().filter(|x| **x >= 0.0).count();
        let min = rob.iter().copied().fold(f64::INFINITY, f64::min);
        s.push_str(&format!("| {name} | {} | {ok} | {min:.3} |\n", rob.len()));
    }
    s
}

fn sample(a: SampleArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let (model, cfg) = motionkit_ctg::load_model(&a.ckpt, &ctx.device)?;
    let rules = load_rules(&a.rules, cfg.features.future)?;
    let (scene, ds) = pick_scene(&a)?;
    scene.validate(&a.scene.display().to_string()).map_err(|m| anyhow::anyhow!(m))?;
    let map = ds.map(&scene.map)?;
    let mut opts = a.guide.options(ctx.seed)?;
    if a.unguided {
        opts.guided = false;
    }
    std::fs::create_dir_all(&a.out)?;
    let t = std::time::Instant::now();
    let plans = sample_scene(&model, &cfg, &scene, &map.raster, &rules, &opts, &ctx.device)?;
    let seconds = t.elapsed().as_secs_f64();
    let names: Vec<String> = rules
        .iter()
        .map(|r| {
            if r.name == r.text {
                format!("`{}`", r.text)
            } else {
                format!("{} (`{}`)", r.name, r.text)
            }
        })
        .collect();
    let goals: Vec<[f64; 2]> = rules
        .iter()
        .filter_map(|r| match r.goal {
            Goal::Point(p) if r.formula.signals().iter().any(|s| s.name == "dist") => Some(p),
            _ => None,
        })
        .collect();
    let title = format!("{} ({})", scene.id, if a.unguided { "unguided" } else { "CTG" });
    motionkit_ctg::render::scene_picture(&map.raster, &scene, &plans, &goals, &title, 640)
        .save_png(&a.out.join("scene.png"))?;
    let frames = motionkit_ctg::render::animation(&map.raster, &scene, &plans, 480);
    motionkit_viz::save_gif(&a.out.join("rollout.gif"), &frames, 25)?;
    let json = serde_json::json!({ "rules": names, "seconds": seconds, "plans": plans });
    write_atomic(&a.out.join("plans.json"), &serde_json::to_vec_pretty(&json)?)?;
    let md = satisfaction_markdown(&plans, &names);
    write_atomic(&a.out.join("satisfaction.md"), md.as_bytes())?;
    print!("{md}");
    println!(
        "sampled {} vehicles x {} samples in {seconds:.1} s; wrote {}",
        plans.vehicles.len(),
        plans.states.len(),
        a.out.display()
    );
    Ok(())
}

/// STRIVE's traffic model as the latent baseline of the evaluation (the CLI joins the two
/// methods; their crates stay independent).
struct StriveLatent {
    model: motionkit_strive::model::TrafficModel,
    cfg: motionkit_strive::StriveConfig,
    data: TrafficDataset,
}

struct StriveScene<'a> {
    setup: motionkit_strive::attack::setup::Setup<'a>,
    /// Batch slot of each of the scene's vehicles.
    slot_of: Vec<usize>,
}

impl LatentModel for StriveLatent {
    fn name(&self) -> String {
        "STRIVE CVAE".into()
    }
    fn encode<'a>(
        &'a self,
        scene: &'a TrafficScene,
        device: &Device,
    ) -> motionkit_base::Result<Box<dyn LatentScene + 'a>> {
        let map = self.data.map(&scene.map)?;
        let batch = motionkit_strive::batch::Batch::with_maps(&[scene], vec![map], &self.cfg);
        let slots = &batch.slots[0];
        let slot_of = (0..scene.vehicles.len())
            .map(|v| {
                slots.iter().position(|&s| s == v).ok_or_else(|| {
                    motionkit_base::Error::invalid(
                        format!("scene `{}`", scene.id),
                        format!(
                            "more vehicles than the STRIVE model's max_agents ({})",
                            self.cfg.max_agents
                        ),
                    )
                })
            })
            .collect::<motionkit_base::Result<_>>()?;
        let setup =
            motionkit_strive::attack::setup::Setup::new(&self.model, &self.cfg, batch, device);
        Ok(Box::new(StriveScene { setup, slot_of }))
    }
}

impl LatentScene for StriveScene<'_> {
    fn prior(&self) -> (Vec<f32>, Vec<f32>) {
        let l = self.setup.cfg.latent;
        let pick = |rows: &[f32]| -> Vec<f32> {
            self.slot_of.iter().flat_map(|&k| rows[k * l..(k + 1) * l].to_vec()).collect()
        };
        (pick(&self.setup.prior_mean_host), pick(&self.setup.prior_std_host))
    }
    fn decode(&self, z: Tensor<2>) -> Tensor<3> {
        let s = &self.setup;
        let n = s.batch.n;
        // latents into slot order (one scene: every slot holds one of its vehicles)
        let vehicle_of: Vec<usize> =
            (0..n).map(|k| self.slot_of.iter().position(|&x| x == k).unwrap_or(0)).collect();
        let zs = Tensor::cat(vehicle_of.iter().map(|&v| z.clone().narrow(0, v, 1)).collect(), 0);
        let decoded = s.model.decode(&s.ctx, zs, &s.inp, s.cfg, s.batch.future);
        let [_, _, t, _] = decoded.states.dims();
        let world = s.world_states(&decoded).reshape([n, t, 4]);
        Tensor::cat(self.slot_of.iter().map(|&k| world.clone().narrow(0, k, 1)).collect(), 0)
    }
}

/// Scenes pictured by `ctg eval`.
const EXAMPLES: usize = 3;

fn eval(a: EvalArgs, ctx: &Ctx) -> anyhow::Result<()> {
    use burn::module::Module;
    let (model, cfg) = motionkit_ctg::load_model(&a.ckpt, &ctx.device)?;
    let ds = TrafficDataset::open(&a.data)?;
    let test: Vec<TrafficScene> = ds.load_split("test")?.into_iter().take(a.scenes).collect();
    anyhow::ensure!(!test.is_empty(), "{}: the test split holds no scene", a.data.display());
    let maps = test.iter().map(|s| ds.map(&s.map)).collect::<motionkit_data::Result<Vec<_>>>()?;
    let scenes: Vec<EvalScene> =
        test.iter().zip(&maps).map(|(s, m)| EvalScene { scene: s, map: &m.raster }).collect();
    let latent = if a.strive_ckpt.as_os_str() == "none" {
        None
    } else {
        let dev = ctx.device.clone().autodiff();
        let (m, c) = motionkit_strive::load_model(&a.strive_ckpt, &dev)?;
        Some(StriveLatent { model: m.no_grad(), cfg: c, data: TrafficDataset::open(&a.data)? })
    };
    let g = a.guide.options(ctx.seed)?;
    let opts = EvalOptions {
        samples: g.samples,
        steps: g.steps,
        weight: g.weight,
        temperature: g.temperature,
        latent_steps: a.latent_steps,
        latent_lr: 0.05,
        prior_weight: 0.05,
        tradeoff_weights: a.tradeoff.clone(),
        seed: ctx.seed,
    };
    let t = std::time::Instant::now();
    let tallies = motionkit_ctg::eval::tally_scenes(
        &model,
        &cfg,
        &scenes,
        a.shard,
        latent.as_ref().map(|l| l as &dyn LatentModel),
        &opts,
        &ctx.device,
        &mut ctx.progress(),
    )?;
    std::fs::create_dir_all(&a.out)?;
    let note = format!(
        "{} test scenes of `{}` ({} vehicles), model `{}` ({:?} preset, {} denoising steps), {} samples per vehicle, guidance weight {}, smooth-robustness temperature {}; CVAE: {}, {} Adam steps. Seed {}. Command: `motionkit --seed {} ctg eval --data {} --scenes {} --samples {}{} --out DIR`.",
        scenes.len(),
        crate::ui::shown(&a.data),
        test.iter().map(|s| s.vehicles.len()).sum::<usize>(),
        crate::ui::shown(&a.ckpt),
        cfg.preset,
        g.steps.unwrap_or(cfg.diffusion.steps),
        g.samples,
        g.weight,
        g.temperature,
        if latent.is_some() { crate::ui::shown(&a.strive_ckpt) } else { "skipped".into() },
        a.latent_steps,
        ctx.seed,
        ctx.seed,
        crate::ui::shown(&a.data),
        a.scenes,
        g.samples,
        g.steps.map(|s| format!(" --steps {s}")).unwrap_or_default(),
    );
    // pictures: unguided | CTG under the last family's rules on the first scenes
    let family = motionkit_ctg::eval::rule_families(cfg.features.future).pop().expect("families");
    std::fs::create_dir_all(a.out.join("examples"))?;
    let mut examples = vec![];
    for (k, s) in scenes.iter().enumerate().take(EXAMPLES).filter(|(k, _)| a.shard.owns(*k)) {
        let off = SampleOptions { guided: false, ..g.clone() };
        let panels = [(&off, "unguided"), (&g, "CTG")].map(|(o, label)| {
            sample_scene(&model, &cfg, s.scene, s.map, &family.rules, o, &ctx.device)
                .map(|p| motionkit_ctg::render::scene_picture(s.map, s.scene, &p, &[], label, 420))
        });
        let [u, c] = panels;
        let name = format!("examples/{}.png", s.scene.id);
        motionkit_viz::traffic::hstack(&[u?, c?]).save_png(&a.out.join(&name))?;
        examples.push((k, name));
    }
    let tally = motionkit_ctg::eval::CtgTally {
        note,
        scenes_total: scenes.len(),
        shard: (!a.shard.is_whole()).then_some(a.shard),
        weight: opts.weight,
        scenes: tallies,
        examples,
    };
    let md = write_ctg_tally(&a.out, &tally)?;
    print!("{md}");
    println!("evaluated in {:.1} min; wrote {}", t.elapsed().as_secs_f64() / 60.0, a.out.display());
    Ok(())
}

/// Write `talliesctg.json` and, for a whole run, `tablectg.{md,json}`, `tradeoff.{json,png}`;
/// returns the markdown (empty for a shard).
pub fn write_ctg_tally(
    out: &std::path::Path,
    tally: &motionkit_ctg::eval::CtgTally,
) -> anyhow::Result<String> {
    write_atomic(&out.join("talliesctg.json"), &serde_json::to_vec(tally)?)?;
    if tally.shard.is_some() {
        return Ok(String::new());
    }
    let (rows, tradeoff) = tally.tables()?;
    let md = motionkit_ctg::eval::table_markdown(&rows, &tally.note);
    write_atomic(&out.join("tablectg.md"), md.as_bytes())?;
    write_atomic(&out.join("tablectg.json"), &serde_json::to_vec_pretty(&rows)?)?;
    write_atomic(&out.join("tradeoff.json"), &serde_json::to_vec_pretty(&tradeoff)?)?;
    motionkit_ctg::eval::tradeoff_chart(&tradeoff).save_png(&out.join("tradeoff.png"))?;
    Ok(md)
}

/// `motionkit merge` of `ctg eval --shard I/N` directories: the example pictures of every
/// shard and the tables of the whole run.
pub fn merge_eval(dirs: &[PathBuf], out: &std::path::Path) -> anyhow::Result<String> {
    use motionkit_ctg::eval::CtgTally;
    anyhow::ensure!(
        !out.join("talliesctg.json").exists(),
        "{}: already holds an evaluation; choose another --out",
        out.display()
    );
    let tallies: Vec<CtgTally> =
        dirs.iter().map(|d| CtgTally::load(d)).collect::<Result<_, _>>()?;
    let first = &tallies[0];
    let shards: Vec<_> = tallies.iter().map(|t| t.shard).collect();
    let same: Vec<bool> = tallies
        .iter()
        .map(|t| {
            t.note == first.note && t.scenes_total == first.scenes_total && t.weight == first.weight
        })
        .collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, "talliesctg.json")?;
    let mut scenes: Vec<_> = tallies.iter().flat_map(|t| t.scenes.clone()).collect();
    scenes.sort_by_key(|s| s.index);
    let mut examples: Vec<(usize, String)> = vec![];
    for (d, t) in dirs.iter().zip(&tallies) {
        for (k, name) in &t.examples {
            write_atomic(&out.join(name), &std::fs::read(d.join(name))?)?;
            examples.push((*k, name.clone()));
        }
    }
    examples.sort_by_key(|e| e.0);
    let merged = CtgTally { shard: None, scenes, examples, ..first.clone() };
    write_ctg_tally(out, &merged)
}

/// The example rule file of the README and the demo.
pub const EXAMPLE_RULES: &str = "examples/rules/city.toml";

/// What the demo reports.
pub struct Demo {
    pub scene: String,
    pub vehicles: usize,
    /// (rule, vehicle) pairs checked, and how many the chosen samples satisfy.
    pub checks: usize,
    pub satisfied_unguided: usize,
    pub satisfied_guided: usize,
}

/// `motionkit demo`'s CTG part: a test scene of the sample data under the example rules,
/// unguided and guided, pictured side by side in `out/scene.png`, the guided rollout in
/// `out/rollout.gif`.
pub fn demo(out: &std::path::Path, ctx: &Ctx) -> anyhow::Result<Demo> {
    let (model, cfg) = motionkit_ctg::load_model(&crate::ui::shipped(DEFAULT_CKPT), &ctx.device)?;
    let rules = load_rules(&crate::ui::shipped(EXAMPLE_RULES), cfg.features.future)?;
    let ds = TrafficDataset::open(&crate::ui::shipped(crate::strive::DEFAULT_DATA))?;
    let scene = ds
        .load_split("test")?
        .into_iter()
        .find(|s| s.vehicles.len() >= 5)
        .ok_or_else(|| anyhow::anyhow!("the sample data has no test scene with 5 vehicles"))?;
    let map = ds.map(&scene.map)?;
    let guided = SampleOptions::new(8, ctx.seed);
    let unguided = SampleOptions { guided: false, ..guided.clone() };
    let count = |p: &ScenePlans| {
        (0..p.robustness.len())
            .flat_map(|r| (0..p.vehicles.len()).map(move |a| (r, a)))
            .filter(|&(r, a)| p.applies[r][a])
            .map(|(r, a)| (p.robustness[r][p.chosen][a] >= 0.0) as usize)
            .collect::<Vec<_>>()
    };
    let u = sample_scene(&model, &cfg, &scene, &map.raster, &rules, &unguided, &ctx.device)?;
    let g = sample_scene(&model, &cfg, &scene, &map.raster, &rules, &guided, &ctx.device)?;
    std::fs::create_dir_all(out)?;
    let picture = |p: &ScenePlans, label: &str| {
        motionkit_ctg::render::scene_picture(
            &map.raster,
            &scene,
            p,
            &[],
            &format!("{label}: {}", scene.id),
            480,
        )
    };
    motionkit_viz::traffic::hstack(&[picture(&u, "unguided"), picture(&g, "CTG")])
        .save_png(&out.join("scene.png"))?;
    let frames = motionkit_ctg::render::animation(&map.raster, &scene, &g, 480);
    motionkit_viz::save_gif(&out.join("rollout.gif"), &frames, 25)?;
    let (cu, cg) = (count(&u), count(&g));
    Ok(Demo {
        scene: scene.id.clone(),
        vehicles: scene.vehicles.len(),
        checks: cu.len(),
        satisfied_unguided: cu.iter().sum(),
        satisfied_guided: cg.iter().sum(),
    })
}
