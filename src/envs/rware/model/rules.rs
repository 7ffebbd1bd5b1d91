//! The exact per-particle rules (rware's `step` on one particle): queue and load
//! bookkeeping, deliveries with the particle's own redraws, and the whole step the
//! motion's slow lanes, the mutation and the scalar path share.

use super::*;

impl RwareModel {
    pub(super) fn is_queued<P: ParticleFields>(&self, p: &P, s: u8) -> bool {
        (0..self.shape.queue).any(|k| p.queue(k) == s)
    }

    pub(super) fn is_carried<P: ParticleFields>(&self, p: &P, s: u8) -> bool {
        (0..self.shape.agents).any(|a| p.agent(CARRY, a) == s)
    }

    /// Shelf id standing at `cell` (scan; pickups are rare).
    pub(super) fn standing_shelf_at<P: ParticleFields>(&self, p: &P, cell: usize) -> Option<u8> {
        if !p.grid(false, cell) {
            return None;
        }
        let (x, y) = ((cell % self.width) as u8, (cell / self.width) as u8);
        let mut from = 0;
        while let Some(s) = p.first_shelf_at(x, y, from, self.shape.shelves) {
            if !self.is_carried(p, s as u8 + 1) {
                return Some(s as u8 + 1);
            }
            from = s + 1;
        }
        None
    }

    /// A new request after a delivery: the k-th shelf not in the queue, k from the particle's stream.
    pub(super) fn redraw<P: ParticleFields>(&self, p: &mut P) -> u8 {
        let (s, q) = (self.shape.shelves, self.shape.queue);
        let k = uniform_u64(splitmix(p.stream()), s - q);
        kth_unqueued(p, q, k as u64)
    }

    pub(super) fn set_queue_entry<P: ParticleFields>(&self, p: &mut P, slot: usize, new: u8) {
        let old = p.queue(slot);
        p.set_queue(slot, new);
        for (id, on) in [(old, false), (new, true)] {
            if !self.is_carried(p, id) {
                let (x, y) = p.shelf(id as usize - 1);
                p.set_grid(true, y as usize * self.width + x as usize, on);
            }
        }
    }

    /// Agent `a` picks up the standing shelf at its cell, if there is one; returns
    /// whether it did.
    pub(super) fn pick_up<P: ParticleFields>(&self, p: &mut P, a: usize, cell: usize) -> bool {
        let Some(s) = self.standing_shelf_at(p, cell) else {
            return false;
        };
        p.set_agent(CARRY, a, s);
        p.set_grid(false, cell, false);
        p.set_grid(true, cell, false);
        true
    }

    /// Agent `a` puts its shelf down at its cell (the caller checked the highway rule).
    pub(super) fn put_down<P: ParticleFields>(&self, p: &mut P, a: usize, cell: usize) {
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
    pub(super) fn toggle_load<P: ParticleFields>(
        &self,
        p: &mut P,
        a: usize,
        cell: usize,
        carry: u8,
    ) {
        if carry == 0 {
            self.pick_up(p, a, cell);
        } else if !self.is_highway(cell) {
            self.put_down(p, a, cell);
        }
    }

    /// Deliveries in goal order (rware's `step`), replacements from the particle's stream.
    pub(super) fn deliver<P: ParticleFields>(&self, p: &mut P) {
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
    pub(super) fn step_particle<P: ParticleFields>(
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

    pub(super) fn ahead(&self, c: Cell, dir: u8) -> Cell {
        match dir {
            0 => Cell::new(c.x, c.y.saturating_sub(1)),
            1 => Cell::new(c.x, (c.y + 1).min(self.height - 1)),
            2 => Cell::new(c.x.saturating_sub(1), c.y),
            _ => Cell::new((c.x + 1).min(self.width - 1), c.y),
        }
    }
}

/// The `k`-th (from 0) shelf id in 1..=S that is not among the `q` queued ids (which
/// are distinct): start at `k + 1` and step over every queued id at or below it, in
/// ascending order. O(q log q) instead of a scan of all S ids.
pub(super) fn kth_unqueued<P: ParticleFields>(p: &P, q: usize, k: u64) -> u8 {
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

/// Uniform in `0..len` from one 64-bit word (multiply-shift).
#[inline]
pub(super) fn uniform_u64(word: u64, len: usize) -> usize {
    ((u128::from(word) * len as u128) >> 64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
