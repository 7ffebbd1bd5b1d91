#!/usr/bin/env python3
"""The pfmarl particle filter in numpy: the Python baseline of docs/benchmarks.md.

The same algorithm as pfmarl (docs/filter.md: motion, inverse observation, logits
sum_j 1/sqrt(1+d_j^2), weights alpha*w + (1-alpha)*softmax, keep the top beta*J,
refill with mutated copies of the best at min_w) on the same workload as
`pfmarl bench` (Foraging-2s-8x8-2p-2f-v3, B filters x J particles, sigma 0.5,
H1 heuristic trajectories), written the way a careful researcher vectorises it:
every kernel works on all B*J particles at once as numpy arrays; selection is
`argpartition` per filter (a partial selection, like pfmarl's).

Needs numpy and lbforaging (`pip install lbforaging==2.0.0`, for the trajectories).

    python3 scripts/py_baseline_pf.py                       # 64 x 4096, prints JSON
    python3 scripts/py_baseline_pf.py --filters 8 --updates 20
"""

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from record_lbf import load_heuristics  # noqa: E402
from lbforaging.foraging.environment import ForagingEnv  # noqa: E402

ROWS = COLS = 8
N, F, SIGHT = 2, 2, 2
OBS_LEN = 3 * F + 3 * N
ALPHA, BETA = 0.5, 0.75
RATES = (0.5, 0.2, 0.3)  # step, attribute, redraw: pfmarl's defaults


def trajectories(filters, steps, sigma, seed):
    """Per filter: joint actions (steps, N) and noisy joint observations (steps+1, N*OBS_LEN)."""
    heur = load_heuristics()
    rng = np.random.default_rng(seed)
    acts = np.zeros((filters, steps, N), np.int64)
    obs = np.zeros((filters, steps + 1, N * OBS_LEN), np.float32)
    for b in range(filters):
        env = ForagingEnv(N, 1, 2, 1, None, (ROWS, COLS), F, SIGHT, 50, False)
        nobs, _ = env.reset(seed=b)
        agents = [heur["H1"](p) for p in env.players]
        obs[b, 0] = np.concatenate(nobs) + rng.normal(0, sigma, N * OBS_LEN)
        for k in range(steps):
            a = [ag._step(env._make_obs(p)) for ag, p in zip(agents, env.players)]
            a = [x.value if hasattr(x, "value") else int(x) for x in a]
            nobs, _, done, _, _ = env.step(a)
            if done:
                nobs, _ = env.reset(seed=b + 1000 * (k + 1))
            acts[b, k] = a
            obs[b, k + 1] = np.concatenate(nobs) + rng.normal(0, sigma, N * OBS_LEN)
    return acts, obs


