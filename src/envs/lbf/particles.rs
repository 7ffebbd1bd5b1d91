//! LBF particles as structure-of-arrays columns, and the scalar access to one particle.
//!
//! One `u8` column per state field, each 64-byte aligned and padded to an odd
//! multiple of 64 lanes (so that lane i of every column does not land in one cache
//! set): agent rows, cols, levels (n each), then food rows, cols, levels (F each;
//! level 0 = eaten or never placed). `u8` keeps a 2-agent, 2-food particle at 12
//! bytes; kernels widen 16 lanes at a time to `i16x16` (every value is below 256).

use super::state::{Food, LbfState, Pos};
use bytemuck::{Pod, Zeroable};

/// Most agents and food slots a batch supports (fixed-size scratch in the kernels).
pub const MAX_ENTITIES: usize = 16;

/// Lanes per column padding unit (one cache line of `u8`).
pub const LANE_BLOCK: usize = 64;

#[repr(C, align(64))]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Block([u8; LANE_BLOCK]);

/// A batch of LBF particles, one aligned `u8` column per field.
#[derive(Clone)]
pub struct LbfColumns {
    particles: usize,
    stride: usize,
    agents: usize,
    foods: usize,
    data: Vec<Block>,
}

/// One particle read out of the columns (fixed capacity, no allocation).
#[repr(C)]
#[derive(Clone, Copy, Debug, Eq, Default, Pod, Zeroable)]
pub struct LbfParticle {
    /// Agent rows.
    pub ar: [u8; MAX_ENTITIES],
    /// Agent columns.
    pub ac: [u8; MAX_ENTITIES],
    /// Agent levels.
    pub al: [u8; MAX_ENTITIES],
    /// Food rows.
    pub fr: [u8; MAX_ENTITIES],
    /// Food columns.
    pub fc: [u8; MAX_ENTITIES],
    /// Food levels (0 = no food in this slot).
    pub fl: [u8; MAX_ENTITIES],
}

impl PartialEq for LbfParticle {
    /// Every byte alike, the fields' too: one branch-free pass over the 96 bytes (the
    /// guided proposals compare each copy they touch with the particle they read).
    fn eq(&self, other: &Self) -> bool {
        let (a, b) = (bytemuck::bytes_of(self), bytemuck::bytes_of(other));
        a.iter().zip(b).fold(0u8, |diff, (x, y)| diff | (x ^ y)) == 0
    }
}

impl LbfColumns {
    /// Room for `particles` particles of `agents` agents and `foods` food slots.
    pub fn new(particles: usize, agents: usize, foods: usize) -> Self {
        assert!(
            agents <= MAX_ENTITIES && foods <= MAX_ENTITIES,
            "checked by LbfModel::new"
        );
        // An odd number of 64-lane blocks per column: with a power-of-two stride (J =
        // 4096, say) every column's lane i would fall in the same L1 set, and a refill
        // touching lane i of 12-18 columns would evict itself (8-way to 12-way caches).
        let blocks = particles.div_ceil(LANE_BLOCK).max(1);
        let stride = (blocks | 1) * LANE_BLOCK;
        let columns = 3 * (agents + foods);
        Self {
            particles,
            stride,
            agents,
            foods,
            // One block of tail padding, so that 16-lane loads of a short last group
            // of the last column stay inside the buffer.
            data: vec![Block([0; LANE_BLOCK]); columns * stride / LANE_BLOCK + 1],
        }
    }

    /// Particles held (J).
    pub fn len(&self) -> usize {
        self.particles
    }

    /// True when the batch holds no particle.
    pub fn is_empty(&self) -> bool {
        self.particles == 0
    }

    /// Lanes per column: J padded to an odd multiple of 64 (so columns do not alias
    /// in the cache).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Agents per particle.
    pub fn agents(&self) -> usize {
        self.agents
    }

    /// Food slots per particle.
    pub fn foods(&self) -> usize {
        self.foods
    }

    /// All columns, back to back.
    #[inline]
    pub fn bytes(&self) -> &[u8] {
        let len = self.columns() * self.stride;
        &bytemuck::cast_slice(&self.data)[..len]
    }

