//! RWARE as a particle-filter [`Model`]: batched motion and fused inverse
//! observation + distance + Eq. 2 over [`RwareColumns`], mutation, and the
//! scalar reference path that does the same with the exact env.
//!
//! Motion: targets, the loaded-agent cancellation, the collision resolution (a
//! closed form for two agents, pointer following over the functional graph for
//! any other count) and the moves and turns run on `i32x8` lanes; a lane where
//! two movers share a target (the longest queue wins, ties by node order) or a
//! loaded agent may deliver takes the exact per-particle step (the same collision
//! resolver as the env), so every lane equals the env.
//! A delivered request is replaced from the particle's own SplitMix64 stream:
//! the filter cannot know the env's numpy state.
//!
//! Logits: a window cell's block of the FLATTENED observation takes one of
//! `(1 + 4n) × 3` values (which agent and heading, no / unrequested /
//! requested shelf), so its squared distance to the observed block is looked
//! up in a table built once per update; a particle then costs a few compares
//! and one lookup per window cell. The scalar path sums the same blocks in the
//! same order from the exact observation, so both agree bit for bit.

// Entities are parallel fixed-size arrays indexed together.
#![allow(clippy::needless_range_loop)]

use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::Rng;
use thiserror::Error;
use wide::{f32x8, i32x8, u32x8};

use super::collision::resolve_two;
use super::config::{RewardType, RwareSpec};
use super::env::RwareEnv;
use super::particles::{
    CARRY, DELIVERED, DIR, LANES, MAX_AGENTS, MAX_QUEUE, MAX_SHELVES, MAX_WORDS, ParticleFields,
    RwareColumns, RwareParticle, RwareShape, X, Y, bit, set_bit, splitmix,
};
use super::state::{Action, Cell, RwareState};
use crate::filter::{Kept, LogitKernel, Model, MutationRates};
use crate::rng::uniform_index;
use crate::simd::gather_words;

/// One agent's part of a joint action: the action and its message bits (bit k = bit k+1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RwareCommand {
    /// The action.
    pub action: Action,
    /// The message bits, lowest bit first.
    pub message: u64,
}

impl From<Action> for RwareCommand {
    fn from(action: Action) -> Self {
        Self { action, message: 0 }
    }
}

/// A spec the particle columns cannot hold.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum RwareModelError {
    /// Too many entities for the fixed-capacity particle record.
    #[error(
        "the RWARE particle filter supports at most {MAX_AGENTS} agents, {MAX_SHELVES} shelves, a queue of {MAX_QUEUE}, maps of {} cells and sides below 256 (got {agents} agents, {shelves} shelves, queue {queue}, {cells} cells)",
        64 * MAX_WORDS
    )]
    TooLarge {
        /// Agents.
        agents: usize,
        /// Shelves.
        shelves: usize,
        /// Queue length.
        queue: usize,
        /// Map cells.
        cells: usize,
    },
}

/// The RWARE model with batched kernels.
#[derive(Clone, Debug)]
pub struct RwareModel {
    spec: RwareSpec,
    shape: RwareShape,
    width: usize,
    height: usize,
    highway: [u64; MAX_WORDS],
    goals: Vec<usize>,
    /// The goals as (x, y), so the motion kernel splats them without a division.
    goal_xy: Vec<(i32, i32)>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    msg_bits: usize,
    side: usize,
    obs_len: usize,
    codes: usize,
}

/// The tables the logits rebuild every update from the observation: block distances
/// per (observer, window cell, cell code), and the parts of each observer's self-block
/// distance. Whoever runs the update owns it ([`Model::Scratch`]).
#[derive(Clone, Debug, Default)]
pub struct RwareScratch {
    table: Vec<f32>,
    self_table: Vec<f32>,
}

#[inline]
fn sq(v: f32) -> f32 {
    v * v
}

impl RwareModel {
    /// The model of `spec`.
    pub fn new(spec: RwareSpec) -> Result<Self, RwareModelError> {
        let l = &spec.layout;
        let c = &spec.config;
        let cells = l.width * l.height;
        let words = cells.div_ceil(64);
        if c.n_agents > MAX_AGENTS
            || l.n_shelves() > MAX_SHELVES
            || c.request_queue_size > MAX_QUEUE
            || words > MAX_WORDS
            || l.width > 255
            || l.height > 255
        {
            return Err(RwareModelError::TooLarge {
                agents: c.n_agents,
                shelves: l.n_shelves(),
                queue: c.request_queue_size,
                cells,
            });
        }
        let mut highway = [0u64; MAX_WORDS];
        for (i, &h) in l.highways.iter().enumerate() {
            set_bit(&mut highway, i, h);
        }
        let coord = |v: usize, extent: usize| {
            if c.normalised_coordinates {
                (v as f64 / (extent - 1) as f64) as f32
            } else {
                v as f32
            }
        };
        let side = 2 * c.sensor_range + 1;
        Ok(Self {
            shape: RwareShape {
                agents: c.n_agents,
                shelves: l.n_shelves(),
                queue: c.request_queue_size,
                words,
            },
            width: l.width,
            height: l.height,
            highway,
            goals: l.goals.iter().map(|g| l.index(*g)).collect(),
            goal_xy: l.goals.iter().map(|g| (g.x as i32, g.y as i32)).collect(),
            xs: (0..l.width).map(|x| coord(x, l.width)).collect(),
            ys: (0..l.height).map(|y| coord(y, l.height)).collect(),
            msg_bits: c.msg_bits,
            side,
            obs_len: spec.obs_len(),
            codes: (1 + 4 * c.n_agents) * 3,
            spec,
        })
    }

    /// The config and map.
    pub fn spec(&self) -> &RwareSpec {
        &self.spec
    }

    /// The particle shape.
    pub fn shape(&self) -> RwareShape {
        self.shape
    }

    fn is_highway(&self, cell: usize) -> bool {
        bit(&self.highway, cell)
    }

    /// Whether a particle keeps the invariants of play (agents and shelves on
    /// distinct cells, standing shelves off highways, grids in step, queue distinct).
    pub fn is_valid(&self, p: &RwareParticle) -> bool {
        let sh = &self.shape;
        let mut check = *p;
        check.rebuild_grids(sh, self.width);
        if check.standing[..sh.words] != p.standing[..sh.words]
            || check.requested[..sh.words] != p.requested[..sh.words]
        {
            return false;
        }
        let state = p.to_state(sh, self.msg_bits, &vec![0; sh.agents * self.msg_bits]);
        state.validate(&self.spec).is_ok()
    }

