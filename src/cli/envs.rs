//! `pfmarl envs`: every registered id.

use super::fail;
use clap::Args;
use std::process::ExitCode;

/// The options of `pfmarl envs`.
#[derive(Args)]
pub(crate) struct EnvsArgs {
    /// Only this family: lbf or rware.
    #[arg(long)]
    family: Option<String>,
}

impl EnvsArgs {
    /// Prints the list.
    pub(crate) fn run(&self) -> ExitCode {
        list_envs(self.family.as_deref())
    }
}

/// `pfmarl envs`: one line per registered id.
fn list_envs(family: Option<&str>) -> ExitCode {
    if let Some(f) = family.filter(|f| !matches!(*f, "lbf" | "rware")) {
        return fail(format!("unknown family '{f}': expected lbf or rware"));
    }
    use std::io::Write;
    // A closed pipe (`pfmarl envs | head`) ends the listing quietly.
    let mut out = std::io::stdout().lock();
    let header = writeln!(
        out,
        "{:<36} {:>6} {:>8} {:>8}",
        "id", "agents", "obs_len", "actions"
    );
    if header.is_err() {
        return ExitCode::SUCCESS;
    }
    for id in pfmarl::testbed::env_ids() {
        let Ok(bed) = pfmarl::testbed::resolve(&id) else {
            continue;
        };
        if family.is_some_and(|f| f != bed.family()) {
            continue;
        }
        let line = writeln!(
            out,
            "{id:<36} {:>6} {:>8} {:>8}",
            bed.n_agents(),
            bed.obs_len(),
            bed.n_actions()
        );
        if line.is_err() {
            break;
        }
    }
    ExitCode::SUCCESS
}
