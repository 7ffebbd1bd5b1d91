//! The test beds behind one seam, and the registry that resolves an env id to one.
//!
//! A [`TestBed`] is what every lock-step loop needs of an env family: its exact env,
//! its filter model, and the few family-specific steps (observe, step, reset, the
//! rounded input, the observation of an estimate, the valid-action mask). [`resolve`]
//! is the one place that turns an id (and optional constructor overrides) into a test
//! bed; no other code matches on id strings.

mod lbf;
mod rware;

pub use lbf::{Lbf, round_and_clip};
pub use rware::Rware;

use crate::envs::lbf::{LbfConfig, parse_lbf_id, registered_lbf_ids};
use crate::envs::rware::{RwareConfig, parse_rware_id, registered_rware_ids};
use crate::filter::{Model, ObsLayout};
use serde::Serialize;
use serde::de::DeserializeOwned;
use thiserror::Error;

/// How an episode ended at a step, in gymnasium's terms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeEnd {
    /// The episode reached a terminal state (LBF: every food collected).
    pub terminated: bool,
    /// The episode was cut by a limit that is not part of the task (a step limit,
    /// RWARE's inactivity limit): a learner should bootstrap from the final state.
    pub truncated: bool,
}

impl EpisodeEnd {
    /// Either way over.
    pub fn done(self) -> bool {
        self.terminated || self.truncated
    }
}

/// Why a test bed refused a step; the env is unchanged.
#[derive(Debug, Error, PartialEq)]
pub enum StepError {
    /// More agents than a step handles.
    #[error("{0} actions, at most 32 agents")]
    TooManyAgents(usize),
    /// An action index outside the family's actions.
    #[error("action {action} is not an {family} action (0..{actions})")]
    BadAction {
        /// The index given.
        action: usize,
        /// `LBF` or `RWARE`.
        family: &'static str,
        /// How many actions there are.
        actions: usize,
    },
    /// The env refused the joint action (its own error's message).
    #[error("{0}")]
    Env(String),
}

/// Why an env id (with its overrides) cannot be made into a test bed.
#[derive(Debug, Error, PartialEq)]
pub enum TestBedError {
    /// Neither family registers the id.
    #[error(
        "unknown env id '{0}': pfmarl knows the Level-Based Foraging ids (Foraging[-2s]-{{s}}x{{s}}-{{p}}p-{{f}}f[-coop]-v3, e.g. Foraging-2s-8x8-2p-2f-v3) and the warehouse ids (rware-{{tiny|small|medium|large}}-{{n}}ag[-easy|-hard]-v2, e.g. rware-tiny-2ag-v2); `pfmarl envs` lists them all"
    )]
    UnknownId(String),
    /// An override names no constructor parameter of the family.
    #[error("'{key}' is not a constructor parameter of {family}; known: {known}")]
    UnknownParameter {
        /// The override's name.
        key: String,
        /// The family (`lbforaging.ForagingEnv` or `rware.Warehouse`).
        family: &'static str,
        /// The parameters there are.
        known: String,
    },
    /// An override of the wrong type or value.
    #[error("bad parameters for {id}: {message}")]
    BadParameter {
        /// The env id.
        id: String,
        /// What serde or the config's validation said.
        message: String,
    },
    /// The test bed's config has no filter model (the model's own error's message).
    #[error("no filter model for this config: {0}")]
    Model(String),
    /// A config the test bed cannot run (e.g. an observation kind the filter cannot read).
    #[error("{id}: {message}")]
    Unsupported {
        /// The env id.
        id: String,
        /// Why, and what to change.
        message: String,
    },
}

