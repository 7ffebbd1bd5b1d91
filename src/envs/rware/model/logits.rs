//! The fused inverse observation + distance + logit over the batch, through the
//! per-update distance tables ([`RwareScratch`]; see the parent module's docs).

use super::*;
use crate::envs::rware::config::MAX_SENSOR_RANGE;
use crate::envs::rware::particles::LaneIndices;

/// The tables the logits rebuild every update from the observation: block distances
/// per (observer, window cell, cell code), and the parts of each observer's self-block
/// distance. Whoever runs the update owns it ([`Model::Scratch`]).
#[derive(Clone, Debug, Default)]
pub struct RwareScratch {
    pub(super) table: Vec<f32>,
    pub(super) self_table: Vec<f32>,
}

/// The particles one chunk of the logits kernel reads, up to 8.
pub(super) trait ChunkLanes: Copy {
    /// `u8` column `c` of the chunk's particles, widened.
    fn bytes(&self, batch: &RwareColumns, c: usize) -> i32x8;
    /// Word `w` of grid `grid` (0 standing, 1 requested) of the chunk's particles, as
    /// low and high 32-bit halves.
    fn grid_halves(&self, batch: &RwareColumns, grid: usize, w: usize) -> ([u32; 8], [u32; 8]);
    /// Writes the chunk's particles' logits from `v`.
    fn store(&self, out: &mut [f32], v: f32x8);
}

/// Slots `base..base + lanes` (`base` a multiple of 8), read by vector loads.
#[derive(Clone, Copy)]
pub(super) struct Run {
    base: usize,
    lanes: usize,
}

impl ChunkLanes for Run {
    #[inline(always)]
    fn bytes(&self, batch: &RwareColumns, c: usize) -> i32x8 {
        load(batch.col(c), self.base)
    }
    #[inline(always)]
    fn grid_halves(&self, batch: &RwareColumns, grid: usize, w: usize) -> ([u32; 8], [u32; 8]) {
        crate::simd::split_halves(if grid == 0 {
            batch.standing_lanes(w, self.base)
        } else {
            batch.requested_lanes(w, self.base)
        })
    }
    #[inline(always)]
    fn store(&self, out: &mut [f32], v: f32x8) {
        let to = &mut out[self.base..self.base + self.lanes];
        // A whole chunk as one vector store (a variable length is a call).
        match <&mut [f32; LANES]>::try_from(&mut *to) {
            Ok(whole) => *whole = v.to_array(),
            Err(_) => to.copy_from_slice(&v.to_array()[..self.lanes]),
        }
    }
}

/// Up to 8 listed slots, read by gathers.
#[derive(Clone, Copy)]
pub(super) struct Listed<'a> {
    list: &'a [u32],
    at: LaneIndices,
}

impl ChunkLanes for Listed<'_> {
    #[inline(always)]
    fn bytes(&self, batch: &RwareColumns, c: usize) -> i32x8 {
        batch.byte_lanes_at(c, self.at)
    }
    #[inline(always)]
    fn grid_halves(&self, batch: &RwareColumns, grid: usize, w: usize) -> ([u32; 8], [u32; 8]) {
        let (low, high) = batch.word_halves_at(grid, w, self.at);
        (low.to_array(), high.to_array())
    }
    #[inline(always)]
    fn store(&self, out: &mut [f32], v: f32x8) {
        for (&i, x) in self.list.iter().zip(v.to_array()) {
            out[i as usize] = x;
        }
    }
}

/// The chunks of one logits pass.
pub(super) trait Chunks {
    /// One chunk.
    type Chunk: ChunkLanes;
    /// Chunks in the pass.
    fn count(&self) -> usize;
    /// Chunk `k`.
    fn chunk(&self, k: usize) -> Self::Chunk;
}

/// Slots `first..len` by runs of 8, from the run that holds `first`.
pub(super) struct Runs {
    start: usize,
    len: usize,
}

impl Runs {
    pub(super) fn from(first: usize, len: usize) -> Self {
        Self {
            start: first - first % LANES,
            len,
        }
    }
}

impl Chunks for Runs {
    type Chunk = Run;
    fn count(&self) -> usize {
        (self.len.saturating_sub(self.start)).div_ceil(LANES)
    }
    #[inline(always)]
    fn chunk(&self, k: usize) -> Run {
        let base = self.start + k * LANES;
        Run {
            base,
            lanes: (self.len - base).min(LANES),
        }
    }
}

/// Listed slots (each below the batch's length), 8 per chunk.
pub(super) struct Lists<'a> {
    batch: &'a RwareColumns,
    list: &'a [u32],
}

