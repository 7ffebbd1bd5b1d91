//! The dynamic LBF state (lbforaging's `ForagingEnv` fields), actions and action masks.

use super::config::LbfSpec;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A grid cell, `(row, col)`; row 0 is the top. Serialised as `[row, col]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(from = "(usize, usize)", into = "(usize, usize)")]
pub struct Pos {
    /// Row, 0 at the top.
    pub row: usize,
    /// Column, 0 at the left.
    pub col: usize,
}

impl Pos {
    /// The cell `(row, col)`.
    pub const fn new(row: usize, col: usize) -> Self {
        Self { row, col }
    }

    /// Orthogonally adjacent (Manhattan distance exactly 1).
    pub fn is_orthogonal_neighbour(self, other: Pos) -> bool {
        self.row.abs_diff(other.row) + self.col.abs_diff(other.col) == 1
    }
}

impl From<(usize, usize)> for Pos {
    fn from((row, col): (usize, usize)) -> Self {
        Pos { row, col }
    }
}

impl From<Pos> for (usize, usize) {
    fn from(p: Pos) -> Self {
        (p.row, p.col)
    }
}

/// A food item still on the field. Serialised as `[row, col, level]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(from = "(usize, usize, u32)", into = "(usize, usize, u32)")]
pub struct Food {
    /// Its cell (never on the border).
    pub pos: Pos,
    /// Its level, at least 1.
    pub level: u32,
}

impl From<(usize, usize, u32)> for Food {
    fn from((row, col, level): (usize, usize, u32)) -> Self {
        Food {
            pos: Pos { row, col },
            level,
        }
    }
}

impl From<Food> for (usize, usize, u32) {
    fn from(f: Food) -> Self {
        (f.pos.row, f.pos.col, f.level)
    }
}

/// The whole dynamic state: with the static config it determines everything `step` does.
///
/// This is the state the reference files record and the particle filter
/// estimates (a particle is one of these). Its serde form is the reference
/// files' state object `S` (docs/reference-format.md).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct LbfState {
    /// Steps taken since reset.
    pub current_step: u64,
    /// Player positions, by player index. Two players may share a cell (lbforaging's `step` lets them).
    pub positions: Vec<Pos>,
    /// Player levels, constant during an episode.
    pub levels: Vec<u32>,
    /// Food still on the field, sorted row-major.
    pub food: Vec<Food>,
    /// Sum of the levels of all food placed at reset: the reward normaliser.
    pub food_spawned: u32,
    /// The env's `_game_over` flag (the `terminated` of the last step).
    pub game_over: bool,
}

/// Why a state cannot be set into an env of a given spec.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum LbfStateError {
    /// Positions or levels do not have one entry per player.
    #[error("the state has {got} {what} but the env has {expected} players")]
    PlayerCount {
        /// `positions` or `levels`.
        what: &'static str,
        /// Players in the env.
        expected: usize,
        /// Entries in the state.
        got: usize,
    },
    /// More food than the env has slots for.
    #[error("the state has {got} food items but max_num_food is {max}")]
    TooMuchFood {
        /// Food items in the state.
        got: usize,
        /// The env's `max_num_food`.
        max: usize,
    },
    /// A player outside the grid.
    #[error("player {player} at ({row}, {col}) is outside the {rows}x{cols} grid")]
    PlayerOutside {
        /// Player index.
        player: usize,
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
        /// Grid rows.
        rows: usize,
        /// Grid columns.
        cols: usize,
    },
    /// Food on the border or outside the grid (lbforaging never spawns food there).
    #[error(
        "food at ({row}, {col}) is not in the interior of the grid (rows 1..{rows_inner}, cols 1..{cols_inner})"
    )]
    FoodNotInterior {
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
        /// One past the last interior row.
        rows_inner: usize,
        /// One past the last interior column.
        cols_inner: usize,
    },
    /// A food of level 0 (eaten food is simply absent).
    #[error("food at ({row}, {col}) has level 0: leave eaten food out of the list")]
    FoodLevelZero {
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
    },
    /// A player of level 0.
    #[error("player {player} has level 0: levels start at 1")]
    PlayerLevelZero {
        /// Player index.
        player: usize,
    },
    /// Food not sorted row-major, or two food items on one cell.
    #[error(
        "food must be listed row-major with one item per cell; ({row}, {col}) is out of order or repeated"
    )]
    FoodOrder {
        /// The offending row.
        row: usize,
        /// The offending column.
        col: usize,
    },
    /// A player standing on food.
    #[error("player {player} stands on the food at ({row}, {col})")]
    PlayerOnFood {
        /// Player index.
        player: usize,
        /// The cell's row.
        row: usize,
        /// The cell's column.
        col: usize,
    },
    /// Two foods with a common orthogonal neighbour: lbforaging's load order would be undefined there.
    #[error(
        "food at ({0}, {1}) and ({2}, {3}) share an orthogonal neighbour; lbforaging never spawns that and its load order would be undefined"
    )]
    FoodTooClose(usize, usize, usize, usize),
    /// The normaliser is below the food still on the field.
    #[error("food_spawned {spawned} is less than the {left} levels of food still on the field")]
    FoodSpawned {
        /// `food_spawned` given.
        spawned: u32,
        /// Sum of the listed food levels.
        left: u32,
    },
}

