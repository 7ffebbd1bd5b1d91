//! LBF as a particle-filter [`Model`]: the SIMD kernels, and the scalar reference
//! path that does the same with the exact env's `step` and observation.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::config::LbfSpec;
use super::env::LbfEnv;
use super::guide;
use super::kernels::{self, KernelShape};
use super::mutation::{
    self, FoodRule, GROUP, IntLanes, LaneRng, MutationLanes, MutationParams, V, copy_draws,
};
use super::particles::{LbfColumns, LbfParticle, MAX_ENTITIES};
use super::spawn::PriorDraws;
use super::state::{Action, LbfState};
use crate::columns::LaneWindow;
use crate::filter::noise::unit;
use crate::filter::{
    EntityGroup, Kept, LogitKernel, Model, MutationRates, ObsLayout, Proposal, Proposed,
};
use crate::rng::uniform_index;
use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::Rng;
use std::ops::Range;
use thiserror::Error;
use wide::i8x32;

mod rebuild;

/// A spec the batched kernels cannot hold.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum LbfModelError {
    /// Too many agents or food slots for the fixed kernel scratch.
    #[error(
        "the particle filter supports at most {max} agents and {max} food slots (got {agents} and {foods})"
    )]
    TooManyEntities {
        /// The limit.
        max: usize,
        /// Agents asked for.
        agents: usize,
        /// Food slots asked for.
        foods: usize,
    },
    /// A grid side or level that does not fit the `u8` columns.
    #[error("grid sides and levels must be below 256 for the u8 particle columns")]
    TooLarge,
}

/// The LBF model with batched SIMD kernels.
#[derive(Clone, Debug)]
pub struct LbfModel {
    spec: LbfSpec,
    shape: KernelShape,
    agent_levels: (u8, u8),
    food_levels: (u8, u8),
}

impl LbfModel {
    /// The model of `spec`.
    pub fn new(spec: LbfSpec) -> Result<Self, LbfModelError> {
        let (n, nf) = (spec.players(), spec.max_num_food());
        if n > MAX_ENTITIES || nf > MAX_ENTITIES {
            return Err(LbfModelError::TooManyEntities {
                max: MAX_ENTITIES,
                agents: n,
                foods: nf,
            });
        }
        let max_pl = *spec.max_player_level().iter().max().unwrap_or(&1);
        let mut sorted_max = spec.max_player_level().to_vec();
        sorted_max.sort_unstable();
        let food_max = match spec.max_food_level() {
            Some(m) => *m.iter().max().unwrap_or(&1),
            None => sorted_max.iter().take(3).sum(),
        };
        if spec.rows() > 255 || spec.cols() > 255 || max_pl > 255 || food_max > 255 {
            return Err(LbfModelError::TooLarge);
        }
        let min_pl = *spec.min_player_level().iter().min().unwrap_or(&1);
        let food_min = *spec.min_food_level().iter().min().unwrap_or(&1);
        let shape = KernelShape {
            rows: spec.rows(),
            cols: spec.cols(),
            sight: spec.sight(),
            agents: n,
            foods: nf,
            levels: spec.config().observe_agent_levels,
            max_level: max_pl.max(food_max) as usize,
        };
        Ok(Self {
            spec,
            shape,
            agent_levels: (min_pl as u8, max_pl as u8),
            food_levels: (food_min.min(food_max) as u8, food_max as u8),
        })
    }

    /// The env spec.
    pub fn spec(&self) -> &LbfSpec {
        &self.spec
    }

    /// Where the entities sit in an observation, for the noise model's misses:
    /// the food triples, and the agent slots after the observer's own.
    pub fn obs_layout(&self) -> ObsLayout {
        lbf_obs_layout(&self.spec)
    }

    /// Whether particle `p` is valid ([`LbfModel::is_valid`]) and its food levels keep
    /// the spawn rule's tie to the agent levels too (`mutation::food_level_bounds`),
    /// as the guided filter's particles do. The paper's mutation keeps the config's
    /// range only.
    pub fn is_reachable(&self, p: &LbfParticle) -> bool {
        let params = self.mutation_params(&MutationRates::default());
        let (lo, hi) = mutation::food_level_bounds(&params, p, self.shape.agents);
        self.is_valid(p)
            && p.fl[..self.shape.foods]
                .iter()
                .all(|&l| l == 0 || (lo..=hi).contains(&i32::from(l)))
    }

    /// Whether particle `p` keeps the invariants of reachable states: its state passes
    /// [`LbfState::validate`], with no two food on one cell.
    pub fn is_valid(&self, p: &LbfParticle) -> bool {
        let mut state = LbfState::default();
        p.write_state(self.shape.agents, self.shape.foods, 0, &mut state);
        state.validate(&self.spec).is_ok()
            && (0..self.shape.foods).all(|f| {
                p.fl[f] == 0
                    || (0..f).all(|g| p.fl[g] == 0 || (p.fr[g], p.fc[g]) != (p.fr[f], p.fc[f]))
            })
    }

