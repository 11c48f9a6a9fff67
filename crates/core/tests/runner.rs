//! The shared training runner: it learns, resumes exactly (with and without EMA), refuses to
//! overwrite or resume nothing, skips non-finite batches with a fresh draw, stops a diverging
//! run, writes named records to loss.csv, and follows its learning-rate schedule (also across a
//! resume, and from the resume step when a new one is given).

use std::path::Path;

use motionkit_base::fs::ScratchPath;
use motionkit_core::backend::{Tensor, cpu, scalar, tensor, with_seed};
use motionkit_core::checkpoint::{ModelConfig, read_weights};
use motionkit_core::nn::{Mlp, MlpConfig};
use motionkit_core::progress::Silent;
use motionkit_core::rng::Rng;
use motionkit_core::train::runner::{EmaOptions, LrSchedule, Metric, Run, RunOptions, TrainTask};
use motionkit_core::{Device, Error, Result};

fn tmp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("mk-runner-{name}"))
}

/// Regression of `y = 2 x0 - x1 + 0.5` from batches of 16 points drawn from the batch stream;
/// `nan_every` makes every such attempt's loss NaN.
struct Regression {
    device: Device,
    nan_every: Option<usize>,
    attempts: std::cell::Cell<usize>,
}

impl Regression {
    fn new(nan_every: Option<usize>) -> Regression {
        Regression { device: cpu().autodiff(), nan_every, attempts: std::cell::Cell::new(0) }
    }
    fn loss(&self, model: &Mlp, rng: &mut Rng) -> Tensor<1> {
        let xs: Vec<f32> = (0..32).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let ys: Vec<f32> = xs.chunks(2).map(|p| 2.0 * p[0] - p[1] + 0.5).collect();
        let pred = model.forward(tensor(xs, [16, 2], &self.device));
        (pred - tensor(ys, [16, 1], &self.device)).powi_scalar(2).mean()
    }
}

impl TrainTask for Regression {
    type Model = Mlp;
    fn batch_loss(&self, model: &Mlp, _step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let attempt = self.attempts.get();
        self.attempts.set(attempt + 1);
        let loss = self.loss(model, rng);
        Ok(match self.nan_every {
            Some(k) if attempt % k == k - 1 => loss * f64::NAN,
            _ => loss,
        })
    }
    fn validate(&self, model: &Mlp, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let loss = scalar(self.loss(model, rng));
        Ok(vec![Metric::new("val_loss", loss), Metric::new("val_rmse", loss.sqrt())])
    }
}

fn config() -> MlpConfig {
    MlpConfig::new(vec![2, 16, 1])
}

fn options(steps: usize, ema: bool) -> RunOptions {
    RunOptions {
        steps,
        batch: 16,
        lr: 1e-2,
        lr_schedule: Default::default(),
        clip_norm: Some(10.0),
        seed: 5,
        val_every: 4,
        ckpt_every: 4,
        ema: ema.then_some(EmaOptions { decay: 0.9, start: 2, every: 1 }),
        max_seconds: 0.0,
    }
}

fn train(
    out: &Path,
    opts: RunOptions,
    resume: bool,
    task: &Regression,
) -> Result<motionkit_core::train::runner::TrainReport<RunOptions>> {
    let run = Run::open(out, resume, opts, vec!["synthetic".into()])?;
    let cfg: MlpConfig = run.saved_config()?.unwrap_or_else(config);
    let model = with_seed(&task.device, run.options().seed, || cfg.init(&task.device));
    run.train(task, &cfg, model, &mut Silent)
}

fn same_weights(a: &Path, b: &Path) {
    let wa = read_weights(&a.join("model.safetensors")).unwrap().tensors;
    let wb = read_weights(&b.join("model.safetensors")).unwrap().tensors;
    assert_eq!(wa.len(), wb.len());
    for (k, (_, va)) in &wa {
        assert_eq!(va, &wb[k].1, "{k} differs after resume");
    }
}

