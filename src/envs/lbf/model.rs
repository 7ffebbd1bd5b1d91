//! LBF as a particle-filter [`Model`]: the SIMD kernels, and the scalar reference
//! path that does the same with the exact env's `step` and observation.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::config::LbfSpec;
use super::env::LbfEnv;
use super::kernels::{self, KernelShape};
use super::particles::{LbfColumns, LbfParticle, MAX_ENTITIES};
use super::state::{Action, LbfState};
use crate::filter::noise::unit;
use crate::filter::{EntityGroup, Model, MutationRates, ObsLayout};
use crate::rng::uniform_index;
use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::Rng;
use thiserror::Error;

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

    /// Whether particle `p` keeps the invariants of reachable states.
    pub fn is_valid(&self, p: &LbfParticle) -> bool {
        p.to_state(self.shape.agents, self.shape.foods, 0)
            .validate(&self.spec)
            .is_ok()
            && (0..self.shape.foods).all(|f| {
                p.fl[f] == 0
                    || (0..f).all(|g| p.fl[g] == 0 || (p.fr[g], p.fc[g]) != (p.fr[f], p.fc[f]))
            })
    }

    /// Whether one of the first `n` agents sees cell `(r, c)`. The entity counts
    /// are parameters so the refill's constant counts unroll the loops.
    #[inline(always)]
    fn seen_by_any(&self, p: &LbfParticle, r: u8, c: u8, n: usize) -> bool {
        let s = self.shape.sight;
        (0..n)
            .any(|a| usize::from(p.ar[a].abs_diff(r)) <= s && usize::from(p.ac[a].abs_diff(c)) <= s)
    }

    /// The spawn spacing rule against the other live foods (excluding slot `skip`).
    #[inline(always)]
    fn food_cell_ok(
        &self,
        p: &LbfParticle,
        r: u8,
        c: u8,
        skip: usize,
        (n, nf): (usize, usize),
    ) -> bool {
        let (rows, cols) = (self.shape.rows as u8, self.shape.cols as u8);
        if r == 0 || c == 0 || r + 1 >= rows || c + 1 >= cols {
            return false;
        }
        if (0..n).any(|a| (p.ar[a], p.ac[a]) == (r, c)) {
            return false;
        }
        (0..nf).filter(|&g| g != skip && p.fl[g] > 0).all(|g| {
            let (dr, dc) = (p.fr[g].abs_diff(r), p.fc[g].abs_diff(c));
            let near = (dr <= 1 && dc <= 1) || (dr == 0 && dc <= 2) || (dc == 0 && dr <= 2);
            !near
        })
    }

    #[inline(always)]
    fn agent_cell_ok(
        &self,
        p: &LbfParticle,
        a: usize,
        r: u8,
        c: u8,
        (n, nf): (usize, usize),
    ) -> bool {
        usize::from(r) < self.shape.rows
            && usize::from(c) < self.shape.cols
            && (0..nf).all(|f| p.fl[f] == 0 || (p.fr[f], p.fc[f]) != (r, c))
            && (0..n).all(|b| b == a || (p.ar[b], p.ac[b]) != (r, c))
    }

    /// One mutated copy (DESIGN.md §2.5), every change kept inside reachable states.
    /// `fire` says which kinds apply (step, attribute, redraw); `bits` are spare random bits;
    /// `counts` are the agents and food slots. Every value changed is also handed to
    /// `commit` with its column (in [`LbfColumns`] order), so the caller writes back
    /// only what changed.
    #[inline(always)]
    fn mutate_one(
        &self,
        p: &mut LbfParticle,
        fire: [bool; 3],
        bits: u64,
        rng: &mut Xoshiro256PlusPlus,
        counts: (usize, usize),
        mut commit: impl FnMut(usize, u8),
    ) {
        let (n, nf) = counts;
        let (agent_row, agent_col, agent_level) = (0, n, 2 * n);
        let (food_row, food_col, food_level) = (3 * n, 3 * n + nf, 3 * n + 2 * nf);
        let live: u32 = (0..nf).map(|f| u32::from(p.fl[f] > 0)).sum();
        // An agent, or the k-th live food.
        let pick = |p: &LbfParticle, rng: &mut Xoshiro256PlusPlus| {
            let k = uniform_index(rng, n + live as usize);
            if k < n {
                (true, k)
            } else {
                (false, nth_live(p, nf, k - n))
            }
        };
        if fire[0] {
            let (is_agent, e) = pick(p, rng);
            let (dr, dc) = [(-1i16, 0i16), (1, 0), (0, -1), (0, 1)][(bits & 3) as usize];
            if is_agent {
                let (r, c) = (i16::from(p.ar[e]) + dr, i16::from(p.ac[e]) + dc);
                if r >= 0 && c >= 0 && self.agent_cell_ok(p, e, r as u8, c as u8, counts) {
                    (p.ar[e], p.ac[e]) = (r as u8, c as u8);
                    commit(agent_row + e, r as u8);
                    commit(agent_col + e, c as u8);
                }
            } else {
                let (r, c) = (i16::from(p.fr[e]) + dr, i16::from(p.fc[e]) + dc);
                if r >= 0 && c >= 0 && self.food_cell_ok(p, r as u8, c as u8, e, counts) {
                    (p.fr[e], p.fc[e]) = (r as u8, c as u8);
                    commit(food_row + e, r as u8);
                    commit(food_col + e, c as u8);
                }
            }
        }
        if fire[1] {
            let (is_agent, e) = pick(p, rng);
            let up = bits & 4 != 0;
            let (level, (lo, hi), column) = if is_agent {
                (&mut p.al[e], self.agent_levels, agent_level + e)
            } else {
                (&mut p.fl[e], self.food_levels, food_level + e)
            };
            if up && *level < hi {
                *level += 1;
                commit(column, *level);
            } else if !up && *level > lo.max(1) {
                *level -= 1;
                commit(column, *level);
            }
        }
        if fire[2] && live > 0 {
            let f = nth_live(p, nf, uniform_index(rng, live as usize));
            if !self.seen_by_any(p, p.fr[f], p.fc[f], n) {
                for _ in 0..8 {
                    let r = 1 + uniform_index(rng, self.shape.rows - 2) as u8;
                    let c = 1 + uniform_index(rng, self.shape.cols - 2) as u8;
                    if !self.seen_by_any(p, r, c, n) && self.food_cell_ok(p, r, c, f, counts) {
                        (p.fr[f], p.fc[f]) = (r, c);
                        commit(food_row + f, r);
                        commit(food_col + f, c);
                        break;
                    }
                }
            }
        }
    }

    /// A particle from the reset distribution: the exact spawn procedure on a fresh seed.
    fn prior_particle(&self, rng: &mut Xoshiro256PlusPlus) -> LbfParticle {
        LbfParticle::from_state(&LbfEnv::new(self.spec.clone(), rng.next_u64()).state())
    }

    /// A prior particle moved to agree with the first joint observation: each agent's
    /// own level and its position where the view pins it down (near the top/left
    /// edges the local coordinate is the absolute one), then the food each agent
    /// sees placed relative to it; prior food that an agent would see is dropped.
    fn observed_particle(&self, joint_obs: &[f32], rng: &mut Xoshiro256PlusPlus) -> LbfParticle {
        let (n, nf, s) = (self.shape.agents, self.shape.foods, self.shape.sight);
        let (rows, cols) = (self.shape.rows, self.shape.cols);
        let len = self.spec.vector_obs_len();
        let width = self.spec.agent_entry_len();
        // Dithered rounding: floor or ceil with probability by proximity, so particles
        // spread over the integer states a noisy value is close to.
        let round = |v: f32, hi: usize, rng: &mut Xoshiro256PlusPlus| {
            (v + unit(rng) as f32 - 0.5).round().clamp(0.0, hi as f32) as usize
        };
        let prior = self.prior_particle(rng);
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
            let local = round(o[self_slot], rows - 1, rng);
            p.ar[a] = pin(local, rows, rng) as u8;
            let local = round(o[self_slot + 1], cols - 1, rng);
            p.ac[a] = pin(local, cols, rng) as u8;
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
                if !duplicate && self.food_cell_ok(&p, r, c, usize::MAX, (n, nf)) {
                    (p.fr[next], p.fc[next], p.fl[next]) = (r, c, level);
                    next += 1;
                }
            }
        }
        for f in 0..nf {
            let (r, c) = (prior.fr[f], prior.fc[f]);
            if next < nf
                && prior.fl[f] > 0
                && !self.seen_by_any(&p, r, c, n)
                && self.food_cell_ok(&p, r, c, usize::MAX, (n, nf))
            {
                (p.fr[next], p.fc[next], p.fl[next]) = (r, c, prior.fl[f]);
                next += 1;
            }
        }
        // Agents placed on food by their own views give way to the food.
        for a in 0..n {
            if !self.agent_cell_ok(&p, a, p.ar[a], p.ac[a], (n, nf)) {
                (p.ar[a], p.ac[a]) = (prior.ar[a], prior.ac[a]);
                if !self.agent_cell_ok(&p, a, p.ar[a], p.ac[a], (n, nf)) {
                    for f in 0..nf {
                        if p.fl[f] > 0 && (p.fr[f], p.fc[f]) == (p.ar[a], p.ac[a]) {
                            p.fl[f] = 0;
                        }
                    }
                }
            }
        }
        if self.is_valid(&p) { p } else { prior }
    }
}