    /// All columns, back to back, mutable.
    #[inline]
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        let len = self.columns() * self.stride;
        &mut bytemuck::cast_slice_mut(&mut self.data)[..len]
    }

    /// All columns and the 64-byte tail padding block, for whole-lane loads that may
    /// run up to 63 bytes past the last column's lanes.
    #[inline]
    pub fn padded_bytes_mut(&mut self) -> &mut [u8] {
        bytemuck::cast_slice_mut(&mut self.data)
    }

    /// Start of agent `a`'s row column.
    pub fn agent_row(&self, a: usize) -> usize {
        a * self.stride
    }
    /// Start of agent `a`'s column column.
    pub fn agent_col(&self, a: usize) -> usize {
        (self.agents + a) * self.stride
    }
    /// Start of agent `a`'s level column.
    pub fn agent_level(&self, a: usize) -> usize {
        (2 * self.agents + a) * self.stride
    }
    /// Start of food `f`'s row column.
    pub fn food_row(&self, f: usize) -> usize {
        (3 * self.agents + f) * self.stride
    }
    /// Start of food `f`'s column column.
    pub fn food_col(&self, f: usize) -> usize {
        (3 * self.agents + self.foods + f) * self.stride
    }
    /// Start of food `f`'s level column.
    pub fn food_level(&self, f: usize) -> usize {
        (3 * self.agents + 2 * self.foods + f) * self.stride
    }

    /// Number of columns.
    pub fn columns(&self) -> usize {
        3 * (self.agents + self.foods)
    }

    /// Particle `i`.
    pub fn get(&self, i: usize) -> LbfParticle {
        self.get_counted(i, (self.agents, self.foods))
    }

    /// [`LbfColumns::get`] with the entity counts given, so that a caller specialised
    /// to a shape reads them as constants (its loops unroll).
    ///
    /// # Panics
    /// If the counts are not the columns' or `i` is out of range.
    #[inline(always)]
    pub(crate) fn get_counted(&self, i: usize, (n, nf): (usize, usize)) -> LbfParticle {
        assert!(n == self.agents && nf == self.foods, "entity counts differ");
        let stride = self.stride;
        assert!(i < stride, "particle {i} out of range");
        let mut p = LbfParticle::default();
        // Read field by field, as `set` writes: the columns are the fields' entities in
        // order, so every byte is one load at a stride from the last.
        let lane = &self.bytes()[i..];
        let at = |c: usize| {
            // SAFETY: every c below is < 3n + 3nf = columns (the counts are the
            // columns', asserted above) and i < stride (asserted above); the columns
            // are `columns * stride` bytes, so `c * stride` is in bounds of `lane`,
            // which starts at byte i.
            unsafe { *lane.get_unchecked(c * stride) }
        };
        for e in 0..n {
            p.ar[e] = at(e);
            p.ac[e] = at(n + e);
            p.al[e] = at(2 * n + e);
        }
        let food = 3 * n;
        for f in 0..nf {
            p.fr[f] = at(food + f);
            p.fc[f] = at(food + nf + f);
            p.fl[f] = at(food + 2 * nf + f);
        }
        p
    }

    /// Writes particle `i`.
    pub fn set(&mut self, i: usize, p: &LbfParticle) {
        self.set_counted(i, p, (self.agents, self.foods));
    }

    /// [`LbfColumns::set`] with the entity counts given ([`LbfColumns::get_counted`]).
    ///
    /// # Panics
    /// If the counts are not the columns' or `i` is out of range.
    #[inline(always)]
    pub(crate) fn set_counted(&mut self, i: usize, p: &LbfParticle, (n, nf): (usize, usize)) {
        assert!(n == self.agents && nf == self.foods, "entity counts differ");
        let stride = self.stride;
        assert!(i < stride, "particle {i} out of range");
        // Written field by field: the columns are the fields' entities in order.
        let lane = &mut self.bytes_mut()[i..];
        let mut put = |c: usize, v: u8| {
            // SAFETY: every c below is < 3n + 3nf = columns (the counts are the
            // columns', asserted above) and i < stride (asserted above); the columns
            // are `columns * stride` bytes, so `c * stride` is in bounds of `lane`,
            // which starts at byte i.
            unsafe { *lane.get_unchecked_mut(c * stride) = v }
        };
        let (ar, ac, al) = (&p.ar[..n], &p.ac[..n], &p.al[..n]);
        for e in 0..n {
            put(e, ar[e]);
            put(n + e, ac[e]);
            put(2 * n + e, al[e]);
        }
        let (fr, fc, fl) = (&p.fr[..nf], &p.fc[..nf], &p.fl[..nf]);
        let food = 3 * n;
        for f in 0..nf {
            put(food + f, fr[f]);
            put(food + nf + f, fc[f]);
            put(food + 2 * nf + f, fl[f]);
        }
    }

    /// Keeps the particles whose bit is set in `mask` (bit `i % 64` of word `i / 64`),
    /// moved to the front of every column in index order; returns how many. Eight lanes
    /// at a time: one byte shuffle per column packs a chunk's kept bytes together.
    /// Bytes past the kept count are left unspecified.
    ///
    /// # Panics
    /// If `mask` has fewer than `len().div_ceil(64)` words.
    pub fn compact(&mut self, mask: &[u64]) -> usize {
        self.compact_columns(mask, self.columns())
    }

    /// [`LbfColumns::compact`] with the column count as an argument, so that a caller
    /// that knows it as a constant gets the per-chunk column loop unrolled.
    ///
    /// # Panics
    /// If `columns` is not the batch's column count, or `mask` is short.
    #[inline(always)]
    pub(super) fn compact_columns(&mut self, mask: &[u64], columns: usize) -> usize {
        let (j, stride) = (self.particles, self.stride);
        assert_eq!(columns, self.columns());
        crate::columns::compact_byte_columns(self.bytes_mut(), (stride, columns), j, mask)
    }

    /// Lane `sources[t]` copied onto lane `at + t` in every column, t in order; a
    /// whole-prefix copy (`sources` = 0, 1, ...) is one `copy_within` per column, an
    /// in-place one (`sources[t] = at + t`) nothing. The pairs must not chain: each
    /// source is below `at` or is its own target.
    ///
    /// # Panics
    /// If an index is not below the stride.
    pub fn copy_lanes_to(&mut self, sources: &[u32], at: usize) {
        let (stride, m) = (self.stride, sources.len());
        let in_range = |start: usize| start.checked_add(m).is_some_and(|end| end <= stride);
        let data = self.bytes_mut();
        if m == 0 || crate::filter::is_run(sources, at) {
            assert!(in_range(at), "particle index out of range");
        } else if crate::filter::is_run(sources, sources[0] as usize) {
            let from = sources[0] as usize;
            assert!(
                in_range(from) && in_range(at),
                "particle index out of range"
            );
            for column in data.chunks_exact_mut(stride) {
                column.copy_within(from..from + m, at);
            }
        } else {
            crate::filter::copy_byte_lanes(data, stride, sources, at);
        }
    }

    /// `dst[k] = src[indices[k]]`, column by column; `src` may hold more or fewer
    /// particles than `self` (each batch's columns are read at its own stride).
    pub fn gather_from(&mut self, src: &LbfColumns, indices: &[u32]) {
        let (stride, src_stride) = (self.stride, src.stride);
        let (s, d) = (src.bytes(), self.bytes_mut());
        for c in 0..src.columns() {
            let from = &s[c * src_stride..(c + 1) * src_stride];
            let to = &mut d[c * stride..(c + 1) * stride];
            for (t, &i) in to.iter_mut().zip(indices) {
                *t = from[i as usize];
            }
        }
    }
}