#[test]
fn learns_and_writes_named_records() {
    let out = tmp("learn");
    let report = train(&out, options(60, false), false, &Regression::new(None)).unwrap();
    assert_eq!(report.state.step, 60);
    let first = report.state.history.first().unwrap().get("val_loss").unwrap();
    let last = report.state.history.last().unwrap().get("val_loss").unwrap();
    assert!(last < 0.5 * first, "validation loss {first} -> {last}");
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert!(csv.starts_with("step,train_loss,val_loss,val_rmse\n"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 15);
    assert!(
        out.join("train").join("optim.bin").is_file()
            && !out.join("train").join("model.safetensors").exists()
    );
    config().validate().unwrap();
}

/// Validation losses in a scripted order (the model is ignored), to see which step is kept.
struct Scripted {
    inner: Regression,
    losses: Vec<f64>,
    calls: std::cell::Cell<usize>,
}

impl TrainTask for Scripted {
    type Model = Mlp;
    fn batch_loss(&self, model: &Mlp, step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        self.inner.batch_loss(model, step, rng)
    }
    fn validate(&self, _model: &Mlp, _step: usize, _rng: &mut Rng) -> Result<Vec<Metric>> {
        let k = self.calls.get();
        self.calls.set(k + 1);
        Ok(vec![Metric::new("val_loss", self.losses[k])])
    }
}

#[test]
fn the_best_validation_keeps_its_own_checkpoint() {
    let out = tmp("best");
    // validations at steps 4, 8, 12, 16, 20: the best is step 12 (NaN never counts)
    let task = Scripted {
        inner: Regression::new(None),
        losses: vec![3.0, 2.0, 1.0, f64::NAN, 1.0],
        calls: std::cell::Cell::new(0),
    };
    let run = Run::open(&out, false, options(20, false), vec!["synthetic".into()]).unwrap();
    let model = with_seed(&task.inner.device, 5, || config().init(&task.inner.device));
    run.train(&task, &config(), model, &mut Silent).unwrap();
    let best = out.join(motionkit_core::train::runner::BEST_DIR);
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(best.join("best.json")).unwrap()).unwrap();
    assert_eq!(record["step"], 12);
    let cfg: MlpConfig = motionkit_core::checkpoint::load_config(&best).unwrap();
    assert_eq!(cfg.widths, config().widths);
    // the weights of step 12, not the newest: train a run to 12 steps and compare
    let twelve = tmp("best-12");
    train(&twelve, options(12, false), false, &Regression::new(None)).unwrap();
    same_weights(&best, &twelve);
    let newest = read_weights(&out.join("model.safetensors")).unwrap().tensors;
    let kept = read_weights(&best.join("model.safetensors")).unwrap().tensors;
    assert!(newest.iter().any(|(k, (_, v))| &kept[k].1 != v), "best/ is not the newest");
}

#[test]
fn resumes_exactly_with_and_without_ema() {
    for ema in [false, true] {
        let straight = tmp(&format!("straight-{ema}"));
        let full = train(&straight, options(12, ema), false, &Regression::new(None)).unwrap();
        let resumed = tmp(&format!("resumed-{ema}"));
        train(&resumed, options(8, ema), false, &Regression::new(None)).unwrap();
        let e = train(&resumed, options(12, ema), false, &Regression::new(None))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("already holds a training checkpoint") && e.contains("--resume"), "{e}");
        let rest = train(&resumed, options(12, ema), true, &Regression::new(None)).unwrap();
        assert_eq!(rest.state.step, 12);
        same_weights(&straight, &resumed);
        assert_eq!(full.state.history, rest.state.history);
        assert_eq!(ema, resumed.join("train").join("model.safetensors").is_file());
    }
    let e = train(&tmp("nothing"), options(4, false), true, &Regression::new(None))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no checkpoint to resume"), "{e}");
}

#[test]
fn skipped_batches_draw_afresh_and_resume_exactly() {
    // every third attempt is non-finite: skipped, not counted as a step, and the next attempt
    // draws a new batch (the key counts attempts), so a resumed run still matches
    let straight = tmp("skip-straight");
    let full = train(&straight, options(8, false), false, &Regression::new(Some(3))).unwrap();
    assert_eq!((full.state.step, full.state.skipped), (8, 3));
    let resumed = tmp("skip-resumed");
    train(&resumed, options(4, false), false, &Regression::new(Some(3))).unwrap();
    // the task's own attempt counter restarts with the process, as a real NaN would not; start
    // it where the first invocation left off
    let task = Regression::new(Some(3));
    task.attempts.set(4 + 1);
    train(&resumed, options(8, false), true, &task).unwrap();
    same_weights(&straight, &resumed);
}

#[test]
fn a_run_of_non_finite_batches_is_reported_as_divergence() {
    let e =
        train(&tmp("diverge"), options(10, false), false, &Regression::new(Some(1))).err().unwrap();
    assert!(matches!(e, Error::Diverged(_)), "{e}");
    assert!(e.to_string().contains("101 batches had non-finite losses"), "{e}");
}

fn cosine(start: usize, warmup: usize, until: usize, floor: f64) -> LrSchedule {
    LrSchedule::Cosine { start, warmup, until, floor }
}

