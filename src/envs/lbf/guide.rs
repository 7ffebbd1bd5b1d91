//! The guided variant's proposal for LBF (docs/filter.md, Variants): a fresh copy has
//! one entry of one agent's view moved to what that agent's noisy observation reads,
//! rounded with dithering.
//!
//! Blind mutation picks among every entity, direction and level, so a copy rarely
//! fixes the one entry that is wrong; the observation says where the visible
//! entities are. One entry at a time, because a whole view rounded from one noisy
//! reading is rarely right in every entry, while one entry is right about two times
//! in three at sigma 0.5, and the weights sort out the rest. A particle's agent stands
//! at an absolute cell that its own view shows only near the top and left edges
//! (elsewhere the local coordinate is the sight); moving the agent alone there would
//! break every relative position the filter already got right, so a proposal on the
//! agent's own coordinate shifts every entity along that axis together.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::mutation::{MutationParams, agent_cell_ok, food_cell_ok};
use super::particles::{LbfParticle, MAX_ENTITIES};
use crate::filter::noise::unit;
use crate::rng::uniform_index;
use rand_xoshiro::Xoshiro256PlusPlus;
use wide::f32x8;

/// The entity counts and whether observations carry agent levels.
#[derive(Clone, Copy, Debug)]
pub struct ViewShape {
    /// Agents.
    pub agents: usize,
    /// Food slots.
    pub foods: usize,
    /// Agent entries are (row, col, level) rather than (row, col).
    pub levels: bool,
}

impl ViewShape {
    /// Values per agent entry: 3 with levels, else 2.
    pub fn agent_width(&self) -> usize {
        if self.levels { 3 } else { 2 }
    }

    /// One agent's observation length.
    pub fn obs_len(&self) -> usize {
        3 * self.foods + self.agent_width() * self.agents
    }
}

/// A noisy value rounded after a uniform spread of `width` around it: `round(v + width
/// (u - 1/2))`. At width 1 it rounds to the integer below or above with probability by
/// proximity; a wider one reaches the further cells a noisier reading leaves likely.
/// Written `v + width u - width / 2`, so that width 1 is `(v + u) - 0.5` exactly.
pub(super) fn dither(v: f32, width: f32, rng: &mut Xoshiro256PlusPlus) -> i32 {
    (v + width * unit(rng) as f32 - 0.5 * width).round() as i32
}

/// Draws of [`dither_own`] at most: enough that a value below the sight survives about
/// as often as its prior says (`(1 - 1/(side - sight))^16` is 0.06 on a side of 8).
const OWN_TRIES: usize = 16;

/// A dithered reading `v` of an agent's own local coordinate on a side of `side` cells
/// (the observation clips it: `min(sight, absolute)`), weighed by its prior too. Each
/// value below the sight is one absolute cell and the sight stands for the other `side -
/// sight`, so a draw below the sight is kept with probability `1 / (side - sight)` and
/// drawn again otherwise. The plain [`dither`] puts an agent at the edge as often as the
/// reading's rounding does, where the edge is rarely where the agent is.
pub(super) fn dither_own(
    v: f32,
    side: i32,
    sight: i32,
    width: f32,
    rng: &mut Xoshiro256PlusPlus,
) -> i32 {
    let pinned = sight.min(side - 1);
    let mut local = dither(v, width, rng);
    for _ in 0..OWN_TRIES {
        if local >= pinned || uniform_index(rng, (side - pinned) as usize) == 0 {
            break;
        }
        local = dither(v, width, rng);
    }
    local
}

/// The longest observation [`view_into`] writes (16 food and 16 agent slots of 3).
pub const MAX_VIEW: usize = 6 * MAX_ENTITIES;

/// Agent `a`'s exact vector observation of particle `p` (lbforaging's layout: the
/// visible food row-major, then self and the visible others by index, padded with
/// `(-1, -1, 0)`), into `out[..shape.obs_len()]`, straight from the particle's bytes.
#[inline(always)]
pub fn view_into(
    params: &MutationParams,
    shape: ViewShape,
    p: &LbfParticle,
    a: usize,
    out: &mut [f32],
) {
    view_slots_into(params, shape, p, a, out);
}

