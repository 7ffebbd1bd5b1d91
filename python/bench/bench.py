"""Speed of pfmarl from Python, measured against what it replaces, in one run.

Three comparisons, each alternated round by round with its reference and quoted
as medians (timing on shared VMs moves by 30% between runs; alternation keeps
both sides in the same conditions; the bank's ratio is the median of the rounds'
paired ratios):

1. ``FilterBank.update`` from Python on the reference workload (64 filters x 4096
   particles, Foraging-2s-8x8-2p-2f-v3, sigma 0.5, beta 0.5, 2 threads; H1
   episodes, 48 steps cycled, as the native bench records them) against
   ``pfmarl bench --updates N --json`` (the native rate, same machine, same run).
   The Python figure includes what ``update`` returns: the exact observation of
   every filter's MAP estimate, which the native bench does not compute;
2. ``vector_env(..., condition="oracle")`` env-steps/s against the Python package's
   own envs stepped in a loop (LBF and RWARE);
3. ``vector_env(..., condition="filtered", particles=1024, variant="paper")``
   against the package's envs plus the numpy filter of ``scripts/py_baseline_pf.py``
   (LBF 8x8), the same algorithm.

    python python/bench/bench.py                 # about 20 s; the figures, then one JSON line
    python python/bench/bench.py --rounds 3 --json-out bench.json

Needs the module installed (``pip install ./python``), lbforaging and rware, and
the CLI built (``cargo build --release``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import gymnasium as gym
import lbforaging  # noqa: F401
import numpy as np
import rware  # noqa: F401

import pfmarl

ROOT = pathlib.Path(__file__).resolve().parents[2]
REF = "Foraging-2s-8x8-2p-2f-v3"


def median(xs):
    return float(np.median(np.asarray(xs, dtype=float)))


def record_frames(env_id, filters, steps, seed=0):
    """Noisy joint observations and random valid joint actions of `filters` envs."""
    venv = pfmarl.vector_env(env_id, filters, condition="noisy", noise_sigma=0.5, seed=seed, copy=True)
    obs, info = venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = [(None, obs)]
    for _ in range(steps):
        mask = info["action_mask"]
        scores = rng.random(mask.shape) * mask
        actions = scores.argmax(axis=-1)
        obs, _, _, _, info = venv.step(actions)
        frames.append((actions, obs))
    return frames


def h1_frames(filters, steps=48, sigma=0.5):
    """The native bench's kind of workload: lbforaging's H1 agents, one episode per
    filter (reset when done), noisy observations; `steps` steps cycled as the native
    bench cycles its recording."""
    from py_baseline_pf import trajectories

    acts, obs = trajectories(filters, steps, sigma, 0)
    n = acts.shape[2]
    obs = obs.reshape(filters, steps + 1, n, -1).astype(np.float32)
    first = np.ascontiguousarray(obs[:, 0])
    cycle = [
        (np.ascontiguousarray(acts[:, s]), np.ascontiguousarray(obs[:, s + 1])) for s in range(steps)
    ]
    return first, cycle


def python_bank_rate(workload, filters, particles, threads, updates):
    first, cycle = workload
    # The paper variant, the filter `pfmarl bench` measures.
    bank = pfmarl.FilterBank(REF, filters, particles=particles, threads=threads, seed=1,
                             variant="paper")
    bank.reset(first)
    bank.update(*cycle[0])  # warm-up
    t0 = time.perf_counter()
    for k in range(updates):
        bank.update(*cycle[(k + 1) % len(cycle)])
    dt = time.perf_counter() - t0
    return filters * particles * updates / dt


def native_bank_rate(cli, filters, particles, threads, updates):
    out = subprocess.run(
        [str(cli), "bench", "--filters", str(filters), "--particles", str(particles),
         "--threads", str(threads), "--updates", str(updates), "--json"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out)["updates_per_s"]


def pfmarl_steps_per_s(env_id, num_envs, steps, condition, particles=1024, **config):
    venv = pfmarl.vector_env(env_id, num_envs, condition=condition, particles=particles, seed=0, **config)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(venv.n_actions, size=(steps, num_envs, venv.n_agents))
    venv.step(actions[0])
    t0 = time.perf_counter()
    for a in actions[1:]:
        venv.step(a)
    return num_envs * (steps - 1) / (time.perf_counter() - t0)


def package_steps_per_s(env_id, steps, baseline=None):
    """Env-steps/s of the package's env in a Python loop (with a numpy filter per
    step when `baseline` is (BaselineFilter class, particles))."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    n = len(env.action_space)
    rng = np.random.default_rng(0)
    pf = None
    if baseline is not None:
        cls, particles = baseline
        pf = cls(1, particles, np.concatenate(obs)[None], 1)
    t0 = time.perf_counter()
    for _ in range(steps):
        actions = tuple(int(a) for a in rng.integers(env.action_space[0].n, size=n))
        obs, _, done, _, _ = env.step(actions)
        if pf is not None:
            noisy = np.concatenate(obs) + rng.normal(0, 0.5, size=np.concatenate(obs).shape)
            pf.update(np.asarray([actions]), noisy[None].astype(np.float32))
        if done:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--filters", type=int, default=64)
    ap.add_argument("--particles", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--updates", type=int, default=150)
    ap.add_argument("--cli", default=str(ROOT / "target" / "release" / "pfmarl"))
    ap.add_argument("--json-out", help="also write the figures here")
    args = ap.parse_args()
    if not os.path.exists(args.cli):
        sys.exit(f"error: {args.cli} not found; run `cargo build --release` first or pass --cli")
    sys.path.insert(0, str(ROOT / "scripts"))
    from py_baseline_pf import BaselineFilter  # noqa: E402

    workload = h1_frames(args.filters)
    py_rates, native_rates = [], []
    oracle = {e: ([], []) for e in (REF, "rware-tiny-2ag-v2")}
    filtered = ([], [])
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds}", file=sys.stderr)
        py_rates.append(python_bank_rate(workload, args.filters, args.particles, args.threads, args.updates))
        native_rates.append(native_bank_rate(args.cli, args.filters, args.particles, args.threads, args.updates))
        for env_id, (ours, theirs) in oracle.items():
            ours.append(pfmarl_steps_per_s(env_id, 64, 300, "oracle"))
            theirs.append(package_steps_per_s(env_id, 1500))
        filtered[0].append(pfmarl_steps_per_s(REF, 64, 60, "filtered", particles=1024, variant="paper"))
        filtered[1].append(package_steps_per_s(REF, 40, baseline=(BaselineFilter, 1024)))
    result = {
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "pfmarl": pfmarl.__version__,
        "rounds": args.rounds,
        "filter_bank": {
            "workload": f"{REF}, {args.filters} x {args.particles}, sigma 0.5, beta 0.5, {args.threads} threads",
            "python_updates_per_s": median(py_rates),
            "native_updates_per_s": median(native_rates),
            # Paired by round (each Python round beside the native one run after it),
            # which cancels the host's slow minutes better than a ratio of medians.
            "ratio_python_vs_native": median([p / n for p, n in zip(py_rates, native_rates)]),
            "ratio_of_medians": median(py_rates) / median(native_rates),
            "rounds_python": py_rates,
            "rounds_native": native_rates,
        },
        "oracle_vector_env": {
            e: {
                "pfmarl_env_steps_per_s": median(o),
                "package_env_steps_per_s": median(t),
                "ratio": median(o) / median(t),
            }
            for e, (o, t) in oracle.items()
        },
        "filtered_vector_env": {
            "workload": f"{REF}, 64 envs, J = 1024, sigma 0.5",
            "pfmarl_env_steps_per_s": median(filtered[0]),
            "package_plus_numpy_filter_env_steps_per_s": median(filtered[1]),
            "ratio": median(filtered[0]) / median(filtered[1]),
        },
    }
    fb = result["filter_bank"]
    print(f"FilterBank.update from Python: {fb['python_updates_per_s'] / 1e6:.1f} M particle-updates/s; "
          f"pfmarl bench: {fb['native_updates_per_s'] / 1e6:.1f} M/s; ratio {fb['ratio_python_vs_native']:.3f}")
    for e, v in result["oracle_vector_env"].items():
        print(f"vector_env oracle {e}: {v['pfmarl_env_steps_per_s']:.0f} env-steps/s; "
              f"package {v['package_env_steps_per_s']:.0f}; ratio {v['ratio']:.0f}x")
    f = result["filtered_vector_env"]
    print(f"vector_env filtered (J = 1024) {REF}: {f['pfmarl_env_steps_per_s']:.0f} env-steps/s; "
          f"package + numpy filter {f['package_plus_numpy_filter_env_steps_per_s']:.1f}; ratio {f['ratio']:.0f}x")
    if args.json_out:
        pathlib.Path(args.json_out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