    fn is_queued<P: ParticleFields>(&self, p: &P, s: u8) -> bool {
        (0..self.shape.queue).any(|k| p.queue(k) == s)
    }

    fn is_carried<P: ParticleFields>(&self, p: &P, s: u8) -> bool {
        (0..self.shape.agents).any(|a| p.agent(CARRY, a) == s)
    }

    /// Shelf id standing at `cell` (scan; pickups are rare).
    fn standing_shelf_at<P: ParticleFields>(&self, p: &P, cell: usize) -> Option<u8> {
        if !p.grid(false, cell) {
            return None;
        }
        let at = ((cell % self.width) as u8, (cell / self.width) as u8);
        (0..self.shape.shelves)
            .find(|&s| p.shelf(s) == at && !self.is_carried(p, s as u8 + 1))
            .map(|s| s as u8 + 1)
    }

    /// A new request after a delivery: the k-th shelf not in the queue, k from the particle's stream.
    fn redraw<P: ParticleFields>(&self, p: &mut P) -> u8 {
        let (s, q) = (self.shape.shelves, self.shape.queue);
        let k = uniform_u64(splitmix(p.stream()), s - q);
        kth_unqueued(p, q, k as u64)
    }

    fn set_queue_entry<P: ParticleFields>(&self, p: &mut P, slot: usize, new: u8) {
        let old = p.queue(slot);
        p.set_queue(slot, new);
        for (id, on) in [(old, false), (new, true)] {
            if !self.is_carried(p, id) {
                let (x, y) = p.shelf(id as usize - 1);
                p.set_grid(true, y as usize * self.width + x as usize, on);
            }
        }
    }

    /// Agent `a` picks up the standing shelf at its cell, if there is one.
    fn pick_up<P: ParticleFields>(&self, p: &mut P, a: usize, cell: usize) {
        if let Some(s) = self.standing_shelf_at(p, cell) {
            p.set_agent(CARRY, a, s);
            p.set_grid(false, cell, false);
            p.set_grid(true, cell, false);
        }
    }

    /// Agent `a` puts its shelf down at its cell (the caller checked the highway rule).
    fn put_down<P: ParticleFields>(&self, p: &mut P, a: usize, cell: usize) {
        let carry = p.agent(CARRY, a);
        p.set_shelf(carry as usize - 1, p.agent(X, a), p.agent(Y, a));
        p.set_grid(false, cell, true);
        if self.is_queued(p, carry) {
            p.set_grid(true, cell, true);
        }
        p.set_agent(CARRY, a, 0);
        p.set_agent(DELIVERED, a, 0);
    }

    /// TOGGLE_LOAD of agent `a` at `cell` (carrying `carry`): pick up the shelf
    /// below, or put the load down off the highways.
    fn toggle_load<P: ParticleFields>(&self, p: &mut P, a: usize, cell: usize, carry: u8) {
        if carry == 0 {
            self.pick_up(p, a, cell);
        } else if !self.is_highway(cell) {
            self.put_down(p, a, cell);
        }
    }

    /// Deliveries in goal order (rware's `step`), replacements from the particle's stream.
    fn deliver<P: ParticleFields>(&self, p: &mut P) {
        let n = self.shape.agents;
        for &goal in &self.goals {
            let at_goal =
                |a: usize| p.agent(Y, a) as usize * self.width + p.agent(X, a) as usize == goal;
            let Some(a) = (0..n).find(|&a| at_goal(a)) else {
                continue;
            };
            let s = p.agent(CARRY, a);
            if s == 0 || !self.is_queued(p, s) {
                continue;
            }
            let slot = (0..self.shape.queue)
                .find(|&k| p.queue(k) == s)
                .expect("queued");
            let new = self.redraw(p);
            self.set_queue_entry(p, slot, new);
            if self.spec.config.reward_type == RewardType::TwoStage {
                p.set_agent(DELIVERED, a, 1);
            }
        }
    }

    /// The exact step of one particle (rware's `step`), as the env does it.
    fn step_particle<P: ParticleFields>(
        &self,
        p: &mut P,
        actions: &[RwareCommand],
        scratch: &mut Scratch<'_>,
    ) {
        let n = self.shape.agents;
        let w = self.width;
        let mut eff = [Action::Noop; MAX_AGENTS];
        scratch.starts.clear();
        scratch.targets.clear();
        for a in 0..n {
            eff[a] = actions[a].action;
            let start = Cell::new(p.agent(X, a) as usize, p.agent(Y, a) as usize);
            let mut target = if eff[a] == Action::Forward {
                self.ahead(start, p.agent(DIR, a))
            } else {
                start
            };
            if p.agent(CARRY, a) != 0 && target != start && p.grid(false, target.y * w + target.x) {
                eff[a] = Action::Noop;
                target = start;
            }
            scratch.starts.push(start);
            scratch.targets.push(target);
        }
        // Two agents: the closed form, unless they contest one free cell.
        let pair = match (scratch.starts.as_slice(), scratch.targets.as_slice()) {
            (&[s0, s1], &[t0, t1]) => resolve_two([s0, s1], [t0, t1]),
            _ => None,
        };
        let committed: &[bool] = match &pair {
            Some(c) => c,
            None => scratch
                .resolver
                .resolve(scratch.starts.as_slice(), scratch.targets.as_slice()),
        };
        for a in 0..n {
            if !committed[a] {
                eff[a] = Action::Noop;
            }
        }
        for a in 0..n {
            let (x, y) = (p.agent(X, a), p.agent(Y, a));
            let cell = y as usize * w + x as usize;
            let carry = p.agent(CARRY, a);
            match eff[a] {
                Action::Forward => {
                    let t = scratch.targets[a];
                    p.set_agent(X, a, t.x as u8);
                    p.set_agent(Y, a, t.y as u8);
                    if carry != 0 {
                        p.set_shelf(carry as usize - 1, t.x as u8, t.y as u8);
                    }
                }
                Action::Left => p.set_agent(DIR, a, ANTICLOCKWISE[p.agent(DIR, a) as usize]),
                Action::Right => p.set_agent(DIR, a, CLOCKWISE[p.agent(DIR, a) as usize]),
                Action::ToggleLoad => self.toggle_load(p, a, cell, carry),
                Action::Noop => {}
            }
        }
        self.deliver(p);
    }

