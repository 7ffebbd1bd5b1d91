//! RWARE particles as structure-of-arrays columns, and the scalar access to one particle.
//!
//! `u8` columns (J padded to a multiple of 8 lanes): agent x, y, dir, carried
//! shelf id (0 = none), has_delivered (n each); the request queue (q shelf ids).
//! Shelf positions are one record per particle instead (x, y interleaved, 2S bytes; a
//! carried shelf's entry follows its carrier, so equal states have equal bytes): no
//! batched kernel reads them, while a refill copy, a pickup's shelf search and a
//! put-down do, and those touch one record instead of 2S columns' cache lines.
//! `u64` columns: a bit grid of standing shelves and one of
//! standing *requested* shelves (H·W bits each), kept in step with the shelves
//! so the observation kernel tests a cell with one bit; and the particle's own
//! RNG state (SplitMix64), which draws the new request after a delivery.

// Entities are parallel fixed-size arrays indexed together.
#![allow(clippy::needless_range_loop)]

use super::state::{AgentState, Cell, Direction, RwareState};
use crate::columns::{LaneView, LaneWindow};
use crate::rng::numpy::Pcg64State;

/// Most agents a particle holds.
pub const MAX_AGENTS: usize = 16;
/// Most shelves (ids are `u8`).
pub const MAX_SHELVES: usize = 255;
/// Longest request queue.
pub const MAX_QUEUE: usize = 64;
/// Most 64-bit words per bit grid (maps up to 1024 cells).
pub const MAX_WORDS: usize = 16;
/// Lanes per 32-bit vector (the logits' chunk).
pub const LANES: usize = 8;
/// Lanes per byte vector (the motion's chunk), and the column stride's unit, so that a
/// motion chunk's lanes lie in every column.
pub const BYTE_LANES: usize = 32;

/// The shape of a batch: entity counts and grid words.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RwareShape {
    /// Agents n.
    pub agents: usize,
    /// Shelves S.
    pub shelves: usize,
    /// Queue length q.
    pub queue: usize,
    /// 64-bit words per bit grid.
    pub words: usize,
}

impl RwareShape {
    fn u8_columns(&self) -> usize {
        5 * self.agents + self.queue
    }
    /// Bytes of one particle's shelf record.
    fn shelf_record(&self) -> usize {
        2 * self.shelves
    }
    fn u64_columns(&self) -> usize {
        2 * self.words + 1
    }
}

/// Bytes after the last `u8` column: a 4-byte gather at its last lane stays in the buffer.
const BYTE_GATHER_TAIL: usize = 3;

/// Up to 8 particle indices, each below the stride of the batch that made them (clamped
/// when made), so that [`RwareColumns::byte_lanes_at`] can gather at them without a
/// check per lane.
#[derive(Clone, Copy, Debug)]
pub struct LaneIndices {
    idx: wide::i32x8,
    stride: usize,
}

impl LaneIndices {
    /// The indices, one per lane.
    #[inline]
    pub fn get(&self) -> wide::i32x8 {
        self.idx
    }
}

/// A batch of RWARE particles.
#[derive(Clone, Debug)]
pub struct RwareColumns {
    particles: usize,
    stride: usize,
    shape: RwareShape,
    bytes: Vec<u8>,
    /// Shelf records, particle `i` at `i * 2S..(i + 1) * 2S`.
    shelf_xy: Vec<u8>,
    words: Vec<u64>,
    /// The agents' message bits (shared: the joint action sets them).
    pub(super) messages: Vec<u8>,
    /// Scratch for the exact collision resolution of interacting lanes.
    pub(super) scratch: super::collision::CollisionResolver,
    pub(super) starts: Vec<Cell>,
    pub(super) targets: Vec<Cell>,
}

/// One particle read out of the columns (fixed capacity, no allocation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RwareParticle {
    /// Agent columns.
    pub x: [u8; MAX_AGENTS],
    /// Agent rows.
    pub y: [u8; MAX_AGENTS],
    /// Agent headings (Direction values).
    pub dir: [u8; MAX_AGENTS],
    /// Carried shelf id, 0 = none.
    pub carry: [u8; MAX_AGENTS],
    /// TWO_STAGE flags.
    pub delivered: [u8; MAX_AGENTS],
    /// Shelf columns (a carried shelf's is its carrier's).
    pub sx: [u8; MAX_SHELVES],
    /// Shelf rows (a carried shelf's is its carrier's).
    pub sy: [u8; MAX_SHELVES],
    /// Requested shelf ids, queue order.
    pub queue: [u8; MAX_QUEUE],
    /// Standing-shelf bit grid.
    pub standing: [u64; MAX_WORDS],
    /// Standing-requested-shelf bit grid.
    pub requested: [u64; MAX_WORDS],
    /// SplitMix64 state of the particle's own stream.
    pub rng: u64,
}

impl Default for RwareParticle {
    fn default() -> Self {
        Self {
            x: [0; MAX_AGENTS],
            y: [0; MAX_AGENTS],
            dir: [0; MAX_AGENTS],
            carry: [0; MAX_AGENTS],
            delivered: [0; MAX_AGENTS],
            sx: [0; MAX_SHELVES],
            sy: [0; MAX_SHELVES],
            queue: [0; MAX_QUEUE],
            standing: [0; MAX_WORDS],
            requested: [0; MAX_WORDS],
            rng: 0,
        }
    }
}

/// Bit `cell` of a grid.
#[inline]
pub fn bit(grid: &[u64], cell: usize) -> bool {
    grid[cell >> 6] >> (cell & 63) & 1 == 1
}

