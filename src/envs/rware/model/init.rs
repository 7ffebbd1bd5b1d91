//! The first particles: from the reset distribution (agents anywhere, shelves home,
//! a random queue) or read off a first joint observation.

use super::*;

impl RwareModel {
    pub(super) fn prior_particle(&self, rng: &mut Xoshiro256PlusPlus) -> RwareParticle {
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

    pub(super) fn random_queue(&self, p: &mut RwareParticle, rng: &mut Xoshiro256PlusPlus) {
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
    pub(super) fn observed_particle(
        &self,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) -> RwareParticle {
        let mut p = self.prior_particle(rng);
        let sh = self.shape;
        let r = self.spec.config.sensor_range as isize;
        let block = 7 + self.msg_bits;
        let decode = |v: f32, extent: usize| {
            let raw = self.decode_coordinate(v, extent);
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
}