/// [`Model::refill`] for `N` agents and `F` food slots (`DYN`: the shape's counts):
/// every source is copied onto its target column by column, then each copy on
/// which some kind fires is read (the column loops unrolled), mutated, and only the
/// changed values written back.
fn refill_shaped<const N: usize, const F: usize, const A: usize, const G: usize>(
    model: &LbfModel,
    batch: &mut LbfColumns,
    sources: &[u32],
    targets: &[u32],
    rates: &MutationRates,
    rng: &mut Xoshiro256PlusPlus,
) {
    let counts = kernels::counts::<N, F>(&model.shape);
    let (n, nf) = counts;
    // One draw decides the kinds: three 16-bit uniforms against the rates.
    let threshold = |rate: f32| (f64::from(rate) * 65536.0) as u64;
    let t = [
        threshold(rates.step),
        threshold(rates.attribute),
        threshold(rates.redraw),
    ];
    let count = sources.len().min(targets.len());
    batch.copy_within(&sources[..count], &targets[..count]);
    for &to in &targets[..count] {
        let bits = rng.next_u64();
        let fire = [
            (bits & 0xFFFF) < t[0],
            ((bits >> 16) & 0xFFFF) < t[1],
            ((bits >> 32) & 0xFFFF) < t[2],
        ];
        if fire != [false; 3] {
            let to = to as usize;
            let mut p = batch.read(to, n, nf);
            model.mutate_one(&mut p, fire, bits >> 48, rng, counts, |column, value| {
                batch.set_value(to, column, value)
            });
        }
    }
}