    fn ahead(&self, c: Cell, dir: u8) -> Cell {
        match dir {
            0 => Cell::new(c.x, c.y.saturating_sub(1)),
            1 => Cell::new(c.x, (c.y + 1).min(self.height - 1)),
            2 => Cell::new(c.x.saturating_sub(1), c.y),
            _ => Cell::new((c.x + 1).min(self.width - 1), c.y),
        }
    }

    /// Batched motion over 8-lane chunks (see the module docs).
    fn motion_batched(&self, batch: &mut RwareColumns, actions: &[RwareCommand]) {
        // As for the logits: common agent counts get an unrolled copy.
        let shaped = match self.shape.agents {
            1 => Self::motion_shaped::<1>,
            2 => Self::motion_shaped::<2>,
            3 => Self::motion_shaped::<3>,
            4 => Self::motion_shaped::<4>,
            6 => Self::motion_shaped::<6>,
            8 => Self::motion_shaped::<8>,
            _ => Self::motion_shaped::<0>,
        };
        shaped(self, batch, actions);
    }

    /// The motion kernel for `N` agents (0: the model's own count).
    fn motion_shaped<const N: usize>(&self, batch: &mut RwareColumns, actions: &[RwareCommand]) {
        assert!(
            N == 0 || N == self.shape.agents,
            "kernel shape must match the model"
        );
        let n = if N > 0 { N } else { self.shape.agents };
        self.store_messages(batch, actions);
        // A toggling agent stays put, so it joins the collision pass as a standing
        // agent; on a lane without interactions its pick-up or put-down is applied
        // after the moves (it cannot deliver: shelves never stand on goals, and a
        // put-down is refused on the highways the goals lie on).
        let mut togglers = [0usize; MAX_AGENTS];
        let mut n_toggle = 0;
        for (a, c) in actions.iter().enumerate() {
            if c.action == Action::ToggleLoad {
                togglers[n_toggle] = a;
                n_toggle += 1;
            }
        }
        let togglers = &togglers[..n_toggle];
        let stride = batch.stride();
        let (wmax, hmax) = (
            i32x8::splat(self.width as i32 - 1),
            i32x8::splat(self.height as i32 - 1),
        );
        let zero = i32x8::splat(0);
        let mut xs = [zero; MAX_AGENTS];
        let mut ys = [zero; MAX_AGENTS];
        let mut dirs = [zero; MAX_AGENTS];
        let mut carry = [zero; MAX_AGENTS];
        let mut tx = [zero; MAX_AGENTS];
        let mut ty = [zero; MAX_AGENTS];
        let (one, two) = (i32x8::splat(1), i32x8::splat(2));
        let wv = i32x8::splat(self.width as i32);
        let stride_v = i32x8::splat(stride as i32);
        let lane_ids = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
        // Which half of a u64 comes first in memory.
        let high_first = i32x8::splat(i32::from(cfg!(target_endian = "big")));
        for base in (0..stride).step_by(LANES) {
            let lanes = (batch.len().saturating_sub(base)).min(LANES);
            if lanes == 0 {
                break;
            }
            let base_v = i32x8::splat(base as i32);
            // The standing grid as 32-bit halves: u64 word `w` of lane `i` is halves
            // `2 (w stride + i)` and `+ 1` (low first on little-endian targets). Re-borrowed per chunk, because
            // the exact lanes below write the batch.
            let standing = batch.standing_halves();
            for a in 0..n {
                xs[a] = load(batch.col(batch.agent_col(0, a)), base);
                ys[a] = load(batch.col(batch.agent_col(1, a)), base);
                dirs[a] = load(batch.col(batch.agent_col(2, a)), base);
                carry[a] = load(batch.col(batch.agent_col(3, a)), base);
                if actions[a].action == Action::Forward {
                    let d = dirs[a];
                    let dy = d.simd_eq(i32x8::splat(1)).select(i32x8::splat(1), zero)
                        - d.simd_eq(zero).select(i32x8::splat(1), zero);
                    let dx = d.simd_eq(i32x8::splat(3)).select(i32x8::splat(1), zero)
                        - d.simd_eq(i32x8::splat(2)).select(i32x8::splat(1), zero);
                    tx[a] = (xs[a] + dx).max(zero).min(wmax);
                    ty[a] = (ys[a] + dy).max(zero).min(hmax);
                } else {
                    tx[a] = xs[a];
                    ty[a] = ys[a];
                }
            }
            // Loaded-agent cancellation (rware's `step`) on the start-of-step grid: a
            // loaded mover whose target holds a standing shelf stays. One gather reads
            // every lane's grid word of its target cell.
            for a in 0..n {
                let loaded_mover =
                    carry[a].simd_gt(zero) & !(tx[a].simd_eq(xs[a]) & ty[a].simd_eq(ys[a]));
                if !bytemuck::cast::<i32x8, f32x8>(loaded_mover).any() {
                    continue;
                }
                let cell = ty[a] * wv + tx[a];
                let word = ((cell >> 6_u32) * stride_v + base_v + lane_ids) * two
                    + (((cell >> 5_u32) & one) ^ high_first);
                let bits = gather_words(standing, word);
                let shift = bytemuck::cast::<i32x8, u32x8>(cell & i32x8::splat(31));
                let on = bytemuck::cast::<u32x8, i32x8>((bits >> shift) & u32x8::splat(1));
                let blocked = loaded_mover & on.simd_eq(one);
                tx[a] = blocked.select(xs[a], tx[a]);
                ty[a] = blocked.select(ys[a], ty[a]);
            }
            let mut slow = i32x8::splat(0);
            if n == 2 {
                // Two agents: the collision resolution on the lanes, in the closed form of
                // `resolve_two` (tested against the resolver): a swap freezes both, a mover
                // onto a standing agent stays, a mover onto an agent that moves on follows
                // it. Only a contest for one free cell (a tie of two queues) is left to
                // the exact step.
                let moving = |a: usize| !(tx[a].simd_eq(xs[a]) & ty[a].simd_eq(ys[a]));
                let (m0, m1) = (moving(0), moving(1));
                let onto_1 = m0 & tx[0].simd_eq(xs[1]) & ty[0].simd_eq(ys[1]);
                let onto_0 = m1 & tx[1].simd_eq(xs[0]) & ty[1].simd_eq(ys[0]);
                let swap = onto_1 & onto_0;
                slow |= m0 & m1 & tx[0].simd_eq(tx[1]) & ty[0].simd_eq(ty[1]);
                for (a, frozen) in [(0, swap | (onto_1 & !m1)), (1, swap | (onto_0 & !m0))] {
                    tx[a] = frozen.select(xs[a], tx[a]);
                    ty[a] = frozen.select(ys[a], ty[a]);
                }
            } else {
                // Any other count: the functional graph on the lanes. Each agent's
                // one out-edge goes to the agent standing on its target (itself when it
                // stands still) or nowhere (a free cell); pointer following from a mover
                // ends at a free cell (its train moves), at a standing agent (blocked), or
                // back at the mover after k steps (a cycle: rotates when k >= 3, frozen
                // when k = 2); a mover that never comes back hangs off a cycle (blocked).
                // Where two movers share a target the tree branches and the longest queue
                // (with ties by node order) decides: those lanes take the exact step.
                let none = i32x8::splat(-1);
                let mut moving = [zero; MAX_AGENTS];
                let mut next = [none; MAX_AGENTS];
                for a in 0..n {
                    moving[a] = !(tx[a].simd_eq(xs[a]) & ty[a].simd_eq(ys[a]));
                }
                for a in 0..n {
                    for b in 0..n {
                        let on = tx[a].simd_eq(xs[b]) & ty[a].simd_eq(ys[b]);
                        next[a] = on.select(i32x8::splat(b as i32), next[a]);
                    }
                    for b in a + 1..n {
                        slow |= moving[a] & moving[b] & tx[a].simd_eq(tx[b]) & ty[a].simd_eq(ty[b]);
                    }
                }
                // `table[cur]` per lane (cur = -1 gives `missing`).
                let pick = |table: &[i32x8], cur: i32x8, missing: i32x8| {
                    let mut v = missing;
                    for (b, t) in table.iter().enumerate().take(n) {
                        v = cur.simd_eq(i32x8::splat(b as i32)).select(*t, v);
                    }
                    v
                };
                let mut commit = [zero; MAX_AGENTS];
                for a in 0..n {
                    // A mover onto a free cell commits; only movers onto another agent's
                    // cell need the walk (and chunks without any skip it).
                    let onto_agent = moving[a] & !next[a].simd_eq(none);
                    commit[a] = moving[a] & !onto_agent;
                    if !bytemuck::cast::<i32x8, f32x8>(onto_agent).any() {
                        continue;
                    }
                    let me = i32x8::splat(a as i32);
                    let (mut cur, mut done) = (next[a], !onto_agent);
                    for k in 1..=n {
                        // (A walk that reaches a standing agent stays on it, its own
                        // successor, and so never counts as free or home: blocked.)
                        let free = cur.simd_eq(none) & !done;
                        let home = cur.simd_eq(me) & !done;
                        let rotates = if k >= 3 { home } else { zero };
                        commit[a] |= free | rotates;
                        done |= free | home;
                        cur = pick(&next, cur, none);
                    }
                }
                for a in 0..n {
                    let frozen = moving[a] & !commit[a];
                    tx[a] = frozen.select(xs[a], tx[a]);
                    ty[a] = frozen.select(ys[a], ty[a]);
                }
            }
            // A loaded agent that ends the move on a goal may deliver: exact step.
            for a in 0..n {
                let loaded = carry[a].simd_gt(zero);
                for &(gx, gy) in &self.goal_xy {
                    slow |=
                        loaded & tx[a].simd_eq(i32x8::splat(gx)) & ty[a].simd_eq(i32x8::splat(gy));
                }
            }
            // Lanes where some loaded agent moves (its shelf's coordinates follow).
            let mut moved_loaded = i32x8::splat(0);
            for a in 0..n {
                moved_loaded |=
                    carry[a].simd_gt(zero) & !(tx[a].simd_eq(xs[a]) & ty[a].simd_eq(ys[a]));
            }
            // Whether any lane of the chunk needs per-lane work after the stores.
            let lane_work =
                bytemuck::cast::<i32x8, f32x8>(slow | moved_loaded).any() || !togglers.is_empty();
            let slow = slow.to_array();
            let carried_moves = moved_loaded.to_array().map(|v| v != 0);
            for a in 0..n {
                let new_dir = match actions[a].action {
                    Action::Left => turn(dirs[a], &ANTICLOCKWISE),
                    Action::Right => turn(dirs[a], &CLOCKWISE),
                    _ => dirs[a],
                };
                let keep = i32x8::from(slow);
                let nx = keep.select(xs[a], tx[a]).to_array();
                let ny = keep.select(ys[a], ty[a]).to_array();
                let nd = keep.select(dirs[a], new_dir).to_array();
                let (cx, cy, cd) = (
                    batch.agent_col(0, a),
                    batch.agent_col(1, a),
                    batch.agent_col(2, a),
                );
                for (col, v) in [(cx, nx), (cy, ny), (cd, nd)] {
                    let bytes = v.map(|x| x as u8);
                    batch.col_mut(col)[base..base + lanes].copy_from_slice(&bytes[..lanes]);
                }
            }
            if !lane_work {
                continue;
            }
            for l in 0..lanes {
                if slow[l] != 0 {
                    let (mut lane, mut scratch) = batch.lane_with_scratch(base + l);
                    self.step_particle(&mut lane, actions, &mut scratch);
                    continue;
                }
                if !carried_moves[l] && togglers.is_empty() {
                    continue;
                }
                let mut lane = batch.lane(base + l);
                if carried_moves[l] {
                    // A carried shelf moves with its carrier.
                    for a in 0..n {
                        let s = lane.agent(CARRY, a);
                        if s != 0 {
                            let (x, y) = (lane.agent(X, a), lane.agent(Y, a));
                            lane.set_shelf(s as usize - 1, x, y);
                        }
                    }
                }
                for &a in togglers {
                    let cell = lane.agent(Y, a) as usize * self.width + lane.agent(X, a) as usize;
                    let carry = lane.agent(CARRY, a);
                    self.toggle_load(&mut lane, a, cell, carry);
                }
            }
        }
    }

