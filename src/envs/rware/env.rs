//! The exact warehouse: `reset(seed)` bit-exact with numpy (rware's `reset` and `_make_layout_*`)
//! and `step` (§8), with the occupancy grids kept as a cache.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rng::numpy::NumpyGenerator;

use super::collision::{CollisionResolver, TieStats};
use super::config::{RewardType, RwareConfig, RwareConfigError, RwareSpec};
use super::state::{Action, AgentState, Cell, Direction, RwareState, RwareStateError};

/// One robot as the env keeps it (shelf index 0-based).
#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) struct Agent {
    pub cell: Cell,
    pub dir: Direction,
    pub carrying: Option<u32>,
    pub has_delivered: bool,
}

/// One delivery of a step, in goal order (docs/reference-format.md; ids 1-based).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Delivery {
    /// The goal cell.
    pub goal: Cell,
    /// The delivered shelf's id.
    pub shelf: usize,
    /// The carrier's id (it keeps the shelf).
    pub agent: usize,
    /// The queue position that was replaced.
    pub queue_index: usize,
    /// The newly requested shelf's id.
    pub new_request: usize,
}

/// What a step returned besides the per-agent vectors (see [`RwareEnv::rewards`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepOutcome {
    /// The package's `done` (inactivity or step limit; never truncation).
    pub done: bool,
    /// Deliveries this step (0, 1 or 2 on the presets).
    pub deliveries: usize,
}

/// A joint action the env cannot take.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum RwareStepError {
    /// Wrong number of actions.
    #[error("expected {expected} actions (one per agent), got {got}")]
    ActionCount {
        /// Agents.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// Wrong number of message bits.
    #[error("expected {expected} message bits ({agents} agents x {bits} bits), got {got}")]
    MessageCount {
        /// n × msg_bits.
        expected: usize,
        /// Agents.
        agents: usize,
        /// Bits per agent.
        bits: usize,
        /// Given.
        got: usize,
    },
    /// A message bit other than 0 or 1.
    #[error("agent {agent}: message bit {value} is not 0 or 1")]
    BadBit {
        /// Agent id.
        agent: usize,
        /// The value.
        value: u8,
    },
}

/// Where a delivery's new request comes from.
enum Redraw<'a> {
    /// The env's numpy generator (the package's behaviour).
    Numpy,
    /// A caller's draw: an index into the candidates.
    Custom(&'a mut dyn FnMut(usize) -> usize),
}

/// The Multi-Robot Warehouse, step for step `rware==2.0.0`.
#[derive(Clone, Debug)]
pub struct RwareEnv {
    spec: RwareSpec,
    rng: NumpyGenerator,
    pub(super) agents: Vec<Agent>,
    /// `msg_bits` per agent, flat.
    pub(super) messages: Vec<u8>,
    pub(super) shelves: Vec<Cell>,
    pub(super) queue: Vec<u32>,
    /// `requested[s]`: shelf s is in the queue (kept in step with `queue`).
    pub(super) requested: Vec<bool>,
    cur_steps: u64,
    cur_inactive_steps: u64,
    /// Agent id (1-based) or 0 per cell.
    pub(super) agent_grid: Vec<u32>,
    /// Shelf id (1-based) or 0 per cell.
    pub(super) shelf_grid: Vec<u32>,
    resolver: CollisionResolver,
    starts: Vec<Cell>,
    targets: Vec<Cell>,
    effective: Vec<Action>,
    rewards: Vec<f64>,
    deliveries: Vec<Delivery>,
    scratch: Vec<usize>,
}

