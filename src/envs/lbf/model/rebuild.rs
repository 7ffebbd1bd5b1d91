//! The rebuild move of the guided proposal: a particle laid out again from the whole
//! joint observation, everything a view ties together moved at once.

// Entities are parallel fixed-size arrays (rows, cols, levels) indexed together.
#![allow(clippy::needless_range_loop)]

use super::super::guide;
use super::super::mutation;
use super::super::particles::LbfParticle;
use super::LbfModel;
use rand_xoshiro::Xoshiro256PlusPlus;

impl LbfModel {
    /// `base` laid out again from the current joint observation, as the start lays a
    /// prior particle out: each agent where its own reading or an earlier agent's view
    /// puts it, the food each agent sees placed relative to it, `base`'s food that no
    /// agent then sees kept, and as many of its seen ones drawn again out of every view
    /// as keep its live count. Every value read is `base`'s own where the reading is
    /// within `keep_within` of it (`base`'s relative positions, so an agent's food
    /// moves with it), the reading dithered otherwise. One proposal fixes one entry, and moving one entity breaks
    /// whatever else sees it; this moves everything a view ties together at once.
    /// `None` when an agent has no free cell, neither the one read nor `base`'s.
    /// `shape` is the model's view shape, given so that a caller specialised to a
    /// shape runs the loops on constants (inlined); `rules` are the model's mutation
    /// parameters (at any rates: only the cell and level rules are read), made once
    /// per refill by the caller.
    #[inline(always)]
    pub(super) fn rebuilt_particle(
        &self,
        rules: &mutation::MutationParams,
        shape: guide::ViewShape,
        base: &LbfParticle,
        joint_obs: &[f32],
        keep_within: f32,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<LbfParticle> {
        let (n, nf) = (shape.agents, shape.foods);
        debug_assert_eq!((n, nf), (self.shape.agents, self.shape.foods));
        let s = self.shape.sight as i32;
        let (rows, cols) = (self.shape.rows as i32, self.shape.cols as i32);
        let (len, width) = (shape.obs_len(), shape.agent_width());
        // The base's value when the reading is within `keep_within` of it, else the
        // reading dithered.
        let stick = |v: f32, base: i32, rng: &mut Xoshiro256PlusPlus| {
            if (v - base as f32).abs() < keep_within {
                base
            } else {
                guide::dither(v, rules.dither, rng)
            }
        };
        let origin = |p: &LbfParticle, a: usize| {
            let (r, c) = (i32::from(p.ar[a]), i32::from(p.ac[a]));
            (r - s.min(r), c - s.min(c))
        };
        let mut p = *base;
        for a in 0..n {
            let o = &joint_obs[a * len..(a + 1) * len];
            let e = 3 * nf;
            // An earlier agent that sees it places it (relative to that agent's view,
            // sticky to `base`'s relative position); else its own reading does.
            let seen = self.seen_at_with(rules, shape, joint_obs, &p, a, |b, axis, v| {
                let (cell, origin) = if axis == 0 {
                    (base.ar[a], origin(base, b).0)
                } else {
                    (base.ac[a], origin(base, b).1)
                };
                stick(v, i32::from(cell) - origin, rng)
            });
            let placed = seen.is_some();
            if let Some((r, c)) = seen {
                (p.ar[a], p.ac[a]) = (r, c);
            }
            if !placed {
                for (axis, side) in [(0, rows), (1, cols)] {
                    let cur = i32::from(if axis == 0 { base.ar[a] } else { base.ac[a] });
                    let local = stick(o[e + axis], cur.min(s), rng).clamp(0, side - 1);
                    let v = if local < s.min(side - 1) {
                        local
                    } else if cur >= s.min(side - 1) {
                        cur
                    } else {
                        s.min(side - 1)
                    };
                    if axis == 0 {
                        p.ar[a] = v as u8;
                    } else {
                        p.ac[a] = v as u8;
                    }
                }
            }
            if width == 3 {
                let (lo, hi) = self.agent_levels;
                p.al[a] = stick(o[e + 2], i32::from(base.al[a]), rng)
                    .clamp(i32::from(lo), i32::from(hi)) as u8;
            }
        }
        // The food: what the views show, then the base's that none shows.
        p.fl[..nf].fill(0);
        let mut next = 0;
        let mut base_view = [0.0f32; guide::MAX_VIEW];
        for a in 0..n {
            let o = &joint_obs[a * len..(a + 1) * len];
            guide::view_into(rules, shape, base, a, &mut base_view);
            let pa = origin(&p, a);
            for k in 0..nf {
                let hb = &base_view[3 * k..3 * k + 3];
                let live = hb[2] > 0.5;
                let pick = |i: usize, rng: &mut Xoshiro256PlusPlus| {
                    if live {
                        stick(o[3 * k + i], hb[i] as i32, rng)
                    } else {
                        guide::dither(o[3 * k + i], rules.dither, rng)
                    }
                };
                let level = pick(2, rng);
                if level < 1 || next >= nf {
                    continue;
                }
                let (r, c) = (pa.0 + pick(0, rng), pa.1 + pick(1, rng));
                let (lo, hi) = mutation::food_level_bounds(rules, &p, n);
                let level = level.clamp(lo, hi) as u8;
                let duplicate =
                    (0..next).any(|g| (i32::from(p.fr[g]), i32::from(p.fc[g])) == (r, c));
                if !duplicate && mutation::food_cell_ok(rules, &p, r, c, usize::MAX, (n, nf)) {
                    (p.fr[next], p.fc[next], p.fl[next]) = (r as u8, c as u8, level);
                    next += 1;
                }
            }
        }
        let live = (0..nf).filter(|&f| base.fl[f] > 0).count();
        let mut dropped = 0u32;
        for f in 0..nf {
            let (r, c) = (i32::from(base.fr[f]), i32::from(base.fc[f]));
            if base.fl[f] == 0 {
                continue;
            }
            if next < nf
                && !mutation::seen_by_any(rules, &p, r, c, n)
                && mutation::food_cell_ok(rules, &p, r, c, usize::MAX, (n, nf))
            {
                (p.fr[next], p.fc[next], p.fl[next]) = (base.fr[f], base.fc[f], base.fl[f]);
                next += 1;
            } else {
                dropped |= 1 << f;
            }
        }
        for f in (0..nf).filter(|&f| dropped >> f & 1 == 1) {
            if next >= live.min(nf) {
                break;
            }
            if let Some((r, c)) = self.unseen_food_cell(rules, &p, rng) {
                (p.fr[next], p.fc[next], p.fl[next]) = (r, c, base.fl[f]);
                next += 1;
            }
        }
        // Agents placed on food give way to it.
        for a in 0..n {
            let ok = |p: &LbfParticle| {
                mutation::agent_cell_ok(rules, p, a, p.ar[a].into(), p.ac[a].into(), (n, nf))
            };
            if !ok(&p) {
                (p.ar[a], p.ac[a]) = (base.ar[a], base.ac[a]);
                if !ok(&p) {
                    return None;
                }
            }
        }
        // Every placement above kept the cell rules, so this holds by construction
        // (`is_reachable` builds a state, and the update allocates nothing).
        debug_assert!(self.is_reachable(&p), "{p:?}");
        Some(p)
    }
}