    /// [`LbfModel::is_valid`] read from the particle's bytes, with no state built (a
    /// start checks every particle it draws): each agent on the grid with a level, each
    /// food inside the border with no agent on it, and no two food on one cell or two
    /// steps apart (the spawn rule's spacing, as [`LbfState::validate`] checks it).
    #[inline(always)]
    fn holds_invariants(&self, p: &LbfParticle, (n, nf): (usize, usize)) -> bool {
        debug_assert_eq!((n, nf), (self.shape.agents, self.shape.foods));
        let (rows, cols) = (self.shape.rows, self.shape.cols);
        let agents_ok = (0..n)
            .all(|a| usize::from(p.ar[a]) < rows && usize::from(p.ac[a]) < cols && p.al[a] > 0);
        let food_ok = (0..nf).filter(|&f| p.fl[f] > 0).all(|f| {
            let (r, c) = (usize::from(p.fr[f]), usize::from(p.fc[f]));
            let inside = r >= 1 && c >= 1 && r + 1 < rows && c + 1 < cols;
            let free = (0..n).all(|a| (p.ar[a], p.ac[a]) != (p.fr[f], p.fc[f]));
            let apart = (0..f).filter(|&g| p.fl[g] > 0).all(|g| {
                let d = p.fr[g].abs_diff(p.fr[f]) as u32 + p.fc[g].abs_diff(p.fc[f]) as u32;
                d != 0 && d != 2
            });
            inside && free && apart
        });
        agents_ok && food_ok
    }

    /// The mutation's view of the env (with no kind firing: the init uses its cell rules).
    fn mutation_params(&self, rates: &MutationRates) -> MutationParams {
        let t = MutationParams::threshold;
        MutationParams {
            rows: self.shape.rows as i32,
            cols: self.shape.cols as i32,
            // Beyond 255 every cell of a (< 256) grid is in view; clamped so lanes hold it.
            sight: self.shape.sight.min(255) as i32,
            agent_levels: (
                i32::from(self.agent_levels.0),
                i32::from(self.agent_levels.1),
            ),
            food_levels: (i32::from(self.food_levels.0), i32::from(self.food_levels.1)),
            food_rule: match (
                self.spec.max_food_level().is_some(),
                self.spec.config().force_coop,
            ) {
                (true, _) => FoodRule::Range,
                (false, false) => FoodRule::UpToAgents,
                (false, true) => FoodRule::AtAgents,
            },
            thresholds: [t(rates.step), t(rates.attribute), t(rates.redraw)],
            dither: 1.0,
        }
    }

    /// The refill of the scalar reference path: the copies made particle by
    /// particle, then [`mutation::mutate`] on each, on the same words the lane refill
    /// draws (group by group of 16 side-by-side copies), so both give the same particles.
    fn refill_scalar(
        &self,
        batch: &mut LbfColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        let params = self.mutation_params(rates);
        let counts = (self.shape.agents, self.shape.foods);
        for (to, &from) in (at..).zip(sources) {
            let p = batch.get(from as usize);
            batch.set(to, &p);
        }
        let mut lanes = LaneRng::seeded(rng);
        let end = at + sources.len();
        for start in (at..end).step_by(GROUP) {
            let draws = lanes.draws();
            for (c, slot) in (start..end.min(start + GROUP)).enumerate() {
                let mut p = batch.get(slot);
                mutation::mutate(&params, &mut p, &copy_draws(&draws, c), counts);
                batch.set(slot, &p);
            }
        }
    }

    /// The guided proposal on every `1 / plan.share`-th particle of `slots` (rounded;
    /// from a random start), particle by particle: a rebuild
    /// ([`LbfModel::rebuilt_particle`]) at a share `plan.rebuild` of them, else
    /// [`guide::propose_one`] `plan.per_copy` times in turn; then each agent's level
    /// from the mean of its readings ([`LbfModel::levels_read`]).
    fn propose_copies(
        &self,
        batch: &mut LbfColumns,
        slots: Range<usize>,
        joint_obs: &[f32],
        reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        kernels::dispatch!(
            self.shape,
            propose_copies_shaped(self, batch, slots, joint_obs, reading_sum, plan, rng)
        )
    }

    /// Each agent's level as the mean of its own level readings in `reading_sum`
    /// (`readings` joint observations summed), rounded into the config's range; `None`
    /// without readings or when the observation holds no levels. A level is fixed
    /// within an episode and every agent reads its own at every step, so the mean of
    /// k readings is off by sigma / sqrt(k), where one reading, which a proposal takes,
    /// is off by sigma.
    fn levels_read(&self, reading_sum: &[f32], readings: u32) -> Option<[u8; MAX_ENTITIES]> {
        let (nf, len) = (self.shape.foods, self.spec.vector_obs_len());
        if readings == 0 || self.spec.agent_entry_len() != 3 {
            return None;
        }
        let (lo, hi) = (
            f32::from(self.agent_levels.0),
            f32::from(self.agent_levels.1),
        );
        let mut levels = [0u8; MAX_ENTITIES];
        for (a, level) in levels.iter_mut().enumerate().take(self.shape.agents) {
            let mean = reading_sum[a * len + 3 * nf + 2] / readings as f32;
            *level = mean.round().clamp(lo, hi) as u8;
        }
        Some(levels)
    }

    /// A particle from the reset distribution: the exact spawn procedure on a fresh seed,
    /// in `spawner` ([`LbfModel::spawner`]).
    fn prior_particle(
        &self,
        spawner: &mut PriorDraws<'_>,
        rng: &mut Xoshiro256PlusPlus,
    ) -> LbfParticle {
        spawner.particle(rng.next_u64())
    }

