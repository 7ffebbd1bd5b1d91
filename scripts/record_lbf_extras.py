#!/usr/bin/env python3
"""Record the LBF truths the trajectory format cannot carry (pfmarl's own files).

Needs the reference stack (`pip install lbforaging==2.0.0`); installs nothing.

    python3 scripts/record_lbf_extras.py --out tests/fixtures/lbf_extras

Writes two gzip JSON Lines files, read by `tests/lbf_extras.rs`:

* `resets.jsonl.gz`: one line per sequence of resets on ONE env object:
  `{"config": kwargs, "episodes": [{"seed": int|null, "state": S, "actions": [[a..]..]}]}`.
  `state` is the state right after that reset (`seed: null` continues the
  generator); `actions` are then stepped before the next reset. A second reset
  excludes the cells where the previous episode left its players (lbforaging's `reset`, `spawn_food`, `spawn_players`).
* `heuristics.jsonl.gz`: one line per (state, agent):
  `{"config": kwargs, "state": S, "agent": i, "decisions": {"H1": code|"random", ...}}`,
  the package's own H1..H4 on `env._make_obs(player)`, with `random.choice`
  replaced by a marker so the fallback shows as "random".
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from record_lbf import CONFIGS, load_heuristics, state_of, write_lines  # noqa: E402
from lbforaging.foraging.environment import ForagingEnv  # noqa: E402


class RandomMarker:
    """Stands in for the `random` module inside heuristic_agent.py."""

    @staticmethod
    def choice(_seq):
        return "random"


def random_actions(rng, n):
    return [int(a) for a in rng.integers(0, 6, size=n)]


def record_resets(out):
    rng = np.random.default_rng(2024)
    lines = []
    # Crowded small grids make the stale-position exclusion bite often.
    cases = [c for c in CONFIGS if c[0] in ("5x5-3p-1f-full", "7x7-4p-8f-crowd", "coop-7p-9x9", "3x8-2p-2f",
                                            "lists-6p-11x11", "2s-8x8-2p-2f")]
    for name, cfg, _, _ in cases:
        for k in range(8):
            env = ForagingEnv(**cfg)
            episodes = []
            seeds = [int(rng.integers(0, 2**32)) for _ in range(5)]
            seeds[2] = None  # continue the generator
            if k % 2:
                seeds[4] = seeds[0]  # the same seed again, from a different start
            for seed in seeds:
                env.reset(seed=seed)
                state = state_of(env)
                actions = [random_actions(rng, cfg["players"]) for _ in range(int(rng.integers(0, 12)))]
                for a in actions:
                    env.step(a)
                episodes.append({"seed": seed, "state": state, "actions": actions})
            lines.append({"name": name, "config": cfg, "episodes": episodes})
    # A 4-player 5x5 grid: the SPEC's example where a second reset differs from a fresh one.
    cfg = dict(CONFIGS[2][1], players=4, max_num_food=2)
    for k in range(20):
        env = ForagingEnv(**cfg)
        episodes = []
        for seed in [k, 1000 + k, 2000 + k]:
            env.reset(seed=seed)
            episodes.append({"seed": seed, "state": state_of(env), "actions": []})
        lines.append({"name": "4p-5x5", "config": cfg, "episodes": episodes})
    write_lines(os.path.join(out, "resets.jsonl.gz"), lines)
    return len(lines)


def record_heuristics(out):
    heuristics = load_heuristics()
    sys.modules["lbforaging.agents.heuristic_agent"].random = RandomMarker
    rng = np.random.default_rng(77)
    lines = []
    for name, cfg, controllers, _ in CONFIGS:
        for seed in range(4):
            env = ForagingEnv(**cfg)
            env.reset(seed=seed)
            kinds = {k: [heuristics[k](p) for p in env.players] for k in ("H1", "H2", "H3", "H4")}
            for t in range(30):
                if t % 3 == 0:
                    for i, p in enumerate(env.players):
                        decisions = {}
                        for k, agents in kinds.items():
                            a = agents[i]._step(env._make_obs(p))
                            decisions[k] = a if a == "random" else int(a.value)
                        lines.append({"name": name, "config": cfg, "state": state_of(env), "agent": i,
                                      "decisions": decisions})
                # Move on with a mix of H1 and valid-random actions so states vary.
                acts = []
                for i, p in enumerate(env.players):
                    valid = [a.value for a in env._valid_actions[p]]
                    d = kinds["H1"][i]._step(env._make_obs(p))
                    if d == "random" or rng.random() < 0.3:
                        acts.append(int(valid[int(rng.integers(0, len(valid)))]))
                    else:
                        acts.append(int(d.value))
                _, _, done, _, _ = env.step(acts)
                if done:
                    break
    write_lines(os.path.join(out, "heuristics.jsonl.gz"), lines)
    return len(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    print(f"resets: {record_resets(args.out)} sequences; heuristics: {record_heuristics(args.out)} cases")


if __name__ == "__main__":
    main()
