//! `pfmarl experiment`: the paper's comparison in one command. For every env,
//! train under each observation condition with several seeds, then write one
//! table (mean final return over seeds, 95% interval) and one plot of learning
//! curves per env.

use std::path::PathBuf;

use serde::Serialize;
use thiserror::Error;

use super::ppo::PpoConfig;
use super::train::{EVAL_SEED_OFFSET, FilteredInput, TrainConfig, TrainReport, evaluate, train};
use crate::filter::{FilterConfig, NoiseModel};
use crate::harness::plots::plot_curves;
use crate::harness::stats::MeanCi;
use crate::runner::Condition;

/// One row of the comparison: a condition and, for filtered, what it hands the policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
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
    /// The output folder or a file in it cannot be written.
    #[error("cannot write to {}: {source}", dir.display())]
    Write {
        /// The output folder.
        dir: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
}

/// What to run.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentConfig {
    /// Env ids.
    pub envs: Vec<String>,
    /// Conditions (rows of the table).
    pub conditions: Vec<Arm>,
    /// Seeds per (env, condition): 0..seeds.
    pub seeds: u64,
    /// Env steps per run on LBF ids.
    pub steps: u64,
    /// Env steps per run on RWARE ids.
    pub rware_steps: u64,
    /// Observation noise sigma.
    pub sigma: f32,
    /// Envs per run.
    pub envs_per_run: usize,
    /// Filter-bank threads.
    pub threads: usize,
    /// Particles (filtered).
    pub particles: usize,
    /// The filter of the filtered condition: the paper's or the guided variant.
    pub variant: crate::filter::Variant,
    /// Held episodes of each final evaluation.
    pub eval_episodes: usize,
    /// Output folder.
    pub out: PathBuf,
}

/// One (env, condition) cell of the table.
#[derive(Clone, Debug, Serialize)]
pub struct Cell {
    /// Env id.
    pub env: String,
    /// Condition name.
    pub condition: String,
    /// Final returns, one per seed.
    pub final_returns: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// 95% interval over seeds.
    pub ci95: [f64; 2],
    /// Env steps trained per run.
    pub env_steps: u64,
    /// Mean training throughput.
    pub env_steps_per_s: f64,
    /// The same policies acting on the filter's MAP input (same held episodes), one
    /// per seed: what the filter is worth to a policy trained on this condition.
    pub on_filtered: Vec<f64>,
    /// Their mean and 95% interval over seeds.
    pub on_filtered_mean: f64,
    /// The interval.
    pub on_filtered_ci95: [f64; 2],
}

/// Runs everything; returns the Markdown table (also written to `experiment.md`).
pub fn run(cfg: &ExperimentConfig, progress: &dyn Fn(&str)) -> Result<String, ExperimentError> {
    let write_error = |source| ExperimentError::Write {
        dir: cfg.out.clone(),
        source,
    };
    std::fs::create_dir_all(&cfg.out).map_err(write_error)?;
    let mut cells = Vec::new();
    for env in &cfg.envs {
        let mut curves = Vec::new();
        for &arm in &cfg.conditions {
            let condition = arm.condition;
            let mut reports: Vec<TrainReport> = Vec::new();
            let mut on_filtered = Vec::new();
            for seed in 0..cfg.seeds {
                progress(&format!("{env} / {} / seed {seed}", arm.label()));
                let filter = FilterConfig {
                    particles: cfg.particles,
                    variant: cfg.variant,
                    ..FilterConfig::default()
                };
                let noise = NoiseModel::gaussian(cfg.sigma);
                let (mut agent, report) = train(&TrainConfig {
                    env: env.clone(),
                    condition,
                    filtered_input: arm.input,
                    noise,
                    steps: if crate::testbed::family_of(env) == Ok(crate::testbed::Family::Rware) {
                        cfg.rware_steps
                    } else {
                        cfg.steps
                    },
                    envs: cfg.envs_per_run,
                    seed,
                    threads: cfg.threads,
                    filter,
                    ppo: PpoConfig::default(),
                    eval_episodes: cfg.eval_episodes,
                    progress: false,
                })?;
                // The trained policy on the filter's input, on its final evaluation's episodes.
                let filtered = evaluate(
                    &mut agent,
                    env,
                    Condition::Filtered,
                    noise,
                    filter,
                    FilteredInput::Map,
                    cfg.eval_episodes,
                    seed + EVAL_SEED_OFFSET,
                    cfg.threads,
                )
                .map(|returns| MeanCi::of(&returns))?;
                on_filtered.push(filtered.mean);
                reports.push(report);
            }
            let finals: Vec<f64> = reports.iter().map(|r| r.final_return).collect();
            let summary = MeanCi::of(&finals);
            // The mean curve over seeds (every seed has the same x values).
            let points: Vec<(f64, f64)> = (0..reports[0].curve.len())
                .filter_map(|k| {
                    let ys: Vec<f64> = reports
                        .iter()
                        .map(|r| r.curve[k].mean_return)
                        .filter(|v| v.is_finite())
                        .collect();
                    (!ys.is_empty()).then(|| {
                        (
                            reports[0].curve[k].env_steps as f64,
                            ys.iter().sum::<f64>() / ys.len() as f64,
                        )
                    })
                })
                .collect();
            curves.push((condition, arm.label(), points));
            let on = MeanCi::of(&on_filtered);
            cells.push(Cell {
                on_filtered,
                on_filtered_mean: on.mean,
                on_filtered_ci95: on.ci95,
                env_steps: reports[0].env_steps,
                env: env.clone(),
                condition: arm.label(),
                final_returns: finals,
                mean: summary.mean,
                ci95: summary.ci95,
                env_steps_per_s: reports.iter().map(|r| r.env_steps_per_s).sum::<f64>()
                    / reports.len() as f64,
            });
        }
        let stem = cfg.out.join(format!("curves_{env}"));
        if let Err(e) = plot_curves(
            &stem,
            &format!("{env}: PPO learning curves, sigma {}", cfg.sigma),
            &curves,
        ) {
            eprintln!("warning: plot not written: {e}");
        }
    }
    let mut md = String::from(
        "| env | condition | mean final return | 95% CI (seeds) | per seed | train env steps/s | acting on filtered (MAP) | 95% CI |\n|---|---|---|---|---|---|---|---|\n",
    );
    for c in &cells {
        let per: Vec<String> = c.final_returns.iter().map(|v| format!("{v:.3}")).collect();
        md.push_str(&format!(
            "| {} | {} | {:.3} | [{:.3}, {:.3}] | {} | {:.0} | {:.3} | [{:.3}, {:.3}] |\n",
            c.env,
            c.condition,
            c.mean,
            c.ci95[0],
            c.ci95[1],
            per.join(", "),
            c.env_steps_per_s,
            c.on_filtered_mean,
            c.on_filtered_ci95[0],
            c.on_filtered_ci95[1],
        ));
    }
    std::fs::write(cfg.out.join("experiment.md"), &md).map_err(write_error)?;
    std::fs::write(
        cfg.out.join("experiment.json"),
        crate::provenance::ResultFile::new(cfg, &serde_json::json!({ "cells": &cells }))
            .to_json()
            .unwrap_or_default(),
    )
    .map_err(write_error)?;
    Ok(md)
}
