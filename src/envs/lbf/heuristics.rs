//! lbforaging's heuristic agents H1–H4 (its `agents/heuristic_agent.py`).
//!
//! The decision rule ([`decide`]) is the package's, exactly: it was checked
//! against the package's own heuristic objects on recorded states (see
//! `tests/lbf_heuristics.rs`). Where the package falls back to
//! `random.choice(valid actions)` on Python's global `random` module (which no
//! port can match), [`HeuristicAgent`] draws from a seeded stream of its own.

use super::config::LbfSpec;
use super::env::LbfEnv;
use super::observe::{agent_visible, view_origin};
use super::state::{Action, ActionMask};
use crate::rng::{stream, uniform_index};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::fmt;
use std::str::FromStr;

/// What one agent sees, in its local view coordinates: the input of a heuristic.
///
/// This is the information of the package's `env._make_obs(player)`. Build it
/// from a vector observation ([`LbfView::from_vector_obs`]) or from the env's
/// state ([`LbfView::from_env`]).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LbfView {
    /// The observer's local `(row, col)`.
    pub own_pos: (i64, i64),
    /// The observer's level (0 when unknown).
    pub own_level: u32,
    /// Visible food as `(row, col, level)`, row-major.
    pub food: Vec<(i64, i64, u32)>,
    /// Visible players, the observer first, then the others by index, as
    /// `(row, col, level)` (level 0 when unknown): the observation's agent slots.
    pub players: Vec<(i64, i64, u32)>,
}

impl LbfView {
    /// Decodes a vector observation (§7.1). Values are rounded to the nearest
    /// integer; a food slot counts when its level is at least 1 and an agent slot
    /// when its row is not negative. Without observed levels, levels read 0.
    pub fn from_vector_obs(obs: &[f32], spec: &LbfSpec) -> Self {
        let mut view = LbfView::default();
        view.fill_from_vector_obs(obs, spec);
        view
    }

    /// [`LbfView::from_vector_obs`] into an existing view, reusing its buffers.
    pub fn fill_from_vector_obs(&mut self, obs: &[f32], spec: &LbfSpec) {
        let round = |v: f32| v.round() as i64;
        let nf = spec.max_num_food();
        self.food.clear();
        for t in obs[..3 * nf].chunks_exact(3) {
            if round(t[2]) >= 1 {
                self.food
                    .push((round(t[0]), round(t[1]), round(t[2]) as u32));
            }
        }
        let width = spec.agent_entry_len();
        self.players.clear();
        for e in obs[3 * nf..].chunks_exact(width) {
            if round(e[0]) >= 0 {
                let level = if width == 3 {
                    round(e[2]).max(0) as u32
                } else {
                    0
                };
                self.players.push((round(e[0]), round(e[1]), level));
            }
        }
        let me = self.players.first().copied().unwrap_or((0, 0, 0));
        self.own_pos = (me.0, me.1);
        self.own_level = me.2;
    }

    /// The view of player `agent` in `env`'s current state, with true levels even
    /// when the config does not observe them (as the package's heuristics see them).
    pub fn from_env(env: &LbfEnv, agent: usize) -> Self {
        let spec = env.spec();
        let (s, p) = (spec.sight(), env.positions()[agent]);
        let o = view_origin(p, s);
        let local = |q: super::state::Pos| ((q.row - o.row) as i64, (q.col - o.col) as i64);
        let food = env
            .food()
            .filter(|f| f.pos.row.abs_diff(p.row) <= s && f.pos.col.abs_diff(p.col) <= s)
            .map(|f| {
                let (r, c) = local(f.pos);
                (r, c, f.level)
            })
            .collect();
        let others =
            (0..env.n_agents()).filter(|&j| j != agent && agent_visible(p, env.positions()[j], s));
        let players = std::iter::once(agent)
            .chain(others)
            .map(|j| {
                let (r, c) = local(env.positions()[j]);
                (r, c, env.levels()[j])
            })
            .collect();
        let own = local(p);
        LbfView {
            own_pos: own,
            own_level: env.levels()[agent],
            food,
            players,
        }
    }
}

