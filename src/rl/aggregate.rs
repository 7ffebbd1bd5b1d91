//! `pfmarl aggregate`: the finished cells of one or several experiment folders (one
//! process, shards, Ray tasks) merged into the experiment's table (`experiment.md`),
//! its result file (`experiment.json`), tidy CSV (`cells.csv`, a row per cell;
//! `episodes.csv`, a row per held episode) and the learning-curve plots.
//!
//! Everything but the `timing` fields depends on the plan and the cells' results
//! alone, in the plan's order, so any split of the cells aggregates to the same
//! numbers, bit for bit.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::cell::{CellRecord, Timing, finished_ids, point_label, read_record, record_path};
use super::experiment::{ExperimentError, PLAN_FILE, read_plan};
use super::plan::Plan;
use crate::files::write_file;
use crate::filter::Param;
use crate::harness::plots::plot_curves;
use crate::harness::stats::MeanCi;
use crate::provenance::ResultFile;

/// One row of the table: an env, a point of the sweep and a condition, over seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Row {
    /// The env id.
    pub env: String,
    /// The swept parameters' values.
    pub point: Vec<(Param, f64)>,
    /// The condition's label.
    pub condition: String,
    /// The cells' ids, one per seed.
    pub cells: Vec<String>,
    /// Env steps trained per run.
    pub env_steps: u64,
    /// Each seed's final return (the mean over its held episodes).
    pub final_returns: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Their 95% interval over seeds.
    pub ci95: [f64; 2],
    /// Each seed's policy acting on the filter's MAP input, same held episodes.
    pub on_filtered: Vec<f64>,
    /// Their mean.
    pub on_filtered_mean: f64,
    /// Their 95% interval.
    pub on_filtered_ci95: [f64; 2],
    /// The learning curve, mean over seeds: `[env steps, mean return]` where some seed
    /// finished episodes.
    pub curve: Vec<[f64; 2]>,
}

/// The aggregate of an experiment.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Aggregate {
    /// The rows, in the plan's order (env, point, condition).
    pub rows: Vec<Row>,
    /// Per cell: wall time, throughput and threads, which vary from run to run.
    pub timing: BTreeMap<String, Timing>,
}

/// The finished cells of `plan` found under `dirs` (each cell once; a cell found twice
/// must have the same results).
fn collect(plan: &Plan, dirs: &[PathBuf]) -> Result<BTreeMap<String, CellRecord>, ExperimentError> {
    let mut found: BTreeMap<String, (PathBuf, CellRecord)> = BTreeMap::new();
    let ids: Vec<String> = plan.cells().into_iter().map(|c| c.id).collect();
    for dir in dirs {
        for id in finished_ids(dir) {
            let path = record_path(dir, &id);
            if !ids.contains(&id) {
                return Err(ExperimentError::Read {
                    path,
                    reason: "a cell that is not in the plan".into(),
                });
            }
            let record = read_record(&path)?;
            if let Some((first, earlier)) = found.get(&id) {
                let same = |r: &CellRecord| {
                    let mut r = r.result.clone();
                    r.timing = Timing {
                        seconds: 0.0,
                        env_steps_per_s: 0.0,
                        threads: 0,
                    };
                    serde_json::to_string(&r).unwrap_or_default()
                };
                if same(earlier) != same(&record) {
                    return Err(ExperimentError::Conflict {
                        id,
                        a: first.clone(),
                        b: path,
                    });
                }
                continue;
            }
            found.insert(id, (path, record));
        }
    }
    let missing: Vec<&String> = ids.iter().filter(|id| !found.contains_key(*id)).collect();
    if let Some(first) = missing.first() {
        return Err(ExperimentError::Missing {
            missing: missing.len(),
            total: ids.len(),
            first: (*first).clone(),
        });
    }
    Ok(found.into_iter().map(|(id, (_, r))| (id, r)).collect())
}

/// The mean of `v` in order (the same sum whichever process made the values).
fn mean_of(v: &[f64]) -> f64 {
    MeanCi::of(v).mean
}

