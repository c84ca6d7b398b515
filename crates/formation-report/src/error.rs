//! The one error type of the crate: every variant names the file, field or
//! option that is wrong.

use std::path::PathBuf;

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Writing a run directory failed (the message names the file).
    #[error("{0}")]
    Output(String),
    /// A file or directory could not be read, created or written.
    #[error("{path}: {cause}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Cause.
        cause: std::io::Error,
    },
    /// A CSV file is malformed (bad header, short row, a value that is not a number).
    #[error("{path}: {message}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line and column where known.
        message: String,
    },
    /// A column the figure needs is not in the CSV header.
    #[error("{path}: no column {column:?} ({why})")]
    MissingColumn {
        /// The file.
        path: PathBuf,
        /// The column looked for.
        column: String,
        /// What it is needed for.
        why: String,
    },
    /// A command option or library parameter is out of range.
    #[error("{option} {value}: {message}")]
    InvalidOption {
        /// The option, spelled as on the command line (e.g. `--delay-max`).
        option: String,
        /// The value given.
        value: String,
        /// What is wrong.
        message: String,
    },
    /// A scenario (with its `--set` settings) failed validation.
    #[error("{0}")]
    Invalid(formation_core::scenario::ScenarioError),
    /// A (modified) scenario failed validation.
    #[error("{context}: {cause}")]
    Scenario {
        /// Which variant or sweep run produced the scenario.
        context: String,
        /// The validation error (names the scenario field).
        cause: formation_core::scenario::ScenarioError,
    },
    /// A run could not be started (its plant could not be built).
    #[error("{run}: {message}")]
    Engine {
        /// The variant or sweep run.
        run: String,
        /// What the engine said.
        message: String,
    },
    /// Drawing or encoding a figure failed.
    #[error("{path}: drawing failed: {message}")]
    Plot {
        /// The figure file.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
    /// The embedded font could not be registered with plotters.
    #[error("embedded font assets/DejaVuSans.ttf could not be registered with plotters")]
    Font,
    /// The worker thread pool of a sweep could not be built.
    #[error("--threads {threads}: {message}")]
    ThreadPool {
        /// Requested threads.
        threads: usize,
        /// What rayon said.
        message: String,
    },
}

/// Result with [`ReportError`].
pub type Result<T, E = ReportError> = std::result::Result<T, E>;

pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> ReportError {
    let path = path.into();
    move |cause| ReportError::Io { path, cause }
}

pub(crate) fn invalid(option: &str, value: impl std::fmt::Display, message: impl Into<String>) -> ReportError {
    ReportError::InvalidOption { option: option.to_string(), value: value.to_string(), message: message.into() }
}
