//! pfmarl's own warehouse agent (rware ships none): fetch the nearest requested
//! shelf, carry it to the nearest goal, put it back on the nearest free shelf cell.
//!
//! Paths are breadth-first over the map, ignoring other robots (the env's
//! collision rules sort them out); a loaded robot avoids standing shelves, as
//! the env forces it to. Ties between equally short moves are broken by the
//! caller's seeded stream, so a run is reproducible. See `docs/rware.md`.

use std::collections::VecDeque;

use rand_xoshiro::rand_core::Rng;

use super::env::RwareEnv;
use super::state::{Action, Cell, Direction};
use crate::rng::uniform_index;

/// What the robot is heading for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Goal {
    /// An unloaded robot walks to a requested standing shelf.
    Fetch(Cell),
    /// A loaded robot with a requested shelf walks to a goal cell.
    Deliver(Cell),
    /// A loaded robot with an unrequested shelf walks to a free shelf cell.
    Return(Cell),
    /// Nothing useful to do (no requested shelf is free).
    Idle,
}

/// Reusable BFS scratch for [`decide`].
#[derive(Clone, Debug, Default)]
pub struct HeuristicScratch {
    dist: Vec<u32>,
    queue: VecDeque<Cell>,
}

const FAR: u32 = u32::MAX;

fn neighbour(env: &RwareEnv, c: Cell, d: Direction) -> Option<Cell> {
    let l = &env.spec().layout;
    match d {
        Direction::Up => (c.y > 0).then(|| Cell::new(c.x, c.y - 1)),
        Direction::Down => (c.y + 1 < l.height).then(|| Cell::new(c.x, c.y + 1)),
        Direction::Left => (c.x > 0).then(|| Cell::new(c.x - 1, c.y)),
        Direction::Right => (c.x + 1 < l.width).then(|| Cell::new(c.x + 1, c.y)),
    }
}

/// Where agent `agent` is heading, from the full state of `env`.
pub fn goal_of(env: &RwareEnv, agent: usize, scratch: &mut HeuristicScratch) -> Goal {
    let here = env.agent_cell(agent);
    let l = &env.spec().layout;
    match env.agent_carrying(agent) {
        None => {
            let carried: Vec<usize> = (0..env.n_agents())
                .filter_map(|a| env.agent_carrying(a))
                .collect();
            let targets: Vec<Cell> = env
                .request_queue()
                .filter(|s| !carried.contains(s))
                .map(|s| env.shelf_cells()[s - 1])
                .collect();
            nearest(env, here, &targets, false, scratch).map_or(Goal::Idle, Goal::Fetch)
        }
        Some(s) if env.is_requested(s) => {
            nearest(env, here, &l.goals, true, scratch).map_or(Goal::Idle, Goal::Deliver)
        }
        Some(_) => {
            let free: Vec<Cell> = l
                .highways
                .iter()
                .enumerate()
                .filter(|&(i, &h)| {
                    let c = Cell::new(i % l.width, i / l.width);
                    !h && (c == here || env.shelf_at(c).is_none())
                })
                .map(|(i, _)| Cell::new(i % l.width, i / l.width))
                .collect();
            nearest(env, here, &free, true, scratch).map_or(Goal::Idle, Goal::Return)
        }
    }
}

/// Whether a robot (loaded or not) may enter `c` by the env's rules, ignoring
/// robots: a loaded one never enters a standing shelf's cell (carried shelves move on).
fn passable(env: &RwareEnv, c: Cell, loaded: bool, from_agent_cell: Cell) -> bool {
    !loaded || c == from_agent_cell || env.standing_shelf_at(c).is_none()
}

/// Breadth-first distances to `to` (entering cells by the passability rule).
fn distances_to(env: &RwareEnv, to: Cell, loaded: bool, own: Cell, scratch: &mut HeuristicScratch) {
    let l = &env.spec().layout;
    scratch.dist.clear();
    scratch.dist.resize(l.width * l.height, FAR);
    scratch.queue.clear();
    scratch.dist[l.index(to)] = 0;
    scratch.queue.push_back(to);
    while let Some(c) = scratch.queue.pop_front() {
        // A robot steps from n into c, so c must be enterable; n is where it stands.
        if !passable(env, c, loaded, own) {
            continue;
        }
        let d = scratch.dist[l.index(c)];
        for dir in Direction::ALL {
            if let Some(n) = neighbour(env, c, dir) {
                let i = l.index(n);
                if scratch.dist[i] == FAR {
                    scratch.dist[i] = d + 1;
                    scratch.queue.push_back(n);
                }
            }
        }
    }
}