    /// The buffers to draw prior particles in, one set per batch drawn.
    fn spawner(&self) -> PriorDraws<'_> {
        PriorDraws::new(&self.spec)
    }

    /// Where an earlier agent's view places agent `b` (row, column, stochastically
    /// rounded), when one of agents `0..b` (already placed in `p`) shows it: its
    /// slot among that agent's others follows the index order of the ones it sees.
    fn seen_at(
        &self,
        params: &MutationParams,
        joint_obs: &[f32],
        p: &LbfParticle,
        b: usize,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<(u8, u8)> {
        let shape = self.view_shape();
        self.seen_at_with(params, shape, joint_obs, p, b, |_, _, v| {
            guide::dither(v, params.dither, rng)
        })
    }

    /// The entity counts and agent entries of this model's views.
    fn view_shape(&self) -> guide::ViewShape {
        guide::ViewShape {
            agents: self.shape.agents,
            foods: self.shape.foods,
            levels: self.shape.levels,
        }
    }

    /// [`LbfModel::seen_at`] with the reading turned into a relative coordinate by
    /// `read(viewer, axis, reading)` (axis 0: row, 1: column), first the row, then the
    /// column of each viewer tried. `shape` is [`LbfModel::view_shape`], given so that a
    /// caller specialised to a shape runs the loops on constants (inlined).
    #[inline(always)]
    fn seen_at_with(
        &self,
        params: &MutationParams,
        shape: guide::ViewShape,
        joint_obs: &[f32],
        p: &LbfParticle,
        b: usize,
        mut read: impl FnMut(usize, usize, f32) -> i32,
    ) -> Option<(u8, u8)> {
        let (nf, s) = (shape.foods, self.shape.sight as i32);
        let (rows, cols) = (self.shape.rows as i32, self.shape.cols as i32);
        let (len, width) = (shape.obs_len(), shape.agent_width());
        for a in 0..b {
            let o = &joint_obs[a * len..(a + 1) * len];
            let (pr, pc) = (i32::from(p.ar[a]), i32::from(p.ac[a]));
            let origin = (pr - s.min(pr), pc - s.min(pc));
            let seen = (0..b).filter(|&c| c != a && guide::sees(params, p, c, origin));
            let slot = 1 + seen.count();
            let at = 3 * nf + slot * width;
            if at + 1 >= o.len() || o[at] < -0.5 || o[at + 1] < -0.5 {
                continue;
            }
            let r = origin.0 + read(a, 0, o[at]);
            let c = origin.1 + read(a, 1, o[at + 1]);
            if (0..rows).contains(&r) && (0..cols).contains(&c) {
                return Some((r as u8, c as u8));
            }
        }
        None
    }

    /// A cell where the spawn rule allows a food and no agent of `p` sees it, drawn
    /// uniformly inside the border (up to 64 tries: `None` when the views cover it all).
    fn unseen_food_cell(
        &self,
        rules: &MutationParams,
        p: &LbfParticle,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<(u8, u8)> {
        let (n, nf) = (self.shape.agents, self.shape.foods);
        let (rows, cols) = (self.shape.rows, self.shape.cols);
        if rows < 3 || cols < 3 {
            return None;
        }
        (0..64).find_map(|_| {
            let r = 1 + uniform_index(rng, rows - 2);
            let c = 1 + uniform_index(rng, cols - 2);
            let (ri, ci) = (r as i32, c as i32);
            (!mutation::seen_by_any(rules, p, ri, ci, n)
                && mutation::food_cell_ok(rules, p, ri, ci, usize::MAX, (n, nf)))
            .then_some((r as u8, c as u8))
        })
    }

    /// Every particle of `batch` from [`LbfModel::observed_particle`].
    fn fill_observed(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        placed: Option<f32>,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        kernels::dispatch!(
            self.shape,
            fill_observed_shaped(self, batch, joint_obs, placed, rng)
        )
    }

    /// A prior particle moved to agree with the first joint observation: each agent's
    /// own level and its position where the view pins it down (near the top/left
    /// edges the local coordinate is the absolute one), then the food each agent
    /// sees placed relative to it; prior food that an agent would see is dropped.
    /// `placed`, the guided variant's start: an agent an earlier agent sees goes where
    /// that one sees it, and an agent's own coordinates are drawn by their prior as well
    /// as the reading ([`guide::dither_own`]), both dithered at the width it holds
    /// ([`crate::filter::Guided::dither`]); `None` is the paper variant's start.
    ///
    /// `(n, nf)` are the shape's entity counts, given so that a caller specialised to a
    /// shape runs the loops on constants (inlined).
    #[inline(always)]
    fn observed_particle(
        &self,
        (n, nf): (usize, usize),
        spawner: &mut PriorDraws<'_>,
        joint_obs: &[f32],
        placed: Option<f32>,
        rng: &mut Xoshiro256PlusPlus,
    ) -> LbfParticle {
        debug_assert_eq!((n, nf), (self.shape.agents, self.shape.foods));
        let s = self.shape.sight;
        let (rows, cols) = (self.shape.rows, self.shape.cols);
        let len = self.spec.vector_obs_len();
        let width = self.spec.agent_entry_len();
        // Dithered rounding: floor or ceil with probability by proximity, so particles
        // spread over the integer states a noisy value is close to.
        let round = |v: f32, hi: usize, rng: &mut Xoshiro256PlusPlus| {
            (v + unit(rng) as f32 - 0.5).round().clamp(0.0, hi as f32) as usize
        };
        let placed_together = placed.is_some();
        let cell_rules = MutationParams {
            dither: placed.unwrap_or(1.0),
            ..self.mutation_params(&MutationRates::default())
        };
        let prior = self.prior_particle(spawner, rng);
        let mut p = prior;
        for a in 0..n {
            let o = &joint_obs[a * len..(a + 1) * len];
            let self_slot = 3 * nf;
            let pin = |local: usize, side: usize, rng: &mut Xoshiro256PlusPlus| {
                if local < s.min(side - 1) {
                    local
                } else {
                    s.min(side - 1) + uniform_index(rng, side - s.min(side - 1))
                }
            };
            // The guided start weighs the reading by the coordinate's prior as well.
            let own = |v: f32, side: usize, rng: &mut Xoshiro256PlusPlus| {
                if placed_together {
                    let local = guide::dither_own(v, side as i32, s as i32, cell_rules.dither, rng);
                    local.clamp(0, side as i32 - 1) as usize
                } else {
                    round(v, side - 1, rng)
                }
            };
            let local = own(o[self_slot], rows, rng);
            p.ar[a] = pin(local, rows, rng) as u8;
            let local = own(o[self_slot + 1], cols, rng);
            p.ac[a] = pin(local, cols, rng) as u8;
            if placed_together
                && let Some((r, c)) = self.seen_at(&cell_rules, joint_obs, &p, a, rng)
            {
                (p.ar[a], p.ac[a]) = (r, c);
            }
            if width == 3 {
                let (lo, hi) = self.agent_levels;
                p.al[a] =
                    round(o[self_slot + 2], 255, rng).clamp(usize::from(lo), usize::from(hi)) as u8;
            }
        }
        for f in 0..nf {
            p.fl[f] = 0;
        }
        let mut next = 0;
        for a in 0..n {
            let o = &joint_obs[a * len..(a + 1) * len];
            let (or, oc) = (
                usize::from(p.ar[a]).saturating_sub(s),
                usize::from(p.ac[a]).saturating_sub(s),
            );
            for k in 0..nf {
                let level = round(o[3 * k + 2], 255, rng);
                if level < 1 || next >= nf {
                    continue;
                }
                let r = (or + round(o[3 * k], rows, rng)).min(rows - 1) as u8;
                let c = (oc + round(o[3 * k + 1], cols, rng)).min(cols - 1) as u8;
                let (lo, hi) = self.food_levels;
                let level = level.clamp(usize::from(lo.max(1)), usize::from(hi)) as u8;
                let duplicate = (0..next).any(|g| (p.fr[g], p.fc[g]) == (r, c));
                if !duplicate
                    && mutation::food_cell_ok(
                        &cell_rules,
                        &p,
                        r.into(),
                        c.into(),
                        usize::MAX,
                        (n, nf),
                    )
                {
                    (p.fr[next], p.fc[next], p.fl[next]) = (r, c, level);
                    next += 1;
                }
            }
        }
        let mut dropped = 0u32;
        for f in 0..nf {
            let (r, c) = (prior.fr[f], prior.fc[f]);
            if next < nf
                && prior.fl[f] > 0
                && !mutation::seen_by_any(&cell_rules, &p, r.into(), c.into(), n)
                && mutation::food_cell_ok(&cell_rules, &p, r.into(), c.into(), usize::MAX, (n, nf))
            {
                (p.fr[next], p.fc[next], p.fl[next]) = (r, c, prior.fl[f]);
                next += 1;
            } else if prior.fl[f] > 0 {
                dropped |= 1 << f;
            }
        }
        if placed_together {
            // A dropped prior food still counts: the episode spawned it somewhere no
            // agent sees, and a particle without it could never show it later. Its level
            // is a draw of the spawn rule (which does not depend on the cell); its cell
            // is drawn again, out of every view.
            for f in (0..nf).filter(|&f| dropped >> f & 1 == 1) {
                if next >= nf {
                    break;
                }
                if let Some((r, c)) = self.unseen_food_cell(&cell_rules, &p, rng) {
                    (p.fr[next], p.fc[next], p.fl[next]) = (r, c, prior.fl[f]);
                    next += 1;
                }
            }
        }
        // Agents placed on food by their own views give way to the food.
        for a in 0..n {
            if !mutation::agent_cell_ok(&cell_rules, &p, a, p.ar[a].into(), p.ac[a].into(), (n, nf))
            {
                (p.ar[a], p.ac[a]) = (prior.ar[a], prior.ac[a]);
                if !mutation::agent_cell_ok(
                    &cell_rules,
                    &p,
                    a,
                    p.ar[a].into(),
                    p.ac[a].into(),
                    (n, nf),
                ) {
                    for f in 0..nf {
                        if p.fl[f] > 0 && (p.fr[f], p.fc[f]) == (p.ar[a], p.ac[a]) {
                            p.fl[f] = 0;
                        }
                    }
                }
            }
        }
        if placed_together {
            mutation::fit_food_levels(&cell_rules, &mut p, (n, nf));
        }
        if self.holds_invariants(&p, (n, nf)) {
            p
        } else {
            prior
        }
    }
}

/// [`Model::compact`] for `N` agents and `F` food slots: the column count a constant,
/// so the byte shuffles of a chunk unroll over the columns.
fn compact_shaped<const N: usize, const F: usize, const A: usize, const G: usize>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    kept: &Kept<'_>,
) {
    let (n, nf) = kernels::counts::<N, F>(&model.shape);
    let count = batch.compact_columns(kept.mask, 3 * (n + nf));
    debug_assert_eq!(count, kept.len);
}

