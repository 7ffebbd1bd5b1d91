"""The worked example of docs/python.md: a policy trained in Python on the
filtered vector env collects more than acting uniformly over valid actions."""

import importlib.util
import pathlib

import numpy as np


def load_example():
    path = pathlib.Path(__file__).parents[1] / "examples" / "reinforce.py"
    spec = importlib.util.spec_from_file_location("reinforce_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_reinforce_beats_the_uniform_policy_on_held_out_episodes():
    example = load_example()
    theta, curve = example.train(iterations=60, num_envs=32, condition="filtered", seed=0)
    assert len(curve) == 60 and np.all(np.isfinite(theta))
    trained = example.evaluate(theta, episodes=8)
    uniform = example.evaluate(np.zeros_like(theta), episodes=8)
    # 256 held episodes each: a 25% margin is several standard errors of the difference
    # (with these seeds the trained policy collects 1.34x uniform on a 2-core AVX-512 VM).
    assert trained > 1.25 * uniform, (trained, uniform)
