//! The exact LBF env: `reset`, `step` and the valid actions, as lbforaging's `ForagingEnv`
//! does them (its `reset`, `spawn_food`, `spawn_players`, `step`, `_is_valid_action`).

use super::config::{LbfConfig, LbfConfigError, LbfSpec};
use super::spawn;
use super::state::{Action, ActionMask, Food, LbfState, LbfStateError, Pos};
use crate::rng::numpy::NumpyGenerator;
use thiserror::Error;
use wide::u32x8;

/// What a `step` reports besides the rewards ([`LbfEnv::rewards`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepOutcome {
    /// All food collected, or `max_episode_steps` reached (lbforaging reports the limit here).
    pub terminated: bool,
    /// Always `false`: lbforaging 2.0.0 never truncates.
    pub truncated: bool,
}

/// A `step` call the env cannot take.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum LbfStepError {
    /// The joint action does not have one action per player.
    #[error("the joint action has {got} actions but the env has {expected} players")]
    ActionCount {
        /// Players.
        expected: usize,
        /// Actions given.
        got: usize,
    },
}

/// Level-Based Foraging, step for step the same as `lbforaging==2.0.0`'s `ForagingEnv`.
///
/// Construct it with [`LbfEnv::new`], which performs the first `reset(seed)` on a
/// fresh env. A later [`LbfEnv::reset`] on the same object behaves like the
/// package's second reset, including the exclusion of the previous episode's
/// player cells (lbforaging's `spawn_players`; docs/lbf.md).
#[derive(Clone, Debug)]
pub struct LbfEnv {
    spec: LbfSpec,
    rng: NumpyGenerator,
    positions: Vec<Pos>,
    levels: Vec<u32>,
    /// `field[row * cols + col]`: the food level there, 0 for none.
    field: Vec<u32>,
    current_step: u64,
    food_spawned: u32,
    game_over: bool,
    rewards: Vec<f64>,
    /// Scratch for `step` (no allocation per step).
    targets: Vec<Pos>,
    loading: Vec<bool>,
    perm: Vec<usize>,
    /// The food of the last spawn, in placement order.
    spawned: Vec<Food>,
}

impl LbfEnv {
    /// A fresh env of `spec`, reset with `seed` (Python: `ForagingEnv(...)` then `reset(seed=seed)`).
    pub fn new(spec: LbfSpec, seed: u64) -> Self {
        let n = spec.players();
        let mut env = Self {
            field: vec![0; spec.rows() * spec.cols()],
            rng: NumpyGenerator::from_seed(seed),
            positions: Vec::with_capacity(n),
            levels: vec![0; n],
            current_step: 0,
            food_spawned: 0,
            game_over: false,
            rewards: vec![0.0; n],
            targets: vec![Pos::new(0, 0); n],
            loading: vec![false; n],
            perm: Vec::with_capacity(n.max(spec.max_num_food())),
            spawned: Vec::with_capacity(spec.max_num_food()),
            spec,
        };
        env.spawn();
        env
    }

    /// The env as [`LbfEnv::new`] builds it for `seed` on this env's spec, in this env's
    /// buffers: no earlier episode's positions block cells (as they do on [`LbfEnv::reset`]),
    /// so that many fresh episodes can be drawn without allocating an env for each.
    pub fn respawn(&mut self, seed: u64) {
        self.positions.clear();
        self.targets.fill(Pos::new(0, 0));
        self.loading.fill(false);
        self.rng = NumpyGenerator::from_seed(seed);
        self.spawn();
    }

    /// Validates `config` and builds a fresh env reset with `seed`.
    pub fn from_config(config: &LbfConfig, seed: u64) -> Result<Self, LbfConfigError> {
        Ok(Self::new(config.validate()?, seed))
    }

    /// `reset(seed)`: with `Some(seed)` the generator is re-seeded, with `None` it continues.
    ///
    /// The previous episode's positions still exclude cells while players are
    /// placed, exactly as in the package.
    pub fn reset(&mut self, seed: Option<u64>) {
        if let Some(seed) = seed {
            self.rng = NumpyGenerator::from_seed(seed);
        }
        self.spawn();
    }

    /// The validated config this env runs.
    pub fn spec(&self) -> &LbfSpec {
        &self.spec
    }

    /// Number of players.
    pub fn n_agents(&self) -> usize {
        self.spec.players()
    }

    /// The env's numpy generator (its state decides the next unseeded reset).
    pub fn np_random(&self) -> &NumpyGenerator {
        &self.rng
    }