/// Which entity fills each slot of a view ([`view_into`]'s order), so that a proposal
/// on a slot finds its entity without ranking the view again.
#[derive(Clone, Copy, Debug, Default)]
struct ViewSlots {
    /// Food slot `k`'s food, for `k < foods`.
    food: [u8; MAX_ENTITIES],
    foods: usize,
    /// Agent slot `k`'s agent (slot 0: the observer), for `k < agents`.
    agent: [u8; MAX_ENTITIES],
    agents: usize,
    /// The visible food as bits.
    visible: u32,
}

/// [`view_into`], returning which entity fills each slot. Inlined, so that a caller
/// specialised to a shape runs its loops on constants.
#[inline(always)]
fn view_slots_into(
    params: &MutationParams,
    shape: ViewShape,
    p: &LbfParticle,
    a: usize,
    out: &mut [f32],
) -> ViewSlots {
    let mut slots = ViewSlots::default();
    let (n, nf) = (shape.agents, shape.foods);
    let width = shape.agent_width();
    let s = params.sight;
    let (pr, pc) = (i32::from(p.ar[a]), i32::from(p.ac[a]));
    let origin = (pr - s.min(pr), pc - s.min(pc));
    let (foods, agents) = out[..shape.obs_len()].split_at_mut(3 * nf);
    // The visible food as bits, and every food's cell as one row-major key to rank by:
    // a proposal reads one view per call, so this runs once per proposal.
    let mut visible = 0u32;
    let mut cell = [0u16; MAX_ENTITIES];
    for f in 0..nf {
        let (r, c) = (p.fr[f], p.fc[f]);
        cell[f] = u16::from(r) << 8 | u16::from(c);
        let seen = p.fl[f] > 0 && (i32::from(r) - pr).abs() <= s && (i32::from(c) - pc).abs() <= s;
        visible |= u32::from(seen) << f;
    }
    for slot in foods.chunks_exact_mut(3) {
        slot.copy_from_slice(&[-1.0, -1.0, 0.0]);
    }
    let mut rest = visible;
    while rest != 0 {
        let f = rest.trailing_zeros() as usize;
        rest &= rest - 1;
        // Its slot: the other visible food before it, row-major.
        let (mut rank, mut others) = (0, visible & !(1 << f));
        while others != 0 {
            rank += usize::from(cell[others.trailing_zeros() as usize] < cell[f]);
            others &= others - 1;
        }
        foods[3 * rank..3 * rank + 3].copy_from_slice(&[
            (i32::from(p.fr[f]) - origin.0) as f32,
            (i32::from(p.fc[f]) - origin.1) as f32,
            f32::from(p.fl[f]),
        ]);
        slots.food[rank] = f as u8;
    }
    slots.foods = visible.count_ones() as usize;
    slots.visible = visible;
    let put = |slot: &mut [f32], b: usize| {
        slot[0] = (i32::from(p.ar[b]) - origin.0) as f32;
        slot[1] = (i32::from(p.ac[b]) - origin.1) as f32;
        if width == 3 {
            slot[2] = f32::from(p.al[b]);
        }
    };
    // Self first, then the others it sees by index (at most n - 1: every one fits).
    let mut entries = agents.chunks_exact_mut(width);
    if let Some(slot) = entries.next() {
        put(slot, a);
        slots.agent[0] = a as u8;
        slots.agents = 1;
    }
    for b in (0..n).filter(|&b| b != a && sees(params, p, b, origin)) {
        if let Some(slot) = entries.next() {
            put(slot, b);
            slots.agent[slots.agents] = b as u8;
            slots.agents += 1;
        }
    }
    for slot in entries {
        slot[0] = -1.0;
        slot[1] = -1.0;
        if width == 3 {
            slot[2] = 0.0;
        }
    }
    slots
}