/// [`LbfModel::fill_observed`] for one shape (`kernels::dispatch!`); `A` and `G` are
/// unused here.
fn fill_observed_shaped<const N: usize, const F: usize, const A: usize, const G: usize>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    joint_obs: &[f32],
    placed: Option<f32>,
    rng: &mut Xoshiro256PlusPlus,
) {
    let counts = kernels::counts::<N, F>(&model.shape);
    let mut spawner = model.spawner();
    // The stream as a local, so that its state can stay out of memory between draws;
    // the same draws in the same order.
    let mut stream = rng.clone();
    for i in 0..batch.len() {
        let p = model.observed_particle(counts, &mut spawner, joint_obs, placed, &mut stream);
        batch.set_counted(i, &p, counts);
    }
    *rng = stream;
}

/// [`LbfModel::propose_copies`] for one shape (`kernels::dispatch!`; `A` and `G` are
/// unused here): the entity counts are constants in the inlined view, proposal and
/// rebuild, so their loops over a view unroll.
fn propose_copies_shaped<const N: usize, const F: usize, const A: usize, const G: usize>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    slots: Range<usize>,
    joint_obs: &[f32],
    reading_sum: &[f32],
    plan: Proposal,
    rng: &mut Xoshiro256PlusPlus,
) -> Proposed {
    // Whether views carry agent levels sets a view's length: as a constant, the loops
    // over a view unroll.
    let propose = if model.shape.levels {
        propose_copies_viewed::<N, F, true>
    } else {
        propose_copies_viewed::<N, F, false>
    };
    propose(model, batch, slots, joint_obs, reading_sum, plan, rng)
}