/// Sets or clears bit `cell`.
#[inline]
pub fn set_bit(grid: &mut [u64], cell: usize, on: bool) {
    let mask = 1u64 << (cell & 63);
    if on {
        grid[cell >> 6] |= mask;
    } else {
        grid[cell >> 6] &= !mask;
    }
}

/// SplitMix64: the particle's stream (one u64 of state, copied with the particle).
#[inline]
pub fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl RwareParticle {
    /// Whether shelf id `s` is in the queue.
    pub fn is_queued(&self, s: u8, q: usize) -> bool {
        self.queue[..q].contains(&s)
    }

    /// Rebuilds both bit grids from the shelves, carriers and queue.
    pub fn rebuild_grids(&mut self, shape: &RwareShape, width: usize) {
        self.standing[..shape.words].fill(0);
        self.requested[..shape.words].fill(0);
        let mut carried = [false; MAX_SHELVES];
        for a in 0..shape.agents {
            if self.carry[a] != 0 {
                carried[self.carry[a] as usize - 1] = true;
            }
        }
        for s in 0..shape.shelves {
            if !carried[s] {
                let cell = self.sy[s] as usize * width + self.sx[s] as usize;
                set_bit(&mut self.standing, cell, true);
                if self.is_queued(s as u8 + 1, shape.queue) {
                    set_bit(&mut self.requested, cell, true);
                }
            }
        }
    }

    /// The particle as an env state (counters and numpy RNG zero: a particle has none).
    pub fn to_state(&self, shape: &RwareShape, msg_bits: usize, messages: &[u8]) -> RwareState {
        let agents = (0..shape.agents)
            .map(|a| AgentState {
                x: self.x[a] as usize,
                y: self.y[a] as usize,
                dir: Direction::from_code(u64::from(self.dir[a])).unwrap_or_default(),
                carrying: (self.carry[a] != 0).then_some(self.carry[a] as usize),
                has_delivered: self.delivered[a] != 0,
                message: (msg_bits > 0)
                    .then(|| messages[a * msg_bits..(a + 1) * msg_bits].to_vec()),
            })
            .collect::<Vec<_>>();
        let mut shelves: Vec<Cell> = (0..shape.shelves)
            .map(|s| Cell::new(self.sx[s] as usize, self.sy[s] as usize))
            .collect();
        for a in &agents {
            if let Some(s) = a.carrying {
                shelves[s - 1] = a.cell();
            }
        }
        RwareState {
            agents,
            shelves,
            request_queue: self.queue[..shape.queue]
                .iter()
                .map(|&s| s as usize)
                .collect(),
            cur_steps: 0,
            cur_inactive_steps: 0,
            rng: Pcg64State {
                state: 0,
                inc: 1,
                has_uint32: false,
                uinteger: 0,
            },
        }
    }

    /// A particle from an env state (which must fit the shape), with stream `rng`.
    pub fn from_state(state: &RwareState, shape: &RwareShape, width: usize, rng: u64) -> Self {
        let mut p = Self::default();
        for (a, s) in state.agents.iter().enumerate() {
            p.x[a] = s.x as u8;
            p.y[a] = s.y as u8;
            p.dir[a] = s.dir.code();
            p.carry[a] = s.carrying.map_or(0, |c| c as u8);
            p.delivered[a] = u8::from(s.has_delivered);
        }
        for (s, c) in state.shelves.iter().enumerate() {
            p.sx[s] = c.x as u8;
            p.sy[s] = c.y as u8;
        }
        for (k, &s) in state.request_queue.iter().enumerate() {
            p.queue[k] = s as u8;
        }
        p.rng = rng;
        p.rebuild_grids(shape, width);
        p
    }
}

impl RwareColumns {
    /// Room for `particles` particles of `shape`, with `msg_bits` message bits per agent.
    pub fn new(
        particles: usize,
        shape: RwareShape,
        msg_bits: usize,
        width: usize,
        height: usize,
    ) -> Self {
        let stride = particles.div_ceil(BYTE_LANES).max(1) * BYTE_LANES;
        Self {
            particles,
            stride,
            shape,
            // Three bytes past the last column, for the listed lanes' 4-byte gathers.
            bytes: vec![0; shape.u8_columns() * stride + BYTE_GATHER_TAIL],
            shelf_xy: vec![0; shape.shelf_record() * stride],
            words: vec![0; shape.u64_columns() * stride],
            messages: vec![0; shape.agents * msg_bits],
            scratch: super::collision::CollisionResolver::for_agents(width, height, shape.agents),
            starts: Vec::with_capacity(shape.agents),
            targets: Vec::with_capacity(shape.agents),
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

    /// Lanes per column.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The entity counts.
    pub fn shape(&self) -> RwareShape {
        self.shape
    }

    /// The `u8` column `c` (see the module docs for the order).
    #[inline]
    pub fn col(&self, c: usize) -> &[u8] {
        &self.bytes[c * self.stride..(c + 1) * self.stride]
    }

    /// The `u8` column `c`, mutable.
    #[inline]
    pub fn col_mut(&mut self, c: usize) -> &mut [u8] {
        &mut self.bytes[c * self.stride..(c + 1) * self.stride]
    }

    /// Lanes `base..base + 32` of every `u8` column, checked once (`base` a multiple of
    /// 32: the stride is one, so the group's lanes lie in every column).
    #[inline(always)]
    pub(crate) fn lane_view(&self, base: usize) -> LaneView<'_> {
        let layout = (self.stride, self.shape.u8_columns());
        LaneView::new(&self.bytes, layout, base, BYTE_LANES)
    }

    /// [`RwareColumns::lane_view`], mutable.
    #[inline(always)]
    pub(crate) fn lane_window(&mut self, base: usize) -> LaneWindow<'_> {
        let layout = (self.stride, self.shape.u8_columns());
        LaneWindow::new(&mut self.bytes, layout, base, BYTE_LANES)
    }

