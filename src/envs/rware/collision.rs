//! rware's collision resolution (its `step` does it through networkx) over the move graph,
//! without networkx.
//!
//! Every agent adds one edge `own cell → target`, so each weakly connected
//! component has exactly one terminal: a cycle (self-loops included) or a sink
//! cell. Self-loops commit their agent and block the queue behind it; 2-cycles
//! freeze their component; longer cycles rotate; a tree into a sink moves the
//! train with the longest queue. Ties between equally deep queues are decided
//! by the node order networkx happens to iterate: insertion order when the
//! component is at least half the graph, else the order of a CPython set
//! ([`super::pyset`]). That order is computed only when such a tie occurs.

use super::pyset::{PySetOrder, tuple_hash};
use super::state::Cell;

const NONE: u32 = u32::MAX;

/// How often the tie rules were needed (for diagnostics and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TieStats {
    /// Ties decided by graph insertion order (component ≥ half the graph).
    pub by_insertion_order: u32,
    /// Ties decided by the emulated CPython set order.
    pub by_set_order: u32,
    /// Of those, ties where insertion order would have picked another agent.
    pub set_order_differs: u32,
}

/// Reusable scratch for [`CollisionResolver::resolve`]; allocates only while growing.
#[derive(Clone, Debug, Default)]
pub struct CollisionResolver {
    width: usize,
    node_of_cell: Vec<u32>,
    nodes: Vec<Cell>,
    succ: Vec<u32>,
    agent_of: Vec<u32>,
    pred_start: Vec<u32>,
    preds: Vec<u32>,
    fill: Vec<u32>,
    seen: Vec<bool>,
    walk_mark: Vec<u32>,
    component: Vec<u32>,
    tree: Vec<u32>,
    depth: Vec<u32>,
    rank: Vec<u32>,
    set_a: PySetOrder,
    set_b: PySetOrder,
    committed: Vec<bool>,
    stats: TieStats,
}