    /// The spawn procedure of `reset`, in the package's RNG call order
    /// ([`spawn::spawn`]), then the food written onto the field.
    fn spawn(&mut self) {
        let entities = spawn::Entities {
            positions: &mut self.positions,
            levels: &mut self.levels,
            food: &mut self.spawned,
            perm: &mut self.perm,
        };
        spawn::spawn(&self.spec, &mut self.rng, entities);
        let cols = self.spec.cols();
        self.field.fill(0);
        for food in &self.spawned {
            self.field[food.pos.row * cols + food.pos.col] = food.level;
        }
        self.food_spawned = self.spawned.iter().map(|f| f.level).sum();
        self.current_step = 0;
        self.game_over = false;
        self.rewards.fill(0.0);
    }

    /// Food level at a cell (0 for none).
    pub fn food_at(&self, pos: Pos) -> u32 {
        self.field[pos.row * self.spec.cols() + pos.col]
    }

    /// The valid actions of `player` in the current state (lbforaging's `_is_valid_action`).
    pub fn valid_actions(&self, player: usize) -> ActionMask {
        let (rows, cols) = (self.spec.rows(), self.spec.cols());
        let Pos { row: r, col: c } = self.positions[player];
        let free = |r: usize, c: usize| self.field[r * cols + c] == 0;
        let mut mask = ActionMask::default();
        mask.insert(Action::None);
        if r > 0 && free(r - 1, c) {
            mask.insert(Action::North);
        }
        if r + 1 < rows && free(r + 1, c) {
            mask.insert(Action::South);
        }
        if c > 0 && free(r, c - 1) {
            mask.insert(Action::West);
        }
        if c + 1 < cols && free(r, c + 1) {
            mask.insert(Action::East);
        }
        // The package clamps indices to the grid; a clamped index is the own cell, never food.
        let adjacent = self.field[r.saturating_sub(1) * cols + c]
            + self.field[(r + 1).min(rows - 1) * cols + c]
            + self.field[r * cols + c.saturating_sub(1)]
            + self.field[r * cols + (c + 1).min(cols - 1)];
        if adjacent > 0 {
            mask.insert(Action::Load);
        }
        mask
    }

    /// `actions[i]` if valid for player i, else NONE: what `step` applies.
    pub fn effective_action(&self, player: usize, action: Action) -> Action {
        if self.valid_actions(player).contains(action) {
            action
        } else {
            Action::None
        }
    }

    /// One step of the joint action (lbforaging's `step`). Rewards are in [`LbfEnv::rewards`] afterwards.
    pub fn step(&mut self, actions: &[Action]) -> Result<StepOutcome, LbfStepError> {
        let n = self.spec.players();
        if actions.len() != n {
            return Err(LbfStepError::ActionCount {
                expected: n,
                got: actions.len(),
            });
        }
        let cols = self.spec.cols();
        self.current_step += 1;
        self.rewards.fill(0.0);
        // Masking and target claims, all on the pre-step state.
        for (i, &action) in actions.iter().enumerate() {
            let a = self.effective_action(i, action);
            let Pos { row, col } = self.positions[i];
            self.loading[i] = a == Action::Load;
            self.targets[i] = match a {
                Action::None | Action::Load => Pos::new(row, col),
                Action::North => Pos::new(row - 1, col),
                Action::South => Pos::new(row + 1, col),
                Action::West => Pos::new(row, col - 1),
                Action::East => Pos::new(row, col + 1),
            };
        }
        // Simultaneous moves: a cell claimed by exactly one player is taken; nothing is re-checked.
        for i in 0..n {
            let t = self.targets[i];
            if self.targets.iter().filter(|&&u| u == t).count() == 1 {
                self.positions[i] = t;
            }
        }
        // Loading groups, in index order (equal to Python's set order on reachable states, §6.5).
        for i in 0..n {
            if !self.loading[i] {
                continue;
            }
            self.loading[i] = false;
            let Some(food) = self.adjacent_food_location(self.positions[i]) else {
                continue; // unreachable on valid states: LOAD was valid, so food is adjacent
            };
            let level_f = self.food_at(food);
            let mut group_level = self.levels[i];
            for q in 0..n {
                if self.loading[q] && self.positions[q].is_orthogonal_neighbour(food) {
                    group_level += self.levels[q];
                }
            }
            let in_group = |env: &Self, q: usize| {
                q == i || (env.loading[q] && env.positions[q].is_orthogonal_neighbour(food))
            };
            let success = level_f <= group_level;
            for q in 0..n {
                if !in_group(self, q) {
                    continue;
                }
                if success {
                    let num = f64::from(self.levels[q]) * f64::from(level_f);
                    self.rewards[q] = if self.spec.config().normalize_reward {
                        num / (f64::from(group_level) * f64::from(self.food_spawned))
                    } else {
                        num
                    };
                } else {
                    self.rewards[q] -= self.spec.config().penalty;
                }
            }
            for q in 0..n {
                if q != i && in_group(self, q) {
                    self.loading[q] = false;
                }
            }
            if success {
                self.field[food.row * cols + food.col] = 0;
            }
        }
        let no_food = self.field.iter().all(|&v| v == 0);
        self.game_over = no_food || self.spec.config().max_episode_steps <= self.current_step;
        Ok(StepOutcome {
            terminated: self.game_over,
            truncated: false,
        })
    }

