//! The commands of the `pfmarl` binary, one file each: an `Args` struct (the flags,
//! with their help), its conversion into the library's config, and the printing of
//! the report. The library does the work.

pub(crate) mod bench;
pub(crate) mod envs;
pub(crate) mod eval;
pub(crate) mod experiment;
pub(crate) mod replay;
pub(crate) mod train;

use std::process::ExitCode;

/// Prints `error: message` and returns the exit status of a refused run (2).
pub(crate) fn fail(message: &str) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(2)
}
