//! The policy seam: what an agent acts with. The heuristics implement it now; a
//! learned policy implements the same trait, so the harness runs either.

use crate::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use crate::envs::lbf::{Action, ActionMask, LbfSpec};

/// One agent's policy: an action from its own observation vector and valid actions.
///
/// The observation is whatever the condition hands over (clean, noisy, filtered,
/// rounded), always in the env's observation layout.
pub trait Policy: Send {
    /// The env's action type.
    type Action: Copy;
    /// The env's valid-action mask type.
    type Mask: Copy;
    /// The action for `obs` under `valid`.
    fn act(&mut self, obs: &[f32], valid: Self::Mask) -> Self::Action;
}

/// An LBF heuristic (H1-H4) reading the vector observation.
#[derive(Clone, Debug)]
pub struct LbfHeuristicPolicy {
    agent: HeuristicAgent,
    spec: LbfSpec,
    view: LbfView,
}

impl LbfHeuristicPolicy {
    /// Heuristic `kind` for observations of `spec`; its random fallback draws from stream `(seed, stream_index)`.
    pub fn new(kind: HeuristicKind, spec: &LbfSpec, seed: u64, stream_index: u64) -> Self {
        Self {
            agent: HeuristicAgent::new(kind, seed, stream_index),
            spec: spec.clone(),
            view: LbfView::default(),
        }
    }
}

impl Policy for LbfHeuristicPolicy {
    type Action = Action;
    type Mask = ActionMask;

    fn act(&mut self, obs: &[f32], valid: ActionMask) -> Action {
        self.view.fill_from_vector_obs(obs, &self.spec);
        self.agent.act(&self.view, valid)
    }
}

/// A boxed LBF policy, as the harness holds them.
pub type BoxedLbfPolicy = Box<dyn Policy<Action = Action, Mask = ActionMask>>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::lbf::{LbfEnv, parse_lbf_id};

    #[test]
    fn the_policy_reads_the_observation_like_the_heuristic() {
        let spec = parse_lbf_id("Foraging-8x8-2p-2f-v3")
            .unwrap()
            .validate()
            .unwrap();
        let env = LbfEnv::new(spec.clone(), 4);
        let mut obs = vec![0.0; spec.vector_obs_len()];
        env.vector_observation_into(0, &mut obs);
        let mut policy: BoxedLbfPolicy =
            Box::new(LbfHeuristicPolicy::new(HeuristicKind::H1, &spec, 1, 0));
        let mut agent = HeuristicAgent::new(HeuristicKind::H1, 1, 0);
        for _ in 0..10 {
            let expected = agent.act(&LbfView::from_vector_obs(&obs, &spec), env.valid_actions(0));
            assert_eq!(policy.act(&obs, env.valid_actions(0)), expected);
        }
    }
}