    /// Sets shelf `s`'s coordinates in particle `i`'s record.
    #[inline]
    pub(super) fn set_shelf_xy(&mut self, i: usize, s: usize, x: u8, y: u8) {
        let at = i * self.shape.shelf_record() + 2 * s;
        self.shelf_xy[at..at + 2].copy_from_slice(&[x, y]);
    }

    /// Column index of agent field `f` (0 x, 1 y, 2 dir, 3 carry, 4 delivered) of agent `a`.
    #[inline]
    pub fn agent_col(&self, f: usize, a: usize) -> usize {
        f * self.shape.agents + a
    }

    /// Column index of request-queue slot `k` (after the agents' five fields).
    #[inline]
    pub fn queue_col(&self, k: usize) -> usize {
        5 * self.shape.agents + k
    }

    /// Word `w` of particle `i`'s standing grid.
    #[inline]
    pub fn standing_word(&self, w: usize, i: usize) -> u64 {
        self.words[w * self.stride + i]
    }

    /// Word `w` of particle `i`'s requested grid.
    #[inline]
    pub fn requested_word(&self, w: usize, i: usize) -> u64 {
        self.words[(self.shape.words + w) * self.stride + i]
    }

    /// The standing-grid columns as 32-bit halves: word `w` of particle `i` is halves
    /// `2 (w stride + i)` and `2 (w stride + i) + 1`, the low one first on little-endian
    /// targets.
    #[inline]
    pub fn standing_halves(&self) -> &[u32] {
        bytemuck::cast_slice(&self.words[..self.shape.words * self.stride])
    }

    /// Word `w` of the standing grid of the 8 particles from `base` (a multiple of 8).
    #[inline]
    pub fn standing_lanes(&self, w: usize, base: usize) -> [u64; LANES] {
        let at = w * self.stride + base;
        self.words[at..at + LANES]
            .try_into()
            .expect("stride is a multiple of 8")
    }

    /// Word `w` of the requested grid of the 8 particles from `base`.
    #[inline]
    pub fn requested_lanes(&self, w: usize, base: usize) -> [u64; LANES] {
        let at = (self.shape.words + w) * self.stride + base;
        self.words[at..at + LANES]
            .try_into()
            .expect("stride is a multiple of 8")
    }

    /// Particles `list` (1 to 8, the last repeated into the lanes past it) as gather
    /// indices, each clamped below the stride.
    ///
    /// # Panics
    /// If `list` is empty or longer than 8.
    #[inline]
    pub fn lane_indices(&self, list: &[u32]) -> LaneIndices {
        let idx: [u32; LANES] = match <[u32; LANES]>::try_from(list) {
            // A whole chunk, as one load.
            Ok(whole) => whole,
            Err(_) => {
                let last = *list.last().expect("at least one particle");
                assert!(list.len() <= LANES, "at most 8 particles");
                std::array::from_fn(|l| list.get(l).copied().unwrap_or(last))
            }
        };
        let top = wide::u32x8::splat(self.stride as u32 - 1);
        LaneIndices {
            idx: bytemuck::cast(wide::u32x8::from(idx).min(top)),
            stride: self.stride,
        }
    }

    /// `u8` column `c` of the particles `at`, widened: one gather.
    ///
    /// # Panics
    /// If `c` is not a `u8` column, or `at` was made by a batch of another stride.
    #[inline(always)]
    pub fn byte_lanes_at(&self, c: usize, at: LaneIndices) -> wide::i32x8 {
        assert!(c < self.shape.u8_columns(), "no such column");
        assert_eq!(at.stride, self.stride, "indices of another batch");
        let offset = wide::i32x8::splat((c * self.stride) as i32);
        // SAFETY: every lane of `at` is in 0..stride (`lane_indices` clamps it to the
        // stride of the batch that made it, which is this one's, asserted), so each
        // read, 4 bytes from c * stride + at[l], ends at most at u8_columns * stride +
        // 2, inside `bytes` (BYTE_GATHER_TAIL = 3 bytes follow the last column). The
        // offsets fit an i32: the buffer was allocated, so its length is below isize::MAX,
        // and strides past i32::MAX are refused below.
        assert!(
            self.bytes.len() <= i32::MAX as usize,
            "batch too large for gathers"
        );
        unsafe { crate::simd::gather_byte_lanes(&self.bytes, offset + at.get()) }
    }

    /// Word `w` of `u64` column group `grid` (0: standing, 1: requested) of the particles
    /// `at`, as its low and high 32-bit halves.
    #[inline(always)]
    pub fn word_halves_at(
        &self,
        grid: usize,
        w: usize,
        at: LaneIndices,
    ) -> (wide::u32x8, wide::u32x8) {
        let halves: &[u32] = bytemuck::cast_slice(&self.words);
        let column = grid * self.shape.words + w;
        let low = wide::i32x8::splat((2 * column * self.stride) as i32) + (at.get() << 1_u32);
        (
            crate::simd::gather_words(halves, low),
            crate::simd::gather_words(halves, low + wide::i32x8::splat(1)),
        )
    }

