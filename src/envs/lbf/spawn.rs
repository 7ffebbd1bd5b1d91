//! lbforaging's spawn procedure (`reset`'s `spawn_players`, then `spawn_food`) in the
//! package's RNG call order, over entity lists rather than the env's food field, so
//! that one procedure serves both the env ([`super::LbfEnv`] writes its field from the
//! list) and a filter's start ([`PriorDraws`]), which draws a thousand prior states
//! per start and has no use for a field to clear, fill and scan each time.

use super::config::LbfSpec;
use super::env::lowest_three_sum;
use super::particles::LbfParticle;
use super::state::{Food, Pos};
use crate::rng::numpy::NumpyGenerator;

/// lbforaging's spawn budget: attempts per player, and attempts shared by all food.
const SPAWN_ATTEMPTS: usize = 1000;

/// The lists one spawn reads and writes.
pub(super) struct Entities<'a> {
    /// Player cells by index. Entries past the players placed so far are the previous
    /// episode's and block cells too, as in the package (empty on a fresh env).
    pub positions: &'a mut Vec<Pos>,
    /// Player levels by index (one per player).
    pub levels: &'a mut [u32],
    /// The food placed, in placement order (cleared first).
    pub food: &'a mut Vec<Food>,
    /// Scratch for the permutations.
    pub perm: &'a mut Vec<usize>,
}

/// Places the players, then the food, drawing from `rng` exactly as the package does.
pub(super) fn spawn(spec: &LbfSpec, rng: &mut NumpyGenerator, e: Entities<'_>) {
    let (n, rows, cols) = (spec.players(), spec.rows(), spec.cols());
    // `integers(lo, hi)`; the ranges here are never empty (checked by `LbfConfig::validate`).
    let draw = |rng: &mut NumpyGenerator, lo: usize, hi: usize| -> usize {
        rng.integers_usize(lo, hi).unwrap_or(lo)
    };
    // `[integers(r0, r1), integers(c0, c1)]`, row first.
    let draw_cell = |rng: &mut NumpyGenerator, r0, r1, c0, c1| {
        let row = draw(rng, r0, r1);
        Pos::new(row, draw(rng, c0, c1))
    };
    let place_player = |positions: &mut Vec<Pos>, i: usize, cell: Pos| {
        if i < positions.len() {
            positions[i] = cell;
        } else {
            positions.push(cell);
        }
    };
    // Players: a permutation of the level ranges, then cells by rejection.
    rng.permutation_into(e.perm, n);
    for i in 0..n {
        let pi = e.perm[i];
        let (lo, hi) = (spec.min_player_level()[pi], spec.max_player_level()[pi]);
        let mut placed = false;
        for _ in 0..SPAWN_ATTEMPTS {
            let cell = draw_cell(rng, 0, rows, 0, cols);
            if !e.positions.contains(&cell) {
                place_player(e.positions, i, cell);
                e.levels[i] = draw(rng, lo as usize, hi as usize + 1) as u32;
                placed = true;
                break;
            }
        }
        if !placed && e.positions.len() <= i {
            // The package leaves the player as it was. A fresh player has no cell then
            // (Python would crash later); a validated config leaves a free cell, so the
            // chance of 1000 misses in a row is below 1e-40. Take the first free cell.
            let free = (0..rows * cols)
                .map(|k| Pos::new(k / cols, k % cols))
                .find(|c| !e.positions.contains(c))
                .unwrap_or(Pos::new(0, 0));
            place_player(e.positions, i, free);
            e.levels[i] = lo;
        }
    }
    // Food: levels from the episode's players unless fixed, one shared attempt budget.
    let f = spec.max_num_food();
    let derived_max = lowest_three_sum(e.levels);
    rng.permutation_into(e.perm, f);
    e.food.clear();
    let (mut placed, mut attempts) = (0, 0);
    while placed < f && attempts < SPAWN_ATTEMPTS {
        attempts += 1;
        let cell = draw_cell(rng, 1, rows - 1, 1, cols - 1);
        if food_near(e.food, cell) || e.positions.contains(&cell) {
            continue;
        }
        let slot = e.perm[placed];
        let max = spec.max_food_level().map_or(derived_max, |m| m[slot]);
        let min = if spec.config().force_coop {
            max
        } else {
            spec.min_food_level()[slot]
        };
        let level = if min == max {
            min
        } else {
            draw(rng, min as usize, max as usize + 1) as u32
        };
        // A level of 0 is no food on the package's field.
        if level > 0 {
            e.food.push(Food { pos: cell, level });
        }
        placed += 1;
    }
}

