//! Training runs: a resumed run ends with exactly the weights and state of an uninterrupted
//! one, the same seed gives the same rollout bits, and a run directory is never overwritten
//! without --resume.

mod common;

use std::path::Path;
use std::sync::Arc;

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::cpu;
use motionkit_pacer::env::{EnvConfig, VecEnv, World};
use motionkit_pacer::policy::PolicyConfig;
use motionkit_pacer::train::{TrainOptions, Trainer};

fn world() -> Arc<World> {
    common::walking_world(&[0.5, -0.3], EnvConfig::small())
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

#[test]
fn a_checkpoint_walks_paths_and_its_sharded_evaluation_merges_into_the_whole_one() {
    use motionkit_pacer::eval::{self, EvalOptions};
    use motionkit_pacer::follow::{Controller, walk};
    use motionkit_pacer::trajectory::Path2;
    let w = world();
    let ck = ScratchPath::new("pacer-ck");
    run(&w, ck.path(), false, 2);
    let device = cpu();
    let controller = Controller::load(ck.path(), &w, &device).unwrap();
    // A walk along a straight path ends with its summary's frames and a finite error.
    let path = Path2 { dt: 0.5, points: (0..8).map(|i| [0.5 * i as f64, 0.0]).collect() };
    let walked = walk(&w, &controller, &path, (0, 3), 20, 5).unwrap();
    assert_eq!(walked.states.len(), walked.summary.frames + 1);
    assert!(walked.summary.following_error_m.is_finite() && walked.summary.disc_reward.is_finite());
    // The same walk again gives the same bits.
    let again = walk(&w, &controller, &path, (0, 3), 20, 5).unwrap();
    assert_eq!(again.states.last().unwrap().qpos, walked.states.last().unwrap().qpos);
    // Shards merge into the whole run.
    let options = EvalOptions { episodes: 5, speed_min: 0.0, speed_max: 2.0, seed: 3 };
    let whole = eval::report(
        "x",
        &options,
        None,
        eval::run(&w, &controller, &options, "0/1".parse().unwrap()).unwrap(),
    );
    let dirs: Vec<ScratchPath> =
        (0..2).map(|i| ScratchPath::new(&format!("pacer-ev{i}"))).collect();
    for (i, d) in dirs.iter().enumerate() {
        let shard = format!("{i}/2");
        let t = eval::run(&w, &controller, &options, shard.parse().unwrap()).unwrap();
        eval::write(d.path(), &eval::report("x", &options, Some(shard), t)).unwrap();
    }
    let merged_dir = ScratchPath::new("pacer-evm");
    let paths: Vec<_> = dirs.iter().rev().map(|d| d.path().to_path_buf()).collect();
    let merged = eval::merge_shards(&paths, merged_dir.path()).unwrap();
    assert_eq!(merged.tallies, whole.tallies);
    assert_eq!(
        (merged.fail_rate, merged.following_error_m, merged.disc_reward),
        (whole.fail_rate, whole.following_error_m, whole.disc_reward)
    );
    assert!(
        eval::merge_shards(&paths[..1], &merged_dir.path().join("again")).is_err(),
        "a missing shard is refused"
    );
    // A checkpoint of another humanoid's observation size is refused, naming the file.
    let other = common::walking_world(&[], EnvConfig { amp_steps: 2, ..EnvConfig::small() });
    let e = Controller::load(ck.path(), &other, &device).err().expect("refused").to_string();
    assert!(e.contains("config.toml") && e.contains("amp_dim"), "{e}");
    let e = Controller::load(&ck.path().join("missing"), &w, &device)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("missing"), "{e}");
}
