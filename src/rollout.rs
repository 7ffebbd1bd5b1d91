//! Episodes of an env driven by heuristic agents that act on their own observations.

use crate::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use crate::envs::lbf::{Action, LbfEnv, LbfSpec};

/// What one episode gave.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeStats {
    /// The reset seed.
    pub seed: u64,
    /// The sum over agents of their rewards over the episode.
    pub team_return: f64,
    /// Steps until termination.
    pub steps: u64,
    /// Food items loaded.
    pub foods_collected: usize,
    /// Food items placed at reset.
    pub foods_spawned: usize,
}

/// Runs one LBF episode from `reset(seed)`, agent i played by `kinds[i % kinds.len()]`.
///
/// Every agent sees only its own vector observation and its valid actions. The
/// heuristics' random fallback draws from streams keyed by `(policy_seed, agent)`.
/// Episodes end at termination (all food, or `max_episode_steps`); `step_cap`
/// bounds configs whose step limit is very large.
pub fn run_lbf_episode(
    spec: &LbfSpec,
    kinds: &[HeuristicKind],
    seed: u64,
    policy_seed: u64,
    step_cap: u64,
) -> EpisodeStats {
    let mut env = LbfEnv::new(spec.clone(), seed);
    let n = env.n_agents();
    let mut agents: Vec<HeuristicAgent> = (0..n)
        .map(|i| HeuristicAgent::new(kinds[i % kinds.len()], policy_seed, i as u64))
        .collect();
    let foods_spawned = env.food().count();
    let mut obs = vec![0.0f32; spec.vector_obs_len()];
    let mut view = LbfView::default();
    let mut actions = vec![Action::None; n];
    let mut team_return = 0.0;
    let mut steps = 0;
    while steps < step_cap {
        for (i, agent) in agents.iter_mut().enumerate() {
            env.vector_observation_into(i, &mut obs);
            view.fill_from_vector_obs(&obs, spec);
            actions[i] = agent.act(&view, env.valid_actions(i));
        }
        // The joint action has one entry per player by construction.
        let Ok(outcome) = env.step(&actions) else {
            break;
        };
        team_return += env.rewards().iter().sum::<f64>();
        steps += 1;
        if outcome.terminated {
            break;
        }
    }
    EpisodeStats {
        seed,
        team_return,
        steps,
        foods_collected: foods_spawned - env.food().count(),
        foods_spawned,
    }
}
