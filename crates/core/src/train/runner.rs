//! The training runner shared by every method: it owns everything about a training run that is
//! not the method's own loss.
//!
//! A method supplies a [`TrainTask`] (the loss of a batch drawn from a seeded stream, and its
//! validation metrics) and a freshly initialized model; [`Run`] does the rest:
//!
//! * the resume guard: an output directory that already holds a run is refused unless resuming,
//!   and resuming a directory without one is refused;
//! * options: a resumed run keeps the options it was started with, except the total number of
//!   steps (which may grow), this invocation's time budget, and a new cosine learning-rate
//!   schedule, which then starts at the step the run stands at ([`LrSchedule::on_resume`]);
//! * the optimizer (Adam with global-norm clipping) and its state file, the optional EMA copy;
//! * the learning-rate schedule ([`LrSchedule`]: constant, or warm-up then cosine decay), a
//!   function of the optimizer step alone, so a resumed run follows the same curve;
//! * seeding: attempt `k` (optimizer steps plus skipped batches so far) draws its batch from
//!   `Rng::derive(seed, BATCH_KEY + k)`, and validation from `Rng::derive(seed, VALIDATION_KEY)`,
//!   so a resumed run repeats the uninterrupted one exactly;
//! * non-finite batches are skipped (the model is left unchanged); a run that keeps producing
//!   them (more than `100 + step / 10`) stops with [`Error::Diverged`];
//! * the named per-step [`Record`]s, `loss.csv`, checkpoints every `ckpt_every` steps, at the end
//!   and when the time budget runs out;
//! * checkpoint selection by validation: whenever the validation loss (the first metric) is the
//!   lowest so far, the published weights go to `OUT/best/` (a checkpoint directory of its own,
//!   usable as `--ckpt OUT/best`), with `best.json` naming the step.
//!
//! Layout of the output directory `OUT/`: `config.toml` + `model.safetensors` (the newest weights:
//! the EMA copy when EMA is on), `loss.csv`, `best/` (`config.toml`, `model.safetensors`,
//! `best.json`), and `train/` (`state.json` with step, history and options; `optim.bin` the Adam
//! state; `model.safetensors` the raw weights when EMA is on).

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::{AdamConfig, Ema, StepOutcome, Stepper};
use crate::backend::Tensor;
use crate::checkpoint;
use crate::progress::Progress;
use crate::rng::Rng;
use crate::{Error, Result};

/// Key offset of the training batch streams.
pub const BATCH_KEY: u64 = 1_000_003;
/// Key of the validation stream.
pub const VALIDATION_KEY: u64 = 999;

/// Exponential moving average of the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmaOptions {
    pub decay: f64,
    /// Optimizer steps during which the average copies the weights instead of decaying.
    pub start: usize,
    /// Update the average every this many optimizer steps.
    pub every: usize,
}

/// What every training run is controlled by.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunOptions {
    /// Optimizer steps in total (a resumed run continues up to this count).
    pub steps: usize,
    /// Items (samples, scenes, windows) per batch.
    pub batch: usize,
    pub lr: f64,
    /// How the learning rate changes over the run (constant if absent, as in runs started
    /// before the field existed).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Clip gradients to this global L2 norm.
    pub clip_norm: Option<f64>,
    pub seed: u64,
    /// Validate (and record) every this many steps.
    pub val_every: usize,
    /// Write a checkpoint every this many steps.
    pub ckpt_every: usize,
    pub ema: Option<EmaOptions>,
    /// Stop after this many seconds of this invocation (a checkpoint is written first); 0 = no
    /// limit.
    pub max_seconds: f64,
}

/// How the learning rate of a run changes with the optimizer step: `lr * factor(step)`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// `lr` at every step.
    #[default]
    Constant,
    /// `lr` before step `start`; from there a linear warm-up to `lr` over `warmup` steps, then
    /// a half cosine from `lr` down to `lr * floor` at step `until`, and `lr * floor` after it
    /// (so a run resumed past `until` continues at the floor). `start` is 0 for a run started
    /// with the schedule, and the step a run stood at when it was resumed with it.
    Cosine {
        #[serde(default)]
        start: usize,
        warmup: usize,
        until: usize,
        floor: f64,
    },
}

