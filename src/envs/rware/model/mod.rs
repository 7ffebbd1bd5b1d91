//! RWARE as a particle-filter [`Model`]: batched motion and fused inverse
//! observation + distance + Eq. 2 over [`RwareColumns`], mutation, and the
//! scalar reference path that does the same with the exact env.
//!
//! Motion: targets, the loaded-agent cancellation, the collision resolution (a
//! closed form for two agents, pointer following over the functional graph for
//! any other count) and the moves and turns run on `i32x8` lanes; a lane where
//! two movers share a target (the longest queue wins, ties by node order) or a
//! loaded agent may deliver takes the exact per-particle step (the same collision
//! resolver as the env), so every lane equals the env.
//! A delivered request is replaced from the particle's own SplitMix64 stream:
//! the filter cannot know the env's numpy state.
//!
//! Logits: a window cell's block of the FLATTENED observation takes one of
//! `(1 + 4n) × 3` values (which agent and heading, no / unrequested /
//! requested shelf), so its squared distance to the observed block is looked
//! up in a table built once per update; a particle then costs a few compares
//! and one lookup per window cell. The scalar path sums the same blocks in the
//! same order from the exact observation, so both agree bit for bit.

// Entities are parallel fixed-size arrays indexed together.
#![allow(clippy::needless_range_loop)]

use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::Rng;
use thiserror::Error;
use wide::{f32x8, i32x8, u8x32, u32x8};

use super::collision::resolve_two;
use super::config::{RewardType, RwareSpec};
use super::env::RwareEnv;
use super::observe::{CELL_FEATURES, SELF_FEATURES};
use super::particles::{
    BYTE_LANES, CARRY, DELIVERED, DIR, LANES, MAX_AGENTS, MAX_QUEUE, MAX_SHELVES, MAX_WORDS,
    ParticleFields, RwareColumns, RwareParticle, RwareShape, X, Y, bit, set_bit, splitmix,
};
use super::state::{Action, Cell, RwareState};
use crate::filter::{Kept, LogitKernel, Model, MutationRates, Proposal, Proposed, proposal_stride};
use crate::rng::uniform_index;
use crate::simd::{gather_words, gather_words_pow2};

/// One agent's part of a joint action: the action and its message bits (bit k = bit k+1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RwareCommand {
    /// The action.
    pub action: Action,
    /// The message bits, lowest bit first.
    pub message: u64,
}

impl From<Action> for RwareCommand {
    fn from(action: Action) -> Self {
        Self { action, message: 0 }
    }
}

/// A spec the particle columns cannot hold.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum RwareModelError {
    /// Too many entities for the fixed-capacity particle record.
    #[error(
        "the RWARE particle filter supports at most {MAX_AGENTS} agents, {MAX_SHELVES} shelves, a queue of {MAX_QUEUE}, maps of {} cells and sides below 256 (got {agents} agents, {shelves} shelves, queue {queue}, {cells} cells)",
        64 * MAX_WORDS
    )]
    TooLarge {
        /// Agents.
        agents: usize,
        /// Shelves.
        shelves: usize,
        /// Queue length.
        queue: usize,
        /// Map cells.
        cells: usize,
    },
}

/// The RWARE model with batched kernels.
#[derive(Clone, Debug)]
pub struct RwareModel {
    spec: RwareSpec,
    shape: RwareShape,
    width: usize,
    height: usize,
    highway: [u64; MAX_WORDS],
    goals: Vec<usize>,
    /// The goals as (x, y), so the motion kernel splats them without a division.
    goal_xy: Vec<(i32, i32)>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    msg_bits: usize,
    side: usize,
    obs_len: usize,
    codes: usize,
}

#[inline]
fn sq(v: f32) -> f32 {
    v * v
}

mod init;
mod logits;
mod motion;
mod mutation;
mod propose;
mod rules;
mod scalar;

pub use logits::RwareScratch;
use motion::{ANTICLOCKWISE, CLOCKWISE};
use rules::uniform_u64;
pub use scalar::RwareScalarModel;

