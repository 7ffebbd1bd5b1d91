//! The refill's mutation (docs/filter.md, Mutation) as a pure function of a particle and 16
//! random 16-bit draws, written twice: per particle ([`mutate`]), the definition and
//! the scalar reference path's; and over a group of copies in the lanes of AVX2
//! registers ([`mutate_lanes`]: 32 copies in `i8x32`, or 16 in `i16x16` when values
//! exceed 127), with lane masks instead of branches, so that the refill's random
//! choices cost no mispredicted branches. `tests/lbf_kernels.rs` checks the two equal.
//!
//! The draws d0..d15 of a copy, each used as a 15-bit value `d >> 1`:
//! - d0, d1, d2: the step, the attribute and the redraw fire when below `rate * 32768`;
//! - d3: bits 1-2 the step's direction, bit 3 up or down;
//! - d4, d5: the step's and the attribute's entity, each uniform over the n agents and
//!   the live foods as `(d * count) >> 15`; d6: the food to redraw, over the live ones;
//! - d7..d14: four tries of an unseen cell for the redraw, a (row, col) pair each;
//! - d15: not used.
//!
//! Every change keeps the particle inside the reachable states: an agent steps onto
//! a free cell of the grid, a food onto a cell the spawn rule allows (inside the
//! border, off the agents, spaced from the other live foods), a level stays in its
//! range, and a food no agent sees moves to another cell no agent sees.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::env::lowest_three_sum;
pub use super::lanes::{IntLanes, Lanes};
use super::particles::{LbfColumns, LbfParticle, MAX_ENTITIES};
use wide::{i8x16, i8x32, i16x16, u8x32, u32x8};

/// Random 16-bit draws one copy's mutation consumes.
pub const DRAWS: usize = 16;

/// Copies mutated together in the lanes.
pub const GROUP: usize = 16;

/// Tries of an unseen cell for a redraw.
const TRIES: usize = 4;

/// The step directions: north, south, west, east (row, col deltas).
const DIRS: [(i32, i32); 4] = [(-1, 0), (1, 0), (0, -1), (0, 1)];

/// What a mutation needs of the env and the filter's rates.
#[derive(Clone, Copy, Debug)]
pub struct MutationParams {
    /// Grid rows.
    pub rows: i32,
    /// Grid columns.
    pub cols: i32,
    /// View radius.
    pub sight: i32,
    /// Agent level range (lowest, highest).
    pub agent_levels: (i32, i32),
    /// Food level range (lowest, highest; a level never goes below 1).
    pub food_levels: (i32, i32),
    /// How the spawn rule ties a food's level to the agents' ([`food_level_bounds`]).
    pub food_rule: FoodRule,
    /// Fire thresholds of the step, attribute and redraw kinds: a kind fires when its
    /// 15-bit draw is below `rate * 32768` (so rate 1 always fires, 0 never).
    pub thresholds: [i32; 3],
    /// The width of the guided variant's dithered readings ([`super::guide::dither`]; 1
    /// rounds by proximity). The lane mutation does not read it.
    pub dither: f32,
}

/// How lbforaging's spawn rule bounds a food's level beyond the config's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FoodRule {
    /// A fixed `max_food_level`: the config's range alone.
    Range,
    /// No fixed maximum: at most the sum of the (up to) three lowest agent levels.
    UpToAgents,
    /// No fixed maximum and `force_coop`: exactly that sum.
    AtAgents,
}

/// The food levels (lowest, highest) the spawn rule allows beside the agent levels of
/// `p` (its first `agents`), within the config's range ([`FoodRule`]). A particle with
/// a food outside them is one the episode cannot reach.
#[inline]
pub fn food_level_bounds(params: &MutationParams, p: &LbfParticle, agents: usize) -> (i32, i32) {
    let (lo, hi) = (params.food_levels.0.max(1), params.food_levels.1);
    if params.food_rule == FoodRule::Range {
        return (lo, hi);
    }
    let top = lowest_three_sum(&p.al[..agents]) as i32;
    let top = top.clamp(lo, hi);
    match params.food_rule {
        FoodRule::AtAgents => (top, top),
        _ => (lo, top),
    }
}

/// Every live food level of `p` moved into [`food_level_bounds`].
#[inline(always)]
pub fn fit_food_levels(params: &MutationParams, p: &mut LbfParticle, (n, nf): (usize, usize)) {
    if params.food_rule == FoodRule::Range {
        return;
    }
    let (lo, hi) = food_level_bounds(params, p, n);
    for l in p.fl[..nf].iter_mut().filter(|l| **l > 0) {
        *l = i32::from(*l).clamp(lo, hi) as u8;
    }
}