    fn store_messages(&self, batch: &mut RwareColumns, actions: &[RwareCommand]) {
        let m = self.msg_bits;
        for (a, c) in actions.iter().enumerate() {
            for k in 0..m {
                batch.messages[a * m + k] = (c.message >> k & 1) as u8;
            }
        }
    }

    /// The distance table for a joint observation: per observer j, window cell k and
    /// cell code, the squared distance of that block (entries summed in order).
    fn fill_table(&self, joint_obs: &[f32], messages: &[u8], table: &mut Vec<f32>) {
        let n = self.shape.agents;
        let cells = self.side * self.side;
        let m = self.msg_bits;
        let block = 7 + m;
        table.clear();
        table.resize(n * cells * self.codes, 0.0);
        let mut h = [0.0f32; 7 + 64];
        for j in 0..n {
            let obs = &joint_obs[j * self.obs_len..(j + 1) * self.obs_len];
            for k in 0..cells {
                let o = &obs[8 + k * block..8 + (k + 1) * block];
                for code in 0..self.codes {
                    let (agent_code, shelf_code) = (code / 3, code % 3);
                    h[..block].fill(0.0);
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
                    if shelf_code > 0 {
                        h[5 + m] = 1.0;
                        h[6 + m] = f32::from(u8::from(shelf_code == 2));
                    }
                    let mut acc = 0.0f32;
                    for e in 0..block {
                        acc += sq(h[e] - o[e]);
                    }
                    table[(j * cells + k) * self.codes + code] = acc;
                }
            }
        }
    }

