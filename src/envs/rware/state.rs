//! The warehouse's dynamic state (rware's `Warehouse` fields) in the reference files' form,
//! and the small value types: directions, actions (cells: [`super::cell`]).

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use thiserror::Error;

use crate::rng::numpy::Pcg64State;

pub use super::cell::Cell;
use super::config::RwareSpec;

/// A robot's heading (the package's `Direction`, same values).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum Direction {
    /// y − 1.
    #[default]
    Up = 0,
    /// y + 1.
    Down = 1,
    /// x − 1.
    Left = 2,
    /// x + 1.
    Right = 3,
}

impl Direction {
    /// All four, in value order.
    pub const ALL: [Direction; 4] = [Self::Up, Self::Down, Self::Left, Self::Right];

    /// The direction with the package's value, if any.
    pub fn from_code(code: u64) -> Option<Self> {
        Self::ALL.get(usize::try_from(code).ok()?).copied()
    }

    /// The package's value.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// After a RIGHT action: UP → RIGHT → DOWN → LEFT → UP.
    pub fn clockwise(self) -> Self {
        match self {
            Self::Up => Self::Right,
            Self::Right => Self::Down,
            Self::Down => Self::Left,
            Self::Left => Self::Up,
        }
    }

    /// After a LEFT action.
    pub fn anticlockwise(self) -> Self {
        match self {
            Self::Up => Self::Left,
            Self::Left => Self::Down,
            Self::Down => Self::Right,
            Self::Right => Self::Up,
        }
    }
}

impl Serialize for Direction {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u8(self.code())
    }
}

impl<'de> Deserialize<'de> for Direction {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = u64::deserialize(d)?;
        Self::from_code(v)
            .ok_or_else(|| serde::de::Error::custom(format!("direction {v} is not 0..3")))
    }
}

/// A robot action (the package's `Action`, same values).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum Action {
    /// Stay.
    #[default]
    Noop = 0,
    /// One cell ahead, if the collision resolution allows.
    Forward = 1,
    /// Turn anticlockwise.
    Left = 2,
    /// Turn clockwise.
    Right = 3,
    /// Pick up the shelf here, or put the carried one down (not on a highway).
    ToggleLoad = 4,
}

impl Action {
    /// All five, in value order.
    pub const ALL: [Action; 5] = [
        Self::Noop,
        Self::Forward,
        Self::Left,
        Self::Right,
        Self::ToggleLoad,
    ];

    /// The action with the package's value, if any.
    pub fn from_code(code: u64) -> Option<Self> {
        Self::ALL.get(usize::try_from(code).ok()?).copied()
    }

    /// The package's value.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The package's name.
    pub fn name(self) -> &'static str {
        ["NOOP", "FORWARD", "LEFT", "RIGHT", "TOGGLE_LOAD"][self as usize]
    }
}

/// One robot in the reference files' form (ids 1-based).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentState {
    /// Column.
    pub x: usize,
    /// Row.
    pub y: usize,
    /// Heading.
    pub dir: Direction,
    /// Id of the carried shelf (1-based), if any.
    pub carrying: Option<usize>,
    /// The TWO_STAGE flag.
    pub has_delivered: bool,
    /// The message bits (present iff `msg_bits > 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<Vec<u8>>,
}

impl AgentState {
    /// The agent's cell.
    pub fn cell(&self) -> Cell {
        Cell::new(self.x, self.y)
    }
}

/// The complete dynamic state: with the config it determines the future, RNG included.
///
/// Serde gives exactly the reference files' state object (docs/reference-format.md).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RwareState {
    /// Robots, index = id − 1.
    pub agents: Vec<AgentState>,
    /// Current cell of every shelf, index = id − 1 (a carried shelf is at its carrier).
    pub shelves: Vec<Cell>,
    /// Requested shelf ids (1-based), in queue order.
    pub request_queue: Vec<usize>,
    /// Steps since reset.
    pub cur_steps: u64,
    /// Consecutive steps without a delivery.
    pub cur_inactive_steps: u64,
    /// The env's numpy PCG64 state.
    #[serde(with = "rng_serde")]
    pub rng: Pcg64State,
}

/// `{"state": "0x..", "inc": "0x..", "has_uint32": 0|1, "uinteger": n}`.
mod rng_serde {
    use super::*;

    #[derive(Serialize, Deserialize)]
    struct Repr {
        state: String,
        inc: String,
        has_uint32: u8,
        uinteger: u32,
    }

    fn parse_hex<E: serde::de::Error>(s: &str) -> Result<u128, E> {
        let digits = s
            .strip_prefix("0x")
            .ok_or_else(|| E::custom(format!("{s:?} does not start with 0x")))?;
        u128::from_str_radix(digits, 16).map_err(|e| E::custom(format!("{s:?}: {e}")))
    }

