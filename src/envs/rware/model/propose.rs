//! The guided proposal on RWARE (docs/filter.md, Variants): one cell of one agent's
//! window, or the agent's own block, drawn by how far the particle is from the reading
//! there, is made to agree with it. What the particles lose is mostly where shelves were
//! put down and which ones are requested, and at high noise the robots' poses; a blind
//! mutation rarely finds those again.

use super::*;
use crate::filter::noise::unit;

/// The draw weight every window cell (and the own block) gets on top of its squared
/// distance, so that a particle that already agrees everywhere still moves now and then.
const FLOOR: f32 = 0.05;

/// A noisy 0/1 feature read as 1 with probability `clamp(v, 0, 1)` (dithered rounding).
fn dither_bit(v: f32, rng: &mut Xoshiro256PlusPlus) -> bool {
    (v + unit(rng) as f32 - 0.5).round() >= 1.0
}

impl RwareModel {
    /// One proposal on particle `p` from the joint observation; whether it changed `p`.
    /// The agent's own block (cell, heading, load) is drawn alongside its window cells.
    /// Every change keeps the particle a state rware can reach: agents on distinct cells,
    /// standing shelves off highways, off each other and off loaded robots, and the queue
    /// distinct. A window cell's proposal changes nothing that any agent sees but that
    /// cell, so on a clean reading a proposal never takes a view further from it.
    pub(super) fn propose_one<P: ParticleFields>(
        &self,
        p: &mut P,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) -> bool {
        let a = uniform_index(rng, self.shape.agents);
        let o = &joint_obs[a * self.obs_len..(a + 1) * self.obs_len];
        let view = WindowView::read(self, p, a);
        // The draw weights kept for windows up to 9 x 9 (sensor range 4); larger ones
        // (ranges go up to 64) take a second pass instead of a buffer of their size.
        let cells = self.side * self.side;
        let mut kept = [0.0f32; 81];
        let total = if cells <= kept.len() {
            view.distances_into(self, o, &mut kept)
        } else {
            (0..cells).fold(0.0f32, |sum, k| sum + view.distance(self, o, k))
        };
        // The agent's own block last: its cell, heading and load.
        let own = view.own_distances(self, o, a);
        let u = unit(rng) as f32 * (total + own.iter().sum::<f32>() + FLOOR);
        if u >= total {
            return self.propose_own(p, &view, o, a, own, u - total, rng);
        }
        let mut sum = 0.0f32;
        let Some(k) = (0..cells).find(|&k| {
            sum += kept
                .get(k)
                .copied()
                .unwrap_or_else(|| view.distance(self, o, k));
            sum > u
        }) else {
            return false;
        };
        let Some((x, y)) = view.cell(self, k) else {
            return false;
        };
        let entry = &o[SELF_FEATURES + k * self.block()..][..self.block()];
        let has_shelf = dither_bit(entry[5 + self.msg_bits], rng);
        let requested = dither_bit(entry[6 + self.msg_bits], rng);
        let cell = y * self.width + x;
        let standing = self.standing_shelf_at(p, cell);
        let carried = self.loaded_agent_at(p, x, y).map(|b| p.agent(CARRY, b));
        match (has_shelf, standing.or(carried)) {
            (true, Some(s)) => self.set_requested(p, s, requested, rng),
            (true, None) => {
                // A shelf was put down here: one no agent sees comes over, as read.
                if self.is_highway(cell) {
                    return false;
                }
                let Some(s) = self.unseen_standing_shelf(p, rng) else {
                    return false;
                };
                self.move_standing(p, s, x as u8, y as u8);
                self.set_requested(p, s, requested, rng);
                true
            }
            (false, Some(s)) if standing.is_some() => {
                // The shelf is not here: it goes to a free cell no agent sees.
                match self.unseen_free_cell(p, rng) {
                    Some((tx, ty)) => {
                        self.move_standing(p, s, tx, ty);
                        true
                    }
                    None => false,
                }
            }
            _ => false,
        }
    }