impl LbfParticle {
    /// The particle as an env state (food row-major). `food_spawned` is not estimated:
    /// it is set to the sum of the food levels left, the least valid value.
    pub fn to_state(&self, agents: usize, foods: usize, current_step: u64) -> LbfState {
        let mut state = LbfState {
            current_step,
            ..LbfState::default()
        };
        self.write_state(agents, foods, current_step, &mut state);
        state
    }

    /// [`LbfParticle::to_state`] into an existing state, reusing its buffers.
    pub fn write_state(&self, agents: usize, foods: usize, current_step: u64, out: &mut LbfState) {
        out.current_step = current_step;
        out.positions.clear();
        out.levels.clear();
        for a in 0..agents {
            out.positions
                .push(Pos::new(usize::from(self.ar[a]), usize::from(self.ac[a])));
            out.levels.push(u32::from(self.al[a]));
        }
        out.food.clear();
        for f in 0..foods {
            if self.fl[f] > 0 {
                out.food.push(Food {
                    pos: Pos::new(usize::from(self.fr[f]), usize::from(self.fc[f])),
                    level: u32::from(self.fl[f]),
                });
            }
        }
        out.food.sort_unstable();
        out.food_spawned = out.food.iter().map(|f| f.level).sum();
        out.game_over = false;
    }

