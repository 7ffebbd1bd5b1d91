//! The batched motion over 32-lane chunks: targets, the loaded-agent cancellation,
//! the collision resolution and the moves and turns on `u8x32` lanes, with the exact
//! per-particle step where a lane needs it (see the parent module's docs).

use super::*;

impl RwareModel {
    /// Batched motion over 32-lane chunks (see the module docs). With `first` (the
    /// filter's twins), a particle whose step draws from its own stream (a delivery,
    /// or the exact step, which may deliver) becomes its own first: equal particles
    /// with other streams may come out different.
    pub(super) fn motion_marking(
        &self,
        batch: &mut RwareColumns,
        actions: &[RwareCommand],
        first: Option<&mut [u32]>,
    ) {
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
        shaped(self, batch, actions, first);
    }

    /// The motion kernel for `N` agents (0: the model's own count), 32 particles per
    /// chunk in byte lanes (coordinates, headings, loads and shelf ids are bytes).
    pub(super) fn motion_shaped<const N: usize>(
        &self,
        batch: &mut RwareColumns,
        actions: &[RwareCommand],
        mut first: Option<&mut [u32]>,
    ) {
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
            u8x32::splat(self.width as u8 - 1),
            u8x32::splat(self.height as u8 - 1),
        );
        let zero = u8x32::splat(0);
        let one = u8x32::splat(1);
        let mut xs = [zero; MAX_AGENTS];
        let mut ys = [zero; MAX_AGENTS];
        let mut dirs = [zero; MAX_AGENTS];
        let mut carry = [zero; MAX_AGENTS];
        let mut tx = [zero; MAX_AGENTS];
        let mut ty = [zero; MAX_AGENTS];
        let wv = i32x8::splat(self.width as i32);
        let stride_v = i32x8::splat(stride as i32);
        let lane_ids = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
        let (one32, two32) = (i32x8::splat(1), i32x8::splat(2));
        // Which half of a u64 comes first in memory.
        let high_first = i32x8::splat(i32::from(cfg!(target_endian = "big")));
        let load = |col: &[u8]| u8x32::from(*<&[u8; BYTE_LANES]>::try_from(col).unwrap());
        let still = |a: usize, tx: &[u8x32], ty: &[u8x32], xs: &[u8x32], ys: &[u8x32]| {
            tx[a].simd_eq(xs[a]) & ty[a].simd_eq(ys[a])
        };
        for base in (0..stride).step_by(BYTE_LANES) {
            let lanes = (batch.len().saturating_sub(base)).min(BYTE_LANES);
            if lanes == 0 {
                break;
            }
            // The standing grid as 32-bit halves: u64 word `w` of lane `i` is halves
            // `2 (w stride + i)` and `+ 1` (low first on little-endian targets). Re-borrowed per chunk, because
            // the exact lanes below write the batch.
            let standing = batch.standing_halves();
            let view = batch.lane_view(base);
            for a in 0..n {
                xs[a] = load(view.get(batch.agent_col(0, a)));
                ys[a] = load(view.get(batch.agent_col(1, a)));
                dirs[a] = load(view.get(batch.agent_col(2, a)));
                carry[a] = load(view.get(batch.agent_col(3, a)));
                if actions[a].action == Action::Forward {
                    // Up 0, down 1, left 2, right 3; a step off the map stays at the edge.
                    let d = dirs[a];
                    let down = ys[a].saturating_add(one).min(hmax);
                    let up = ys[a].saturating_sub(one);
                    let right = xs[a].saturating_add(one).min(wmax);
                    let left = xs[a].saturating_sub(one);
                    ty[a] = d
                        .simd_eq(one)
                        .select(down, d.simd_eq(zero).select(up, ys[a]));
                    tx[a] = d
                        .simd_eq(u8x32::splat(3))
                        .select(right, d.simd_eq(u8x32::splat(2)).select(left, xs[a]));
                } else {
                    tx[a] = xs[a];
                    ty[a] = ys[a];
                }
            }
            // Loaded-agent cancellation (rware's `step`) on the start-of-step grid: a
            // loaded mover whose target holds a standing shelf stays. One gather reads
            // eight lanes' grid words of their target cells.
            for a in 0..n {
                let loaded_mover = !carry[a].simd_eq(zero) & !still(a, &tx, &ty, &xs, &ys);
                if !loaded_mover.any() {
                    continue;
                }
                let (cx, cy, lm) = (tx[a].to_array(), ty[a].to_array(), loaded_mover.to_array());
                let mut blocked = [0u8; BYTE_LANES];
                for g in 0..BYTE_LANES / LANES {
                    let part = g * LANES..(g + 1) * LANES;
                    if lm[part.clone()].iter().all(|&m| m == 0) {
                        continue;
                    }
                    let widen = |v: &[u8; BYTE_LANES]| {
                        i32x8::from(std::array::from_fn::<i32, LANES, _>(|l| {
                            i32::from(v[g * LANES + l])
                        }))
                    };
                    let cell = widen(&cy) * wv + widen(&cx);
                    let first = i32x8::splat((base + g * LANES) as i32);
                    let word = ((cell >> 6_u32) * stride_v + first + lane_ids) * two32
                        + (((cell >> 5_u32) & one32) ^ high_first);
                    let bits = gather_words(standing, word);
                    let shift = bytemuck::cast::<i32x8, u32x8>(cell & i32x8::splat(31));
                    let on = ((bits >> shift) & u32x8::splat(1)).to_array();
                    for l in 0..LANES {
                        blocked[g * LANES + l] = lm[g * LANES + l] & (on[l] as u8).wrapping_neg();
                    }
                }
                let blocked = u8x32::from(blocked);
                tx[a] = blocked.select(xs[a], tx[a]);
                ty[a] = blocked.select(ys[a], ty[a]);
            }
            let mut slow = zero;
            if n == 2 {
                // Two agents: the collision resolution on the lanes, in the closed form of
                // `resolve_two` (tested against the resolver): a swap freezes both, a mover
                // onto a standing agent stays, a mover onto an agent that moves on follows
                // it. Only a contest for one free cell (a tie of two queues) is left to
                // the exact step.
                let (m0, m1) = (!still(0, &tx, &ty, &xs, &ys), !still(1, &tx, &ty, &xs, &ys));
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
                let none = u8x32::splat(u8::MAX);
                let mut moving = [zero; MAX_AGENTS];
                let mut next = [none; MAX_AGENTS];
                for a in 0..n {
                    moving[a] = !still(a, &tx, &ty, &xs, &ys);
                }
                for a in 0..n {
                    for b in 0..n {
                        let on = tx[a].simd_eq(xs[b]) & ty[a].simd_eq(ys[b]);
                        next[a] = on.select(u8x32::splat(b as u8), next[a]);
                    }
                    for b in a + 1..n {
                        slow |= moving[a] & moving[b] & tx[a].simd_eq(tx[b]) & ty[a].simd_eq(ty[b]);
                    }
                }
                // `table[cur]` per lane (cur = none gives `missing`).
                let pick = |table: &[u8x32], cur: u8x32, missing: u8x32| {
                    let mut v = missing;
                    for (b, t) in table.iter().enumerate().take(n) {
                        v = cur.simd_eq(u8x32::splat(b as u8)).select(*t, v);
                    }
                    v
                };
                let mut commit = [zero; MAX_AGENTS];
                for a in 0..n {
                    // A mover onto a free cell commits; only movers onto another agent's
                    // cell need the walk (and chunks without any skip it).
                    let onto_agent = moving[a] & !next[a].simd_eq(none);
                    commit[a] = moving[a] & !onto_agent;
                    if !onto_agent.any() {
                        continue;
                    }
                    let me = u8x32::splat(a as u8);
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
            // An agent that ends the move on a goal with a requested shelf delivers (after
            // the moves and toggles, as rware's `step`): those lanes take the moves here and
            // [`RwareModel::deliver`] after them. A shelf that is not requested stays
            // carried, and nothing happens.
            let mut delivers = zero;
            for a in 0..n {
                let mut on_goal = zero;
                for &(gx, gy) in &self.goal_xy {
                    on_goal |= tx[a].simd_eq(u8x32::splat(gx as u8))
                        & ty[a].simd_eq(u8x32::splat(gy as u8));
                }
                let loaded_on_goal = !carry[a].simd_eq(zero) & on_goal;
                // Rare: the queue is read only where some lane has one.
                if !loaded_on_goal.any() {
                    continue;
                }
                let mut requested = zero;
                for k in 0..self.shape.queue {
                    requested |= load(view.get(batch.queue_col(k))).simd_eq(carry[a]);
                }
                delivers |= loaded_on_goal & requested;
            }
            let delivers = delivers & !slow;
            // Lanes where some loaded agent moves (its shelf's coordinates follow).
            let mut moved_loaded = zero;
            for a in 0..n {
                moved_loaded |= !carry[a].simd_eq(zero) & !still(a, &tx, &ty, &xs, &ys);
            }
            let slow_any = slow.any();
            let keep = slow;
            let slow = slow.to_array();
            let columns = |f: usize, a: usize| batch.agent_col(f, a);
            let (cx, cy, cd) = (
                std::array::from_fn::<_, MAX_AGENTS, _>(|a| columns(0, a)),
                std::array::from_fn::<_, MAX_AGENTS, _>(|a| columns(1, a)),
                std::array::from_fn::<_, MAX_AGENTS, _>(|a| columns(2, a)),
            );
            let mut window = batch.lane_window(base);
            for a in 0..n {
                let new_dir = match actions[a].action {
                    Action::Left => turn(dirs[a], &ANTICLOCKWISE),
                    Action::Right => turn(dirs[a], &CLOCKWISE),
                    _ => dirs[a],
                };
                let nx = keep.select(xs[a], tx[a]).to_array();
                let ny = keep.select(ys[a], ty[a]).to_array();
                let nd = keep.select(dirs[a], new_dir).to_array();
                for (col, bytes) in [(cx[a], nx), (cy[a], ny), (cd[a], nd)] {
                    let to = window.get_mut(col);
                    // A whole chunk as one 32-byte store (a variable length is a call).
                    match <&mut [u8; BYTE_LANES]>::try_from(&mut *to) {
                        Ok(whole) if lanes == BYTE_LANES => *whole = bytes,
                        _ => to[..lanes].copy_from_slice(&bytes[..lanes]),
                    }
                }
            }
            // A carried shelf moves with its carrier: on the lanes (but the exact ones)
            // where some loaded agent moved, every loaded agent's shelf takes its cell.
            let carried_lanes = moved_loaded & !keep;
            // The chunk's lanes that hold particles, as bits.
            let real = u32::MAX >> (BYTE_LANES - lanes);
            if carried_lanes.any() {
                for a in 0..n {
                    let on = (carried_lanes & !carry[a].simd_eq(zero)).to_bitmask() & real;
                    let (s, x, y) = (carry[a].to_array(), tx[a].to_array(), ty[a].to_array());
                    for l in set_bits(on) {
                        batch.set_shelf_xy(base + l, s[l] as usize - 1, x[l], y[l]);
                    }
                }
            }
            let delivers_any = delivers.any();
            if !slow_any && !delivers_any && togglers.is_empty() {
                continue;
            }
            // Every lane when some agent toggles, else only the exact and delivering ones.
            let visit = if togglers.is_empty() {
                (keep | delivers).to_bitmask() & real
            } else {
                real
            };
            if let Some(first) = first.as_deref_mut() {
                for l in set_bits((keep | delivers).to_bitmask() & real) {
                    first[base + l] = (base + l) as u32;
                }
            }
            let delivers = delivers.to_array();
            let (mut lane, mut scratch) = batch.lane_with_scratch(base);
            for l in set_bits(visit) {
                lane.move_to(base + l);
                if slow[l] != 0 {
                    self.step_particle(&mut lane, actions, &mut scratch);
                    continue;
                }
                for &a in togglers {
                    let cell = lane.agent(Y, a) as usize * self.width + lane.agent(X, a) as usize;
                    let carry = lane.agent(CARRY, a);
                    self.toggle_load(&mut lane, a, cell, carry);
                }
                if delivers[l] != 0 {
                    self.deliver(&mut lane);
                }
            }
        }
    }

    pub(super) fn store_messages(&self, batch: &mut RwareColumns, actions: &[RwareCommand]) {
        let m = self.msg_bits;
        for (a, c) in actions.iter().enumerate() {
            for k in 0..m {
                batch.messages[a * m + k] = (c.message >> k & 1) as u8;
            }
        }
    }
}

pub(super) const CLOCKWISE: [u8; 4] = [3, 2, 0, 1]; // UP->RIGHT, DOWN->LEFT, LEFT->UP, RIGHT->DOWN
pub(super) const ANTICLOCKWISE: [u8; 4] = [2, 3, 1, 0]; // UP->LEFT, DOWN->RIGHT, LEFT->DOWN, RIGHT->UP

/// The indices of the set bits of `mask`, lowest first.
fn set_bits(mut mask: u32) -> impl Iterator<Item = usize> {
    std::iter::from_fn(move || {
        (mask != 0).then(|| {
            let l = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            l
        })
    })
}

pub(super) fn turn(d: u8x32, table: &[u8; 4]) -> u8x32 {
    let mut out = u8x32::splat(table[0]);
    for k in 1..4 {
        out = d
            .simd_eq(u8x32::splat(k as u8))
            .select(u8x32::splat(table[k]), out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_bits_lists_the_set_bits_lowest_first() {
        let list = |m: u32| set_bits(m).collect::<Vec<_>>();
        assert_eq!(list(0), Vec::<usize>::new());
        assert_eq!(list(0b1011), vec![0, 1, 3]);
        assert_eq!(list(1 << 31), vec![31]);
        assert_eq!(list(u32::MAX), (0..32).collect::<Vec<_>>());
    }
}
