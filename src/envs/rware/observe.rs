//! Observations (rware's `_make_obs`): the FLATTENED vector, the DICT form as a typed
//! struct, and the IMAGE crops of the layers that work in the package.

use super::config::{ImageLayer, RwareSpec};
use super::env::RwareEnv;
use super::state::{Cell, Direction};
use crate::filter::ObsLayout;

/// Values per window cell without messages: has_agent, direction one-hot, has_shelf, requested.
pub const CELL_FEATURES: usize = 7;
/// Values in the self block: x, y, carrying, direction one-hot, on_highway.
pub const SELF_FEATURES: usize = 8;

/// One window cell of a DICT observation.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DictSensor {
    /// An agent stands here.
    pub has_agent: bool,
    /// Its heading value (0 when empty).
    pub direction: u8,
    /// Its message bits (`None` when `msg_bits == 0`, zeros when empty).
    pub local_message: Option<Vec<u8>>,
    /// A shelf (standing or carried) is here.
    pub has_shelf: bool,
    /// That shelf is requested.
    pub shelf_requested: bool,
}

/// The DICT observation of one agent (§9.2).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DictObservation {
    /// `[x, y]` as int32 (with normalised coordinates the package truncates to 0/1; so does this).
    pub location: [i32; 2],
    /// The agent carries a shelf.
    pub carrying_shelf: bool,
    /// Heading.
    pub direction: Direction,
    /// The agent's cell is a highway.
    pub on_highway: bool,
    /// The (2r+1)² window cells, row-major.
    pub sensors: Vec<DictSensor>,
}

impl RwareEnv {
    /// Length of one FLATTENED observation.
    pub fn obs_len(&self) -> usize {
        self.spec().obs_len()
    }

