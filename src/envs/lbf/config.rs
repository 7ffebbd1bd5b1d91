//! The `ForagingEnv` constructor parameters (lbforaging's `ForagingEnv.__init__`), and their validation.
//!
//! [`LbfConfig`] is what a user writes (every parameter, with the package's
//! defaults); [`LbfConfig::validate`] turns it once into an [`LbfSpec`], the
//! checked, broadcast form the env runs on without re-checking.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A level parameter: one value for every entity, or one value per entity.
///
/// Mirrors lbforaging's `isinstance(x, Iterable)` test: a scalar is broadcast.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LevelSpec {
    /// The same level for every player (or food).
    Scalar(u32),
    /// One level per player (or per food slot), in index order.
    PerEntity(Vec<u32>),
}

impl From<u32> for LevelSpec {
    fn from(v: u32) -> Self {
        LevelSpec::Scalar(v)
    }
}

impl From<Vec<u32>> for LevelSpec {
    fn from(v: Vec<u32>) -> Self {
        LevelSpec::PerEntity(v)
    }
}

/// Every constructor parameter of lbforaging's `ForagingEnv`, with its default.
///
/// Field names and meanings are the package's (lbforaging's `ForagingEnv.__init__`). Positions are
/// `(row, col)`. `render_mode` has no counterpart: pfmarl does not render.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LbfConfig {
    /// Number of agents n.
    pub players: usize,
    /// Lowest player level (scalar or one per player).
    pub min_player_level: LevelSpec,
    /// Highest player level, inclusive (scalar or one per player).
    pub max_player_level: LevelSpec,
    /// Lowest food level (scalar or one per food slot).
    pub min_food_level: LevelSpec,
    /// Highest food level; `None` means "the sum of the 3 lowest player levels of the episode".
    pub max_food_level: Option<LevelSpec>,
    /// Grid size `(rows, cols)`, each at least 3.
    pub field_size: (usize, usize),
    /// Number of food items placed at reset (fewer fit on crowded grids).
    pub max_num_food: usize,
    /// Chebyshev view radius; `>= max(rows, cols) - 1` sees everything.
    pub sight: usize,
    /// Step limit, reported as `terminated` (lbforaging never truncates).
    pub max_episode_steps: u64,
    /// Every food gets its maximum level.
    pub force_coop: bool,
    /// Divide rewards by (group level sum × food spawned). Default `true`.
    #[serde(default = "default_true")]
    pub normalize_reward: bool,
    /// Observe a 3-channel grid instead of the vector. Default `false`.
    #[serde(default)]
    pub grid_observation: bool,
    /// Agent entries are (row, col, level) instead of (row, col). Default `true`.
    #[serde(default = "default_true")]
    pub observe_agent_levels: bool,
    /// Subtracted from each member of a failed load. Default `0.0`.
    #[serde(default)]
    pub penalty: f64,
}

fn default_true() -> bool {
    true
}

impl LbfConfig {
    /// The ten required parameters, with the package's defaults for the rest.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        players: usize,
        min_player_level: impl Into<LevelSpec>,
        max_player_level: impl Into<LevelSpec>,
        min_food_level: impl Into<LevelSpec>,
        max_food_level: Option<LevelSpec>,
        field_size: (usize, usize),
        max_num_food: usize,
        sight: usize,
        max_episode_steps: u64,
        force_coop: bool,
    ) -> Self {
        Self {
            players,
            min_player_level: min_player_level.into(),
            max_player_level: max_player_level.into(),
            min_food_level: min_food_level.into(),
            max_food_level,
            field_size,
            max_num_food,
            sight,
            max_episode_steps,
            force_coop,
            normalize_reward: true,
            grid_observation: false,
            observe_agent_levels: true,
            penalty: 0.0,
        }
    }

    /// Checks the config and broadcasts its level lists.
    pub fn validate(&self) -> Result<LbfSpec, LbfConfigError> {
        let n = self.players;
        if n == 0 {
            return Err(LbfConfigError::NoPlayers);
        }
        let (rows, cols) = self.field_size;
        if rows < 3 || cols < 3 {
            return Err(LbfConfigError::FieldTooSmall { rows, cols });
        }
        if n >= rows * cols {
            return Err(LbfConfigError::TooManyPlayers {
                players: n,
                cells: rows * cols,
            });
        }
        if !self.penalty.is_finite() {
            return Err(LbfConfigError::BadPenalty(self.penalty));
        }
        let f = self.max_num_food;
        let min_pl = broadcast(&self.min_player_level, n, "min_player_level", "players")?;
        let max_pl = broadcast(&self.max_player_level, n, "max_player_level", "players")?;
        let min_fl = broadcast(&self.min_food_level, f, "min_food_level", "max_num_food")?;
        let max_fl = match &self.max_food_level {
            None => None,
            Some(spec) => Some(broadcast(spec, f, "max_food_level", "max_num_food")?),
        };
        check_positive(&min_pl, "min_player_level")?;
        check_positive(&min_fl, "min_food_level")?;
        check_ordered(&min_pl, &max_pl, "min_player_level", "max_player_level")?;
        if let Some(max_fl) = &max_fl {
            check_ordered(&min_fl, max_fl, "min_food_level", "max_food_level")?;
        } else if !self.force_coop {
            // The per-episode max is the sum of the 3 lowest player levels; its
            // smallest possible value is the sum of the 3 lowest minimum levels.
            let mut mins = min_pl.clone();
            mins.sort_unstable();
            let lowest: u32 = mins.iter().take(3).sum();
            if let Some(&too_high) = min_fl.iter().find(|&&m| m > lowest) {
                return Err(LbfConfigError::FoodMinAboveDerivedMax {
                    min: too_high,
                    lowest,
                });
            }
        }
        let level_cols = if self.observe_agent_levels { 3 } else { 2 };
        Ok(LbfSpec {
            config: self.clone(),
            rows,
            cols,
            min_player_level: min_pl,
            max_player_level: max_pl,
            min_food_level: min_fl,
            max_food_level: max_fl,
            vector_obs_len: 3 * f + level_cols * n,
        })
    }
}