impl<'a> Chunks for Lists<'a> {
    type Chunk = Listed<'a>;
    fn count(&self) -> usize {
        self.list.len().div_ceil(LANES)
    }
    #[inline(always)]
    fn chunk(&self, k: usize) -> Listed<'a> {
        let list = &self.list[k * LANES..((k + 1) * LANES).min(self.list.len())];
        Listed {
            list,
            at: self.batch.lane_indices(list),
        }
    }
}

impl RwareModel {
    /// The distance table for a joint observation: per observer j, window cell k and
    /// cell code, the squared distance of that block (entries summed in order).
    pub(super) fn fill_table(&self, joint_obs: &[f32], messages: &[u8], table: &mut Vec<f32>) {
        let n = self.shape.agents;
        let cells = self.side * self.side;
        let m = self.msg_bits;
        let block = 7 + m;
        table.clear();
        // Padded to a power of two, so that the kernel's gathers mask their index into it.
        table.resize((n * cells * self.codes).next_power_of_two(), 0.0);
        let mut h = [0.0f32; 5 + 64];
        let codes = self.codes;
        for j in 0..n {
            let obs = &joint_obs[j * self.obs_len..(j + 1) * self.obs_len];
            let rows = &mut table[j * cells * codes..(j + 1) * cells * codes];
            for (k, row) in rows.chunks_exact_mut(codes).enumerate() {
                let o = &obs[8 + k * block..8 + (k + 1) * block];
                // The block's entries summed in order: the agent part (entries
                // 0..5 + m) depends on the agent code alone, so it is summed once for
                // the three shelf codes (none, unrequested, requested) that follow it.
                let (shelf, requested) = (o[5 + m], o[6 + m]);
                let (no_shelf, a_shelf) = (sq(0.0 - shelf), sq(1.0 - shelf));
                let (unrequested, requested) = (sq(0.0 - requested), sq(1.0 - requested));
                for (agent_code, three) in row.chunks_exact_mut(3).enumerate() {
                    h[..5 + m].fill(0.0);
                    if agent_code == 0 {
                        h[1] = 1.0;
                    } else {
                        let (b, d) = ((agent_code - 1) / 4, (agent_code - 1) % 4);
                        h[0] = 1.0;
                        h[1 + d] = 1.0;
                        for bitk in 0..m {
                            h[5 + bitk] = f32::from(messages[b * m + bitk]);
                        }
                    }
                    let mut agent_part = 0.0f32;
                    for (&he, &oe) in h[..5 + m].iter().zip(o) {
                        agent_part += sq(he - oe);
                    }
                    three[0] = agent_part + no_shelf + unrequested;
                    three[1] = agent_part + a_shelf + unrequested;
                    three[2] = agent_part + a_shelf + requested;
                }
            }
        }
    }

    /// Parts of observer j's self-block distance, per value: x (W), y (H),
    /// carrying (2), direction (4, each `((d0 + d1) + d2) + d3`), highway (2).
    /// The kernel adds them as `(((x + y) + carrying) + dir) + highway`.
    pub(super) fn fill_self_table(&self, joint_obs: &[f32], out: &mut Vec<f32>) {
        let per = self.width + self.height + 8;
        out.clear();
        out.resize(self.shape.agents * per, 0.0);
        for j in 0..self.shape.agents {
            let o = &joint_obs[j * self.obs_len..(j + 1) * self.obs_len];
            let t = &mut out[j * per..(j + 1) * per];
            for x in 0..self.width {
                t[x] = sq(self.xs[x] - o[0]);
            }
            for y in 0..self.height {
                t[self.width + y] = sq(self.ys[y] - o[1]);
            }
            let rest = &mut t[self.width + self.height..];
            rest[0] = sq(0.0 - o[2]);
            rest[1] = sq(1.0 - o[2]);
            for d in 0..4 {
                let mut dirpart = 0.0f32;
                for k in 0..4 {
                    dirpart += sq(f32::from(u8::from(k == d)) - o[3 + k]);
                }
                rest[2 + d] = dirpart;
            }
            rest[6] = sq(0.0 - o[7]);
            rest[7] = sq(1.0 - o[7]);
        }
    }

    pub(super) fn logits_batched(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        from: usize,
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        let chunks = Runs::from(from, batch.len());
        self.logits_over(kernel, batch, chunks, joint_obs, out, scratch);
    }

