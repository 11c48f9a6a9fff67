//! CLI plumbing: logging, one-line errors, panic hook, indicatif progress bars behind the core
//! Progress trait.

use indicatif::{ProgressBar, ProgressStyle};
use motionkit_core::backend::{BackendKind, Device};
use motionkit_core::progress::Progress;

/// The one line a finished (or stopped) training run prints.
pub fn print_trained<O>(r: &motionkit_core::train::runner::TrainReport<O>) {
    let last = r.state.history.last();
    println!(
        "trained to step {} in {:.1} min ({:.0} samples/s this run, {} non-finite batches skipped); last train loss {}, val loss {}; checkpoint in {}",
        r.state.step,
        r.state.seconds / 60.0,
        r.items_per_second,
        r.state.skipped,
        last.map(|l| format!("{:.4}", l.train_loss)).unwrap_or_else(|| "-".into()),
        last.and_then(|l| l.get("val_loss"))
            .map(|v| format!("{v:.4}"))
            .unwrap_or_else(|| "-".into()),
        r.out.display()
    );
}

/// A path as a user would type it: a shipped asset by its name (`models/x`), never with the
/// build path.
pub fn shown(path: &std::path::Path) -> String {
    motionkit_base::assets::shown(path)
}

/// clap's parser of path options whose default is a shipped asset (`models/...`, `data/...`,
/// `examples/...`): a path that does not exist as given is looked up among the asset roots
/// (`motionkit_base::assets`), so the defaults work wherever the binary is.
pub fn asset_path(s: &str) -> Result<std::path::PathBuf, String> {
    Ok(motionkit_base::assets::resolve(std::path::Path::new(s)))
}

/// The body model option: its default `models/body` is `$MOTIONKIT_BODY` when set, else the
/// shipped asset.
pub fn body_path(s: &str) -> Result<std::path::PathBuf, String> {
    if s == "models/body" {
        return Ok(motionkit_body::model::default_dir());
    }
    asset_path(s)
}

/// When an error names a shipped asset that could not be read (`models/...`, `data/...`), how
/// to get the shipped assets.
pub fn missing_asset_hint(e: &anyhow::Error) -> &'static str {
    let text = format!("{e:#}");
    let names_asset = text.split([' ', '`', '\'', '"', '(']).any(|w| {
        motionkit_base::assets::is_asset_name(std::path::Path::new(w.trim_end_matches(':')))
            && !std::path::Path::new(w.trim_end_matches(':')).exists()
    });
    let explained = text.contains("models install");
    if names_asset && !explained && (text.contains("No such file") || text.contains("not found")) {
        " (the shipped models and data were not found: see `motionkit models list` and `motionkit models install`)"
    } else {
        ""
    }
}

/// Where the shipped asset `name` is (or `name` itself, for the command to report missing).
pub fn shipped(name: &str) -> std::path::PathBuf {
    motionkit_base::assets::resolve(std::path::Path::new(name))
}

/// What every command gets.
pub struct Ctx {
    pub seed: u64,
    pub quiet: bool,
    pub kind: BackendKind,
    pub device: Device,
}

impl Ctx {
    pub fn progress(&self) -> Bar {
        Bar { bar: None, quiet: self.quiet }
    }
}

pub fn init_logging(verbose: u8) {
    let level = match verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        2 => tracing::Level::DEBUG,
        _ => tracing::Level::TRACE,
    };
    let _ = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_target(false)
        .with_writer(std::io::stderr)
        .try_init();
}

/// The error and its causes on one line.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for c in e.chain() {
        let s = c.to_string().replace('\n', " ");
        if !parts.iter().any(|p| p.contains(&s)) {
            parts.push(s);
        }
    }
    parts.join(": ")
}

/// On SIGINT or SIGTERM, end every external planner (with its children) before exiting with
/// `128 + signal`, as a shell reports a killed command.
pub fn end_children_on_signals() {
    extern "C" fn on_signal(signal: libc::c_int) {
        motionkit_strive::planner::exec::kill_all_planners();
        // SAFETY: _exit is async-signal-safe; nothing else runs after the planners are gone.
        unsafe { libc::_exit(128 + signal) }
    }
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: installs a handler that only calls async-signal-safe functions.
        unsafe {
            libc::signal(signal, on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t);
        }
    }
}

