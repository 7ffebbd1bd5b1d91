//! The refill's mutation (DESIGN.md §2.5) as a pure function of a particle and eight
//! random 32-bit words, written twice: per particle ([`mutate`]), the definition and
//! the scalar reference path's; and over 8 copies in SIMD lanes ([`mutate_lanes`]),
//! with lane masks instead of branches, so that the refill's random choices cost no
//! mispredicted branches. `tests/lbf_kernels.rs` checks the two equal lane by lane.
//!
//! The words, as 16-bit halves (lo, hi):
//! - w0: does the step fire (lo < threshold), does the attribute fire (hi);
//! - w1: does the redraw fire (lo); hi bits 0-1 the step's direction, bit 2 up or down;
//! - w2: the step's entity (lo), the attribute's entity (hi), each uniform over the
//!   n agents and the live foods as `(u16 * count) >> 16`;
//! - w3: the food to redraw (lo), then four tries of an unseen cell, one (row, col) pair
//!   of 16-bit draws each: w3 hi, w4 lo; w4 hi, w5 lo; w5 hi, w6 lo; w6 hi, w7 lo.
//!
//! Every change keeps the particle inside the reachable states: an agent steps onto
//! a free cell of the grid, a food onto a cell the spawn rule allows (inside the
//! border, off the agents, spaced from the other live foods), a level stays in its
//! range, and a food no agent sees moves to another cell no agent sees.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::particles::{LbfParticle, MAX_ENTITIES};
use wide::{i32x8, u32x8};

/// Random 32-bit words one copy's mutation consumes.
pub const WORDS: usize = 8;

/// Tries of an unseen cell for a redraw.
const TRIES: usize = 4;

/// The step directions: north, south, west, east (row, col deltas).
const DIRS: [(i32, i32); 4] = [(-1, 0), (1, 0), (0, -1), (0, 1)];

/// What a mutation needs of the env and the filter's rates.
#[derive(Clone, Copy, Debug)]
pub struct MutationParams {
    /// Grid rows and columns.
    pub rows: i32,
    /// Grid columns.
    pub cols: i32,
    /// View radius.
    pub sight: i32,
    /// Agent level range (lowest, highest).
    pub agent_levels: (i32, i32),
    /// Food level range (lowest, highest; a level never goes below 1).
    pub food_levels: (i32, i32),
    /// Fire thresholds of the step, attribute and redraw kinds: a kind fires when its
    /// 16-bit draw is below `rate * 65536` (so rate 1 always fires, 0 never).
    pub thresholds: [i32; 3],
}

impl MutationParams {
    /// The 16-bit threshold of a rate in [0, 1].
    pub fn threshold(rate: f32) -> i32 {
        (f64::from(rate.clamp(0.0, 1.0)) * 65536.0) as i32
    }
}

/// `(draw * count) >> 16`: a uniform index below `count` from a 16-bit draw.
#[inline(always)]
fn pick(draw: u32, count: i32) -> i32 {
    ((draw as i64 * i64::from(count)) >> 16) as i32
}