impl RwareEnv {
    /// A new env, reset with `seed` (gymnasium's `reset(seed=seed)`).
    pub fn new(spec: RwareSpec, seed: u64) -> Self {
        let cells = spec.layout.height * spec.layout.width;
        let n = spec.config.n_agents;
        let s = spec.layout.n_shelves();
        let mut env = Self {
            rng: NumpyGenerator::from_seed(seed),
            agents: Vec::with_capacity(n),
            messages: vec![0; n * spec.config.msg_bits],
            shelves: Vec::with_capacity(s),
            queue: Vec::with_capacity(spec.config.request_queue_size),
            requested: vec![false; s],
            cur_steps: 0,
            cur_inactive_steps: 0,
            agent_grid: vec![0; cells],
            shelf_grid: vec![0; cells],
            resolver: CollisionResolver::new(spec.layout.width, spec.layout.height),
            starts: Vec::with_capacity(n),
            targets: Vec::with_capacity(n),
            effective: vec![Action::Noop; n],
            rewards: vec![0.0; n],
            deliveries: Vec::with_capacity(spec.layout.goals.len()),
            scratch: Vec::new(),
            spec,
        };
        env.reset(Some(seed));
        env
    }

    /// Validates `config` and builds a new env reset with `seed`.
    pub fn from_config(config: &RwareConfig, seed: u64) -> Result<Self, RwareConfigError> {
        Ok(Self::new(config.build()?, seed))
    }

    /// The config and map.
    pub fn spec(&self) -> &RwareSpec {
        &self.spec
    }

    /// Number of agents.
    pub fn n_agents(&self) -> usize {
        self.agents.len()
    }

    /// The env's numpy generator.
    pub fn np_random(&self) -> &NumpyGenerator {
        &self.rng
    }

    /// `reset(seed)`: a given seed replaces the generator; `None` keeps it (rware's `reset`).
    pub fn reset(&mut self, seed: Option<u64>) {
        if let Some(seed) = seed {
            self.rng = NumpyGenerator::from_seed(seed);
        }
        self.cur_steps = 0;
        self.cur_inactive_steps = 0;
        let layout = &self.spec.layout;
        self.shelves.clear();
        self.shelves.extend_from_slice(&layout.shelf_home);
        let n = self.spec.config.n_agents;
        let width = layout.width;
        let cells = layout.height * width;
        self.rng
            .choice_without_replacement(cells, n, &mut self.scratch)
            .expect("validated: n_agents <= cells");
        self.agents.clear();
        for &flat in &self.scratch {
            self.agents.push(Agent {
                cell: Cell::new(flat % width, flat / width),
                dir: Direction::Up,
                carrying: None,
                has_delivered: false,
            });
        }
        for agent in &mut self.agents {
            agent.dir = Direction::from_code(self.rng.bounded(3)).expect("0..=3");
        }
        self.messages.fill(0);
        self.rebuild_grids();
        let s = self.shelves.len();
        self.rng
            .choice_without_replacement(s, self.spec.config.request_queue_size, &mut self.scratch)
            .expect("validated: queue < shelves");
        self.queue.clear();
        self.queue.extend(self.scratch.iter().map(|&i| i as u32));
        self.sync_requested();
        self.effective.fill(Action::Noop);
        self.rewards.fill(0.0);
        self.deliveries.clear();
    }

    fn sync_requested(&mut self) {
        self.requested.fill(false);
        for &s in &self.queue {
            self.requested[s as usize] = true;
        }
    }

    /// `_recalc_grid`: shelves, then agents.
    fn rebuild_grids(&mut self) {
        let w = self.spec.layout.width;
        self.agent_grid.fill(0);
        self.shelf_grid.fill(0);
        for (i, c) in self.shelves.iter().enumerate() {
            self.shelf_grid[c.y * w + c.x] = i as u32 + 1;
        }
        for (i, a) in self.agents.iter().enumerate() {
            self.agent_grid[a.cell.y * w + a.cell.x] = i as u32 + 1;
        }
    }

    /// The cell one step ahead, clamped into the map.
    fn ahead(&self, cell: Cell, dir: Direction) -> Cell {
        let l = &self.spec.layout;
        match dir {
            Direction::Up => Cell::new(cell.x, cell.y.saturating_sub(1)),
            Direction::Down => Cell::new(cell.x, (cell.y + 1).min(l.height - 1)),
            Direction::Left => Cell::new(cell.x.saturating_sub(1), cell.y),
            Direction::Right => Cell::new((cell.x + 1).min(l.width - 1), cell.y),
        }
    }