    /// Particle `i`.
    pub fn get(&self, i: usize) -> RwareParticle {
        let mut p = RwareParticle::default();
        let sh = self.shape;
        let s = self.stride;
        let b = &self.bytes;
        for a in 0..sh.agents {
            p.x[a] = b[a * s + i];
            p.y[a] = b[(sh.agents + a) * s + i];
            p.dir[a] = b[(2 * sh.agents + a) * s + i];
            p.carry[a] = b[(3 * sh.agents + a) * s + i];
            p.delivered[a] = b[(4 * sh.agents + a) * s + i];
        }
        let rec = &self.shelf_xy[i * sh.shelf_record()..(i + 1) * sh.shelf_record()];
        for (k, xy) in rec.chunks_exact(2).enumerate() {
            (p.sx[k], p.sy[k]) = (xy[0], xy[1]);
        }
        let base = 5 * sh.agents;
        for k in 0..sh.queue {
            p.queue[k] = b[(base + k) * s + i];
        }
        for w in 0..sh.words {
            p.standing[w] = self.words[w * s + i];
            p.requested[w] = self.words[(sh.words + w) * s + i];
        }
        p.rng = self.words[2 * sh.words * s + i];
        p
    }

    /// Writes particle `i`.
    pub fn set(&mut self, i: usize, p: &RwareParticle) {
        let sh = self.shape;
        let s = self.stride;
        let b = &mut self.bytes;
        for a in 0..sh.agents {
            b[a * s + i] = p.x[a];
            b[(sh.agents + a) * s + i] = p.y[a];
            b[(2 * sh.agents + a) * s + i] = p.dir[a];
            b[(3 * sh.agents + a) * s + i] = p.carry[a];
            b[(4 * sh.agents + a) * s + i] = p.delivered[a];
        }
        let rec = &mut self.shelf_xy[i * sh.shelf_record()..(i + 1) * sh.shelf_record()];
        for (k, xy) in rec.chunks_exact_mut(2).enumerate() {
            (xy[0], xy[1]) = (p.sx[k], p.sy[k]);
        }
        let base = 5 * sh.agents;
        for k in 0..sh.queue {
            b[(base + k) * s + i] = p.queue[k];
        }
        for w in 0..sh.words {
            self.words[w * s + i] = p.standing[w];
            self.words[(sh.words + w) * s + i] = p.requested[w];
        }
        self.words[2 * sh.words * s + i] = p.rng;
    }

    /// `self[k] = src[indices[k]]`, column by column.
    pub fn gather_from(&mut self, src: &RwareColumns, indices: &[u32]) {
        let s = self.stride;
        let t = src.stride;
        for c in 0..self.shape.u8_columns() {
            let (dst, from) = (
                &mut self.bytes[c * s..(c + 1) * s],
                &src.bytes[c * t..(c + 1) * t],
            );
            for (d, &k) in dst.iter_mut().zip(indices) {
                *d = from[k as usize];
            }
        }
        let rec = self.shape.shelf_record();
        for (d, &k) in self.shelf_xy.chunks_exact_mut(rec).zip(indices) {
            let k = k as usize;
            d.copy_from_slice(&src.shelf_xy[k * rec..(k + 1) * rec]);
        }
        for c in 0..self.shape.u64_columns() {
            let (dst, from) = (
                &mut self.words[c * s..(c + 1) * s],
                &src.words[c * t..(c + 1) * t],
            );
            for (d, &k) in dst.iter_mut().zip(indices) {
                *d = from[k as usize];
            }
        }
        self.messages.copy_from_slice(&src.messages);
    }

    /// Bytes one particle occupies.
    pub fn bytes_per_particle(&self) -> usize {
        self.shape.u8_columns() + self.shape.shelf_record() + 8 * self.shape.u64_columns()
    }
}

/// Agent field columns, in [`RwareColumns::agent_col`] order.
pub(super) const X: usize = 0;
pub(super) const Y: usize = 1;
pub(super) const DIR: usize = 2;
pub(super) const CARRY: usize = 3;
pub(super) const DELIVERED: usize = 4;

/// Field access to one particle, held as a record or read straight from the
/// columns: the mutation and delivery code is written once against it, so a
/// refill mutates a copied lane in place instead of round-tripping a record.
pub(super) trait ParticleFields {
    fn agent(&self, field: usize, a: usize) -> u8;
    fn set_agent(&mut self, field: usize, a: usize, v: u8);
    fn shelf(&self, s: usize) -> (u8, u8);
    fn set_shelf(&mut self, s: usize, x: u8, y: u8);
    fn queue(&self, k: usize) -> u8;
    fn set_queue(&mut self, k: usize, v: u8);
    /// Bit `cell` of the standing grid (`requested == false`) or the requested one.
    fn grid(&self, requested: bool, cell: usize) -> bool;
    fn set_grid(&mut self, requested: bool, cell: usize, on: bool);
    /// Word `w` of the standing grid or the requested one (bit i: cell 64 w + i).
    fn grid_word(&self, requested: bool, w: usize) -> u64;
    fn stream(&mut self) -> &mut u64;
    /// The first shelf from `from` (of `shelves`) whose coordinates are `(x, y)`.
    fn first_shelf_at(&self, x: u8, y: u8, from: usize, shelves: usize) -> Option<usize> {
        (from..shelves).find(|&s| self.shelf(s) == (x, y))
    }
}