    /// The logits of the particles of `list` (each below the batch's length).
    pub(super) fn logits_of_list(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        list: &[u32],
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        let chunks = Lists { batch, list };
        self.logits_over(kernel, batch, chunks, joint_obs, out, scratch);
    }

    fn logits_over<C: Chunks>(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        chunks: C,
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        // Common shapes get their own copy of the kernel, with the agent and window
        // loops unrolled; 0 means "read it at run time".
        let shaped = match (self.shape.agents, self.spec.config.sensor_range) {
            (1, 1) => Self::logits_shaped::<1, 1, C>,
            (2, 1) => Self::logits_shaped::<2, 1, C>,
            (3, 1) => Self::logits_shaped::<3, 1, C>,
            (4, 1) => Self::logits_shaped::<4, 1, C>,
            (6, 1) => Self::logits_shaped::<6, 1, C>,
            (8, 1) => Self::logits_shaped::<8, 1, C>,
            (2, 2) => Self::logits_shaped::<2, 2, C>,
            _ => Self::logits_shaped::<0, 0, C>,
        };
        shaped(self, kernel, batch, chunks, joint_obs, out, scratch);
    }

    /// The logits kernel for `N` agents and sensor range `R` (0: the model's own), for
    /// the particles of `chunks`.
    pub(super) fn logits_shaped<const N: usize, const R: usize, C: Chunks>(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        chunks: C,
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        {
            let RwareScratch {
                table, self_table, ..
            } = scratch;
            self.fill_table(joint_obs, &batch.messages, table);
            self.fill_self_table(joint_obs, self_table);
            let per_self = self.width + self.height + 8;
            let sh = self.shape;
            assert!(
                N == 0 || N == sh.agents,
                "kernel shape must match the model"
            );
            let n = if N > 0 { N } else { sh.agents };
            let r = if R > 0 {
                R as i32
            } else {
                self.spec.config.sensor_range as i32
            };
            let cells = ((2 * r + 1) * (2 * r + 1)) as usize;
            let codes = self.codes;
            let (w, h) = (self.width as i32, self.height as i32);
            let words32 = 2 * sh.words;
            let zero = i32x8::splat(0);
            let one = i32x8::splat(1);
            let ones_u = u32x8::splat(1);
            let (wv, hv) = (i32x8::splat(w), i32x8::splat(h));
            // Bit grids as 32-bit words, lane-major (`[word * 8 + lane]`), so one gather
            // reads every lane's word of a cell: the static highway grid (the same in
            // every lane) and, per chunk, the standing and requested grids.
            let mut hw32 = [0u32; GRID_WORDS];
            for m in 0..words32 {
                hw32[m * LANES..(m + 1) * LANES]
                    .fill((self.highway[m / 2] >> (32 * (m % 2))) as u32);
            }
            let (mut ax, mut ay, mut ad, mut carried) = (
                [zero; MAX_AGENTS],
                [zero; MAX_AGENTS],
                [zero; MAX_AGENTS],
                [zero; MAX_AGENTS],
            );
            // The standing and requested grids, after one padding word per lane.
            let mut sw = [0u32; ROW_GRID_WORDS];
            let mut rw = [0u32; ROW_GRID_WORDS];
            let gather = gather_lanes;
            let lane_ids = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
            // Bit `cell` (lanes) of a lane-major grid of `words32` words (the whole
            // array, a power of two long, for the masked gather).
            let bit_of = |grid: &[u32; GRID_WORDS], cell: i32x8| {
                let index = (cell >> 5_u32 << 3_u32) + lane_ids;
                debug_assert!(
                    index
                        .to_array()
                        .iter()
                        .all(|&k| (k as usize) < words32 * LANES)
                );
                let word = gather_words_pow2(grid, index);
                let shift = bytemuck::cast::<i32x8, u32x8>(cell & i32x8::splat(31));
                bytemuck::cast::<u32x8, i32x8>((word >> shift) & ones_u)
            };
            for k in 0..chunks.count() {
                let chunk = chunks.chunk(k);
                for a in 0..n {
                    ax[a] = chunk.bytes(batch, batch.agent_col(X, a));
                    ay[a] = chunk.bytes(batch, batch.agent_col(Y, a));
                    ad[a] = chunk.bytes(batch, batch.agent_col(DIR, a));
                    let carry = chunk.bytes(batch, batch.agent_col(CARRY, a));
                    let mut queued = zero;
                    for k in 0..sh.queue {
                        queued |= chunk.bytes(batch, batch.queue_col(k)).simd_eq(carry);
                    }
                    // Shelf part of the carrier's cell: 0 none, 1 unrequested, 2 requested.
                    carried[a] = carry.simd_gt(zero).select(one + (queued & one), zero);
                }
                for word in 0..sh.words {
                    let (lo, hi, end) = (
                        (2 * word + 1) * LANES,
                        (2 * word + 2) * LANES,
                        (2 * word + 3) * LANES,
                    );
                    for (g, grid) in [&mut sw, &mut rw].into_iter().enumerate() {
                        let (low, high) = chunk.grid_halves(batch, g, word);
                        grid[lo..hi].copy_from_slice(&low);
                        grid[hi..end].copy_from_slice(&high);
                    }
                }
                // Per agent: its cell, and that cell's code, read once here rather than
                // at every window cell: the agent part, and the shelf part that of the
                // carried shelf or, for an unloaded agent, of the cell it stands on.
                let (mut pos, mut cell_code) = ([zero; MAX_AGENTS], [zero; MAX_AGENTS]);
                for b in 0..n {
                    pos[b] = ay[b] * wv + ax[b];
                    let unloaded = carried[b].simd_eq(zero);
                    let agent_code =
                        (i32x8::splat(1 + 4 * b as i32) + ad[b]) * i32x8::splat(3) + carried[b];
                    // The padded grids' bit of the agent's cell (one padding word first).
                    let at = pos[b] + i32x8::splat(32);
                    let word = (at >> 5_u32 << 3_u32) + lane_ids;
                    let shift = bytemuck::cast::<i32x8, u32x8>(at & i32x8::splat(31));
                    let bit = |grid: &[u32; ROW_GRID_WORDS]| {
                        bytemuck::cast::<u32x8, i32x8>(
                            (gather_words_pow2(grid, word) >> shift) & ones_u,
                        )
                    };
                    let standing = bit(&sw);
                    let shelf = standing + (standing & bit(&rw));
                    cell_code[b] = agent_code + (shelf & unloaded);
                }
                let mut acc = f32x8::splat(0.0);
                for j in 0..n {
                    let st = &self_table[j * per_self..(j + 1) * per_self];
                    let rest = &st[self.width + self.height..];
                    let (x, y) = (ax[j], ay[j]);
                    // Self block: (((x + y) + carrying) + dir) + highway, as the scalar path.
                    let mut dist = gather(st, x) + gather(&st[self.width..], y);
                    dist += carried[j].simd_gt(zero).select_f32(rest[1], rest[0]);
                    let mut dirpart = f32x8::splat(rest[2]);
                    for d in 1..4 {
                        let m = bytemuck::cast::<i32x8, f32x8>(ad[j].simd_eq(i32x8::splat(d)));
                        dirpart = m.select(f32x8::splat(rest[2 + d as usize]), dirpart);
                    }
                    dist += dirpart;
                    let hw = bit_of(&hw32, y * wv + x);
                    dist += hw.simd_eq(one).select_f32(rest[7], rest[6]);
                    // Observer j's part of the whole table (masked gathers need its
                    // power-of-two length), cell k's codes from `(j cells + k) codes`.
                    let tab_base = j * cells * codes;
                    let mut k = 0usize;
                    let side = 2 * r + 1;
                    for dy in 0..side {
                        let cy = y + i32x8::splat(dy - r);
                        let row_in = cy.simd_ge(zero) & cy.simd_lt(hv);
                        let row_start = cy * wv;
                        // The row's window cells, 32 at a time, as the bits of one word
                        // per grid (bit dx % 32: cell x + dx - r), read from the padded
                        // grids; a row off the map reads the padding, and is masked below.
                        let first = (row_start + x + i32x8::splat(32 - r)) & row_in;
                        let row_bits_from = |start: i32x8| {
                            let word = (start >> 5_u32 << 3_u32) + lane_ids;
                            let shift = bytemuck::cast::<i32x8, u32x8>(start & i32x8::splat(31));
                            let back = u32x8::splat(31) - shift;
                            let bits = |grid: &[u32; ROW_GRID_WORDS]| {
                                let low = gather_words_pow2(grid, word);
                                let high =
                                    gather_words_pow2(grid, word + i32x8::splat(LANES as i32));
                                // `high << (32 - shift)` in two shifts, each below 32.
                                (low >> shift) | ((high << 1) << back)
                            };
                            let standing = bits(&sw);
                            (standing, standing & bits(&rw))
                        };
                        let (mut standing_row, mut queued_row) = row_bits_from(first);
                        for dx in 0..side {
                            // The next segment (windows wider than 32 cells only).
                            if dx > 0 && dx % 32 == 0 {
                                (standing_row, queued_row) =
                                    row_bits_from(first + i32x8::splat(dx));
                            }
                            let cx = x + i32x8::splat(dx - r);
                            let inmap = row_in & cx.simd_ge(zero) & cx.simd_lt(wv);
                            let unclipped = row_start + cx;
                            let bit = |row: u32x8| {
                                bytemuck::cast::<u32x8, i32x8>((row >> (dx % 32) as u32) & ones_u)
                            };
                            let shelf = bit(standing_row) + bit(queued_row);
                            let mut code = shelf;
                            for b in 0..n {
                                // Agents stand in the map, so on a cell in the map the
                                // cell index says it; off the map the code is masked.
                                let here = pos[b].simd_eq(unclipped);
                                code = here.select(cell_code[b], code);
                            }
                            code &= inmap;
                            // Cell k's codes in the whole table: one masked gather
                            // instead of a slice per cell.
                            let at = i32x8::splat((tab_base + k * codes) as i32);
                            dist += bytemuck::cast::<u32x8, f32x8>(gather_words_pow2(
                                bytemuck::cast_slice(table),
                                code + at,
                            ));
                            k += 1;
                        }
                    }
                    acc = match kernel {
                        LogitKernel::Paper => {
                            acc + f32x8::splat(1.0) / (f32x8::splat(1.0) + dist).sqrt()
                        }
                        LogitKernel::NegSquaredDistance => acc - dist,
                    };
                }
                chunk.store(out, acc);
            }
        }
    }
}

