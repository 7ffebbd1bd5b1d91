//! The seam between the filter and a test bed: batched kernels over a particle batch.

use super::variant::{LogitKernel, Proposal, Proposed};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::ops::Range;
use wide::u32x8;

/// Per-copy probabilities of the mutation kinds (docs/filter.md, Mutation).
///
/// Each refilled copy independently gets each kind with its probability; what a
/// kind means is the model's (LBF: move an entity one cell, change a level within
/// its range, re-draw an unseen food).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MutationRates {
    /// Move one entity (an agent, a food, a shelf...) one cell.
    pub step: f32,
    /// Change an attribute within its range (a level, a direction, a request...).
    pub attribute: f32,
    /// Re-draw an entity that no agent sees in the particle.
    pub redraw: f32,
}

impl Default for MutationRates {
    /// The documented defaults (see docs/filter.md).
    fn default() -> Self {
        Self {
            step: 0.5,
            attribute: 0.2,
            redraw: 0.3,
        }
    }
}

/// What a test bed provides to the particle filter: batched kernels over its
/// structure-of-arrays particle batch. The filter knows nothing else of the env.
///
/// Kernels take their buffers as arguments and allocate nothing, so a filter
/// update allocates nothing in steady state.
pub trait Model: Clone + Send + Sync {
    /// The particle storage (structure of arrays).
    type Batch: Send + Sync;
    /// One agent's action.
    type Action: Copy + Send + Sync;
    /// A full env state, as estimates report it.
    type State: Clone + PartialEq;
    /// Working memory the logits rebuild every update (e.g. RWARE's distance tables),
    /// owned by whoever runs the update (a bank: one per thread, beside the filter's
    /// own scratch), so that no kernel keeps state of its own between calls.
    type Scratch: Clone + Default + Send;

