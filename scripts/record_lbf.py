#!/usr/bin/env python3
"""Record Level-Based Foraging reference trajectories (format `lbf-ref-jsonl-v1`).

The files are the ground truth that `pfmarl replay` and `cargo test` check the Rust
port against, step for step. This script installs nothing; set up the reference
stack first:

    pip install lbforaging==2.0.0        # pulls numpy 2.x and gymnasium 1.x

Usage:

    python3 scripts/record_lbf.py --out tests/fixtures/lbf            # the committed set
    python3 scripts/record_lbf.py --out /tmp/lbf --seeds 100 101      # other seeds
    python3 scripts/record_lbf.py --out /tmp/lbf --only coop-7p-9x9   # one named config
    python3 scripts/record_lbf.py --out /tmp/fuzz --fuzz 2000         # random configs (not committed)

Every episode runs on a freshly constructed `ForagingEnv` (no stale positions,
lbforaging's `spawn_players`). Actions come from a seeded mix of controllers: `uniform` (0..5, so
invalid actions occur), `valid` (uniform over the valid actions) and the package's
own heuristics H1..H4, each with an epsilon chance of a uniform action. The format
is described in docs/reference-format.md.
"""

import argparse
import gzip
import io
import json
import os
import platform
import random
import sys
import types
import importlib.util

import numpy as np
import gymnasium
import lbforaging
from lbforaging.foraging.environment import ForagingEnv, Action

ACTION_NAMES = ["NONE", "NORTH", "SOUTH", "WEST", "EAST", "LOAD"]
STATE_DOC = (
    "current_step, positions [[row,col]] by player, levels by player, "
    "food [[row,col,level]] row-major, food_spawned, game_over"
)


def load_heuristics():
    """Load lbforaging's H1..H4 unmodified.

    `import lbforaging.agents` fails in 2.0.0 (lbforaging's `agents/__init__.py` imports a module it does not ship): heuristic_agent.py
    imports `foraging.environment`, and the package __init__ imports modules that
    need pandas/plotly/networkx. Alias `foraging` to `lbforaging.foraging` (so the
    heuristics' Action is the env's Action) and load the two files by path.
    """
    import lbforaging.foraging as lbf_foraging
    import lbforaging.foraging.environment  # noqa: F401

    sys.modules.setdefault("foraging", lbf_foraging)
    sys.modules.setdefault("foraging.environment", lbf_foraging.environment)
    agents_dir = os.path.join(os.path.dirname(lbforaging.__file__), "agents")
    pkg = types.ModuleType("lbforaging.agents")
    pkg.__path__ = [agents_dir]
    sys.modules["lbforaging.agents"] = pkg
    mods = {}
    for name in ("agent", "heuristic_agent"):
        spec = importlib.util.spec_from_file_location(
            f"lbforaging.agents.{name}", os.path.join(agents_dir, f"{name}.py")
        )
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        mods[name] = mod
    h = mods["heuristic_agent"]
    return {"H1": h.H1, "H2": h.H2, "H3": h.H3, "H4": h.H4}


def config(players, field, food, sight, steps, *, minpl=1, maxpl=2, minfl=1, maxfl=None,
           coop=False, norm=True, levels=True, penalty=0.0):
    return {
        "players": players,
        "min_player_level": minpl,
        "max_player_level": maxpl,
        "min_food_level": minfl,
        "max_food_level": maxfl,
        "field_size": list(field),
        "max_num_food": food,
        "sight": sight,
        "max_episode_steps": steps,
        "force_coop": coop,
        "normalize_reward": norm,
        "grid_observation": False,
        "observe_agent_levels": levels,
        "penalty": penalty,
    }