/// A panic is a bug in motionkit, not a user error: say so on one line, without a backtrace
/// unless RUST_BACKTRACE asks for one.
pub fn install_panic_hook() {
    let with_backtrace = std::env::var_os("RUST_BACKTRACE").is_some();
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        // output piped into a program that stopped reading (`motionkit ... | head`): end
        // quietly, as other command-line tools do (128 + SIGPIPE)
        if msg.contains("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        if with_backtrace {
            return default_hook(info);
        }
        let loc =
            info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        eprintln!(
            "internal error (a bug in motionkit, please report it): {}{loc}",
            msg.replace('\n', " ")
        );
    }));
}

/// indicatif progress bar implementing the core `Progress` trait.
pub struct Bar {
    bar: Option<ProgressBar>,
    quiet: bool,
}

impl Progress for Bar {
    fn start(&mut self, what: &str, len: u64) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        if self.quiet {
            return;
        }
        let b = ProgressBar::new(len);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix:>12} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
            )
            .expect("static template")
            .progress_chars("=> "),
        );
        b.set_prefix(what.to_string());
        self.bar = Some(b);
    }
    fn inc(&mut self, n: u64) {
        if let Some(b) = &self.bar {
            b.inc(n);
        }
    }
    fn message(&mut self, msg: &str) {
        if let Some(b) = &self.bar {
            b.set_message(msg.to_string());
        }
    }
    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}

/// Which learning-rate schedule a training command follows.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScheduleKind {
    Constant,
    Cosine,
}

/// The learning-rate schedule flags every `train` command shares.
#[derive(clap::Args, Debug, Clone)]
pub struct LrScheduleArgs {
    /// Learning-rate schedule: constant, or cosine (a linear warm-up over --lr-warmup steps,
    /// then a half cosine down to --lr-floor times the learning rate at --lr-decay-steps).
    /// With --resume, a cosine other than the run's own starts at the step the run stands at
    /// (so a run trained at a constant rate can be continued with a decay).
    #[arg(long, value_enum, default_value = "constant")]
    lr_schedule: ScheduleKind,
    /// With --lr-schedule cosine: warm-up steps.
    #[arg(long, default_value_t = 0)]
    lr_warmup: usize,
    /// With --lr-schedule cosine: the step at which the decay reaches the floor (--steps if
    /// not given); a run resumed past it continues at the floor.
    #[arg(long)]
    lr_decay_steps: Option<usize>,
    /// With --lr-schedule cosine: the final learning rate as a fraction of the first
    /// (default 0.05).
    #[arg(long)]
    lr_floor: Option<f64>,
}

impl LrScheduleArgs {
    /// The schedule for a run of `steps` optimizer steps (see [`LrSchedule::on_resume`] for
    /// what a resumed run does with it).
    ///
    /// [`LrSchedule::on_resume`]: motionkit_core::train::runner::LrSchedule::on_resume
    pub fn schedule(
        &self,
        steps: usize,
    ) -> anyhow::Result<motionkit_core::train::runner::LrSchedule> {
        use motionkit_core::train::runner::LrSchedule;
        match self.lr_schedule {
            ScheduleKind::Constant => {
                anyhow::ensure!(
                    self.lr_warmup == 0 && self.lr_decay_steps.is_none() && self.lr_floor.is_none(),
                    "--lr-warmup, --lr-decay-steps and --lr-floor need --lr-schedule cosine"
                );
                Ok(LrSchedule::Constant)
            }
            ScheduleKind::Cosine => {
                let schedule = LrSchedule::Cosine {
                    start: 0,
                    warmup: self.lr_warmup,
                    until: self.lr_decay_steps.unwrap_or(steps),
                    floor: self.lr_floor.unwrap_or(0.05),
                };
                schedule.check()?;
                Ok(schedule)
            }
        }
    }
}
