//! # pfmarl
//!
//! Particle-filter state estimation for multi-agent reinforcement learning, on
//! exact Rust ports of the MARL test beds.
//!
//! The pieces, and how they fit:
//! - [`envs::lbf`]: Level-Based Foraging, step for step the same as
//!   `lbforaging==2.0.0` (config and ids, `reset(seed)` bit-exact with numpy,
//!   `step`, masks, observations, the H1–H4 heuristics, a settable state).
//! - [`envs::rware`]: the Multi-Robot Warehouse, step for step the same as
//!   `rware==2.0.0` (collisions with networkx's tie-break, observations, a heuristic).
//! - [`testbed`]: the test beds behind one trait, and the registry that resolves an
//!   env id; [`runner`]: a vector of envs in lock step with their filter bank.
//! - [`budget`] and [`cpu`]: the resource and instruction-set checks run up front.
//! - [`rng`]: numpy's PCG64 generator emulated bit for bit, and pfmarl's own
//!   seeded `Xoshiro256PlusPlus` streams.
//! - [`reference`](mod@crate::reference): reading the reference trajectories recorded from the Python
//!   packages and replaying them against the ports, mismatch by mismatch.
//! - [`filter`]: the particle filter (Algorithm 1) over a [`filter::Model`]'s batched
//!   kernels, a [`filter::FilterBank`] of filters on the caller and helper threads, the noise model.
//!   `envs::lbf::LbfModel` is LBF's SoA/SIMD model.
//! - [`policy`]: the [`policy::Policy`] trait agents act through (heuristics now, learned later).
//! - [`rollout`]: running episodes with heuristic agents (what `pfmarl demo` prints).
//! - [`benchmark`]: the `pfmarl bench` report; [`harness`] and [`rl`]: evaluation and PPO.
//!
//! The Python module (`python/`, PyO3) is a separate crate over these.
//!
//! See `docs/architecture.md` for the design decisions.
#![deny(missing_docs)]

pub mod alloc_count;
pub mod benchmark;
pub mod budget;
pub(crate) mod columns;
pub mod counters;
pub mod cpu;
pub mod envs;
pub mod files;
pub mod filter;
pub mod harness;
pub mod policy;
pub mod provenance;
pub mod reference;
pub mod rl;
pub mod rng;
pub mod rollout;
pub mod runner;
pub mod simd;
pub mod testbed;