impl ParticleFields for RwareParticle {
    fn agent(&self, field: usize, a: usize) -> u8 {
        [&self.x, &self.y, &self.dir, &self.carry, &self.delivered][field][a]
    }
    fn set_agent(&mut self, field: usize, a: usize, v: u8) {
        [
            &mut self.x,
            &mut self.y,
            &mut self.dir,
            &mut self.carry,
            &mut self.delivered,
        ][field][a] = v;
    }
    fn shelf(&self, s: usize) -> (u8, u8) {
        (self.sx[s], self.sy[s])
    }
    fn set_shelf(&mut self, s: usize, x: u8, y: u8) {
        self.sx[s] = x;
        self.sy[s] = y;
    }
    fn queue(&self, k: usize) -> u8 {
        self.queue[k]
    }
    fn set_queue(&mut self, k: usize, v: u8) {
        self.queue[k] = v;
    }
    fn grid(&self, requested: bool, cell: usize) -> bool {
        bit(
            if requested {
                &self.requested
            } else {
                &self.standing
            },
            cell,
        )
    }
    fn set_grid(&mut self, requested: bool, cell: usize, on: bool) {
        set_bit(
            if requested {
                &mut self.requested
            } else {
                &mut self.standing
            },
            cell,
            on,
        )
    }
    fn grid_word(&self, requested: bool, w: usize) -> u64 {
        if requested {
            self.requested[w]
        } else {
            self.standing[w]
        }
    }
    fn stream(&mut self) -> &mut u64 {
        &mut self.rng
    }
}

/// Lane `i` of a batch, accessed in place.
pub(super) struct Lane<'a> {
    bytes: &'a mut [u8],
    shelf_xy: &'a mut [u8],
    words: &'a mut [u64],
    shape: RwareShape,
    stride: usize,
    i: usize,
}

/// Borrowed scratch for one exact particle step.
pub(super) struct Scratch<'a> {
    pub resolver: &'a mut super::collision::CollisionResolver,
    pub starts: &'a mut Vec<Cell>,
    pub targets: &'a mut Vec<Cell>,
}

impl Lane<'_> {
    /// Points the accessor at lane `i` of the same batch: a loop over lanes builds one
    /// accessor, not one per lane.
    pub(super) fn move_to(&mut self, i: usize) {
        self.i = i;
    }
}

impl RwareColumns {
    /// Lane `i`, for in-place access.
    pub(super) fn lane(&mut self, i: usize) -> Lane<'_> {
        self.lane_with_scratch(i).0
    }

    /// Lane `i` and the exact-step scratch, borrowed apart.
    pub(super) fn lane_with_scratch(&mut self, i: usize) -> (Lane<'_>, Scratch<'_>) {
        (
            Lane {
                bytes: &mut self.bytes,
                shelf_xy: &mut self.shelf_xy,
                words: &mut self.words,
                shape: self.shape,
                stride: self.stride,
                i,
            },
            Scratch {
                resolver: &mut self.scratch,
                starts: &mut self.starts,
                targets: &mut self.targets,
            },
        )
    }
}

impl ParticleFields for Lane<'_> {
    fn agent(&self, field: usize, a: usize) -> u8 {
        self.bytes[(field * self.shape.agents + a) * self.stride + self.i]
    }
    fn set_agent(&mut self, field: usize, a: usize, v: u8) {
        self.bytes[(field * self.shape.agents + a) * self.stride + self.i] = v;
    }
    fn shelf(&self, s: usize) -> (u8, u8) {
        let at = self.i * self.shape.shelf_record() + 2 * s;
        (self.shelf_xy[at], self.shelf_xy[at + 1])
    }
    /// 16 shelves per compare: the record's `(x, y)` byte pairs read as `u16` lanes.
    fn first_shelf_at(&self, x: u8, y: u8, from: usize, shelves: usize) -> Option<usize> {
        let shelves = shelves.min(self.shape.shelves);
        let rec = self.shape.shelf_record();
        let record = &self.shelf_xy[self.i * rec..(self.i + 1) * rec];
        first_pair_at(&record[..2 * shelves], [x, y], from)
    }
    fn set_shelf(&mut self, s: usize, x: u8, y: u8) {
        let at = self.i * self.shape.shelf_record() + 2 * s;
        (self.shelf_xy[at], self.shelf_xy[at + 1]) = (x, y);
    }
    fn queue(&self, k: usize) -> u8 {
        self.bytes[(5 * self.shape.agents + k) * self.stride + self.i]
    }
    fn set_queue(&mut self, k: usize, v: u8) {
        self.bytes[(5 * self.shape.agents + k) * self.stride + self.i] = v;
    }
    fn grid(&self, requested: bool, cell: usize) -> bool {
        let c = usize::from(requested) * self.shape.words + (cell >> 6);
        self.words[c * self.stride + self.i] >> (cell & 63) & 1 == 1
    }
    fn set_grid(&mut self, requested: bool, cell: usize, on: bool) {
        let c = usize::from(requested) * self.shape.words + (cell >> 6);
        let w = &mut self.words[c * self.stride + self.i];
        let mask = 1u64 << (cell & 63);
        *w = if on { *w | mask } else { *w & !mask };
    }
    fn grid_word(&self, requested: bool, w: usize) -> u64 {
        self.words[(usize::from(requested) * self.shape.words + w) * self.stride + self.i]
    }
    fn stream(&mut self) -> &mut u64 {
        &mut self.words[2 * self.shape.words * self.stride + self.i]
    }
}

