//! The environment's physics and episode ends: the rest pose stands, a shove makes it fall
//! (and the fall ends the episode), a blown-up state is caught as a bad number, straying from
//! the path ends the episode, and the same seed gives the same bits on any thread count.

mod common;

use std::sync::Arc;

use motionkit_pacer::env::{Env, EnvConfig, Outcome, VecEnv, World};
use motionkit_pacer::humanoid::HINGE_COUNT;
use motionkit_pacer::sim::Data;
use motionkit_pacer::trajectory::Path2;

fn world() -> Arc<World> {
    common::walking_world(&[], EnvConfig::small())
}

#[test]
fn the_rest_pose_stands_and_a_shove_topples_it() {
    let w = world();
    let mut d = Data::new(&w.model).unwrap();
    let z0 = d.qpos()[2];
    d.step(240);
    assert!((d.qpos()[2] - z0).abs() < 0.01, "the statue sank or rose: {z0} -> {}", d.qpos()[2]);
    // Shoved sideways at 3 m/s it falls within 2 s.
    d.reset();
    d.qvel_mut()[0] = 3.0;
    d.step(240);
    assert!(d.qpos()[2] < 0.5, "a shoved statue still stands: pelvis at {}", d.qpos()[2]);
}

#[test]
fn falls_strays_and_bad_numbers_end_episodes() {
    let w = world();
    let zero = vec![0.0f32; HINGE_COUNT];
    // From a walking frame with every target at rest, the body falls within 3 s.
    let mut e = Env::new(&w, 0, 1).unwrap();
    e.reset_to(&w, 0, 5, [0.0, 0.0], None);
    e.set_path(Path2 { dt: 0.1, points: vec![[0.0, 0.0], [0.0, 0.0]] });
    let mut outcome = Outcome::Running;
    for _ in 0..90 {
        outcome = e.step(&w, &zero, 1, false).outcome;
        if outcome != Outcome::Running {
            break;
        }
    }
    assert_eq!(outcome, Outcome::Fell);
    // A path that runs away at 10 m/s is lost after about 0.4 s.
    e.reset_to(&w, 0, 5, [0.0, 0.0], None);
    e.set_path(Path2 { dt: 1.0, points: vec![[0.0, 0.0], [10.0, 0.0]] });
    let mut steps = 0;
    loop {
        steps += 1;
        let r = e.step(&w, &zero, 1, false);
        if r.outcome != Outcome::Running {
            assert_eq!(r.outcome, Outcome::Strayed, "after {steps} steps");
            break;
        }
    }
    assert!((10..=20).contains(&steps), "strayed after {steps} steps");
    // Absurd actions blow the simulation up: caught, never continued.
    e.reset_to(&w, 0, 5, [0.0, 0.0], None);
    let wild = vec![1e9f32; HINGE_COUNT];
    assert_eq!(e.step(&w, &wild, 1, false).outcome, Outcome::BadNumber);
}

#[test]
fn the_same_seed_gives_the_same_bits_on_one_thread_and_two() {
    let w = world();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut v = VecEnv::new(w.clone(), 4, 9).unwrap();
            let mut rewards = Vec::new();
            for k in 0..40 {
                let a: Vec<f32> =
                    (0..4 * HINGE_COUNT).map(|i| 0.05 * ((i + k) as f32).sin()).collect();
                rewards.extend(v.step(&a).into_iter().map(|r| r.task_reward));
            }
            (rewards, v.observe())
        })
    };
    assert_eq!(run(1), run(2));
}
