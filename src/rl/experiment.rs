//! `pfmarl experiment`: the paper's comparison (PPO trained under each observation
//! condition, several seeds) as a [`Plan`] of independent cells. [`run`] runs the cells
//! of one shard into an experiment folder, skipping those already finished (so a
//! killed run resumes where it stopped); [`super::aggregate`] merges the folders into
//! the tables, files and plots.
//!
//! An experiment folder holds `plan.json` and `cells/<id>/` per finished cell
//! (docs/experiments.md).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::cell::{CELLS, finished_ids, run_cell};
use super::plan::{Cell, Plan, PlanError};
use super::train::FilteredInput;
use crate::files::write_file;
use crate::runner::Condition;

/// The plan's file in an experiment folder.
pub const PLAN_FILE: &str = "plan.json";

/// One row of the comparison: a condition and, for filtered, what it hands the policy.
/// Plans write it as its label (`filtered-mean:8`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub struct Arm {
    /// The observation condition.
    pub condition: Condition,
    /// The filtered condition's policy input (ignored by the others).
    pub input: FilteredInput,
}

impl Arm {
    /// `oracle`, `noisy`, `rounded`, `filtered` (MAP input) or `filtered-mean[:K]`.
    pub fn label(&self) -> String {
        match (self.condition, self.input) {
            (Condition::Filtered, FilteredInput::Mean(k))
                if k == FilteredInput::DEFAULT_MEAN_PARTICLES =>
            {
                "filtered-mean".into()
            }
            (Condition::Filtered, FilteredInput::Mean(k)) => format!("filtered-mean:{k}"),
            (c, _) => c.name().into(),
        }
    }
}

impl std::str::FromStr for Arm {
    type Err = ExperimentError;

    fn from_str(s: &str) -> Result<Self, ExperimentError> {
        let lower = s.to_ascii_lowercase();
        if let Some(Ok(input @ FilteredInput::Mean(_))) = lower
            .strip_prefix("filtered-")
            .map(str::parse::<FilteredInput>)
        {
            return Ok(Arm {
                condition: Condition::Filtered,
                input,
            });
        }
        Condition::ALL
            .iter()
            .find(|c| c.name() == lower)
            .map(|&condition| Arm {
                condition,
                input: FilteredInput::Map,
            })
            .ok_or_else(|| ExperimentError::Condition(s.to_string()))
    }
}

impl From<Arm> for String {
    fn from(arm: Arm) -> String {
        arm.label()
    }
}

impl TryFrom<String> for Arm {
    type Error = ExperimentError;

    fn try_from(s: String) -> Result<Self, ExperimentError> {
        s.parse()
    }
}

/// Why an experiment cannot start or finish.
#[derive(Debug, Error)]
pub enum ExperimentError {
    /// A condition that is none of the arms.
    #[error(
        "unknown condition '{0}': expected oracle, noisy, filtered, filtered-mean, filtered-mean:K or rounded"
    )]
    Condition(String),
    /// A training run or an evaluation refused.
    #[error(transparent)]
    Train(#[from] super::train::TrainError),
    /// A plan that cannot run.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The output folder or a file in it cannot be written.
    #[error("cannot write to {}: {source}", dir.display())]
    Write {
        /// The output folder.
        dir: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A plan or cell record that cannot be read.
    #[error("{}: {reason}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The folder holds another plan's experiment.
    #[error(
        "{} holds another experiment: its plan has {field} = {there}, this one {here}; use another folder, or --plan {} to go on with that one",
        dir.display(),
        dir.join(PLAN_FILE).display()
    )]
    OtherPlan {
        /// The folder.
        dir: PathBuf,
        /// The first field that differs.
        field: String,
        /// Its value in the folder's plan.
        there: String,
        /// Its value in this plan.
        here: String,
    },
    /// A shard that is not `I/N` with `1 <= I <= N`.
    #[error("--shard '{0}': expected I/N with 1 <= I <= N (e.g. 2/4)")]
    Shard(String),
    /// Folders to aggregate that lack some of the plan's cells.
    #[error(
        "{missing} of the plan's {total} cells are not finished in these folders (first: {first}); run them, or pass the folders that hold them"
    )]
    Missing {
        /// How many.
        missing: usize,
        /// Of how many.
        total: usize,
        /// The first missing id.
        first: String,
    },
    /// Two folders hold the same cell with different results.
    #[error("cell {id} differs between {} and {}: the folders were not made by the same code and plan", a.display(), b.display())]
    Conflict {
        /// The cell.
        id: String,
        /// One record.
        a: PathBuf,
        /// The other.
        b: PathBuf,
    },
}

/// The part of a plan's cells one process runs: those with `index % count == index - 1`
/// (`--shard I/N`, as SLURM array jobs number their tasks).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// I, from 1.
    pub index: usize,
    /// N.
    pub count: usize,
}