/// [`fit_food_levels`] on the particles `slots` of `batch`, 32 lanes of the level
/// columns at a time (the refill's lane mutation keeps the config's range only, and
/// this runs on every copy of every guided update).
pub fn fit_food_levels_columns(
    params: &MutationParams,
    batch: &mut LbfColumns,
    slots: std::ops::Range<usize>,
) {
    const W: usize = 32;
    if params.food_rule == FoodRule::Range {
        return;
    }
    let (n, nf) = (batch.agents(), batch.foods());
    // Levels fit a byte (`LbfModel::new` refuses larger ranges).
    let (lo, hi) = (
        params.food_levels.0.max(1) as u8,
        params.food_levels.1 as u8,
    );
    let exact = params.food_rule == FoodRule::AtAgents;
    // Where each level column starts in the bytes.
    let agent_cols: [usize; MAX_ENTITIES] = std::array::from_fn(|a| batch.agent_level(a));
    let food_cols: [usize; MAX_ENTITIES] = std::array::from_fn(|f| batch.food_level(f));
    let bytes = batch.bytes_mut();
    let mut i = slots.start;
    while i + W <= slots.end {
        let load = |bytes: &[u8], c: usize| {
            let lanes: [u8; W] = bytes[c + i..c + i + W].try_into().expect("32 lanes");
            u8x32::new(lanes)
        };
        // The three lowest agent levels of each lane, in order, then their sum.
        let mut low = [u8x32::splat(u8::MAX); 3];
        for &c in &agent_cols[..n] {
            let l = load(bytes, c);
            low[2] = low[2].min(l).max(low[1]);
            low[1] = low[1].min(l).max(low[0]);
            low[0] = low[0].min(l);
        }
        let sum = low[..n.min(3)]
            .iter()
            .fold(u8x32::splat(0), |s, &l| s.saturating_add(l));
        let top = sum.max(u8x32::splat(lo)).min(u8x32::splat(hi));
        for &c in &food_cols[..nf] {
            let l = load(bytes, c);
            // Live levels are within the range already, so `min` keeps them at least
            // `lo`, and an absent food (0) stays absent either way.
            let fit = if exact {
                top & !l.simd_eq(u8x32::splat(0))
            } else {
                l.min(top)
            };
            bytes[c + i..c + i + W].copy_from_slice(&fit.to_array());
        }
        i += W;
    }
    for k in i..slots.end {
        let levels: [u8; MAX_ENTITIES] =
            std::array::from_fn(|a| if a < n { bytes[agent_cols[a] + k] } else { 0 });
        let top = lowest_three_sum(&levels[..n]) as i32;
        let top = top.clamp(i32::from(lo), i32::from(hi)) as u8;
        for &c in &food_cols[..nf] {
            let l = &mut bytes[c + k];
            if *l > 0 {
                *l = if exact { top } else { (*l).min(top) };
            }
        }
    }
}

impl MutationParams {
    /// The 15-bit threshold of a rate in [0, 1].
    pub fn threshold(rate: f32) -> i32 {
        (f64::from(rate.clamp(0.0, 1.0)) * 32768.0) as i32
    }
}

/// A draw's 15-bit value.
#[inline(always)]
fn bits15(draw: u16) -> i32 {
    i32::from(draw >> 1)
}

/// `(d * count) >> 15`: a uniform index below `count` from a 15-bit value.
#[inline(always)]
fn pick(d: i32, count: i32) -> i32 {
    (d * count) >> 15
}