/// The k-th live food slot of `p` (k < number of live foods).
fn nth_live(p: &LbfParticle, foods: usize, k: usize) -> usize {
    (0..foods).filter(|&f| p.fl[f] > 0).nth(k).unwrap_or(0)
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
        for i in 0..batch.len() {
            let p = self.prior_particle(rng);
            batch.set(i, &p);
        }
    }

    fn sample_from_observation(
        &self,
        batch: &mut LbfColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        for i in 0..batch.len() {
            let p = self.observed_particle(joint_obs, rng);
            batch.set(i, &p);
        }
    }

    fn motion(&self, batch: &mut LbfColumns, joint_action: &[Action]) {
        kernels::motion(&self.shape, batch, joint_action);
    }

    fn logits(&self, batch: &LbfColumns, joint_obs: &[f32], logits: &mut [f32]) {
        kernels::logits(&self.shape, batch, joint_obs, logits);
    }

    fn refill(
        &self,
        batch: &mut LbfColumns,
        sources: &[u32],
        targets: &[u32],
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        kernels::dispatch!(
            self.shape,
            refill_shaped(self, batch, sources, targets, rates, rng)
        )
    }

    fn gather(&self, src: &LbfColumns, indices: &[u32], dst: &mut LbfColumns) {
        dst.gather_from(src, indices);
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

    fn motion(&self, batch: &mut LbfColumns, joint_action: &[Action]) {
        let (n, nf) = (self.inner.shape.agents, self.inner.shape.foods);
        let mut env = LbfEnv::new(self.inner.spec.clone(), 0);
        let mut state = LbfState::default();
        for i in 0..batch.len() {
            batch.get(i).write_state(n, nf, 0, &mut state);
            // Particles keep the invariants (mutation and init check them), so this holds.
            if env.set_state(&state).is_ok() && env.step(joint_action).is_ok() {
                env.state_into(&mut state);
                batch.set(i, &LbfParticle::from_state(&state));
            }
        }
    }

    fn logits(&self, batch: &LbfColumns, joint_obs: &[f32], logits: &mut [f32]) {
        let (n, nf) = (self.inner.shape.agents, self.inner.shape.foods);
        let len = self.inner.obs_len();
        let mut env = LbfEnv::new(self.inner.spec.clone(), 0);
        let mut state = LbfState::default();
        let mut h = vec![0.0f32; len];
        for (i, out) in logits.iter_mut().enumerate().take(batch.len()) {
            batch.get(i).write_state(n, nf, 0, &mut state);
            let _ = env.set_state(&state);
            let mut logit = 0.0f32;
            for j in 0..n {
                env.vector_observation_into(j, &mut h);
                let mut d2 = 0.0f32;
                for (hv, ov) in h.iter().zip(&joint_obs[j * len..(j + 1) * len]) {
                    let d = hv - ov;
                    d2 += d * d;
                }
                logit += 1.0 / (1.0 + d2).sqrt();
            }
            *out = logit;
        }
    }

    fn refill(
        &self,
        batch: &mut LbfColumns,
        sources: &[u32],
        targets: &[u32],
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.refill(batch, sources, targets, rates, rng)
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

/// Weighted per-cell marginals of a particle set (DESIGN.md §2.7), row-major `rows*cols`.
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