    /// `step` without message bits (`msg_bits == 0`, or keep the bits at zero).
    pub fn step(&mut self, actions: &[Action]) -> Result<StepOutcome, RwareStepError> {
        if self.spec.config.msg_bits == 0 {
            self.step_with_messages(actions, &[])
        } else {
            let zeros = vec![0; self.messages.len()];
            self.step_with_messages(actions, &zeros)
        }
    }

    /// `step` with each agent's message bits (`n × msg_bits`, flat, agent-major).
    ///
    /// The bits are stored first, so this step's observations already show them.
    pub fn step_with_messages(
        &mut self,
        actions: &[Action],
        messages: &[u8],
    ) -> Result<StepOutcome, RwareStepError> {
        self.step_inner(actions, messages, Redraw::Numpy)
    }

    /// `step` with the new request after a delivery drawn by `redraw(count)`
    /// (an index into the `count` unrequested shelves, in id order) instead of
    /// the env's numpy stream. Particles carry their own stream, so the filter's
    /// scalar reference path steps them through this.
    pub fn step_with_redraw(
        &mut self,
        actions: &[Action],
        messages: &[u8],
        redraw: &mut dyn FnMut(usize) -> usize,
    ) -> Result<StepOutcome, RwareStepError> {
        self.step_inner(actions, messages, Redraw::Custom(redraw))
    }

