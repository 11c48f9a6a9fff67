//! `motionkit demo`: guided crowds on a freshly generated ORCA-Maps scene with the shipped TRACE
//! model, a STRIVE attack, HuMoR sampling and fitting, and CaSPR canonicalization and
//! reconstruction of a held-out chair; writes pictures and GIFs.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use motionkit_data::orca::{OrcaConfig, generate_scene};
use motionkit_trace::guidance::parse_spec;
use motionkit_trace::render::{render_plans, rollout_frames};
use motionkit_trace::sample::{
    ClosedLoop, PlanRequest, SampleOpts, closed_loop, plannable, sample_scene,
};

use crate::trace::{DEFAULT_CKPT, goals_ahead};
use crate::ui::Ctx;

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output directory.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// TRACE checkpoint.
    #[arg(long, default_value = DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    ckpt: PathBuf,
    /// Denoising steps (strided sampling keeps the demo under a minute on a laptop CPU).
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// STRIVE traffic model checkpoint (for the attack part of the demo).
    #[arg(long, default_value = crate::strive::DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    strive_ckpt: PathBuf,
    /// Skip the TRACE part.
    #[arg(long)]
    no_trace: bool,
    /// Skip the STRIVE part.
    #[arg(long)]
    no_strive: bool,
    /// Skip the HuMoR part.
    #[arg(long)]
    no_humor: bool,
    /// Skip the CaSPR part.
    #[arg(long)]
    no_caspr: bool,
    /// Skip the CTG part.
    #[arg(long)]
    no_ctg: bool,
    /// Skip the PACER part.
    #[arg(long)]
    no_pacer: bool,
    /// PACER controller checkpoint (for the physics part of the demo).
    #[arg(long, default_value = crate::pacer::DEFAULT_CKPT, value_parser = crate::ui::asset_path)]
    pacer_ckpt: PathBuf,
}

