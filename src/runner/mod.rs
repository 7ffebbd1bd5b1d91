//! Lock-step runs of B envs of one test bed with their noise and filter bank.
//!
//! - [`Condition`] / [`EstimateKind`]: what the agents act on; [`MaskSource`]: where
//!   their valid-action masks come from.
//! - [`LockStep`]: the mechanics every run shares (step, observe through the noise,
//!   update the filters, what a condition shows); the runs below drive it.
//! - [`VecRunner`]: a vector of envs with gymnasium's conventions (terminated and
//!   truncated apart, next-step autoreset), the engine of the Python `vector_env`.
//! - [`estimate_observations`]: `h_j(estimate)` for every filter of a bank.

mod condition;
mod lockstep;
mod vector;
mod views;

pub use condition::{Condition, EstimateKind, MaskSource};
pub use lockstep::LockStep;
pub use vector::{StepBuffers, VecConfig, VecRunner, VecRunnerError, estimate_observations};
pub use views::{
    POOLED_PARTICLES, PooledViews, estimate_observation, estimate_state, pooled_views,
};