    fn step_inner(
        &mut self,
        actions: &[Action],
        messages: &[u8],
        mut redraw: Redraw<'_>,
    ) -> Result<StepOutcome, RwareStepError> {
        let n = self.agents.len();
        let bits = self.spec.config.msg_bits;
        if actions.len() != n {
            return Err(RwareStepError::ActionCount {
                expected: n,
                got: actions.len(),
            });
        }
        if messages.len() != n * bits {
            return Err(RwareStepError::MessageCount {
                expected: n * bits,
                agents: n,
                bits,
                got: messages.len(),
            });
        }
        if let Some(pos) = messages.iter().position(|&b| b > 1) {
            return Err(RwareStepError::BadBit {
                agent: pos / bits.max(1) + 1,
                value: messages[pos],
            });
        }
        self.messages.copy_from_slice(messages);
        let w = self.spec.layout.width;

        // §8.1 intended targets, with loaded-agent cancellation on the start-of-step grid.
        self.effective.copy_from_slice(actions);
        self.starts.clear();
        self.targets.clear();
        for (i, &action) in actions.iter().enumerate() {
            let a = &self.agents[i];
            let start = a.cell;
            let mut target = if action == Action::Forward {
                self.ahead(start, a.dir)
            } else {
                start
            };
            if a.carrying.is_some() && target != start {
                let t = target.y * w + target.x;
                let other = self.agent_grid[t];
                let carrier_there =
                    other != 0 && self.agents[other as usize - 1].carrying.is_some();
                if self.shelf_grid[t] != 0 && !carrier_there {
                    self.effective[i] = Action::Noop;
                    target = start;
                }
            }
            self.starts.push(start);
            self.targets.push(target);
        }

        // §8.2 collision resolution.
        let committed = self.resolver.resolve(&self.starts, &self.targets);
        for (eff, &ok) in self.effective.iter_mut().zip(committed) {
            if !ok {
                debug_assert_eq!(*eff, Action::Forward, "only movers can fail");
                *eff = Action::Noop;
            }
        }

        // §8.3 carry out, in id order.
        self.rewards.fill(0.0);
        let two_stage = self.spec.config.reward_type == RewardType::TwoStage;
        for i in 0..n {
            match self.effective[i] {
                Action::Forward => {
                    let target = self.targets[i];
                    let agent = &mut self.agents[i];
                    agent.cell = target;
                    if let Some(s) = agent.carrying {
                        self.shelves[s as usize] = target;
                    }
                }
                Action::Left => self.agents[i].dir = self.agents[i].dir.anticlockwise(),
                Action::Right => self.agents[i].dir = self.agents[i].dir.clockwise(),
                Action::ToggleLoad => {
                    let cell = self.agents[i].cell;
                    if self.agents[i].carrying.is_none() {
                        let s = self.shelf_grid[cell.y * w + cell.x];
                        if s != 0 {
                            self.agents[i].carrying = Some(s - 1);
                        }
                    } else if !self.spec.layout.is_highway(cell) {
                        let agent = &mut self.agents[i];
                        agent.carrying = None;
                        if agent.has_delivered && two_stage {
                            self.rewards[i] += 0.5;
                        }
                        agent.has_delivered = false;
                    }
                }
                Action::Noop => {}
            }
        }
        self.rebuild_grids();

        // §8.4 deliveries in goal order, replacement drawn from the env's stream.
        self.deliveries.clear();
        for g in 0..self.spec.layout.goals.len() {
            let goal = self.spec.layout.goals[g];
            let cell = goal.y * w + goal.x;
            let shelf_id = self.shelf_grid[cell];
            if shelf_id == 0 || !self.requested[shelf_id as usize - 1] {
                continue;
            }
            let shelf = shelf_id - 1;
            let candidates = self.shelves.len() - self.queue.len();
            let pick = match &mut redraw {
                Redraw::Numpy => self.rng.bounded(candidates as u64 - 1) as usize,
                Redraw::Custom(f) => f(candidates),
            };
            let new_request = (0..self.shelves.len() as u32)
                .filter(|&s| !self.requested[s as usize])
                .nth(pick)
                .expect("pick < number of candidates");
            let queue_index = self
                .queue
                .iter()
                .position(|&s| s == shelf)
                .expect("requested shelves are in the queue");
            self.queue[queue_index] = new_request;
            self.requested[shelf as usize] = false;
            self.requested[new_request as usize] = true;
            let agent_id = self.agent_grid[cell] as usize;
            match self.spec.config.reward_type {
                RewardType::Global => self.rewards.iter_mut().for_each(|r| *r += 1.0),
                RewardType::Individual => self.rewards[agent_id - 1] += 1.0,
                RewardType::TwoStage => {
                    self.agents[agent_id - 1].has_delivered = true;
                    self.rewards[agent_id - 1] += 0.5;
                }
            }
            self.deliveries.push(Delivery {
                goal,
                shelf: shelf_id as usize,
                agent: agent_id,
                queue_index,
                new_request: new_request as usize + 1,
            });
        }

        // §8.6 termination: truthiness, so 0 disables a limit.
        if self.deliveries.is_empty() {
            self.cur_inactive_steps += 1;
        } else {
            self.cur_inactive_steps = 0;
        }
        self.cur_steps += 1;
        let hit = |limit: Option<u64>, count: u64| limit.is_some_and(|l| l > 0 && count >= l);
        let done = hit(
            self.spec.config.max_inactivity_steps,
            self.cur_inactive_steps,
        ) || hit(self.spec.config.max_steps, self.cur_steps);
        Ok(StepOutcome {
            done,
            deliveries: self.deliveries.len(),
        })
    }

    /// Rewards of the last step (float64, multiples of 0.5).
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// The actions the last step carried out (lost or cancelled moves became NOOP).
    pub fn effective_actions(&self) -> &[Action] {
        &self.effective
    }

    /// The last step's deliveries, in goal order.
    pub fn deliveries(&self) -> &[Delivery] {
        &self.deliveries
    }

    /// How often the collision tie rules were needed since this env was built.
    pub fn tie_stats(&self) -> TieStats {
        self.resolver.tie_stats()
    }