#[test]
fn the_cosine_schedule_warms_up_decays_and_holds_its_floor() {
    let s = cosine(0, 4, 14, 0.1);
    let f: Vec<f64> = (0..16).map(|k| s.factor(k)).collect();
    for (k, v) in f.iter().take(4).enumerate() {
        assert!((v - (k + 1) as f64 / 4.0).abs() < 1e-12, "warm-up step {k}: {v}");
    }
    assert!((f[4] - 1.0).abs() < 1e-12);
    // half-way through the decay (step 4 + 5): the mean of 1 and the floor
    assert!((f[9] - 0.55).abs() < 1e-12, "{}", f[9]);
    assert!(f[4..14].windows(2).all(|w| w[1] < w[0]), "{f:?}");
    assert_eq!((f[14], f[15]), (0.1, 0.1));
    // a schedule started at step 10 leaves the steps before it at the base rate
    let late = cosine(10, 0, 20, 0.0);
    assert_eq!((late.factor(3), late.factor(10)), (1.0, 1.0));
    assert!((late.factor(15) - 0.5).abs() < 1e-12);
    assert_eq!(LrSchedule::Constant.factor(1_000_000), 1.0);
}

#[test]
fn impossible_schedules_are_refused_with_what_was_expected() {
    let e = cosine(0, 10, 10, 0.1).check().unwrap_err().to_string();
    assert!(e.contains("must end after step 10"), "{e}");
    let e = cosine(0, 0, 10, 1.5).check().unwrap_err().to_string();
    assert!(e.contains("[0, 1]") && e.contains("1.5"), "{e}");
    let mut opts = options(4, false);
    opts.lr_schedule = cosine(0, 4, 3, 0.0);
    let e = train(&tmp("bad-schedule"), opts, false, &Regression::new(None)).err().unwrap();
    assert!(e.to_string().contains("learning-rate schedule"), "{e}");
}

#[test]
fn a_resumed_run_keeps_its_schedule_unless_given_another_cosine() {
    let stored = cosine(0, 2, 100, 0.05);
    // the same flags again, or none: the stored schedule
    assert_eq!(LrSchedule::on_resume(stored, stored, 40).unwrap(), stored);
    assert_eq!(LrSchedule::on_resume(stored, LrSchedule::Constant, 40).unwrap(), stored);
    let restarted = cosine(7, 2, 100, 0.05);
    assert_eq!(LrSchedule::on_resume(restarted, stored, 40).unwrap(), restarted);
    // a constant run continued with a decay: it starts where the run stands
    let asked = cosine(0, 0, 200, 0.05);
    assert_eq!(
        LrSchedule::on_resume(LrSchedule::Constant, asked, 120).unwrap(),
        cosine(120, 0, 200, 0.05)
    );
    assert!(LrSchedule::on_resume(LrSchedule::Constant, asked, 200).is_err());
}

#[test]
fn options_written_before_the_schedule_read_as_constant() {
    let mut json = serde_json::to_value(options(4, false)).unwrap();
    json.as_object_mut().unwrap().remove("lr_schedule");
    let opts: RunOptions = serde_json::from_value(json).unwrap();
    assert_eq!(opts.lr_schedule, LrSchedule::Constant);
}

#[test]
fn the_runner_trains_at_the_scheduled_rate() {
    // a rate of 0 after the first step: ten steps leave the weights of one
    let mut opts = options(10, false);
    opts.lr_schedule = cosine(0, 0, 1, 0.0);
    let frozen = tmp("frozen");
    train(&frozen, opts, false, &Regression::new(None)).unwrap();
    let one = tmp("one-step");
    train(&one, options(1, false), false, &Regression::new(None)).unwrap();
    same_weights(&frozen, &one);
    let constant = tmp("ten-constant");
    train(&constant, options(10, false), false, &Regression::new(None)).unwrap();
    let a = read_weights(&constant.join("model.safetensors")).unwrap().tensors;
    let b = read_weights(&one.join("model.safetensors")).unwrap().tensors;
    assert!(a.iter().any(|(k, (_, v))| v != &b[k].1), "a constant rate keeps learning");

    // a cosine run resumed inside its decay equals the uninterrupted one
    let schedule = cosine(0, 3, 12, 0.1);
    let with = |steps| RunOptions { lr_schedule: schedule, ..options(steps, false) };
    let straight = tmp("cosine-straight");
    let full = train(&straight, with(12), false, &Regression::new(None)).unwrap();
    let resumed = tmp("cosine-resumed");
    train(&resumed, with(8), false, &Regression::new(None)).unwrap();
    let rest = train(&resumed, with(12), true, &Regression::new(None)).unwrap();
    same_weights(&straight, &resumed);
    assert_eq!(full.state.history, rest.state.history);
    assert_eq!(rest.state.options.lr_schedule, schedule);
}