    /// Parts of observer j's self-block distance, per value: x (W), y (H),
    /// carrying (2), direction (4, each `((d0 + d1) + d2) + d3`), highway (2).
    /// The kernel adds them as `(((x + y) + carrying) + dir) + highway`.
    fn fill_self_table(&self, joint_obs: &[f32], out: &mut Vec<f32>) {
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

    fn logits_batched(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        // Common shapes get their own copy of the kernel, with the agent and window
        // loops unrolled; 0 means "read it at run time".
        let shaped = match (self.shape.agents, self.spec.config.sensor_range) {
            (1, 1) => Self::logits_shaped::<1, 1>,
            (2, 1) => Self::logits_shaped::<2, 1>,
            (3, 1) => Self::logits_shaped::<3, 1>,
            (4, 1) => Self::logits_shaped::<4, 1>,
            (6, 1) => Self::logits_shaped::<6, 1>,
            (8, 1) => Self::logits_shaped::<8, 1>,
            (2, 2) => Self::logits_shaped::<2, 2>,
            _ => Self::logits_shaped::<0, 0>,
        };
        shaped(self, kernel, batch, joint_obs, out, scratch);
    }

    /// The logits kernel for `N` agents and sensor range `R` (0: the model's own).
    fn logits_shaped<const N: usize, const R: usize>(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        out: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        {
            let RwareScratch { table, self_table } = scratch;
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
            let mut hw32 = [0u32; 2 * MAX_WORDS * LANES];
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
            let mut sw = [0u32; 2 * MAX_WORDS * LANES];
            let mut rw = [0u32; 2 * MAX_WORDS * LANES];
            let queue_base = 5 * n;
            let gather = gather_lanes;
            let lane_ids = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
            // Bit `cell` (lanes) of a lane-major grid of `words32` words.
            let bit_of = |grid: &[u32], cell: i32x8| {
                let word = gather_words(
                    &grid[..words32 * LANES],
                    (cell >> 5_u32 << 3_u32) + lane_ids,
                );
                let shift = bytemuck::cast::<i32x8, u32x8>(cell & i32x8::splat(31));
                bytemuck::cast::<u32x8, i32x8>((word >> shift) & ones_u)
            };
            for base in (0..batch.len()).step_by(LANES) {
                let lanes = (batch.len() - base).min(LANES);
                for a in 0..n {
                    ax[a] = load(batch.col(batch.agent_col(X, a)), base);
                    ay[a] = load(batch.col(batch.agent_col(Y, a)), base);
                    ad[a] = load(batch.col(batch.agent_col(DIR, a)), base);
                    let carry = load(batch.col(batch.agent_col(CARRY, a)), base);
                    let mut queued = zero;
                    for k in 0..sh.queue {
                        queued |= load(batch.col(queue_base + k), base).simd_eq(carry);
                    }
                    // Shelf part of the carrier's cell: 0 none, 1 unrequested, 2 requested.
                    carried[a] = carry.simd_gt(zero).select(one + (queued & one), zero);
                }
                for word in 0..sh.words {
                    let (s8, r8) = (
                        batch.standing_lanes(word, base),
                        batch.requested_lanes(word, base),
                    );
                    let (lo, hi) = (2 * word * LANES, (2 * word + 1) * LANES);
                    for l in 0..LANES {
                        sw[lo + l] = s8[l] as u32;
                        sw[hi + l] = (s8[l] >> 32) as u32;
                        rw[lo + l] = r8[l] as u32;
                        rw[hi + l] = (r8[l] >> 32) as u32;
                    }
                }
                // Per agent: is it loaded, and its cell code without the shelf part.
                let (mut loaded, mut agent_base) = ([zero; MAX_AGENTS], [zero; MAX_AGENTS]);
                for b in 0..n {
                    loaded[b] = carried[b].simd_gt(zero);
                    agent_base[b] = (i32x8::splat(1 + 4 * b as i32) + ad[b]) * i32x8::splat(3);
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
                    let tab = &table[j * cells * codes..(j + 1) * cells * codes];
                    let mut k = 0usize;
                    let side = 2 * r + 1;
                    for dy in 0..side {
                        let cy = y + i32x8::splat(dy - r);
                        let row_in = cy.simd_ge(zero) & cy.simd_lt(hv);
                        let row_start = cy * wv;
                        for dx in 0..side {
                            let cx = x + i32x8::splat(dx - r);
                            let inmap = row_in & cx.simd_ge(zero) & cx.simd_lt(wv);
                            let cell = (row_start + cx) & inmap;
                            let standing = bit_of(&sw, cell);
                            let shelf = standing + (standing & bit_of(&rw, cell));
                            let mut code = shelf;
                            for b in 0..n {
                                let here = ax[b].simd_eq(cx) & ay[b].simd_eq(cy);
                                let own_shelf = loaded[b].select(carried[b], shelf);
                                code = here.select(agent_base[b] + own_shelf, code);
                            }
                            code &= inmap;
                            dist += gather(&tab[k * codes..(k + 1) * codes], code);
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
                out[base..base + lanes].copy_from_slice(&acc.to_array()[..lanes]);
            }
        }
    }

    fn prior_particle(&self, rng: &mut Xoshiro256PlusPlus) -> RwareParticle {
        let mut p = RwareParticle::default();
        let sh = self.shape;
        let cells = self.width * self.height;
        for a in 0..sh.agents {
            loop {
                let c = uniform_index(rng, cells);
                let (x, y) = ((c % self.width) as u8, (c / self.width) as u8);
                if !(0..a).any(|b| p.x[b] == x && p.y[b] == y) {
                    p.x[a] = x;
                    p.y[a] = y;
                    break;
                }
            }
            p.dir[a] = uniform_index(rng, 4) as u8;
        }
        for (s, home) in self.spec.layout.shelf_home.iter().enumerate() {
            p.sx[s] = home.x as u8;
            p.sy[s] = home.y as u8;
        }
        self.random_queue(&mut p, rng);
        p.rng = rng.next_u64();
        p.rebuild_grids(&sh, self.width);
        p
    }

    fn random_queue(&self, p: &mut RwareParticle, rng: &mut Xoshiro256PlusPlus) {
        for k in 0..self.shape.queue {
            loop {
                let s = uniform_index(rng, self.shape.shelves) as u8 + 1;
                if !p.queue[..k].contains(&s) {
                    p.queue[k] = s;
                    break;
                }
            }
        }
    }

    /// A particle read off a first joint observation: each agent's own block gives
    /// its cell, heading and load; requested shelves seen in the windows start the queue.
    fn observed_particle(&self, joint_obs: &[f32], rng: &mut Xoshiro256PlusPlus) -> RwareParticle {
        let mut p = self.prior_particle(rng);
        let sh = self.shape;
        let r = self.spec.config.sensor_range as isize;
        let block = 7 + self.msg_bits;
        let decode = |v: f32, extent: usize| {
            let raw = if self.spec.config.normalised_coordinates {
                v * (extent - 1) as f32
            } else {
                v
            };
            raw.round().clamp(0.0, (extent - 1) as f32) as u8
        };
        let mut seen_requests = [0u8; MAX_QUEUE];
        let mut nseen = 0;
        for a in 0..sh.agents {
            let o = &joint_obs[a * self.obs_len..(a + 1) * self.obs_len];
            // The decoded cell if no earlier agent took it, else the prior's cell if
            // free, else a random free one: agents must stay on distinct cells.
            let taken =
                |p: &RwareParticle, x: u8, y: u8| (0..a).any(|b| p.x[b] == x && p.y[b] == y);
            let (x, y) = (decode(o[0], self.width), decode(o[1], self.height));
            if !taken(&p, x, y) {
                p.x[a] = x;
                p.y[a] = y;
            } else if taken(&p, p.x[a], p.y[a]) {
                loop {
                    let c = uniform_index(rng, self.width * self.height);
                    let (x, y) = ((c % self.width) as u8, (c / self.width) as u8);
                    if !taken(&p, x, y) {
                        p.x[a] = x;
                        p.y[a] = y;
                        break;
                    }
                }
            }
            p.dir[a] = (0..4)
                .max_by(|&i, &j| o[3 + i].total_cmp(&o[3 + j]))
                .unwrap_or(0) as u8;
            let mut k = 0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let (cx, cy) = (p.x[a] as isize + dx, p.y[a] as isize + dy);
                    let b = &o[8 + k * block..8 + (k + 1) * block];
                    k += 1;
                    if cx < 0 || cy < 0 || cx >= self.width as isize || cy >= self.height as isize {
                        continue;
                    }
                    if b[5 + self.msg_bits] > 0.5 && b[6 + self.msg_bits] > 0.5 {
                        let home = Cell::new(cx as usize, cy as usize);
                        if let Some(s) = self.spec.layout.shelf_home.iter().position(|&h| h == home)
                        {
                            let id = s as u8 + 1;
                            if nseen < sh.queue && !seen_requests[..nseen].contains(&id) {
                                seen_requests[nseen] = id;
                                nseen += 1;
                            }
                        }
                    }
                }
            }
        }
        // Seen requests first, then random distinct shelves.
        let mut k = 0;
        for &id in &seen_requests[..nseen] {
            p.queue[k] = id;
            k += 1;
        }
        while k < sh.queue {
            let s = uniform_index(rng, sh.shelves) as u8 + 1;
            if !p.queue[..k].contains(&s) {
                p.queue[k] = s;
                k += 1;
            }
        }
        p.rebuild_grids(&sh, self.width);
        p
    }

    /// One mutated copy (docs/filter.md, Mutation): `fire` = [step, attribute, redraw].
    fn mutate_one<P: ParticleFields>(
        &self,
        p: &mut P,
        fire: [bool; 3],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        let sh = self.shape;
        let w = self.width;
        *p.stream() = rng.next_u64(); // a copy gets its own future redraws
        if fire[0] {
            // Move an agent one cell, onto a free cell it may enter.
            let a = uniform_index(rng, sh.agents);
            let dir = uniform_index(rng, 4) as u8;
            let here = Cell::new(p.agent(X, a) as usize, p.agent(Y, a) as usize);
            let t = self.ahead(here, dir);
            let (tx, ty) = (t.x as u8, t.y as u8);
            let occupied = (0..sh.agents).any(|b| p.agent(X, b) == tx && p.agent(Y, b) == ty);
            let carry = p.agent(CARRY, a);
            let blocked = carry != 0 && p.grid(false, t.y * w + t.x);
            if !occupied && !blocked {
                p.set_agent(X, a, tx);
                p.set_agent(Y, a, ty);
                if carry != 0 {
                    p.set_shelf(carry as usize - 1, tx, ty);
                }
            }
        }
        if fire[1] {
            if rng.next_u64() & 1 == 0 || sh.queue == 0 || sh.shelves <= sh.queue {
                let a = uniform_index(rng, sh.agents);
                p.set_agent(DIR, a, uniform_index(rng, 4) as u8);
            } else {
                let slot = uniform_index(rng, sh.queue);
                let new = self.redraw(p);
                self.set_queue_entry(p, slot, new);
            }
        }
        if fire[2] {
            // Toggle a load where the env would allow it.
            let a = uniform_index(rng, sh.agents);
            let (x, y) = (p.agent(X, a), p.agent(Y, a));
            let cell = y as usize * w + x as usize;
            let carry = p.agent(CARRY, a);
            if carry == 0 {
                self.pick_up(p, a, cell);
            } else if !self.is_highway(cell) && !p.grid(false, cell) {
                self.put_down(p, a, cell);
            }
        }
    }
}

pub(super) use super::particles::Scratch;

/// The `k`-th (from 0) shelf id in 1..=S that is not among the `q` queued ids (which
/// are distinct): start at `k + 1` and step over every queued id at or below it, in
/// ascending order. O(q log q) instead of a scan of all S ids.
fn kth_unqueued<P: ParticleFields>(p: &P, q: usize, k: u64) -> u8 {
    let mut queued = [0u8; MAX_QUEUE];
    for (slot, v) in queued[..q].iter_mut().enumerate() {
        *v = p.queue(slot);
    }
    queued[..q].sort_unstable();
    let mut id = k + 1;
    for &taken in &queued[..q] {
        if u64::from(taken) <= id {
            id += 1;
        }
    }
    id as u8
}

const CLOCKWISE: [u8; 4] = [3, 2, 0, 1]; // UP->RIGHT, DOWN->LEFT, LEFT->UP, RIGHT->DOWN
const ANTICLOCKWISE: [u8; 4] = [2, 3, 1, 0]; // UP->LEFT, DOWN->RIGHT, LEFT->DOWN, RIGHT->UP

/// `tab[idx[l]]` for the 8 lanes. Indices are clamped into `tab` (two vector ops), so
/// a bad index can never read out of bounds; debug builds panic on one. The kernels'
/// indices are in range by construction, and the lane-by-lane tests against the
/// scalar path would see a clamped read as a wrong logit.
#[inline]
fn gather_lanes(tab: &[f32], idx: i32x8) -> f32x8 {
    // The same 32-bit gather: an f32 is read as its bits.
    bytemuck::cast::<u32x8, f32x8>(gather_words(bytemuck::cast_slice(tab), idx))
}

/// `select` between two splatted floats on an `i32x8` mask.
trait SelectF32 {
    fn select_f32(self, if_true: f32, if_false: f32) -> f32x8;
}

impl SelectF32 for i32x8 {
    #[inline]
    fn select_f32(self, if_true: f32, if_false: f32) -> f32x8 {
        bytemuck::cast::<i32x8, f32x8>(self).select(f32x8::splat(if_true), f32x8::splat(if_false))
    }
}

fn turn(d: i32x8, table: &[u8; 4]) -> i32x8 {
    let mut out = i32x8::splat(i32::from(table[0]));
    for k in 1..4 {
        out = d
            .simd_eq(i32x8::splat(k as i32))
            .select(i32x8::splat(i32::from(table[k])), out);
    }
    out
}

#[inline]
fn load(col: &[u8], base: usize) -> i32x8 {
    let mut v = [0i32; LANES];
    for (slot, &b) in v.iter_mut().zip(&col[base..base + LANES]) {
        *slot = i32::from(b);
    }
    i32x8::from(v)
}

/// Uniform in `0..len` from one 64-bit word (multiply-shift).
#[inline]
fn uniform_u64(word: u64, len: usize) -> usize {
    ((u128::from(word) * len as u128) >> 64) as usize
}

impl Model for RwareModel {
    type Batch = RwareColumns;
    type Action = RwareCommand;
    type State = RwareState;
    type Scratch = RwareScratch;

    fn n_agents(&self) -> usize {
        self.shape.agents
    }

    fn obs_len(&self) -> usize {
        self.obs_len
    }

    fn new_scratch(&self) -> RwareScratch {
        let n = self.shape.agents;
        RwareScratch {
            table: vec![0.0; n * self.side * self.side * self.codes],
            self_table: vec![0.0; n * (self.width + self.height + 8)],
        }
    }

    fn new_batch(&self, particles: usize) -> RwareColumns {
        RwareColumns::new(
            particles,
            self.shape,
            self.msg_bits,
            self.width,
            self.height,
        )
    }

    fn sample_prior(&self, batch: &mut RwareColumns, rng: &mut Xoshiro256PlusPlus) {
        for i in 0..batch.len() {
            let p = self.prior_particle(rng);
            batch.set(i, &p);
        }
    }

    fn sample_from_observation(
        &self,
        batch: &mut RwareColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        for i in 0..batch.len() {
            let mut p = self.observed_particle(joint_obs, rng);
            // Half the particles are perturbed, so a misread cell or heading can be recovered.
            if i % 2 == 1 {
                self.mutate_one(&mut p, [true, true, false], rng);
            }
            batch.set(i, &p);
        }
    }

    fn motion(&self, batch: &mut RwareColumns, joint_action: &[RwareCommand]) {
        self.motion_batched(batch, joint_action);
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        scratch: &mut RwareScratch,
    ) {
        self.logits_batched(kernel, batch, joint_obs, logits, scratch);
    }

    fn compact(&self, batch: &mut RwareColumns, kept: &Kept<'_>) {
        batch.copy_within(kept.indices, 0);
    }

    fn refill(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        batch.copy_within(sources, at);
        // One draw decides the kinds: three 16-bit uniforms against the rates.
        let threshold = |rate: f32| (f64::from(rate) * 65536.0) as u64;
        let t = [
            threshold(rates.step),
            threshold(rates.attribute),
            threshold(rates.redraw),
        ];
        for to in at..at + sources.len() {
            let bits = rng.next_u64();
            let fire = [
                (bits & 0xFFFF) < t[0],
                ((bits >> 16) & 0xFFFF) < t[1],
                ((bits >> 32) & 0xFFFF) < t[2],
            ];
            self.mutate_one(&mut batch.lane(to), fire, rng);
        }
    }

    fn gather(&self, src: &RwareColumns, indices: &[u32], dst: &mut RwareColumns) {
        dst.gather_from(src, indices);
    }

    fn state(&self, batch: &RwareColumns, i: usize) -> RwareState {
        batch
            .get(i)
            .to_state(&self.shape, self.msg_bits, &batch.messages)
    }

    fn key(&self, batch: &RwareColumns, i: usize, out: &mut Vec<u8>) {
        let p = batch.get(i);
        let sh = self.shape;
        for a in 0..sh.agents {
            out.extend_from_slice(&[p.x[a], p.y[a], p.dir[a], p.carry[a], p.delivered[a]]);
        }
        for s in 0..sh.shelves {
            if p.carry[..sh.agents].contains(&(s as u8 + 1)) {
                out.extend_from_slice(&[u8::MAX, u8::MAX]);
            } else {
                out.extend_from_slice(&[p.sx[s], p.sy[s]]);
            }
        }
        out.extend_from_slice(&p.queue[..sh.queue]);
    }

    fn bytes_per_particle(&self) -> usize {
        5 * self.shape.agents
            + 2 * self.shape.shelves
            + self.shape.queue
            + 8 * (2 * self.shape.words + 1)
    }
}

/// The scalar reference path: the same update, particle by particle, with the
/// exact env's `step` and FLATTENED observation. Slow on purpose.
#[derive(Clone, Debug)]
pub struct RwareScalarModel {
    inner: RwareModel,
}

impl RwareScalarModel {
    /// The scalar model of `spec`.
    pub fn new(spec: RwareSpec) -> Result<Self, RwareModelError> {
        Ok(Self {
            inner: RwareModel::new(spec)?,
        })
    }

    /// The batched model it shadows.
    pub fn inner(&self) -> &RwareModel {
        &self.inner
    }

    /// Squared distances of the exact observation of `env` to `joint_obs`, grouped
    /// as the batched kernel groups them (self block, then window blocks in order).
    pub fn distances(&self, env: &RwareEnv, joint_obs: &[f32], obs: &mut [f32], out: &mut [f32]) {
        let m = &self.inner;
        let block = 7 + m.msg_bits;
        for j in 0..m.shape.agents {
            env.observe_into(j, obs);
            let o = &joint_obs[j * m.obs_len..(j + 1) * m.obs_len];
            let mut dirpart = 0.0f32;
            for k in 0..4 {
                dirpart += sq(obs[3 + k] - o[3 + k]);
            }
            let mut dist = sq(obs[0] - o[0])
                + sq(obs[1] - o[1])
                + sq(obs[2] - o[2])
                + dirpart
                + sq(obs[7] - o[7]);
            for k in 0..m.side * m.side {
                let at = 8 + k * block;
                let mut acc = 0.0f32;
                for e in 0..block {
                    acc += sq(obs[at + e] - o[at + e]);
                }
                dist += acc;
            }
            out[j] = dist;
        }
    }
}

impl Model for RwareScalarModel {
    type Batch = RwareColumns;
    type Action = RwareCommand;
    type State = RwareState;
    type Scratch = ();

    fn n_agents(&self) -> usize {
        self.inner.n_agents()
    }
    fn obs_len(&self) -> usize {
        self.inner.obs_len()
    }
    fn new_batch(&self, particles: usize) -> RwareColumns {
        self.inner.new_batch(particles)
    }
    fn sample_prior(&self, batch: &mut RwareColumns, rng: &mut Xoshiro256PlusPlus) {
        self.inner.sample_prior(batch, rng)
    }
    fn sample_from_observation(
        &self,
        batch: &mut RwareColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.sample_from_observation(batch, joint_obs, rng)
    }

    fn motion(&self, batch: &mut RwareColumns, joint_action: &[RwareCommand]) {
        let m = &self.inner;
        m.store_messages(batch, joint_action);
        let mut env = RwareEnv::new(m.spec.clone(), 0);
        let actions: Vec<Action> = joint_action.iter().map(|c| c.action).collect();
        let bits: Vec<u8> = batch.messages.clone();
        for i in 0..batch.len() {
            let p = batch.get(i);
            let state = p.to_state(&m.shape, m.msg_bits, &batch.messages);
            let mut stream = p.rng;
            let mut redraw = |count: usize| uniform_u64(splitmix(&mut stream), count);
            if env.set_state(&state).is_err()
                || env.step_with_redraw(&actions, &bits, &mut redraw).is_err()
            {
                continue; // particles keep the invariants, so this does not happen
            }
            let q = RwareParticle::from_state(&env.state(), &m.shape, m.width, stream);
            batch.set(i, &q);
        }
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        let m = &self.inner;
        let mut env = RwareEnv::new(m.spec.clone(), 0);
        let mut obs = vec![0.0f32; m.obs_len];
        let mut d = vec![0.0f32; m.shape.agents];
        for (i, out) in logits.iter_mut().enumerate().take(batch.len()) {
            let state = m.state(batch, i);
            if env.set_state(&state).is_err() {
                *out = 0.0;
                continue;
            }
            self.distances(&env, joint_obs, &mut obs, &mut d);
            *out = match kernel {
                LogitKernel::Paper => d.iter().map(|&v| 1.0 / (1.0 + v).sqrt()).sum(),
                // 0.0 starts the sum, as the lanes' does.
                LogitKernel::NegSquaredDistance => d.iter().fold(0.0, |acc, &v| acc - v),
            };
        }
    }

    fn compact(&self, batch: &mut RwareColumns, kept: &Kept<'_>) {
        self.inner.compact(batch, kept)
    }
    fn refill(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.refill(batch, sources, at, rates, rng)
    }
    fn gather(&self, src: &RwareColumns, indices: &[u32], dst: &mut RwareColumns) {
        self.inner.gather(src, indices, dst)
    }
    fn state(&self, batch: &RwareColumns, i: usize) -> RwareState {
        self.inner.state(batch, i)
    }
    fn key(&self, batch: &RwareColumns, i: usize, out: &mut Vec<u8>) {
        self.inner.key(batch, i, out)
    }
    fn bytes_per_particle(&self) -> usize {
        self.inner.bytes_per_particle()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether debug assertions are on (a bad index panics then).
    const DEBUG: bool = cfg!(debug_assertions);

    /// The k-th free shelf id equals a scan of all ids, on random queues.
    #[test]
    fn kth_unqueued_equals_a_scan() {
        let mut rng = crate::rng::stream(4, 4);
        for _ in 0..2000 {
            let shelves = 2 + uniform_index(&mut rng, 60);
            let q = uniform_index(&mut rng, shelves.min(MAX_QUEUE));
            let mut p = RwareParticle::default();
            let mut k = 0;
            while k < q {
                let id = 1 + uniform_index(&mut rng, shelves) as u8;
                if !p.queue[..k].contains(&id) {
                    p.queue[k] = id;
                    k += 1;
                }
            }
            let free: Vec<u8> = (1..=shelves as u8)
                .filter(|id| !p.queue[..q].contains(id))
                .collect();
            for (k, &want) in free.iter().enumerate() {
                assert_eq!(
                    kth_unqueued(&p, q, k as u64),
                    want,
                    "{:?} k {k}",
                    &p.queue[..q]
                );
            }
        }
    }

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