impl RwareColumns {
    /// Lanes `from..from + m` copied onto lanes `at..at + m` (runs that do not
    /// overlap, as the paper refill's `0..K` onto `K..2K`), as one block per column
    /// and one of records, in 32-byte moves rather than `memcpy`, whose `rep movsb` on
    /// blocks this long is one instruction per byte to callgrind.
    ///
    /// # Panics
    /// If a run is not below the stride or the two overlap.
    pub fn copy_run(&mut self, from: usize, at: usize, m: usize) {
        let s = self.stride;
        let in_range = |start: usize| start.checked_add(m).is_some_and(|end| end <= s);
        assert!(
            in_range(from) && in_range(at),
            "particle index out of range"
        );
        assert!(from + m <= at || at + m <= from, "the runs overlap");
        let rec = self.shape.shelf_record();
        let words: &mut [u8] = bytemuck::cast_slice_mut(&mut self.words);
        let columns = self.bytes.chunks_exact_mut(s).map(|c| (c, 1));
        let word_columns = words.chunks_exact_mut(8 * s).map(|c| (c, 8));
        let records = std::iter::once((&mut self.shelf_xy[..], rec));
        for (column, size) in columns.chain(word_columns).chain(records) {
            assert!(size * (from.max(at) + m) <= column.len());
            let base = column.as_mut_ptr();
            // SAFETY: both runs of `m` lanes of `size` bytes lie in the column
            // (asserted above) and are disjoint (asserted above).
            unsafe {
                copy_blocks(
                    base.add(size * from).cast_const(),
                    base.add(size * at),
                    size * m,
                );
            }
        }
    }

    /// A refill's copies, lane `sources[t]` onto lane `at + t`: by [`Self::copy_run`]
    /// when the sources run on from one lane and do not overlap the targets (the paper
    /// refill's), else by [`Self::copy_within`].
    pub fn copy_copies(&mut self, sources: &[u32], at: usize) {
        let m = sources.len();
        if let Some(&from) = sources.first() {
            let from = from as usize;
            if (from + m <= at || at + m <= from) && crate::filter::is_run(sources, from) {
                return self.copy_run(from, at, m);
            }
        }
        self.copy_within(sources, at);
    }

    /// Keeps the particles of `kept` (its mask and its ascending list), moved to the
    /// front in index order: the byte columns by the mask, 32 lanes per byte shuffle
    /// ([`crate::columns::compact_byte_columns`]), the word columns and records by the
    /// list. Lanes past the kept count are left unspecified.
    ///
    /// # Panics
    /// If the mask and the list disagree on the count, or either runs past the batch.
    pub fn compact(&mut self, kept: &crate::filter::Kept<'_>) {
        let (s, j) = (self.stride, self.particles);
        let layout = (s, self.shape.u8_columns());
        let count = crate::columns::compact_byte_columns(&mut self.bytes, layout, j, kept.mask);
        assert_eq!(count, kept.indices.len(), "the mask and the list differ");
        crate::filter::copy_word_lanes(&mut self.words, s, kept.indices, 0);
        copy_records(
            &mut self.shelf_xy,
            self.shape.shelf_record(),
            kept.indices,
            0,
        );
    }

    /// Lane `sources[t]` copied onto lane `at + t` (pairs that do not chain, as in a
    /// refill or a compaction), column by column and record by record.
    pub fn copy_within(&mut self, sources: &[u32], at: usize) {
        let s = self.stride;
        let columns = self.shape.u8_columns() * s;
        crate::filter::copy_byte_lanes(&mut self.bytes[..columns], s, sources, at);
        crate::filter::copy_word_lanes(&mut self.words, s, sources, at);
        copy_records(&mut self.shelf_xy, self.shape.shelf_record(), sources, at);
    }
}

/// The first index from `from` of the byte pair `pair` in `pairs` (pairs back to back),
/// 16 pairs per vector compare.
fn first_pair_at(pairs: &[u8], pair: [u8; 2], from: usize) -> Option<usize> {
    let want = wide::u16x16::splat(u16::from_le_bytes(pair));
    let (blocks, tail) = pairs.as_chunks::<32>();
    for (k, block) in blocks.iter().enumerate().skip(from / 16) {
        let lanes =
            wide::u16x16::from(bytemuck::cast::<[u8; 32], [u16; 16]>(*block).map(u16::from_le));
        // Lanes below `from` (in its own block) do not count.
        let below = (1u32 << (from.saturating_sub(16 * k)).min(16)) - 1;
        let hits = lanes.simd_eq(want).to_bitmask() & !below;
        if hits != 0 {
            return Some(16 * k + hits.trailing_zeros() as usize);
        }
    }
    let start = 16 * blocks.len();
    tail.chunks_exact(2)
        .enumerate()
        .map(|(t, p)| (start + t, p))
        .find(|&(s, p)| s >= from && p == pair)
        .map(|(s, _)| s)
}