class BaselineFilter:
    """B filters of J particles; state arrays of shape (B*J, N) and (B*J, F)."""

    def __init__(self, filters, particles, first_obs, seed):
        self.B, self.J = filters, particles
        P = filters * particles
        self.rng = np.random.default_rng(seed)
        r = self.rng
        # Prior-style init around the observed own positions (pfmarl's observation init, simplified).
        self.ar = r.integers(0, ROWS, (P, N))
        self.ac = r.integers(0, COLS, (P, N))
        self.al = r.integers(1, 3, (P, N))
        self.fr = r.integers(1, ROWS - 1, (P, F))
        self.fc = r.integers(1, COLS - 1, (P, F))
        self.fl = r.integers(1, 4, (P, F))
        self.w = np.full((filters, particles), 1.0 / particles, np.float32)

    def food_at(self, r, c):
        return ((self.fl > 0) & (self.fr == r[:, None]) & (self.fc == c[:, None])).any(1)

    def motion(self, actions):
        """actions: (B, N) joint actions, broadcast to every particle of a filter."""
        act = np.repeat(actions, self.J, axis=0)  # (P, N)
        tr, tc = self.ar.copy(), self.ac.copy()
        loader = np.zeros_like(self.ar, bool)
        for a in range(N):
            r, c, u = self.ar[:, a], self.ac[:, a], act[:, a]
            up = (u == 1) & (r > 0) & ~self.food_at(r - 1, c)
            down = (u == 2) & (r < ROWS - 1) & ~self.food_at(r + 1, c)
            left = (u == 3) & (c > 0) & ~self.food_at(r, c - 1)
            right = (u == 4) & (c < COLS - 1) & ~self.food_at(r, c + 1)
            tr[:, a] = r - up + down
            tc[:, a] = c - left + right
            adj = ((self.fl > 0) & (np.abs(r[:, None] - self.fr) + np.abs(c[:, None] - self.fc) == 1)).any(1)
            loader[:, a] = (u == 5) & adj
        claims = ((tr[:, :, None] == tr[:, None, :]) & (tc[:, :, None] == tc[:, None, :])).sum(2)
        move = claims == 1
        self.ar = np.where(move, tr, self.ar)
        self.ac = np.where(move, tc, self.ac)
        adj = np.abs(self.ar[:, :, None] - self.fr[:, None, :]) + np.abs(self.ac[:, :, None] - self.fc[:, None, :]) == 1
        group = ((loader[:, :, None] & adj) * self.al[:, :, None]).sum(1)
        eaten = (self.fl > 0) & (group >= self.fl)
        self.fl = np.where(eaten, 0, self.fl)

    def logits(self, obs):
        """obs: (B, N*OBS_LEN) noisy joint observations."""
        o = np.repeat(obs, self.J, axis=0)
        P = self.ar.shape[0]
        logit = np.zeros(P, np.float32)
        key = self.fr * COLS + self.fc
        for j in range(N):
            pr, pc = self.ar[:, j], self.ac[:, j]
            orr, occ = np.maximum(pr - SIGHT, 0), np.maximum(pc - SIGHT, 0)
            vis = (self.fl > 0) & (np.abs(self.fr - pr[:, None]) <= SIGHT) & (np.abs(self.fc - pc[:, None]) <= SIGHT)
            order = np.argsort(np.where(vis, key, 10**6), axis=1, kind="stable")
            vis_s = np.take_along_axis(vis, order, 1)
            h_food = np.stack([np.take_along_axis(self.fr, order, 1) - orr[:, None],
                               np.take_along_axis(self.fc, order, 1) - occ[:, None],
                               np.take_along_axis(self.fl, order, 1)], 2)
            h_food = np.where(vis_s[:, :, None], h_food, np.array([-1, -1, 0]))
            others = [b for b in range(N) if b != j]
            lr, lc = self.ar[:, others] - orr[:, None], self.ac[:, others] - occ[:, None]
            seen = (lr >= 0) & (lr <= 2 * SIGHT) & (lc >= 0) & (lc <= 2 * SIGHT)
            so = np.argsort(~seen, axis=1, kind="stable")
            h_oth = np.stack([np.take_along_axis(lr, so, 1), np.take_along_axis(lc, so, 1),
                              np.take_along_axis(self.al[:, others], so, 1)], 2)
            h_oth = np.where(np.take_along_axis(seen, so, 1)[:, :, None], h_oth, np.array([-1, -1, 0]))
            h_self = np.stack([pr - orr, pc - occ, self.al[:, j]], 1)[:, None, :]
            h = np.concatenate([h_food.reshape(P, -1), h_self.reshape(P, -1), h_oth.reshape(P, -1)], 1)
            d2 = ((h.astype(np.float32) - o[:, j * OBS_LEN:(j + 1) * OBS_LEN]) ** 2).sum(1)
            logit += 1.0 / np.sqrt(1.0 + d2)
        return logit.reshape(self.B, self.J)

    def select_and_refill(self, logit):
        e = np.exp(logit - logit.max(1, keepdims=True))
        self.w = ALPHA * self.w + (1 - ALPHA) * e / e.sum(1, keepdims=True)
        min_w = self.w.min(1, keepdims=True)
        K = int(round(BETA * self.J))
        M = self.J - K
        kept = np.argpartition(-self.w, K - 1, axis=1)[:, :K]
        kw = np.take_along_axis(self.w, kept, 1)
        best = np.take_along_axis(kept, np.argpartition(-kw, M - 1, axis=1)[:, :M], 1)
        idx = np.concatenate([kept, best], 1) + (np.arange(self.B) * self.J)[:, None]
        idx = idx.reshape(-1)
        for name in ("ar", "ac", "al", "fr", "fc", "fl"):
            setattr(self, name, getattr(self, name)[idx])
        self.w = np.concatenate([kw, np.repeat(min_w, M, 1)], 1)
        copies = (np.arange(self.B * self.J) % self.J) >= K
        self.mutate(copies)

    def mutate(self, copies):
        r = self.rng
        P = copies.shape[0]
        # Step: move one agent one cell, if it lands in the grid and off food.
        step = copies & (r.random(P) < RATES[0])
        a = r.integers(0, N, P)
        d = r.integers(0, 4, P)
        dr = np.array([-1, 1, 0, 0])[d]
        dc = np.array([0, 0, -1, 1])[d]
        rows = np.arange(P)
        nr, nc = self.ar[rows, a] + dr, self.ac[rows, a] + dc
        ok = step & (nr >= 0) & (nr < ROWS) & (nc >= 0) & (nc < COLS) & ~self.food_at(nr, nc)
        self.ar[rows[ok], a[ok]] = nr[ok]
        self.ac[rows[ok], a[ok]] = nc[ok]
        # Attribute: a food level +-1 within 1..4.
        attr = copies & (r.random(P) < RATES[1])
        f = r.integers(0, F, P)
        nl = np.clip(self.fl[rows, f] + r.choice([-1, 1], P), 1, 4)
        ok = attr & (self.fl[rows, f] > 0)
        self.fl[rows[ok], f[ok]] = nl[ok]
        # Redraw: an unseen food to a random unseen interior cell, spacing kept.
        red = copies & (r.random(P) < RATES[2])
        f = r.integers(0, F, P)
        cr, cc = r.integers(1, ROWS - 1, P), r.integers(1, COLS - 1, P)
        seen_old = ((np.abs(self.ar - self.fr[rows, f][:, None]) <= SIGHT) & (np.abs(self.ac - self.fc[rows, f][:, None]) <= SIGHT)).any(1)
        seen_new = ((np.abs(self.ar - cr[:, None]) <= SIGHT) & (np.abs(self.ac - cc[:, None]) <= SIGHT)).any(1)
        g = 1 - f if F == 2 else f
        dr_, dc_ = np.abs(self.fr[rows, g] - cr), np.abs(self.fc[rows, g] - cc)
        spaced = ~(((dr_ <= 1) & (dc_ <= 1)) | ((dr_ == 0) & (dc_ <= 2)) | ((dc_ == 0) & (dr_ <= 2)))
        on_agent = ((self.ar == cr[:, None]) & (self.ac == cc[:, None])).any(1)
        ok = red & (self.fl[rows, f] > 0) & ~seen_old & ~seen_new & spaced & ~on_agent
        self.fr[rows[ok], f[ok]] = cr[ok]
        self.fc[rows[ok], f[ok]] = cc[ok]

    def update(self, actions, obs):
        self.motion(actions)
        self.select_and_refill(self.logits(obs))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--filters", type=int, default=64)
    ap.add_argument("--particles", type=int, default=4096)
    ap.add_argument("--updates", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=0.5)
    args = ap.parse_args()
    steps = 48
    acts, obs = trajectories(args.filters, steps, args.sigma, 0)
    pf = BaselineFilter(args.filters, args.particles, obs[:, 0], 1)
    pf.update(acts[:, 0], obs[:, 1])  # warm-up
    times = []
    for k in range(args.updates):
        t0 = time.perf_counter()
        s = (k + 1) % steps
        pf.update(acts[:, s], obs[:, s + 1])
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    print(json.dumps({
        "impl": "numpy", "numpy": np.__version__, "env": "Foraging-2s-8x8-2p-2f-v3",
        "filters": args.filters, "particles": args.particles, "updates": args.updates,
        "median_update_s": med, "updates_per_s": args.filters * args.particles / med,
    }))


if __name__ == "__main__":
    main()