/// [`propose_copies_shaped`] for views with (`LEVELS`) or without agent levels.
fn propose_copies_viewed<const N: usize, const F: usize, const LEVELS: bool>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    slots: Range<usize>,
    joint_obs: &[f32],
    reading_sum: &[f32],
    plan: Proposal,
    rng: &mut Xoshiro256PlusPlus,
) -> Proposed {
    let (n, nf) = kernels::counts::<N, F>(&model.shape);
    let params = MutationParams {
        dither: plan.dither,
        ..model.mutation_params(&MutationRates::default())
    };
    let shape = guide::ViewShape {
        agents: n,
        foods: nf,
        levels: LEVELS,
    };
    // Every copy, mutated or not, within the spawn rule's food levels.
    mutation::fit_food_levels_columns(&params, batch, slots.clone());
    let Some(stride) = crate::filter::proposal_stride(plan.share) else {
        return Proposed::NONE;
    };
    let levels = model.levels_read(reading_sum, plan.readings);
    // The stream as a local, so that its state stays out of memory between draws
    // (through `&mut` it is written back after each); the same draws in the same order.
    let mut stream = rng.clone();
    let caller = rng;
    let rng = &mut stream;
    let mut view = [0.0f32; guide::MAX_VIEW];
    let first = slots.start + uniform_index(rng, stride);
    // The agent levels as read (a loop, not `copy_from_slice`: a few bytes, no call).
    let read_levels = |p: &mut LbfParticle| {
        if let Some(levels) = &levels {
            for (l, &v) in p.al.iter_mut().zip(levels).take(n) {
                *l = v;
            }
        }
    };
    for i in (first..slots.end).step_by(stride) {
        let drawn = batch.get_counted(i, (n, nf));
        let mut p = drawn;
        // The food levels' bounds follow the agent levels the copy ends with.
        read_levels(&mut p);
        // No draw at a share of 0, so a plan without rebuilds draws as before.
        if plan.rebuild > 0.0 && (unit(rng) as f32) < plan.rebuild {
            if let Some(q) =
                model.rebuilt_particle(&params, shape, &p, joint_obs, plan.keep_within, rng)
            {
                p = q;
            }
        } else {
            for _ in 0..plan.per_copy {
                guide::propose_one(&params, shape, &mut p, joint_obs, &mut view, rng);
            }
        }
        read_levels(&mut p);
        mutation::fit_food_levels(&params, &mut p, (n, nf));
        // Many proposals leave the copy as it was (the reading rounds to its value).
        if p != drawn {
            batch.set_counted(i, &p, (n, nf));
        }
    }
    *caller = stream;
    Proposed {
        first,
        stride,
        end: slots.end,
    }
}

/// [`Model::refill`] for `N` agents and `F` food slots (`DYN`: the shape's counts):
/// the sources are copied onto slots `at..`, then the side-by-side copies are mutated
/// in lanes, 32 at a time in `i8` lanes when every value fits them (grids and levels up
/// to 127), else 16 at a time in `i16` lanes. Both take the same draws (see
/// [`MutationLanes::decide`]), so they give the same particles.
fn refill_shaped<const N: usize, const F: usize, const A: usize, const G: usize>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    sources: &[u32],
    at: usize,
    rates: &MutationRates,
    rng: &mut Xoshiro256PlusPlus,
) {
    batch.copy_lanes_to(sources, at);
    let copies = at..at + sources.len();
    let params = model.mutation_params(rates);
    if model.shape.byte_lanes() {
        mutate_copies::<i8x32, N, F, A, G>(model, batch, copies, &params, rng);
    } else {
        mutate_copies::<V, N, F, A, G>(model, batch, copies, &params, rng);
    }
}

/// The lane mutation of the side-by-side copies `copies`, `L::WIDTH` at a time: each
/// column's bytes loaded as lanes, [`mutation::mutate_lanes`], and stored back, so no
/// lane is gathered or scattered.
#[inline(always)]
fn mutate_copies<
    L: MutationLanes,
    const N: usize,
    const F: usize,
    const A: usize,
    const G: usize,
>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    copies: std::ops::Range<usize>,
    params: &MutationParams,
    rng: &mut Xoshiro256PlusPlus,
) {
    let (n, nf) = kernels::counts::<N, F>(&model.shape);
    // Larger sights see no more cells, and sight + 1 must fit the lanes.
    let params = &MutationParams {
        sight: params.sight.min(L::FULL_SIGHT as i32),
        ..*params
    };
    let mut lanes = LaneRng::seeded(rng);
    // The column count as the shape's constant, so the window's column checks fold.
    let layout = (batch.stride(), 3 * (n + nf));
    assert_eq!(layout.1, batch.columns(), "batch and shape differ");
    // The padded buffer: a short last group reads (never writes) up to 31 lanes past
    // the copies, at most into the 64-byte tail block after the last column.
    let data = batch.padded_bytes_mut();
    let width = L::WIDTH;
    for start in copies.clone().step_by(width) {
        let len = width.min(copies.end - start);
        let mut window = LaneWindow::new(&mut *data, layout, start, width);
        let mut p = IntLanes::<L, A, G>::load(|c| L::load(window.get(c)), (n, nf));
        mutation::mutate_lanes(params, &mut p, &mut lanes, (n, nf));
        p.store(|c, v| v.store(&mut window.get_mut(c)[..len]), (n, nf));
    }
}

