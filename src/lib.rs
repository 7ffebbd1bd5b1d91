//! # pfmarl
//!
//! Particle-filter state estimation for multi-agent reinforcement learning, on
//! exact Rust ports of the MARL test beds.
//!
//! The pieces, and how they fit:
//! - [`envs::lbf`]: Level-Based Foraging, step for step the same as
//!   `lbforaging==2.0.0` (config and ids, `reset(seed)` bit-exact with numpy,
//!   `step`, masks, observations, the H1–H4 heuristics, a settable state).
//! - [`rng`](crate::rng): numpy's PCG64 generator emulated bit for bit, and pfmarl's own
//!   seeded `Xoshiro256PlusPlus` streams.
//! - [`reference`](crate::reference): reading the reference trajectories recorded from the Python
//!   packages and replaying them against the ports, mismatch by mismatch.
//! - [`rollout`](crate::rollout): running episodes with heuristic agents (what `pfmarl demo` prints).
//!
//! The particle filter, the warehouse env and the experiment harness build on
//! these (see `docs/architecture.md`).
#![deny(missing_docs)]

pub mod benchmark;
pub mod envs;
pub mod filter;
pub mod reference;
pub mod rng;
pub mod rollout;
