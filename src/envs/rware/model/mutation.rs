//! The refill's mutation of one copy (docs/filter.md, Mutation): a step, an attribute
//! or a redraw, each kept to states the env can reach.

use super::*;

impl RwareModel {
    /// One mutated copy (docs/filter.md, Mutation): `fire` = [step, attribute, redraw].
    /// Returns whether anything but the particle's stream changed (`false` is exact:
    /// the refill's twins rely on it). Inlined into each refill loop, whose lane
    /// accessor it reads through: a call would keep the lane in memory.
    #[inline(always)]
    pub(super) fn mutate_one<P: ParticleFields>(
        &self,
        p: &mut P,
        fire: [bool; 3],
        rng: &mut Xoshiro256PlusPlus,
    ) -> bool {
        let sh = self.shape;
        let w = self.width;
        *p.stream() = rng.next_u64(); // a copy gets its own future redraws
        let mut changed = false;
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
                // The target is another cell: the agent's own is occupied.
                changed = true;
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
                let dir = uniform_index(rng, 4) as u8;
                changed |= p.agent(DIR, a) != dir;
                p.set_agent(DIR, a, dir);
            } else {
                let slot = uniform_index(rng, sh.queue);
                let new = self.redraw(p);
                // The new entry is a shelf the queue did not hold: a change.
                changed = true;
                self.set_queue_entry(p, slot, new);
            }
        }
        if fire[2] {
            // Toggle a load where the env would allow it.
            let a = uniform_index(rng, sh.agents);
            let (x, y) = (p.agent(X, a), p.agent(Y, a));
            let cell = y as usize * w + x as usize;
            let carry = p.agent(CARRY, a);
            // A pick-up and a put-down each change the load.
            if carry == 0 {
                changed |= self.pick_up(p, a, cell);
            } else if !self.is_highway(cell) && !p.grid(false, cell) {
                self.put_down(p, a, cell);
                changed = true;
            }
        }
        changed
    }
}
