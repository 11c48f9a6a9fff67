//! CTG end to end on the committed SUMO sample: a tiny model trains (and resumes), guided
//! sampling raises the rules' robustness over unguided sampling, results are reproducible,
//! the evaluation produces every row, and bad rules get one-line errors.

use std::path::PathBuf;
use std::sync::OnceLock;

use motionkit_core::backend::cpu;
use motionkit_core::progress::Silent;
use motionkit_ctg::CtgConfig;
use motionkit_ctg::config::Preset;
use motionkit_ctg::eval::{EvalOptions, EvalScene, Method, evaluate};
use motionkit_ctg::model::CtgModel;
use motionkit_ctg::rules::{Rule, parse_rules};
use motionkit_ctg::sample::{SampleOptions, ScenePlans, sample_scene};
use motionkit_ctg::train::{CtgTrainOptions, train};
use motionkit_data::traffic::{TrafficDataset, TrafficScene};

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample")
}

/// A tiny model trained once for the whole file.
fn model() -> &'static (CtgModel, CtgConfig) {
    static M: OnceLock<(CtgModel, CtgConfig)> = OnceLock::new();
    M.get_or_init(|| {
        let out = motionkit_base::fs::ScratchPath::new("motionkit-ctg-test");
        let mut opts = CtgTrainOptions::for_preset(Preset::Tiny);
        opts.run.steps = 20;
        let cfg = CtgConfig::tiny();
        let dev = cpu();
        let r =
            train(&[data()], cfg.clone(), opts.clone(), &out, false, &dev, &mut Silent).unwrap();
        assert_eq!(r.state.step, 20);
        // a finished run resumes to more steps; a second fresh run into the same place is refused
        opts.run.steps = 30;
        let r = train(&[data()], cfg.clone(), opts.clone(), &out, true, &dev, &mut Silent).unwrap();
        assert_eq!(r.state.step, 30);
        assert!(train(&[data()], cfg, opts, &out, false, &dev, &mut Silent).is_err());
        let loaded = motionkit_ctg::load_model(&out, &dev).unwrap();
        let trained = loaded.1.features.normalization.clone();
        assert_ne!(
            trained,
            motionkit_ctg::config::Normalization::default(),
            "normalization measured"
        );
        loaded
    })
}

fn test_scene() -> (TrafficScene, TrafficDataset) {
    let ds = TrafficDataset::open(&data()).unwrap();
    let s = ds.load_split("test").unwrap().into_iter().find(|s| s.vehicles.len() >= 3).unwrap();
    (s, ds)
}

fn rules(text: &str) -> Vec<Rule> {
    parse_rules(text, "test", 12).unwrap()
}

fn mean_robustness(p: &ScenePlans, rule: usize) -> f64 {
    let v: Vec<f64> = p.robustness[rule].iter().flatten().copied().collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn guidance_raises_robustness_and_sampling_is_reproducible() {
    let (model, cfg) = model();
    let (scene, ds) = test_scene();
    let map = ds.map(&scene.map).unwrap();
    let rules = rules("always(speed <= 2)");
    let mut opts = SampleOptions::new(3, 7);
    opts.steps = Some(8);
    opts.weight = 10.0;
    let dev = cpu();
    let guided = sample_scene(model, cfg, &scene, &map.raster, &rules, &opts, &dev).unwrap();
    let again = sample_scene(model, cfg, &scene, &map.raster, &rules, &opts, &dev).unwrap();
    assert_eq!(guided.states, again.states, "same seed, same samples");
    let off = SampleOptions { guided: false, ..opts.clone() };
    let unguided = sample_scene(model, cfg, &scene, &map.raster, &rules, &off, &dev).unwrap();
    let (g, u) = (mean_robustness(&guided, 0), mean_robustness(&unguided, 0));
    assert!(g > u + 0.5, "guided robustness {g} vs unguided {u}");
    // shapes: [sample][vehicle][step]; filtering picks the lowest loss
    assert_eq!(guided.states.len(), 3);
    assert_eq!(guided.states[0].len(), scene.vehicles.len());
    assert_eq!(guided.states[0][0].len(), cfg.features.future);
    let best = guided.loss.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(guided.loss[guided.chosen], best);
}

#[test]
fn evaluation_has_every_family_and_method() {
    let (model, cfg) = model();
    let ds = TrafficDataset::open(&data()).unwrap();
    let test: Vec<TrafficScene> = ds.load_split("test").unwrap().into_iter().take(2).collect();
    let maps: Vec<_> = test.iter().map(|s| ds.map(&s.map).unwrap()).collect();
    let scenes: Vec<EvalScene> =
        test.iter().zip(&maps).map(|(s, m)| EvalScene { scene: s, map: &m.raster }).collect();
    let opts = EvalOptions {
        samples: 2,
        steps: Some(4),
        weight: 1.0,
        temperature: 0.2,
        latent_steps: 2,
        latent_lr: 0.05,
        prior_weight: 0.05,
        tradeoff_weights: vec![0.5, 2.0],
        seed: 0,
    };
    let (rows, tradeoff) = evaluate(model, cfg, &scenes, None, &opts, &cpu(), &mut Silent).unwrap();
    assert_eq!(rows.len(), 6 * 4);
    let logged: Vec<_> = rows.iter().filter(|r| r.method == Method::Logged).collect();
    // the logged futures are the realism reference: zero EMD to themselves
    assert!(logged.iter().all(|r| r.emd_speed == 0.0 && r.emd_lon_acc == 0.0));
    assert!(rows.iter().all(|r| (0.0..=1.0).contains(&r.violation) && r.vehicles > 0));
    // the SUMO vehicles keep their distances: the logged no-collision rule holds
    let nc = logged.iter().find(|r| r.rule == "no collision").unwrap();
    assert!(nc.violation < 0.2, "{nc:?}");
    assert_eq!(tradeoff.len(), 2 + 2);
}

#[test]
fn bad_rules_get_one_line_errors() {
    let err = |t: &str| parse_rules(t, "rules.txt", 12).unwrap_err().to_string();
    let e = err("always(speed <= )");
    assert!(e.contains("rules.txt:1") && e.contains("column"), "{e}");
    let e = err("always(warp <= 3)");
    assert!(e.contains("unknown signal `warp`"), "{e}");
    let e = err("eventually[5,2](speed >= 1)");
    assert!(e.contains("rules.txt:1"), "{e}");
    let e = err("always[0,20](speed <= 15)");
    assert!(e.contains("past the horizon"), "{e}");
    let e = err("[[rule]]\nformula = \"always(speed <= 3)\"\nvehicles = 3\n");
    assert!(e.contains("rule[0].vehicles"), "{e}");
    let e = err("[[rule]]\nformula = \"always(speed <= 3)\"\nspeed = 3\n");
    assert!(e.contains("not a rule file"), "{e}");
    assert!(!e.contains('\n'), "one line: {e}");
    // a TOML rule file with goals, vehicles and weights parses
    let r = parse_rules(
        "[[rule]]\nname = \"goal\"\nformula = \"eventually[8,11](dist(goal) < 2)\"\nvehicles = [\"a\"]\ngoal = [1.5, -2]\nweight = 2\n",
        "rules.toml",
        12,
    )
    .unwrap();
    assert_eq!(r[0].goal, motionkit_ctg::rules::Goal::Point([1.5, -2.0]));
    assert_eq!(r[0].weight, 2.0);
}