/// Moves one entry of `p` toward `joint_obs`; true when `p` changed. `view` is where
/// the drawn agent's view is written (its first `shape.obs_len()` entries, every one
/// before it is read): the caller keeps one for all its proposals. The agent is
/// drawn uniformly, then the entry of its view in proportion to the squared
/// difference between the particle's view and the reading (plus 0.05, so that an
/// entry that agrees can still be drawn): the entries most likely wrong are the ones
/// worth a proposal. The result is a
/// reachable state whenever `p` was: a food lands only where the spawn rule allows,
/// an agent only on a free cell, a level only within its range, and an agent's own
/// coordinate moves every entity with it, only when every one stays where it may be.
/// Inlined, so that a caller specialised to a shape runs its loops on constants.
#[inline(always)]
pub fn propose_one(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    joint_obs: &[f32],
    view: &mut [f32; MAX_VIEW],
    rng: &mut Xoshiro256PlusPlus,
) -> bool {
    let (n, nf) = (shape.agents, shape.foods);
    let len = shape.obs_len();
    let width = shape.agent_width();
    let s = params.sight;
    let a = uniform_index(rng, n);
    let o = &joint_obs[a * len..(a + 1) * len];
    let (pr, pc) = (i32::from(p.ar[a]), i32::from(p.ac[a]));
    let origin = (pr - s.min(pr), pc - s.min(pc));
    let h = view;
    let slots = view_slots_into(params, shape, p, a, h);
    // The view's buffer becomes the entries' draw weights.
    into_draw_weights(&mut h[..len], o);
    let entry = entry_by_weight(&h[..len], unit(rng) as f32);
    let (target, coord) = if entry < 3 * nf {
        (entry / 3, entry % 3)
    } else {
        (nf + (entry - 3 * nf) / width, (entry - 3 * nf) % width)
    };
    if target < nf {
        propose_food(
            params,
            shape,
            p,
            &o[3 * target..3 * target + 3],
            &slots,
            target,
            origin,
            coord,
            rng,
        )
    } else if target == nf {
        let e = 3 * nf;
        match coord {
            2 => set_agent_level(params, p, a, dither(o[e + 2], params.dither, rng)),
            axis => shift_to_own_reading(
                params,
                shape,
                p,
                a,
                axis,
                dither(o[e + axis], params.dither, rng),
            ),
        }
    } else {
        let slot = target - nf;
        let e = 3 * nf + width * slot;
        if o[e] < -0.5 && o[e + 1] < -0.5 {
            return false; // nothing seen in that slot
        }
        // The slot-th visible other agent, by index, as the observation lists them.
        if slot >= slots.agents {
            return false;
        }
        let b = usize::from(slots.agent[slot]);
        match coord {
            2 => set_agent_level(params, p, b, dither(o[e + 2], params.dither, rng)),
            0 => {
                let r = origin.0 + dither(o[e], params.dither, rng);
                move_agent(params, shape, p, b, r, i32::from(p.ac[b]))
            }
            _ => {
                let c = origin.1 + dither(o[e + 1], params.dither, rng);
                move_agent(params, shape, p, b, i32::from(p.ar[b]), c)
            }
        }
    }
}

/// `view[i] <- (view[i] - reading[i])^2 + 0.05`: how likely entry i is wrong, and
/// never 0, so that an entry that agrees can still be drawn. Eight entries per vector
/// (elementwise, so the same values as one by one).
#[inline(always)]
pub fn into_draw_weights(view: &mut [f32], reading: &[f32]) {
    let reading = &reading[..view.len()];
    let whole = view.len() / 8 * 8;
    let (chunks, _) = view[..whole].as_chunks_mut::<8>();
    for (h, o) in chunks.iter_mut().zip(reading.as_chunks::<8>().0) {
        let d = f32x8::from(*h) - f32x8::from(*o);
        *h = (d * d + f32x8::splat(0.05)).to_array();
    }
    for (h, o) in view[whole..].iter_mut().zip(&reading[whole..]) {
        *h = (*h - o) * (*h - o) + 0.05;
    }
}

/// The entry drawn by `weights` (not negative) from a uniform `unit` in [0, 1]: the
/// first whose running sum passes `unit` times the total, the last if none does
/// (`unit` rounded up to 1). The sums are taken twice in the same order, for the total
/// and then up to the entry, so that no sum is stored: each is the one the total went
/// through.
#[inline(always)]
pub fn entry_by_weight(weights: &[f32], unit: f32) -> usize {
    let total = weights.iter().fold(0.0f32, |sum, &w| sum + w);
    let u = unit * total;
    let mut sum = 0.0f32;
    weights
        .iter()
        .position(|&w| {
            sum += w;
            sum > u
        })
        .unwrap_or(weights.len() - 1)
}