    /// Steps since reset.
    pub fn cur_steps(&self) -> u64 {
        self.cur_steps
    }

    /// Agent i's cell.
    pub fn agent_cell(&self, agent: usize) -> Cell {
        self.agents[agent].cell
    }

    /// Agent i's heading.
    pub fn agent_dir(&self, agent: usize) -> Direction {
        self.agents[agent].dir
    }

    /// Id (1-based) of the shelf agent i carries.
    pub fn agent_carrying(&self, agent: usize) -> Option<usize> {
        self.agents[agent].carrying.map(|s| s as usize + 1)
    }

    /// Current shelf cells, index = id − 1.
    pub fn shelf_cells(&self) -> &[Cell] {
        &self.shelves
    }

    /// Whether shelf id `shelf` (1-based) is requested.
    pub fn is_requested(&self, shelf: usize) -> bool {
        self.requested[shelf - 1]
    }

    /// Requested shelf ids (1-based), in queue order.
    pub fn request_queue(&self) -> impl Iterator<Item = usize> + '_ {
        self.queue.iter().map(|&s| s as usize + 1)
    }

    /// Agent id (1-based) at a cell, if any.
    pub fn agent_at(&self, cell: Cell) -> Option<usize> {
        let id = self.agent_grid[self.spec.layout.index(cell)];
        (id != 0).then_some(id as usize)
    }

    /// Shelf id (1-based) at a cell, standing or carried, if any.
    pub fn shelf_at(&self, cell: Cell) -> Option<usize> {
        let id = self.shelf_grid[self.spec.layout.index(cell)];
        (id != 0).then_some(id as usize)
    }

    /// Id (1-based) of a shelf standing (not carried) at a cell, if any.
    pub fn standing_shelf_at(&self, cell: Cell) -> Option<usize> {
        let shelf = self.shelf_at(cell)?;
        let carried = self
            .agent_at(cell)
            .is_some_and(|a| self.agent_carrying(a - 1) == Some(shelf));
        (!carried).then_some(shelf)
    }

    /// The complete dynamic state, in the reference files' form.
    pub fn state(&self) -> RwareState {
        let bits = self.spec.config.msg_bits;
        RwareState {
            agents: self
                .agents
                .iter()
                .enumerate()
                .map(|(i, a)| AgentState {
                    x: a.cell.x,
                    y: a.cell.y,
                    dir: a.dir,
                    carrying: a.carrying.map(|s| s as usize + 1),
                    has_delivered: a.has_delivered,
                    message: (bits > 0).then(|| self.messages[i * bits..(i + 1) * bits].to_vec()),
                })
                .collect(),
            shelves: self.shelves.clone(),
            request_queue: self.request_queue().collect(),
            cur_steps: self.cur_steps,
            cur_inactive_steps: self.cur_inactive_steps,
            rng: self.rng.state(),
        }
    }

    /// Loads a state (RNG included) after checking it against the config.
    pub fn set_state(&mut self, state: &RwareState) -> Result<(), RwareStateError> {
        state.validate(&self.spec)?;
        let bits = self.spec.config.msg_bits;
        self.agents.clear();
        for (i, a) in state.agents.iter().enumerate() {
            self.agents.push(Agent {
                cell: a.cell(),
                dir: a.dir,
                carrying: a.carrying.map(|s| s as u32 - 1),
                has_delivered: a.has_delivered,
            });
            if let Some(m) = &a.message {
                self.messages[i * bits..(i + 1) * bits].copy_from_slice(m);
            }
        }
        self.shelves.clear();
        self.shelves.extend_from_slice(&state.shelves);
        self.queue.clear();
        self.queue
            .extend(state.request_queue.iter().map(|&s| s as u32 - 1));
        self.sync_requested();
        self.cur_steps = state.cur_steps;
        self.cur_inactive_steps = state.cur_inactive_steps;
        self.rng = NumpyGenerator::from_state(state.rng);
        self.rebuild_grids();
        Ok(())
    }
}