/// Mutates one particle (`n` agents, `nf` food slots) with its eight words.
pub fn mutate(
    params: &MutationParams,
    p: &mut LbfParticle,
    w: &[u32; WORDS],
    (n, nf): (usize, usize),
) {
    let lo = |k: usize| w[k] & 0xFFFF;
    let hi = |k: usize| w[k] >> 16;
    let [t_step, t_attr, t_redraw] = params.thresholds;
    let live = (0..nf).filter(|&f| p.fl[f] > 0).count() as i32;
    let total = n as i32 + live;
    let entity = |p: &LbfParticle, k: i32| -> (bool, usize) {
        if k < n as i32 {
            (true, k as usize)
        } else {
            (false, nth_live(p, nf, (k - n as i32) as usize))
        }
    };
    if (lo(0) as i32) < t_step {
        let (is_agent, e) = entity(p, pick(lo(2), total));
        let (dr, dc) = DIRS[(hi(1) & 3) as usize];
        if is_agent {
            let (r, c) = (i32::from(p.ar[e]) + dr, i32::from(p.ac[e]) + dc);
            if agent_cell_ok(params, p, e, r, c, (n, nf)) {
                (p.ar[e], p.ac[e]) = (r as u8, c as u8);
            }
        } else {
            let (r, c) = (i32::from(p.fr[e]) + dr, i32::from(p.fc[e]) + dc);
            if food_cell_ok(params, p, r, c, e, (n, nf)) {
                (p.fr[e], p.fc[e]) = (r as u8, c as u8);
            }
        }
    }
    if (hi(0) as i32) < t_attr {
        let (is_agent, e) = entity(p, pick(hi(2), total));
        let up = hi(1) & 4 != 0;
        let ((low, high), level) = if is_agent {
            (params.agent_levels, &mut p.al[e])
        } else {
            (params.food_levels, &mut p.fl[e])
        };
        let l = i32::from(*level);
        if up && l < high {
            *level += 1;
        } else if !up && l > low.max(1) {
            *level -= 1;
        }
    }
    if (lo(1) as i32) < t_redraw && live > 0 {
        let f = nth_live(p, nf, pick(lo(3), live) as usize);
        if !seen_by_any(params, p, i32::from(p.fr[f]), i32::from(p.fc[f]), n) {
            for t in 0..TRIES {
                let r = 1 + pick(hi(try_row_word(t)), params.rows - 2);
                let c = 1 + pick(lo(4 + t), params.cols - 2);
                if !seen_by_any(params, p, r, c, n) && food_cell_ok(params, p, r, c, f, (n, nf)) {
                    (p.fr[f], p.fc[f]) = (r as u8, c as u8);
                    break;
                }
            }
        }
    }
}

/// The row draw of redraw try `t`: w3 hi, w4 hi, w5 hi, w6 hi (the col draws are the
/// lo halves of w4..w7).
#[inline(always)]
fn try_row_word(t: usize) -> usize {
    3 + t
}

/// The k-th live food slot (k below the live count).
fn nth_live(p: &LbfParticle, foods: usize, k: usize) -> usize {
    (0..foods).filter(|&f| p.fl[f] > 0).nth(k).unwrap_or(0)
}

/// Whether one of the `n` agents sees cell `(r, c)`.
pub(super) fn seen_by_any(
    params: &MutationParams,
    p: &LbfParticle,
    r: i32,
    c: i32,
    n: usize,
) -> bool {
    (0..n).any(|a| {
        (i32::from(p.ar[a]) - r).abs() <= params.sight
            && (i32::from(p.ac[a]) - c).abs() <= params.sight
    })
}

/// An agent `a` may stand on `(r, c)`: on the grid, off the live foods and the other agents.
pub(super) fn agent_cell_ok(
    params: &MutationParams,
    p: &LbfParticle,
    a: usize,
    r: i32,
    c: i32,
    (n, nf): (usize, usize),
) -> bool {
    (0..params.rows).contains(&r)
        && (0..params.cols).contains(&c)
        && (0..nf).all(|f| p.fl[f] == 0 || (i32::from(p.fr[f]), i32::from(p.fc[f])) != (r, c))
        && (0..n).all(|b| b == a || (i32::from(p.ar[b]), i32::from(p.ac[b])) != (r, c))
}

/// The spawn rule for a food on `(r, c)`: inside the border, off the agents, and not
/// next to (nor two cells in line from) another live food than slot `skip`.
pub(super) fn food_cell_ok(
    params: &MutationParams,
    p: &LbfParticle,
    r: i32,
    c: i32,
    skip: usize,
    (n, nf): (usize, usize),
) -> bool {
    if r < 1 || c < 1 || r + 1 >= params.rows || c + 1 >= params.cols {
        return false;
    }
    if (0..n).any(|a| (i32::from(p.ar[a]), i32::from(p.ac[a])) == (r, c)) {
        return false;
    }
    (0..nf).filter(|&g| g != skip && p.fl[g] > 0).all(|g| {
        let (dr, dc) = (
            (i32::from(p.fr[g]) - r).abs(),
            (i32::from(p.fc[g]) - c).abs(),
        );
        !((dr <= 1 && dc <= 1) || (dr == 0 && dc <= 2) || (dc == 0 && dr <= 2))
    })
}

