//! One cell of an experiment: its training run and evaluations, and its record on
//! disk, `cells/<id>/` with `cell.json` (config and results) and `policy.json` (the
//! trained policy), written whole or not at all.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::experiment::ExperimentError;
use super::plan::{Cell, Plan};
use super::ppo::TimeLimit;
use super::resume::{self, Saving};
use super::train::{
    CurvePoint, EVAL_SEED_OFFSET, FilteredInput, TrainConfig, evaluate, train_saving,
};
use crate::files::write_folder;
use crate::filter::Param;
use crate::provenance::{ResultFile, SCHEMA_VERSION};
use crate::runner::Condition;

/// The folder of the cell records under an experiment's folder.
pub const CELLS: &str = "cells";
/// A cell's record in its folder.
pub const CELL_FILE: &str = "cell.json";

/// What a cell's run took, apart from its results: wall time moves from run to run,
/// the results do not.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Wall-clock seconds of training.
    pub seconds: f64,
    /// Training throughput.
    pub env_steps_per_s: f64,
    /// Threads of the filter bank.
    pub threads: usize,
}

/// What a cell produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// The cell's id.
    pub id: String,
    /// Env steps trained.
    pub env_steps: u64,
    /// What GAE made of episodes cut by the time limit.
    pub time_limit: TimeLimit,
    /// The learning curve.
    pub curve: Vec<CurvePoint>,
    /// The final evaluation under the training condition: each held episode's team
    /// return, in the order they finished.
    pub eval_returns: Vec<f64>,
    /// The same policy acting on the filter's MAP input, on the same held episodes.
    pub on_filtered_returns: Vec<f64>,
    /// Wall time and threads.
    pub timing: Timing,
}

/// A cell's config as its record keeps it: the cell and the exact training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellConfig {
    /// The cell of the plan.
    pub cell: Cell,
    /// The training run it made.
    pub train: TrainConfig,
}

/// A cell record as read back from `cell.json`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct CellRecord {
    /// The layout's version.
    pub schema_version: u32,
    /// The cell and its run.
    pub config: CellConfig,
    /// Its results.
    #[serde(flatten)]
    pub result: CellResult,
}

impl CellRecord {
    /// The env, point, condition and seed of the record.
    pub fn cell(&self) -> &Cell {
        &self.config.cell
    }
}

/// PPO updates between two saves of a cell's training state.
pub const CELL_SAVE_EVERY: usize = 10;

/// The save folder of cell `id`'s training run under `dir` (a dot folder: no finished
/// cell).
pub fn save_dir(dir: &Path, id: &str) -> PathBuf {
    dir.join(CELLS).join(format!(".train-{id}"))
}

/// Trains `cell` of `plan` with its filter bank on `threads` threads, evaluates it,
/// and writes its folder under `dir/cells/` (replacing an unfinished attempt). The
/// training run saves its state every [`CELL_SAVE_EVERY`] updates, so a cell killed
/// midway goes on from its last save, to the same results bit for bit.
pub fn run_cell(
    plan: &Plan,
    cell: &Cell,
    threads: usize,
    dir: &Path,
) -> Result<CellResult, ExperimentError> {
    let cfg = plan.train_config(cell, threads)?;
    clear_attempts(&dir.join(CELLS), &cell.id).map_err(|source| ExperimentError::Write {
        dir: dir.join(CELLS),
        source,
    })?;
    let saving = Saving {
        dir: save_dir(dir, &cell.id),
        every: CELL_SAVE_EVERY,
    };
    let (mut agent, report) = train_saving(&cfg, Some(&saving))?;
    let on_filtered_returns = evaluate(
        &mut agent,
        &cfg.env,
        Condition::Filtered,
        cfg.noise,
        cfg.filter,
        FilteredInput::Map,
        cfg.eval_episodes,
        cfg.seed + EVAL_SEED_OFFSET,
        threads,
    )?;
    let result = CellResult {
        id: cell.id.clone(),
        env_steps: report.env_steps,
        time_limit: report.time_limit,
        curve: report.curve,
        eval_returns: report.eval_returns,
        on_filtered_returns,
        timing: Timing {
            seconds: report.seconds,
            env_steps_per_s: report.env_steps_per_s,
            threads,
        },
    };
    let mut checkpoint = agent.checkpoint(&report.env, &report.condition, report.env_steps);
    checkpoint.filtered_input = report.filtered_input;
    checkpoint.filter_variant = cfg.trained_variant();
    let config = CellConfig {
        cell: cell.clone(),
        train: cfg,
    };
    let files = [
        (CELL_FILE, ResultFile::new(&config, &result).to_json()),
        ("policy.json", serde_json::to_string(&checkpoint)),
    ];
    let files: Vec<(&str, String)> = files
        .into_iter()
        .map(|(name, text)| (name, text.unwrap_or_default()))
        .collect();
    write_folder(&dir.join(CELLS), &cell.id, &files).map_err(|source| ExperimentError::Write {
        dir: dir.join(CELLS).join(&cell.id),
        source,
    })?;
    resume::clear(&saving.dir)?;
    Ok(result)
}