/// Whether agent `b` is in agent `a`'s view (local coordinates in `0..=2 sight` from
/// the clipped origin, as the observation tests).
pub(super) fn sees(params: &MutationParams, p: &LbfParticle, b: usize, origin: (i32, i32)) -> bool {
    let (lr, lc) = (i32::from(p.ar[b]) - origin.0, i32::from(p.ac[b]) - origin.1);
    (0..=2 * params.sight).contains(&lr) && (0..=2 * params.sight).contains(&lc)
}

/// The food entry `entry` (row, col, level as the observer reads slot `slot` of the view
/// `slots` describes): the particle's food in that slot (its visible food in row-major
/// order) gets the reading's coordinate or level; when the particle shows fewer food,
/// a live food that agent does not see is placed there whole.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn propose_food(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    entry: &[f32],
    slots: &ViewSlots,
    slot: usize,
    origin: (i32, i32),
    coord: usize,
    rng: &mut Xoshiro256PlusPlus,
) -> bool {
    let nf = shape.foods;
    let level = dither(entry[2], params.dither, rng);
    if level < 1 {
        return false; // nothing seen in that slot
    }
    let (lo, hi) = super::mutation::food_level_bounds(params, p, shape.agents);
    let level = level.clamp(lo, hi);
    let (f, r, c) = if slot < slots.foods {
        let f = usize::from(slots.food[slot]);
        let (r, c) = (i32::from(p.fr[f]), i32::from(p.fc[f]));
        match coord {
            0 => (f, origin.0 + dither(entry[0], params.dither, rng), c),
            1 => (f, r, origin.1 + dither(entry[1], params.dither, rng)),
            _ => {
                let changed = i32::from(p.fl[f]) != level;
                p.fl[f] = level as u8;
                return changed;
            }
        }
    } else {
        let Some(f) = (0..nf).find(|&f| p.fl[f] > 0 && slots.visible >> f & 1 == 0) else {
            return false;
        };
        let r = origin.0 + dither(entry[0], params.dither, rng);
        let c = origin.1 + dither(entry[1], params.dither, rng);
        return place_food(params, shape, p, f, (r, c), level as u8);
    };
    if (r, c) == (i32::from(p.fr[f]), i32::from(p.fc[f])) {
        return false;
    }
    place_food(params, shape, p, f, (r, c), p.fl[f])
}

/// Food slot `f` onto `cell` at `level`, if the spawn rule allows it there. A cell on
/// or past the border, where no food spawns, says the particle's frame is off: the
/// views show relative positions only, away from the top and left edges. Then every
/// other entity moves with the food into the nearest frame that fits, when each
/// agent's own view stays as it was ([`shift_frame`]); the shift is undone if the food
/// still does not fit.
#[inline(always)]
fn place_food(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    f: usize,
    (r, c): (i32, i32),
    level: u8,
) -> bool {
    let (n, nf) = (shape.agents, shape.foods);
    let into = |v: i32, side: i32| (1 - v).max(0) + (side - 2 - v).min(0);
    let (dr, dc) = (into(r, params.rows), into(c, params.cols));
    let mut shifted = [0, 0];
    for (axis, d) in [(0, dr), (1, dc)] {
        if d != 0 && shift_frame(params, shape, p, axis, d, Some(f), true) {
            shifted[axis] = d;
        }
    }
    let (r, c) = (r + shifted[0], c + shifted[1]);
    if food_cell_ok(params, p, r, c, f, (n, nf)) {
        (p.fr[f], p.fc[f], p.fl[f]) = (r as u8, c as u8, level);
        return true;
    }
    for (axis, d) in shifted.into_iter().enumerate() {
        if d != 0 {
            shift_frame(params, shape, p, axis, -d, Some(f), false);
        }
    }
    false
}