/// The entity layout of an LBF vector observation (see [`LbfModel::obs_layout`]).
pub fn lbf_obs_layout(spec: &LbfSpec) -> ObsLayout {
    let nf = spec.max_num_food();
    let agent_pad = if spec.agent_entry_len() == 3 {
        vec![-1.0, -1.0, 0.0]
    } else {
        vec![-1.0, -1.0]
    };
    ObsLayout {
        groups: vec![
            EntityGroup {
                offset: 0,
                slots: nf,
                padding: vec![-1.0, -1.0, 0.0],
                first_missable: 0,
            },
            EntityGroup {
                offset: 3 * nf,
                slots: spec.players(),
                padding: agent_pad,
                first_missable: 1,
            },
        ],
        binary: Vec::new(),
    }
}

impl Model for LbfModel {
    type Batch = LbfColumns;
    type Action = Action;
    type State = LbfState;
    type Scratch = ();

    fn n_agents(&self) -> usize {
        self.shape.agents
    }

    fn obs_len(&self) -> usize {
        self.spec.vector_obs_len()
    }

    fn new_batch(&self, particles: usize) -> LbfColumns {
        LbfColumns::new(particles, self.shape.agents, self.shape.foods)
    }

    fn sample_prior(&self, batch: &mut LbfColumns, rng: &mut Xoshiro256PlusPlus) {
        let mut spawner = self.spawner();
        for i in 0..batch.len() {
            let p = self.prior_particle(&mut spawner, rng);
            batch.set(i, &p);
        }
    }

    fn sample_from_observation(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.fill_observed(batch, joint_obs, None, rng);
    }

    /// As [`Model::sample_from_observation`], and an agent an earlier agent sees is
    /// placed where that agent sees it ([`LbfModel::seen_at`]).
    fn sample_guided(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        dither: f32,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.fill_observed(batch, joint_obs, Some(dither), rng);
    }

    fn motion(&self, batch: &mut LbfColumns, joint_action: &[Action]) {
        kernels::motion(&self.shape, batch, joint_action);
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &LbfColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        kernels::logits(&self.shape, kernel, batch, joint_obs, logits);
    }

    fn logits_from_with(
        &self,
        kernel: LogitKernel,
        batch: &LbfColumns,
        from: usize,
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        kernels::logits_from(&self.shape, kernel, batch, from, joint_obs, logits);
    }

    /// The listed particles' bytes gathered into lanes ([`kernels::logits_listed`]).
    fn logits_listed_with(
        &self,
        kernel: LogitKernel,
        batch: &LbfColumns,
        list: &[u32],
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        kernels::logits_listed(&self.shape, kernel, batch, list, joint_obs, logits);
    }

    /// One pass: each group of lanes moved and observed while in registers.
    fn motion_logits_with(
        &self,
        kernel: LogitKernel,
        batch: &mut LbfColumns,
        joint_action: &[Action],
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        kernels::motion_logits(&self.shape, kernel, batch, joint_action, joint_obs, logits);
    }

    fn propose(
        &self,
        batch: &mut LbfColumns,
        slots: Range<usize>,
        joint_obs: &[f32],
        reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        self.propose_copies(batch, slots, joint_obs, reading_sum, plan, rng)
    }

    /// The compaction works from the mask alone.
    const KEPT_LIST: bool = false;

    fn compact(&self, batch: &mut LbfColumns, kept: &Kept<'_>) {
        kernels::dispatch!(self.shape, compact_shaped(self, batch, kept))
    }

    fn refill(
        &self,
        batch: &mut LbfColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        kernels::dispatch!(
            self.shape,
            refill_shaped(self, batch, sources, at, rates, rng)
        )
    }

    fn gather(&self, src: &LbfColumns, indices: &[u32], dst: &mut LbfColumns) {
        dst.gather_from(src, indices);
    }

    fn same_particle(&self, a: &LbfColumns, i: usize, b: &LbfColumns, j: usize) -> bool {
        a.get(i) == b.get(j)
    }

    fn state(&self, batch: &LbfColumns, i: usize) -> LbfState {
        batch
            .get(i)
            .to_state(self.shape.agents, self.shape.foods, 0)
    }

    fn key(&self, batch: &LbfColumns, i: usize, out: &mut Vec<u8>) {
        let p = batch.get(i);
        for a in 0..self.shape.agents {
            out.extend_from_slice(&[p.ar[a], p.ac[a], p.al[a]]);
        }
        let mut food = [(u8::MAX, u8::MAX, 0u8); MAX_ENTITIES];
        for f in 0..self.shape.foods {
            if p.fl[f] > 0 {
                food[f] = (p.fr[f], p.fc[f], p.fl[f]);
            }
        }
        food[..self.shape.foods].sort_unstable();
        for &(r, c, l) in &food[..self.shape.foods] {
            out.extend_from_slice(&[r, c, l]);
        }
    }

    fn bytes_per_particle(&self) -> usize {
        3 * (self.shape.agents + self.shape.foods)
    }
}

/// The scalar reference path: the same update, particle by particle, with the exact
/// env's `step` and vector observation. Slow on purpose; the batched kernels are
/// tested and measured against it.
#[derive(Clone, Debug)]
pub struct LbfScalarModel {
    inner: LbfModel,
}