    /// Number of agents.
    fn n_agents(&self) -> usize;
    /// Length of one agent's observation vector (the joint observation is `n_agents` of them).
    fn obs_len(&self) -> usize;
    /// A scratch sized for this model, so that the first update allocates nothing either.
    fn new_scratch(&self) -> Self::Scratch {
        Self::Scratch::default()
    }
    /// A batch with room for `particles` particles.
    fn new_batch(&self, particles: usize) -> Self::Batch;
    /// Fills the batch from the env's reset distribution.
    fn sample_prior(&self, batch: &mut Self::Batch, rng: &mut Xoshiro256PlusPlus);
    /// Fills the batch with states consistent with a first joint observation, the rest from the prior.
    fn sample_from_observation(
        &self,
        batch: &mut Self::Batch,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    );
    /// The guided variant's start from a first joint observation: by default
    /// [`Model::sample_from_observation`]. A model may place together what several
    /// views show of one entity (LBF: an agent where an earlier agent sees it), which
    /// the paper variant's start, kept as it is, does not.
    /// `dither` is the width of the start's dithered readings ([`crate::filter::Guided::dither`]).
    fn sample_guided(
        &self,
        batch: &mut Self::Batch,
        joint_obs: &[f32],
        _dither: f32,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.sample_from_observation(batch, joint_obs, rng);
    }
    /// Motion model: every particle takes the joint action.
    fn motion(&self, batch: &mut Self::Batch, joint_action: &[Self::Action]);
    /// Inverse observation fused with the distance and Eq. 2:
    /// `logits[i] = sum_j 1/sqrt(1 + ||h_j(x_i) - o_j||^2)`.
    /// With a scratch of its own; an update passes its scratch to [`Model::logits_with`].
    fn logits(&self, batch: &Self::Batch, joint_obs: &[f32], logits: &mut [f32]) {
        let mut scratch = self.new_scratch();
        self.logits_with(LogitKernel::Paper, batch, joint_obs, logits, &mut scratch);
    }
    /// Inverse observation fused with the distance, through `kernel`: Eq. 2, or the
    /// negated squared distance `-sum_j ||h_j(x_i) - o_j||^2` of the guided variant.
    /// The result does not depend on what `scratch` held before.
    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &Self::Batch,
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut Self::Scratch,
    );
    /// [`Model::logits_with`] for particles `from..` only, e.g. the guided variant's
    /// fresh copies: `logits[from..]` as `logits_with` writes them, while
    /// `logits[..from]` may be overwritten with anything. The default computes them all.
    fn logits_from_with(
        &self,
        kernel: LogitKernel,
        batch: &Self::Batch,
        from: usize,
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut Self::Scratch,
    ) {
        let _ = from;
        self.logits_with(kernel, batch, joint_obs, logits, scratch);
    }
    /// [`Model::motion`] then [`Model::logits`], what an update starts with.
    fn motion_logits(
        &self,
        batch: &mut Self::Batch,
        joint_action: &[Self::Action],
        joint_obs: &[f32],
        logits: &mut [f32],
    ) {
        let mut scratch = self.new_scratch();
        self.motion_logits_with(
            LogitKernel::Paper,
            batch,
            joint_action,
            joint_obs,
            logits,
            &mut scratch,
        );
    }
    /// [`Model::motion`] then [`Model::logits_with`]; a model may fuse the two into one
    /// pass over the batch, with the same results.
    fn motion_logits_with(
        &self,
        kernel: LogitKernel,
        batch: &mut Self::Batch,
        joint_action: &[Self::Action],
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut Self::Scratch,
    ) {
        self.motion(batch, joint_action);
        self.logits_with(kernel, batch, joint_obs, logits, scratch);
    }
    /// The guided variant's proposal: a fraction `plan.share` of the particles of
    /// `slots` (fresh copies) moved toward the current joint observation as `plan`
    /// says, each kept a reachable state. `reading_sum` is the sum of the joint
    /// observations since the start, `plan.readings` of them. Returns the slots the plan
    /// reached (moved or not), which the filter then weighs against the observation.
    /// The default moves nothing and reaches none (a model without a proposal).
    fn propose(
        &self,
        _batch: &mut Self::Batch,
        _slots: Range<usize>,
        _joint_obs: &[f32],
        _reading_sum: &[f32],
        _plan: Proposal,
        _rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        Proposed::NONE
    }
    /// Whether [`Model::compact`] reads `kept.indices` (when false the filter leaves the
    /// list empty and saves writing it; the mask is always there).
    const KEPT_LIST: bool = true;
    /// Selection's move: the kept particles go to slots `0..K` in index order (slot t
    /// gets the t-th kept particle); what slots `K..` hold afterwards is unspecified.
    fn compact(&self, batch: &mut Self::Batch, kept: &Kept<'_>);
    /// Refill: slot `at + t` becomes a mutated copy of slot `sources[t]`, for every t,
    /// in order. Each source is below `at`, or is the slot itself (`at + t`: mutated in
    /// place). Copies that land side by side let the mutation run over whole lanes.
    fn refill(
        &self,
        batch: &mut Self::Batch,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    );
    /// Whether the model reports which copies a refill left unchanged
    /// ([`Model::refill_marking`]) and copies logits between equal particles
    /// ([`Model::motion_keeping_twins`]). When false the filter never calls either; the
    /// filter follows the twins through a compaction by the kept list, so it needs
    /// [`Model::KEPT_LIST`] as well.
    const TWINS: bool = false;
    /// [`Model::refill`], also setting `unchanged[t]` (for each t of `sources`) when
    /// copy `at + t` came out equal to its source in everything the motion and the
    /// logits read, apart from the particle's own stream. `true` must be exact; `false`
    /// may be said of an unchanged copy (it costs the copy's logits, never a result).
    /// The default says `false` of every copy.
    fn refill_marking(
        &self,
        batch: &mut Self::Batch,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
        unchanged: &mut [bool],
    ) {
        self.refill(batch, sources, at, rates, rng);
        unchanged.fill(false);
    }
    /// [`Model::propose`], also clearing `unchanged[i - slots.start]` for each slot the
    /// proposals changed (a slot they leave as it was keeps its mark). The default
    /// clears every mark.
    #[allow(clippy::too_many_arguments)]
    fn propose_marking(
        &self,
        batch: &mut Self::Batch,
        slots: Range<usize>,
        joint_obs: &[f32],
        reading_sum: &[f32],
        plan: Proposal,
        rng: &mut Xoshiro256PlusPlus,
        unchanged: &mut [bool],
    ) -> Proposed {
        let n = slots.len();
        let reached = self.propose(batch, slots, joint_obs, reading_sum, plan, rng);
        unchanged[..n].fill(false);
        reached
    }
    /// [`Model::logits_with`] for the particles of `list` only: `logits[i]` for each
    /// listed `i` as `logits_with` writes it, while the others may be overwritten with
    /// anything. The default computes them all.
    fn logits_listed_with(
        &self,
        kernel: LogitKernel,
        batch: &Self::Batch,
        list: &[u32],
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut Self::Scratch,
    ) {
        let _ = list;
        self.logits_with(kernel, batch, joint_obs, logits, scratch);
    }
    /// [`Model::motion`] where particle `i` is known to equal particle `first[i]`
    /// ([`crate::filter::Twins`]): equal particles stay equal, except where a step draws
    /// from a particle's own stream; there it sets `first[i] = i`. The filter then
    /// computes one logit per class ([`Model::logits_listed_with`] on the classes'
    /// firsts). The default moves every particle and forgets every twin.
    fn motion_keeping_twins(
        &self,
        batch: &mut Self::Batch,
        joint_action: &[Self::Action],
        first: &mut [u32],
    ) {
        self.motion(batch, joint_action);
        for (i, f) in first.iter_mut().enumerate() {
            *f = i as u32;
        }
    }
    /// Whether particle `i` of `a` and particle `j` of `b` are the same state (the
    /// default compares [`Model::state`]s; a model may compare its columns directly).
    fn same_particle(&self, a: &Self::Batch, i: usize, b: &Self::Batch, j: usize) -> bool {
        self.state(a, i) == self.state(b, j)
    }
    /// `dst[k] = src[indices[k]]` for every k.
    fn gather(&self, src: &Self::Batch, indices: &[u32], dst: &mut Self::Batch);
    /// Particle `i` as a full state.
    fn state(&self, batch: &Self::Batch, i: usize) -> Self::State;
    /// A canonical identity of particle `i` (equal bytes iff equal states), appended to `out`.
    fn key(&self, batch: &Self::Batch, i: usize, out: &mut Vec<u8>);
    /// Bytes one particle occupies in one batch.
    fn bytes_per_particle(&self) -> usize;
}