/// What a lock-step loop needs of a test bed.
pub trait TestBed: Sized + Send + Sync {
    /// The exact env.
    type Env: Clone + Send;
    /// The filter model.
    type Model: Model<State = Self::State>;
    /// Full env state (what an estimate is).
    type State: Clone + Serialize;
    /// The family's constructor parameters.
    type Config: Serialize;
    /// The env's constructor parameters.
    fn config(&self) -> &Self::Config;
    /// A fresh env reset with `seed`.
    fn make_env(&self, seed: u64) -> Self::Env;
    /// Agents per env.
    fn n_agents(&self) -> usize;
    /// One agent's observation length.
    fn obs_len(&self) -> usize;
    /// Actions per agent.
    fn n_actions(&self) -> usize;
    /// Longest episode.
    fn max_episode_steps(&self) -> usize;
    /// The noise layout of an observation.
    fn layout(&self) -> ObsLayout;
    /// The filter model.
    fn model(&self) -> Result<Self::Model, TestBedError>;
    /// The joint observation of `env`.
    fn observe(&self, env: &Self::Env, out: &mut [f32]);
    /// Steps with action indices; writes per-agent rewards, returns the team reward and
    /// how the episode stands (the package's `done` is [`EpisodeEnd::done`]).
    fn step(
        &self,
        env: &mut Self::Env,
        picks: &[usize],
        rewards: &mut [f32],
    ) -> Result<(f64, EpisodeEnd), StepError>;
    /// `reset(seed)` on an env; `None` continues the env's own generator, as the
    /// package's `reset()` does.
    fn reset(&self, env: &mut Self::Env, seed: Option<u64>);
    /// The rounded condition's input from one env's noisy joint observation.
    fn rounded(&self, noisy: &[f32], out: &mut [f32]);
    /// The joint observation of an estimate (loaded into `scratch`).
    fn estimate_obs(&self, scratch: &mut Self::Env, estimate: &Self::State, out: &mut [f32]);
    /// The filter's action for an index.
    fn command(&self, pick: usize) -> <Self::Model as Model>::Action;
    /// Agent `agent`'s valid actions in `env`, one flag per action index.
    fn action_mask(&self, env: &Self::Env, agent: usize, out: &mut [bool]);
    /// The valid actions one agent's observation `obs` shows, one flag per action
    /// index (what the runner's `observed` mask source hands an agent).
    fn observed_action_mask(&self, obs: &[f32], out: &mut [bool]);
    /// The bounds of one agent's observation, entry by entry, as the package's
    /// observation space states them.
    fn obs_bounds(&self) -> (Vec<f32>, Vec<f32>);
    /// The env's state.
    fn state(&self, env: &Self::Env) -> Self::State;
}

/// A resolved env id: one of the test beds.
pub enum AnyTestBed {
    /// Level-Based Foraging.
    Lbf(Lbf),
    /// The warehouse.
    Rware(Rware),
}

/// Calls the same expression on whichever test bed an [`AnyTestBed`] holds.
#[macro_export]
macro_rules! on_testbed {
    ($bed:expr, $b:ident => $body:expr) => {
        match $bed {
            $crate::testbed::AnyTestBed::Lbf($b) => $body,
            $crate::testbed::AnyTestBed::Rware($b) => $body,
        }
    };
}

impl AnyTestBed {
    /// The family's name.
    pub fn family(&self) -> &'static str {
        match self {
            AnyTestBed::Lbf(_) => "lbf",
            AnyTestBed::Rware(_) => "rware",
        }
    }

    /// Agents per env.
    pub fn n_agents(&self) -> usize {
        on_testbed!(self, b => b.n_agents())
    }

    /// One agent's observation length.
    pub fn obs_len(&self) -> usize {
        on_testbed!(self, b => b.obs_len())
    }

    /// Actions per agent.
    pub fn n_actions(&self) -> usize {
        on_testbed!(self, b => b.n_actions())
    }

    /// The constructor parameters, as JSON (the package's names).
    pub fn config_json(&self) -> String {
        on_testbed!(self, b => serde_json::to_string(b.config()).unwrap_or_default())
    }
}

/// The env families pfmarl ports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    /// Level-Based Foraging (`Foraging-...`).
    Lbf,
    /// The multi-robot warehouse (`rware-...`).
    Rware,
}

/// The family of a registered id, without building its test bed: the one place an id
/// string is matched to a family.
pub fn family_of(id: &str) -> Result<Family, TestBedError> {
    if parse_lbf_id(id).is_ok() {
        Ok(Family::Lbf)
    } else if parse_rware_id(id).is_ok() {
        Ok(Family::Rware)
    } else {
        Err(TestBedError::UnknownId(id.to_string()))
    }
}

/// The test bed of a registered id.
pub fn resolve(id: &str) -> Result<AnyTestBed, TestBedError> {
    resolve_with(id, &serde_json::Map::new())
}

/// The test bed of a registered id with some constructor parameters overridden
/// (names and values as the Python package's constructor takes them, in JSON).
pub fn resolve_with(
    id: &str,
    overrides: &serde_json::Map<String, serde_json::Value>,
) -> Result<AnyTestBed, TestBedError> {
    if let Ok(base) = parse_lbf_id(id) {
        let config: LbfConfig = merge(id, &base, overrides, "lbforaging.ForagingEnv")?;
        return Lbf::new(id, config).map(AnyTestBed::Lbf);
    }
    if let Ok(base) = parse_rware_id(id) {
        let config: RwareConfig = merge(id, &base, overrides, "rware.Warehouse")?;
        return Rware::new(id, config).map(AnyTestBed::Rware);
    }
    Err(TestBedError::UnknownId(id.to_string()))
}