/// 32-bit words in a lane-major bit grid of up to `MAX_WORDS` 64-bit words per lane: a
/// power of two, for [`gather_words_pow2`].
const GRID_WORDS: usize = 2 * MAX_WORDS * LANES;
const _: () = assert!(GRID_WORDS.is_power_of_two());

/// [`GRID_WORDS`] with room for one padding word before each lane's grid and the reads
/// past its last word (a window row's 32-cell segments, each two words, up to the widest
/// window), rounded up to a power of two.
const ROW_GRID_WORDS: usize =
    (2 * MAX_WORDS + 2 + (2 * MAX_SENSOR_RANGE + 1) / 32).next_power_of_two() * LANES;

/// `tab[idx[l]]` for the 8 lanes. Indices are clamped into `tab` (two vector ops), so
/// a bad index can never read out of bounds; debug builds panic on one. The kernels'
/// indices are in range by construction, and the lane-by-lane tests against the
/// scalar path would see a clamped read as a wrong logit.
#[inline]
pub(super) fn gather_lanes(tab: &[f32], idx: i32x8) -> f32x8 {
    // The same 32-bit gather: an f32 is read as its bits.
    bytemuck::cast::<u32x8, f32x8>(gather_words(bytemuck::cast_slice(tab), idx))
}

/// `select` between two splatted floats on an `i32x8` mask.
pub(super) trait SelectF32 {
    fn select_f32(self, if_true: f32, if_false: f32) -> f32x8;
}