impl LbfScalarModel {
    /// The scalar model of `spec`.
    pub fn new(spec: LbfSpec) -> Result<Self, LbfModelError> {
        Ok(Self {
            inner: LbfModel::new(spec)?,
        })
    }
}

impl Model for LbfScalarModel {
    type Batch = LbfColumns;
    type Action = Action;
    type State = LbfState;
    type Scratch = ();

    fn n_agents(&self) -> usize {
        self.inner.n_agents()
    }
    fn obs_len(&self) -> usize {
        self.inner.obs_len()
    }
    fn new_batch(&self, particles: usize) -> LbfColumns {
        self.inner.new_batch(particles)
    }
    fn sample_prior(&self, batch: &mut LbfColumns, rng: &mut Xoshiro256PlusPlus) {
        self.inner.sample_prior(batch, rng)
    }
    fn sample_from_observation(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.sample_from_observation(batch, joint_obs, rng)
    }

    fn sample_guided(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        dither: f32,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.sample_guided(batch, joint_obs, dither, rng)
    }

    fn motion(&self, batch: &mut LbfColumns, joint_action: &[Action]) {
        let (n, nf) = (self.inner.shape.agents, self.inner.shape.foods);
        let mut env = LbfEnv::new(self.inner.spec.clone(), 0);
        let mut state = LbfState::default();
        for i in 0..batch.len() {
            let before = batch.get(i);
            before.write_state(n, nf, 0, &mut state);
            // Particles keep the invariants (mutation and init check them), so this holds.
            if env.set_state(&state).is_ok() && env.step(joint_action).is_ok() {
                env.state_into(&mut state);
                // Written back slot by slot, as the lanes do: agents keep their index,
                // and a food keeps its slot, its level dropping to 0 once eaten (food
                // never moves in a step), so both paths mutate the same slots later.
                let mut after = before;
                for (a, (pos, &level)) in state.positions.iter().zip(&state.levels).enumerate() {
                    (after.ar[a], after.ac[a]) = (pos.row as u8, pos.col as u8);
                    after.al[a] = level.min(255) as u8;
                }
                for f in 0..nf {
                    let at = (usize::from(before.fr[f]), usize::from(before.fc[f]));
                    let still = state
                        .food
                        .iter()
                        .find(|food| (food.pos.row, food.pos.col) == at);
                    if before.fl[f] > 0 {
                        after.fl[f] = still.map_or(0, |food| food.level.min(255) as u8);
                    }
                }
                batch.set(i, &after);
            }
        }
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &LbfColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        let (n, nf) = (self.inner.shape.agents, self.inner.shape.foods);
        let len = self.inner.obs_len();
        let mut env = LbfEnv::new(self.inner.spec.clone(), 0);
        let mut state = LbfState::default();
        let mut h = vec![0.0f32; len];
        for (i, out) in logits.iter_mut().enumerate().take(batch.len()) {
            batch.get(i).write_state(n, nf, 0, &mut state);
            let _ = env.set_state(&state);
            // -0.0, as the lanes start (the identity of both sums).
            let mut logit = -0.0f32;
            for j in 0..n {
                env.vector_observation_into(j, &mut h);
                let mut d2 = 0.0f32;
                for (hv, ov) in h.iter().zip(&joint_obs[j * len..(j + 1) * len]) {
                    let d = hv - ov;
                    d2 += d * d;
                }
                match kernel {
                    LogitKernel::Paper => logit += 1.0 / (1.0 + d2).sqrt(),
                    LogitKernel::NegSquaredDistance => logit -= d2,
                }
            }
            *out = logit;
        }
    }

    fn compact(&self, batch: &mut LbfColumns, kept: &Kept<'_>) {
        for (t, &i) in kept.indices.iter().enumerate() {
            let p = batch.get(i as usize);
            batch.set(t, &p);
        }
    }

    fn refill(
        &self,
        batch: &mut LbfColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.refill_scalar(batch, sources, at, rates, rng)
    }
    fn propose(
        &self,
        batch: &mut LbfColumns,
        slots: Range<usize>,
        joint_obs: &[f32],
        reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        self.inner
            .propose_copies(batch, slots, joint_obs, reading_sum, plan, rng)
    }

    fn gather(&self, src: &LbfColumns, indices: &[u32], dst: &mut LbfColumns) {
        self.inner.gather(src, indices, dst)
    }
    fn state(&self, batch: &LbfColumns, i: usize) -> LbfState {
        self.inner.state(batch, i)
    }
    fn key(&self, batch: &LbfColumns, i: usize, out: &mut Vec<u8>) {
        self.inner.key(batch, i, out)
    }
    fn bytes_per_particle(&self) -> usize {
        self.inner.bytes_per_particle()
    }
}

/// Weighted per-cell marginals of a particle set (docs/filter.md, Estimates), row-major `rows*cols`.
#[derive(Clone, Debug, PartialEq)]
pub struct LbfMarginals {
    /// Probability that a food item stands on each cell.
    pub food: Vec<f64>,
    /// Per agent, the probability of standing on each cell.
    pub agents: Vec<Vec<f64>>,
}