impl LrSchedule {
    /// The factor on the base learning rate at optimizer step `step` (0-based: the step about
    /// to be taken).
    pub fn factor(&self, step: usize) -> f64 {
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine { start, warmup, until, floor } => {
                if step < start {
                    return 1.0;
                }
                if step - start < warmup {
                    return (step - start + 1) as f64 / warmup as f64;
                }
                if step >= until {
                    return floor;
                }
                let decay_start = start + warmup;
                let progress = (step - decay_start) as f64 / (until - decay_start) as f64;
                floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }

    /// Refuse a schedule that cannot be followed: a decay that ends inside its warm-up, or a
    /// floor outside [0, 1].
    pub fn check(&self) -> Result<()> {
        let LrSchedule::Cosine { start, warmup, until, floor } = *self else { return Ok(()) };
        if until <= start + warmup {
            return Err(Error::invalid(
                "learning-rate schedule",
                format!(
                    "the cosine decay must end after step {} (start {start} + warm-up {warmup}), not at step {until}",
                    start + warmup
                ),
            ));
        }
        if !(0.0..=1.0).contains(&floor) {
            return Err(Error::invalid(
                "learning-rate schedule",
                format!("the floor is a fraction of the learning rate in [0, 1], not {floor}"),
            ));
        }
        Ok(())
    }

    /// The schedule a run resumed at `step` follows when `asked` is the one its command gives:
    /// `stored` unless `asked` is a cosine other than the stored one (compared without
    /// `start`), which then starts at `step`.
    pub fn on_resume(stored: LrSchedule, asked: LrSchedule, step: usize) -> Result<LrSchedule> {
        let LrSchedule::Cosine { warmup, until, floor, .. } = asked else { return Ok(stored) };
        let same = matches!(stored, LrSchedule::Cosine { warmup: w, until: u, floor: f, .. }
            if (w, u, f) == (warmup, until, floor));
        if same {
            return Ok(stored);
        }
        let resumed = LrSchedule::Cosine { start: step, warmup, until, floor };
        resumed.check()?;
        Ok(resumed)
    }
}

/// A method's training options: the runner's plus whatever the method adds (data limits, ...).
/// Stored in the run's state, so a resumed run keeps them.
pub trait TrainOptions: Clone + Serialize + DeserializeOwned {
    fn run(&self) -> &RunOptions;
    fn run_mut(&mut self) -> &mut RunOptions;
}

impl TrainOptions for RunOptions {
    fn run(&self) -> &RunOptions {
        self
    }
    fn run_mut(&mut self) -> &mut RunOptions {
        self
    }
}

/// One named validation number.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metric {
    pub name: String,
    pub value: f64,
}

impl Metric {
    pub fn new(name: &str, value: f64) -> Metric {
        Metric { name: name.to_string(), value }
    }
}

/// One row of the training history: the mean training loss since the last record and the
/// validation metrics at `step`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub step: usize,
    pub train_loss: f64,
    pub validation: Vec<Metric>,
}

impl Record {
    /// A validation metric by name.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.validation.iter().find(|m| m.name == name).map(|m| m.value)
    }
}

/// What `OUT/train/state.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunState<O> {
    pub step: usize,
    pub skipped: usize,
    /// Training seconds over all invocations.
    pub seconds: f64,
    pub history: Vec<Record>,
    pub options: O,
    /// The data the run was started on (directories or files, as given).
    pub data: Vec<String>,
}

/// The method's part of training.
pub trait TrainTask {
    type Model: Module;
    /// What a batch holds, for the progress line ("samples", "scenes").
    fn unit(&self) -> &'static str {
        "samples"
    }
    /// Loss of the training batch drawn from `rng` at optimizer step `step`.
    fn batch_loss(&self, model: &Self::Model, step: usize, rng: &mut Rng) -> Result<Tensor<1>>;
    /// Validation metrics of `model` (the EMA copy when EMA is on) after `step` steps; the
    /// first is the validation loss.
    fn validate(&self, model: &Self::Model, step: usize, rng: &mut Rng) -> Result<Vec<Metric>>;
}

/// How a run ended.
pub struct TrainReport<O> {
    pub state: RunState<O>,
    pub out: PathBuf,
    /// Batch items per second of this invocation.
    pub items_per_second: f64,
}

/// An opened training run: a new one, or one to resume.
pub struct Run<O> {
    out: PathBuf,
    state: RunState<O>,
    resumed: bool,
}

fn state_path(out: &Path) -> PathBuf {
    out.join("train").join("state.json")
}