/// Every registered id [`resolve`] accepts: lbforaging's vector-observation ids,
/// then rware's. rware also registers `rware-tiny-{16..19}ag-easy-v2`, whose request
/// queue is longer than the 32 shelves; the package fails on their first reset, and
/// [`resolve`] refuses them, so they are left out.
pub fn env_ids() -> Vec<String> {
    let mut ids = registered_lbf_ids();
    ids.extend(
        registered_rware_ids()
            .into_iter()
            .filter(|id| parse_rware_id(id).is_ok_and(|c| c.build().is_ok())),
    );
    ids
}

/// `base` with `overrides` laid over its serde form, then read back.
fn merge<C: Serialize + DeserializeOwned>(
    id: &str,
    base: &C,
    overrides: &serde_json::Map<String, serde_json::Value>,
    family: &'static str,
) -> Result<C, TestBedError> {
    let bad = |message: String| TestBedError::BadParameter {
        id: id.to_string(),
        message,
    };
    let serde_json::Value::Object(mut fields) =
        serde_json::to_value(base).map_err(|e| bad(e.to_string()))?
    else {
        return Err(bad("a config is not a JSON object".into()));
    };
    // Optional fields a config leaves out of its serde form when unset.
    let base_fields = fields.clone();
    let optional: &[&str] = match family {
        "rware.Warehouse" => &["layout"],
        _ => &[],
    };
    for (key, value) in overrides {
        if !fields.contains_key(key) && !optional.contains(&key.as_str()) {
            let mut known: Vec<&str> = fields.keys().map(String::as_str).collect();
            known.extend_from_slice(optional);
            known.sort_unstable();
            return Err(TestBedError::UnknownParameter {
                key: key.clone(),
                family,
                known: known.join(", "),
            });
        }
        fields.insert(key.clone(), value.clone());
    }
    serde_json::from_value(serde_json::Value::Object(fields)).map_err(|e| {
        // Name the parameter: the first override that fails on its own.
        let culprit = overrides.iter().find_map(|(key, value)| {
            let mut one = base_fields.clone();
            one.insert(key.clone(), value.clone());
            serde_json::from_value::<C>(serde_json::Value::Object(one))
                .err()
                .map(|e| format!("parameter '{key}' = {value}: {e}"))
        });
        bad(culprit.unwrap_or_else(|| e.to_string()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_resolve_to_their_family_and_unknown_ones_name_both() {
        assert_eq!(resolve("Foraging-2s-8x8-2p-2f-v3").unwrap().family(), "lbf");
        assert_eq!(resolve("rware-tiny-2ag-v2").unwrap().family(), "rware");
        let Err(err) = resolve("CartPole-v1") else {
            panic!("CartPole resolved")
        };
        let text = err.to_string();
        assert!(
            text.contains("Foraging") && text.contains("rware") && text.contains("pfmarl envs")
        );
    }

    #[test]
    fn overrides_replace_parameters_and_unknown_names_are_refused() {
        let mut o = serde_json::Map::new();
        o.insert("max_episode_steps".into(), 7.into());
        o.insert("field_size".into(), serde_json::json!([6, 9]));
        let AnyTestBed::Lbf(b) = resolve_with("Foraging-8x8-2p-2f-v3", &o).unwrap() else {
            panic!("not LBF")
        };
        assert_eq!(b.config().max_episode_steps, 7);
        assert_eq!(b.config().field_size, (6, 9));
        o.insert("feild_size".into(), 3.into());
        let Err(err) = resolve_with("Foraging-8x8-2p-2f-v3", &o) else {
            panic!("a misspelt parameter passed")
        };
        assert!(err.to_string().contains("'feild_size'"), "{err}");
        let mut o = serde_json::Map::new();
        o.insert("players".into(), "two".into());
        let msg = resolve_with("Foraging-8x8-2p-2f-v3", &o)
            .err()
            .map(|e| e.to_string());
        assert!(
            msg.as_deref()
                .is_some_and(|m| m.contains("parameter 'players'")),
            "{msg:?}"
        );
        assert!(matches!(
            resolve_with("Foraging-8x8-2p-2f-v3", &o),
            Err(TestBedError::BadParameter { .. })
        ));
        let mut o = serde_json::Map::new();
        o.insert("layout".into(), "xx.x\n....\n.g..".into());
        if let Err(e) = resolve_with("rware-tiny-2ag-v2", &o) {
            panic!("{e}");
        }
    }

    #[test]
    fn every_listed_id_resolves() {
        let ids = env_ids();
        assert_eq!(ids.len(), 1920 + 228 - 4);
        for id in ids.iter().step_by(37) {
            resolve(id).unwrap_or_else(|e| panic!("{id}: {e}"));
        }
    }
}
