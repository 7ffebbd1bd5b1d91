//! Level-Based Foraging, an exact port of `lbforaging==2.0.0` (docs/lbf.md: its rules, differences and checks).
//!
//! - [`LbfConfig`] / [`LbfSpec`]: the constructor parameters, validated once.
//! - [`parse_lbf_id`]: the registered gymnasium ids.
//! - [`LbfEnv`]: `reset(seed)` bit-exact with numpy, `step`, valid actions, observations.
//! - [`LbfState`]: the dynamic state (what a particle is), settable into an env.
//! - [`heuristics`]: the package's H1–H4 agents.
//! - [`LbfModel`]: the particle-filter model (SoA [`particles`], SIMD [`kernels`]),
//!   and [`LbfScalarModel`], the scalar reference path.

mod config;
mod env;
pub mod guide;
pub mod heuristics;
mod ids;
pub mod kernels;
pub mod lanes;
mod model;
pub mod mutation;
mod observe;
pub mod particles;
mod spawn;
mod state;

pub use config::{LbfConfig, LbfConfigError, LbfSpec, LevelSpec};
pub use env::{LbfEnv, LbfStepError, StepOutcome};
pub use ids::{UnknownLbfId, parse_lbf_id, registered_lbf_ids};
pub use model::{LbfMarginals, LbfModel, LbfModelError, LbfScalarModel, lbf_obs_layout};
pub use observe::{agent_visible, view_origin};
pub use state::{Action, ActionMask, Food, LbfState, LbfStateError, Pos};
