//! Training runs: a resumed run ends with exactly the weights and state of an uninterrupted
//! one, the same seed gives the same rollout bits, and a run directory is never overwritten
//! without --resume.

use std::path::Path;
use std::sync::Arc;

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::cpu;
use motionkit_pacer::env::{EnvConfig, VecEnv, World, WorldSources};
use motionkit_pacer::policy::PolicyConfig;
use motionkit_pacer::sim;
use motionkit_pacer::train::{TrainOptions, Trainer};

fn world() -> Arc<World> {
    let mj = sim::locate_or_setup().expect("MuJoCo library");
    let sources = WorldSources {
        body: motionkit_body::model::default_dir(),
        motion: vec![motionkit_base::assets::resolve(Path::new("data/humor-deepmimic"))],
        clip_filter: vec!["0walk_forward".into()],
        betas: vec![0.5, -0.3],
    };
    Arc::new(World::build(&mj, &sources, EnvConfig::small()).unwrap())
}

fn options() -> TrainOptions {
    TrainOptions {
        horizon: 6,
        minibatch: 6,
        amp_minibatch: 3,
        mini_epochs: 2,
        replay_size: 8,
        checkpoint_every: 2,
        seed: 11,
        ..TrainOptions::small(2)
    }
}

fn run(world: &Arc<World>, out: &Path, resume: bool, until: usize) -> Vec<f64> {
    let cfg = PolicyConfig::tiny(world.obs_dim(), world.amp_dim());
    let env = VecEnv::new(world.clone(), 2, 11).unwrap();
    let mut t = Trainer::open(out, resume, cfg, options(), env, &cpu()).unwrap();
    let mut rewards = Vec::new();
    while t.state.iteration < until {
        let r = t.iterate().unwrap();
        rewards.push(r.mean_task_reward);
        rewards.push(r.mean_style_reward);
    }
    rewards
}

#[test]
fn a_resumed_run_repeats_the_uninterrupted_one_exactly() {
    let w = world();
    let (a, b) = (ScratchPath::new("pacer-a"), ScratchPath::new("pacer-b"));
    let whole = run(&w, a.path(), false, 4);
    let mut parts = run(&w, b.path(), false, 2);
    let e = std::panic::catch_unwind(|| {
        let cfg = PolicyConfig::tiny(w.obs_dim(), w.amp_dim());
        Trainer::open(
            b.path(),
            false,
            cfg,
            options(),
            VecEnv::new(w.clone(), 2, 11).unwrap(),
            &cpu(),
        )
        .map(|_| ())
    })
    .unwrap()
    .unwrap_err()
    .to_string();
    assert!(e.contains("--resume"), "{e}");
    parts.extend(run(&w, b.path(), true, 4));
    assert_eq!(whole, parts, "rewards of the resumed run differ");
    let (wa, wb) = (
        motionkit_core::checkpoint::read_weights(&a.path().join("model.safetensors")).unwrap(),
        motionkit_core::checkpoint::read_weights(&b.path().join("model.safetensors")).unwrap(),
    );
    let mut names: Vec<_> = wa.tensors.keys().collect();
    names.sort();
    for name in names {
        assert!(wa.tensors[name] == wb.tensors[name], "weights of the resumed run differ: {name}");
    }
    let csv = std::fs::read_to_string(b.path().join("loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    // Every column but the two timings (the last two) is the same.
    let untimed = |text: &str| -> Vec<String> {
        text.lines().map(|l| l.rsplitn(3, ',').nth(2).unwrap_or(l).to_string()).collect()
    };
    let whole_csv = std::fs::read_to_string(a.path().join("loss.csv")).unwrap();
    assert_eq!(untimed(&csv), untimed(&whole_csv));
}