    /// A particle holding `state` (food in list order, the remaining slots empty).
    /// Values must fit in `u8` (checked by `LbfModel::new` for the grid and levels).
    pub fn from_state(state: &LbfState) -> Self {
        Self::from_parts(&state.positions, &state.levels, state.food.iter().copied())
    }

    /// [`LbfParticle::from_state`] from the state's parts (an env's, read in place).
    pub fn from_parts(positions: &[Pos], levels: &[u32], food: impl Iterator<Item = Food>) -> Self {
        let mut p = LbfParticle::default();
        for (a, (pos, &level)) in positions.iter().zip(levels).enumerate().take(MAX_ENTITIES) {
            p.ar[a] = pos.row as u8;
            p.ac[a] = pos.col as u8;
            p.al[a] = level.min(255) as u8;
        }
        for (f, food) in food.enumerate().take(MAX_ENTITIES) {
            p.fr[f] = food.pos.row as u8;
            p.fc[f] = food.pos.col as u8;
            p.fl[f] = food.level.min(255) as u8;
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn particles_are_equal_exactly_when_every_field_is() {
        let mut rng = crate::rng::stream(3, 3);
        let mut p = LbfParticle::default();
        for b in bytemuck::bytes_of_mut(&mut p) {
            *b = crate::rng::uniform_index(&mut rng, 256) as u8;
        }
        let same = p;
        assert_eq!(p, same);
        let fields = |q: &LbfParticle| [q.ar, q.ac, q.al, q.fr, q.fc, q.fl];
        // Each byte of each field changed alone (by every bit) makes them differ.
        for k in 0..std::mem::size_of::<LbfParticle>() {
            for bit in 0..8 {
                let mut q = p;
                bytemuck::bytes_of_mut(&mut q)[k] ^= 1 << bit;
                assert_ne!(p, q, "byte {k}, bit {bit}");
                assert_ne!(fields(&p), fields(&q));
            }
        }
    }

    #[test]
    fn get_reads_each_field_from_its_column_by_hand() {
        // 2 agents, 3 food slots: 15 columns; byte = 16 * column + particle.
        let mut cols = LbfColumns::new(5, 2, 3);
        let stride = cols.bytes().len() / 15;
        for (k, b) in cols.bytes_mut().iter_mut().enumerate() {
            *b = (16 * (k / stride) + k % stride) as u8;
        }
        let p = cols.get(3);
        // Columns in order: agent rows 0-1, cols 2-3, levels 4-5, food rows 6-8, cols
        // 9-11, levels 12-14; every unused entry stays 0.
        assert_eq!(&p.ar[..3], &[3, 19, 0]);
        assert_eq!(&p.ac[..3], &[35, 51, 0]);
        assert_eq!(&p.al[..3], &[67, 83, 0]);
        assert_eq!(&p.fr[..4], &[99, 115, 131, 0]);
        assert_eq!(&p.fc[..4], &[147, 163, 179, 0]);
        assert_eq!(&p.fl[..4], &[195, 211, 227, 0]);
        // And `set` writes back exactly those bytes.
        let before = cols.bytes().to_vec();
        cols.set(3, &p);
        assert_eq!(cols.bytes(), &before[..]);
    }

    #[test]
    fn get_and_set_round_trip() {
        // 70 particles (more than one 64-lane block), 3 agents and 2 food slots.
        let mut b = LbfColumns::new(70, 3, 2);
        for i in 0..70 {
            let mut p = LbfParticle::default();
            for a in 0..3 {
                (p.ar[a], p.ac[a], p.al[a]) = (i as u8, a as u8, 1 + a as u8);
            }
            for f in 0..2 {
                (p.fr[f], p.fc[f], p.fl[f]) = (f as u8 + 1, i as u8, 2);
            }
            b.set(i, &p);
        }
        assert_eq!(b.get(69).ar[..3], [69, 69, 69]);
        assert_eq!(b.get(5).fc[..2], [5, 5]);
        assert_eq!(b.get(1).ar[0], 1);
    }

    #[test]
    fn compaction_keeps_the_marked_particles_in_order() {
        // 8-lane chunks and a scalar tail (J = 77), with random masks, against a
        // particle-by-particle compaction.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (agents, foods) in [(1, 1), (2, 2), (3, 4)] {
            for density in [0u64, 1, 2, 3] {
                let j = 77;
                let mut b = LbfColumns::new(j, agents, foods);
                for i in 0..j {
                    let v: [u8; 6 * MAX_ENTITIES] = std::array::from_fn(|_| next() as u8);
                    b.set(i, bytemuck::cast_ref(&v));
                }
                // density 0: none kept; 3: most kept.
                let mask: Vec<u64> = (0..2)
                    .map(|_| match density {
                        0 => 0,
                        1 => next() & next(),
                        2 => next(),
                        _ => next() | next(),
                    })
                    .collect();
                let before: Vec<LbfParticle> = (0..j).map(|i| b.get(i)).collect();
                let want: Vec<LbfParticle> = (0..j)
                    .filter(|&i| mask[i / 64] >> (i % 64) & 1 == 1)
                    .map(|i| before[i])
                    .collect();
                assert_eq!(b.compact(&mask), want.len());
                for (t, p) in want.iter().enumerate() {
                    assert_eq!(b.get(t), *p, "slot {t}");
                }
            }
        }
    }

    #[test]
    fn lane_copies_cover_prefix_in_place_and_scattered_sources() {
        let mut b = LbfColumns::new(40, 1, 1);
        for i in 0..40 {
            let mut p = LbfParticle::default();
            (p.ar[0], p.fl[0]) = (i as u8, 100 + i as u8);
            b.set(i, &p);
        }
        b.copy_lanes_to(&[0, 1, 2], 10); // a prefix
        b.copy_lanes_to(&[20, 21], 20); // in place
        b.copy_lanes_to(&[5, 3], 30); // scattered
        let rows: Vec<u8> = (0..40).map(|i| b.get(i).ar[0]).collect();
        let mut want: Vec<u8> = (0..40).collect();
        want[10..13].copy_from_slice(&[0, 1, 2]);
        want[30..32].copy_from_slice(&[5, 3]);
        assert_eq!(rows, want);
        assert_eq!(b.get(31).fl[0], 103);
        let r = std::panic::catch_unwind(move || b.copy_lanes_to(&[0, 1], b.stride() - 1));
        assert!(r.is_err());
    }

    #[test]
    fn strides_are_odd_multiples_of_the_lane_block() {
        // Power-of-two particle counts get one more block, so columns do not alias.
        for (j, stride) in [
            (1, 64),
            (64, 64),
            (70, 192),
            (128, 192),
            (4096, 4160),
            (4100, 4160),
        ] {
            assert_eq!(LbfColumns::new(j, 2, 2).stride(), stride, "J = {j}");
        }
    }

    #[test]
    fn gather_reads_a_batch_of_another_size_particle_by_particle() {
        // Sources with a longer and a shorter column stride than the destination's.
        let particle = |i: usize| {
            let mut p = LbfParticle::default();
            for a in 0..2 {
                (p.ar[a], p.ac[a], p.al[a]) = (i as u8, (i / 7) as u8 + a as u8, 1 + a as u8);
            }
            for f in 0..3 {
                (p.fr[f], p.fc[f], p.fl[f]) = (f as u8, (i * 3 % 251) as u8, (i % 5) as u8);
            }
            p
        };
        for (from, to) in [(300, 70), (70, 300), (64, 64)] {
            let mut src = LbfColumns::new(from, 2, 3);
            for i in 0..from {
                src.set(i, &particle(i));
            }
            let indices: Vec<u32> = (0..to).map(|k| ((k * 37 + 5) % from) as u32).collect();
            let mut dst = LbfColumns::new(to, 2, 3);
            dst.gather_from(&src, &indices);
            for (k, &i) in indices.iter().enumerate() {
                assert_eq!(dst.get(k), particle(i as usize), "{from} -> {to}, slot {k}");
            }
        }
    }
}