/// Moves every agent and live food but slot `skip` by `d` along `axis` (0 rows, 1
/// cols), when each stays where it may be (agents on the grid, food inside the
/// border) and, with `keep_views`, no agent's own coordinate changes (an agent within
/// the sight of the top or left edge reads its absolute coordinate); true when moved.
#[inline(always)]
fn shift_frame(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    axis: usize,
    d: i32,
    skip: Option<usize>,
    keep_views: bool,
) -> bool {
    let (n, nf) = (shape.agents, shape.foods);
    let s = params.sight;
    let side = if axis == 0 { params.rows } else { params.cols };
    let (agents, foods) = if axis == 0 {
        (&mut p.ar, &mut p.fr)
    } else {
        (&mut p.ac, &mut p.fc)
    };
    let moves = |f: usize| p.fl[f] > 0 && Some(f) != skip;
    let agents_fit = agents[..n].iter().all(|&v| {
        let (v, to) = (i32::from(v), i32::from(v) + d);
        (0..side).contains(&to) && (!keep_views || v.min(s) == to.min(s))
    });
    let foods_fit =
        (0..nf).all(|f| !moves(f) || (1..side - 1).contains(&(i32::from(foods[f]) + d)));
    if !(agents_fit && foods_fit) {
        return false;
    }
    for v in &mut agents[..n] {
        *v = (i32::from(*v) + d) as u8;
    }
    for f in (0..nf).filter(|&f| moves(f)) {
        foods[f] = (i32::from(foods[f]) + d) as u8;
    }
    true
}

#[inline(always)]
fn set_agent_level(params: &MutationParams, p: &mut LbfParticle, b: usize, level: i32) -> bool {
    let level = level.clamp(params.agent_levels.0, params.agent_levels.1) as u8;
    let changed = p.al[b] != level;
    p.al[b] = level;
    changed
}

#[inline(always)]
fn move_agent(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    b: usize,
    r: i32,
    c: i32,
) -> bool {
    if (r, c) == (i32::from(p.ar[b]), i32::from(p.ac[b]))
        || !agent_cell_ok(params, p, b, r, c, (shape.agents, shape.foods))
    {
        return false;
    }
    (p.ar[b], p.ac[b]) = (r as u8, c as u8);
    true
}

