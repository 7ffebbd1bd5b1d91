//! Observations (lbforaging's `_make_gym_obs`): the vector observation and the grid observation.

use super::env::LbfEnv;
use super::state::Pos;

/// The view origin of an agent at `p`: `p - min(sight, p)` per axis (the clipped view's top-left).
pub fn view_origin(p: Pos, sight: usize) -> Pos {
    Pos::new(p.row - sight.min(p.row), p.col - sight.min(p.col))
}

/// Whether an agent at `other` appears in the vector observation of an agent at `observer`.
///
/// The package tests `0 <= local <= 2*sight` on the clipped origin, so near the
/// top/left edges agents up to `2*sight - p` beyond the radius are visible (§7.1).
pub fn agent_visible(observer: Pos, other: Pos, sight: usize) -> bool {
    let o = view_origin(observer, sight);
    other.row >= o.row
        && other.row - o.row <= 2 * sight
        && other.col >= o.col
        && other.col - o.col <= 2 * sight
}

impl LbfEnv {
    /// Agent `agent`'s vector observation (§7.1), written into `out` (length `spec().vector_obs_len()`).
    ///
    /// Layout: `max_num_food` food triples `(row, col, level)` of the visible food in
    /// row-major order, padded with `(-1, -1, 0)`; then one entry per player: self
    /// first, then the other visible players by index, compacted, padded with
    /// `(-1, -1, 0)` (or pairs without levels). Coordinates are local to the view origin.
    pub fn vector_observation_into(&self, agent: usize, out: &mut [f32]) {
        let spec = self.spec();
        assert_eq!(
            out.len(),
            spec.vector_obs_len(),
            "observation buffer length"
        );
        let (rows, cols, s) = (spec.rows(), spec.cols(), spec.sight());
        let p = self.positions()[agent];
        let o = view_origin(p, s);
        let nf = spec.max_num_food();
        for slot in out[..3 * nf].chunks_exact_mut(3) {
            slot.copy_from_slice(&[-1.0, -1.0, 0.0]);
        }
        let mut k = 0;
        for r in o.row..=(p.row + s).min(rows - 1) {
            for c in o.col..=(p.col + s).min(cols - 1) {
                let level = self.food_at(Pos::new(r, c));
                if level > 0 {
                    out[3 * k..3 * k + 3].copy_from_slice(&[
                        (r - o.row) as f32,
                        (c - o.col) as f32,
                        level as f32,
                    ]);
                    k += 1;
                }
            }
        }
        let width = spec.agent_entry_len();
        let agents = &mut out[3 * nf..];
        for slot in agents.chunks_exact_mut(width) {
            slot[0] = -1.0;
            slot[1] = -1.0;
            if width == 3 {
                slot[2] = 0.0;
            }
        }
        let seen = std::iter::once(agent).chain(
            (0..spec.players()).filter(|&j| j != agent && agent_visible(p, self.positions()[j], s)),
        );
        for (slot, j) in agents.chunks_exact_mut(width).zip(seen) {
            let q = self.positions()[j];
            slot[0] = (q.row - o.row) as f32;
            slot[1] = (q.col - o.col) as f32;
            if width == 3 {
                slot[2] = self.levels()[j] as f32;
            }
        }
    }

    /// Every agent's vector observation, agent after agent: the joint observation
    /// (`out` has `n_agents * vector_obs_len` values).
    pub fn joint_vector_observation_into(&self, out: &mut [f32]) {
        let len = self.spec().vector_obs_len();
        assert_eq!(
            out.len(),
            self.n_agents() * len,
            "joint observation buffer length"
        );
        for (agent, obs) in out.chunks_exact_mut(len).enumerate() {
            self.vector_observation_into(agent, obs);
        }
    }

    /// Agent `agent`'s grid observation (§7.3), written into `out` as `[channel][u][v]`.
    ///
    /// The layout the package's code describes; it cannot be constructed in
    /// lbforaging 2.0.0 under gymnasium >= 1.0 (its observation space raises), so
    /// it is tested against the layout rules rather than recordings. Channels:
    /// 0 agents (level, or 1 without levels; the higher index wins on overlap),
    /// 1 food levels, 2 access (1 for an in-grid cell with no agent and no food).
    /// Element `[ch, u, v]` is the absolute cell `(row - s + u, col - s + v)`; cells
    /// outside the grid read 0. Unlike the package, sight 0 works.
    pub fn grid_observation_into(&self, agent: usize, out: &mut [f32]) {
        let spec = self.spec();
        assert_eq!(out.len(), spec.grid_obs_len(), "observation buffer length");
        let (rows, cols, s, side) = (spec.rows(), spec.cols(), spec.sight(), spec.grid_side());
        let p = self.positions()[agent];
        let levels_observed = spec.config().observe_agent_levels;
        out.fill(0.0);
        let plane = side * side;
        // Absolute cell of grid index u (or v), if inside the grid.
        let abs = |centre: usize, u: usize, limit: usize| {
            (centre + u).checked_sub(s).filter(|&x| x < limit)
        };
        for u in 0..side {
            let Some(r) = abs(p.row, u, rows) else {
                continue;
            };
            for v in 0..side {
                let Some(c) = abs(p.col, v, cols) else {
                    continue;
                };
                let food = self.food_at(Pos::new(r, c));
                out[plane + u * side + v] = food as f32;
                out[2 * plane + u * side + v] = if food == 0 { 1.0 } else { 0.0 };
            }
        }
        for (j, &q) in self.positions().iter().enumerate() {
            let (Some(u), Some(v)) = (
                (q.row + s).checked_sub(p.row),
                (q.col + s).checked_sub(p.col),
            ) else {
                continue;
            };
            if u < side && v < side {
                out[u * side + v] = if levels_observed {
                    self.levels()[j] as f32
                } else {
                    1.0
                };
                out[2 * plane + u * side + v] = 0.0;
            }
        }
    }

    /// The observation the config selects (grid or vector), written into `out`.
    pub fn observation_into(&self, agent: usize, out: &mut [f32]) {
        if self.spec().config().grid_observation {
            self.grid_observation_into(agent, out)
        } else {
            self.vector_observation_into(agent, out)
        }
    }

    /// Every agent's configured observation, one vector each.
    pub fn observations(&self) -> Vec<Vec<f32>> {
        (0..self.n_agents())
            .map(|i| {
                let mut v = vec![0.0; self.spec().obs_len()];
                self.observation_into(i, &mut v);
                v
            })
            .collect()
    }
}
