//! `pfmarl replay`: reference trajectories against the exact ports.

use clap::Args;
use pfmarl::reference::{collect_files, replay_file};
use std::path::PathBuf;
use std::process::ExitCode;

/// The options of `pfmarl replay`.
#[derive(Args)]
pub(crate) struct ReplayArgs {
    /// Files or folders (every *.jsonl and *.jsonl.gz below a folder).
    #[arg(required = true)]
    paths: Vec<PathBuf>,
    /// Print only the summary, not each mismatch.
    #[arg(long)]
    quiet: bool,
}

impl ReplayArgs {
    /// Replays every file and prints the mismatches and the summary.
    pub(crate) fn run(&self) -> ExitCode {
        replay(&self.paths, self.quiet)
    }
}

fn replay(paths: &[PathBuf], quiet: bool) -> ExitCode {
    let mut files = Vec::new();
    let mut errors = 0usize;
    for path in paths {
        match collect_files(path) {
            Ok(found) if found.is_empty() => {
                eprintln!(
                    "error: {}: no *.jsonl or *.jsonl.gz files in this folder",
                    path.display()
                );
                errors += 1;
            }
            Ok(found) => files.extend(found),
            Err(e) => {
                eprintln!("error: {}: {e}", path.display());
                errors += 1;
            }
        }
    }
    let (mut steps, mut mismatches) = (0u64, 0usize);
    for file in &files {
        match replay_file(file) {
            Ok(report) => {
                steps += report.steps;
                mismatches += report.mismatches.len();
                if !quiet {
                    for m in &report.mismatches {
                        println!("{}: {m}", file.display());
                    }
                }
            }
            Err(e) => {
                eprintln!("error: {e}");
                errors += 1;
            }
        }
    }
    if errors > 0 {
        println!("replay: {errors} input(s) could not be replayed (see the errors above)");
    }
    println!("replay: {steps} steps, {mismatches} mismatches");
    if errors > 0 {
        ExitCode::from(2)
    } else if mismatches > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}