impl LbfModel {
    /// Weighted marginals: the normalised weight vector (1 x J) times the J x cells
    /// indicator matrix of each entity kind, as `faer` matrix products.
    pub fn marginals(&self, batch: &LbfColumns, weights: &[f32]) -> LbfMarginals {
        use faer::linalg::matmul::matmul;
        use faer::{Accum, Mat, Par};
        let (rows, cols) = (self.shape.rows, self.shape.cols);
        let cells = rows * cols;
        let j = batch.len().min(weights.len());
        let total: f64 = weights[..j].iter().map(|&w| f64::from(w)).sum();
        let w = Mat::<f64>::from_fn(1, j, |_, i| {
            f64::from(weights[i]) / total.max(f64::MIN_POSITIVE)
        });
        // One indicator column block per entity kind: food, then agent 0, 1, ...
        let kinds = 1 + self.shape.agents;
        let mut indicator = Mat::<f64>::zeros(j, kinds * cells);
        for i in 0..j {
            let p = batch.get(i);
            for f in 0..self.shape.foods {
                if p.fl[f] > 0 {
                    indicator[(i, usize::from(p.fr[f]) * cols + usize::from(p.fc[f]))] = 1.0;
                }
            }
            for a in 0..self.shape.agents {
                indicator[(
                    i,
                    (1 + a) * cells + usize::from(p.ar[a]) * cols + usize::from(p.ac[a]),
                )] = 1.0;
            }
        }
        let mut out = Mat::<f64>::zeros(1, kinds * cells);
        matmul(
            out.as_mut(),
            Accum::Replace,
            w.as_ref(),
            indicator.as_ref(),
            1.0,
            Par::Seq,
        );
        let block = |k: usize| {
            (0..cells)
                .map(|c| out[(0, k * cells + c)])
                .collect::<Vec<f64>>()
        };
        LbfMarginals {
            food: block(0),
            agents: (1..kinds).map(block).collect(),
        }
    }
}

#[cfg(test)]
mod marginal_tests {
    use super::*;
    use crate::envs::lbf::{Food, LbfConfig, Pos};

    #[test]
    fn marginals_by_hand() {
        let spec = LbfConfig::new(2, 1, 1, 1, None, (5, 5), 2, 4, 50, false)
            .validate()
            .unwrap();
        let model = LbfModel::new(spec).unwrap();
        let mut batch = model.new_batch(2);
        let state = |a0: (usize, usize), food: &[(usize, usize)]| LbfState {
            current_step: 0,
            positions: vec![Pos::new(a0.0, a0.1), Pos::new(4, 4)],
            levels: vec![1, 1],
            food: food
                .iter()
                .map(|&(r, c)| Food {
                    pos: Pos::new(r, c),
                    level: 1,
                })
                .collect(),
            food_spawned: 2,
            game_over: false,
        };
        batch.set(0, &LbfParticle::from_state(&state((0, 0), &[(2, 2)])));
        batch.set(
            1,
            &LbfParticle::from_state(&state((0, 1), &[(2, 2), (1, 3)])),
        );
        // Weights 3 : 1 -> 0.75 and 0.25 (to f32 precision).
        let m = model.marginals(&batch, &[0.3, 0.1]);
        let at = |v: &[f64], r: usize, c: usize| v[r * 5 + c];
        assert!((at(&m.food, 2, 2) - 1.0).abs() < 1e-6);
        assert!((at(&m.food, 1, 3) - 0.25).abs() < 1e-6);
        assert!((at(&m.agents[0], 0, 0) - 0.75).abs() < 1e-6);
        assert!((at(&m.agents[0], 0, 1) - 0.25).abs() < 1e-6);
        assert!((at(&m.agents[1], 4, 4) - 1.0).abs() < 1e-6);
        assert!((m.agents[0].iter().sum::<f64>() - 1.0).abs() < 1e-6);
    }
}

#[cfg(test)]
mod invariant_tests {
    use super::*;
    use crate::rng::uniform_index;

    #[test]
    fn the_bytewise_check_agrees_with_the_state_check() {
        // Random particles around the border, with levels of 0, food on agents, food on
        // food and food one and two steps apart: `holds_invariants` against `is_valid`
        // (the state built and validated), case by case.
        let mut rng = crate::rng::stream(21, 4);
        let (mut valid, mut invalid) = (0, 0);
        for id in [
            "Foraging-8x8-2p-2f-v3",
            "Foraging-2s-10x10-3p-3f-v3",
            "Foraging-5x5-2p-1f-v3",
        ] {
            let spec = crate::envs::lbf::parse_lbf_id(id)
                .unwrap()
                .validate()
                .unwrap();
            let model = LbfModel::new(spec).unwrap();
            let (n, nf) = (model.shape.agents, model.shape.foods);
            let (rows, cols) = (model.shape.rows, model.shape.cols);
            for case in 0..20_000 {
                let mut p = LbfParticle::default();
                // Cells in a corner of the grid half the time, so that entities meet.
                let span = |side: usize, rng: &mut _| {
                    if case % 2 == 0 {
                        uniform_index(rng, side + 1)
                    } else {
                        uniform_index(rng, 4)
                    }
                };
                for a in 0..n {
                    p.ar[a] = span(rows, &mut rng) as u8;
                    p.ac[a] = span(cols, &mut rng) as u8;
                    p.al[a] = uniform_index(&mut rng, 3) as u8 + u8::from(case % 5 != 0);
                }
                for f in 0..nf {
                    p.fr[f] = span(rows, &mut rng) as u8;
                    p.fc[f] = span(cols, &mut rng) as u8;
                    p.fl[f] = uniform_index(&mut rng, 3) as u8;
                }
                let want = model.is_valid(&p);
                assert_eq!(
                    model.holds_invariants(&p, (n, nf)),
                    want,
                    "{id}, case {case}: {p:?}"
                );
                if want {
                    valid += 1;
                } else {
                    invalid += 1;
                }
            }
        }
        // Both answers come up often enough to mean something.
        assert!(
            valid > 5_000 && invalid > 5_000,
            "{valid} valid, {invalid} invalid"
        );
    }
}