    /// Agent `a`'s own cell, heading or load set to its reading, drawn by the parts'
    /// squared distances `own` (`u` in `0..sum(own) + FLOOR`; the floor's share changes
    /// nothing). A move keeps the cell free of other agents and, for a loaded agent, of
    /// standing shelves (its shelf moves with it); a load toggles where the env allows.
    #[allow(clippy::too_many_arguments)]
    fn propose_own<P: ParticleFields>(
        &self,
        p: &mut P,
        view: &WindowView,
        o: &[f32],
        a: usize,
        own: [f32; 3],
        u: f32,
        rng: &mut Xoshiro256PlusPlus,
    ) -> bool {
        let (x, y, carry) = (view.x[a], view.y[a], view.carry[a]);
        if u < own[0] {
            let mut read = |v: f32, extent: usize| {
                let cells = self.decode_coordinate(v, extent) + unit(rng) as f32 - 0.5;
                cells.round().clamp(0.0, (extent - 1) as f32) as u8
            };
            let (nx, ny) = (read(o[0], self.width), read(o[1], self.height));
            let cell = usize::from(ny) * self.width + usize::from(nx);
            let taken = (0..self.shape.agents).any(|b| view.x[b] == nx && view.y[b] == ny);
            if taken || (carry != 0 && p.grid(false, cell)) {
                return false;
            }
            p.set_agent(X, a, nx);
            p.set_agent(Y, a, ny);
            if carry != 0 {
                p.set_shelf(carry as usize - 1, nx, ny);
            }
            true
        } else if u < own[0] + own[1] {
            let dir = (0..4)
                .max_by(|&i, &j| o[3 + i].total_cmp(&o[3 + j]))
                .unwrap_or(0) as u8;
            let changed = dir != p.agent(DIR, a);
            p.set_agent(DIR, a, dir);
            changed
        } else if u < own[0] + own[1] + own[2] {
            let cell = usize::from(y) * self.width + usize::from(x);
            let loaded = dither_bit(o[2], rng);
            if loaded && carry == 0 && p.grid(false, cell) {
                self.pick_up(p, a, cell);
                true
            } else if !loaded && carry != 0 && !self.is_highway(cell) {
                self.put_down(p, a, cell);
                true
            } else {
                false
            }
        } else {
            false
        }
    }

    /// Values of one window cell's block.
    fn block(&self) -> usize {
        CELL_FEATURES + self.msg_bits
    }

    /// The loaded agent standing at `(x, y)`, if any.
    fn loaded_agent_at<P: ParticleFields>(&self, p: &P, x: usize, y: usize) -> Option<usize> {
        (0..self.shape.agents).find(|&b| {
            usize::from(p.agent(X, b)) == x
                && usize::from(p.agent(Y, b)) == y
                && p.agent(CARRY, b) != 0
        })
    }

    /// Whether some agent's window holds `(x, y)`.
    fn seen<P: ParticleFields>(&self, p: &P, x: u8, y: u8) -> bool {
        let r = self.spec.config.sensor_range as i32;
        (0..self.shape.agents).any(|b| {
            (i32::from(p.agent(X, b)) - i32::from(x)).abs() <= r
                && (i32::from(p.agent(Y, b)) - i32::from(y)).abs() <= r
        })
    }

    /// Shelf `s` requested or not, as read: a queue entry whose shelf no agent sees makes
    /// room for it, or its own entry goes to an unqueued shelf no agent sees (so that no
    /// window but this one changes). Whether anything changed.
    fn set_requested<P: ParticleFields>(
        &self,
        p: &mut P,
        s: u8,
        requested: bool,
        rng: &mut Xoshiro256PlusPlus,
    ) -> bool {
        let (shelves, q) = (self.shape.shelves, self.shape.queue);
        let slot = (0..q).find(|&k| p.queue(k) == s);
        match (requested, slot) {
            (true, None) if q > 0 => {
                let unseen = (0..4).map(|_| uniform_index(rng, q)).find(|&k| {
                    let (x, y) = p.shelf(p.queue(k) as usize - 1);
                    !self.seen(p, x, y)
                });
                unseen.is_some_and(|k| {
                    self.set_queue_entry(p, k, s);
                    true
                })
            }
            (false, Some(k)) if shelves > q => {
                let unseen = (0..4)
                    .map(|_| rules::kth_unqueued(p, q, uniform_index(rng, shelves - q) as u64))
                    .find(|&new| {
                        let (x, y) = p.shelf(new as usize - 1);
                        !self.seen(p, x, y)
                    });
                unseen.is_some_and(|new| {
                    self.set_queue_entry(p, k, new);
                    true
                })
            }
            _ => false,
        }
    }