    /// The package's probe order: up if `row > 1`, down, left if `col > 1`, right.
    fn adjacent_food_location(&self, p: Pos) -> Option<Pos> {
        let (rows, cols) = (self.spec.rows(), self.spec.cols());
        let candidates = [
            (p.row > 1).then(|| Pos::new(p.row - 1, p.col)),
            (p.row + 1 < rows).then(|| Pos::new(p.row + 1, p.col)),
            (p.col > 1).then(|| Pos::new(p.row, p.col - 1)),
            (p.col + 1 < cols).then(|| Pos::new(p.row, p.col + 1)),
        ];
        candidates
            .into_iter()
            .flatten()
            .find(|&c| self.food_at(c) > 0)
    }

    /// The rewards of the last `step` (all 0.0 after a reset).
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// Player positions by index.
    pub fn positions(&self) -> &[Pos] {
        &self.positions
    }

    /// Player levels by index.
    pub fn levels(&self) -> &[u32] {
        &self.levels
    }

    /// Steps since reset.
    pub fn current_step(&self) -> u64 {
        self.current_step
    }

    /// The reward normaliser of this episode.
    pub fn food_spawned(&self) -> u32 {
        self.food_spawned
    }

    /// The `_game_over` flag.
    pub fn game_over(&self) -> bool {
        self.game_over
    }

    /// Food still on the field, row-major.
    pub fn food(&self) -> impl Iterator<Item = Food> + '_ {
        FoodCells {
            field: &self.field,
            cols: self.spec.cols(),
            chunk: 0,
            occupied: 0,
        }
    }

    /// A copy of the dynamic state.
    pub fn state(&self) -> LbfState {
        let mut s = LbfState::default();
        self.state_into(&mut s);
        s
    }

    /// Writes the dynamic state into `out`, reusing its buffers.
    pub fn state_into(&self, out: &mut LbfState) {
        out.current_step = self.current_step;
        out.positions.clear();
        out.positions.extend_from_slice(&self.positions);
        out.levels.clear();
        out.levels.extend_from_slice(&self.levels);
        out.food.clear();
        out.food.extend(self.food());
        out.food_spawned = self.food_spawned;
        out.game_over = self.game_over;
    }

    /// Puts the env into `state` (validated first). The numpy generator is untouched.
    pub fn set_state(&mut self, state: &LbfState) -> Result<(), LbfStateError> {
        state.validate(&self.spec)?;
        let cols = self.spec.cols();
        self.positions.clear();
        self.positions.extend_from_slice(&state.positions);
        self.levels.copy_from_slice(&state.levels);
        self.field.fill(0);
        for f in &state.food {
            self.field[f.pos.row * cols + f.pos.col] = f.level;
        }
        self.current_step = state.current_step;
        self.food_spawned = state.food_spawned;
        self.game_over = state.game_over;
        self.rewards.fill(0.0);
        Ok(())
    }
}

/// The sum of the (up to) three lowest of `levels`: the package's
/// `sum(sorted(levels)[:3])`, without sorting a copy: three levels or fewer are simply
/// summed (every LBF config here), more are inserted into the three lowest so far by a
/// min/max network. The filter's particles, whose food levels follow the same rule, use
/// it too (`mutation::fit_food_levels_columns` runs the same network on lanes).
#[inline]
pub(crate) fn lowest_three_sum<T: Copy + Into<u32>>(levels: &[T]) -> u32 {
    if levels.len() <= 3 {
        return levels.iter().map(|&l| l.into()).sum();
    }
    let mut low = [u32::MAX; 3];
    for &l in levels {
        let l = l.into();
        low[2] = low[2].min(l).max(low[1]);
        low[1] = low[1].min(l).max(low[0]);
        low[0] = low[0].min(l);
    }
    low.iter().sum()
}

