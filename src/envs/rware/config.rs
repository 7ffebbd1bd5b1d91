//! The `Warehouse` constructor parameters (rware's `Warehouse.__init__`) and the static map
//! they produce (§4), validated once.
//!
//! [`RwareConfig`] is what a user writes (every parameter, with the package's
//! defaults); [`RwareConfig::build`] checks it and builds the [`Layout`],
//! giving an [`RwareSpec`] the env runs on without re-checking.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::cell::Cell;

/// How deliveries are paid (the package's `RewardType`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum RewardType {
    /// Every agent gets +1 per delivery.
    Global,
    /// The delivering agent gets +1.
    Individual,
    /// +0.5 to the deliverer, +0.5 more when it next puts a shelf down.
    TwoStage,
}

impl RewardType {
    /// The package's name (`"GLOBAL"`, `"INDIVIDUAL"`, `"TWO_STAGE"`).
    pub fn name(self) -> &'static str {
        match self {
            RewardType::Global => "GLOBAL",
            RewardType::Individual => "INDIVIDUAL",
            RewardType::TwoStage => "TWO_STAGE",
        }
    }
}

/// The observation kinds of the package (`ObservationType`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ObservationType {
    /// A typed per-agent struct ([`super::DictObservation`]).
    Dict,
    /// One f32 vector per agent (rware's `_make_obs`), the default.
    #[default]
    Flattened,
    /// Image layers cropped around each agent (§9.3).
    Image,
    /// The image plus a small feature vector.
    ImageDict,
}

/// Image observation channels (the package's `ImageLayer`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ImageLayer {
    /// 1 where a shelf (standing or carried) is.
    Shelves,
    /// 1 at requested shelves.
    Requests,
    /// 1 at agents.
    Agents,
    /// Agent direction + 1. Broken in the package (indexed transposed); refused.
    AgentDirection,
    /// 1 at loaded agents. Broken in the package (indexed transposed); refused.
    AgentLoad,
    /// 1 at goals.
    Goals,
    /// 1 everywhere but agent cells (padding reads 0).
    Accessible,
}

fn default_layers() -> Vec<ImageLayer> {
    vec![
        ImageLayer::Shelves,
        ImageLayer::Requests,
        ImageLayer::Agents,
        ImageLayer::Goals,
        ImageLayer::Accessible,
    ]
}

fn default_true() -> bool {
    true
}

/// Every constructor parameter of rware's `Warehouse`, with its default.
///
/// Names and meanings are the package's (rware's `Warehouse.__init__`); `render_mode` has no
/// counterpart (pfmarl does not render). `None` or `Some(0)` turns a limit off,
/// as the package's truthiness test does.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RwareConfig {
    /// Shelf column pairs across; must be odd unless `layout` is given.
    pub shelf_columns: usize,
    /// Shelves per column pair.
    pub column_height: usize,
    /// Shelf blocks stacked vertically.
    pub shelf_rows: usize,
    /// Number of robots.
    pub n_agents: usize,
    /// Communication bits per agent.
    pub msg_bits: usize,
    /// Observation radius r (window (2r+1)²).
    pub sensor_range: usize,
    /// Number of simultaneously requested shelves.
    pub request_queue_size: usize,
    /// Steps without a delivery that end the episode.
    pub max_inactivity_steps: Option<u64>,
    /// Step limit, reported as `done` (never truncation).
    pub max_steps: Option<u64>,
    /// How deliveries are paid.
    pub reward_type: RewardType,
    /// A custom map of `x` (shelf), `.` (highway), `g` (goal); overrides the shelf_* parameters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<String>,
    /// Observation kind (default FLATTENED).
    #[serde(default)]
    pub observation_type: ObservationType,
    /// Image channels (default SHELVES, REQUESTS, AGENTS, GOALS, ACCESSIBLE).
    #[serde(default = "default_layers")]
    pub image_observation_layers: Vec<ImageLayer>,
    /// Rotate image crops to the agent's heading (default true).
    #[serde(default = "default_true")]
    pub image_observation_directional: bool,
    /// Self x, y divided by (W−1), (H−1) (default false).
    #[serde(default)]
    pub normalised_coordinates: bool,
}