/// The particles a selection keeps, as a bit mask and as a list (one set, two views:
/// a model compacts by whichever suits its columns).
#[derive(Clone, Copy, Debug)]
pub struct Kept<'a> {
    /// Bit `i % 64` of word `i / 64` is set iff particle i is kept.
    pub mask: &'a [u64],
    /// How many are kept (K).
    pub len: usize,
    /// The kept particles, ascending (empty for a model whose `KEPT_LIST` is false).
    pub indices: &'a [u32],
}

impl Kept<'_> {
    /// Whether particle `i` is kept.
    pub fn contains(&self, i: usize) -> bool {
        self.mask
            .get(i / 64)
            .is_some_and(|w| w >> (i % 64) & 1 == 1)
    }
}

/// Checks a refill's indices once, up front, so that per-lane loops can skip bounds
/// checks: every source and every target `at..at + sources.len()` below `stride`.
///
/// # Panics
/// If an index is not below `stride`.
pub fn assert_lane_indices(sources: &[u32], at: usize, stride: usize) {
    largest_lane_index(sources, at, stride);
}

/// [`assert_lane_indices`], returning the largest source (0 when there is none).
fn largest_lane_index(sources: &[u32], at: usize, stride: usize) -> usize {
    // The largest source by a fold that vectorises, instead of a per-index test.
    let largest = sources.iter().copied().fold(0, u32::max);
    assert!(
        (sources.is_empty() || (largest as usize) < stride)
            && at
                .checked_add(sources.len())
                .is_some_and(|end| end <= stride),
        "particle index out of range"
    );
    largest as usize
}