    pub fn serialize<S: Serializer>(v: &Pcg64State, s: S) -> Result<S::Ok, S::Error> {
        Repr {
            state: format!("{:#x}", v.state),
            inc: format!("{:#x}", v.inc),
            has_uint32: u8::from(v.has_uint32),
            uinteger: v.uinteger,
        }
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Pcg64State, D::Error> {
        let r = Repr::deserialize(d)?;
        if r.has_uint32 > 1 {
            return Err(serde::de::Error::custom("has_uint32 must be 0 or 1"));
        }
        Ok(Pcg64State {
            state: parse_hex(&r.state)?,
            inc: parse_hex(&r.inc)?,
            has_uint32: r.has_uint32 == 1,
            uinteger: r.uinteger,
        })
    }
}

/// Why a state cannot be loaded into an env of a given config.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum RwareStateError {
    /// Wrong number of agents.
    #[error("the state has {got} agents, the config {expected}")]
    AgentCount {
        /// From the config.
        expected: usize,
        /// In the state.
        got: usize,
    },
    /// Wrong number of shelves.
    #[error("the state has {got} shelves, the map {expected}")]
    ShelfCount {
        /// From the map.
        expected: usize,
        /// In the state.
        got: usize,
    },
    /// Wrong queue length.
    #[error("the request queue has {got} entries, the config asks for {expected}")]
    QueueLength {
        /// From the config.
        expected: usize,
        /// In the state.
        got: usize,
    },
    /// An entity off the map.
    #[error("{what} is at ({x}, {y}), outside the {width}x{height} map")]
    OffMap {
        /// Which entity.
        what: String,
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// Map width.
        width: usize,
        /// Map height.
        height: usize,
    },
    /// Two agents or two shelves on one cell.
    #[error("{first} and {second} share cell ({x}, {y})")]
    SharedCell {
        /// One entity.
        first: String,
        /// The other.
        second: String,
        /// Column.
        x: usize,
        /// Row.
        y: usize,
    },
    /// A standing shelf on an aisle (unreachable in play).
    #[error("shelf {0} stands on a highway cell; standing shelves are only ever on shelf cells")]
    ShelfOnHighway(usize),
    /// A carried shelf id out of range, carried twice, or not at its carrier.
    #[error("agent {agent} carries shelf {shelf}, which {why}")]
    BadCarry {
        /// Agent id.
        agent: usize,
        /// Shelf id.
        shelf: usize,
        /// What is wrong.
        why: &'static str,
    },
    /// A queue entry out of range or repeated.
    #[error("request queue entry {0} is not a shelf id or is repeated")]
    BadQueueEntry(usize),
    /// Wrong message length or a bit other than 0/1.
    #[error("agent {agent}: the message must be {bits} bits of 0 or 1")]
    BadMessage {
        /// Agent id.
        agent: usize,
        /// Expected bits.
        bits: usize,
    },
}

impl RwareState {
    /// Checks the invariants of play (what rware's `step` preserves) against a config.
    pub fn validate(&self, spec: &RwareSpec) -> Result<(), RwareStateError> {
        let l = &spec.layout;
        let c = &spec.config;
        if self.agents.len() != c.n_agents {
            return Err(RwareStateError::AgentCount {
                expected: c.n_agents,
                got: self.agents.len(),
            });
        }
        if self.shelves.len() != l.n_shelves() {
            return Err(RwareStateError::ShelfCount {
                expected: l.n_shelves(),
                got: self.shelves.len(),
            });
        }
        if self.request_queue.len() != c.request_queue_size {
            return Err(RwareStateError::QueueLength {
                expected: c.request_queue_size,
                got: self.request_queue.len(),
            });
        }
        let off_map = |what: String, cell: Cell| RwareStateError::OffMap {
            what,
            x: cell.x,
            y: cell.y,
            width: l.width,
            height: l.height,
        };
        let mut agent_at = vec![0usize; l.height * l.width];
        for (i, a) in self.agents.iter().enumerate() {
            let cell = a.cell();
            if !l.contains(cell) {
                return Err(off_map(format!("agent {}", i + 1), cell));
            }
            let slot = &mut agent_at[l.index(cell)];
            if *slot != 0 {
                return Err(RwareStateError::SharedCell {
                    first: format!("agent {slot}"),
                    second: format!("agent {}", i + 1),
                    x: cell.x,
                    y: cell.y,
                });
            }
            *slot = i + 1;
            let bits_ok = match &a.message {
                None => c.msg_bits == 0,
                Some(m) => m.len() == c.msg_bits && c.msg_bits > 0 && m.iter().all(|&b| b <= 1),
            };
            if !bits_ok {
                return Err(RwareStateError::BadMessage {
                    agent: i + 1,
                    bits: c.msg_bits,
                });
            }
        }
        let mut carrier = vec![0usize; self.shelves.len()];
        for (i, a) in self.agents.iter().enumerate() {
            let Some(shelf) = a.carrying else { continue };
            let bad = |why| RwareStateError::BadCarry {
                agent: i + 1,
                shelf,
                why,
            };
            if shelf == 0 || shelf > self.shelves.len() {
                return Err(bad("does not exist"));
            }
            if carrier[shelf - 1] != 0 {
                return Err(bad("another agent carries too"));
            }
            carrier[shelf - 1] = i + 1;
            if self.shelves[shelf - 1] != a.cell() {
                return Err(bad("is not at the agent's cell"));
            }
        }
        let mut shelf_at = vec![0usize; l.height * l.width];
        for (i, &cell) in self.shelves.iter().enumerate() {
            if !l.contains(cell) {
                return Err(off_map(format!("shelf {}", i + 1), cell));
            }
            let slot = &mut shelf_at[l.index(cell)];
            if *slot != 0 {
                return Err(RwareStateError::SharedCell {
                    first: format!("shelf {slot}"),
                    second: format!("shelf {}", i + 1),
                    x: cell.x,
                    y: cell.y,
                });
            }
            *slot = i + 1;
            if carrier[i] == 0 && l.is_highway(cell) {
                return Err(RwareStateError::ShelfOnHighway(i + 1));
            }
        }
        let mut queued = vec![false; self.shelves.len()];
        for &id in &self.request_queue {
            if id == 0 || id > self.shelves.len() || queued[id - 1] {
                return Err(RwareStateError::BadQueueEntry(id));
            }
            queued[id - 1] = true;
        }
        Ok(())
    }
}
