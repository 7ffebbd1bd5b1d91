//! Reference trajectories recorded from the Python packages by `scripts/record_lbf.py` and
//! `scripts/record_rware.py` (their formats are documented there and in `reference/lbf.rs` / `reference/rware.rs`),
//! and their replay against the Rust envs.
//!
//! [`replay_file`] detects the format from the first line, replays every step
//! and returns a [`ReplayReport`] listing each [`Mismatch`]; a file that breaks
//! the format is a [`ReplayError`] naming the file and line.

mod lbf;
mod lines;
mod rware;

pub use lines::JsonLines;

use std::fmt;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Where in a file a mismatch was found (docs/reference-format.md).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StepLabel {
    /// The LBF reset check.
    Reset,
    /// The RWARE static and reset checks.
    Initial,
    /// A step line, by its `t`.
    Step(u64),
    /// The end line's totals.
    End,
    /// An RWARE case line: 1-based line number and case name.
    Case {
        /// 1-based line number.
        line: usize,
        /// The case's `name`.
        name: String,
    },
}

impl fmt::Display for StepLabel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StepLabel::Reset => write!(f, "reset"),
            StepLabel::Initial => write!(f, "initial"),
            StepLabel::Step(t) => write!(f, "step {t}"),
            StepLabel::End => write!(f, "end"),
            StepLabel::Case { line, name } => write!(f, "line {line} ({name})"),
        }
    }
}

/// One difference between a recording and the Rust env.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mismatch {
    /// Where: a step, the reset/initial checks, the end line or a case.
    pub step: StepLabel,
    /// Which field, e.g. `state_after.positions` or `obs[1]`.
    pub field: String,
    /// The recorded value.
    pub expected: String,
    /// The Rust env's value.
    pub got: String,
}

/// What replaying one file found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ReplayReport {
    /// Step lines replayed.
    pub steps: u64,
    /// Every mismatch, in file order.
    pub mismatches: Vec<Mismatch>,
}

/// A file that cannot be replayed: unreadable, malformed or truncated, or of an unknown format.
#[derive(Debug, Error)]
pub enum ReplayError {
    /// The file cannot be opened or read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A line breaks the format (bad JSON, a missing field, a broken integrity rule, a truncated file).
    #[error("{file}:{line}: {message}")]
    Malformed {
        /// The file.
        file: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A well-formed file of a format pfmarl cannot replay yet.
    #[error("{file}: {message}")]
    Unsupported {
        /// The file.
        file: PathBuf,
        /// What the format is.
        message: String,
    },
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {}: expected {}, got {}",
            self.step, self.field, self.expected, self.got
        )
    }
}

/// Replays one reference file (plain or gzip) against the Rust env its first line names.
pub fn replay_file(path: &Path) -> Result<ReplayReport, ReplayError> {
    replay_lines(JsonLines::open(path)?)
}

/// [`replay_file`] of a file's contents; `name` names it in errors.
pub fn replay_bytes(name: &Path, bytes: Vec<u8>) -> Result<ReplayReport, ReplayError> {
    replay_lines(JsonLines::from_bytes(name, bytes)?)
}

fn replay_lines(mut lines: JsonLines) -> Result<ReplayReport, ReplayError> {
    let Some((line_no, first)) = lines.next_value()? else {
        return Err(lines.malformed(0, "the file is empty".into()));
    };
    let kind = first.get("type").and_then(|v| v.as_str()).unwrap_or("");
    let format = first.get("format").and_then(|v| v.as_str()).unwrap_or("");
    match (kind, format) {
        ("header", "lbf-ref-jsonl-v1") => lbf::replay(&mut lines, line_no, first),
        ("header", "rware-trajectory/1") => rware::replay_trajectory(&mut lines, line_no, first),
        ("case", _) => rware::replay_cases(&mut lines, line_no, first),
        _ => Err(lines.malformed(
            line_no,
            "the first line is neither an lbf-ref-jsonl-v1 / rware-trajectory/1 header nor an RWARE case".into(),
        )),
    }
}

/// The reference files under `path`: the path itself if it is a file, else every
/// `*.jsonl` and `*.jsonl.gz` below it, sorted.
pub fn collect_files(path: &Path) -> std::io::Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out = Vec::new();
    let mut stack = vec![path.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir)? {
            let p = entry?.path();
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if p.is_dir() {
                stack.push(p);
            } else if name.ends_with(".jsonl") || name.ends_with(".jsonl.gz") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}
