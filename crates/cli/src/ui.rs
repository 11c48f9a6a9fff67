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

/// A path as a user would type it from the repository: the shipped defaults are absolute
/// (`.../crates/cli/../../models/x`), shown as `models/x`.
pub fn shown(path: &std::path::Path) -> String {
    let text = path.display().to_string();
    let repo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../");
    text.strip_prefix(repo).map(String::from).unwrap_or(text)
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
    if std::env::var_os("RUST_BACKTRACE").is_some() {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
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
