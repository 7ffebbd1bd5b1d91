//! The Multi-Robot Warehouse, an exact port of `rware==2.0.0` (docs/rware.md: its rules, differences and checks).
//!
//! - [`RwareConfig`] / [`RwareSpec`] / [`Layout`]: the constructor parameters and the map, validated once.
//! - [`parse_rware_id`]: the 228 registered gymnasium ids.
//! - [`RwareEnv`]: `reset(seed)` bit-exact with numpy, `step` (collision
//!   resolution including the networkx/CPython tie-break, in [`collision`]),
//!   observations (FLATTENED, DICT, IMAGE).
//! - [`RwareState`]: the dynamic state in the reference files' form, settable into an env.
//! - [`heuristic`]: pfmarl's own fetch-deliver-return agent (the package ships none).
//! - [`RwareModel`]: the particle-filter model (SoA [`particles`], batched kernels),
//!   and [`RwareScalarModel`], the scalar reference path.

mod cell;
pub mod collision;
mod config;
mod env;
pub mod heuristic;
mod ids;
mod model;
mod observe;
pub mod particles;
pub mod pyset;
mod state;

pub use config::{
    ImageLayer, Layout, ObservationType, RewardType, RwareConfig, RwareConfigError, RwareSpec,
};
pub use env::{Delivery, RwareEnv, RwareStepError, StepOutcome};
pub use ids::{UnknownRwareId, parse_rware_id, registered_rware_ids};
pub use model::{RwareCommand, RwareModel, RwareModelError, RwareScalarModel};
pub use observe::{CELL_FEATURES, DictObservation, DictSensor, SELF_FEATURES, rware_obs_layout};
pub use state::{Action, AgentState, Cell, Direction, RwareState, RwareStateError};
