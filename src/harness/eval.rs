//! Episodes under the observation conditions, on the same env seeds, and the metrics.

pub use super::report::{ConditionResult, EstimationStats, EvalConfig, EvalError, EvalReport};
use super::report::{POLICY_SALT, check_budget, episode_lock, progress_bar};
use super::stats::MeanCi;
use crate::envs::lbf::heuristics::LbfView;
use crate::envs::lbf::{LbfModel, LbfSpec, LbfState, parse_lbf_id};
use crate::filter::FilterConfig;
use crate::policy::{BoxedLbfPolicy, LbfHeuristicPolicy};
pub use crate::runner::{Condition, EstimateKind, MaskSource};
use crate::testbed::{Family, Lbf, family_of};
use std::collections::BTreeMap;

/// Per-episode state of one condition beside the lock step (one env per episode).
struct Episode {
    agents: Vec<BoxedLbfPolicy>,
    done: bool,
    team_return: f64,
    steps: u64,
    foods_at_reset: usize,
}

/// Runs every condition of `cfg` and summarises it.
pub fn run(cfg: &EvalConfig) -> Result<EvalReport, EvalError> {
    let input = |e: String| EvalError::Input(e);
    if family_of(&cfg.env).map_err(|e| input(e.to_string()))? == Family::Rware {
        return super::eval_rware::run(cfg);
    }
    let spec = parse_lbf_id(&cfg.env)
        .map_err(|e| input(e.to_string()))?
        .validate()
        .map_err(|e| input(e.to_string()))?;
    cfg.noise.validate().map_err(|e| input(e.to_string()))?;
    let filter = FilterConfig {
        seed: cfg.seed,
        ..cfg.filter
    };
    filter.validate().map_err(|e| input(e.to_string()))?;
    if cfg.episodes == 0 {
        return Err(input("--episodes must be at least 1".into()));
    }
    if cfg.policies.is_empty() {
        return Err(input("give at least one policy (H1, H2, H3 or H4)".into()));
    }
    if cfg.threads == 0 {
        return Err(input("--threads must be at least 1".into()));
    }
    check_budget(
        cfg,
        &filter,
        4096 + 8 * spec.rows() * spec.cols() + 16 * spec.players() * spec.vector_obs_len(),
        || LbfModel::new(spec.clone()),
    )?;
    let mut conditions = BTreeMap::new();
    for &condition in &cfg.conditions {
        let result = run_condition(cfg, &spec, filter, condition)?;
        conditions.insert(condition.name().to_string(), result);
    }
    Ok(EvalReport {
        env: cfg.env.clone(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        policies: cfg.policies.iter().map(|k| k.to_string()).collect(),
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
                quality.state(step, est, &lock.env(e).state());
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
        // Finished episodes take a no-op step on their last observation (their
        // filters are no longer read).
        for (flag, ep) in idle.iter_mut().zip(&episodes) {
            *flag = ep.done;
        }
        lock.update_filters(&picks, &idle)
            .map_err(|err| EvalError::Input(err.to_string()))?;
        step += 1;
        bar.set_position(step as u64);
        bar.set_message(format!(
            "{} running",
            episodes.iter().filter(|ep| !ep.done).count()
        ));
    }
    bar.finish_and_clear();
    let returns: Vec<f64> = episodes.iter().map(|ep| ep.team_return).collect();
    let summary = MeanCi::of(&returns);
    let mean = |f: &dyn Fn(usize, &Episode) -> f64| {
        episodes
            .iter()
            .enumerate()
            .map(|(e, ep)| f(e, ep))
            .sum::<f64>()
            / episodes.len() as f64
    };
    let estimation = match condition {
        Condition::Filtered => Some(quality.finish(true)),
        Condition::Rounded => Some(quality.finish(false)),
        _ => None,
    };
    Ok(ConditionResult {
        mean_return: summary.mean,
        ci95: summary.ci95,
        mean_length: mean(&|_, ep| ep.steps as f64),
        mean_foods: mean(&|e, ep| (ep.foods_at_reset - lock.env(e).food().count()) as f64),
        estimation,
        episode_returns: returns,
    })
}

/// Accumulates estimation quality.
#[derive(Default)]
struct Quality {
    steps: usize,
    state_exact: usize,
    agents_exact: usize,
    food_exact: usize,
    position_error: f64,
    position_count: usize,
    obs_total: usize,
    obs_exact: usize,
    by_step: Vec<(usize, usize)>,
}

impl Quality {
    fn state(&mut self, step: usize, est: &LbfState, truth: &LbfState) {
        let agents = est.positions == truth.positions;
        let food = est.food == truth.food;
        let exact = agents && food && est.levels == truth.levels;
        self.steps += 1;
        self.state_exact += usize::from(exact);
        self.agents_exact += usize::from(agents);
        self.food_exact += usize::from(food);
        for (a, b) in est.positions.iter().zip(&truth.positions) {
            let (dr, dc) = (a.row as f64 - b.row as f64, a.col as f64 - b.col as f64);
            self.position_error += (dr * dr + dc * dc).sqrt();
            self.position_count += 1;
        }
        if self.by_step.len() <= step {
            self.by_step.resize(step + 1, (0, 0));
        }
        self.by_step[step].0 += usize::from(exact);
        self.by_step[step].1 += 1;
    }

    fn observation(&mut self, exact: bool) {
        self.obs_total += 1;
        self.obs_exact += usize::from(exact);
    }

    fn finish(&self, has_state: bool) -> EstimationStats {
        let rate = |k: usize| (has_state && self.steps > 0).then(|| k as f64 / self.steps as f64);
        EstimationStats {
            state_exact_rate: rate(self.state_exact),
            agent_position_exact_rate: rate(self.agents_exact),
            food_exact_rate: rate(self.food_exact),
            mean_position_error: (has_state && self.position_count > 0)
                .then(|| self.position_error / self.position_count as f64),
            observation_exact_rate: self.obs_exact as f64 / self.obs_total.max(1) as f64,
            state_exact_by_step: self
                .by_step
                .iter()
                .map(|&(x, t)| x as f64 / t.max(1) as f64)
                .collect(),
        }
    }
}