/// Agent `a`'s own local coordinate on `axis` (0 rows, 1 cols) reads `local`: below
/// the sight it is the absolute coordinate; at the sight or above, the agent is at least
/// the sight from the edge. When the particle disagrees, every agent and live food moves
/// along the axis by the difference (their relative positions, which the views show
/// everywhere else, stay), if every one stays on the grid and every food inside the
/// border; otherwise the agent alone moves, if the cell is free.
#[inline(always)]
fn shift_to_own_reading(
    params: &MutationParams,
    shape: ViewShape,
    p: &mut LbfParticle,
    a: usize,
    axis: usize,
    local: i32,
) -> bool {
    let s = params.sight;
    let cur = i32::from(if axis == 0 { p.ar[a] } else { p.ac[a] });
    let want = if local < 0 {
        return false;
    } else if local < s {
        local
    } else if cur < s {
        s
    } else {
        return false;
    };
    let d = want - cur;
    if d == 0 {
        return false;
    }
    if shift_frame(params, shape, p, axis, d, None, false) {
        return true;
    }
    // The others cannot all move (one would leave the grid or reach the border): the
    // agent alone, if its cell there is free.
    let (r, c) = if axis == 0 {
        (want, i32::from(p.ac[a]))
    } else {
        (i32::from(p.ar[a]), want)
    };
    move_agent(params, shape, p, a, r, c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;

    #[test]
    fn draw_weights_are_the_squared_residuals_one_by_one() {
        let mut rng = stream(3, 1);
        for len in 1..=41 {
            let reading: Vec<f32> = (0..len)
                .map(|_| 4.0 * unit(&mut rng) as f32 - 1.0)
                .collect();
            let view: Vec<f32> = (0..len).map(|i| (i % 5) as f32 - 1.0).collect();
            let mut got = view.clone();
            into_draw_weights(&mut got, &reading);
            for i in 0..len {
                let want = (view[i] - reading[i]) * (view[i] - reading[i]) + 0.05;
                assert_eq!(got[i].to_bits(), want.to_bits(), "len {len}, entry {i}");
            }
        }
    }

    #[test]
    fn the_entry_drawn_is_the_first_stored_running_sum_past_the_draw() {
        // The reference: every running sum stored, then the first above `unit * total`.
        let by_stored_sums = |w: &[f32], unit: f32| {
            let mut sums = w.to_vec();
            let mut total = 0.0f32;
            for s in &mut sums {
                total += *s;
                *s = total;
            }
            let u = unit * total;
            sums.iter().position(|&c| c > u).unwrap_or(w.len() - 1)
        };
        let mut rng = stream(4, 2);
        for len in 1..=30 {
            for _ in 0..400 {
                // Weights as proposals make them, some far larger than the rest.
                let w: Vec<f32> = (0..len)
                    .map(|_| {
                        let d = 3.0 * unit(&mut rng) as f32;
                        d * d * d * d + 0.05
                    })
                    .collect();
                for unit in [unit(&mut rng) as f32, 0.0, 0.999_999_94, 1.0] {
                    assert_eq!(
                        entry_by_weight(&w, unit),
                        by_stored_sums(&w, unit),
                        "{w:?} {unit}"
                    );
                }
            }
        }
        // By hand: weights 1, 2, 1 (sums 1, 3, 4) and draws 0.2, 0.25, 0.5, 0.75 and 1.
        let w = [1.0, 2.0, 1.0];
        let drawn: Vec<usize> = [0.2, 0.25, 0.5, 0.75, 1.0]
            .iter()
            .map(|&u| entry_by_weight(&w, u))
            .collect();
        assert_eq!(drawn, [0, 1, 1, 2, 2]);
    }

    #[test]
    fn dither_width_one_rounds_by_proximity_and_a_wider_one_spreads_by_hand() {
        use rand_xoshiro::rand_core::SeedableRng;
        let (mut a, mut b) = (
            Xoshiro256PlusPlus::seed_from_u64(7),
            Xoshiro256PlusPlus::seed_from_u64(7),
        );
        // Width 1 is the rounding by proximity, `(v + u) - 0.5`, bit for bit.
        for k in 0..2000 {
            let v = -1.3 + 0.0037 * k as f32;
            let u = unit(&mut b) as f32;
            assert_eq!(dither(v, 1.0, &mut a), (v + u - 0.5).round() as i32, "{v}");
        }
        // Width 0 is plain rounding.
        assert!((0..100).all(|_| dither(2.3, 0.0, &mut a) == 2));
        // Width 3 around 2.3 spreads uniformly over [0.8, 3.8]: 1, 2, 3 and 4 with
        // probabilities 0.7 / 3, 1 / 3, 1 / 3 and 0.3 / 3.
        let draws = 60_000;
        let mut counts = [0usize; 6];
        for _ in 0..draws {
            counts[dither(2.3, 3.0, &mut a) as usize] += 1;
        }
        let share = |n: usize| counts[n] as f64 / draws as f64;
        assert_eq!(counts[0] + counts[5], 0);
        for (n, p) in [(1, 0.7 / 3.0), (2, 1.0 / 3.0), (3, 1.0 / 3.0), (4, 0.1)] {
            assert!((share(n) - p).abs() < 0.01, "{n}: {} against {p}", share(n));
        }
    }

    #[test]
    fn own_coordinates_are_drawn_by_prior_and_reading_by_hand() {
        let mut rng = stream(7, 0);
        // 1.4 on a side of 8 at sight 2: the dither gives 1 (0.6) or 2 (0.4); a 1 is
        // kept 1 time in 6 (one cell against the six the sight stands for), so it ends
        // at 0.6 / 6 / (0.6 / 6 + 0.4) = 0.2.
        let draws = 200_000;
        let ones = (0..draws)
            .filter(|_| dither_own(1.4, 8, 2, 1.0, &mut rng) == 1)
            .count();
        let share = ones as f64 / f64::from(draws);
        assert!((share - 0.2).abs() < 0.005, "{share}");
        // At or past the sight every draw is kept: the plain dither, draw for draw.
        let (mut a, mut b) = (rng.clone(), rng.clone());
        for _ in 0..1000 {
            assert_eq!(dither_own(3.3, 8, 2, 1.0, &mut a), dither(3.3, 1.0, &mut b));
        }
    }
}