impl LbfView {
    /// The valid actions this view shows (the `observed` mask): lbforaging's
    /// `_is_valid_action` read off the observation instead of the state.
    ///
    /// A move is refused when the view shows food on the target cell or the grid's
    /// edge in the way. The view's coordinates are clipped at the top and left edges
    /// (the own local row is `min(sight, row)`), so a local row (column) below
    /// `sight` is the grid row (column) itself and both edges beside it are known;
    /// at `sight` the agent could be anywhere further down (right), and an edge the
    /// view cannot show is taken as open. LOAD is valid with food in one of the four
    /// neighbouring cells, as in the package. From a clean observation this is the
    /// env's mask except SOUTH (EAST) at a bottom (right) edge the view cannot show.
    pub fn action_mask(&self, spec: &LbfSpec) -> ActionMask {
        let (r, c) = self.own_pos;
        let (rows, cols) = (spec.rows() as i64, spec.cols() as i64);
        let food_at = |dr: i64, dc: i64| {
            self.food
                .iter()
                .any(|&(fr, fc, _)| fr == r + dr && fc == c + dc)
        };
        let mut mask = ActionMask::default();
        mask.insert(Action::None);
        if r > 0 && !food_at(-1, 0) {
            mask.insert(Action::North);
        }
        if r + 1 < rows && !food_at(1, 0) {
            mask.insert(Action::South);
        }
        if c > 0 && !food_at(0, -1) {
            mask.insert(Action::West);
        }
        if c + 1 < cols && !food_at(0, 1) {
            mask.insert(Action::East);
        }
        if food_at(-1, 0) || food_at(1, 0) || food_at(0, -1) || food_at(0, 1) {
            mask.insert(Action::Load);
        }
        mask
    }
}

/// Which of the package's heuristics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum HeuristicKind {
    /// The closest visible food.
    H1,
    /// The visible food closest to the rounded centre of the visible players.
    H2,
    /// The closest visible food of level <= own level.
    H3,
    /// The food closest to the players' centre among those the visible players can load together.
    H4,
}

impl HeuristicKind {
    /// All four, in order.
    pub const ALL: [HeuristicKind; 4] = [
        HeuristicKind::H1,
        HeuristicKind::H2,
        HeuristicKind::H3,
        HeuristicKind::H4,
    ];
}

impl fmt::Display for HeuristicKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self:?}")
    }
}

impl FromStr for HeuristicKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_uppercase().as_str() {
            "H1" => Ok(HeuristicKind::H1),
            "H2" => Ok(HeuristicKind::H2),
            "H3" => Ok(HeuristicKind::H3),
            "H4" => Ok(HeuristicKind::H4),
            _ => Err(format!(
                "unknown heuristic '{s}': expected one of H1, H2, H3, H4"
            )),
        }
    }
}

/// A heuristic's choice before its random fallback is resolved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decision {
    /// A determined action.
    Act(Action),
    /// The package would call `random.choice(valid actions)` here.
    Random,
}

/// The package's decision rule for `kind` on `view` with the valid actions `valid`.
pub fn decide(kind: HeuristicKind, view: &LbfView, valid: ActionMask) -> Decision {
    let own = (view.own_pos.0 as f64, view.own_pos.1 as f64);
    let (max_level, start) = match kind {
        HeuristicKind::H1 => (0, own),
        HeuristicKind::H2 => (0, players_centre(view)),
        HeuristicKind::H3 => (view.own_level, own),
        HeuristicKind::H4 => (view.players.iter().map(|p| p.2).sum(), players_centre(view)),
    };
    // `if max_food_level:` in the package: 0 means no level filter.
    let mut best: Option<((i64, i64), f64)> = None;
    for &(r, c, level) in &view.food {
        if max_level != 0 && level > max_level {
            continue;
        }
        let d = (r as f64 - start.0).powi(2) + (c as f64 - start.1).powi(2);
        // argmin over row-major cells: the first minimum wins.
        if best.is_none_or(|(_, bd)| d < bd) {
            best = Some(((r, c), d));
        }
    }
    let Some(((r, c), _)) = best else {
        return Decision::Random;
    };
    let (y, x) = view.own_pos;
    if (r - y).abs() + (c - x).abs() == 1 {
        return Decision::Act(Action::Load);
    }
    let steps = [
        (r < y, Action::North),
        (r > y, Action::South),
        (c > x, Action::East),
        (c < x, Action::West),
    ];
    match steps
        .into_iter()
        .find(|&(wanted, a)| wanted && valid.contains(a))
    {
        Some((_, a)) => Decision::Act(a),
        None => Decision::Random,
    }
}