impl CollisionResolver {
    /// Scratch for a `width × height` map.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            node_of_cell: vec![NONE; width * height],
            ..Self::default()
        }
    }

    /// Scratch for a `width × height` map sized for `agents` agents up front, so that
    /// resolving never allocates (a particle filter's steady state must not).
    pub fn for_agents(width: usize, height: usize, agents: usize) -> Self {
        let nodes = 2 * agents + 1;
        let v = || Vec::<u32>::with_capacity(nodes);
        Self {
            width,
            node_of_cell: vec![NONE; width * height],
            nodes: Vec::with_capacity(nodes),
            succ: v(),
            agent_of: v(),
            pred_start: v(),
            preds: v(),
            fill: v(),
            seen: Vec::with_capacity(nodes),
            walk_mark: v(),
            component: v(),
            tree: v(),
            depth: v(),
            rank: v(),
            set_a: PySetOrder::with_room(nodes),
            set_b: PySetOrder::with_room(nodes),
            committed: Vec::with_capacity(nodes),
            stats: TieStats::default(),
        }
    }

    /// Which agents may carry out their action: `committed[i]` for agent i.
    ///
    /// `starts[i]` is agent i's cell and `targets[i]` its intended cell after
    /// loaded-agent cancellation (equal to the start for a stationary agent).
    /// Every uncommitted agent asked to move.
    pub fn resolve(&mut self, starts: &[Cell], targets: &[Cell]) -> &[bool] {
        debug_assert_eq!(starts.len(), targets.len());
        self.build_graph(starts, targets);
        let n_nodes = self.nodes.len();
        self.committed.clear();
        self.committed.resize(starts.len(), false);
        self.seen.clear();
        self.seen.resize(n_nodes, false);
        self.walk_mark.clear();
        self.walk_mark.resize(n_nodes, NONE);
        self.depth.clear();
        self.depth.resize(n_nodes, 0);
        self.rank.clear();
        self.rank.resize(n_nodes, NONE);
        for first in 0..n_nodes as u32 {
            if !self.seen[first as usize] {
                self.collect_component(first);
                self.resolve_component(first);
            }
        }
        for c in &self.nodes {
            self.node_of_cell[c.y * self.width + c.x] = NONE;
        }
        &self.committed
    }

    /// Tie counters accumulated over all calls.
    pub fn tie_stats(&self) -> TieStats {
        self.stats
    }

    fn node(&mut self, cell: Cell) -> u32 {
        let slot = &mut self.node_of_cell[cell.y * self.width + cell.x];
        if *slot == NONE {
            *slot = self.nodes.len() as u32;
            self.nodes.push(cell);
            self.succ.push(NONE);
            self.agent_of.push(NONE);
        }
        *slot
    }

    /// The DiGraph of the package, node insertion order included, with
    /// predecessor lists in edge insertion (= agent id) order.
    fn build_graph(&mut self, starts: &[Cell], targets: &[Cell]) {
        self.nodes.clear();
        self.succ.clear();
        self.agent_of.clear();
        for (i, (&s, &t)) in starts.iter().zip(targets).enumerate() {
            let from = self.node(s);
            assert_eq!(
                self.succ[from as usize], NONE,
                "two agents start on one cell: states must keep agents on distinct cells"
            );
            let to = self.node(t);
            self.succ[from as usize] = to;
            self.agent_of[from as usize] = i as u32;
        }
        let n = self.nodes.len();
        self.pred_start.clear();
        self.pred_start.resize(n + 1, 0);
        for &to in &self.succ {
            if to != NONE {
                self.pred_start[to as usize + 1] += 1;
            }
        }
        for v in 0..n {
            self.pred_start[v + 1] += self.pred_start[v];
        }
        self.preds.clear();
        self.preds.resize(starts.len(), 0);
        self.fill.clear();
        self.fill.extend_from_slice(&self.pred_start[..n]);
        for s in starts {
            let from = self.node_of_cell[s.y * self.width + s.x];
            let to = self.succ[from as usize] as usize;
            self.preds[self.fill[to] as usize] = from;
            self.fill[to] += 1;
        }
    }

    fn preds_of(&self, v: u32) -> &[u32] {
        &self.preds[self.pred_start[v as usize] as usize..self.pred_start[v as usize + 1] as usize]
    }

    /// networkx's `_plain_bfs` for weakly connected components: successor
    /// first, then predecessors in edge order, level by level.
    fn collect_component(&mut self, first: u32) {
        self.component.clear();
        self.component.push(first);
        self.seen[first as usize] = true;
        let mut k = 0;
        while k < self.component.len() {
            let v = self.component[k];
            k += 1;
            let s = self.succ[v as usize];
            if s != NONE && !self.seen[s as usize] {
                self.seen[s as usize] = true;
                self.component.push(s);
            }
            for j in self.pred_start[v as usize]..self.pred_start[v as usize + 1] {
                let p = self.preds[j as usize];
                if !self.seen[p as usize] {
                    self.seen[p as usize] = true;
                    self.component.push(p);
                }
            }
        }
    }

    fn commit(&mut self, node: u32) {
        let a = self.agent_of[node as usize];
        if a != NONE {
            self.committed[a as usize] = true;
        }
    }

    fn resolve_component(&mut self, stamp: u32) {
        // Follow out-edges from any node: we end at the sink or go round the cycle.
        let mut cur = self.component[0];
        let terminal_cycle = loop {
            if self.walk_mark[cur as usize] == stamp {
                break true;
            }
            self.walk_mark[cur as usize] = stamp;
            match self.succ[cur as usize] {
                NONE => break false,
                next => cur = next,
            }
        };
        if terminal_cycle {
            let mut len = 1;
            let mut v = self.succ[cur as usize];
            while v != cur {
                len += 1;
                v = self.succ[v as usize];
            }
            if len == 2 {
                return; // [A] <-> [B]: nothing in the component moves.
            }
            let mut v = cur;
            for _ in 0..len {
                self.commit(v);
                v = self.succ[v as usize];
            }
            return;
        }
        self.commit_longest_train(cur);
    }

    /// `dag_longest_path` on a tree draining into `sink`: from the sink, step
    /// to the deepest predecessor, the first in component node order on ties.
    fn commit_longest_train(&mut self, sink: u32) {
        self.tree.clear();
        self.tree.push(sink);
        let mut k = 0;
        while k < self.tree.len() {
            let v = self.tree[k];
            k += 1;
            for j in self.pred_start[v as usize]..self.pred_start[v as usize + 1] {
                self.tree.push(self.preds[j as usize]);
            }
        }
        for k in (0..self.tree.len()).rev() {
            let v = self.tree[k];
            let d = self
                .preds_of(v)
                .iter()
                .map(|&p| self.depth[p as usize] + 1)
                .max();
            self.depth[v as usize] = d.unwrap_or(0);
        }
        let mut ranked = false;
        let mut cur = sink;
        loop {
            let preds = self.preds_of(cur);
            let Some(best_depth) = preds.iter().map(|&p| self.depth[p as usize]).max() else {
                break;
            };
            let mut contenders = preds
                .iter()
                .copied()
                .filter(|&p| self.depth[p as usize] == best_depth);
            let first = contenders.next().expect("a maximum exists");
            let best = if contenders.next().is_none() {
                first
            } else {
                let use_set = 2 * self.component.len() < self.nodes.len();
                if !ranked {
                    self.rank_component(use_set);
                    ranked = true;
                }
                let by_rank = |p: &u32| self.rank[*p as usize];
                let chosen = self
                    .preds_of(cur)
                    .iter()
                    .copied()
                    .filter(|&p| self.depth[p as usize] == best_depth)
                    .min_by_key(by_rank)
                    .expect("contenders exist");
                if use_set {
                    self.stats.by_set_order += 1;
                    let by_insertion = self
                        .preds_of(cur)
                        .iter()
                        .copied()
                        .filter(|&p| self.depth[p as usize] == best_depth)
                        .min()
                        .expect("contenders exist");
                    if by_insertion != chosen {
                        self.stats.set_order_differs += 1;
                    }
                } else {
                    self.stats.by_insertion_order += 1;
                }
                chosen
            };
            self.commit(best);
            cur = best;
        }
    }

    /// The node order networkx's subgraph copy iterates (rware's `step`, through networkx).
    fn rank_component(&mut self, use_set: bool) {
        if !use_set {
            for &v in &self.component {
                self.rank[v as usize] = v; // node ids are insertion positions
            }
            return;
        }
        // weakly_connected_components yields set(BFS order); subgraph() then
        // builds set(iter(that set)); its iteration order is the node order.
        self.set_a.clear();
        for &v in &self.component {
            let c = self.nodes[v as usize];
            self.set_a.insert(tuple_hash(c.x as u64, c.y as u64), v);
        }
        self.set_b.clear();
        for (h, v) in self.set_a.iter() {
            self.set_b.insert(h, v);
        }
        for (pos, (_, v)) in self.set_b.iter().enumerate() {
            self.rank[v as usize] = pos as u32;
        }
    }
}

