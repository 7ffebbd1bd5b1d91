//! What an evaluation takes and gives (its config, errors and report), and what the
//! LBF and RWARE evaluations share: the budget check before any episode runs and the
//! streams' salts.

use super::stats::MeanCi;
use crate::envs::lbf::heuristics::HeuristicKind;
use crate::filter::{FilterBank, FilterConfig};
use crate::filter::{NoiseModel, ObsLayout};
use crate::rng::stream;
use crate::runner::{Condition, EstimateKind, LockStep, MaskSource};
use crate::testbed::TestBed;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::collections::BTreeMap;
use thiserror::Error;

/// One evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalConfig {
    /// An LBF id, or an RWARE id (`rware-...`).
    pub env: String,
    /// LBF heuristics assigned to agents in turn (agent i plays `policies[i % len]`);
    /// RWARE agents always play pfmarl's warehouse heuristic (any but the default `[H1]`
    /// is refused there).
    pub policies: Vec<HeuristicKind>,
    /// The observation noise.
    pub noise: NoiseModel,
    /// The filter (its `seed` is replaced by the evaluation seed).
    pub filter: FilterConfig,
    /// The estimate of the filtered condition.
    pub estimate: EstimateKind,
    /// Episodes per condition.
    pub episodes: usize,
    /// Seed: episode e resets with `seed + e`; noise, policies and filters derive from it.
    pub seed: u64,
    /// Threads of the filter bank.
    pub threads: usize,
    /// The conditions to run.
    pub conditions: Vec<Condition>,
    /// Where the heuristics' valid-action masks come from.
    pub mask: MaskSource,
    /// Show a progress bar on stderr (hidden anyway when stderr is not a terminal).
    #[serde(skip)]
    pub progress: bool,
}

/// An evaluation that cannot run, and what to change.
#[derive(Debug, Error)]
pub enum EvalError {
    /// A bad argument.
    #[error("{0}")]
    Input(String),
}

/// How well an estimate (or a rounded observation) matched the truth, per step.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EstimationStats {
    /// Fraction of steps whose estimated state equals the true one (positions, levels, food).
    pub state_exact_rate: Option<f64>,
    /// Fraction of steps with every agent position right.
    pub agent_position_exact_rate: Option<f64>,
    /// Fraction of steps with the food (positions and levels) right; RWARE: the
    /// request queue (as a set) and every shelf cell right.
    pub food_exact_rate: Option<f64>,
    /// Mean Euclidean error of the agent positions, in cells.
    pub mean_position_error: Option<f64>,
    /// Fraction of agent observations handed to the policy that equal the clean observation.
    pub observation_exact_rate: f64,
    /// `state_exact_rate` by step index (step 0 = the estimate at reset).
    pub state_exact_by_step: Vec<f64>,
}

/// The figures of one condition.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConditionResult {
    /// Mean team return (sum over agents).
    pub mean_return: f64,
    /// Its 95% interval.
    pub ci95: [f64; 2],
    /// Mean episode length.
    pub mean_length: f64,
    /// Mean foods collected (LBF) or shelves delivered (RWARE) per episode.
    pub mean_foods: f64,
    /// Estimation quality (filtered and rounded only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub estimation: Option<EstimationStats>,
    /// Each episode's team return, episode by episode (episode k reset with seed + k).
    pub episode_returns: Vec<f64>,
}

/// The result of [`super::run`], as `results.json` holds it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// The env id.
    pub env: String,
    /// Episodes per condition.
    pub episodes: usize,
    /// The seed.
    pub seed: u64,
    /// The policies, agent by agent in turn.
    pub policies: Vec<String>,
    /// Noise sigma.
    pub noise_sigma: f32,
    /// Particles per filter.
    pub particles: usize,
    /// The filter: `paper` or `guided`.
    pub variant: String,
    /// Filter alpha.
    pub alpha: f32,
    /// Filter beta.
    pub beta: f32,
    /// The filtered condition's estimate.
    pub estimate: EstimateKind,
    /// Where the valid-action masks came from.
    pub mask: MaskSource,
    /// One entry per condition name.
    pub conditions: BTreeMap<String, ConditionResult>,
}