/// Merges the cells under `dirs` (which must hold the same plan) into `out`: writes
/// `experiment.md`, `experiment.json`, `cells.csv`, `episodes.csv` and
/// `curves_<env>[_<point>].{png,svg}`; returns the aggregate and the Markdown table.
pub fn aggregate(dirs: &[PathBuf], out: &Path) -> Result<(Aggregate, String), ExperimentError> {
    let Some(first) = dirs.first() else {
        return Err(ExperimentError::Read {
            path: PathBuf::from("."),
            reason: "no experiment folder given".into(),
        });
    };
    let plan = read_plan(&first.join(PLAN_FILE))?;
    for dir in &dirs[1..] {
        let other = read_plan(&dir.join(PLAN_FILE))?;
        if other != plan {
            return Err(ExperimentError::Read {
                path: dir.join(PLAN_FILE),
                reason: format!("not the plan of {}", first.join(PLAN_FILE).display()),
            });
        }
    }
    let records = collect(&plan, dirs)?;
    let cells = plan.cells();
    let mut rows: Vec<Row> = Vec::new();
    for cell in &cells {
        let record = &records[&cell.id];
        let label = cell.condition.label();
        let start_new = rows
            .last()
            .is_none_or(|r| r.env != cell.env || r.point != cell.point || r.condition != label);
        if start_new {
            rows.push(Row {
                env: cell.env.clone(),
                point: cell.point.clone(),
                condition: label,
                cells: Vec::new(),
                env_steps: record.result.env_steps,
                final_returns: Vec::new(),
                mean: 0.0,
                ci95: [0.0; 2],
                on_filtered: Vec::new(),
                on_filtered_mean: 0.0,
                on_filtered_ci95: [0.0; 2],
                curve: Vec::new(),
            });
        }
        let row = rows.last_mut().expect("a row was pushed");
        row.cells.push(cell.id.clone());
        row.final_returns.push(mean_of(&record.result.eval_returns));
        row.on_filtered
            .push(mean_of(&record.result.on_filtered_returns));
    }
    for row in &mut rows {
        let (f, o) = (MeanCi::of(&row.final_returns), MeanCi::of(&row.on_filtered));
        (row.mean, row.ci95) = (f.mean, f.ci95);
        (row.on_filtered_mean, row.on_filtered_ci95) = (o.mean, o.ci95);
        let curves: Vec<&CellRecord> = row.cells.iter().map(|id| &records[id]).collect();
        let points = curves
            .iter()
            .map(|r| r.result.curve.len())
            .min()
            .unwrap_or(0);
        row.curve = (0..points)
            .filter_map(|k| {
                let ys: Vec<f64> = curves
                    .iter()
                    .map(|r| r.result.curve[k].mean_return)
                    .filter(|v| v.is_finite())
                    .collect();
                (!ys.is_empty()).then(|| [curves[0].result.curve[k].env_steps as f64, mean_of(&ys)])
            })
            .collect();
    }
    let timing = records
        .iter()
        .map(|(id, r)| (id.clone(), r.result.timing.clone()))
        .collect();
    let agg = Aggregate { rows, timing };
    let md = markdown(&plan, &agg);
    let write = |name: &str, text: &str| {
        write_file(&out.join(name), text).map_err(|source| ExperimentError::Write {
            dir: out.to_path_buf(),
            source,
        })
    };
    std::fs::create_dir_all(out).map_err(|source| ExperimentError::Write {
        dir: out.to_path_buf(),
        source,
    })?;
    write("experiment.md", &md)?;
    write(
        "experiment.json",
        &ResultFile::new(&plan, &agg).to_json().unwrap_or_default(),
    )?;
    write("cells.csv", &cells_csv(&plan, &records))?;
    write("episodes.csv", &episodes_csv(&plan, &records))?;
    plot(&plan, &agg, out);
    Ok((agg, md))
}