impl SelectF32 for i32x8 {
    #[inline]
    fn select_f32(self, if_true: f32, if_false: f32) -> f32x8 {
        bytemuck::cast::<i32x8, f32x8>(self).select(f32x8::splat(if_true), f32x8::splat(if_false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether debug assertions are on (a bad index panics then).
    const DEBUG: bool = cfg!(debug_assertions);

    #[test]
    fn gathers_read_the_indexed_entries_and_never_outside_the_table() {
        let tab: Vec<f32> = (0..20).map(|v| v as f32 * 1.5).collect();
        let got = gather_lanes(&tab, i32x8::from([0, 19, 3, 3, 7, 11, 2, 18])).to_array();
        assert_eq!(got, [0.0, 28.5, 4.5, 4.5, 10.5, 16.5, 3.0, 27.0]);
        // Out-of-range indices panic in debug builds and read the nearest entry otherwise.
        for (bad, last) in [
            ([0, 1, 2, 3, 4, 5, 6, 20], 27.0 + 1.5),
            ([0, 0, 0, 0, 0, 0, 0, -1], 0.0),
        ] {
            let r = std::panic::catch_unwind(|| gather_lanes(&tab, i32x8::from(bad)));
            match (r, DEBUG) {
                (Err(_), true) => {}
                (Ok(v), false) => assert_eq!(v.to_array()[7], last, "{bad:?}"),
                (r, _) => panic!("{bad:?}: {:?} with debug assertions {DEBUG}", r.is_ok()),
            }
        }
    }
}