/// The reachable target with the shortest path from `from` (first in list order on ties).
fn nearest(
    env: &RwareEnv,
    from: Cell,
    targets: &[Cell],
    loaded: bool,
    scratch: &mut HeuristicScratch,
) -> Option<Cell> {
    distances_to(env, from, loaded, from, scratch);
    let l = &env.spec().layout;
    targets
        .iter()
        .copied()
        .filter(|&t| scratch.dist[l.index(t)] != FAR && passable(env, t, loaded, from))
        .min_by_key(|&t| scratch.dist[l.index(t)])
}

/// The heuristic action for `agent`, ties broken by `rng`.
pub fn decide(
    env: &RwareEnv,
    agent: usize,
    rng: &mut impl Rng,
    scratch: &mut HeuristicScratch,
) -> Action {
    let here = env.agent_cell(agent);
    let goal = goal_of(env, agent, scratch);
    let loaded = env.agent_carrying(agent).is_some();
    let target = match goal {
        Goal::Idle => return Action::Noop,
        Goal::Fetch(t) | Goal::Return(t) if t == here => return Action::ToggleLoad,
        Goal::Deliver(t) if t == here => return Action::Noop, // delivered on arrival; wait for the swap
        Goal::Fetch(t) | Goal::Deliver(t) | Goal::Return(t) => t,
    };
    distances_to(env, target, loaded, here, scratch);
    let l = &env.spec().layout;
    let own = scratch.dist[l.index(here)];
    let mut best = [Direction::Up; 4];
    let mut n_best = 0;
    for dir in Direction::ALL {
        let closer = neighbour(env, here, dir)
            .is_some_and(|n| scratch.dist[l.index(n)] < own && passable(env, n, loaded, here));
        if closer {
            best[n_best] = dir;
            n_best += 1;
        }
    }
    if n_best == 0 {
        return Action::Noop;
    }
    let facing = env.agent_dir(agent);
    if best[..n_best].contains(&facing) {
        return Action::Forward;
    }
    let want = best[uniform_index(rng, n_best)];
    turn_towards(facing, want, rng)
}

/// The heuristic for every agent, with a way out of deadlocks.
///
/// Paths ignore other robots, so two robots can block each other forever (face
/// to face in a one-wide shelf row). A robot whose FORWARD has failed
/// [`UNBLOCK_AFTER`] times in a row yields unless the robot in its way has a
/// higher id: it wanders off for 1 to [`MAX_DETOUR_MOVES`] random free cells
/// (seeded), then replans. The fixed priority keeps two yielding robots from
/// backing off in step forever in a one-wide aisle.
#[derive(Clone, Debug, Default)]
pub struct RwareHeuristic {
    scratch: HeuristicScratch,
    intended: Vec<Action>,
    blocked: Vec<u32>,
    /// Per robot: heading of the current detour move, moves left, steps left.
    detour: Vec<Option<(Direction, u8, u8)>>,
    /// Per robot: detour moves still to pick once the current move lands.
    remaining: Vec<u8>,
}

/// Failed FORWARDs in a row before a robot steps aside.
pub const UNBLOCK_AFTER: u32 = 2;
/// The longest detour, in moves.
pub const MAX_DETOUR_MOVES: usize = 4;
/// Steps one detour move may take (up to two turns and the move).
const STEPS_PER_MOVE: u8 = 3;

/// The turn from `facing` towards `want` (either turn when facing away).
fn turn_towards(facing: Direction, want: Direction, rng: &mut impl Rng) -> Action {
    let right =
        facing.clockwise() == want || (facing.anticlockwise() != want && rng.next_u64() & 1 == 0);
    if right { Action::Right } else { Action::Left }
}