impl RwareConfig {
    /// The ten required parameters, with the package's defaults for the rest.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        shelf_columns: usize,
        column_height: usize,
        shelf_rows: usize,
        n_agents: usize,
        msg_bits: usize,
        sensor_range: usize,
        request_queue_size: usize,
        max_inactivity_steps: Option<u64>,
        max_steps: Option<u64>,
        reward_type: RewardType,
    ) -> Self {
        Self {
            shelf_columns,
            column_height,
            shelf_rows,
            n_agents,
            msg_bits,
            sensor_range,
            request_queue_size,
            max_inactivity_steps,
            max_steps,
            reward_type,
            layout: None,
            observation_type: ObservationType::Flattened,
            image_observation_layers: default_layers(),
            image_observation_directional: true,
            normalised_coordinates: false,
        }
    }

    /// Checks every parameter and builds the map.
    pub fn build(&self) -> Result<RwareSpec, RwareConfigError> {
        let layout = match self.layout.as_deref() {
            Some(text) if !text.is_empty() => Layout::from_str_layout(text)?,
            _ => Layout::from_params(self.shelf_columns, self.column_height, self.shelf_rows)?,
        };
        let cells = layout.height * layout.width;
        if self.n_agents == 0 {
            return Err(RwareConfigError::NoAgents);
        }
        if self.n_agents > cells {
            return Err(RwareConfigError::TooManyAgents {
                agents: self.n_agents,
                cells,
            });
        }
        let shelves = layout.n_shelves();
        if self.request_queue_size > 0 && self.request_queue_size >= shelves {
            return Err(RwareConfigError::QueueTooLong {
                queue: self.request_queue_size,
                shelves,
            });
        }
        if self.msg_bits > MAX_MSG_BITS {
            return Err(RwareConfigError::TooManyMessageBits(self.msg_bits));
        }
        if self.sensor_range > MAX_SENSOR_RANGE {
            return Err(RwareConfigError::SensorRangeTooLarge(self.sensor_range));
        }
        if self.normalised_coordinates && (layout.width < 2 || layout.height < 2) {
            return Err(RwareConfigError::NormaliseDegenerate);
        }
        let image = matches!(
            self.observation_type,
            ObservationType::Image | ObservationType::ImageDict
        );
        let broken = self
            .image_observation_layers
            .iter()
            .find(|l| matches!(l, ImageLayer::AgentDirection | ImageLayer::AgentLoad));
        if let (true, Some(&layer)) = (image, broken) {
            return Err(RwareConfigError::BrokenImageLayer(layer));
        }
        Ok(RwareSpec {
            config: self.clone(),
            layout,
        })
    }
}

/// Message bits above this are refused (the package has no limit, but nothing sane needs more).
pub const MAX_MSG_BITS: usize = 64;
/// Sensor ranges above this are refused (the window would exceed any preset map many times over).
pub const MAX_SENSOR_RANGE: usize = 64;
/// Maps larger than this in either direction are refused (coordinates stay small integers).
pub const MAX_GRID_SIDE: usize = 1024;

/// A config the package would reject (or crash on), and what to change.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum RwareConfigError {
    /// The package asserts an odd number of shelf column pairs.
    #[error("shelf_columns must be odd (got {0}); use 1, 3, 5, ... or give a layout string")]
    EvenShelfColumns(usize),
    /// A zero-sized parameter map.
    #[error(
        "shelf_columns, column_height and shelf_rows must all be at least 1 (got {0}, {1}, {2})"
    )]
    EmptyParamLayout(usize, usize, usize),
    /// The map is too large for pfmarl.
    #[error("the map is {height}x{width}; each side must be at most {MAX_GRID_SIDE}")]
    GridTooLarge {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// A layout line of another width than the first.
    #[error(
        "layout line {line} has {got} cells, but the first line has {expected}; the layout must be rectangular"
    )]
    RaggedLayout {
        /// 1-based line number after stripping.
        line: usize,
        /// Width of the first line.
        expected: usize,
        /// Width of this line.
        got: usize,
    },
    /// A character other than `x`, `.`, `g` (any case).
    #[error(
        "layout line {line}, column {column}: {found:?} is not a layout character; use x (shelf), . (highway) or g (goal)"
    )]
    BadLayoutChar {
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// The character found.
        found: char,
    },
    /// An empty layout string.
    #[error("the layout string is empty")]
    EmptyLayout,
    /// A layout without a goal cell.
    #[error("the layout has no goal; mark at least one cell with g")]
    NoGoal,
    /// Zero agents.
    #[error("n_agents must be at least 1")]
    NoAgents,
    /// More agents than cells (the reset draw would fail).
    #[error("{agents} agents do not fit on a map of {cells} cells")]
    TooManyAgents {
        /// Agents asked for.
        agents: usize,
        /// Cells in the map.
        cells: usize,
    },
    /// A queue that cannot be refilled after a delivery.
    #[error(
        "request_queue_size {queue} must be smaller than the number of shelves ({shelves}), or 0"
    )]
    QueueTooLong {
        /// Queue size asked for.
        queue: usize,
        /// Shelves on the map.
        shelves: usize,
    },
    /// Too many message bits.
    #[error("msg_bits {0} is more than {MAX_MSG_BITS}")]
    TooManyMessageBits(usize),
    /// Too large a sensor range.
    #[error("sensor_range {0} is more than {MAX_SENSOR_RANGE}")]
    SensorRangeTooLarge(usize),
    /// Normalised coordinates divide by W−1 and H−1.
    #[error(
        "normalised_coordinates needs a map at least 2 cells wide and high (the package divides by zero)"
    )]
    NormaliseDegenerate,
    /// An image layer that is broken in the package.
    #[error(
        "image layer {0:?} indexes its array transposed in rware 2.0.0 (wrong images or IndexError); leave it out"
    )]
    BrokenImageLayer(ImageLayer),
}

