//! Level-Based Foraging as a [`TestBed`]: the vector observation of lbforaging.

use super::{EpisodeEnd, StepError, TestBed, TestBedError};
use crate::envs::lbf::heuristics::LbfView;
use crate::envs::lbf::{Action, LbfConfig, LbfEnv, LbfModel, LbfSpec, LbfState, lbf_obs_layout};
use crate::filter::ObsLayout;

/// Level-Based Foraging (vector observations) as a [`TestBed`].
#[derive(Clone, Debug)]
pub struct Lbf {
    spec: LbfSpec,
}

impl Lbf {
    /// The test bed of `config` (`id` names it in errors). Grid observations are
    /// refused: the filter's inverse-observation kernels write the vector form.
    pub fn new(id: &str, config: LbfConfig) -> Result<Self, TestBedError> {
        if config.grid_observation {
            return Err(TestBedError::Unsupported {
                id: id.to_string(),
                message: "grid observations are not supported; use the vector observation (grid_observation=False)".into(),
            });
        }
        let spec = config.validate().map_err(|e| TestBedError::BadParameter {
            id: id.to_string(),
            message: e.to_string(),
        })?;
        Ok(Self { spec })
    }

    /// The test bed of an already validated vector-observation spec.
    pub fn from_spec(spec: LbfSpec) -> Self {
        Self { spec }
    }

    /// The validated spec.
    pub fn spec(&self) -> &LbfSpec {
        &self.spec
    }
}

impl TestBed for Lbf {
    type Env = LbfEnv;
    type Model = LbfModel;
    type State = LbfState;
    type Config = LbfConfig;
    fn config(&self) -> &LbfConfig {
        self.spec.config()
    }
    fn make_env(&self, seed: u64) -> LbfEnv {
        LbfEnv::new(self.spec.clone(), seed)
    }
    fn n_agents(&self) -> usize {
        self.spec.players()
    }
    fn obs_len(&self) -> usize {
        self.spec.vector_obs_len()
    }
    fn n_actions(&self) -> usize {
        Action::ALL.len()
    }
    fn max_episode_steps(&self) -> usize {
        self.spec.config().max_episode_steps.max(1) as usize
    }
    fn layout(&self) -> ObsLayout {
        lbf_obs_layout(&self.spec)
    }
    fn model(&self) -> Result<LbfModel, TestBedError> {
        LbfModel::new(self.spec.clone()).map_err(|e| TestBedError::Model(e.to_string()))
    }
    fn observe(&self, env: &LbfEnv, out: &mut [f32]) {
        env.joint_vector_observation_into(out);
    }
    fn step(
        &self,
        env: &mut LbfEnv,
        picks: &[usize],
        rewards: &mut [f32],
    ) -> Result<(f64, EpisodeEnd), StepError> {
        let mut actions = [Action::None; 32];
        let Some(actions) = actions.get_mut(..picks.len()) else {
            return Err(StepError::TooManyAgents(picks.len()));
        };
        for (a, &p) in actions.iter_mut().zip(picks) {
            *a = *Action::ALL.get(p).ok_or(StepError::BadAction {
                action: p,
                family: "LBF",
                actions: 6,
            })?;
        }
        let out = env
            .step(actions)
            .map_err(|x| StepError::Env(x.to_string()))?;
        for (r, v) in rewards.iter_mut().zip(env.rewards()) {
            *r = *v as f32;
        }
        // lbforaging reports the step limit as `done`; with food left it is a cut.
        let food_left = env.food().next().is_some();
        let end = EpisodeEnd {
            terminated: out.terminated && !food_left,
            truncated: (out.terminated && food_left) || out.truncated,
        };
        Ok((env.rewards().iter().sum(), end))
    }
    fn reset(&self, env: &mut LbfEnv, seed: Option<u64>) {
        env.reset(seed);
    }
    fn rounded(&self, noisy: &[f32], out: &mut [f32]) {
        let len = self.obs_len();
        for (o, v) in out.chunks_exact_mut(len).zip(noisy.chunks_exact(len)) {
            round_and_clip(&self.spec, v, o);
        }
    }
    fn estimate_obs(&self, scratch: &mut LbfEnv, estimate: &LbfState, out: &mut [f32]) {
        // An estimate is a particle, so it is a valid state.
        let _ = scratch.set_state(estimate);
        scratch.joint_vector_observation_into(out);
    }
    fn command(&self, pick: usize) -> Action {
        Action::ALL[pick]
    }
    fn action_mask(&self, env: &LbfEnv, agent: usize, out: &mut [bool]) {
        let valid = env.valid_actions(agent);
        for (o, a) in out.iter_mut().zip(Action::ALL) {
            *o = valid.contains(a);
        }
    }
    fn observed_action_mask(&self, obs: &[f32], out: &mut [bool]) {
        let valid = LbfView::from_vector_obs(obs, &self.spec).action_mask(&self.spec);
        for (o, a) in out.iter_mut().zip(Action::ALL) {
            *o = valid.contains(a);
        }
    }
    fn obs_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        // lbforaging's `_get_observation_space`: x bounds by the field's width, y by its
        // height, food levels by the largest possible, agent levels by the largest max.
        let s = &self.spec;
        let (x_max, y_max) = ((s.cols() - 1) as f32, (s.rows() - 1) as f32);
        let mut sorted = s.max_player_level().to_vec();
        sorted.sort_unstable();
        let food_max = s.max_food_level().map_or(sorted.iter().take(3).sum(), |m| {
            m.iter().copied().max().unwrap_or(0)
        }) as f32;
        let player_max = sorted.last().copied().unwrap_or(0) as f32;
        let (mut low, mut high) = (Vec::new(), Vec::new());
        for _ in 0..s.max_num_food() {
            low.extend([-1.0, -1.0, 0.0]);
            high.extend([x_max, y_max, food_max]);
        }
        for _ in 0..s.players() {
            low.extend([-1.0, -1.0]);
            high.extend([x_max, y_max]);
            if s.config().observe_agent_levels {
                low.push(0.0);
                high.push(player_max);
            }
        }
        (low, high)
    }
    fn state(&self, env: &LbfEnv) -> LbfState {
        env.state()
    }
}

/// The rounding baseline: nearest integer, clipped to each entry's range
/// (coordinates -1..=view extent, levels 0..=the largest possible level).
pub fn round_and_clip(spec: &LbfSpec, noisy: &[f32], out: &mut [f32]) {
    let extent = (2 * spec.sight()).min(spec.rows().max(spec.cols()) - 1) as f32;
    let max_pl = spec.max_player_level().iter().copied().max().unwrap_or(1);
    let mut sorted = spec.max_player_level().to_vec();
    sorted.sort_unstable();
    let max_food = spec
        .max_food_level()
        .map_or(sorted.iter().take(3).sum(), |m| {
            m.iter().copied().max().unwrap_or(1)
        });
    let nf = spec.max_num_food();
    let width = spec.agent_entry_len();
    for (k, (o, &v)) in out.iter_mut().zip(noisy).enumerate() {
        let (is_level, level_max) = if k < 3 * nf {
            (k % 3 == 2, max_food as f32)
        } else {
            (width == 3 && (k - 3 * nf) % 3 == 2, max_pl as f32)
        };
        *o = if is_level {
            v.round().clamp(0.0, level_max)
        } else {
            v.round().clamp(-1.0, extent)
        };
    }
}