impl RwareHeuristic {
    /// A heuristic with empty memory (call [`Self::reset`] at episode starts).
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the blocked counters and detours (a new episode).
    pub fn reset(&mut self) {
        self.intended.clear();
        self.blocked.clear();
        self.detour.clear();
        self.remaining.clear();
    }

    /// One joint action into `out` (length n), after the env's last step.
    pub fn act_into(&mut self, env: &RwareEnv, rng: &mut impl Rng, out: &mut [Action]) {
        self.act_on(env, env.effective_actions(), rng, out);
    }

    /// One joint action planned on `belief` (a state the agents believe in, e.g. a
    /// filter estimate loaded into an env), where `last_effective` are the actions
    /// the real env carried out last step (a robot knows whether it moved).
    pub fn act_on(
        &mut self,
        belief: &RwareEnv,
        last_effective: &[Action],
        rng: &mut impl Rng,
        out: &mut [Action],
    ) {
        let env = belief;
        let n = env.n_agents();
        if self.intended.len() != n {
            self.intended = vec![Action::Noop; n];
            self.blocked = vec![0; n];
            self.detour = vec![None; n];
            self.remaining = vec![0; n];
        }
        for (i, slot) in out.iter_mut().enumerate().take(n) {
            let failed = self.intended[i] == Action::Forward && last_effective[i] == Action::Noop;
            self.blocked[i] = if failed { self.blocked[i] + 1 } else { 0 };
            if self.blocked[i] >= UNBLOCK_AFTER {
                self.blocked[i] = 0;
                let here = env.agent_cell(i);
                let blocker = neighbour(env, here, env.agent_dir(i)).and_then(|c| env.agent_at(c));
                if blocker.is_none_or(|b| b - 1 < i) {
                    let moves = 1 + uniform_index(rng, MAX_DETOUR_MOVES) as u8;
                    self.detour[i] = self.pick_detour(env, i, rng, moves);
                }
            }
            let action = match self.detour[i] {
                Some((want, moves, steps)) => {
                    let facing = env.agent_dir(i);
                    if facing == want {
                        // Drive; the next move (if any) is picked after this one lands.
                        self.detour[i] = None;
                        if moves > 1 {
                            self.pending_moves(i, moves - 1);
                        }
                        Action::Forward
                    } else if steps <= 1 {
                        self.detour[i] = None;
                        decide(env, i, rng, &mut self.scratch)
                    } else {
                        self.detour[i] = Some((want, moves, steps - 1));
                        turn_towards(facing, want, rng)
                    }
                }
                None if self.remaining[i] > 0 => {
                    let moves = self.remaining[i];
                    self.remaining[i] = 0;
                    self.detour[i] = self.pick_detour(env, i, rng, moves);
                    match self.detour[i] {
                        Some((want, ..)) if want == env.agent_dir(i) => {
                            self.detour[i] = None;
                            if moves > 1 {
                                self.pending_moves(i, moves - 1);
                            }
                            Action::Forward
                        }
                        Some((want, ..)) => turn_towards(env.agent_dir(i), want, rng),
                        None => decide(env, i, rng, &mut self.scratch),
                    }
                }
                None => decide(env, i, rng, &mut self.scratch),
            };
            self.intended[i] = action;
            *slot = action;
        }
    }

    fn pending_moves(&mut self, agent: usize, moves: u8) {
        self.remaining[agent] = moves;
    }

    /// A random neighbouring cell the robot may enter and no robot stands on.
    fn pick_detour(
        &self,
        env: &RwareEnv,
        agent: usize,
        rng: &mut impl Rng,
        moves: u8,
    ) -> Option<(Direction, u8, u8)> {
        let here = env.agent_cell(agent);
        let loaded = env.agent_carrying(agent).is_some();
        let mut options = [Direction::Up; 4];
        let mut k = 0;
        for dir in Direction::ALL {
            let free = neighbour(env, here, dir)
                .is_some_and(|c| env.agent_at(c).is_none() && passable(env, c, loaded, here));
            if free {
                options[k] = dir;
                k += 1;
            }
        }
        (k > 0).then(|| (options[uniform_index(rng, k)], moves, STEPS_PER_MOVE))
    }
}
