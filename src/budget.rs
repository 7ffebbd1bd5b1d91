//! What a run needs, checked against the machine before anything large is allocated
//! or spawned: one mistyped flag (`--particles 1000000000`, `--threads 100000`) must
//! end in a message, not in a frozen node or a job the kernel kills without a word.
//!
//! The memory limit is the machine's available memory (`MemAvailable` of
//! `/proc/meminfo`, read when asked), or the `--max-memory` override
//! ([`set_memory_limit`], or a [`Budget`] of its own) for users who know better.

use std::sync::atomic::{AtomicU64, Ordering};
use thiserror::Error;

/// The process-wide override of the memory limit, in bytes (0 = none).
static MEMORY_LIMIT: AtomicU64 = AtomicU64::new(0);

/// Threads per logical core above which a request is refused as a mistake.
pub const THREADS_PER_CORE: usize = 4;

/// Sets (or with `None` clears) the process-wide memory limit that replaces the
/// machine's available memory in every later check.
pub fn set_memory_limit(bytes: Option<u64>) {
    MEMORY_LIMIT.store(bytes.unwrap_or(0), Ordering::Relaxed);
}

/// A run that does not fit, and what to lower.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum BudgetError {
    /// More memory than the limit.
    #[error("{what} need about {}; {}; lower {lower}", human(*need), limit_text(*limit, *overridden))]
    Memory {
        /// What needs it (e.g. "64 filters x 1000000000 particles").
        what: String,
        /// Bytes needed.
        need: u64,
        /// Bytes available (or the override).
        limit: u64,
        /// Whether the limit is the user's override.
        overridden: bool,
        /// The flags that lower the need.
        lower: String,
    },
    /// More threads than a sane ceiling.
    #[error(
        "{threads} threads is more than {per_core}x this machine's {cores} logical cores; lower {flag}"
    )]
    Threads {
        /// Threads asked for.
        threads: usize,
        /// Logical cores.
        cores: usize,
        /// The ceiling's factor.
        per_core: usize,
        /// The flag to lower.
        flag: String,
    },
    /// A `--max-memory` value that is not a size.
    #[error(
        "cannot read the memory size '{0}': expected a number of bytes with an optional unit, e.g. 512M, 8G, 1.5T"
    )]
    Size(String),
}

fn limit_text(limit: u64, overridden: bool) -> String {
    if overridden {
        format!("the memory limit is {} (--max-memory)", human(limit))
    } else {
        format!("this machine has {} available", human(limit))
    }
}

/// The limits of this machine (or of an override).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Budget {
    /// Bytes a run may use.
    pub memory: u64,
    /// Whether `memory` is an override rather than what the machine has available.
    pub overridden: bool,
    /// Logical cores.
    pub cores: usize,
}

impl Budget {
    /// The machine's limits now: its available memory (or the process-wide override).
    pub fn of_machine() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        match MEMORY_LIMIT.load(Ordering::Relaxed) {
            0 => Self {
                memory: available_memory().unwrap_or(u64::MAX),
                overridden: false,
                cores,
            },
            bytes => Self {
                memory: bytes,
                overridden: true,
                cores,
            },
        }
    }

    /// The machine's cores with a memory limit of `bytes` (the Python `max_memory`).
    pub fn with_memory(bytes: u64) -> Self {
        Self {
            memory: bytes,
            overridden: true,
            ..Self::of_machine()
        }
    }

    /// Refuses `need` bytes for `what` if they exceed the limit.
    pub fn check_memory(&self, need: u64, what: &str, lower: &str) -> Result<(), BudgetError> {
        if need <= self.memory {
            return Ok(());
        }
        Err(BudgetError::Memory {
            what: what.to_string(),
            need,
            limit: self.memory,
            overridden: self.overridden,
            lower: lower.to_string(),
        })
    }

    /// Refuses more than [`THREADS_PER_CORE`] threads per logical core.
    pub fn check_threads(&self, threads: usize, flag: &str) -> Result<(), BudgetError> {
        if threads <= THREADS_PER_CORE * self.cores {
            return Ok(());
        }
        Err(BudgetError::Threads {
            threads,
            cores: self.cores,
            per_core: THREADS_PER_CORE,
            flag: flag.to_string(),
        })
    }
}

/// `MemAvailable` of `/proc/meminfo`, in bytes (None where there is no such file).
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib.saturating_mul(1024))
}

/// Bytes as people read them: `2.0 TB`, `23.1 GB`, `512 B` (powers of 1000).
pub fn human(bytes: u64) -> String {
    const UNITS: [&str; 6] = ["B", "kB", "MB", "GB", "TB", "PB"];
    let mut v = bytes as f64;
    let mut unit = 0;
    while v >= 1000.0 && unit + 1 < UNITS.len() {
        v /= 1000.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// A size such as `8G`, `512M`, `1.5T`, `2GB` or `1000000` (bytes; units are powers
/// of 1024 as in `ulimit` and `free`).
pub fn parse_size(text: &str) -> Result<u64, BudgetError> {
    let bad = || BudgetError::Size(text.to_string());
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let value: f64 = number.parse().map_err(|_| bad())?;
    let scale: f64 = match unit
        .trim()
        .to_ascii_uppercase()
        .trim_end_matches(['B', 'I'])
    {
        "" => 1.0,
        "K" => 1024.0,
        "M" => 1024.0 * 1024.0,
        "G" => 1024.0 * 1024.0 * 1024.0,
        "T" => 1024.0 * 1024.0 * 1024.0 * 1024.0,
        _ => return Err(bad()),
    };
    let bytes = value * scale;
    if !bytes.is_finite() || bytes < 1.0 || bytes > u64::MAX as f64 {
        return Err(bad());
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_read_and_print_as_people_write_them() {
        assert_eq!(parse_size("8G").unwrap(), 8 << 30);
        assert_eq!(parse_size("512MiB").unwrap(), 512 << 20);
        assert_eq!(parse_size("1.5t").unwrap(), 3 << 39);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        for bad in ["", "G", "-1G", "8X", "1e3"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
        assert_eq!(human(2_013_265_920_000), "2.0 TB");
        assert_eq!(human(23_100_000_000), "23.1 GB");
        assert_eq!(human(512), "512 B");
    }

    #[test]
    fn a_run_over_the_limit_is_refused_with_need_limit_and_what_to_lower() {
        let b = Budget {
            memory: 23_100_000_000,
            overridden: false,
            cores: 2,
        };
        let err = b
            .check_memory(
                2_000_000_000_000,
                "64 filters x 1000000000 particles",
                "--particles or --filters",
            )
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "64 filters x 1000000000 particles need about 2.0 TB; this machine has 23.1 GB available; lower --particles or --filters"
        );
        assert!(b.check_memory(23_100_000_000, "x", "y").is_ok());
        assert!(b.check_threads(8, "--threads").is_ok());
        let err = b.check_threads(9, "--threads").unwrap_err().to_string();
        assert!(
            err.contains("9 threads is more than 4x this machine's 2 logical cores"),
            "{err}"
        );
        assert!(available_memory().is_some_and(|m| m > 0));
    }
}
