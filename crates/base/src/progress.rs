//! Progress reporting interface: long-running library work reports through it; the CLI draws it as
//! a progress bar.

/// Receives progress of long work (training, generation, evaluation).
pub trait Progress {
    /// Start a phase of `len` units named `what`.
    fn start(&mut self, what: &str, len: u64);
    /// Advance by `n` units.
    fn inc(&mut self, n: u64);
    /// A short status line (for example the current loss and speed).
    fn message(&mut self, msg: &str);
    /// The phase is done.
    fn finish(&mut self) {}
}

/// Discards progress (tests, library use).
pub struct Silent;

impl Progress for Silent {
    fn start(&mut self, _: &str, _: u64) {}
    fn inc(&mut self, _: u64) {}
    fn message(&mut self, _: &str) {}
}