impl RwareModel {
    /// The model of `spec`.
    pub fn new(spec: RwareSpec) -> Result<Self, RwareModelError> {
        let l = &spec.layout;
        let c = &spec.config;
        let cells = l.width * l.height;
        let words = cells.div_ceil(64);
        if c.n_agents > MAX_AGENTS
            || l.n_shelves() > MAX_SHELVES
            || c.request_queue_size > MAX_QUEUE
            || words > MAX_WORDS
            || l.width > 255
            || l.height > 255
        {
            return Err(RwareModelError::TooLarge {
                agents: c.n_agents,
                shelves: l.n_shelves(),
                queue: c.request_queue_size,
                cells,
            });
        }
        let mut highway = [0u64; MAX_WORDS];
        for (i, &h) in l.highways.iter().enumerate() {
            set_bit(&mut highway, i, h);
        }
        let coord = |v: usize, extent: usize| {
            if c.normalised_coordinates {
                (v as f64 / (extent - 1) as f64) as f32
            } else {
                v as f32
            }
        };
        let side = 2 * c.sensor_range + 1;
        Ok(Self {
            shape: RwareShape {
                agents: c.n_agents,
                shelves: l.n_shelves(),
                queue: c.request_queue_size,
                words,
            },
            width: l.width,
            height: l.height,
            highway,
            goals: l.goals.iter().map(|g| l.index(*g)).collect(),
            goal_xy: l.goals.iter().map(|g| (g.x as i32, g.y as i32)).collect(),
            xs: (0..l.width).map(|x| coord(x, l.width)).collect(),
            ys: (0..l.height).map(|y| coord(y, l.height)).collect(),
            msg_bits: c.msg_bits,
            side,
            obs_len: spec.obs_len(),
            codes: (1 + 4 * c.n_agents) * 3,
            spec,
        })
    }

    /// The config and map.
    pub fn spec(&self) -> &RwareSpec {
        &self.spec
    }

    /// The particle shape.
    pub fn shape(&self) -> RwareShape {
        self.shape
    }

    fn is_highway(&self, cell: usize) -> bool {
        bit(&self.highway, cell)
    }

    /// A self coordinate as a cell index along its axis (unrounded): the reading
    /// itself, or times `extent - 1` with normalised coordinates.
    fn decode_coordinate(&self, v: f32, extent: usize) -> f32 {
        if self.spec.config.normalised_coordinates {
            v * (extent - 1) as f32
        } else {
            v
        }
    }

    /// Whether a particle keeps the invariants of play (agents and shelves on
    /// distinct cells, standing shelves off highways, grids in step, queue distinct).
    pub fn is_valid(&self, p: &RwareParticle) -> bool {
        let sh = &self.shape;
        let mut check = *p;
        check.rebuild_grids(sh, self.width);
        if check.standing[..sh.words] != p.standing[..sh.words]
            || check.requested[..sh.words] != p.requested[..sh.words]
        {
            return false;
        }
        let state = p.to_state(sh, self.msg_bits, &vec![0; sh.agents * self.msg_bits]);
        state.validate(&self.spec).is_ok()
    }
}

impl RwareModel {
    /// The refill: copies, then each copy's mutation; with `MARK`, setting `unchanged[t]`
    /// when copy `at + t` changed nothing but its stream (a copy of the loop each way,
    /// so the plain refill pays nothing for the marks).
    ///
    /// # Panics
    /// With `MARK`, if `unchanged` is shorter than `sources`.
    fn refill_reporting<const MARK: bool>(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
        unchanged: &mut [bool],
    ) {
        assert!(!MARK || unchanged.len() >= sources.len(), "a mark per copy");
        batch.copy_copies(sources, at);
        // One draw decides the kinds: three 16-bit uniforms against the rates.
        let threshold = |rate: f32| (f64::from(rate) * 65536.0) as u64;
        let t = [
            threshold(rates.step),
            threshold(rates.attribute),
            threshold(rates.redraw),
        ];
        let mut lane = batch.lane(at);
        // The stream as a local, so that its state stays out of memory between draws
        // (through `&mut` it is written back after each, since the lane's writes might
        // alias it); the same draws in the same order.
        let mut local = rng.clone();
        for (k, to) in (at..at + sources.len()).enumerate() {
            let bits = local.next_u64();
            let fire = [
                (bits & 0xFFFF) < t[0],
                ((bits >> 16) & 0xFFFF) < t[1],
                ((bits >> 32) & 0xFFFF) < t[2],
            ];
            lane.move_to(to);
            let changed = self.mutate_one(&mut lane, fire, &mut local);
            if MARK {
                unchanged[k] = !changed;
            }
        }
        *rng = local;
    }

    /// The proposals on every `stride`-th copy of `slots` from a random start (single-entry
    /// only: `plan.rebuild` has no RWARE move); a changed copy's mark in `unchanged`
    /// (indexed from `slots.start`), when given, is cleared.
    fn propose_copies(
        &self,
        batch: &mut RwareColumns,
        slots: std::ops::Range<usize>,
        joint_obs: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
        mut unchanged: Option<&mut [bool]>,
    ) -> Proposed {
        let Some(stride) = proposal_stride(plan.share) else {
            return Proposed::NONE;
        };
        let first = slots.start + uniform_index(rng, stride);
        let mut lane = batch.lane(first);
        for i in (first..slots.end).step_by(stride) {
            lane.move_to(i);
            for _ in 0..plan.per_copy {
                let changed = self.propose_one(&mut lane, joint_obs, rng);
                if let (true, Some(marks)) = (changed, unchanged.as_deref_mut()) {
                    marks[i - slots.start] = false;
                }
            }
        }
        Proposed {
            first,
            stride,
            end: slots.end,
        }
    }
}