fn broadcast(
    spec: &LevelSpec,
    len: usize,
    param: &'static str,
    per: &'static str,
) -> Result<Vec<u32>, LbfConfigError> {
    match spec {
        LevelSpec::Scalar(v) => Ok(vec![*v; len]),
        LevelSpec::PerEntity(list) if list.len() == len => Ok(list.clone()),
        LevelSpec::PerEntity(list) => Err(LbfConfigError::ListLength {
            param,
            per,
            expected: len,
            got: list.len(),
        }),
    }
}

fn check_positive(levels: &[u32], param: &'static str) -> Result<(), LbfConfigError> {
    match levels.iter().position(|&l| l == 0) {
        Some(index) => Err(LbfConfigError::ZeroLevel { param, index }),
        None => Ok(()),
    }
}

fn check_ordered(
    min: &[u32],
    max: &[u32],
    min_param: &'static str,
    max_param: &'static str,
) -> Result<(), LbfConfigError> {
    for (index, (&lo, &hi)) in min.iter().zip(max).enumerate() {
        if lo > hi {
            return Err(LbfConfigError::MinAboveMax {
                min_param,
                max_param,
                index,
                min: lo,
                max: hi,
            });
        }
    }
    Ok(())
}

/// Why a [`LbfConfig`] cannot make an env, and what to change.
#[derive(Debug, Error, PartialEq)]
pub enum LbfConfigError {
    /// `players == 0`.
    #[error("players must be at least 1")]
    NoPlayers,
    /// A side below 3 (food rows are drawn from 1..rows-1, which is empty then).
    #[error("field_size ({rows}, {cols}) is too small: both sides must be at least 3")]
    FieldTooSmall {
        /// Rows asked for.
        rows: usize,
        /// Columns asked for.
        cols: usize,
    },
    /// No free cell would be left for the last player to spawn on.
    #[error("{players} players do not fit on {cells} cells: use fewer players than cells")]
    TooManyPlayers {
        /// Players asked for.
        players: usize,
        /// Cells on the field.
        cells: usize,
    },
    /// A per-entity list of the wrong length.
    #[error(
        "{param} has {got} entries but {per} is {expected}: give a scalar or exactly {expected} values"
    )]
    ListLength {
        /// The parameter.
        param: &'static str,
        /// The parameter its length must match.
        per: &'static str,
        /// The required length.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A level of 0, which the game has no use for.
    #[error("{param}[{index}] is 0: levels start at 1")]
    ZeroLevel {
        /// The parameter.
        param: &'static str,
        /// The offending entry.
        index: usize,
    },
    /// A minimum above its maximum.
    #[error(
        "{min_param}[{index}] = {min} is above {max_param}[{index}] = {max}: lower the minimum or raise the maximum"
    )]
    MinAboveMax {
        /// The minimum's parameter.
        min_param: &'static str,
        /// The maximum's parameter.
        max_param: &'static str,
        /// The offending entry.
        index: usize,
        /// Its minimum.
        min: u32,
        /// Its maximum.
        max: u32,
    },
    /// With `max_food_level = None`, the derived maximum can fall below a minimum (lbforaging then fails at reset).
    #[error(
        "min_food_level {min} can exceed the derived max food level (the sum of the 3 lowest player levels, as low as {lowest}): set max_food_level, set force_coop, or lower min_food_level"
    )]
    FoodMinAboveDerivedMax {
        /// The minimum food level.
        min: u32,
        /// The lowest derived maximum.
        lowest: u32,
    },
    /// A penalty that is NaN or infinite.
    #[error("penalty {0} is not a finite number")]
    BadPenalty(f64),
}