impl<O: TrainOptions> Run<O> {
    /// Start a run in `out`, or with `resume` continue the one there. `data` names what it trains
    /// on.
    pub fn open(out: &Path, resume: bool, options: O, data: Vec<String>) -> Result<Run<O>> {
        let path = state_path(out);
        let exists = path.is_file();
        if exists && !resume {
            return Err(Error::invalid(
                out.display(),
                "already holds a training checkpoint; pass --resume to continue it, or choose another --out",
            ));
        }
        if resume && !exists {
            return Err(Error::invalid(
                out.display(),
                format!(
                    "--resume given but there is no checkpoint to resume ({} is missing)",
                    path.display()
                ),
            ));
        }
        if !resume {
            options.run().lr_schedule.check()?;
            let state =
                RunState { step: 0, skipped: 0, seconds: 0.0, history: vec![], options, data };
            return Ok(Run { out: out.to_path_buf(), state, resumed: false });
        }
        let text = motionkit_base::fs::read_text(&path)?;
        let mut state: RunState<O> = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(path.display(), format!("corrupt training state: {e}")))?;
        let stored = state.options.run().clone();
        let asked = options.run();
        let run = state.options.run_mut();
        run.steps = asked.steps.max(stored.steps).max(state.step);
        run.max_seconds = asked.max_seconds;
        run.lr_schedule = LrSchedule::on_resume(stored.lr_schedule, asked.lr_schedule, state.step)?;
        Ok(Run { out: out.to_path_buf(), state, resumed: true })
    }

    /// The options in force (a resumed run's own).
    pub fn options(&self) -> &O {
        &self.state.options
    }

    /// The model config a resumed run was started with (None for a new run).
    pub fn saved_config<C: checkpoint::ModelConfig>(&self) -> Result<Option<C>> {
        if self.resumed { checkpoint::load_config(&self.out).map(Some) } else { Ok(None) }
    }

    /// Train `model` (freshly initialized on the autodiff `device`; a resumed run loads its
    /// weights) with `task`, saving `config` beside every checkpoint.
    pub fn train<T: TrainTask, C: Serialize>(
        self,
        task: &T,
        config: &C,
        model: T::Model,
        progress: &mut dyn Progress,
    ) -> Result<TrainReport<O>> {
        let Run { out, mut state, resumed } = self;
        let opts = state.options.run().clone();
        let mut trainer = Trainer::new(&out, &opts, model, resumed, &state)?;
        let started = Instant::now();
        let seconds_before = state.seconds;
        let start_step = state.step;
        let mut loss_sum = (0.0, 0usize);
        progress.start("train", opts.steps as u64);
        progress.inc(state.step as u64);
        while trainer.stepper.steps < opts.steps {
            let step = trainer.stepper.steps;
            let attempt = step + trainer.stepper.skipped;
            let mut rng = Rng::derive(opts.seed, BATCH_KEY + attempt as u64);
            let loss = task.batch_loss(trainer.stepper.model(), step, &mut rng)?;
            trainer.stepper.lr = opts.lr * opts.lr_schedule.factor(step);
            match trainer.stepper.step(loss) {
                StepOutcome::Stepped { loss, .. } => {
                    loss_sum.0 += loss;
                    loss_sum.1 += 1;
                }
                StepOutcome::Skipped => {
                    let skipped = trainer.stepper.skipped;
                    if skipped > 100 + step / 10 {
                        return Err(Error::Diverged(format!(
                            "training diverged: {skipped} batches had non-finite losses or gradients (try a smaller --lr)"
                        )));
                    }
                    continue;
                }
            }
            let done = trainer.stepper.steps;
            trainer.update_ema(done);
            progress.inc(1);
            let elapsed = started.elapsed().as_secs_f64();
            if done % 10 == 0 {
                let rate = (done - start_step) as f64 * opts.batch as f64 / elapsed.max(1e-9);
                let mean = loss_sum.0 / loss_sum.1.max(1) as f64;
                let lr = trainer.stepper.lr;
                progress
                    .message(&format!("loss {mean:.4}  lr {lr:.2e}  {rate:.1} {}/s", task.unit()));
            }
            let out_of_time = opts.max_seconds > 0.0 && elapsed > opts.max_seconds;
            let last = done == opts.steps || out_of_time;
            if done % opts.val_every.max(1) == 0 || last {
                let mut rng = Rng::derive(opts.seed, VALIDATION_KEY);
                let validation = task.validate(trainer.published(), done, &mut rng)?;
                let train_loss = loss_sum.0 / loss_sum.1.max(1) as f64;
                state.history.push(Record { step: done, train_loss, validation });
                loss_sum = (0.0, 0);
                if is_best(&state.history) {
                    trainer.save_best(&out, config, state.history.last().expect("just pushed"))?;
                }
            }
            if done % opts.ckpt_every.max(1) == 0 || last {
                state.step = done;
                state.skipped = trainer.stepper.skipped;
                state.seconds = seconds_before + elapsed;
                trainer.save(&out, config, &state)?;
            }
            if out_of_time {
                break;
            }
        }
        progress.finish();
        let elapsed = started.elapsed().as_secs_f64();
        state.step = trainer.stepper.steps;
        state.skipped = trainer.stepper.skipped;
        let items = (state.step - start_step) as f64 * opts.batch as f64;
        Ok(TrainReport { state, out, items_per_second: items / elapsed.max(1e-9) })
    }
}