/// Refuses, before any episode runs, an evaluation that cannot fit the machine: its
/// threads, every episode of a condition at once in lock step (env, agents and
/// observation buffers, `per_episode` bytes at most each), and for the filtered
/// condition one filter per episode.
pub(super) fn check_budget<M: crate::filter::Model, E: std::fmt::Display>(
    cfg: &EvalConfig,
    filter: &FilterConfig,
    per_episode: usize,
    model: impl FnOnce() -> Result<M, E>,
) -> Result<(), EvalError> {
    let input = |e: String| EvalError::Input(e);
    let budget = crate::budget::Budget::of_machine();
    budget
        .check_threads(cfg.threads, "--threads")
        .map_err(|e| input(e.to_string()))?;
    budget
        .check_memory(
            (cfg.episodes as u64).saturating_mul(per_episode as u64),
            &format!("{} episodes in lock step", cfg.episodes),
            "--episodes",
        )
        .map_err(|e| input(e.to_string()))?;
    if cfg.conditions.contains(&Condition::Filtered) {
        FilterBank::check_fits(
            &model().map_err(|e| input(e.to_string()))?,
            filter,
            cfg.episodes,
            cfg.threads,
            &budget,
            "--particles or --episodes",
        )
        .map_err(|e| input(e.to_string()))?;
    }
    Ok(())
}

/// The checks every evaluation makes before its family's own (the noise on
/// observations of `layout`, the filter, the counts); returns the filter to run, its
/// seed the evaluation's.
pub(super) fn checked_filter(
    cfg: &EvalConfig,
    layout: &ObsLayout,
) -> Result<FilterConfig, EvalError> {
    let input = |e: String| EvalError::Input(e);
    cfg.noise
        .validate_for(layout)
        .map_err(|e| input(e.to_string()))?;
    let filter = FilterConfig {
        seed: cfg.seed,
        ..cfg.filter
    };
    filter.validate().map_err(|e| input(e.to_string()))?;
    if cfg.episodes == 0 {
        return Err(input("--episodes must be at least 1".into()));
    }
    if cfg.threads == 0 {
        return Err(input("--threads must be at least 1".into()));
    }
    Ok(filter)
}