/// Record `sources[t]` copied onto record `at + t` of a buffer of `rec`-byte records
/// (the pairs of [`crate::filter::copy_lanes`]), 32 bytes per move: a shelf record is a
/// few dozen bytes, where a `memcpy` call's overhead would be most of its cost.
///
/// # Panics
/// If a record is not inside `buf`.
fn copy_records(buf: &mut [u8], rec: usize, sources: &[u32], at: usize) {
    let records = buf.len().checked_div(rec).unwrap_or(0);
    crate::filter::assert_lane_indices(sources, at, records);
    let base = buf.as_mut_ptr();
    /// The 32 bytes at `k` of a record moved.
    ///
    /// # Safety
    /// `src + k..src + k + 32` readable, `dst + k..dst + k + 32` writable, disjoint.
    #[inline(always)]
    unsafe fn move32(src: *const u8, dst: *mut u8, k: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            dst.add(k)
                .cast::<[u8; 32]>()
                .write_unaligned(src.add(k).cast::<[u8; 32]>().read_unaligned())
        }
    }
    // Records of 33 to 96 bytes (the common warehouses'), as two or three 32-byte
    // moves with the count fixed for the loop (the last move ends at the record's end);
    // others by `copy_blocks`.
    let moves = rec.div_ceil(32);
    for (to, &from) in (at..).zip(sources) {
        let from = from as usize;
        if from == to {
            continue;
        }
        // SAFETY: `from` and `to` are distinct records below `records` (checked above),
        // so both ranges of `rec` bytes lie in `buf` and do not overlap; every move lies
        // inside `0..rec` (32 <= rec - 32 when there are three).
        unsafe {
            let (src, dst) = (base.add(from * rec).cast_const(), base.add(to * rec));
            match moves {
                2 => {
                    move32(src, dst, 0);
                    move32(src, dst, rec - 32);
                }
                3 => {
                    move32(src, dst, 0);
                    move32(src, dst, 32);
                    move32(src, dst, rec - 32);
                }
                _ => copy_blocks(src, dst, rec),
            }
        }
    }
}