#[inline]
pub(super) fn load(col: &[u8], base: usize) -> i32x8 {
    let mut v = [0i32; LANES];
    for (slot, &b) in v.iter_mut().zip(&col[base..base + LANES]) {
        *slot = i32::from(b);
    }
    i32x8::from(v)
}

pub(super) use super::particles::Scratch;

impl Model for RwareModel {
    type Batch = RwareColumns;
    type Action = RwareCommand;
    type State = RwareState;
    type Scratch = RwareScratch;

    fn n_agents(&self) -> usize {
        self.shape.agents
    }

    fn obs_len(&self) -> usize {
        self.obs_len
    }

    fn new_scratch(&self) -> RwareScratch {
        let n = self.shape.agents;
        RwareScratch {
            table: vec![0.0; n * self.side * self.side * self.codes],
            self_table: vec![0.0; n * (self.width + self.height + 8)],
        }
    }

    fn new_batch(&self, particles: usize) -> RwareColumns {
        RwareColumns::new(
            particles,
            self.shape,
            self.msg_bits,
            self.width,
            self.height,
        )
    }

    fn sample_prior(&self, batch: &mut RwareColumns, rng: &mut Xoshiro256PlusPlus) {
        for i in 0..batch.len() {
            let p = self.prior_particle(rng);
            batch.set(i, &p);
        }
    }

    fn sample_from_observation(
        &self,
        batch: &mut RwareColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        for i in 0..batch.len() {
            let mut p = self.observed_particle(joint_obs, rng);
            // Half the particles are perturbed, so a misread cell or heading can be recovered.
            if i % 2 == 1 {
                self.mutate_one(&mut p, [true, true, false], rng);
            }
            batch.set(i, &p);
        }
    }

    fn motion(&self, batch: &mut RwareColumns, joint_action: &[RwareCommand]) {
        self.motion_marking(batch, joint_action, None);
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        self.logits_batched(kernel, batch, 0, joint_obs, logits, scratch);
    }

    fn logits_from_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        from: usize,
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        self.logits_batched(kernel, batch, from, joint_obs, logits, scratch);
    }

    fn compact(&self, batch: &mut RwareColumns, kept: &Kept<'_>) {
        batch.compact(kept);
    }

    fn refill(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.refill_reporting::<false>(batch, sources, at, rates, rng, &mut []);
    }

    const TWINS: bool = true;

    fn refill_marking(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
        unchanged: &mut [bool],
    ) {
        self.refill_reporting::<true>(batch, sources, at, rates, rng, unchanged);
    }

    fn motion_keeping_twins(
        &self,
        batch: &mut RwareColumns,
        joint_action: &[RwareCommand],
        first: &mut [u32],
    ) {
        self.motion_marking(batch, joint_action, Some(first));
    }

    fn propose(
        &self,
        batch: &mut RwareColumns,
        slots: std::ops::Range<usize>,
        joint_obs: &[f32],
        _reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        self.propose_copies(batch, slots, joint_obs, plan, rng, None)
    }

    fn propose_marking(
        &self,
        batch: &mut RwareColumns,
        slots: std::ops::Range<usize>,
        joint_obs: &[f32],
        _reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
        unchanged: &mut [bool],
    ) -> Proposed {
        self.propose_copies(batch, slots, joint_obs, plan, rng, Some(unchanged))
    }

    fn logits_listed_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        list: &[u32],
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        self.logits_of_list(kernel, batch, list, joint_obs, logits, scratch);
    }

    fn gather(&self, src: &RwareColumns, indices: &[u32], dst: &mut RwareColumns) {
        dst.gather_from(src, indices);
    }

    fn state(&self, batch: &RwareColumns, i: usize) -> RwareState {
        batch
            .get(i)
            .to_state(&self.shape, self.msg_bits, &batch.messages)
    }

    fn key(&self, batch: &RwareColumns, i: usize, out: &mut Vec<u8>) {
        let p = batch.get(i);
        let sh = self.shape;
        for a in 0..sh.agents {
            out.extend_from_slice(&[p.x[a], p.y[a], p.dir[a], p.carry[a], p.delivered[a]]);
        }
        for s in 0..sh.shelves {
            if p.carry[..sh.agents].contains(&(s as u8 + 1)) {
                out.extend_from_slice(&[u8::MAX, u8::MAX]);
            } else {
                out.extend_from_slice(&[p.sx[s], p.sy[s]]);
            }
        }
        out.extend_from_slice(&p.queue[..sh.queue]);
    }

    fn bytes_per_particle(&self) -> usize {
        5 * self.shape.agents
            + 2 * self.shape.shelves
            + self.shape.queue
            + 8 * (2 * self.shape.words + 1)
    }
}
