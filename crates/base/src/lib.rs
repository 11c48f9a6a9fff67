//! motionkit-base: what every motionkit crate shares and nothing more, so that crates without
//! tensors (`data`, `viz`) do not compile the tensor framework.
//!
//! Owns: the one error type of motionkit ([`Error`], [`Result`]), seeded host randomness
//! ([`rng`]), atomic file writes and scratch paths ([`fs`]), the progress-reporting interface
//! ([`progress`]) and where shipped models and data are found ([`assets`]).
//!
//! May depend on: rand, serde, thiserror. Never on another motionkit crate.

pub mod assets;
pub mod fs;
pub mod progress;
pub mod rng;
pub mod shard;

pub use rng::Rng;
pub use shard::Shard;

/// The error of every motionkit library crate. Each message is one line that names the file,
/// field or option involved and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Something the user gave (a file, a field of it, an option, a combination of options)
    /// is not what was expected. The message starts with what it names.
    #[error("{0}")]
    Invalid(String),
    /// A file or directory could not be read or written.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        path: String,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// A numerical process did not converge (a training run whose losses stay non-finite).
    #[error("{0}")]
    Diverged(String),
    /// An external program motionkit runs (SUMO, a planner) is missing or failed.
    #[error("{0}")]
    External(String),
    /// The tensor backend failed or is not available in this build.
    #[error("{0}")]
    Backend(String),
    /// Encoding an output (an image, an animation, weights, optimizer state) failed.
    #[error("{0}")]
    Encode(String),
}

impl Error {
    /// Bad input: `at` names the file, field or option, `msg` says what was expected.
    pub fn invalid(at: impl std::fmt::Display, msg: impl std::fmt::Display) -> Error {
        Error::Invalid(format!("{at}: {msg}"))
    }

    /// An I/O failure on `path` while trying to `action` it.
    pub fn io(
        path: impl AsRef<std::path::Path>,
        action: &'static str,
        source: std::io::Error,
    ) -> Error {
        Error::Io { path: path.as_ref().display().to_string(), action, source }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
