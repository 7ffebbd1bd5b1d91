//! The seam between the filter and a test bed: batched kernels over a particle batch.

use rand_xoshiro::Xoshiro256PlusPlus;

/// Per-copy probabilities of the mutation kinds (DESIGN.md §2.5).
///
/// Each refilled copy independently gets each kind with its probability; what a
/// kind means is the model's (LBF: move an entity one cell, change a level within
/// its range, re-draw an unseen food).
#[derive(Clone, Copy, Debug, PartialEq)]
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

    /// Number of agents.
    fn n_agents(&self) -> usize;
    /// Length of one agent's observation vector (the joint observation is `n_agents` of them).
    fn obs_len(&self) -> usize;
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
    /// Motion model: every particle takes the joint action.
    fn motion(&self, batch: &mut Self::Batch, joint_action: &[Self::Action]);
    /// Inverse observation fused with the distance and Eq. 2:
    /// `logits[i] = sum_j 1/sqrt(1 + ||h_j(x_i) - o_j||^2)`.
    fn logits(&self, batch: &Self::Batch, joint_obs: &[f32], logits: &mut [f32]);
    /// Refill: `batch[targets[t]] = mutate(batch[sources[t]])` for every t, in order.
    /// No target is a later source (`sources[t] == targets[t]` mutates in place).
    fn refill(
        &self,
        batch: &mut Self::Batch,
        sources: &[u32],
        targets: &[u32],
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    );
    /// `dst[k] = src[indices[k]]` for every k.
    fn gather(&self, src: &Self::Batch, indices: &[u32], dst: &mut Self::Batch);
    /// Particle `i` as a full state.
    fn state(&self, batch: &Self::Batch, i: usize) -> Self::State;
    /// A canonical identity of particle `i` (equal bytes iff equal states), appended to `out`.
    fn key(&self, batch: &Self::Batch, i: usize, out: &mut Vec<u8>);
    /// Bytes one particle occupies in one batch.
    fn bytes_per_particle(&self) -> usize;
}

/// Checks every refill index once, up front, so that per-lane loops can skip bounds checks.
///
/// # Panics
/// If an index of `sources` or `targets` is not below `stride`.
pub fn assert_lane_indices(sources: &[u32], targets: &[u32], stride: usize) {
    assert!(
        sources
            .iter()
            .chain(targets)
            .all(|&i| (i as usize) < stride),
        "particle index out of range"
    );
}

/// Copies particle `sources[k]` onto particle `targets[k]` in every column of a
/// structure-of-arrays buffer (`columns` is whole columns of `stride` lanes). Four
/// columns per pass: each pair's indices are loaded once per four lanes moved, and
/// each pass stays inside four columns' cache lines. The pairs must not chain (no
/// target is a later source), as in a refill.
///
/// # Panics
/// If an index is not below `stride`, or `columns` is not whole columns.
pub fn copy_lanes<T: Copy>(columns: &mut [T], stride: usize, sources: &[u32], targets: &[u32]) {
    assert!(
        stride > 0 && columns.len().is_multiple_of(stride),
        "columns must be whole columns of the stride"
    );
    // One check of every index up front keeps the per-lane loop free of bounds checks.
    assert_lane_indices(sources, targets, stride);
    const PASS: usize = 4;
    let mut groups = columns.chunks_exact_mut(PASS * stride);
    for group in &mut groups {
        let (a, rest) = group.split_at_mut(stride);
        let (b, rest) = rest.split_at_mut(stride);
        let (c, d) = rest.split_at_mut(stride);
        let mut pass: [&mut [T]; PASS] = [a, b, c, d];
        for (&from, &to) in sources.iter().zip(targets) {
            for column in &mut pass {
                // SAFETY: every index is below `stride` (asserted above), and each
                // column of the pass is exactly `stride` long (`chunks_exact_mut`).
                unsafe {
                    *column.get_unchecked_mut(to as usize) = *column.get_unchecked(from as usize)
                };
            }
        }
    }
    for column in groups.into_remainder().chunks_exact_mut(stride) {
        for (&from, &to) in sources.iter().zip(targets) {
            // SAFETY: as above; the remainder is whole columns of `stride`.
            unsafe {
                *column.get_unchecked_mut(to as usize) = *column.get_unchecked(from as usize)
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::copy_lanes;

    #[test]
    fn copy_lanes_copies_every_column_and_refuses_bad_indices() {
        // Six columns of 4 lanes (one four-column pass and a remainder of two):
        // column c, lane i holds 10 c + i.
        let mut cols: Vec<u16> = (0..24).map(|k| 10 * (k / 4) + k % 4).collect();
        copy_lanes(&mut cols, 4, &[0, 3], &[2, 1]);
        let want: Vec<u16> = (0..6u16)
            .flat_map(|c| [10 * c, 10 * c + 3, 10 * c, 10 * c + 3])
            .collect();
        assert_eq!(cols, want);
        let r = std::panic::catch_unwind(move || copy_lanes(&mut cols, 4, &[4], &[0]));
        assert!(r.is_err());
    }
}
