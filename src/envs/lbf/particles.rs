//! LBF particles as structure-of-arrays columns, and the scalar access to one particle.
//!
//! One `u8` column per state field, each 64-byte aligned and padded to a multiple
//! of 64 lanes: agent rows, cols, levels (n each), then food rows, cols, levels (F
//! each; level 0 = eaten or never placed). `u8` keeps a 2-agent, 2-food particle
//! at 12 bytes; kernels widen 8 lanes at a time to `f32x8`, where every value
//! (all below 256) is exact.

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
    /// Row-major records (one particle after another) for the random-access work
    /// of a refill: copying columns to records one column at a time keeps every
    /// pass inside one column, where reading particle by particle would touch a
    /// cache line per column for each particle.
    records: Vec<u8>,
}

/// One particle read out of the columns (fixed capacity, no allocation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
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
        let stride = particles.div_ceil(LANE_BLOCK).max(1) * LANE_BLOCK;
        let columns = 3 * (agents + foods);
        Self {
            particles,
            stride,
            agents,
            foods,
            data: vec![Block([0; LANE_BLOCK]); columns * stride / LANE_BLOCK],
            records: vec![0; columns * particles],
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

    /// Lanes per column (J padded to a multiple of 64).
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
    pub fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.data)
    }

    /// All columns, back to back, mutable.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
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
        let b = self.bytes();
        let mut p = LbfParticle::default();
        for a in 0..self.agents {
            p.ar[a] = b[self.agent_row(a) + i];
            p.ac[a] = b[self.agent_col(a) + i];
            p.al[a] = b[self.agent_level(a) + i];
        }
        for f in 0..self.foods {
            p.fr[f] = b[self.food_row(f) + i];
            p.fc[f] = b[self.food_col(f) + i];
            p.fl[f] = b[self.food_level(f) + i];
        }
        p
    }

    /// Writes particle `i`.
    pub fn set(&mut self, i: usize, p: &LbfParticle) {
        let (n, f) = (self.agents, self.foods);
        let offsets: [usize; 6] = [
            self.agent_row(0),
            self.agent_col(0),
            self.agent_level(0),
            self.food_row(0),
            self.food_col(0),
            self.food_level(0),
        ];
        let stride = self.stride;
        let b = self.bytes_mut();
        for a in 0..n {
            b[offsets[0] + a * stride + i] = p.ar[a];
            b[offsets[1] + a * stride + i] = p.ac[a];
            b[offsets[2] + a * stride + i] = p.al[a];
        }
        for k in 0..f {
            b[offsets[3] + k * stride + i] = p.fr[k];
            b[offsets[4] + k * stride + i] = p.fc[k];
            b[offsets[5] + k * stride + i] = p.fl[k];
        }
    }

    /// Copies particle `indices[k]` into record k, for every k, one column at a time.
    pub fn load_records(&mut self, indices: &[u32]) {
        let (cols, stride) = (self.columns(), self.stride);
        let bytes: &[u8] = bytemuck::cast_slice(&self.data);
        for c in 0..cols {
            let column = &bytes[c * stride..(c + 1) * stride];
            for (k, &i) in indices.iter().enumerate() {
                self.records[k * cols + c] = column[i as usize];
            }
        }
    }

    /// Writes record k into particle `indices[k]`, for every k, one column at a time.
    pub fn store_records(&mut self, indices: &[u32]) {
        let (cols, stride) = (self.columns(), self.stride);
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut self.data);
        for c in 0..cols {
            let column = &mut bytes[c * stride..(c + 1) * stride];
            for (k, &i) in indices.iter().enumerate() {
                column[i as usize] = self.records[k * cols + c];
            }
        }
    }

    /// Record k as a particle.
    pub fn record(&self, k: usize) -> LbfParticle {
        let cols = self.columns();
        LbfParticle::from_record(
            &self.records[k * cols..(k + 1) * cols],
            self.agents,
            self.foods,
        )
    }

    /// Overwrites record k.
    pub fn set_record(&mut self, k: usize, p: &LbfParticle) {
        let cols = self.columns();
        p.write_record(
            &mut self.records[k * cols..(k + 1) * cols],
            self.agents,
            self.foods,
        );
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

impl LbfParticle {
    /// A particle from a record laid out like the columns (agent rows, cols, levels,
    /// then food rows, cols, levels).
    pub fn from_record(rec: &[u8], agents: usize, foods: usize) -> Self {
        // Element loops, not `copy_from_slice`: these copies are a few bytes, and a
        // runtime-length slice copy becomes a `memmove` call.
        let mut p = LbfParticle::default();
        let (n, f) = (agents, foods);
        for a in 0..n {
            p.ar[a] = rec[a];
            p.ac[a] = rec[n + a];
            p.al[a] = rec[2 * n + a];
        }
        for k in 0..f {
            p.fr[k] = rec[3 * n + k];
            p.fc[k] = rec[3 * n + f + k];
            p.fl[k] = rec[3 * n + 2 * f + k];
        }
        p
    }

    /// The record of this particle (see [`LbfParticle::from_record`]).
    pub fn write_record(&self, rec: &mut [u8], agents: usize, foods: usize) {
        let (n, f) = (agents, foods);
        for a in 0..n {
            rec[a] = self.ar[a];
            rec[n + a] = self.ac[a];
            rec[2 * n + a] = self.al[a];
        }
        for k in 0..f {
            rec[3 * n + k] = self.fr[k];
            rec[3 * n + f + k] = self.fc[k];
            rec[3 * n + 2 * f + k] = self.fl[k];
        }
    }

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