/// The food spacing rule: some food one step away on both axes at most (the 3x3 box),
/// or two in line.
fn food_near(food: &[Food], cell: Pos) -> bool {
    food.iter().any(|f| {
        let (dr, dc) = (f.pos.row.abs_diff(cell.row), f.pos.col.abs_diff(cell.col));
        (dr <= 1 && dc <= 1) || (dr.min(dc) == 0 && dr.max(dc) == 2)
    })
}

/// Prior particles: the state [`super::LbfEnv::new`] starts from for a seed, drawn by
/// [`spawn`] in buffers kept from one draw to the next (no allocation per particle).
pub(super) struct PriorDraws<'a> {
    spec: &'a LbfSpec,
    positions: Vec<Pos>,
    levels: Vec<u32>,
    food: Vec<Food>,
    perm: Vec<usize>,
}

impl<'a> PriorDraws<'a> {
    /// Draws for `spec`.
    pub fn new(spec: &'a LbfSpec) -> Self {
        let n = spec.players();
        Self {
            spec,
            positions: Vec::with_capacity(n),
            levels: vec![0; n],
            food: Vec::with_capacity(spec.max_num_food()),
            perm: Vec::with_capacity(n.max(spec.max_num_food())),
        }
    }

    /// The particle of `LbfEnv::new(spec, seed)`'s state: its food row-major, as the
    /// env lists it.
    pub fn particle(&mut self, seed: u64) -> LbfParticle {
        self.positions.clear();
        let mut rng = NumpyGenerator::from_seed(seed);
        let entities = Entities {
            positions: &mut self.positions,
            levels: &mut self.levels,
            food: &mut self.food,
            perm: &mut self.perm,
        };
        spawn(self.spec, &mut rng, entities);
        self.food.sort_unstable_by_key(|f| (f.pos.row, f.pos.col));
        LbfParticle::from_parts(&self.positions, &self.levels, self.food.iter().copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::lbf::{LbfConfig, LbfEnv, parse_lbf_id};

    #[test]
    fn food_is_near_within_the_box_or_two_in_line_by_definition() {
        // Against the rule written cell by cell over a grid: every cell of a 9x9 grid,
        // against lists of 0-5 foods anywhere on it.
        let mut rng = crate::rng::stream(5, 2);
        let side = 9;
        for case in 0..400 {
            let count = case % 6;
            let food: Vec<Food> = (0..count)
                .map(|_| Food {
                    pos: Pos::new(
                        crate::rng::uniform_index(&mut rng, side),
                        crate::rng::uniform_index(&mut rng, side),
                    ),
                    level: 1,
                })
                .collect();
            for (r, c) in (0..side).flat_map(|r| (0..side).map(move |c| (r, c))) {
                let want = (0..side * side).any(|k| {
                    let (fr, fc) = (k / side, k % side);
                    let (dr, dc) = (fr.abs_diff(r), fc.abs_diff(c));
                    food.iter().any(|f| f.pos == Pos::new(fr, fc))
                        && ((dr <= 1 && dc <= 1) || (dr.min(dc) == 0 && dr.max(dc) <= 2))
                });
                assert_eq!(
                    food_near(&food, Pos::new(r, c)),
                    want,
                    "case {case}, ({r}, {c})"
                );
            }
        }
    }

    #[test]
    fn a_prior_draw_is_the_state_a_fresh_env_starts_from() {
        // Against the env itself (whose resets match the package's recorded ones), one
        // draw after another on the same buffers: registered ids, cooperative food, a
        // grid tight enough to exhaust the food budget, and more players than the
        // lowest-three rule sums.
        let mut specs: Vec<LbfSpec> = [
            "Foraging-2s-8x8-2p-2f-v3",
            "Foraging-2s-10x10-3p-3f-v3",
            "Foraging-8x8-2p-2f-coop-v3",
            "Foraging-5x5-2p-1f-v3",
            "Foraging-11x11-3p-4f-v3",
        ]
        .iter()
        .map(|id| parse_lbf_id(id).unwrap().validate().unwrap())
        .collect();
        let tight = LbfConfig {
            players: 5,
            max_num_food: 6,
            field_size: (5, 5),
            ..parse_lbf_id("Foraging-5x5-2p-1f-v3").unwrap()
        };
        specs.push(tight.validate().unwrap());
        for spec in &specs {
            let mut draws = PriorDraws::new(spec);
            for seed in 0..2000 {
                let env = LbfEnv::new(spec.clone(), seed);
                let want = LbfParticle::from_parts(env.positions(), env.levels(), env.food());
                assert_eq!(draws.particle(seed), want, "{spec:?}, seed {seed}");
            }
        }
    }
}
