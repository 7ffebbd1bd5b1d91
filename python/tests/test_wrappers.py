"""FilteredObservations on the real packages' envs."""

import gymnasium as gym
import lbforaging  # noqa: F401
import numpy as np
import pytest
import rware  # noqa: F401
from lbforaging.foraging.environment import ForagingEnv
from rware.warehouse import ObservationType, RewardType, Warehouse

import pfmarl
from pfmarl.wrappers import FilteredObservations, mirror


@pytest.mark.parametrize("env_id", ["Foraging-2s-8x8-2p-2f-v3", "rware-tiny-2ag-v2"])
def test_wrapper_keeps_the_package_format_and_reports_both_observations(env_id):
    package = gym.make(env_id)
    env = FilteredObservations(gym.make(env_id), noise_sigma=0.3, particles=256, seed=1)
    obs, info = env.reset(seed=7)
    clean, _ = package.reset(seed=7)
    assert isinstance(obs, tuple) and len(obs) == len(clean)
    for o, c in zip(obs, clean):
        assert o.dtype == np.float32 and o.shape == c.shape
    np.testing.assert_array_equal(info["clean_obs"], np.stack(clean))
    assert not np.array_equal(info["noisy_obs"], info["clean_obs"])
    rng = np.random.default_rng(0)
    exact = total = 0
    for _ in range(30):
        actions = tuple(int(a) for a in rng.integers(env.action_space[0].n, size=len(obs)))
        obs, rewards, done, truncated, info = env.step(actions)
        clean, r, d, _, _ = package.step(actions)
        np.testing.assert_array_equal(info["clean_obs"], np.stack(clean))
        assert rewards == r and done == d
        exact += sum(int(np.array_equal(o, c)) for o, c in zip(obs, clean))
        total += len(obs)
        if done:
            break
    # The filtered observation is right more often than not at sigma 0.3.
    assert exact / total > 0.5, exact / total


@pytest.mark.parametrize("sigma", [0.5, 1.5])
def test_the_filter_sees_what_a_pfmarl_filter_bank_sees(sigma):
    """The wrapper's filter is the default (guided) bank, its likelihood at the
    wrapper's own noise."""
    env = FilteredObservations(gym.make("Foraging-2s-8x8-2p-2f-v3"), noise_sigma=sigma, particles=128, seed=3)
    obs, info = env.reset(seed=2)
    bank = pfmarl.FilterBank("Foraging-2s-8x8-2p-2f-v3", 1, particles=128, seed=3, noise_sigma=sigma)
    np.testing.assert_array_equal(np.stack(obs), bank.reset(info["noisy_obs"][None])[0])
    for actions in [(1, 2), (0, 3), (5, 4), (2, 2), (1, 1), (3, 4), (4, 3), (2, 1)]:
        obs, _, _, _, info = env.step(actions)
        est = bank.update(np.array([actions]), info["noisy_obs"][None])
        np.testing.assert_array_equal(np.stack(obs), est[0])


def test_configs_are_read_from_the_env():
    _, config = mirror(gym.make("Foraging-2s-10x10-3p-3f-v3"))
    assert config["players"] == 3 and config["sight"] == 2 and config["field_size"] == (10, 10)
    direct = ForagingEnv(
        players=2, min_player_level=1, max_player_level=3, min_food_level=1, max_food_level=None,
        field_size=(7, 9), max_num_food=2, sight=3, max_episode_steps=40, force_coop=False,
    )
    base, config = mirror(direct)
    assert config["field_size"] == [7, 9] and config["max_player_level"] == [3, 3]
    env = FilteredObservations(direct, particles=64)
    obs, _ = env.reset(seed=0)
    assert obs[0].shape == direct.observation_space[0].shape
    warehouse = Warehouse(3, 8, 1, 2, 0, 1, 2, None, 100, RewardType.GLOBAL)
    _, config = mirror(warehouse)
    assert config["layout"].count("g") == 2 and config["reward_type"] == "GLOBAL"
    wrapped = FilteredObservations(warehouse, particles=64)
    ref = Warehouse(3, 8, 1, 2, 0, 1, 2, None, 100, RewardType.GLOBAL)
    obs, info = wrapped.reset(seed=5)
    clean, _ = ref.reset(seed=5)
    np.testing.assert_array_equal(info["clean_obs"], np.stack(clean))


def test_configs_pfmarl_cannot_mirror_are_refused_with_the_reason():
    # lbforaging cannot build a grid-observation env under gymnasium >= 1.0; the
    # refusal the wrapper relies on is the one every entry point shares.
    with pytest.raises(ValueError, match="grid observations"):
        pfmarl.parallel_env("Foraging-8x8-2p-2f-v3", grid_observation=True)
    image = Warehouse(3, 8, 1, 2, 0, 1, 2, None, 500, RewardType.INDIVIDUAL,
                      observation_type=ObservationType.IMAGE)
    with pytest.raises(ValueError, match="FLATTENED"):
        FilteredObservations(image)
    with pytest.raises(TypeError, match="lbforaging and rware"):
        FilteredObservations(gym.make("CartPole-v1"))