impl Shard {
    /// Every cell.
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// Whether `cell` is this shard's.
    pub fn has(&self, cell: &Cell) -> bool {
        cell.index % self.count == self.index - 1
    }
}

impl std::str::FromStr for Shard {
    type Err = ExperimentError;

    fn from_str(s: &str) -> Result<Self, ExperimentError> {
        let bad = || ExperimentError::Shard(s.to_string());
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<usize>().map_err(|_| bad())?,
            n.trim().parse::<usize>().map_err(|_| bad())?,
        );
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// Makes `dir` the folder of `plan`'s experiment: creates it with `plan.json`, or,
/// when it already holds one, checks that it is the same plan (so that its finished
/// cells can be reused).
pub fn prepare(plan: &Plan, dir: &Path) -> Result<(), ExperimentError> {
    plan.validate()?;
    let write = |source| ExperimentError::Write {
        dir: dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir.join(CELLS)).map_err(write)?;
    let path = dir.join(PLAN_FILE);
    if path.exists() {
        let there = read_plan(&path)?;
        return match crate::provenance::first_difference(&there, plan) {
            None => Ok(()),
            Some((field, there, here)) => Err(ExperimentError::OtherPlan {
                dir: dir.to_path_buf(),
                field,
                there,
                here,
            }),
        };
    }
    let text = serde_json::to_string_pretty(plan).unwrap_or_default();
    write_file(&path, &text).map_err(write)
}

/// Reads and validates a plan file.
pub fn read_plan(path: &Path) -> Result<Plan, ExperimentError> {
    let text = std::fs::read_to_string(path).map_err(|e| ExperimentError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    parse_plan(&text, path)
}

/// Parses and validates a plan's JSON text; errors name `origin` (its file, or what
/// handed the text over) and the place.
pub fn parse_plan(text: &str, origin: &Path) -> Result<Plan, ExperimentError> {
    let bad = |reason: String| ExperimentError::Read {
        path: origin.to_path_buf(),
        reason,
    };
    let plan: Plan = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    plan.validate().map_err(|e| bad(e.to_string()))?;
    Ok(plan)
}

/// The plan's cells that `dir` does not hold finished, in the plan's order.
pub fn unfinished(plan: &Plan, dir: &Path) -> Vec<Cell> {
    let done = finished_ids(dir);
    plan.cells()
        .into_iter()
        .filter(|c| !done.contains(&c.id))
        .collect()
}

/// What [`run`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunSummary {
    /// The cells this call ran.
    pub ran: Vec<String>,
    /// This shard's cells found finished and skipped.
    pub skipped: usize,
    /// The plan's cells finished in the folder now (all shards).
    pub finished: usize,
    /// The plan's cells.
    pub total: usize,
}

/// Runs the unfinished cells of `shard` into `dir` (after [`prepare`]), each on a
/// filter bank of `threads` threads; `on_start` hears of each cell before it runs.
pub fn run(
    plan: &Plan,
    dir: &Path,
    shard: Shard,
    threads: usize,
    on_start: &dyn Fn(&Cell),
) -> Result<RunSummary, ExperimentError> {
    prepare(plan, dir)?;
    let total = plan.cells().len();
    let todo: Vec<Cell> = (unfinished(plan, dir).into_iter())
        .filter(|c| shard.has(c))
        .collect();
    let mine = plan.cells().iter().filter(|c| shard.has(c)).count();
    let mut ran = Vec::new();
    for cell in &todo {
        on_start(cell);
        run_cell(plan, cell, threads, dir)?;
        ran.push(cell.id.clone());
    }
    Ok(RunSummary {
        ran,
        skipped: mine - todo.len(),
        finished: total - unfinished(plan, dir).len(),
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_cells_into_disjoint_parts_that_cover_them() {
        let shards: Vec<Shard> = ["1/3", "2/3", "3/3"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        for index in 0..10 {
            let cell = Cell {
                index,
                id: String::new(),
                env: String::new(),
                condition: "oracle".parse().unwrap(),
                seed: 0,
                point: Vec::new(),
            };
            assert_eq!(shards.iter().filter(|s| s.has(&cell)).count(), 1);
            assert!(Shard::ALL.has(&cell));
        }
        for bad in ["0/2", "3/2", "1", "a/b", "1/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn arms_are_written_as_their_labels() {
        let arm: Arm = "filtered-mean:8".parse().unwrap();
        assert_eq!(serde_json::to_string(&arm).unwrap(), "\"filtered-mean:8\"");
        assert_eq!(
            serde_json::from_str::<Arm>("\"filtered-mean:8\"").unwrap(),
            arm
        );
        assert!(serde_json::from_str::<Arm>("\"hazy\"").is_err());
    }
}