pub fn run(a: DemoArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let mut plan = None;
    if !a.no_trace {
        plan = Some(trace_demo(&a, ctx)?);
    }
    if !a.no_strive {
        strive_demo(&a, ctx)?;
    }
    if !a.no_humor {
        let t = Instant::now();
        crate::humor::demo(&a.out.join("humor"), ctx)?;
        println!(
            "humor: 3 s of motion sampled from the held-out clip dance_b in {:.1} s -> {}",
            t.elapsed().as_secs_f64(),
            a.out.join("humor/sample_00.gif").display()
        );
        let t = Instant::now();
        let error = crate::humor::demo_fit(&a.out.join("humor/fit"), ctx)?;
        println!(
            "humor: 1 s of 4 cm noisy joints of the held-out clip turn_right1 fitted in {:.1} s, {error:.1} cm mean joint error (the noise: 6.4 cm) -> {}",
            t.elapsed().as_secs_f64(),
            a.out.join("humor/fit/fit.gif").display()
        );
    }
    if !a.no_caspr {
        let t = Instant::now();
        let d = crate::caspr::demo(&a.out.join("caspr"), ctx)?;
        println!(
            "caspr: the held-out chair designChair canonicalized (spatial error {:.3}, time error {:.3}) and reconstructed at 10 observed and 30 interpolated times (median Chamfer x1000 {:.2}) in {:.1} s -> {}",
            d.spatial_error,
            d.time_error,
            d.chamfer_x1000,
            t.elapsed().as_secs_f64(),
            a.out.join("caspr").display()
        );
    }
    if !a.no_ctg {
        let t = Instant::now();
        let d = crate::ctg::demo(&a.out.join("ctg"), ctx)?;
        println!(
            "ctg: {} vehicles of the test scene {} under examples/rules/city.toml: {} of {} rule checks satisfied unguided, {} with CTG guidance, in {:.1} s -> {}",
            d.vehicles,
            d.scene,
            d.satisfied_unguided,
            d.checks,
            d.satisfied_guided,
            t.elapsed().as_secs_f64(),
            a.out.join("ctg/scene.png").display()
        );
    }
    if !a.no_pacer {
        let t = Instant::now();
        let (what, path) = match plan {
            Some(p) => ("the first pedestrian's closed-loop TRACE plan", p),
            None => (
                "a gentle curve",
                (0..31)
                    .map(|k| {
                        let s = k as f64 * 0.1;
                        [1.2 * s, 0.15 * s * s]
                    })
                    .collect(),
            ),
        };
        let path = motionkit_pacer::trajectory::Path2 { dt: 0.1, points: path };
        let summary = crate::pacer::demo(&a.pacer_ckpt, &path, &a.out.join("pacer"), ctx)?;
        println!(
            "pacer: the simulated humanoid on {what} ({:.1} m/s): {:?} after {:.1} s, following error {:.2} m, in {:.1} s -> {}",
            path.mean_speed(),
            summary.outcome,
            summary.seconds,
            summary.following_error_m,
            t.elapsed().as_secs_f64(),
            a.out.join("pacer/follow.gif").display()
        );
    }
    println!("demo done in {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}

/// One STRIVE attack on a sample scene against the rule-based planner.
fn strive_demo(a: &DemoArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let s = Instant::now();
    let adev = ctx.device.clone().autodiff();
    let (model, cfg) = motionkit_strive::load_model(&a.strive_ckpt, &adev)
        .map_err(|e| anyhow::anyhow!("{e} (the shipped traffic model lives in models/strive-small; pass --strive-ckpt to use another)"))?;
    let ds = motionkit_data::traffic::TrafficDataset::open(&crate::ui::shipped(
        crate::strive::DEFAULT_DATA,
    ))?;
    let scenes = ds.load_split("test")?;
    let spec = motionkit_strive::planner::PlannerSpec::parse("rule")?;
    let attack_cfg = motionkit_strive::attack::AttackConfig::default();
    let job = motionkit_strive::attack::Job {
        model: &model,
        cfg: &cfg,
        attack_cfg: &attack_cfg,
        ds: &ds,
        spec: &spec,
        device: &ctx.device,
    };
    let picked = feasible_demo_scenes(&job, &scenes, ctx.seed)?;
    if picked.is_empty() {
        println!(
            "strive: none of the first {DEMO_POOL} scenes passed the feasibility test (try another --seed)"
        );
        return Ok(());
    }
    let out = motionkit_strive::attack::attack_batch(job, &picked, ctx.seed, &mut ctx.progress())?;
    let dir = a.out.join("strive");
    std::fs::create_dir_all(&dir)?;
    for sc in
        out.scenarios.iter().filter(|s| s.status != motionkit_strive::scenario::Status::Filtered)
    {
        let map = ds.map(&sc.map)?;
        let p = dir.join(format!("{}.png", sc.id));
        motionkit_strive::render::scenario_picture(&map.raster, sc).save_png(&p)?;
        motionkit_core::checkpoint::write_atomic(
            &dir.join(format!("{}.json", sc.id)),
            &serde_json::to_vec_pretty(sc)?,
        )?;
        let what = match (sc.attack_t, sc.solution_found) {
            (Some(t), Some(f)) => format!(
                "the planner collides at {:.1} s; solution {}",
                (t + 1) as f64 * sc.dt,
                if f { "found" } else { "not found" }
            ),
            _ => format!("{}", sc.status),
        };
        println!(
            "strive: scene {} ({} vehicles) vs rule planner: {what} -> {}",
            sc.id,
            sc.n,
            p.display()
        );
    }
    println!(
        "strive: {} scenes optimized together in {:.1} s",
        picked.len(),
        s.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Scenes of the seeded order the demo looks at for ones that pass the feasibility test.
const DEMO_POOL: usize = 24;

/// The first 4 scenes of the seeded order that pass the attack's own feasibility test (it
/// depends on the scene and the seed only), so the demo attacks one full batch; fewer if the
/// pool has fewer.
fn feasible_demo_scenes<'a>(
    job: &motionkit_strive::attack::Job,
    scenes: &'a [motionkit_data::traffic::TrafficScene],
    seed: u64,
) -> anyhow::Result<Vec<&'a motionkit_data::traffic::TrafficScene>> {
    let pool = motionkit_strive::generate::pick_scenes(scenes, DEMO_POOL, seed);
    let (_, passed) = motionkit_strive::attack::test_feasibility(job, &pool, seed)?;
    Ok(pool.into_iter().zip(passed).filter(|(_, ok)| *ok).map(|(s, _)| s).take(4).collect())
}

/// TRACE on a fresh ORCA scene: unguided and guided samples and a closed-loop rollout. Returns
/// the first pedestrian's first 3 s of the closed loop, from its start (PACER's demo path).
fn trace_demo(a: &DemoArgs, ctx: &Ctx) -> anyhow::Result<Vec<[f64; 2]>> {
    let (model, cfg) = motionkit_trace::load_model(&a.ckpt, &ctx.device).map_err(|e| {
        anyhow::anyhow!(
            "{e} (the shipped model lives in models/trace-small; pass --ckpt to use another)"
        )
    })?;
    let mut oc = OrcaConfig::maps();
    oc.min_agents = 6;
    oc.max_agents = 8;
    let scene = generate_scene(&oc, ctx.seed, 0);
    std::fs::create_dir_all(&a.out)?;
    scene.save(&a.out)?;
    let t = cfg.features.history - 1;
    let agents = plannable(&scene, t);
    let goals = goals_ahead(&scene, &agents, t, 40);
    let steps = a.steps.clamp(1, cfg.diffusion.steps);
    let request = PlanRequest { scene: &scene, frame: t, agents: &agents, goals: goals.clone() };
    println!(
        "scene {}: {} pedestrians, {} obstacles (saved as {}/{}.json)",
        scene.name,
        agents.len(),
        scene.obstacles.len(),
        a.out.display(),
        scene.name
    );
    let runs = [("unguided", "none"), ("guided", "waypoint,obstacle,agent")];
    for (name, spec) in runs {
        let s = Instant::now();
        let opts = SampleOpts::new(20, steps, parse_spec(spec)?, ctx.seed);
        let plans = sample_scene(&model, &cfg, &request, &opts, &ctx.device);
        let title = format!("TRACE {name}: {spec} ({} steps)", steps);
        let p = a.out.join(format!("{name}.png"));
        render_plans(&scene, t, &plans, goals.as_deref(), &title, 640).save_png(&p)?;
        println!(
            "{name:>9}: 20 samples per pedestrian in {:.1} s -> {}",
            s.elapsed().as_secs_f64(),
            p.display()
        );
    }
    let s = Instant::now();
    let opts = SampleOpts::new(8, steps.min(10), parse_spec("waypoint,obstacle,agent")?, ctx.seed);
    let duration = 50;
    let (sc, hist) = closed_loop(
        &model,
        &cfg,
        &request,
        ClosedLoop { duration, replan: 10 },
        &opts,
        &ctx.device,
    );
    let frames = rollout_frames(&sc, &agents, t, t + duration, 480);
    let p = a.out.join("rollout.gif");
    motionkit_viz::save_gif(&p, &frames, 10)?;
    println!(
        "closed loop: {} re-plans over {:.0} s in {:.1} s -> {}",
        hist.len(),
        duration as f64 * sc.dt,
        s.elapsed().as_secs_f64(),
        p.display()
    );
    let track = &sc.agents[agents[0]];
    let points: Vec<[f64; 2]> = (t..=t + 30).filter_map(|f| track.at(f)).collect();
    let o = points[0];
    Ok(points.iter().map(|p| [p[0] - o[0], p[1] - o[1]]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_strive::attack::{AttackConfig, Job};

    #[test]
    fn the_demo_attacks_the_first_feasible_scenes_of_the_seeded_order() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let device = motionkit_core::backend::cpu();
        let adev = device.clone().autodiff();
        let (model, cfg) =
            motionkit_strive::load_model(&root.join("models/strive-small"), &adev).unwrap();
        let ds = motionkit_data::traffic::TrafficDataset::open(&root.join("data/strive-sample"))
            .unwrap();
        let scenes = ds.load_split("test").unwrap();
        let spec = motionkit_strive::planner::PlannerSpec::parse("rule").unwrap();
        let attack_cfg = AttackConfig::default();
        let job = Job {
            model: &model,
            cfg: &cfg,
            attack_cfg: &attack_cfg,
            ds: &ds,
            spec: &spec,
            device: &device,
        };
        let picked: Vec<&str> =
            feasible_demo_scenes(&job, &scenes, 0).unwrap().iter().map(|s| s.id.as_str()).collect();
        // each scene alone, in the seeded order: the first four that pass
        let alone = |s: &motionkit_data::traffic::TrafficScene| {
            motionkit_strive::attack::test_feasibility(&job, &[s], 0).unwrap().1[0]
        };
        let pool = motionkit_strive::generate::pick_scenes(&scenes, DEMO_POOL, 0);
        let expected: Vec<&str> =
            pool.into_iter().filter(|s| alone(s)).take(4).map(|s| s.id.as_str()).collect();
        assert_eq!(picked.len(), 4, "a full batch from the pool: {picked:?}");
        assert_eq!(picked, expected);
    }
}
