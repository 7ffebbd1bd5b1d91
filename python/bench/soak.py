"""Memory under sustained load: many short episodes with resets through the vector
env (its runner and filter bank), resident memory read after a warm-up and at the end.

    python python/bench/soak.py                  # 100000 steps of 16 envs (about 270000 episodes), 3 minutes
    python python/bench/soak.py --steps 1000000  # the long soak
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import pfmarl


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Foraging-2s-8x8-2p-2f-v3")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--particles", type=int, default=512)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--episode-steps", type=int, default=5)
    args = ap.parse_args()
    limit = {"max_episode_steps": args.episode_steps} if args.env.startswith("Foraging") else {"max_steps": args.episode_steps}
    venv = pfmarl.vector_env(args.env, args.envs, condition="filtered", particles=args.particles, seed=0, **limit)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(venv.n_actions, size=(64, args.envs, venv.n_agents))
    warm_at = min(args.steps // 10, 10_000)
    start, episodes, warm = rss_bytes(), 0, None
    t0 = time.perf_counter()
    for step in range(args.steps):
        _, _, term, trunc, _ = venv.step(actions[step % 64])
        episodes += int((term | trunc).sum())
        if step == warm_at:
            warm = rss_bytes()
    end = rss_bytes()
    print(json.dumps({
        "env": args.env, "envs": args.envs, "particles": args.particles, "steps": args.steps,
        "episodes": episodes, "seconds": round(time.perf_counter() - t0, 1),
        "rss_start_mb": round(start / 2**20, 2), "rss_after_warmup_mb": round(warm / 2**20, 2),
        "rss_end_mb": round(end / 2**20, 2), "growth_after_warmup_kb": round((end - warm) / 1024, 1),
    }))


if __name__ == "__main__":
    main()