/// Whether `sources` is `start, start + 1, ...`: 8 indices per compare, no early exit
/// (the runs, a refill's usual sources, are read to the end anyway).
pub fn is_run(sources: &[u32], start: usize) -> bool {
    let Ok(start) = u32::try_from(start) else {
        return false;
    };
    let (chunks, tail) = sources.as_chunks::<8>();
    let mut want = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]) + u32x8::splat(start);
    let mut differ = u32x8::splat(0);
    for chunk in chunks {
        differ |= u32x8::from(*chunk) ^ want;
        want += u32x8::splat(8);
    }
    let next = start.wrapping_add(8 * chunks.len() as u32);
    differ == u32x8::splat(0)
        && tail
            .iter()
            .zip(0u32..)
            .all(|(&s, k)| s == next.wrapping_add(k))
        && (sources.len() as u64) + u64::from(start) <= u64::from(u32::MAX) + 1
}

/// Copies lane `sources[t]` onto lane `at + t` in every column of a
/// structure-of-arrays buffer (`columns` is whole columns of `stride` lanes), t in
/// order. Four columns per pass: each index is loaded once per four lanes moved, and
/// each pass stays inside four columns' cache lines. The pairs must not chain (no
/// target is a later source): true of a refill (sources below `at`) and of a
/// compaction (`at = 0`, sources ascending, so `sources[t] >= t`).
///
/// # Panics
/// If an index is not below `stride`, or `columns` is not whole columns.
pub fn copy_lanes<T: Copy>(columns: &mut [T], stride: usize, sources: &[u32], at: usize) {
    assert!(
        stride > 0 && columns.len().is_multiple_of(stride),
        "columns must be whole columns of the stride"
    );
    // One check of every index up front keeps the per-lane loop free of bounds checks.
    assert_lane_indices(sources, at, stride);
    const PASS: usize = 4;
    let mut groups = columns.chunks_exact_mut(PASS * stride);
    for group in &mut groups {
        let (a, rest) = group.split_at_mut(stride);
        let (b, rest) = rest.split_at_mut(stride);
        let (c, d) = rest.split_at_mut(stride);
        let mut pass: [&mut [T]; PASS] = [a, b, c, d];
        for (to, &from) in (at..).zip(sources) {
            for column in &mut pass {
                // SAFETY: every source and target is below `stride` (asserted above),
                // and each column of the pass is exactly `stride` long (`chunks_exact_mut`).
                unsafe { *column.get_unchecked_mut(to) = *column.get_unchecked(from as usize) };
            }
        }
    }
    for column in groups.into_remainder().chunks_exact_mut(stride) {
        for (to, &from) in (at..).zip(sources) {
            // SAFETY: as above; the remainder is whole columns of `stride`.
            unsafe { *column.get_unchecked_mut(to) = *column.get_unchecked(from as usize) };
        }
    }
}