/// The static map: size, highways, shelf home cells (row-major ids) and goals in order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    /// H, rows.
    pub height: usize,
    /// W, columns.
    pub width: usize,
    /// `highways[y * width + x]`: the cell is an aisle (or goal); standing shelves never are.
    pub highways: Vec<bool>,
    /// Where shelf id i+1 stands at reset.
    pub shelf_home: Vec<Cell>,
    /// Goal cells in delivery-check order.
    pub goals: Vec<Cell>,
}

impl Layout {
    /// rware's `_make_layout_from_params`: aisles every third column and every `h+1` rows, the
    /// delivery row, and the queue in front of the goals.
    pub fn from_params(
        shelf_columns: usize,
        column_height: usize,
        shelf_rows: usize,
    ) -> Result<Self, RwareConfigError> {
        if shelf_columns == 0 || column_height == 0 || shelf_rows == 0 {
            return Err(RwareConfigError::EmptyParamLayout(
                shelf_columns,
                column_height,
                shelf_rows,
            ));
        }
        if shelf_columns.is_multiple_of(2) {
            return Err(RwareConfigError::EvenShelfColumns(shelf_columns));
        }
        let height = (column_height + 1) * shelf_rows + 2;
        let width = 3 * shelf_columns + 1;
        check_size(height, width)?;
        let mut highways = vec![false; height * width];
        for y in 0..height {
            for x in 0..width {
                let queue =
                    y + column_height + 3 > height && (x == width / 2 - 1 || x == width / 2);
                highways[y * width + x] =
                    x % 3 == 0 || y % (column_height + 1) == 0 || y == height - 1 || queue;
            }
        }
        let goals = vec![
            Cell::new(width / 2 - 1, height - 1),
            Cell::new(width / 2, height - 1),
        ];
        Ok(Self::with_shelves(height, width, highways, goals))
    }

    /// rware's `_make_layout_from_str`: strip, drop spaces, split lines; `x` shelf, `.` highway, `g` goal.
    pub fn from_str_layout(text: &str) -> Result<Self, RwareConfigError> {
        // Python's str.strip() removes ASCII whitespace (and more); then every space goes.
        let stripped: String = text.trim().chars().filter(|&c| c != ' ').collect();
        if stripped.is_empty() {
            return Err(RwareConfigError::EmptyLayout);
        }
        let lines: Vec<&str> = stripped.split('\n').collect();
        let width = lines[0].chars().count();
        let height = lines.len();
        let mut highways = Vec::with_capacity(height * width);
        let mut goals = Vec::new();
        for (y, line) in lines.iter().enumerate() {
            let got = line.chars().count();
            if got != width {
                return Err(RwareConfigError::RaggedLayout {
                    line: y + 1,
                    expected: width,
                    got,
                });
            }
            for (x, c) in line.chars().enumerate() {
                match c.to_ascii_lowercase() {
                    'g' => {
                        goals.push(Cell::new(x, y));
                        highways.push(true);
                    }
                    '.' => highways.push(true),
                    'x' => highways.push(false),
                    found => {
                        return Err(RwareConfigError::BadLayoutChar {
                            line: y + 1,
                            column: x + 1,
                            found,
                        });
                    }
                }
            }
        }
        check_size(height, width)?;
        if goals.is_empty() {
            return Err(RwareConfigError::NoGoal);
        }
        Ok(Self::with_shelves(height, width, highways, goals))
    }

    fn with_shelves(height: usize, width: usize, highways: Vec<bool>, goals: Vec<Cell>) -> Self {
        let shelf_home = (0..height * width)
            .filter(|&i| !highways[i])
            .map(|i| Cell::new(i % width, i / width))
            .collect();
        Self {
            height,
            width,
            highways,
            shelf_home,
            goals,
        }
    }