/// A validated [`LbfConfig`] with its level lists broadcast: what an env runs on.
#[derive(Clone, Debug, PartialEq)]
pub struct LbfSpec {
    config: LbfConfig,
    rows: usize,
    cols: usize,
    min_player_level: Vec<u32>,
    max_player_level: Vec<u32>,
    min_food_level: Vec<u32>,
    max_food_level: Option<Vec<u32>>,
    vector_obs_len: usize,
}

impl LbfSpec {
    /// The config this spec was validated from.
    pub fn config(&self) -> &LbfConfig {
        &self.config
    }
    /// Number of players n.
    pub fn players(&self) -> usize {
        self.config.players
    }
    /// Grid rows.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Grid columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// View radius.
    pub fn sight(&self) -> usize {
        self.config.sight
    }
    /// Food slots in the observation (and food items placed at most).
    pub fn max_num_food(&self) -> usize {
        self.config.max_num_food
    }
    /// Per-player minimum levels.
    pub fn min_player_level(&self) -> &[u32] {
        &self.min_player_level
    }
    /// Per-player maximum levels.
    pub fn max_player_level(&self) -> &[u32] {
        &self.max_player_level
    }
    /// Per-food-slot minimum levels.
    pub fn min_food_level(&self) -> &[u32] {
        &self.min_food_level
    }
    /// Per-food-slot maximum levels, if fixed.
    pub fn max_food_level(&self) -> Option<&[u32]> {
        self.max_food_level.as_deref()
    }
    /// Values per agent entry in the vector observation: 3 with levels, else 2.
    pub fn agent_entry_len(&self) -> usize {
        if self.config.observe_agent_levels {
            3
        } else {
            2
        }
    }
    /// Length of one agent's vector observation: `3*max_num_food + K*n`.
    pub fn vector_obs_len(&self) -> usize {
        self.vector_obs_len
    }
    /// Side of the square grid observation: `2*sight + 1`.
    pub fn grid_side(&self) -> usize {
        2 * self.config.sight + 1
    }
    /// Length of one agent's grid observation: `3 * side * side`.
    pub fn grid_obs_len(&self) -> usize {
        3 * self.grid_side() * self.grid_side()
    }
    /// Length of the observation the config selects (grid or vector).
    pub fn obs_len(&self) -> usize {
        if self.config.grid_observation {
            self.grid_obs_len()
        } else {
            self.vector_obs_len
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> LbfConfig {
        LbfConfig::new(2, 1, 2, 1, None, (8, 8), 2, 2, 50, false)
    }

    #[test]
    fn defaults_are_the_packages() {
        let c = base();
        assert!(c.normalize_reward && !c.grid_observation && c.observe_agent_levels);
        assert_eq!(c.penalty, 0.0);
        let spec = c.validate().unwrap();
        assert_eq!(spec.vector_obs_len(), 3 * 2 + 3 * 2);
        assert_eq!(spec.min_player_level(), [1, 1]);
    }

    #[test]
    fn impossible_configs_say_what_to_change() {
        let mut c = base();
        c.field_size = (2, 8);
        assert_eq!(
            c.validate(),
            Err(LbfConfigError::FieldTooSmall { rows: 2, cols: 8 })
        );
        let mut c = base();
        c.min_player_level = LevelSpec::PerEntity(vec![1, 2, 3]);
        let err = c.validate().unwrap_err();
        assert!(err.to_string().contains("exactly 2 values"), "{err}");
        let mut c = base();
        c.min_player_level = 3.into();
        assert!(matches!(
            c.validate(),
            Err(LbfConfigError::MinAboveMax { index: 0, .. })
        ));
        let mut c = base();
        c.max_food_level = Some(LevelSpec::Scalar(0));
        c.min_food_level = LevelSpec::Scalar(1);
        assert!(matches!(
            c.validate(),
            Err(LbfConfigError::MinAboveMax { .. })
        ));
        let mut c = base();
        c.min_food_level = 3.into();
        assert_eq!(
            c.validate(),
            Err(LbfConfigError::FoodMinAboveDerivedMax { min: 3, lowest: 2 })
        );
        c.force_coop = true; // coop draws no food level, so the min does not matter
        assert!(c.validate().is_ok());
        let mut c = base();
        c.players = 0;
        assert_eq!(c.validate(), Err(LbfConfigError::NoPlayers));
        let mut c = base();
        c.field_size = (3, 3);
        c.players = 9;
        assert!(matches!(
            c.validate(),
            Err(LbfConfigError::TooManyPlayers { .. })
        ));
        let mut c = base();
        c.penalty = f64::NAN;
        assert!(matches!(c.validate(), Err(LbfConfigError::BadPenalty(_))));
    }
}
