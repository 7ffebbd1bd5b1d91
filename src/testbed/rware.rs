//! The warehouse as a [`TestBed`]: rware's FLATTENED observation.

use super::{EpisodeEnd, StepError, TestBed, TestBedError};
use crate::envs::rware::{
    Action, ObservationType, RwareCommand, RwareConfig, RwareEnv, RwareModel, RwareSpec,
    RwareState, rware_obs_layout,
};
use crate::filter::ObsLayout;

/// The warehouse (FLATTENED observations) as a [`TestBed`]; rounded = rounded and clipped.
#[derive(Clone, Debug)]
pub struct Rware {
    spec: RwareSpec,
}

impl Rware {
    /// The test bed of `config` (`id` names it in errors). Only the FLATTENED
    /// observation is supported: the filter's kernels write that form.
    pub fn new(id: &str, config: RwareConfig) -> Result<Self, TestBedError> {
        if config.observation_type != ObservationType::Flattened {
            return Err(TestBedError::Unsupported {
                id: id.to_string(),
                message: format!(
                    "observation_type {:?} is not supported; use FLATTENED (the default)",
                    config.observation_type
                ),
            });
        }
        if config.msg_bits > 0 {
            return Err(TestBedError::Unsupported {
                id: id.to_string(),
                message: "msg_bits > 0 makes actions MultiDiscrete; use msg_bits=0".into(),
            });
        }
        let spec = config.build().map_err(|e| TestBedError::BadParameter {
            id: id.to_string(),
            message: e.to_string(),
        })?;
        Ok(Self { spec })
    }

    /// The test bed of an already built FLATTENED spec.
    pub fn from_spec(spec: RwareSpec) -> Self {
        Self { spec }
    }

    /// The built spec.
    pub fn spec(&self) -> &RwareSpec {
        &self.spec
    }
}

impl TestBed for Rware {
    type Env = RwareEnv;
    type Model = RwareModel;
    type State = RwareState;
    type Config = RwareConfig;
    fn config(&self) -> &RwareConfig {
        &self.spec.config
    }
    fn make_env(&self, seed: u64) -> RwareEnv {
        RwareEnv::new(self.spec.clone(), seed)
    }
    fn n_agents(&self) -> usize {
        self.spec.n_agents()
    }
    fn obs_len(&self) -> usize {
        self.spec.obs_len()
    }
    fn n_actions(&self) -> usize {
        Action::ALL.len()
    }
    fn max_episode_steps(&self) -> usize {
        self.spec.config.max_steps.filter(|&m| m > 0).unwrap_or(500) as usize
    }
    fn layout(&self) -> ObsLayout {
        rware_obs_layout(&self.spec)
    }
    fn model(&self) -> Result<RwareModel, TestBedError> {
        RwareModel::new(self.spec.clone()).map_err(|e| TestBedError::Model(e.to_string()))
    }
    fn observe(&self, env: &RwareEnv, out: &mut [f32]) {
        env.joint_observation_into(out);
    }
    fn step(
        &self,
        env: &mut RwareEnv,
        picks: &[usize],
        rewards: &mut [f32],
    ) -> Result<(f64, EpisodeEnd), StepError> {
        let mut actions = [Action::Noop; 32];
        let Some(actions) = actions.get_mut(..picks.len()) else {
            return Err(StepError::TooManyAgents(picks.len()));
        };
        for (a, &p) in actions.iter_mut().zip(picks) {
            *a = *Action::ALL.get(p).ok_or(StepError::BadAction {
                action: p,
                family: "RWARE",
                actions: 5,
            })?;
        }
        let out = env
            .step(actions)
            .map_err(|x| StepError::Env(x.to_string()))?;
        for (r, v) in rewards.iter_mut().zip(env.rewards()) {
            *r = *v as f32;
        }
        // Both of rware's ends (the step and the inactivity limits) are cuts: the
        // warehouse has no terminal state.
        let end = EpisodeEnd {
            terminated: false,
            truncated: out.done,
        };
        Ok((env.rewards().iter().sum(), end))
    }
    fn reset(&self, env: &mut RwareEnv, seed: Option<u64>) {
        env.reset(seed);
    }
    fn rounded(&self, noisy: &[f32], out: &mut [f32]) {
        let len = self.obs_len();
        let (w, h) = (
            self.spec.layout.width as f32,
            self.spec.layout.height as f32,
        );
        let norm = self.spec.config.normalised_coordinates;
        for (k, (o, v)) in out.iter_mut().zip(noisy).enumerate() {
            let hi = match (k % len, norm) {
                (0, false) => w - 1.0,
                (1, false) => h - 1.0,
                _ => 1.0,
            };
            *o = v.round().clamp(0.0, hi);
        }
    }
    fn estimate_obs(&self, scratch: &mut RwareEnv, estimate: &RwareState, out: &mut [f32]) {
        // An estimate is a particle, so it is a valid state.
        let _ = scratch.set_state(estimate);
        scratch.joint_observation_into(out);
    }
    fn command(&self, pick: usize) -> RwareCommand {
        RwareCommand::from(Action::ALL[pick])
    }
    fn action_mask(&self, _env: &RwareEnv, _agent: usize, out: &mut [bool]) {
        // rware has no invalid actions: a blocked move or load is a no-op.
        out.fill(true);
    }
    fn observed_action_mask(&self, _obs: &[f32], out: &mut [bool]) {
        out.fill(true);
    }
    fn obs_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        // rware's FLATTENED space is Box(-inf, inf).
        let len = self.obs_len();
        (vec![f32::NEG_INFINITY; len], vec![f32::INFINITY; len])
    }
    fn state(&self, env: &RwareEnv) -> RwareState {
        env.state()
    }
}