/// [`copy_lanes`] for byte columns. Where 32 side-by-side targets take their bytes
/// from within 32 lanes (the guided refill's sources ascend, a few copies per source),
/// one 32-byte load of that window and one byte shuffle per column make the 32 copies;
/// elsewhere one gather per column reads eight sources' bytes and one 8-byte store
/// writes the eight targets, where the lane loop spends a load and a store on every
/// byte. The same pairs, the same order, the same bytes.
///
/// # Panics
/// As [`copy_lanes`].
pub fn copy_byte_lanes(columns: &mut [u8], stride: usize, sources: &[u32], at: usize) {
    assert!(
        stride > 0 && columns.len().is_multiple_of(stride),
        "columns must be whole columns of the stride"
    );
    let largest = largest_lane_index(sources, at, stride);
    // A gather reads four bytes from each source on, so every source needs three
    // bytes of its column after it (true of any refill of at least four copies, whose
    // sources lie below its targets); the lane loop takes the rest.
    if largest + 4 > stride || stride > i32::MAX as usize {
        copy_lanes(columns, stride, sources, at);
        return;
    }
    let (blocks, rest) = sources.as_chunks::<WINDOW>();
    for (b, block) in blocks.iter().enumerate() {
        let to = at + WINDOW * b;
        match window_of(block, stride) {
            Some((from, lanes)) => {
                for column in columns.chunks_exact_mut(stride) {
                    let window: [u8; WINDOW] =
                        column[from..from + WINDOW].try_into().expect("a window");
                    let copies = wide::u8x32::new(window).shuffle(lanes).to_array();
                    column[to..to + WINDOW].copy_from_slice(&copies);
                }
            }
            None => {
                for column in columns.chunks_exact_mut(stride) {
                    // SAFETY: every source of the block is at most `largest`, and
                    // `largest + 4 <= stride <= i32::MAX` (checked above).
                    unsafe { gather_byte_copies(column, block, to) };
                }
            }
        }
    }
    let rest_at = at + WINDOW * blocks.len();
    for column in columns.chunks_exact_mut(stride) {
        // SAFETY: as above.
        unsafe { gather_byte_copies(column, rest, rest_at) };
    }
}

/// Copies a window of [`copy_byte_lanes`] makes at once.
const WINDOW: usize = 32;

/// The window of 32 lanes from which `block` reads, when it has one inside a column of
/// `stride` lanes: its first lane and each source's offset into it.
#[inline(always)]
fn window_of(block: &[u32; WINDOW], stride: usize) -> Option<(usize, wide::u8x32)> {
    let quarters: [wide::u32x8; 4] = bytemuck::cast(*block);
    let low = quarters[0]
        .min(quarters[1])
        .min(quarters[2].min(quarters[3]));
    let high = quarters[0]
        .max(quarters[1])
        .max(quarters[2].max(quarters[3]));
    let from = low.to_array().into_iter().min().unwrap_or(0);
    let to = high.to_array().into_iter().max().unwrap_or(0);
    if to - from >= WINDOW as u32 || from as usize + WINDOW > stride {
        return None;
    }
    // Each offset is below 32: its low byte is the whole of it.
    let offsets: [u8; 4 * WINDOW] = bytemuck::cast(quarters.map(|q| q - wide::u32x8::splat(from)));
    let lanes = std::array::from_fn(|t| offsets[4 * t]);
    Some((from as usize, wide::u8x32::new(lanes)))
}

/// `column[at + t] = column[sources[t]]`, eight by one gather and an 8-byte store, the
/// last `len % 8` one by one.
///
/// # Safety
/// Every source must satisfy `source + 4 <= column.len() <= i32::MAX`, and every target
/// `at + t` must be inside `column`; the pairs must not chain (no source is an earlier
/// target).
#[inline(always)]
unsafe fn gather_byte_copies(column: &mut [u8], sources: &[u32], at: usize) {
    let (groups, tail) = sources.as_chunks::<8>();
    let tail_at = at + 8 * groups.len();
    let targets = column.as_mut_ptr().wrapping_add(at);
    for (g, group) in groups.iter().enumerate() {
        // In range as i32: every index is below `column.len() <= i32::MAX`.
        let idx = bytemuck::cast::<[u32; 8], wide::i32x8>(*group);
        // SAFETY: 0 <= idx[l] and idx[l] + 4 <= column.len() (the caller's guarantee).
        let bytes = unsafe { crate::simd::gather_bytes(column, idx) };
        // SAFETY: targets at + 8g..at + 8g + 8 are inside `column` (the caller's
        // guarantee); the pairs do not chain, so no later group reads a byte written here.
        unsafe { targets.add(8 * g).cast::<[u8; 8]>().write_unaligned(bytes) };
    }
    for (to, &from) in (tail_at..).zip(tail) {
        column[to] = column[from as usize];
    }
}