    /// The window cells of `agent` in row-major order, `None` off the map.
    fn window(&self, agent: usize) -> impl Iterator<Item = Option<Cell>> + '_ {
        let r = self.spec().config.sensor_range as isize;
        let c = self.agents[agent].cell;
        let (w, h) = (
            self.spec().layout.width as isize,
            self.spec().layout.height as isize,
        );
        (-r..=r).flat_map(move |dy| {
            (-r..=r).map(move |dx| {
                let (x, y) = (c.x as isize + dx, c.y as isize + dy);
                (x >= 0 && y >= 0 && x < w && y < h).then(|| Cell::new(x as usize, y as usize))
            })
        })
    }

    /// The self x, y as the package writes them (float64 division, then float32).
    fn self_coordinates(&self, cell: Cell) -> (f32, f32) {
        let l = &self.spec().layout;
        if self.spec().config.normalised_coordinates {
            (
                (cell.x as f64 / (l.width - 1) as f64) as f32,
                (cell.y as f64 / (l.height - 1) as f64) as f32,
            )
        } else {
            (cell.x as f32, cell.y as f32)
        }
    }

    /// Agent `agent`'s FLATTENED observation (§9.1) into `out` (length [`Self::obs_len`]).
    pub fn observe_into(&self, agent: usize, out: &mut [f32]) {
        assert_eq!(out.len(), self.obs_len(), "observation buffer length");
        let bits = self.spec().config.msg_bits;
        let a = &self.agents[agent];
        let (x, y) = self.self_coordinates(a.cell);
        out[..SELF_FEATURES].fill(0.0);
        out[0] = x;
        out[1] = y;
        out[2] = f32::from(u8::from(a.carrying.is_some()));
        out[3 + a.dir as usize] = 1.0;
        out[7] = f32::from(u8::from(self.spec().layout.is_highway(a.cell)));
        let w = self.spec().layout.width;
        for (block, cell) in out[SELF_FEATURES..]
            .chunks_exact_mut(CELL_FEATURES + bits)
            .zip(self.window(agent))
        {
            block.fill(0.0);
            let (agent_id, shelf_id) = match cell {
                Some(c) => (
                    self.agent_grid[c.y * w + c.x],
                    self.shelf_grid[c.y * w + c.x],
                ),
                None => (0, 0),
            };
            if agent_id == 0 {
                block[1] = 1.0; // an empty cell reads direction UP
            } else {
                let other = agent_id as usize - 1;
                block[0] = 1.0;
                block[1 + self.agents[other].dir as usize] = 1.0;
                for (dst, &b) in block[5..5 + bits]
                    .iter_mut()
                    .zip(&self.messages[other * bits..(other + 1) * bits])
                {
                    *dst = f32::from(b);
                }
            }
            if shelf_id != 0 {
                block[5 + bits] = 1.0;
                block[6 + bits] = f32::from(u8::from(self.requested[shelf_id as usize - 1]));
            }
        }
    }

    /// Every agent's FLATTENED observation, agent-major, into `out` (n × obs_len).
    pub fn joint_observation_into(&self, out: &mut [f32]) {
        let len = self.obs_len();
        for (i, chunk) in out.chunks_exact_mut(len).enumerate().take(self.n_agents()) {
            self.observe_into(i, chunk);
        }
    }

    /// Every agent's FLATTENED observation as separate vectors.
    pub fn observations(&self) -> Vec<Vec<f32>> {
        (0..self.n_agents())
            .map(|i| {
                let mut v = vec![0.0; self.obs_len()];
                self.observe_into(i, &mut v);
                v
            })
            .collect()
    }

    /// Agent `agent`'s DICT observation (§9.2).
    pub fn dict_observation(&self, agent: usize) -> DictObservation {
        let bits = self.spec().config.msg_bits;
        let a = &self.agents[agent];
        let (x, y) = self.self_coordinates(a.cell);
        let w = self.spec().layout.width;
        let sensors = self
            .window(agent)
            .map(|cell| {
                let (agent_id, shelf_id) = match cell {
                    Some(c) => (
                        self.agent_grid[c.y * w + c.x],
                        self.shelf_grid[c.y * w + c.x],
                    ),
                    None => (0, 0),
                };
                let message = |id: u32| {
                    (bits > 0).then(|| match id {
                        0 => vec![0; bits],
                        id => {
                            let o = id as usize - 1;
                            self.messages[o * bits..(o + 1) * bits].to_vec()
                        }
                    })
                };
                DictSensor {
                    has_agent: agent_id != 0,
                    direction: match agent_id {
                        0 => 0,
                        id => self.agents[id as usize - 1].dir.code(),
                    },
                    local_message: message(agent_id),
                    has_shelf: shelf_id != 0,
                    shelf_requested: shelf_id != 0 && self.requested[shelf_id as usize - 1],
                }
            })
            .collect();
        DictObservation {
            // np.array([...], dtype=np.int32) truncates toward zero.
            location: [x as i32, y as i32],
            carrying_shelf: a.carrying.is_some(),
            direction: a.dir,
            on_highway: self.spec().layout.is_highway(a.cell),
            sensors,
        }
    }

    /// Length of one IMAGE observation: layers × (2r+1)².
    pub fn image_len(&self) -> usize {
        let side = 2 * self.spec().config.sensor_range + 1;
        self.spec().config.image_observation_layers.len() * side * side
    }

    /// The value of one global image layer at a map cell (off-map cells read 0).
    fn layer_value(&self, layer: ImageLayer, cell: Option<Cell>) -> f32 {
        let Some(c) = cell else { return 0.0 };
        let i = self.spec().layout.index(c);
        let flag = |b: bool| f32::from(u8::from(b));
        match layer {
            ImageLayer::Shelves => flag(self.shelf_grid[i] != 0),
            ImageLayer::Requests => flag(self.queue.iter().any(|&s| self.shelves[s as usize] == c)),
            ImageLayer::Agents => flag(self.agent_grid[i] != 0),
            ImageLayer::Goals => flag(self.spec().layout.goals.contains(&c)),
            ImageLayer::Accessible => flag(self.agent_grid[i] == 0),
            ImageLayer::AgentDirection | ImageLayer::AgentLoad => {
                unreachable!("refused when the config is built")
            }
        }
    }

    /// Agent `agent`'s IMAGE observation (§9.3): `[layer][row][col]`, rotated to
    /// the agent's heading when `image_observation_directional`.
    pub fn image_observation_into(&self, agent: usize, out: &mut [f32]) {
        assert_eq!(out.len(), self.image_len(), "image buffer length");
        let side = 2 * self.spec().config.sensor_range + 1;
        let cells: Vec<Option<Cell>> = self.window(agent).collect();
        let dir = if self.spec().config.image_observation_directional {
            self.agents[agent].dir
        } else {
            Direction::Up
        };
        let n = side - 1;
        for (k, &layer) in self
            .spec()
            .config
            .image_observation_layers
            .iter()
            .enumerate()
        {
            let plane = &mut out[k * side * side..(k + 1) * side * side];
            for i in 0..side {
                for j in 0..side {
                    // np.rot90 with axes (1, 2): k=1 for RIGHT, 2 for DOWN, 3 for LEFT.
                    let (si, sj) = match dir {
                        Direction::Up => (i, j),
                        Direction::Right => (j, n - i),
                        Direction::Down => (n - i, n - j),
                        Direction::Left => (n - j, i),
                    };
                    plane[i * side + j] = self.layer_value(layer, cells[si * side + sj]);
                }
            }
        }
    }

    /// IMAGE_DICT's feature vector: direction one-hot, on_highway, carrying.
    pub fn image_features(&self, agent: usize) -> [f32; 6] {
        let a = &self.agents[agent];
        let mut f = [0.0; 6];
        f[a.dir as usize] = 1.0;
        f[4] = f32::from(u8::from(self.spec().layout.is_highway(a.cell)));
        f[5] = f32::from(u8::from(a.carrying.is_some()));
        f
    }
}

/// The noise layout of a FLATTENED observation: every entry but the self x, y is
/// a 0/1 feature that the flip noise may invert; there are no entity slots to miss.
pub fn rware_obs_layout(spec: &RwareSpec) -> ObsLayout {
    ObsLayout {
        groups: Vec::new(),
        binary: (2..spec.obs_len()).collect(),
    }
}
