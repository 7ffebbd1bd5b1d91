"""What a filter's start costs from Python, beside an update, and what it does to a
filtered vector env with short episodes.

Every episode of a filtered vector env starts its filter again (a new particle set
drawn from the first reading), so with short episodes the starts, not the updates,
set the pace. One thread, Foraging-2s-8x8-2p-2f-v3, 16 filters or envs, J = 512:

1. ``FilterBank.reset`` per filter (paper variant with ``init="observation"`` and
   ``init="prior"``, and the guided variant), against ``FilterBank.update`` per
   filter over the 30 updates after the start (for the guided variant these are
   its first updates, which propose on every copy);
2. ``vector_env(..., condition="filtered", variant="paper")`` per step with episodes
   of 5 and of 50 steps (``max_episode_steps``), random actions.

Medians over repeats; run it two or three times, as timing on shared VMs moves by 30%.

    python python/bench/starts.py

Needs only the module installed (``pip install ./python``).
"""

from __future__ import annotations

import time

import numpy as np

import pfmarl

ENV = "Foraging-2s-8x8-2p-2f-v3"
FILTERS = 16
PARTICLES = 512
REPEATS = 30


def per_filter_ms(run) -> float:
    """The median of `REPEATS` timed calls of `run`, per filter, in ms."""
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)) / FILTERS


def starts_and_updates() -> dict[str, float]:
    """Start and update times per filter for each setting."""
    first, _ = pfmarl.vector_env(ENV, FILTERS, condition="noisy", seed=3).reset()
    first = np.asarray(first, dtype=np.float32)
    out = {}
    settings = [
        ("paper, init observation", dict(variant="paper")),
        ("paper, init prior", dict(variant="paper", init="prior")),
        ("guided", dict(variant="guided")),
    ]
    for name, kwargs in settings:
        bank = pfmarl.FilterBank(ENV, FILTERS, particles=PARTICLES, threads=1, **kwargs)
        obs = first.reshape(bank.filters, bank.n_agents, bank.obs_dim)
        bank.reset(obs)
        out[f"start, {name}"] = per_filter_ms(lambda: bank.reset(obs))
        bank.reset(obs)
        actions = np.zeros((FILTERS, bank.n_agents), dtype=np.int64)
        out[f"update, {name}"] = per_filter_ms(lambda: bank.update(actions, obs))
    return out


def vector_steps() -> dict[str, float]:
    """Milliseconds per step of a filtered vector env by episode length."""
    out = {}
    rng = np.random.default_rng(0)
    for steps in (5, 50):
        env = pfmarl.vector_env(
            ENV,
            FILTERS,
            condition="filtered",
            variant="paper",
            particles=PARTICLES,
            threads=1,
            seed=0,
            max_episode_steps=steps,
        )
        env.reset()
        actions = rng.integers(0, 6, size=(1000, FILTERS, env.n_agents))
        for a in actions[:50]:
            env.step(a)
        start = time.perf_counter()
        for a in actions[50:]:
            env.step(a)
        out[f"vector env step, {steps}-step episodes"] = (
            1e3 * (time.perf_counter() - start) / len(actions[50:])
        )
    return out


def main() -> None:
    print(f"{ENV}, {FILTERS} filters of {PARTICLES} particles, one thread")
    for name, ms in {**starts_and_updates(), **vector_steps()}.items():
        unit = "ms a step" if name.startswith("vector") else "ms per filter"
        print(f"{name:45s} {ms:8.4f} {unit}")


if __name__ == "__main__":
    main()