/// [`copy_lanes`] for 64-bit columns, four lanes at a time: one gather per column reads
/// four sources' words and one 32-byte store writes the four (side by side) targets.
/// The same pairs, the same order, the same words.
///
/// # Panics
/// As [`copy_lanes`].
pub fn copy_word_lanes(columns: &mut [u64], stride: usize, sources: &[u32], at: usize) {
    assert!(
        stride > 0 && columns.len().is_multiple_of(stride),
        "columns must be whole columns of the stride"
    );
    largest_lane_index(sources, at, stride);
    if stride > i32::MAX as usize {
        copy_lanes(columns, stride, sources, at);
        return;
    }
    let (groups, tail) = sources.as_chunks::<4>();
    let tail_at = at + 4 * groups.len();
    for column in columns.chunks_exact_mut(stride) {
        let targets = column.as_mut_ptr().wrapping_add(at);
        for (g, group) in groups.iter().enumerate() {
            // In range as i32: every index is below `stride <= i32::MAX`.
            let idx = bytemuck::cast::<[u32; 4], [i32; 4]>(*group);
            // SAFETY: 0 <= idx[l] < stride = column.len() (checked above).
            let words = unsafe { crate::simd::gather_u64x4(column, idx) };
            // SAFETY: targets at + 4g..at + 4g + 4 lie below at + sources.len() <= stride
            // (checked above), inside `column`; the pairs do not chain, so no later
            // group reads a word written here.
            unsafe { targets.add(4 * g).cast::<[u64; 4]>().write_unaligned(words) };
        }
        for (to, &from) in (tail_at..).zip(tail) {
            column[to] = column[from as usize];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{copy_byte_lanes, copy_lanes, copy_word_lanes};

    #[test]
    fn runs_are_told_from_near_runs() {
        use super::is_run;
        let run: Vec<u32> = (5..42).collect();
        assert!(is_run(&run, 5) && is_run(&run[..8], 5) && is_run(&[], 9));
        assert!(!is_run(&run, 4) && !is_run(&run, 6));
        for k in [0, 7, 8, 20, 36] {
            let mut near = run.clone();
            near[k] += 1;
            assert!(!is_run(&near, 5), "changed at {k}");
        }
        // No wrap past u32::MAX counts as a run.
        assert!(!is_run(&[u32::MAX, 0], u32::MAX as usize));
        assert!(!is_run(&[0], usize::MAX));
    }

    #[test]
    fn byte_and_word_lanes_are_copied_as_the_lane_loop_copies_them() {
        // Three columns of 64 lanes, lane i of column c holding 64 c + i (mod 256).
        let stride = 64;
        let fresh: Vec<u8> = (0..3 * stride).map(|k| k as u8).collect();
        let cases: [(Vec<u32>, usize); 5] = [
            ((0..21).map(|t| (t * 7 % 30) as u32).collect(), 40), // scattered, a tail of 5
            (vec![3, 3, 3, 9, 9, 12, 30, 31], 32),                // one group, repeats
            (vec![60, 61, 62, 63], 0),                            // sources at the end
            ((0..16).map(|t| 40 + t).collect(), 40),              // in place
            (vec![], 64),                                         // nothing
        ];
        for (sources, at) in cases {
            let (mut by_gather, mut by_lane) = (fresh.clone(), fresh.clone());
            copy_byte_lanes(&mut by_gather, stride, &sources, at);
            copy_lanes(&mut by_lane, stride, &sources, at);
            assert_eq!(by_gather, by_lane, "{sources:?} at {at}");
            let words: Vec<u64> = fresh.iter().map(|&b| u64::from(b) << 40 | 7).collect();
            let (mut w_gather, mut w_lane) = (words.clone(), words.clone());
            copy_word_lanes(&mut w_gather, stride, &sources, at);
            copy_lanes(&mut w_lane, stride, &sources, at);
            assert_eq!(w_gather, w_lane, "{sources:?} at {at}");
            for (t, &from) in sources.iter().enumerate() {
                for c in 0..3 {
                    assert_eq!(
                        by_gather[c * stride + at + t],
                        fresh[c * stride + from as usize]
                    );
                }
            }
        }
        // Blocks of 32 copies within one window of 32 lanes (the shuffle), one lane
        // wider (the gathers), and a window that would pass the column's end.
        let stride = 160;
        let fresh: Vec<u8> = (0..2 * stride).map(|k| (k * 7) as u8).collect();
        let cases: [(Vec<u32>, usize); 4] = [
            ((0..64).map(|t| t / 2).collect(), 96),
            (
                (0..32).chain((0..32).map(|t| 40 + t + t / 31)).collect(),
                80,
            ),
            ((0..40).map(|t| 130 + t / 4).collect(), 0),
            ((0..45).map(|t| 150 + t * 9 / 45).collect(), 0),
        ];
        for (sources, at) in cases {
            let (mut by_window, mut by_lane) = (fresh.clone(), fresh.clone());
            copy_byte_lanes(&mut by_window, stride, &sources, at);
            copy_lanes(&mut by_lane, stride, &sources, at);
            assert_eq!(by_window, by_lane, "{sources:?} at {at}");
            for (t, &from) in sources.iter().enumerate() {
                for c in 0..2 {
                    let want = fresh[c * stride + from as usize];
                    assert_eq!(by_window[c * stride + at + t], want, "copy {t}");
                }
            }
        }
        let stride = 64;
        let fresh: Vec<u8> = (0..3 * stride).map(|k| k as u8).collect();
        for bad in [(&[64u32][..], 0), (&[0][..], 64), (&[0, 1][..], 63)] {
            let mut c = fresh.clone();
            let r = std::panic::catch_unwind(move || copy_byte_lanes(&mut c, stride, bad.0, bad.1));
            assert!(r.is_err(), "{bad:?}");
            let mut w = vec![0u64; 3 * stride];
            let r = std::panic::catch_unwind(move || copy_word_lanes(&mut w, stride, bad.0, bad.1));
            assert!(r.is_err(), "{bad:?}");
        }
    }

    #[test]
    fn copy_lanes_copies_every_column_and_refuses_bad_indices() {
        // Six columns of 4 lanes (one four-column pass and a remainder of two):
        // column c, lane i holds 10 c + i.
        let mut cols: Vec<u16> = (0..24).map(|k| 10 * (k / 4) + k % 4).collect();
        copy_lanes(&mut cols, 4, &[0, 1], 2);
        let want: Vec<u16> = (0..6u16)
            .flat_map(|c| [10 * c, 10 * c + 1, 10 * c, 10 * c + 1])
            .collect();
        assert_eq!(cols, want);
        // A compaction: lanes 1 and 3 to the front.
        copy_lanes(&mut cols, 4, &[1, 3], 0);
        assert_eq!(&cols[..4], &[1, 1, 0, 1]);
        for bad in [(&[4u32][..], 0), (&[0][..], 4), (&[0, 1][..], 3)] {
            let mut c = cols.clone();
            let r = std::panic::catch_unwind(move || copy_lanes(&mut c, 4, bad.0, bad.1));
            assert!(r.is_err(), "{bad:?}");
        }
    }
}