/// Eight copies' fields as `i32` lanes (what byte gathers give), `A` agent and `G`
/// food slots of capacity.
pub struct IntLanes<const A: usize, const G: usize> {
    /// Agent rows.
    pub ar: [i32x8; A],
    /// Agent columns.
    pub ac: [i32x8; A],
    /// Agent levels.
    pub al: [i32x8; A],
    /// Food rows.
    pub fr: [i32x8; G],
    /// Food columns.
    pub fc: [i32x8; G],
    /// Food levels (0: no food).
    pub fl: [i32x8; G],
}

/// [`mutate`] on 8 copies at once: lane l takes words `w[k]` lane l. `n` and `nf` are
/// the entity counts (constants in the specialised refill, so the loops unroll).
#[inline(always)]
pub fn mutate_lanes<const A: usize, const G: usize>(
    params: &MutationParams,
    p: &mut IntLanes<A, G>,
    w: &[u32x8; WORDS],
    (n, nf): (usize, usize),
) {
    let splat = i32x8::splat;
    let zero = splat(0);
    let one = splat(1);
    let lo = |k: usize| bytemuck::cast::<u32x8, i32x8>(w[k] & u32x8::splat(0xFFFF));
    let hi = |k: usize| bytemuck::cast::<u32x8, i32x8>(w[k] >> 16);
    // (draw * count) >> 16, exact in i32: draw < 2^16 and count <= 2 * MAX_ENTITIES.
    let pick = |draw: i32x8, count: i32x8| (draw * count) >> 16;
    let [t_step, t_attr, t_redraw] = params.thresholds;

    let alive: [i32x8; G] =
        std::array::from_fn(|f| if f < nf { p.fl[f].simd_gt(zero) } else { zero });
    // rank[f]: the live foods before slot f.
    let mut rank = [zero; G];
    let mut live = zero;
    for f in 0..nf {
        rank[f] = live;
        live += alive[f] & one;
    }
    let total = splat(n as i32) + live;
    let n_v = splat(n as i32);
    // The agent and food slots an entity draw k selects (exactly one of them).
    let select = |k: i32x8| -> ([i32x8; A], [i32x8; G]) {
        let agents = std::array::from_fn(|a| {
            if a < n {
                k.simd_eq(splat(a as i32))
            } else {
                zero
            }
        });
        let foods = std::array::from_fn(|f| {
            if f < nf {
                alive[f] & rank[f].simd_eq(k - n_v)
            } else {
                zero
            }
        });
        (agents, foods)
    };

    // Step.
    let fire = lo(0).simd_lt(splat(t_step));
    let (sa, sf) = select(pick(lo(2), total));
    let dir = hi(1) & splat(3);
    let dr = dir.simd_eq(zero).select(splat(-1), dir.simd_eq(one) & one);
    let dc = dir
        .simd_eq(splat(2))
        .select(splat(-1), dir.simd_eq(splat(3)) & one);
    let (mut r0, mut c0) = (zero, zero);
    for a in 0..n {
        r0 |= sa[a] & p.ar[a];
        c0 |= sa[a] & p.ac[a];
    }
    for f in 0..nf {
        r0 |= sf[f] & p.fr[f];
        c0 |= sf[f] & p.fc[f];
    }
    let (r, c) = (r0 + dr, c0 + dc);
    let is_agent = pick(lo(2), total).simd_lt(n_v);
    let agent_ok = {
        let mut ok = r.simd_gt(splat(-1))
            & r.simd_lt(splat(params.rows))
            & c.simd_gt(splat(-1))
            & c.simd_lt(splat(params.cols));
        for f in 0..nf {
            ok &= !(alive[f] & p.fr[f].simd_eq(r) & p.fc[f].simd_eq(c));
        }
        for b in 0..n {
            ok &= !(!sa[b] & p.ar[b].simd_eq(r) & p.ac[b].simd_eq(c));
        }
        ok
    };
    let food_ok = food_cell_ok_lanes(params, p, r, c, &sf, &alive, (n, nf));
    let apply = fire & is_agent.select(agent_ok, food_ok);
    for a in 0..n {
        let m = apply & sa[a];
        p.ar[a] = m.select(r, p.ar[a]);
        p.ac[a] = m.select(c, p.ac[a]);
    }
    for f in 0..nf {
        let m = apply & sf[f];
        p.fr[f] = m.select(r, p.fr[f]);
        p.fc[f] = m.select(c, p.fc[f]);
    }

    // Attribute.
    let fire = hi(0).simd_lt(splat(t_attr));
    let k = pick(hi(2), total);
    let (sa, sf) = select(k);
    let mut level = zero;
    for a in 0..n {
        level |= sa[a] & p.al[a];
    }
    for f in 0..nf {
        level |= sf[f] & p.fl[f];
    }
    let is_agent = k.simd_lt(n_v);
    let high = is_agent.select(splat(params.agent_levels.1), splat(params.food_levels.1));
    let low = is_agent.select(splat(params.agent_levels.0), splat(params.food_levels.0));
    let low = low.max(one);
    let up = (hi(1) & splat(4)).simd_eq(splat(4));
    let inc = up & level.simd_lt(high);
    let dec = !up & level.simd_gt(low);
    let new = level + (inc & one) - (dec & one);
    for a in 0..n {
        p.al[a] = (fire & sa[a]).select(new, p.al[a]);
    }
    for f in 0..nf {
        p.fl[f] = (fire & sf[f]).select(new, p.fl[f]);
    }

    // Redraw of a food no agent sees.
    if nf == 0 {
        return;
    }
    let fire = lo(1).simd_lt(splat(t_redraw)) & live.simd_gt(zero);
    let k = pick(lo(3), live);
    let sf: [i32x8; G] = std::array::from_fn(|f| {
        if f < nf {
            alive[f] & rank[f].simd_eq(k)
        } else {
            zero
        }
    });
    let (mut rf, mut cf) = (zero, zero);
    for f in 0..nf {
        rf |= sf[f] & p.fr[f];
        cf |= sf[f] & p.fc[f];
    }
    let go = fire & !seen_by_any_lanes(params, p, rf, cf, n);
    let mut done = zero;
    let (rows_m2, cols_m2) = (splat(params.rows - 2), splat(params.cols - 2));
    for t in 0..TRIES {
        let rt = one + pick(hi(try_row_word(t)), rows_m2);
        let ct = one + pick(lo(4 + t), cols_m2);
        let ok = !seen_by_any_lanes(params, p, rt, ct, n)
            & food_cell_ok_lanes(params, p, rt, ct, &sf, &alive, (n, nf));
        let take = go & !done & ok;
        rf = take.select(rt, rf);
        cf = take.select(ct, cf);
        done |= ok;
    }
    for f in 0..nf {
        let m = go & sf[f];
        p.fr[f] = m.select(rf, p.fr[f]);
        p.fc[f] = m.select(cf, p.fc[f]);
    }
}

