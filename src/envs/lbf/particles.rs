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
    /// For column c, where its value sits in an [`LbfParticle`] viewed as bytes.
    particle_offset: [u8; 6 * MAX_ENTITIES],
}

/// One particle read out of the columns (fixed capacity, no allocation).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Pod, Zeroable)]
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
            // One block of tail padding, so that byte gathers (4-byte reads) of the
            // last column stay inside the buffer.
            data: vec![Block([0; LANE_BLOCK]); columns * stride / LANE_BLOCK + 1],
            particle_offset: particle_offsets(agents, foods),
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

    /// All columns and the 64-byte tail padding block, for byte gathers (each reads
    /// 4 bytes at its offset; see [`crate::simd::gather_bytes`]).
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
        assert!(i < self.stride, "particle {i} out of range");
        let mut p = LbfParticle::default();
        let out: &mut [u8; 6 * MAX_ENTITIES] = bytemuck::cast_mut(&mut p);
        let bytes = self.bytes();
        debug_assert_eq!(bytes.len(), self.columns() * self.stride);
        for (c, &off) in self.particle_offset[..self.columns()].iter().enumerate() {
            // SAFETY: c < columns and i < stride (asserted above), and the columns are
            // `columns * stride` bytes, so `c * stride + i` is in bounds.
            out[usize::from(off)] = unsafe { *bytes.get_unchecked(c * self.stride + i) };
        }
        p
    }

    /// Writes particle `i`.
    pub fn set(&mut self, i: usize, p: &LbfParticle) {
        let src: &[u8; 6 * MAX_ENTITIES] = bytemuck::cast_ref(p);
        let (stride, cols) = (self.stride, self.columns());
        assert!(i < stride, "particle {i} out of range");
        let offsets = self.particle_offset;
        let bytes = self.bytes_mut();
        debug_assert_eq!(bytes.len(), cols * stride);
        for (c, &off) in offsets[..cols].iter().enumerate() {
            // SAFETY: c < columns and i < stride (asserted above), and the columns are
            // `columns * stride` bytes, so `c * stride + i` is in bounds.
            unsafe { *bytes.get_unchecked_mut(c * stride + i) = src[usize::from(off)] };
        }
    }

    /// `dst[k] = src[indices[k]]`, column by column.
    pub fn gather_from(&mut self, src: &LbfColumns, indices: &[u32]) {
        let stride = self.stride;
        let (s, d) = (src.bytes(), self.bytes_mut());
        for c in 0..src.columns() {
            let from = &s[c * stride..(c + 1) * stride];
            let to = &mut d[c * stride..(c + 1) * stride];
            for (t, &i) in to.iter_mut().zip(indices) {
                *t = from[i as usize];
            }
        }
    }
}

/// Column c's byte offset inside an [`LbfParticle`] (fields of `MAX_ENTITIES` bytes, in
/// the columns' order: agent rows, cols, levels, food rows, cols, levels).
fn particle_offsets(agents: usize, foods: usize) -> [u8; 6 * MAX_ENTITIES] {
    let mut off = [0u8; 6 * MAX_ENTITIES];
    let mut c = 0;
    for (field, count) in [
        (0, agents),
        (1, agents),
        (2, agents),
        (3, foods),
        (4, foods),
        (5, foods),
    ] {
        for e in 0..count {
            off[c] = (field * MAX_ENTITIES + e) as u8;
            c += 1;
        }
    }
    off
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
        let mut p = LbfParticle::default();
        for (a, (pos, &level)) in state
            .positions
            .iter()
            .zip(&state.levels)
            .enumerate()
            .take(MAX_ENTITIES)
        {
            p.ar[a] = pos.row as u8;
            p.ac[a] = pos.col as u8;
            p.al[a] = level.min(255) as u8;
        }
        for (f, food) in state.food.iter().enumerate().take(MAX_ENTITIES) {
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
}