    /// S, the number of shelves.
    pub fn n_shelves(&self) -> usize {
        self.shelf_home.len()
    }

    /// Whether `cell` is an aisle or goal.
    pub fn is_highway(&self, cell: Cell) -> bool {
        self.highways[self.index(cell)]
    }

    /// Row-major index of a cell.
    pub fn index(&self, cell: Cell) -> usize {
        cell.y * self.width + cell.x
    }

    /// Whether a cell lies on the map.
    pub fn contains(&self, cell: Cell) -> bool {
        cell.x < self.width && cell.y < self.height
    }

    /// The map as H strings of W characters: `1` highway, `0` shelf cell (the reference format).
    pub fn highway_rows(&self) -> Vec<String> {
        self.highways
            .chunks(self.width)
            .map(|row| row.iter().map(|&h| if h { '1' } else { '0' }).collect())
            .collect()
    }
}

fn check_size(height: usize, width: usize) -> Result<(), RwareConfigError> {
    if height > MAX_GRID_SIDE || width > MAX_GRID_SIDE {
        return Err(RwareConfigError::GridTooLarge { height, width });
    }
    Ok(())
}

/// A checked config and its map: what [`super::RwareEnv`] runs on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RwareSpec {
    /// The parameters as given.
    pub config: RwareConfig,
    /// The static map they produce.
    pub layout: Layout,
}

impl RwareSpec {
    /// Length of one FLATTENED observation: `8 + (2r+1)² (7 + msg_bits)`.
    pub fn obs_len(&self) -> usize {
        let side = 2 * self.config.sensor_range + 1;
        8 + side * side * (7 + self.config.msg_bits)
    }

    /// Number of agents.
    pub fn n_agents(&self) -> usize {
        self.config.n_agents
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_layout_matches_the_spec_picture() {
        let l = Layout::from_params(3, 8, 1).unwrap();
        assert_eq!((l.height, l.width, l.n_shelves()), (11, 10, 32));
        let rows = l.highway_rows();
        assert_eq!(rows[0], "1111111111");
        assert_eq!(rows[1], "1001111001");
        assert_eq!(rows[9], "1111111111");
        assert_eq!(l.goals, [Cell::new(4, 10), Cell::new(5, 10)]);
        assert_eq!(l.shelf_home[0], Cell::new(1, 1));
        assert_eq!(l.shelf_home[3], Cell::new(8, 1));
    }

    #[test]
    fn preset_sizes_and_shelf_counts() {
        for (c, r, h, w, s) in [(3, 2, 20, 10, 80), (5, 2, 20, 16, 144), (5, 3, 29, 16, 224)] {
            let l = Layout::from_params(c, 8, r).unwrap();
            assert_eq!((l.height, l.width, l.n_shelves()), (h, w, s));
            assert_eq!(s, 2 * 8 * c * r - 2 * 8);
        }
    }

    #[test]
    fn layout_strings_are_checked() {
        let l = Layout::from_str_layout("\n x.X \n g.. \n").unwrap();
        assert_eq!((l.height, l.width, l.n_shelves()), (2, 3, 2));
        assert_eq!(l.goals, [Cell::new(0, 1)]);
        assert!(matches!(
            Layout::from_str_layout("x.\n..."),
            Err(RwareConfigError::RaggedLayout { line: 2, .. })
        ));
        assert!(matches!(
            Layout::from_str_layout("x.\n.o"),
            Err(RwareConfigError::BadLayoutChar {
                line: 2,
                column: 2,
                found: 'o'
            })
        ));
        assert_eq!(
            Layout::from_str_layout("x.\n.."),
            Err(RwareConfigError::NoGoal)
        );
        assert_eq!(
            Layout::from_params(2, 8, 1),
            Err(RwareConfigError::EvenShelfColumns(2))
        );
    }

    #[test]
    fn configs_the_package_cannot_run_are_refused() {
        let base = RwareConfig::new(3, 8, 1, 2, 0, 1, 2, None, Some(500), RewardType::Individual);
        assert!(base.build().is_ok());
        let mut c = base.clone();
        c.request_queue_size = 32;
        assert!(matches!(
            c.build(),
            Err(RwareConfigError::QueueTooLong { .. })
        ));
        c.request_queue_size = 0;
        assert!(c.build().is_ok());
        let mut c = base.clone();
        c.n_agents = 0;
        assert_eq!(c.build(), Err(RwareConfigError::NoAgents));
        let mut c = base;
        c.observation_type = ObservationType::Image;
        c.image_observation_layers = vec![ImageLayer::AgentLoad];
        assert!(matches!(
            c.build(),
            Err(RwareConfigError::BrokenImageLayer(_))
        ));
    }
}
