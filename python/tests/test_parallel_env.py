"""The PettingZoo interface: PettingZoo's own API and seed tests, spaces, masks."""

import gymnasium as gym
import lbforaging  # noqa: F401  (registers the package's ids)
import numpy as np
import pytest
import rware  # noqa: F401
from pettingzoo.test import parallel_api_test
from pettingzoo.test.seed_test import parallel_seed_test

import pfmarl

IDS = ["Foraging-2s-8x8-2p-2f-v3", "Foraging-10x10-3p-3f-coop-v3", "rware-tiny-2ag-v2"]


@pytest.mark.parametrize("env_id", IDS)
def test_parallel_api(env_id):
    parallel_api_test(pfmarl.parallel_env(env_id), num_cycles=600)


@pytest.mark.parametrize("env_id", IDS)
def test_parallel_seed(env_id):
    parallel_seed_test(lambda: pfmarl.parallel_env(env_id), num_cycles=200)


@pytest.mark.parametrize("env_id", IDS)
def test_spaces_are_the_packages(env_id):
    env = pfmarl.parallel_env(env_id)
    package = gym.make(env_id)
    for i, agent in enumerate(env.possible_agents):
        ours, theirs = env.observation_space(agent), package.observation_space[i]
        assert ours.shape == theirs.shape and ours.dtype == theirs.dtype == np.float32
        np.testing.assert_array_equal(ours.low, theirs.low)
        np.testing.assert_array_equal(ours.high, theirs.high)
        assert env.action_space(agent).n == package.action_space[i].n
    assert env.possible_agents == [f"agent_{i}" for i in range(len(package.action_space))]


def test_unseeded_resets_differ_and_continue():
    env = pfmarl.parallel_env("Foraging-8x8-2p-2f-v3")
    firsts = [env.reset()[0]["agent_0"] for _ in range(4)]
    assert any(not np.array_equal(firsts[0], f) for f in firsts[1:])
    a = pfmarl.parallel_env("Foraging-8x8-2p-2f-v3")
    b = pfmarl.parallel_env("Foraging-8x8-2p-2f-v3")
    a.reset(seed=3)
    b.reset(seed=3)
    np.testing.assert_array_equal(a.reset()[0]["agent_1"], b.reset()[0]["agent_1"])


def test_config_overrides_and_state():
    env = pfmarl.parallel_env("Foraging-8x8-2p-2f-v3", max_episode_steps=3, field_size=(6, 7))
    assert env.config["field_size"] == [6, 7]
    env.reset(seed=0)
    steps = 0
    while env.agents:
        env.step({a: 0 for a in env.agents})
        steps += 1
    assert steps == 3
    state = env.state()
    assert state["current_step"] == 3 and len(state["positions"]) == 2
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"agent_0": 0, "agent_1": 0})