/// The lanes where one of the `n` agents sees `(r, c)`.
#[inline(always)]
fn seen_by_any_lanes<const A: usize, const G: usize>(
    params: &MutationParams,
    p: &IntLanes<A, G>,
    r: i32x8,
    c: i32x8,
    n: usize,
) -> i32x8 {
    let s1 = i32x8::splat(params.sight + 1);
    let mut seen = i32x8::splat(0);
    for a in 0..n {
        seen |= (p.ar[a] - r).abs().simd_lt(s1) & (p.ac[a] - c).abs().simd_lt(s1);
    }
    seen
}

/// [`food_cell_ok`] on the lanes, `skip` the food slot mask that moves.
#[inline(always)]
fn food_cell_ok_lanes<const A: usize, const G: usize>(
    params: &MutationParams,
    p: &IntLanes<A, G>,
    r: i32x8,
    c: i32x8,
    skip: &[i32x8; G],
    alive: &[i32x8; G],
    (n, nf): (usize, usize),
) -> i32x8 {
    let splat = i32x8::splat;
    let (zero, one, two) = (splat(0), splat(1), splat(2));
    let mut ok = r.simd_gt(zero)
        & c.simd_gt(zero)
        & r.simd_lt(splat(params.rows - 1))
        & c.simd_lt(splat(params.cols - 1));
    for a in 0..n {
        ok &= !(p.ar[a].simd_eq(r) & p.ac[a].simd_eq(c));
    }
    for g in 0..nf {
        let (dr, dc) = ((p.fr[g] - r).abs(), (p.fc[g] - c).abs());
        let near = (!dr.simd_gt(one) & !dc.simd_gt(one))
            | (dr.simd_eq(zero) & !dc.simd_gt(two))
            | (dc.simd_eq(zero) & !dr.simd_gt(two));
        ok &= !(near & alive[g] & !skip[g]);
    }
    ok
}