/// The model, its optimizer and its average during a run.
struct Trainer<M: Module> {
    stepper: Stepper<M>,
    ema: Option<(Ema<M>, usize)>,
}

impl<M: Module> Trainer<M> {
    fn new<O>(
        out: &Path,
        opts: &RunOptions,
        model: M,
        resumed: bool,
        state: &RunState<O>,
    ) -> Result<Trainer<M>> {
        let mut ema = opts
            .ema
            .as_ref()
            .map(|e| (Ema::new(&model, e.decay, e.start / e.every.max(1)), e.every.max(1)));
        let model = if !resumed {
            model
        } else if let Some((average, every)) = &mut ema {
            average.model = checkpoint::load_weights(out, average.model.clone())?;
            average.updates = state.step / *every;
            checkpoint::load_weights(&out.join("train"), model)?
        } else {
            checkpoint::load_weights(out, model)?
        };
        let mut stepper = Stepper::new(model, AdamConfig::new().init(), opts.lr, opts.clip_norm);
        if resumed {
            let path = out.join("train").join("optim.bin");
            let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, "read", e))?;
            stepper.load_optim_bytes(bytes, &path.display().to_string())?;
        }
        stepper.steps = state.step;
        stepper.skipped = state.skipped;
        Ok(Trainer { stepper, ema })
    }

    fn update_ema(&mut self, done: usize) {
        if let Some((average, every)) = &mut self.ema
            && done.is_multiple_of(*every)
        {
            average.update(self.stepper.model());
        }
    }

    /// The weights a user gets: the average when EMA is on.
    fn published(&self) -> &M {
        match &self.ema {
            Some((average, _)) => &average.model,
            None => self.stepper.model(),
        }
    }

    /// `OUT/best/`: the published weights and config of the best validation so far, with
    /// `best.json` (its step and metrics).
    fn save_best<C: Serialize>(&self, out: &Path, config: &C, record: &Record) -> Result<()> {
        let dir = out.join(BEST_DIR);
        checkpoint::save(&dir, self.published(), config)?;
        let json = serde_json::to_string_pretty(record)
            .map_err(|e| Error::Encode(format!("best validation: {e}")))?;
        checkpoint::write_atomic(&dir.join("best.json"), json.as_bytes())
    }

    fn save<O: Serialize, C: Serialize>(
        &self,
        out: &Path,
        config: &C,
        state: &RunState<O>,
    ) -> Result<()> {
        let train_dir = out.join("train");
        if self.ema.is_some() {
            checkpoint::save(&train_dir, self.stepper.model(), config)?;
        }
        checkpoint::save(out, self.published(), config)?;
        checkpoint::write_atomic(&train_dir.join("optim.bin"), &self.stepper.optim_bytes()?)?;
        checkpoint::write_atomic(&out.join("loss.csv"), loss_csv(&state.history).as_bytes())?;
        let json = serde_json::to_string_pretty(state)
            .map_err(|e| Error::Encode(format!("training state: {e}")))?;
        checkpoint::write_atomic(&state_path(out), json.as_bytes())
    }
}

/// The subdirectory of a run's output that holds the checkpoint with the lowest validation loss.
pub const BEST_DIR: &str = "best";

/// Whether the newest record has the lowest finite validation loss (the first metric) of the
/// history; ties go to the earlier record.
fn is_best(history: &[Record]) -> bool {
    let loss = |r: &Record| r.validation.first().map(|m| m.value).filter(|v| v.is_finite());
    let Some((last, earlier)) = history.split_last() else { return false };
    let Some(value) = loss(last) else { return false };
    earlier.iter().filter_map(loss).all(|v| value < v)
}

/// `loss.csv`: `step,train_loss` and one column per validation metric (named by the first record).
pub fn loss_csv(history: &[Record]) -> String {
    let names: Vec<&str> = history
        .first()
        .map(|r| r.validation.iter().map(|m| m.name.as_str()).collect())
        .unwrap_or_default();
    let mut csv = String::from("step,train_loss");
    for name in &names {
        csv.push(',');
        csv.push_str(name);
    }
    csv.push('\n');
    for record in history {
        csv.push_str(&format!("{},{:.6}", record.step, record.train_loss));
        for name in &names {
            csv.push_str(
                &record.get(name).map(|v| format!(",{v:.6}")).unwrap_or_else(|| ",".into()),
            );
        }
        csv.push('\n');
    }
    csv
}