/// [`LbfEnv::food`]: the field read 8 cells at a time, each chunk's occupied cells as a
/// bit mask. A field holds a few food among many empty cells (a start of the guided or
/// the paper's filter reads one per particle), so most chunks cost one comparison.
struct FoodCells<'a> {
    field: &'a [u32],
    cols: usize,
    /// The chunk after the one `occupied` describes.
    chunk: usize,
    /// The occupied cells of chunk `chunk - 1` not yet returned, bit `i` for cell `i`.
    occupied: u32,
}

/// Cells per chunk of [`FoodCells`].
const CHUNK: usize = 8;

/// The occupied cells of a field's last, partial chunk as a bit mask: out of line, so
/// that [`FoodCells::next`] stays small enough to inline.
#[inline(never)]
fn occupied_tail(cells: &[u32]) -> u32 {
    cells
        .iter()
        .enumerate()
        .fold(0, |mask, (i, &level)| mask | u32::from(level > 0) << i)
}

impl Iterator for FoodCells<'_> {
    type Item = Food;

    #[inline]
    fn next(&mut self) -> Option<Food> {
        while self.occupied == 0 {
            let start = self.chunk * CHUNK;
            if start >= self.field.len() {
                return None;
            }
            self.occupied = match self.field.get(start..start + CHUNK) {
                // A whole chunk: one vector comparison and its lanes' mask.
                Some(cells) => {
                    let cells: [u32; CHUNK] = cells.try_into().expect("a chunk");
                    !u32x8::from(cells).simd_eq(u32x8::ZERO).to_bitmask() & 0xFF
                }
                None => occupied_tail(&self.field[start..]),
            };
            self.chunk += 1;
        }
        let i = self.occupied.trailing_zeros() as usize;
        self.occupied &= self.occupied - 1;
        let k = (self.chunk - 1) * CHUNK + i;
        Some(Food {
            pos: Pos::new(k / self.cols, k % self.cols),
            level: self.field[k],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn food_lists_every_occupied_cell_row_major_by_chunks() {
        // Against the cells filtered one by one, on fields whose length is and is not a
        // multiple of the chunk, food in the first and last cells and in runs.
        let mut rng = crate::rng::stream(5, 1);
        for id in [
            "Foraging-8x8-2p-2f-v3",
            "Foraging-5x5-2p-1f-v3",
            "Foraging-11x11-3p-4f-v3",
        ] {
            let spec = crate::envs::lbf::parse_lbf_id(id)
                .unwrap()
                .validate()
                .unwrap();
            let mut env = LbfEnv::new(spec, 0);
            let len = env.field.len();
            for case in 0..300 {
                for (k, cell) in env.field.iter_mut().enumerate() {
                    let full = match case % 3 {
                        0 => crate::rng::uniform_index(&mut rng, 10) == 0,
                        1 => crate::rng::uniform_index(&mut rng, 2) == 0,
                        _ => k == 0 || k + 1 == len || (9..12).contains(&k),
                    };
                    *cell = if full { 1 + k as u32 % 5 } else { 0 };
                }
                let cols = env.spec.cols();
                let want: Vec<Food> = (0..len)
                    .filter(|&k| env.field[k] > 0)
                    .map(|k| Food {
                        pos: Pos::new(k / cols, k % cols),
                        level: env.field[k],
                    })
                    .collect();
                assert_eq!(env.food().collect::<Vec<_>>(), want, "{id}, case {case}");
            }
        }
    }

    #[test]
    fn the_three_lowest_levels_sum_as_the_package_sorts_them_by_hand() {
        // sum(sorted(levels)[:3]) by hand, with ties and fewer than three.
        assert_eq!(lowest_three_sum::<u32>(&[]), 0);
        assert_eq!(lowest_three_sum::<u32>(&[2]), 2);
        assert_eq!(lowest_three_sum::<u32>(&[3, 1]), 4);
        assert_eq!(lowest_three_sum::<u32>(&[3, 1, 2]), 6);
        assert_eq!(lowest_three_sum::<u32>(&[5, 1, 4, 1, 3]), 5);
        assert_eq!(lowest_three_sum::<u32>(&[2, 2, 2, 2]), 6);
        assert_eq!(lowest_three_sum::<u32>(&[9, 8, 7, 1]), 16);
    }
}
