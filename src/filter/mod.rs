//! The particle filter of the paper (its Algorithm 1; docs/filter.md), env-agnostic.
//!
//! - [`Model`]: the batched kernels a test bed provides (motion, logits, mutation, gather).
//! - [`ParticleFilter`]: J particles and weights; [`ParticleFilter::update`] is one step
//!   (reweight, select, compact, refill), over the pure weight and selection functions
//!   ([`blend_weights`], [`select_top`]); [`FilterConfig`] its hyperparameters.
//! - [`FilterBank`]: B filters on the caller and a crew of helper threads, bit-identical for any thread count.
//! - [`Variant`]: the paper's filter, or the guided one (likelihood weights, resampling, proposals).
//! - [`Twins`]: which particles equal an earlier one, so their logits are computed once.
//! - [`NoiseModel`]: the observation noise the filter is fed.
//! - [`Param`]: the noise and filter parameters sweeps and plans vary, by name.

mod bank;
mod config;
mod crew;
mod estimate;
mod model;
pub mod noise;
mod param;
mod particle_filter;
mod phases;
mod select;
mod twins;
mod variant;
mod weights;

pub use bank::{BankError, FilterBank, UpdateTiming};
pub use config::{FilterConfig, FilterConfigError, InitMode};
pub use model::{
    Kept, Model, MutationRates, assert_lane_indices, copy_byte_lanes, copy_lanes, copy_word_lanes,
    is_run,
};
pub use noise::{EntityGroup, NoiseModel, ObsLayout};
pub use param::{Param, ParamError};
pub use particle_filter::{CopyCensus, ParticleFilter, Scratch, UpdateError};
pub use phases::{Phase, PhaseTimes};
pub use select::{select_top, threshold_key};
pub use twins::{Twins, copy_from_firsts, list_firsts};
pub use variant::{
    Guided, LogitKernel, Proposal, Proposed, REBUILD, TEMPERING, Variant, accumulate_weights,
    accumulate_weights_by_ratio, accumulate_weights_keeping, dither_for, proposal_stride,
    reweigh_copies, reweigh_listed, subtract_sources, systematic, tempering, weights_of_sources,
};
pub use weights::{blend_weights, first_max_index};