/// Mutates one particle (`n` agents, `nf` food slots) with its eight words.
pub fn mutate(
    params: &MutationParams,
    p: &mut LbfParticle,
    draws: &[u16; DRAWS],
    (n, nf): (usize, usize),
) {
    let d = |k: usize| bits15(draws[k]);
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
    if d(0) < t_step {
        let (is_agent, e) = entity(p, pick(d(4), total));
        let (dr, dc) = DIRS[(d(3) & 3) as usize];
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
    if d(1) < t_attr {
        let (is_agent, e) = entity(p, pick(d(5), total));
        let up = d(3) & 4 != 0;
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
    if d(2) < t_redraw && live > 0 {
        let f = nth_live(p, nf, pick(d(6), live) as usize);
        if !seen_by_any(params, p, i32::from(p.fr[f]), i32::from(p.fc[f]), n) {
            for t in 0..TRIES {
                let r = 1 + pick(d(7 + 2 * t), params.rows - 2);
                let c = 1 + pick(d(8 + 2 * t), params.cols - 2);
                if !seen_by_any(params, p, r, c, n) && food_cell_ok(params, p, r, c, f, (n, nf)) {
                    (p.fr[f], p.fc[f]) = (r as u8, c as u8);
                    break;
                }
            }
        }
    }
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
#[inline(always)]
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
#[inline(always)]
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

/// The 16-lane vector of the mutation: values below 256 (cells, levels, counts).
pub type V = i16x16;

/// The mutation's lane types ([`Lanes`]: `i16x16`, 16 copies; `i8x32`, 32 copies when
/// every value is below 128): what a group's random draws decide.
pub trait MutationLanes: Lanes {
    /// What the next group's draws decide for each copy, given its entity counts.
    /// The draws come off the lane streams in order, 16 copies' draw k at a time
    /// ([`LaneRng::draws`]' order), each turned into its decision at once, so that no
    /// group of raw draws is held (and spilled) while the others are made.
    fn decide(
        params: &MutationParams,
        rng: &mut LaneRng,
        total: Self,
        live: Self,
    ) -> Decisions<Self>;
}

/// The draws' decisions for a group of copies (see the module docs for which draw is which).
pub struct Decisions<L> {
    /// The step, attribute and redraw kinds fire (lane masks).
    pub fire: [L; 3],
    /// Bits 0-1 the step's direction, bit 2 up (1) or down.
    pub dir: L,
    /// The step's and the attribute's entity, over the agents and then the live foods.
    pub step_pick: L,
    /// See `step_pick`.
    pub attr_pick: L,
    /// The food to redraw, over the live ones.
    pub redraw_pick: L,
    /// The redraw's candidate cells (row, col).
    pub tries: [(L, L); TRIES],
}

impl MutationLanes for i16x16 {
    #[inline(always)]
    fn decide(
        params: &MutationParams,
        rng: &mut LaneRng,
        total: Self,
        live: Self,
    ) -> Decisions<Self> {
        let splat = <Self as Lanes>::splat;
        // Draw k of every copy, as its 15-bit value, for k = 0, 1, 2, ... in turn.
        let mut next = || (bytemuck::cast::<u32x8, V>(rng.next_words()) >> 1) & splat(0x7FFF);
        // (d * count) >> 15 as the high half of d * 2 count.
        let pick = |d: V, count: V| d.mul_keep_high(count + count);
        let fires = |d: V, threshold: i32| {
            if threshold > i32::from(i16::MAX) {
                !splat(0)
            } else {
                d.simd_lt(splat(threshold))
            }
        };
        let [t_step, t_attr, t_redraw] = params.thresholds;
        let (rows_m2, cols_m2) = (splat(params.rows - 2), splat(params.cols - 2));
        // Struct fields are evaluated in the order written: d0, d1, ..., d6.
        let mut decided = Decisions {
            fire: [
                fires(next(), t_step),
                fires(next(), t_attr),
                fires(next(), t_redraw),
            ],
            dir: next() & splat(7),
            step_pick: pick(next(), total),
            attr_pick: pick(next(), total),
            redraw_pick: pick(next(), live),
            tries: [(splat(0), splat(0)); TRIES],
        };
        // d7..d14 (a loop, not `array::from_fn`, whose closure was left out of line).
        for (row, col) in &mut decided.tries {
            *row = splat(1) + pick(next(), rows_m2);
            *col = splat(1) + pick(next(), cols_m2);
        }
        // d15 is drawn and not used: a copy takes DRAWS draws, as the scalar path's.
        next();
        decided
    }
}

impl MutationLanes for i8x32 {
    /// Copies 0..16 take the first 16 draws of every kind, 16..32 the next 16: the
    /// same draws two 16-lane groups would take. The 15-bit arithmetic is done in
    /// `i16` halves, narrowed back to bytes.
    #[inline(always)]
    fn decide(
        params: &MutationParams,
        rng: &mut LaneRng,
        total: Self,
        live: Self,
    ) -> Decisions<Self> {
        let widen = |v: Self| -> [V; 2] {
            let [lo, hi]: [i8x16; 2] = bytemuck::cast(v);
            [V::from(lo), V::from(hi)]
        };
        let narrow = crate::simd::narrow_pair;
        let (total, live) = (widen(total), widen(live));
        // Two calls rather than `[0, 1].map(..)`, which was left as an out-of-line closure.
        let lo = <V as MutationLanes>::decide(params, rng, total[0], live[0]);
        let hi = <V as MutationLanes>::decide(params, rng, total[1], live[1]);
        Decisions {
            fire: std::array::from_fn(|k| narrow(lo.fire[k], hi.fire[k])),
            dir: narrow(lo.dir, hi.dir),
            step_pick: narrow(lo.step_pick, hi.step_pick),
            attr_pick: narrow(lo.attr_pick, hi.attr_pick),
            redraw_pick: narrow(lo.redraw_pick, hi.redraw_pick),
            tries: std::array::from_fn(|t| {
                (
                    narrow(lo.tries[t].0, hi.tries[t].0),
                    narrow(lo.tries[t].1, hi.tries[t].1),
                )
            }),
        }
    }
}

/// [`mutate`] on a group of copies at once: copy c in lane c, with the group's draws
/// taken from `rng` (see [`MutationLanes::decide`]). `n` and `nf` are the entity counts
/// (constants in the specialised refill, so the loops unroll).
#[inline(always)]
pub fn mutate_lanes<L: MutationLanes, const A: usize, const G: usize>(
    params: &MutationParams,
    p: &mut IntLanes<L, A, G>,
    rng: &mut LaneRng,
    (n, nf): (usize, usize),
) {
    let splat = L::splat;
    let zero = splat(0);
    let one = splat(1);

    let alive: [L; G] = std::array::from_fn(|f| if f < nf { p.fl[f].gt(zero) } else { zero });
    // rank[f]: the live foods before slot f.
    let mut rank = [zero; G];
    let mut live = zero;
    for f in 0..nf {
        rank[f] = live;
        live += alive[f] & one;
    }
    let n_v = splat(n as i32);
    let total = n_v + live;
    let decided = L::decide(params, rng, total, live);
    // The agent and food slots an entity draw k selects (exactly one of them).
    let select = |k: L| -> ([L; A], [L; G]) {
        let agents = std::array::from_fn(|a| if a < n { k.eq(splat(a as i32)) } else { zero });
        let foods = std::array::from_fn(|f| {
            if f < nf {
                alive[f] & rank[f].eq(k - n_v)
            } else {
                zero
            }
        });
        (agents, foods)
    };

    // Step.
    let k = decided.step_pick;
    let (sa, sf) = select(k);
    let dir = decided.dir & splat(3);
    let dr = dir.eq(zero).choose(splat(-1), dir.eq(one) & one);
    let dc = dir.eq(splat(2)).choose(splat(-1), dir.eq(splat(3)) & one);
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
    let is_agent = k.lt(n_v);
    let agent_ok = {
        let mut ok =
            r.gt(splat(-1)) & r.lt(splat(params.rows)) & c.gt(splat(-1)) & c.lt(splat(params.cols));
        for f in 0..nf {
            ok &= !(alive[f] & p.fr[f].eq(r) & p.fc[f].eq(c));
        }
        for b in 0..n {
            ok &= !(!sa[b] & p.ar[b].eq(r) & p.ac[b].eq(c));
        }
        ok
    };
    let food_ok =
        inside_border_lanes(params, r, c) & food_cell_free_lanes(p, r, c, &sf, &alive, (n, nf));
    let apply = decided.fire[0] & is_agent.choose(agent_ok, food_ok);
    for a in 0..n {
        let m = apply & sa[a];
        p.ar[a] = m.choose(r, p.ar[a]);
        p.ac[a] = m.choose(c, p.ac[a]);
    }
    for f in 0..nf {
        let m = apply & sf[f];
        p.fr[f] = m.choose(r, p.fr[f]);
        p.fc[f] = m.choose(c, p.fc[f]);
    }

    // Attribute.
    let fire = decided.fire[1];
    let k = decided.attr_pick;
    let (sa, sf) = select(k);
    let mut level = zero;
    for a in 0..n {
        level |= sa[a] & p.al[a];
    }
    for f in 0..nf {
        level |= sf[f] & p.fl[f];
    }
    let is_agent = k.lt(n_v);
    let high = is_agent.choose(splat(params.agent_levels.1), splat(params.food_levels.1));
    let low = is_agent.choose(splat(params.agent_levels.0), splat(params.food_levels.0));
    let low = low.max(one);
    let up = (decided.dir & splat(4)).eq(splat(4));
    let inc = up & level.lt(high);
    let dec = !up & level.gt(low);
    let new = level + (inc & one) - (dec & one);
    for a in 0..n {
        p.al[a] = (fire & sa[a]).choose(new, p.al[a]);
    }
    for f in 0..nf {
        p.fl[f] = (fire & sf[f]).choose(new, p.fl[f]);
    }

    // Redraw of a food no agent sees.
    if nf == 0 {
        return;
    }
    let fire = decided.fire[2] & live.gt(zero);
    let k = decided.redraw_pick;
    let sf: [L; G] = std::array::from_fn(|f| {
        if f < nf {
            alive[f] & rank[f].eq(k)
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
    // A try's cell must pass food_cell_ok and be unseen. It is inside the border by
    // construction (1 + pick(d, rows - 2)), and an unseen cell has no agent on it (an
    // agent sees its own cell), so only the spacing from the other foods is left.
    for &(rt, ct) in &decided.tries {
        let ok = !seen_by_any_lanes(params, p, rt, ct, n)
            & spaced_from_foods_lanes(p, rt, ct, &sf, &alive, nf);
        let take = go & !done & ok;
        rf = take.choose(rt, rf);
        cf = take.choose(ct, cf);
        done |= ok;
    }
    for f in 0..nf {
        let m = go & sf[f];
        p.fr[f] = m.choose(rf, p.fr[f]);
        p.fc[f] = m.choose(cf, p.fc[f]);
    }
}

/// The lanes where one of the `n` agents sees `(r, c)`.
#[inline(always)]
fn seen_by_any_lanes<L: Lanes, const A: usize, const G: usize>(
    params: &MutationParams,
    p: &IntLanes<L, A, G>,
    r: L,
    c: L,
    n: usize,
) -> L {
    // The refill clamps the sight to `Lanes::FULL_SIGHT`, so sight + 1 fits the lanes.
    let s1 = L::splat(params.sight + 1);
    let mut seen = L::splat(0);
    for a in 0..n {
        seen |= (p.ar[a] - r).abs().lt(s1) & (p.ac[a] - c).abs().lt(s1);
    }
    seen
}

/// The lanes where `(r, c)` is inside the border, as a food must be ([`food_cell_ok`]).
#[inline(always)]
fn inside_border_lanes<L: Lanes>(params: &MutationParams, r: L, c: L) -> L {
    let (zero, splat) = (L::splat(0), L::splat);
    r.gt(zero) & c.gt(zero) & r.lt(splat(params.rows - 1)) & c.lt(splat(params.cols - 1))
}

/// The rest of [`food_cell_ok`] on the lanes (off the agents, spaced from the other
/// live foods), `skip` the food slot mask that moves.
#[inline(always)]
fn food_cell_free_lanes<L: Lanes, const A: usize, const G: usize>(
    p: &IntLanes<L, A, G>,
    r: L,
    c: L,
    skip: &[L; G],
    alive: &[L; G],
    (n, nf): (usize, usize),
) -> L {
    let mut ok = spaced_from_foods_lanes(p, r, c, skip, alive, nf);
    for a in 0..n {
        ok &= !(p.ar[a].eq(r) & p.ac[a].eq(c));
    }
    ok
}

/// The lanes where `(r, c)` is spaced from every live food but the `skip` slot (not
/// adjacent, not two in line), as a food's cell must be.
#[inline(always)]
fn spaced_from_foods_lanes<L: Lanes, const A: usize, const G: usize>(
    p: &IntLanes<L, A, G>,
    r: L,
    c: L,
    skip: &[L; G],
    alive: &[L; G],
    nf: usize,
) -> L {
    let three = L::splat(3);
    let mut ok = !L::splat(0);
    for g in 0..nf {
        // Adjacent (Chebyshev 1) or two in line is exactly |dr| + |dc| <= 2; the sum
        // saturates, so it cannot wrap below 3 in i8 lanes.
        let (dr, dc) = ((p.fr[g] - r).abs(), (p.fc[g] - c).abs());
        let near = dr.saturating_add(dc).lt(three);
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

    /// The draws of the next group of 16 copies: `draws[k]` lane c is copy c's draw k
    /// (each 32-bit word is two 16-bit draws, for copies 2l and 2l + 1).
    #[inline(always)]
    pub fn draws(&mut self) -> [V; DRAWS] {
        std::array::from_fn(|_| bytemuck::cast::<u32x8, V>(self.next_words()))
    }
}

/// Copy c's draws out of a group's lanes.
pub fn copy_draws(draws: &[V; DRAWS], copy: usize) -> [u16; DRAWS] {
    std::array::from_fn(|k| draws[k].to_array()[copy] as u16)
}

/// The lanes' picks multiply a 15-bit draw by twice a count of at most 2 MAX_ENTITIES
/// entities; that product's high half must be an index below the count, in i16 lanes.
const _: () = assert!(4 * MAX_ENTITIES <= i16::MAX as usize);

#[cfg(test)]
mod tests {
    use super::*;

    fn params_with(food_rule: FoodRule) -> MutationParams {
        MutationParams {
            rows: 8,
            cols: 8,
            sight: 2,
            agent_levels: (1, 3),
            food_levels: (1, 9),
            food_rule,
            thresholds: [0; 3],
            dither: 1.0,
        }
    }

    #[test]
    fn food_level_bounds_follow_the_three_lowest_agent_levels_by_hand() {
        let mut p = LbfParticle::default();
        p.al[..4].copy_from_slice(&[3, 1, 2, 2]);
        // The three lowest of 3, 1, 2, 2: 1 + 2 + 2 = 5; of the first two: 4.
        assert_eq!(
            food_level_bounds(&params_with(FoodRule::UpToAgents), &p, 4),
            (1, 5)
        );
        assert_eq!(
            food_level_bounds(&params_with(FoodRule::UpToAgents), &p, 2),
            (1, 4)
        );
        assert_eq!(
            food_level_bounds(&params_with(FoodRule::AtAgents), &p, 4),
            (5, 5)
        );
        assert_eq!(
            food_level_bounds(&params_with(FoodRule::Range), &p, 4),
            (1, 9)
        );
        // Within the config's range: 3 + 3 + 3 = 9 against a top of 7.
        let mut capped = params_with(FoodRule::UpToAgents);
        capped.food_levels = (2, 7);
        p.al[..3].copy_from_slice(&[3, 3, 3]);
        assert_eq!(food_level_bounds(&capped, &p, 3), (2, 7));
        // A food above the bound moves down to it, an absent one (0) stays absent.
        p.fl[..3].copy_from_slice(&[8, 0, 1]);
        fit_food_levels(&capped, &mut p, (3, 3));
        assert_eq!(p.fl[..3], [7, 0, 2]);
    }

    #[test]
    fn the_column_fit_is_the_particle_fit_on_every_lane() {
        let mut rng = crate::rng::stream(11, 0);
        for rule in [FoodRule::UpToAgents, FoodRule::AtAgents] {
            for (n, nf) in [(1, 1), (2, 2), (3, 3), (5, 2)] {
                let params = params_with(rule);
                let j = 150;
                let mut batch = LbfColumns::new(j, n, nf);
                let mut want = Vec::new();
                for i in 0..j {
                    let mut p = LbfParticle::default();
                    for a in 0..n {
                        p.al[a] = 1 + crate::rng::uniform_index(&mut rng, 3) as u8;
                    }
                    for f in 0..nf {
                        p.fl[f] = crate::rng::uniform_index(&mut rng, 10) as u8;
                    }
                    batch.set(i, &p);
                    if (7..140).contains(&i) {
                        fit_food_levels(&params, &mut p, (n, nf));
                    }
                    want.push(p);
                }
                fit_food_levels_columns(&params, &mut batch, 7..140);
                for (i, p) in want.iter().enumerate() {
                    assert_eq!(batch.get(i), *p, "{rule:?}, {n} agents, particle {i}");
                }
            }
        }
    }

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
            for draw in 0..32768i32 {
                let k = pick(draw, count);
                assert!((0..count).contains(&k));
                seen[k as usize] += 1;
                // The lanes' high-half product gives the same index.
                let lane = V::splat(draw as i16).mul_keep_high(V::splat(2 * count as i16));
                assert_eq!(i32::from(lane.to_array()[0]), k);
            }
            // Each index gets 32768 / count values, give or take one.
            assert!(
                seen.iter().all(|&s| s.abs_diff(32768 / count as u32) <= 1),
                "{seen:?}"
            );
        }
        assert_eq!(MutationParams::threshold(1.0), 32768);
        assert_eq!(MutationParams::threshold(0.0), 0);
        assert_eq!(MutationParams::threshold(0.5), 16384);
    }
}