/// `np.rint(mean of visible players' positions)`: rounds half to even.
fn players_centre(view: &LbfView) -> (f64, f64) {
    let n = view.players.len().max(1) as f64;
    let (sr, sc) = view
        .players
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.0 as f64, b + p.1 as f64));
    ((sr / n).round_ties_even(), (sc / n).round_ties_even())
}

/// A heuristic agent with its own seeded fallback stream.
#[derive(Clone, Debug)]
pub struct HeuristicAgent {
    kind: HeuristicKind,
    rng: Xoshiro256PlusPlus,
}

impl HeuristicAgent {
    /// A `kind` agent whose random fallback draws from stream `(seed, stream_index)`.
    pub fn new(kind: HeuristicKind, seed: u64, stream_index: u64) -> Self {
        Self {
            kind,
            rng: stream(seed, stream_index),
        }
    }

    /// Which heuristic this is.
    pub fn kind(&self) -> HeuristicKind {
        self.kind
    }

    /// The action for `view`: the package's rule, or a uniform valid action where it would fall back.
    pub fn act(&mut self, view: &LbfView, valid: ActionMask) -> Action {
        match decide(self.kind, view, valid) {
            Decision::Act(a) => a,
            Decision::Random => {
                let k = uniform_index(&mut self.rng, valid.len().max(1));
                valid.iter().nth(k).unwrap_or(Action::None)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(
        own: (i64, i64),
        level: u32,
        food: &[(i64, i64, u32)],
        others: &[(i64, i64, u32)],
    ) -> LbfView {
        let mut players = vec![(own.0, own.1, level)];
        players.extend_from_slice(others);
        LbfView {
            own_pos: own,
            own_level: level,
            food: food.to_vec(),
            players,
        }
    }

    fn all_moves() -> ActionMask {
        ActionMask(0b11_1111)
    }

    #[test]
    fn h1_goes_north_first_then_loads() {
        let v = view((2, 2), 1, &[(0, 3, 1)], &[]);
        assert_eq!(
            decide(HeuristicKind::H1, &v, all_moves()),
            Decision::Act(Action::North)
        );
        let v = view((1, 3), 1, &[(0, 3, 1)], &[]);
        assert_eq!(
            decide(HeuristicKind::H1, &v, all_moves()),
            Decision::Act(Action::Load)
        );
        // North blocked: the next applicable rule (east) wins.
        let v = view((2, 2), 1, &[(0, 3, 1)], &[]);
        assert_eq!(
            decide(HeuristicKind::H1, &v, ActionMask(0b1_0001)),
            Decision::Act(Action::East)
        );
        assert_eq!(
            decide(HeuristicKind::H1, &v, ActionMask(0b1)),
            Decision::Random
        );
        let v = view((2, 2), 1, &[], &[]);
        assert_eq!(decide(HeuristicKind::H1, &v, all_moves()), Decision::Random);
    }

    #[test]
    fn ties_go_to_the_first_food_in_row_major_order() {
        // Both foods at squared distance 4; the first listed (row 0) wins.
        let v = view((2, 2), 1, &[(0, 2, 1), (4, 2, 1)], &[]);
        assert_eq!(
            decide(HeuristicKind::H1, &v, all_moves()),
            Decision::Act(Action::North)
        );
    }

    #[test]
    fn h3_and_h4_filter_by_level() {
        let food = [(2, 0, 3), (2, 4, 1)];
        let v = view((2, 1), 1, &food, &[(2, 2, 2)]);
        assert_eq!(
            decide(HeuristicKind::H1, &v, all_moves()),
            Decision::Act(Action::Load)
        );
        // H3 (own level 1) skips the level-3 food and walks east.
        assert_eq!(
            decide(HeuristicKind::H3, &v, all_moves()),
            Decision::Act(Action::East)
        );
        // H4: levels 1 + 2 = 3 reach both; centre (2, 1.5) rounds to (2, 2), equidistant, first wins.
        assert_eq!(
            decide(HeuristicKind::H4, &v, all_moves()),
            Decision::Act(Action::Load)
        );
    }

    #[test]
    fn centre_rounds_half_to_even() {
        let v = view((0, 0), 1, &[], &[(1, 5, 1)]);
        // mean (0.5, 2.5) -> rint (0, 2)
        assert_eq!(players_centre(&v), (0.0, 2.0));
        let v = view((1, 1), 1, &[], &[(2, 6, 1)]);
        // mean (1.5, 3.5) -> rint (2, 4)
        assert_eq!(players_centre(&v), (2.0, 4.0));
    }

    #[test]
    fn the_observed_mask_reads_food_and_the_edges_the_view_shows() {
        let spec = crate::envs::lbf::parse_lbf_id("Foraging-8x8-2p-2f-v3")
            .unwrap()
            .validate()
            .unwrap();
        let codes = |m: ActionMask| m.iter().map(Action::code).collect::<Vec<_>>();
        // Top-left corner (local (0, 0) is the grid's), food to the east: no
        // NORTH/WEST (edges), no EAST (food), LOAD.
        let v = view((0, 0), 1, &[(0, 1, 2)], &[]);
        assert_eq!(codes(v.action_mask(&spec)), [0, 2, 5]);
        // Local (1, 1) with sight 1: the row and column are the grid's own, so
        // every move is open; food two cells away is not adjacent.
        let v = view((1, 1), 1, &[(1, 3, 1)], &[]);
        assert_eq!(codes(v.action_mask(&spec)), [0, 1, 2, 3, 4]);
        // Food north and south: both blocked, LOAD valid.
        let v = view((1, 1), 1, &[(0, 1, 1), (2, 1, 3)], &[]);
        assert_eq!(codes(v.action_mask(&spec)), [0, 3, 4, 5]);
    }

    #[test]
    fn the_observed_mask_of_a_clean_observation_is_the_envs_but_unseen_edges() {
        use crate::envs::lbf::{LbfEnv, parse_lbf_id};
        for id in ["Foraging-8x8-2p-2f-v3", "Foraging-2s-10x10-3p-3f-v3"] {
            let spec = parse_lbf_id(id).unwrap().validate().unwrap();
            let s = spec.sight();
            let mut rng = stream(7, 0);
            let mut obs = vec![0.0; spec.vector_obs_len()];
            let (mut differ, mut checked) = (0, 0);
            for seed in 0..40 {
                let mut env = LbfEnv::new(spec.clone(), seed);
                for _ in 0..30 {
                    for i in 0..env.n_agents() {
                        env.vector_observation_into(i, &mut obs);
                        let seen = LbfView::from_vector_obs(&obs, &spec).action_mask(&spec);
                        let truth = env.valid_actions(i);
                        let p = env.positions()[i];
                        for a in Action::ALL {
                            checked += 1;
                            if seen.contains(a) == truth.contains(a) {
                                continue;
                            }
                            differ += 1;
                            // Only an edge the view cannot show: SOUTH at the last row
                            // seen from local row `sight` (EAST likewise).
                            let unseen_south =
                                a == Action::South && p.row + 1 == spec.rows() && p.row >= s;
                            let unseen_east =
                                a == Action::East && p.col + 1 == spec.cols() && p.col >= s;
                            assert!(
                                seen.contains(a) && (unseen_south || unseen_east),
                                "{id} seed {seed}: {a:?} at {p:?}"
                            );
                        }
                    }
                    let actions: Vec<Action> = (0..env.n_agents())
                        .map(|_| Action::ALL[uniform_index(&mut rng, 6)])
                        .collect();
                    if env.step(&actions).unwrap().terminated {
                        break;
                    }
                }
            }
            if s + 1 >= spec.rows() && s + 1 >= spec.cols() {
                // A view as large as the grid shows every edge: the env's mask.
                assert_eq!(differ, 0, "{id}");
            } else {
                // The unseen edge happens, and is rare.
                assert!(
                    differ > 0 && differ * 20 < checked,
                    "{id}: {differ}/{checked}"
                );
            }
        }
    }

    #[test]
    fn fallback_is_a_valid_action_and_seeded() {
        let v = view((2, 2), 1, &[], &[]);
        let valid = ActionMask(0b1_0101); // NONE, SOUTH, EAST
        let mut a = HeuristicAgent::new(HeuristicKind::H2, 9, 0);
        let mut b = HeuristicAgent::new(HeuristicKind::H2, 9, 0);
        for _ in 0..50 {
            let x = a.act(&v, valid);
            assert!(valid.contains(x));
            assert_eq!(x, b.act(&v, valid));
        }
    }
}