# The committed fixture set: (name, config, controllers, epsilon). Chosen to cover
# 5x5..19x19, 2..7 players, 1..8 food, sight 1..full, force_coop, penalty, both
# reward modes, both agent-level modes, per-entity level lists, a fixed max food
# level, a non-square grid and a 3-row grid (unit RNG ranges).
CONFIGS = [
    ("2s-8x8-2p-2f", config(2, (8, 8), 2, 2, 50), ["H1", "H2"], 0.1),
    ("8x8-2p-2f-coop", config(2, (8, 8), 2, 8, 50, coop=True), ["H3", "H4"], 0.1),
    ("5x5-3p-1f-full", config(3, (5, 5), 1, 4, 40), ["valid", "H1", "uniform"], 0.0),
    ("2s-10x10-3p-3f", config(3, (10, 10), 3, 2, 60), ["H1", "H4", "valid"], 0.15),
    ("1s-12x12-4p-4f-pen", config(4, (12, 12), 4, 1, 60, penalty=0.1), ["H1", "H2", "H3", "valid"], 0.2),
    ("3s-15x15-5p-6f-raw", config(5, (15, 15), 6, 3, 80, maxpl=3, norm=False), ["H1", "H2", "H3", "H4", "valid"], 0.1),
    ("2s-19x19-7p-8f-nolev", config(7, (19, 19), 8, 2, 70, levels=False), ["H1", "H2", "H3", "H4", "H1", "valid", "uniform"], 0.1),
    ("coop-7p-9x9", config(7, (9, 9), 3, 3, 60, coop=True, penalty=0.05), ["H4"] * 7, 0.1),
    ("lists-6p-11x11", config(6, (11, 11), 5, 3, 60, minpl=[1, 1, 2, 1, 3, 1], maxpl=[2, 3, 3, 1, 4, 2],
                             minfl=[1, 2, 1, 3, 1], maxfl=[2, 4, 3, 5, 6]), ["H3", "H4", "H1", "H2", "valid", "H3"], 0.1),
    ("maxfl-6x6-4p-2f-nolev-raw", config(4, (6, 6), 2, 5, 50, maxfl=2, levels=False, norm=False, penalty=0.25),
     ["H1", "H1", "H2", "uniform"], 0.1),
    ("nonsquare-6x9-3p-3f", config(3, (6, 9), 3, 2, 50), ["H1", "H2", "valid"], 0.1),
    ("3x8-2p-2f", config(2, (3, 8), 2, 1, 40, maxpl=3), ["H1", "valid"], 0.1),
    ("7x7-4p-8f-crowd", config(4, (7, 7), 8, 6, 50, minfl=1, maxfl=4), ["H1", "H2", "H3", "H4"], 0.05),
    ("2s-13x13-2p-4f-coop-pen", config(2, (13, 13), 4, 2, 50, coop=True, penalty=0.1, maxpl=4), ["H2", "H4"], 0.2),
]
DEFAULT_SEEDS = [0, 1, 7, 42, 12345]


def state_of(env):
    rows, cols = np.nonzero(env.field)
    return {
        "current_step": int(env.current_step),
        "positions": [[int(p.position[0]), int(p.position[1])] for p in env.players],
        "levels": [int(p.level) for p in env.players],
        "food": [[int(r), int(c), int(env.field[r, c])] for r, c in zip(rows, cols)],
        "food_spawned": int(env._food_spawned),
        "game_over": bool(env._game_over),
    }


def valid_of(env):
    return [sorted(a.value for a in env._valid_actions[p]) for p in env.players]


def obs_of(nobs):
    out = []
    for o in nobs:
        vals = []
        for v in o.tolist():
            assert float(v).is_integer(), v
            vals.append(int(v))
        out.append(vals)
    return out


def record_episode(name, cfg, controllers, epsilon, seed, max_steps_recorded, heuristics):
    env = ForagingEnv(**cfg)
    policy_rng = np.random.default_rng([seed, 0x1BF])
    random.seed(seed)
    agents = []
    for i, kind in enumerate(controllers):
        agents.append(heuristics[kind](env.players[i]) if kind in heuristics else None)

    lines = []
    header = {
        "type": "header",
        "format": "lbf-ref-jsonl-v1",
        "package": "lbforaging==2.0.0",
        "versions": {
            "lbforaging": "2.0.0",
            "numpy": np.__version__,
            "gymnasium": gymnasium.__version__,
            "python": platform.python_version(),
        },
        "config": cfg,
        "seed": seed,
        "policy": {
            "controllers": controllers,
            "epsilon": epsilon,
            "policy_seed": seed,
            "doc": f"{name}: per agent, uniform = uniform over 0..5, valid = uniform over valid actions, "
                   "H1..H4 = lbforaging heuristics with an epsilon chance of a uniform action",
        },
        "max_steps_recorded": max_steps_recorded,
        "action_names": ACTION_NAMES,
        "state_doc": STATE_DOC,
    }
    lines.append(header)
    nobs, _ = env.reset(seed=seed)
    lines.append({"type": "reset", "seed": seed, "state": state_of(env),
                  "valid_actions": valid_of(env), "obs": obs_of(nobs)})
    returns = [0.0] * cfg["players"]
    end_reason = "max_steps_recorded"
    t = 0
    while t < max_steps_recorded:
        t += 1
        before = state_of(env)
        valid = valid_of(env)
        actions = []
        for i, kind in enumerate(controllers):
            if kind == "uniform":
                a = int(policy_rng.integers(0, 6))
            elif kind == "valid":
                a = int(valid[i][int(policy_rng.integers(0, len(valid[i])))])
            else:
                if policy_rng.random() < epsilon:
                    a = int(policy_rng.integers(0, 6))
                else:
                    a = agents[i]._step(env._make_obs(env.players[i]))
                    a = int(a.value if isinstance(a, Action) else a)
            actions.append(a)
        effective = [a if a in valid[i] else 0 for i, a in enumerate(actions)]
        nobs, rewards, terminated, truncated, _ = env.step(actions)
        rewards = [float(r) for r in rewards]
        for i, r in enumerate(rewards):
            returns[i] += r
        lines.append({
            "type": "step", "t": t, "state_before": before, "valid_actions": valid,
            "actions": actions, "actions_effective": effective, "rewards": rewards,
            "terminated": bool(terminated), "truncated": bool(truncated),
            "obs": obs_of(nobs), "state_after": state_of(env),
        })
        if terminated:
            end_reason = "all_food_collected" if env.field.sum() == 0 else "max_episode_steps"
            break
    lines.append({"type": "end", "steps": t, "returns": returns, "end_reason": end_reason})
    return lines