/// Runs every condition of `cfg` in turn with `run_condition` and reports them.
pub(super) fn run_conditions(
    cfg: &EvalConfig,
    filter: &FilterConfig,
    policies: Vec<String>,
    mut run_condition: impl FnMut(Condition) -> Result<ConditionResult, EvalError>,
) -> Result<EvalReport, EvalError> {
    let mut conditions = BTreeMap::new();
    for &condition in &cfg.conditions {
        conditions.insert(condition.name().to_string(), run_condition(condition)?);
    }
    Ok(EvalReport {
        env: cfg.env.clone(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        policies,
        noise_sigma: cfg.noise.sigma,
        particles: filter.particles,
        variant: filter.variant.name().into(),
        alpha: filter.alpha,
        beta: filter.beta,
        estimate: cfg.estimate,
        mask: cfg.mask,
        conditions,
    })
}

/// The end of one lock step, once every running episode has stepped: the running
/// episodes' filters update (a finished episode's is no longer read, and is left
/// idle), and the bar moves to `step` (the steps taken).
pub(super) fn end_step<B: TestBed>(
    lock: &mut LockStep<B>,
    done: impl Iterator<Item = bool>,
    (picks, idle): (&[usize], &mut [bool]),
    step: usize,
    bar: &ProgressBar,
) -> Result<(), EvalError> {
    let mut running = 0;
    for (flag, done) in idle.iter_mut().zip(done) {
        *flag = done;
        running += usize::from(!done);
    }
    lock.update_filters(picks, idle)
        .map_err(|err| EvalError::Input(err.to_string()))?;
    bar.set_position(step as u64);
    bar.set_message(format!("{running} running"));
    Ok(())
}

/// What one episode of a condition ended with.
pub(super) struct Outcome {
    /// The team return (sum over agents).
    pub team_return: f64,
    /// Steps taken.
    pub steps: u64,
    /// Foods collected (LBF) or shelves delivered (RWARE).
    pub collected: usize,
}

/// One condition's figures from its episodes' outcomes, in episode order.
pub(super) fn condition_result(
    episodes: &[Outcome],
    estimation: Option<EstimationStats>,
) -> ConditionResult {
    let returns: Vec<f64> = episodes.iter().map(|e| e.team_return).collect();
    let summary = MeanCi::of(&returns);
    let mean = |f: fn(&Outcome) -> f64| episodes.iter().map(f).sum::<f64>() / episodes.len() as f64;
    ConditionResult {
        mean_return: summary.mean,
        ci95: summary.ci95,
        mean_length: mean(|e| e.steps as f64),
        mean_foods: mean(|e| e.collected as f64),
        estimation,
        episode_returns: returns,
    }
}

/// Stream salts: the noise and the policies' fallback are the same in every condition.
pub(super) const NOISE_SALT: u64 = 0x4E01_5E00;
pub(super) const POLICY_SALT: u64 = 0x9011_C700;

/// The report as a Markdown table, one row per condition (the tables of docs/results.md).
impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let report = self;
        let mut out = String::new();
        if crate::testbed::family_of(&report.env) == Ok(crate::testbed::Family::Rware) {
            out.push_str("| condition | mean return | 95% CI | deliveries | length | state exact | agents exact | shelves+queue exact | pos. error | obs exact |\n");
        } else {
            out.push_str("| condition | mean return | 95% CI | foods | length | state exact | agents exact | food exact | pos. error | obs exact |\n");
        }
        out.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for c in Condition::ALL {
            let Some(r) = report.conditions.get(c.name()) else {
                continue;
            };
            let pct = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
            let est = r.estimation.as_ref();
            out.push_str(&format!(
                "| {} | {:.3} | [{:.3}, {:.3}] | {:.2} | {:.1} | {} | {} | {} | {} | {} |\n",
                c.name(),
                r.mean_return,
                r.ci95[0],
                r.ci95[1],
                r.mean_foods,
                r.mean_length,
                pct(est.and_then(|e| e.state_exact_rate)),
                pct(est.and_then(|e| e.agent_position_exact_rate)),
                pct(est.and_then(|e| e.food_exact_rate)),
                est.and_then(|e| e.mean_position_error)
                    .map_or("-".to_string(), |x| format!("{x:.2}")),
                pct(est.map(|e| e.observation_exact_rate)),
            ));
        }
        f.write_str(&out)
    }
}

/// The progress bar of one condition's episodes (hidden unless `shown`).
pub(super) fn progress_bar(shown: bool, steps: u64, condition: Condition) -> ProgressBar {
    let bar = if shown {
        ProgressBar::new(steps)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix:>8} {bar:30} step {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(condition.name());
    bar
}

/// The lock step of one condition's episodes: env e starts from seed `seed + e` with
/// noise stream `(seed ^ NOISE_SALT, e)`, the same for every condition, so the
/// conditions see the same episodes and the same noise.
pub(super) fn episode_lock<B: TestBed>(bed: B, cfg: &EvalConfig) -> LockStep<B> {
    let envs = (0..cfg.episodes)
        .map(|e| bed.make_env(cfg.seed + e as u64))
        .collect();
    let rngs = (0..cfg.episodes)
        .map(|e| stream(cfg.seed ^ NOISE_SALT, e as u64))
        .collect();
    LockStep::new(bed, cfg.noise, envs, rngs)
}