impl LbfState {
    /// Checks that this state could occur in an env of `spec` (lbforaging's `reset` and `step`).
    pub fn validate(&self, spec: &LbfSpec) -> Result<(), LbfStateError> {
        let (n, rows, cols) = (spec.players(), spec.rows(), spec.cols());
        for (what, got) in [
            ("positions", self.positions.len()),
            ("levels", self.levels.len()),
        ] {
            if got != n {
                return Err(LbfStateError::PlayerCount {
                    what,
                    expected: n,
                    got,
                });
            }
        }
        if self.food.len() > spec.max_num_food() {
            return Err(LbfStateError::TooMuchFood {
                got: self.food.len(),
                max: spec.max_num_food(),
            });
        }
        for (player, p) in self.positions.iter().enumerate() {
            if p.row >= rows || p.col >= cols {
                return Err(LbfStateError::PlayerOutside {
                    player,
                    row: p.row,
                    col: p.col,
                    rows,
                    cols,
                });
            }
        }
        if let Some(player) = self.levels.iter().position(|&l| l == 0) {
            return Err(LbfStateError::PlayerLevelZero { player });
        }
        let mut left = 0u32;
        for (i, f) in self.food.iter().enumerate() {
            let Pos { row, col } = f.pos;
            if row == 0 || col == 0 || row + 1 >= rows || col + 1 >= cols {
                return Err(LbfStateError::FoodNotInterior {
                    row,
                    col,
                    rows_inner: rows - 1,
                    cols_inner: cols - 1,
                });
            }
            if f.level == 0 {
                return Err(LbfStateError::FoodLevelZero { row, col });
            }
            if i > 0 && self.food[i - 1].pos >= f.pos {
                return Err(LbfStateError::FoodOrder { row, col });
            }
            if let Some(player) = self.positions.iter().position(|&p| p == f.pos) {
                return Err(LbfStateError::PlayerOnFood { player, row, col });
            }
            for g in &self.food[..i] {
                if g.pos.row.abs_diff(row) + g.pos.col.abs_diff(col) == 2 {
                    return Err(LbfStateError::FoodTooClose(g.pos.row, g.pos.col, row, col));
                }
            }
            left += f.level;
        }
        if self.food_spawned < left {
            return Err(LbfStateError::FoodSpawned {
                spawned: self.food_spawned,
                left,
            });
        }
        Ok(())
    }
}

/// An LBF action (lbforaging's `_is_valid_action`). NORTH decreases the row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Action {
    /// Stay.
    None = 0,
    /// Row − 1.
    North = 1,
    /// Row + 1.
    South = 2,
    /// Column − 1.
    West = 3,
    /// Column + 1.
    East = 4,
    /// Try to pick up an adjacent food.
    Load = 5,
}

impl Action {
    /// All actions in code order.
    pub const ALL: [Action; 6] = [
        Action::None,
        Action::North,
        Action::South,
        Action::West,
        Action::East,
        Action::Load,
    ];

    /// The action with code `code`, or `None` outside 0..=5 (Python raises `ValueError`).
    pub fn from_code(code: u64) -> Option<Action> {
        Action::ALL.get(usize::try_from(code).ok()?).copied()
    }

    /// The action's code, 0..=5.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The package's name for it (`NONE`, `NORTH`, ...).
    pub fn name(self) -> &'static str {
        ["NONE", "NORTH", "SOUTH", "WEST", "EAST", "LOAD"][self as usize]
    }
}

/// The set of valid actions of one player, one bit per action code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct ActionMask(pub u8);

impl ActionMask {
    /// Whether `a` is valid.
    pub fn contains(self, a: Action) -> bool {
        self.0 & (1 << a as u8) != 0
    }

    /// Adds `a`.
    pub fn insert(&mut self, a: Action) {
        self.0 |= 1 << a as u8;
    }

    /// The valid actions, ascending by code (the order of `env._valid_actions`).
    pub fn iter(self) -> impl Iterator<Item = Action> {
        Action::ALL.into_iter().filter(move |&a| self.contains(a))
    }

    /// Number of valid actions (NONE is always one of them).
    pub fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    /// True for the empty mask (never produced by an env: NONE is always valid).
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
}