def write_lines(path, lines):
    text = "".join(json.dumps(obj, separators=(",", ":")) + "\n" for obj in lines).encode("ascii")
    if path.endswith(".gz"):
        buf = io.BytesIO()
        # mtime 0 and no file name: recording the same episode twice gives identical bytes
        with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0) as gz:
            gz.write(text)
        text = buf.getvalue()
    with open(path, "wb") as f:
        f.write(text)


def random_config(rng):
    """A random valid config for fuzzing (`--fuzz`): any size, sight, levels and options."""
    rows, cols = int(rng.integers(3, 15)), int(rng.integers(3, 15))
    if rng.random() < 0.5:
        cols = rows
    players = int(rng.integers(1, min(8, rows * cols)))
    food = int(rng.integers(0, 9))
    sight = int(rng.integers(0, max(rows, cols)))
    if rows != cols:
        sight = min(sight, (min(rows, cols) - 1) // 2)  # the package's bounds assert (lbforaging's `_make_gym_obs`)

    def levels(n, lo, hi):
        if rng.random() < 0.6:
            return int(rng.integers(lo, hi + 1))
        return [int(x) for x in rng.integers(lo, hi + 1, size=n)]

    minpl = levels(players, 1, 3)
    maxpl = [m + int(rng.integers(0, 3)) for m in (minpl if isinstance(minpl, list) else [minpl] * players)]
    if rng.random() < 0.5 and len(set(maxpl)) == 1:
        maxpl = maxpl[0]
    maxfl = None
    minfl = levels(food, 1, 2)
    if rng.random() < 0.4:
        mins = minfl if isinstance(minfl, list) else [minfl] * food
        maxfl = [m + int(rng.integers(0, 4)) for m in mins]
        if rng.random() < 0.5 and len(set(maxfl)) == 1:
            maxfl = maxfl[0]
    elif not isinstance(minfl, list):
        minfl = 1
    else:
        minfl = [1] * food
    return config(players, (rows, cols), food, sight, int(rng.integers(0, 60)), minpl=minpl, maxpl=maxpl,
                  minfl=minfl, maxfl=maxfl, coop=bool(rng.random() < 0.25), norm=bool(rng.random() < 0.7),
                  levels=bool(rng.random() < 0.7), penalty=float(rng.choice([0.0, 0.0, 0.1, 0.25, 1.5])))


def fuzz(args, heuristics):
    """Record `args.fuzz` episodes of random configs, seeds and controllers."""
    rng = np.random.default_rng(args.fuzz_seed)
    kinds = ["uniform", "valid", "H1", "H2", "H3", "H4"]
    total = files = 0
    while files < args.fuzz:
        cfg = random_config(rng)
        controllers = [str(rng.choice(kinds)) for _ in range(cfg["players"])]
        seed = int(rng.integers(0, 2**63))
        try:
            lines = record_episode(f"fuzz{files}", cfg, controllers, float(rng.choice([0.0, 0.1, 0.3])), seed,
                                   args.max_steps_recorded, heuristics)
        except (AssertionError, ValueError):
            continue  # a config the package itself cannot run (its asserts / level draws)
        ext = ".jsonl" if args.plain else ".jsonl.gz"
        write_lines(os.path.join(args.out, f"fuzz-{args.fuzz_seed}-{files}{ext}"), lines)
        total += lines[-1]["steps"]
        files += 1
    print(f"recorded {files} fuzz episodes, {total} steps into {args.out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--seeds", type=int, nargs="+", default=DEFAULT_SEEDS, help="env seeds")
    ap.add_argument("--only", nargs="*", help="record only the configs with these names")
    ap.add_argument("--max-steps-recorded", type=int, default=200, help="recorder step cap")
    ap.add_argument("--plain", action="store_true", help="write .jsonl instead of .jsonl.gz")
    ap.add_argument("--fuzz", type=int, default=0, help="record this many random-config episodes instead")
    ap.add_argument("--fuzz-seed", type=int, default=0, help="seed of the random configs")
    args = ap.parse_args()
    heuristics = load_heuristics()
    os.makedirs(args.out, exist_ok=True)
    if args.fuzz:
        fuzz(args, heuristics)
        return
    total = 0
    for name, cfg, controllers, eps in CONFIGS:
        if args.only and name not in args.only:
            continue
        for seed in args.seeds:
            lines = record_episode(name, cfg, controllers, eps, seed, args.max_steps_recorded, heuristics)
            ext = ".jsonl" if args.plain else ".jsonl.gz"
            write_lines(os.path.join(args.out, f"{name}-s{seed}{ext}"), lines)
            total += lines[-1]["steps"]
    print(f"recorded {total} steps into {args.out}")


if __name__ == "__main__":
    main()
