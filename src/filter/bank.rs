//! A bank of independent filters, one per env of a vectorised rollout, on a rayon pool.

use super::model::Model;
use super::particle_filter::{FilterConfig, FilterConfigError, ParticleFilter};
use rayon::prelude::*;
use thiserror::Error;

/// Why a bank cannot be built or updated.
#[derive(Debug, Error, PartialEq)]
pub enum BankError {
    /// A bad filter config.
    #[error(transparent)]
    Config(#[from] FilterConfigError),
    /// `filters == 0` or `threads == 0`.
    #[error(
        "a filter bank needs at least one filter and one thread (got {filters} filters, {threads} threads)"
    )]
    Empty {
        /// Filters asked for.
        filters: usize,
        /// Threads asked for.
        threads: usize,
    },
    /// The rayon pool could not start.
    #[error("cannot start a pool of {threads} threads: {message}")]
    Pool {
        /// Threads asked for.
        threads: usize,
        /// rayon's error.
        message: String,
    },
    /// A joint action or observation buffer of the wrong length.
    #[error("{what} has {got} values but the bank needs {expected}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Values needed.
        expected: usize,
        /// Values given.
        got: usize,
    },
}

/// B independent [`ParticleFilter`]s updated in parallel.
///
/// Filter b draws from stream `(config.seed, b)`, and filters share nothing, so
/// every result is bit-identical whatever the thread count.
pub struct FilterBank<M: Model> {
    filters: Vec<ParticleFilter<M>>,
    pool: rayon::ThreadPool,
    threads: usize,
}

impl<M: Model> FilterBank<M> {
    /// `filters` filters on a pool of `threads`; `first_obs` holds each filter's
    /// first joint observation, filter after filter.
    pub fn new(
        model: M,
        config: FilterConfig,
        filters: usize,
        threads: usize,
        first_obs: &[f32],
    ) -> Result<Self, BankError> {
        config.validate()?;
        if filters == 0 || threads == 0 {
            return Err(BankError::Empty { filters, threads });
        }
        let per = model.n_agents() * model.obs_len();
        check_len("first_obs", filters * per, first_obs.len())?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| BankError::Pool {
                threads,
                message: e.to_string(),
            })?;
        let built: Result<Vec<_>, _> = pool.install(|| {
            (0..filters)
                .into_par_iter()
                .map(|b| {
                    ParticleFilter::new(
                        model.clone(),
                        config,
                        b as u64,
                        &first_obs[b * per..(b + 1) * per],
                    )
                })
                .collect()
        });
        Ok(Self {
            filters: built?,
            pool,
            threads,
        })
    }

    /// Updates every filter: `joint_actions` holds `n_agents` actions per filter and
    /// `joint_obs` one joint observation per filter, filter after filter.
    pub fn update(
        &mut self,
        joint_actions: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<(), BankError> {
        let Some(first) = self.filters.first() else {
            return Ok(());
        };
        let n = first.model().n_agents();
        let per = n * first.model().obs_len();
        check_len("joint_actions", self.filters.len() * n, joint_actions.len())?;
        check_len("joint_obs", self.filters.len() * per, joint_obs.len())?;
        let filters = &mut self.filters;
        self.pool.install(|| {
            filters.par_iter_mut().enumerate().for_each(|(b, f)| {
                f.update(
                    &joint_actions[b * n..(b + 1) * n],
                    &joint_obs[b * per..(b + 1) * per],
                );
            })
        });
        Ok(())
    }

    /// Starts filter `b` afresh for a new episode from its first joint observation.
    ///
    /// Its stream is keyed by `(b, episode)`, so a run stays bit-identical whatever
    /// the thread count and whichever filters reset when.
    pub fn reset_filter(
        &mut self,
        b: usize,
        episode: u64,
        first_obs: &[f32],
    ) -> Result<(), BankError> {
        let Some(old) = self.filters.get(b) else {
            return Err(BankError::Length {
                what: "filter index",
                expected: self.filters.len(),
                got: b,
            });
        };
        let (model, config) = (old.model().clone(), *old.config());
        check_len(
            "first_obs",
            model.n_agents() * model.obs_len(),
            first_obs.len(),
        )?;
        let stream_index = (episode << 32) | b as u64;
        self.filters[b] = ParticleFilter::new(model, config, stream_index, first_obs)?;
        Ok(())
    }

    /// The filters, in order.
    pub fn filters(&self) -> &[ParticleFilter<M>] {
        &self.filters
    }

    /// Threads in the pool.
    pub fn threads(&self) -> usize {
        self.threads
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), BankError> {
    if expected == got {
        Ok(())
    } else {
        Err(BankError::Length {
            what,
            expected,
            got,
        })
    }
}
