//! Episodes under the observation conditions, on the same env seeds, and the metrics.

use super::quality::{Quality, StateMatch};
pub use super::report::{ConditionResult, EstimationStats, EvalConfig, EvalError, EvalReport};
use super::report::{
    Outcome, POLICY_SALT, check_budget, checked_filter, condition_result, end_step, episode_lock,
    progress_bar, run_conditions,
};
use crate::envs::lbf::heuristics::LbfView;
use crate::envs::lbf::{LbfModel, LbfSpec, LbfState, lbf_obs_layout, parse_lbf_id};
use crate::filter::FilterConfig;
use crate::policy::{BoxedLbfPolicy, LbfHeuristicPolicy};
pub use crate::runner::{Condition, EstimateKind, MaskSource};
use crate::testbed::{Family, Lbf, family_of};

/// Per-episode state of one condition beside the lock step (one env per episode).
struct Episode {
    agents: Vec<BoxedLbfPolicy>,
    done: bool,
    team_return: f64,
    steps: u64,
    foods_at_reset: usize,
}

/// Everything [`run`] checks before it runs an episode (the env id, the noise, the
/// filter, the counts, the policies, and the threads and memory the run would take),
/// so that a sweep can refuse a bad point before its first point runs.
pub fn check(cfg: &EvalConfig) -> Result<(), EvalError> {
    if is_rware(cfg)? {
        return super::eval_rware::checked(cfg).map(|_| ());
    }
    checked(cfg).map(|_| ())
}

/// Runs every condition of `cfg` and summarises it.
pub fn run(cfg: &EvalConfig) -> Result<EvalReport, EvalError> {
    if is_rware(cfg)? {
        return super::eval_rware::run(cfg);
    }
    let (spec, filter) = checked(cfg)?;
    let policies = cfg.policies.iter().map(|k| k.to_string()).collect();
    run_conditions(cfg, &filter, policies, |condition| {
        run_condition(cfg, &spec, filter, condition)
    })
}

fn is_rware(cfg: &EvalConfig) -> Result<bool, EvalError> {
    let family = family_of(&cfg.env).map_err(|e| EvalError::Input(e.to_string()))?;
    Ok(family == Family::Rware)
}

/// [`check`] on an LBF config: its spec, and the filter to run.
fn checked(cfg: &EvalConfig) -> Result<(LbfSpec, FilterConfig), EvalError> {
    let input = |e: String| EvalError::Input(e);
    let spec = parse_lbf_id(&cfg.env)
        .map_err(|e| input(e.to_string()))?
        .validate()
        .map_err(|e| input(e.to_string()))?;
    let filter = checked_filter(cfg, &lbf_obs_layout(&spec))?;
    if cfg.policies.is_empty() {
        return Err(input("give at least one policy (H1, H2, H3 or H4)".into()));
    }
    check_budget(
        cfg,
        &filter,
        4096 + 8 * spec.rows() * spec.cols() + 16 * spec.players() * spec.vector_obs_len(),
        || LbfModel::new(spec.clone()),
    )?;
    Ok((spec, filter))
}

fn run_condition(
    cfg: &EvalConfig,
    spec: &LbfSpec,
    filter: FilterConfig,
    condition: Condition,
) -> Result<ConditionResult, EvalError> {
    let n = spec.players();
    let len = spec.vector_obs_len();
    let step_cap = spec.config().max_episode_steps.min(10_000);
    let mut lock = episode_lock(Lbf::from_spec(spec.clone()), cfg);
    let mut episodes: Vec<Episode> = (0..cfg.episodes)
        .map(|e| Episode {
            agents: (0..n)
                .map(|i| {
                    let kind = cfg.policies[i % cfg.policies.len()];
                    let policy = LbfHeuristicPolicy::new(
                        kind,
                        spec,
                        cfg.seed ^ POLICY_SALT,
                        (e * n + i) as u64,
                    );
                    Box::new(policy) as BoxedLbfPolicy
                })
                .collect(),
            done: false,
            team_return: 0.0,
            steps: 0,
            foods_at_reset: lock.env(e).food().count(),
        })
        .collect();
    if condition == Condition::Filtered {
        let model = LbfModel::new(spec.clone()).map_err(|e| EvalError::Input(e.to_string()))?;
        lock.start_filters(model, filter, cfg.threads, None)
            .map_err(|e| EvalError::Input(e.to_string()))?;
    }
    let bar = progress_bar(cfg.progress, step_cap, condition);
    let mut quality = Quality::default();
    let mut joint_obs = vec![0.0f32; n * len];
    let mut view = LbfView::default();
    let mut picks = vec![0usize; cfg.episodes * n];
    let mut rewards = vec![0.0f32; n];
    let mut idle = vec![false; cfg.episodes];
    let mut step = 0usize;
    while episodes.iter().any(|ep| !ep.done) {
        for (e, ep) in episodes.iter_mut().enumerate() {
            if ep.done {
                continue;
            }
            let estimate = lock.input(condition, cfg.estimate, e, &mut joint_obs);
            if let Some(est) = &estimate {
                let truth = lock.env(e).state();
                quality.state(step, state_match(est, &truth), position_errors(est, &truth));
            }
            for i in 0..n {
                let policy_obs = &joint_obs[i * len..(i + 1) * len];
                if matches!(condition, Condition::Filtered | Condition::Rounded) {
                    quality.observation(policy_obs == &lock.clean(e)[i * len..(i + 1) * len]);
                }
                let valid = match cfg.mask {
                    MaskSource::Env => lock.env(e).valid_actions(i),
                    MaskSource::Observed => {
                        view.fill_from_vector_obs(policy_obs, spec);
                        view.action_mask(spec)
                    }
                };
                picks[e * n + i] = ep.agents[i].act(policy_obs, valid) as usize;
            }
        }
        for (e, ep) in episodes.iter_mut().enumerate() {
            if ep.done {
                continue;
            }
            let (team, end) = lock
                .step_env(e, &picks[e * n..(e + 1) * n], &mut rewards)
                .map_err(|err| EvalError::Input(err.to_string()))?;
            ep.team_return += team;
            ep.steps += 1;
            ep.done = end.done() || ep.steps >= step_cap;
            lock.observe(e);
        }
        step += 1;
        let done = episodes.iter().map(|ep| ep.done);
        end_step(&mut lock, done, (&picks, &mut idle), step, &bar)?;
    }
    bar.finish_and_clear();
    let estimation = match condition {
        Condition::Filtered => Some(quality.finish(true)),
        Condition::Rounded => Some(quality.finish(false)),
        _ => None,
    };
    let outcomes: Vec<Outcome> = episodes
        .iter()
        .enumerate()
        .map(|(e, ep)| Outcome {
            team_return: ep.team_return,
            steps: ep.steps,
            collected: ep.foods_at_reset - lock.env(e).food().count(),
        })
        .collect();
    Ok(condition_result(&outcomes, estimation))
}

/// What an LBF estimate got right (agents: cells; objects: food cells and levels).
fn state_match(est: &LbfState, truth: &LbfState) -> StateMatch {
    let agents = est.positions == truth.positions;
    let objects = est.food == truth.food;
    StateMatch {
        agents,
        objects,
        whole: agents && objects && est.levels == truth.levels,
    }
}

/// Each agent's (row, column) error in cells.
fn position_errors<'a>(
    est: &'a LbfState,
    truth: &'a LbfState,
) -> impl Iterator<Item = (f64, f64)> + 'a {
    est.positions
        .iter()
        .zip(&truth.positions)
        .map(|(a, b)| (a.row as f64 - b.row as f64, a.col as f64 - b.col as f64))
}