/// `len` bytes from `src` to `dst` in `B`-byte moves for `B` = 128 (four 32-byte
/// moves per loop step), 32 below 128 bytes or 8 below 32, the last move ending at
/// `len` (overlapping the one before it) instead of a byte loop for the rest.
///
/// # Safety
/// `src..src + len` must be readable, `dst..dst + len` writable, and the two disjoint.
#[inline(always)]
unsafe fn copy_blocks(src: *const u8, dst: *mut u8, len: usize) {
    /// Moves of `B` bytes at `0, B, 2B, ...` and at `len - B`; needs `len >= B`.
    ///
    /// # Safety
    /// As [`copy_blocks`].
    #[inline(always)]
    unsafe fn by<const B: usize>(src: *const u8, dst: *mut u8, len: usize) {
        let last = len - B;
        let mut k = 0;
        // SAFETY (both moves): k + B <= len, so each block lies inside both ranges.
        while k < last {
            unsafe {
                dst.add(k)
                    .cast::<[u8; B]>()
                    .write_unaligned(src.add(k).cast::<[u8; B]>().read_unaligned())
            };
            k += B;
        }
        unsafe {
            dst.add(last)
                .cast::<[u8; B]>()
                .write_unaligned(src.add(last).cast::<[u8; B]>().read_unaligned())
        };
    }
    // SAFETY: the caller's ranges; each branch meets `by`'s `len >= B`.
    unsafe {
        if len >= 128 {
            by::<128>(src, dst, len);
        } else if len >= 32 {
            by::<32>(src, dst, len);
        } else if len >= 8 {
            by::<8>(src, dst, len);
        } else {
            std::ptr::copy_nonoverlapping(src, dst, len);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{RwareColumns, RwareShape, copy_records, first_pair_at};

    /// A batch of `particles` lanes whose every byte, word and record byte differs.
    fn numbered_batch(particles: usize) -> RwareColumns {
        let shape = RwareShape {
            agents: 2,
            shelves: 5,
            queue: 2,
            words: 2,
        };
        let mut batch = RwareColumns::new(particles, shape, 0, 10, 11);
        for (k, b) in batch.bytes.iter_mut().enumerate() {
            *b = (k * 7 + 1) as u8;
        }
        for (k, w) in batch.words.iter_mut().enumerate() {
            *w = (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
        for (k, b) in batch.shelf_xy.iter_mut().enumerate() {
            *b = (k * 13 + 5) as u8;
        }
        batch
    }

    /// Lane `sources[t]` onto lane `at + t`, pair by pair in order, element by element.
    fn copied_pair_by_pair(batch: &RwareColumns, sources: &[u32], at: usize) -> RwareColumns {
        let mut out = batch.clone();
        let (s, rec) = (batch.stride, batch.shape.shelf_record());
        for (to, &from) in (at..).zip(sources) {
            let from = from as usize;
            for c in 0..out.bytes.len() / s {
                out.bytes[c * s + to] = out.bytes[c * s + from];
            }
            for c in 0..out.words.len() / s {
                out.words[c * s + to] = out.words[c * s + from];
            }
            for b in 0..rec {
                out.shelf_xy[to * rec + b] = out.shelf_xy[from * rec + b];
            }
        }
        out
    }

    #[test]
    fn lanes_copied_as_a_run_or_by_gathers_equal_the_pairs_copied_one_by_one() {
        let run = |a: u32, b: u32| (a..b).collect::<Vec<u32>>();
        let cases: Vec<(Vec<u32>, usize)> = vec![
            (run(0, 20), 20),                        // a paper refill: 0..K onto K..2K
            (run(0, 20), 0),                         // a compaction that keeps the first K
            (run(3, 23), 1),                         // a run moved down onto itself in part
            (run(5, 9), 30),                         // a short run
            (vec![0, 0, 3, 7, 7, 7, 9, 12, 12], 24), // resampled sources
            (vec![1, 2, 4, 5, 6, 8, 9, 11, 13], 0),  // a compaction's kept
            (Vec::new(), 7),
        ];
        for (sources, at) in cases {
            let batch = numbered_batch(40);
            let want = copied_pair_by_pair(&batch, &sources, at);
            let mut gathered = batch.clone();
            gathered.copy_within(&sources, at);
            let mut refilled = batch.clone();
            refilled.copy_copies(&sources, at);
            for (path, got) in [("copy_within", &gathered), ("copy_copies", &refilled)] {
                let case = format!("{path}: {sources:?} onto {at}");
                assert_eq!(got.bytes, want.bytes, "bytes, {case}");
                assert_eq!(got.words, want.words, "words, {case}");
                assert_eq!(got.shelf_xy, want.shelf_xy, "records, {case}");
            }
        }
        // The compaction by mask keeps the same lanes in front as the copy by list.
        let mut rng = crate::rng::stream(7, 7);
        for density in [0u64, 1, 2, 3] {
            let batch = numbered_batch(77);
            // density 0: none kept; 3: most kept (and the 13 lanes of the last word).
            let mut mask: Vec<u64> = (0..2)
                .map(|_| {
                    let mut word = || rand_xoshiro::rand_core::Rng::next_u64(&mut rng);
                    match density {
                        0 => 0,
                        1 => word() & word(),
                        2 => word(),
                        _ => word() | word(),
                    }
                })
                .collect();
            mask[1] &= (1u64 << (77 - 64)) - 1;
            let indices: Vec<u32> = (0..77u32)
                .filter(|&i| mask[i as usize / 64] >> (i % 64) & 1 == 1)
                .collect();
            let kept = crate::filter::Kept {
                mask: &mask,
                len: indices.len(),
                indices: &indices,
            };
            let mut want = batch.clone();
            want.copy_within(&indices, 0);
            let mut got = batch.clone();
            got.compact(&kept);
            for i in 0..indices.len() {
                assert_eq!(got.get(i), want.get(i), "density {density}, particle {i}");
            }
        }
        // A run past the stride is refused, not copied short, and so are runs that
        // overlap (a block move would not be the pairs' copy).
        let mut batch = numbered_batch(40);
        let stride = batch.stride as u32;
        let r =
            std::panic::catch_unwind(move || batch.copy_within(&run(stride - 4, stride + 2), 0));
        assert!(r.is_err());
        let mut batch = numbered_batch(40);
        let stride = batch.stride;
        assert!(std::panic::catch_unwind(move || batch.copy_run(stride - 4, 0, 6)).is_err());
        let mut batch = numbered_batch(40);
        assert!(std::panic::catch_unwind(move || batch.copy_run(3, 1, 20)).is_err());
    }

    #[test]
    fn block_copies_move_every_length_whole() {
        let src: Vec<u8> = (0..700u32).map(|v| (v * 7 + 3) as u8).collect();
        for len in 0..=640 {
            let mut dst = vec![0xEEu8; 700];
            // SAFETY: both buffers hold at least `len` bytes and are distinct.
            unsafe { super::copy_blocks(src.as_ptr(), dst.as_mut_ptr(), len) };
            assert_eq!(&dst[..len], &src[..len], "len {len}");
            assert!(
                dst[len..].iter().all(|&b| b == 0xEE),
                "len {len}: wrote past the end"
            );
        }
    }

    #[test]
    fn pairs_are_found_from_the_given_index_on_as_a_scan_finds_them() {
        // 40 pairs (two blocks of 16 and a tail of 8), with (3, 7) at 2, 17, 20 and 38.
        let mut pairs: Vec<[u8; 2]> = (0..40).map(|k| [k as u8, 100]).collect();
        for k in [2, 17, 20, 38] {
            pairs[k] = [3, 7];
        }
        let bytes: Vec<u8> = pairs.concat();
        for from in 0..42 {
            let scan = (from..40).find(|&s| pairs[s] == [3, 7]);
            assert_eq!(first_pair_at(&bytes, [3, 7], from), scan, "from {from}");
        }
        assert_eq!(first_pair_at(&bytes, [7, 3], 0), None);
    }

    #[test]
    fn records_are_copied_whole_either_way_and_in_place_is_nothing() {
        // Four records of 70 bytes (two 32-byte moves and a tail of 6): byte k holds k.
        let rec = 70;
        let fresh: Vec<u8> = (0..4 * rec).map(|k| k as u8).collect();
        let mut buf = fresh.clone();
        // A refill's pairs (record 0 onto 2, 1 onto 3) and a compaction's (3 onto 1,
        // 2 in place).
        copy_records(&mut buf, rec, &[0, 1], 2);
        let mut want = fresh.clone();
        want.copy_within(0..2 * rec, 2 * rec);
        assert_eq!(buf, want);
        let mut buf = fresh.clone();
        copy_records(&mut buf, rec, &[0, 3, 2], 0);
        let mut want = fresh.clone();
        want.copy_within(3 * rec..4 * rec, rec);
        assert_eq!(buf, want);
        let r = std::panic::catch_unwind(move || copy_records(&mut buf, rec, &[4], 0));
        assert!(r.is_err());
        // Every length: below one move, the two- and three-move records, and longer.
        for rec in 1..130usize {
            let fresh: Vec<u8> = (0..3 * rec).map(|k| (k * 7) as u8).collect();
            let mut buf = fresh.clone();
            copy_records(&mut buf, rec, &[2], 0);
            let mut want = fresh.clone();
            want.copy_within(2 * rec..3 * rec, 0);
            assert_eq!(buf, want, "records of {rec}");
        }
    }
}