/// The table: one line per row, throughput from the timing.
fn markdown(plan: &Plan, agg: &Aggregate) -> String {
    let swept = !plan.sweep.is_empty();
    let mut md = String::from(if swept {
        "| env | point | condition | mean final return | 95% CI (seeds) | per seed | train env steps/s | acting on filtered (MAP) | 95% CI |\n|---|---|---|---|---|---|---|---|---|\n"
    } else {
        "| env | condition | mean final return | 95% CI (seeds) | per seed | train env steps/s | acting on filtered (MAP) | 95% CI |\n|---|---|---|---|---|---|---|---|\n"
    });
    for r in &agg.rows {
        let per: Vec<String> = r.final_returns.iter().map(|v| format!("{v:.3}")).collect();
        let speeds: Vec<f64> = r
            .cells
            .iter()
            .map(|id| agg.timing[id].env_steps_per_s)
            .collect();
        let point = if swept {
            format!(" {} |", point_label(&r.point))
        } else {
            String::new()
        };
        md.push_str(&format!(
            "| {} |{point} {} | {:.3} | [{:.3}, {:.3}] | {} | {:.0} | {:.3} | [{:.3}, {:.3}] |\n",
            r.env,
            r.condition,
            r.mean,
            r.ci95[0],
            r.ci95[1],
            per.join(", "),
            mean_of(&speeds),
            r.on_filtered_mean,
            r.on_filtered_ci95[0],
            r.on_filtered_ci95[1],
        ));
    }
    md
}

/// The swept parameters' columns of a CSV row.
fn point_columns(plan: &Plan, record: &CellRecord) -> String {
    plan.sweep
        .iter()
        .map(|a| {
            let v = record.cell().point.iter().find(|(p, _)| *p == a.param);
            format!(",{}", v.map_or(f64::NAN, |(_, v)| *v))
        })
        .collect()
}

/// `cells.csv`: a row per cell, in the plan's order.
fn cells_csv(plan: &Plan, records: &BTreeMap<String, CellRecord>) -> String {
    let params: String = plan.sweep.iter().map(|a| format!(",{}", a.param)).collect();
    let mut csv = format!(
        "cell,index,env{params},condition,seed,env_steps,final_return,on_filtered_return,seconds,env_steps_per_s,threads\n"
    );
    for cell in plan.cells() {
        let r = &records[&cell.id];
        csv.push_str(&format!(
            "{},{},{}{},{},{},{},{},{},{},{},{}\n",
            cell.id,
            cell.index,
            cell.env,
            point_columns(plan, r),
            cell.condition.label(),
            cell.seed,
            r.result.env_steps,
            mean_of(&r.result.eval_returns),
            mean_of(&r.result.on_filtered_returns),
            r.result.timing.seconds,
            r.result.timing.env_steps_per_s,
            r.result.timing.threads,
        ));
    }
    csv
}

/// `episodes.csv`: a row per held episode of each cell and input (`own`: the training
/// condition; `filtered`: the filter's MAP input).
fn episodes_csv(plan: &Plan, records: &BTreeMap<String, CellRecord>) -> String {
    let params: String = plan.sweep.iter().map(|a| format!(",{}", a.param)).collect();
    let mut csv = format!("cell,env{params},condition,seed,input,episode,return\n");
    for cell in plan.cells() {
        let r = &records[&cell.id];
        let point = point_columns(plan, r);
        for (input, returns) in [
            ("own", &r.result.eval_returns),
            ("filtered", &r.result.on_filtered_returns),
        ] {
            for (k, v) in returns.iter().enumerate() {
                csv.push_str(&format!(
                    "{},{}{point},{},{},{input},{k},{v}\n",
                    cell.id,
                    cell.env,
                    cell.condition.label(),
                    cell.seed
                ));
            }
        }
    }
    csv
}

/// One plot of learning curves per env and point (a failed plot is a warning: the
/// numbers are written).
fn plot(plan: &Plan, agg: &Aggregate, out: &Path) {
    for env in &plan.envs {
        for point in plan.points() {
            let rows: Vec<&Row> = agg
                .rows
                .iter()
                .filter(|r| &r.env == env && r.point == point)
                .collect();
            let curves: Vec<_> = rows
                .iter()
                .filter_map(|r| {
                    let arm: super::experiment::Arm = r.condition.parse().ok()?;
                    let pts = r.curve.iter().map(|p| (p[0], p[1])).collect();
                    Some((arm.condition, r.condition.clone(), pts))
                })
                .collect();
            let suffix: String = point.iter().map(|(p, v)| format!("_{p}={v}")).collect();
            let stem = out.join(format!("curves_{env}{suffix}"));
            let at = if point.is_empty() {
                format!("sigma {}", plan.noise.sigma)
            } else {
                point_label(&point)
            };
            if let Err(e) =
                plot_curves(&stem, &format!("{env}: PPO learning curves, {at}"), &curves)
            {
                eprintln!("warning: plot not written: {e}");
            }
        }
    }
}