/// Eight independent xoshiro128++ streams in the lanes of a `u32x8`: eight random
/// words per step, one per copy of a group of 8, seeded from the filter's stream
/// at each refill (so the filter's own stream stays the one source of randomness).
#[derive(Clone, Debug)]
pub struct LaneRng {
    s: [u32x8; 4],
}

impl LaneRng {
    /// Streams seeded from 16 draws of `rng` (a lane whose state came out all zero,
    /// the one state xoshiro cannot leave, is set to 1).
    pub fn seeded(rng: &mut impl rand_xoshiro::rand_core::Rng) -> Self {
        let mut words = [0u32; 32];
        for pair in words.chunks_exact_mut(2) {
            let v = rng.next_u64();
            pair[0] = v as u32;
            pair[1] = (v >> 32) as u32;
        }
        let mut s: [u32x8; 4] = std::array::from_fn(|k| {
            u32x8::from(<[u32; 8]>::try_from(&words[8 * k..8 * k + 8]).unwrap_or([1; 8]))
        });
        let zero = (s[0] | s[1] | s[2] | s[3]).simd_eq(u32x8::splat(0));
        s[0] |= zero & u32x8::splat(1);
        Self { s }
    }

    /// The next word of every lane.
    #[inline(always)]
    pub fn next_words(&mut self) -> u32x8 {
        let [s0, s1, s2, s3] = self.s;
        let sum = s0 + s3;
        let out = ((sum << 7) | (sum >> 25)) + s0;
        let t = s1 << 9;
        let s2 = s2 ^ s0;
        let s3 = s3 ^ s1;
        let s1 = s1 ^ s2;
        let s0 = s0 ^ s3;
        let s2 = s2 ^ t;
        let s3 = (s3 << 11) | (s3 >> 21);
        self.s = [s0, s1, s2, s3];
        out
    }

    /// The words of the next group of 8 copies: `w[k]` lane l is copy l's word k.
    #[inline(always)]
    pub fn words(&mut self) -> [u32x8; WORDS] {
        std::array::from_fn(|_| self.next_words())
    }
}

/// Copy l's words out of a group's lanes.
pub fn lane_words(w: &[u32x8; WORDS], l: usize) -> [u32; WORDS] {
    std::array::from_fn(|k| w[k].to_array()[l])
}

/// Entity capacities must fit the lanes' fixed arrays.
const _: () = assert!(MAX_ENTITIES <= 16);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_rng_matches_scalar_xoshiro128plusplus() {
        // The reference algorithm (Blackman and Vigna), one lane at a time.
        fn scalar(s: &mut [u32; 4]) -> u32 {
            let out = s[0].wrapping_add(s[3]).rotate_left(7).wrapping_add(s[0]);
            let t = s[1] << 9;
            s[2] ^= s[0];
            s[3] ^= s[1];
            s[1] ^= s[2];
            s[0] ^= s[3];
            s[2] ^= t;
            s[3] = s[3].rotate_left(11);
            out
        }
        let mut rng = crate::rng::stream(7, 1);
        let mut lanes = LaneRng::seeded(&mut rng);
        let mut states: Vec<[u32; 4]> = (0..8)
            .map(|l| std::array::from_fn(|k| lanes.s[k].to_array()[l]))
            .collect();
        for _ in 0..50 {
            let got = lanes.next_words().to_array();
            for l in 0..8 {
                assert_eq!(got[l], scalar(&mut states[l]));
            }
        }
    }

    #[test]
    fn picks_are_uniform_indices_below_the_count() {
        for count in 1..=32 {
            let mut seen = vec![0u32; count as usize];
            for draw in 0..65536u32 {
                let k = pick(draw, count);
                assert!((0..count).contains(&k));
                seen[k as usize] += 1;
            }
            // Each index gets 65536 / count draws, give or take one.
            assert!(
                seen.iter().all(|&s| s.abs_diff(65536 / count as u32) <= 1),
                "{seen:?}"
            );
        }
        assert_eq!(MutationParams::threshold(1.0), 65536);
        assert_eq!(MutationParams::threshold(0.0), 0);
        assert_eq!(MutationParams::threshold(0.5), 32768);
    }
}