/// Removes the temporary folders an interrupted attempt at `id` left in `cells`.
pub fn clear_attempts(cells: &Path, id: &str) -> std::io::Result<()> {
    let prefix = format!(".tmp-{id}-");
    let Ok(entries) = fs::read_dir(cells) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            fs::remove_dir_all(entry.path())?;
        }
    }
    Ok(())
}

/// The ids of the finished cells under `dir/cells/` (folders with a `cell.json`).
pub fn finished_ids(dir: &Path) -> Vec<String> {
    let Ok(entries) = fs::read_dir(dir.join(CELLS)) else {
        return Vec::new();
    };
    let mut ids: Vec<String> = entries
        .flatten()
        .filter(|e| e.path().join(CELL_FILE).is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| !name.starts_with('.'))
        .collect();
    ids.sort_unstable();
    ids
}

/// Reads a cell record, refusing another layout version.
pub fn read_record(path: &Path) -> Result<CellRecord, ExperimentError> {
    let text = fs::read_to_string(path).map_err(|e| ExperimentError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    parse_record(&text, path)
}

/// Parses a cell record's text (errors name `path` and the place), refusing another
/// layout version and a result that is not its cell's.
pub fn parse_record(text: &str, path: &Path) -> Result<CellRecord, ExperimentError> {
    let bad = |reason: String| ExperimentError::Read {
        path: path.to_path_buf(),
        reason,
    };
    let record: CellRecord = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    if record.schema_version != SCHEMA_VERSION {
        return Err(bad(format!(
            "schema version {}, this build reads {SCHEMA_VERSION}",
            record.schema_version
        )));
    }
    if record.result.id != record.config.cell.id {
        return Err(bad(format!(
            "the result's id '{}' is not the cell's '{}'",
            record.result.id, record.config.cell.id
        )));
    }
    Ok(record)
}

/// The record path of cell `id` under `dir`.
pub fn record_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(CELLS).join(id).join(CELL_FILE)
}

/// A point's label in tables and file names: `sigma=1, beta=0.25` (empty when nothing
/// is swept).
pub fn point_label(point: &[(Param, f64)]) -> String {
    point
        .iter()
        .map(|(p, v)| format!("{p}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_interrupted_attempt_is_cleared_and_is_no_finished_cell() {
        let dir = std::env::temp_dir().join(format!("pfmarl-cell-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cells = dir.join(CELLS);
        fs::create_dir_all(cells.join(".tmp-b-77")).unwrap();
        fs::write(cells.join(".tmp-b-77").join(CELL_FILE), "{}").unwrap();
        assert!(finished_ids(&dir).is_empty());
        clear_attempts(&cells, "b").unwrap();
        assert!(!cells.join(".tmp-b-77").exists());
        fs::remove_dir_all(&dir).unwrap();
    }
}
