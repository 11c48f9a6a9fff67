//! How long the humanoid stays up from reference starts when every action is 0 (PD targets at
//! the rest pose) or the clip's own next pose: a check of the physics and the gains.
//! `cargo run --release -p motionkit-pacer --example hold_pose`

use std::sync::Arc;

use motionkit_pacer::env::{EnvConfig, Outcome, VecEnv, World, WorldSources};

fn main() -> motionkit_pacer::Result<()> {
    let mj = motionkit_pacer::sim::locate_or_setup()?;
    let sources = WorldSources {
        body: motionkit_body::model::default_dir(),
        motion: vec![motionkit_base::assets::resolve(std::path::Path::new("data/humor-deepmimic"))],
        clip_filter: vec!["walk".into(), "run".into(), "turn".into()],
        betas: vec![],
    };
    let world = Arc::new(World::build(&mj, &sources, EnvConfig::default())?);
    let n = 16;
    let mut env = VecEnv::new(world.clone(), n, 0)?;
    let mut first_end = vec![None; n];
    for step in 0..300 {
        let results = env.step(&vec![0.0; n * 69]);
        for (i, r) in results.iter().enumerate() {
            if r.outcome != Outcome::Running && first_end[i].is_none() {
                first_end[i] = Some((step, r.outcome));
            }
        }
    }
    println!("zero actions: first ends {first_end:?}");
    // The rest pose (A-pose) standing still with every target at rest: a statue on its feet.
    {
        use motionkit_pacer::sim::Data;
        let mut d = Data::new(&world.model)?;
        d.kinematics();
        let low = motionkit_pacer::motion::lowest_point(&world.humanoid, &d);
        d.qpos_mut()[2] -= low - 0.002;
        let mut heights = Vec::new();
        for k in 0..300 {
            d.step(4);
            d.kinematics();
            if k % 30 == 0 {
                heights.push(format!("{:.3}", d.xpos()[3 + 2]));
            }
        }
        println!("rest pose standing, pelvis height every second: {}", heights.join(" "));
    }
    // Exploration noise alone (sigma 0.055 on every action) from the statue: the power it costs.
    {
        let mut one = VecEnv::new(world.clone(), 1, 5)?;
        one.envs[0].reset_to(&world, 0, 0, [0.0, 0.0], None);
        let mut rng = motionkit_base::Rng::new(1);
        let mut rewards = Vec::new();
        for _ in 0..30 {
            let a: Vec<f32> = (0..69).map(|_| 0.055 * rng.normal() as f32).collect();
            let r = one.envs[0].step(&world, &a, 5, false);
            rewards.push(r.task_reward);
        }
        println!(
            "task rewards under exploration noise: {:?}",
            rewards.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>()
        );
    }
    // One environment in detail: root height, power, contacts.
    let mut one = VecEnv::new(world.clone(), 1, 3)?;
    for step in 0..40 {
        let r = one.envs[0].step(&world, &[0.0; 69], 3, false);
        let s = one.envs[0].state();
        println!(
            "step {step}: root z {:.3} task {:.3} outcome {:?} heads z {:.3}",
            s.pos[0][2], r.task_reward, r.outcome, s.pos[13][2]
        );
        if r.outcome != Outcome::Running {
            break;
        }
    }
    Ok(())
}
