//! The shared training runner: it learns, resumes exactly (with and without EMA), refuses to
//! overwrite or resume nothing, skips non-finite batches with a fresh draw, stops a diverging
//! run, and writes named records to loss.csv.

use std::path::{Path, PathBuf};

use motionkit_core::backend::{Tensor, cpu, scalar, tensor, with_seed};
use motionkit_core::checkpoint::{ModelConfig, read_weights};
use motionkit_core::nn::{Mlp, MlpConfig};
use motionkit_core::progress::Silent;
use motionkit_core::rng::Rng;
use motionkit_core::train::runner::{EmaOptions, Metric, Run, RunOptions, TrainTask};
use motionkit_core::{Device, Error, Result};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mk-runner-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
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