    /// A standing shelf that no agent sees (up to 8 tries).
    fn unseen_standing_shelf<P: ParticleFields>(
        &self,
        p: &P,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<u8> {
        if self.shape.shelves == 0 {
            return None; // a custom map may have none
        }
        (0..8).find_map(|_| {
            let s = uniform_index(rng, self.shape.shelves) as u8 + 1;
            let (x, y) = p.shelf(s as usize - 1);
            (!self.is_carried(p, s) && !self.seen(p, x, y)).then_some(s)
        })
    }

    /// A cell where a shelf may be put down (off the highways, no standing shelf, no
    /// loaded agent) that no agent sees (up to 16 tries).
    fn unseen_free_cell<P: ParticleFields>(
        &self,
        p: &P,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<(u8, u8)> {
        (0..16).find_map(|_| {
            let cell = uniform_index(rng, self.width * self.height);
            let (x, y) = (cell % self.width, cell / self.width);
            let free = !self.is_highway(cell)
                && !p.grid(false, cell)
                && self.loaded_agent_at(p, x, y).is_none()
                && !self.seen(p, x as u8, y as u8);
            free.then_some((x as u8, y as u8))
        })
    }

    /// Standing shelf `s` moved to `(x, y)`, its grid bits with it.
    fn move_standing<P: ParticleFields>(&self, p: &mut P, s: u8, x: u8, y: u8) {
        let (fx, fy) = p.shelf(s as usize - 1);
        let from = usize::from(fy) * self.width + usize::from(fx);
        let to = usize::from(y) * self.width + usize::from(x);
        let requested = p.grid(true, from);
        p.set_grid(false, from, false);
        p.set_grid(true, from, false);
        p.set_shelf(s as usize - 1, x, y);
        p.set_grid(false, to, true);
        p.set_grid(true, to, requested);
    }
}

/// What one proposal reads of a particle, read once: agent `a`'s cell, every agent's
/// cell, heading and load, and the shelf grids (the lane's accessors cost a stride each).
struct WindowView {
    /// Agent `a`'s window's top-left corner (may lie off the map).
    corner: (isize, isize),
    x: [u8; MAX_AGENTS],
    y: [u8; MAX_AGENTS],
    dir: [u8; MAX_AGENTS],
    carry: [u8; MAX_AGENTS],
    /// Whether each loaded agent's shelf is queued.
    carry_queued: [bool; MAX_AGENTS],
    standing: [u64; MAX_WORDS],
    requested: [u64; MAX_WORDS],
    /// The cells where a loaded agent stands (the lowest-indexed one, were two on one
    /// cell), and of those the ones whose shelf is queued: a window cell's shelf is
    /// two bit tests instead of a search over the agents.
    carried: [u64; MAX_WORDS],
    carried_queued: [u64; MAX_WORDS],
}

impl WindowView {
    fn read<P: ParticleFields>(model: &RwareModel, p: &P, a: usize) -> Self {
        let (n, words) = (model.shape.agents, model.shape.words);
        let mut v = WindowView {
            corner: (0, 0),
            x: [0; MAX_AGENTS],
            y: [0; MAX_AGENTS],
            dir: [0; MAX_AGENTS],
            carry: [0; MAX_AGENTS],
            carry_queued: [false; MAX_AGENTS],
            standing: [0; MAX_WORDS],
            requested: [0; MAX_WORDS],
            carried: [0; MAX_WORDS],
            carried_queued: [0; MAX_WORDS],
        };
        for b in 0..n {
            (v.x[b], v.y[b], v.carry[b]) = (p.agent(X, b), p.agent(Y, b), p.agent(CARRY, b));
            v.dir[b] = p.agent(DIR, b);
            v.carry_queued[b] = v.carry[b] != 0 && model.is_queued(p, v.carry[b]);
            let cell = usize::from(v.y[b]) * model.width + usize::from(v.x[b]);
            if v.carry[b] != 0 && !bit(&v.carried, cell) {
                set_bit(&mut v.carried, cell, true);
                set_bit(&mut v.carried_queued, cell, v.carry_queued[b]);
            }
        }
        for w in 0..words {
            (v.standing[w], v.requested[w]) = (p.grid_word(false, w), p.grid_word(true, w));
        }
        let r = model.spec.config.sensor_range as isize;
        v.corner = (isize::from(v.x[a]) - r, isize::from(v.y[a]) - r);
        v
    }

    /// Window cell `k` (row-major from the top left), `None` off the map.
    fn cell(&self, model: &RwareModel, k: usize) -> Option<(usize, usize)> {
        let x = self.corner.0 + (k % model.side) as isize;
        let y = self.corner.1 + (k / model.side) as isize;
        ((0..model.width as isize).contains(&x) && (0..model.height as isize).contains(&y))
            .then_some((x as usize, y as usize))
    }

    /// The squared distances of agent `a`'s own cell (in cells), heading (one-hot) and
    /// load in the reading `o` from the particle's.
    fn own_distances(&self, model: &RwareModel, o: &[f32], a: usize) -> [f32; 3] {
        let cell = sq(model.decode_coordinate(o[0], model.width) - f32::from(self.x[a]))
            + sq(model.decode_coordinate(o[1], model.height) - f32::from(self.y[a]));
        let heading: f32 = (0..4)
            .map(|i| sq(o[3 + i] - f32::from(u8::from(usize::from(self.dir[a]) == i))))
            .sum();
        let load = sq(o[2] - f32::from(u8::from(self.carry[a] != 0)));
        [cell, heading, load]
    }

    /// The squared distance of window cell `k`'s shelf and request entries in the
    /// reading `o` from the particle's, plus [`FLOOR`]; 0 off the map.
    fn distance(&self, model: &RwareModel, o: &[f32], k: usize) -> f32 {
        match self.cell(model, k) {
            Some((x, y)) => self.distance_on_map(model, o, k, y * model.width + x),
            None => 0.0,
        }
    }

    /// [`WindowView::distance`] of window cell `k`, which is map cell `cell`.
    #[inline(always)]
    fn distance_on_map(&self, model: &RwareModel, o: &[f32], k: usize, cell: usize) -> f32 {
        let (shelf, requested) = if bit(&self.standing, cell) {
            (true, bit(&self.requested, cell))
        } else if bit(&self.carried, cell) {
            (true, bit(&self.carried_queued, cell))
        } else {
            (false, false)
        };
        let entry = &o[SELF_FEATURES + k * model.block()..][..model.block()];
        let d = |v: f32, on: bool| sq(v - f32::from(u8::from(on)));
        d(entry[5 + model.msg_bits], shelf) + d(entry[6 + model.msg_bits], requested) + FLOOR
    }

    /// Every window cell's [`WindowView::distance`] into `out[..side * side]`, row by
    /// row (no division per cell), and their sum in the cells' order.
    ///
    /// # Panics
    /// If `out` is shorter than the window.
    fn distances_into(&self, model: &RwareModel, o: &[f32], out: &mut [f32]) -> f32 {
        let side = model.side;
        let mut total = 0.0f32;
        for (dy, row) in out[..side * side].chunks_exact_mut(side).enumerate() {
            let y = self.corner.1 + dy as isize;
            let on_rows = (0..model.height as isize).contains(&y);
            for (dx, slot) in row.iter_mut().enumerate() {
                let x = self.corner.0 + dx as isize;
                *slot = if on_rows && (0..model.width as isize).contains(&x) {
                    let cell = y as usize * model.width + x as usize;
                    self.distance_on_map(model, o, dy * side + dx, cell)
                } else {
                    0.0
                };
                total += *slot;
            }
        }
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::rware::config::{RewardType, RwareConfig};
    use crate::envs::rware::env::RwareEnv;
    use crate::filter::NoiseModel;
    use crate::filter::ObsLayout;

    /// The window cells' draw weights against the env's own observation of each
    /// particle: `(reading - clean)^2` over the shelf and request entries plus the
    /// floor on the map, 0 off it; particles moved by proposals (shelves put down,
    /// loads picked up) and windows crossing every edge (sensor range 1 and 2).
    #[test]
    fn window_distances_are_the_squared_gaps_to_the_particles_own_observation() {
        for range in [1, 2] {
            let config =
                RwareConfig::new(3, 8, 1, 3, 1, range, 3, None, Some(500), RewardType::Global);
            let spec = config.build().unwrap();
            let model = RwareModel::new(spec.clone()).unwrap();
            let mut env = RwareEnv::new(spec.clone(), 7);
            let len = spec.obs_len();
            let mut reading = vec![0.0f32; 3 * len];
            env.joint_observation_into(&mut reading);
            let mut rng = crate::rng::stream(9, range as u64);
            let mut batch = model.new_batch(32);
            model.sample_prior(&mut batch, &mut rng);
            let mut clean = vec![0.0f32; 3 * len];
            let (mut checked, mut carried_seen) = (0, 0);
            for round in 0..6 {
                NoiseModel::gaussian(0.6).apply_joint(
                    &ObsLayout::default(),
                    len,
                    &reading.clone(),
                    &mut reading,
                    &mut rng,
                );
                for i in 0..32 {
                    let p = batch.get(i);
                    env.set_state(&model.state(&batch, i)).unwrap();
                    env.joint_observation_into(&mut clean);
                    for a in 0..3 {
                        let view = WindowView::read(&model, &p, a);
                        let o = &reading[a * len..(a + 1) * len];
                        let h = &clean[a * len..(a + 1) * len];
                        let mut got = [0.0f32; 81];
                        let total = view.distances_into(&model, o, &mut got);
                        let mut sum = 0.0f32;
                        for (k, &d) in got[..model.side * model.side].iter().enumerate() {
                            let want = match view.cell(&model, k) {
                                Some(_) => {
                                    let e = SELF_FEATURES + k * model.block() + model.msg_bits;
                                    sq(o[e + 5] - h[e + 5]) + sq(o[e + 6] - h[e + 6]) + FLOOR
                                }
                                None => 0.0,
                            };
                            assert_eq!(d, want, "range {range}, round {round}, {i}, {a}, {k}");
                            assert_eq!(view.distance(&model, o, k), want);
                            sum += want;
                        }
                        assert_eq!(total, sum);
                        checked += 1;
                        carried_seen += (0..3)
                            .filter(|&b| {
                                let (x, y) = (usize::from(view.x[b]), usize::from(view.y[b]));
                                view.carry[b] != 0
                                    && !bit(&view.standing, y * model.width + x)
                                    && (0..model.side * model.side)
                                        .any(|k| view.cell(&model, k) == Some((x, y)))
                            })
                            .count();
                    }
                }
                model.propose(
                    &mut batch,
                    0..32,
                    &reading,
                    &reading,
                    crate::filter::Proposal::every_copy(4),
                    &mut rng,
                );
                // Random steps, loads toggled often, so that agents carry shelves.
                for _ in 0..4 {
                    let cmds: Vec<RwareCommand> = (0..3)
                        .map(|_| RwareCommand::from(Action::ALL[uniform_index(&mut rng, 5)]))
                        .collect();
                    model.motion(&mut batch, &cmds);
                }
            }
            assert_eq!(checked, 6 * 32 * 3);
            assert!(
                carried_seen > 0,
                "range {range}: no window showed a carried shelf"
            );
        }
    }

    /// Custom maps, a shelf-less one included, under readings far off 0 and 1: no panic,
    /// and every particle stays valid.
    #[test]
    fn proposals_on_custom_maps_and_wild_readings_keep_particles_valid() {
        for layout in ["g...\n....\n....", "x.x.\n.g..\nx..x", "xx.g\nxx..\n..xx"] {
            let mut config =
                RwareConfig::new(1, 1, 1, 2, 0, 1, 0, None, Some(500), RewardType::Global);
            config.layout = Some(layout.into());
            let spec = config.build().unwrap();
            let model = RwareModel::new(spec.clone()).unwrap();
            let env = RwareEnv::new(spec.clone(), 3);
            let mut clean = vec![0.0f32; 2 * spec.obs_len()];
            env.joint_observation_into(&mut clean);
            let mut rng = crate::rng::stream(5, 5);
            let mut batch = model.new_batch(16);
            model.sample_prior(&mut batch, &mut rng);
            let mut noisy = vec![0.0f32; clean.len()];
            for _ in 0..20 {
                NoiseModel::gaussian(3.0).apply_joint(
                    &ObsLayout::default(),
                    spec.obs_len(),
                    &clean,
                    &mut noisy,
                    &mut rng,
                );
                model.propose(
                    &mut batch,
                    0..16,
                    &noisy,
                    &noisy,
                    crate::filter::Proposal::every_copy(4),
                    &mut rng,
                );
                for i in 0..16 {
                    assert!(model.is_valid(&batch.get(i)), "{layout:?}, particle {i}");
                }
            }
        }
    }
}