/// Two agents' resolution in closed form (what [`CollisionResolver::resolve`] returns
/// for them), or `None` when both move onto one free cell: two queues of depth 1 tie,
/// and node order decides, so that case is left to the full resolver.
///
/// With two agents on distinct cells the graph is small enough to list: both moving
/// into each other's cell is a 2-cycle (both frozen); a mover onto a standing agent is
/// blocked by its self-loop; a mover onto an agent that moves on elsewhere follows it
/// (a train into a free cell); anything else is unhindered.
pub fn resolve_two(starts: [Cell; 2], targets: [Cell; 2]) -> Option<[bool; 2]> {
    let moving = [targets[0] != starts[0], targets[1] != starts[1]];
    if moving[0] && moving[1] {
        if targets[0] == targets[1] {
            return None;
        }
        if targets[0] == starts[1] && targets[1] == starts[0] {
            return Some([false, false]);
        }
    }
    let blocked = |a: usize, b: usize| moving[a] && !moving[b] && targets[a] == starts[b];
    Some([!blocked(0, 1), !blocked(1, 0)])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pair of distinct starts on a 4x4 map with every target among the start
    /// and its four neighbours (clipped to the map, as the env clips).
    #[test]
    fn the_closed_form_for_two_agents_equals_the_resolver() {
        let mut resolver = CollisionResolver::new(4, 4);
        let cells: Vec<Cell> = (0..16).map(|k| Cell::new(k % 4, k / 4)).collect();
        let options = |c: Cell| {
            [
                c,
                Cell::new(c.x, c.y.saturating_sub(1)),
                Cell::new(c.x, (c.y + 1).min(3)),
                Cell::new(c.x.saturating_sub(1), c.y),
                Cell::new((c.x + 1).min(3), c.y),
            ]
        };
        let (mut closed, mut left) = (0, 0);
        for &a in &cells {
            for &b in cells.iter().filter(|&&b| b != a) {
                for ta in options(a) {
                    for tb in options(b) {
                        let full = resolver.resolve(&[a, b], &[ta, tb]).to_vec();
                        match resolve_two([a, b], [ta, tb]) {
                            Some(c) => {
                                assert_eq!(c.to_vec(), full, "{a:?}->{ta:?}, {b:?}->{tb:?}");
                                closed += 1;
                            }
                            None => {
                                assert!(ta == tb && ta != a && tb != b);
                                left += 1;
                            }
                        }
                    }
                }
            }
        }
        assert_eq!(closed + left, 16 * 15 * 25);
        assert!(left > 0 && closed > 20 * left);
    }

    type Move = ((usize, usize), (usize, usize));

    fn run(moves: &[Move]) -> Vec<bool> {
        let starts: Vec<Cell> = moves.iter().map(|m| m.0.into()).collect();
        let targets: Vec<Cell> = moves.iter().map(|m| m.1.into()).collect();
        CollisionResolver::new(10, 10)
            .resolve(&starts, &targets)
            .to_vec()
    }

    #[test]
    fn self_loop_blocks_its_queue() {
        assert_eq!(
            run(&[((1, 1), (1, 1)), ((1, 2), (1, 1)), ((1, 3), (1, 2))]),
            [true, false, false]
        );
    }

    #[test]
    fn two_cycle_freezes_the_component() {
        assert_eq!(
            run(&[((1, 1), (1, 2)), ((1, 2), (1, 1)), ((1, 3), (1, 2))]),
            [false, false, false]
        );
    }

    #[test]
    fn four_cycle_rotates_and_queue_fails() {
        let got = run(&[
            ((1, 1), (2, 1)),
            ((2, 1), (2, 2)),
            ((2, 2), (1, 2)),
            ((1, 2), (1, 1)),
            ((0, 1), (1, 1)),
        ]);
        assert_eq!(got, [true, true, true, true, false]);
    }

    #[test]
    fn longest_queue_wins_the_empty_cell() {
        // Agent 0 alone from the left, agents 1 and 2 in a line from the right.
        let got = run(&[((4, 5), (5, 5)), ((6, 5), (5, 5)), ((7, 5), (6, 5))]);
        assert_eq!(got, [false, true, true]);
    }

    #[test]
    fn equal_queues_in_a_large_component_go_by_insertion_order() {
        let got = run(&[((4, 5), (5, 5)), ((6, 5), (5, 5))]);
        assert_eq!(got, [true, false]);
    }
}
