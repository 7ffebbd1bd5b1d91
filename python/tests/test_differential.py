"""Live differential tests: pfmarl's ports against lbforaging==2.0.0 and rware==2.0.0
installed from the registry, over whole episodes with random configs, seeds and
actions: every observation, reward, end and (LBF) action mask equal."""

import gymnasium as gym
import lbforaging  # noqa: F401
import numpy as np
import pytest
import rware  # noqa: F401
from lbforaging.foraging.environment import Action as LbfAction

import pfmarl


def lbf_mask(package):
    env = package.unwrapped
    return np.array(
        [[LbfAction(a) in env._valid_actions[p] for a in range(6)] for p in env.players]
    )


def random_lbf_cases(rng, count):
    """Random registered ids, some with overridden constructor parameters."""
    ids = [i for i in pfmarl.env_ids() if i.startswith("Foraging")]
    cases = []
    for k in range(count):
        env_id = ids[rng.integers(len(ids))]
        config = {}
        if k % 3 == 1:
            config = {"max_episode_steps": int(rng.integers(5, 40)), "penalty": 0.25}
        if k % 3 == 2:
            config = {"observe_agent_levels": False, "normalize_reward": False}
        cases.append((env_id, config, int(rng.integers(2**31))))
    return cases


def package_env(env_id, config):
    """The package's env of `env_id` with constructor parameters overridden (not
    through gym.make, which takes max_episode_steps for its TimeLimit wrapper)."""
    if not config:
        return gym.make(env_id)
    spec = gym.spec(env_id)
    return gym.make(env_id).unwrapped.__class__(**{**spec.kwargs, **config})


def run_pair(env_id, config, seed, rng, mask_of=None, episodes=2):
    ours = pfmarl.parallel_env(env_id, **config)
    package = package_env(env_id, config)
    steps = 0
    for episode in range(episodes):
        s = seed if episode == 0 else None
        o_ours, i_ours = ours.reset(seed=s)
        o_pkg, _ = package.reset(seed=s)
        for i, agent in enumerate(ours.possible_agents):
            np.testing.assert_array_equal(o_ours[agent], o_pkg[i], err_msg=f"{env_id} reset")
        done = False
        while not done:
            if mask_of is not None:
                want = mask_of(package)
                got = np.array([i_ours[a]["action_mask"] for a in ours.possible_agents], bool)
                np.testing.assert_array_equal(got, want, err_msg=f"{env_id} mask at {steps}")
            n_actions = ours.action_space("agent_0").n
            actions = rng.integers(n_actions, size=len(ours.possible_agents))
            o_ours, r_ours, t_ours, tr_ours, i_ours = ours.step(
                {a: int(actions[i]) for i, a in enumerate(ours.possible_agents)}
            )
            o_pkg, r_pkg, done, truncated, _ = package.step(tuple(int(a) for a in actions))
            assert not truncated
            for i, agent in enumerate(ours.possible_agents):
                np.testing.assert_array_equal(o_ours[agent], o_pkg[i], err_msg=f"{env_id} step {steps}")
                assert r_ours[agent] == np.float32(r_pkg[i]), (env_id, steps, r_ours, r_pkg)
                assert t_ours[agent] == done and not tr_ours[agent]
            steps += 1
    return steps


def test_lbf_matches_the_package(rng):
    total = 0
    for env_id, config, seed in random_lbf_cases(rng, 24):
        total += run_pair(env_id, config, seed, rng, mask_of=lbf_mask)
    assert total > 24 * 2 * 5


@pytest.mark.parametrize("env_id", ["rware-tiny-2ag-v2", "rware-small-4ag-v2", "rware-tiny-4ag-hard-v2"])
def test_rware_matches_the_package(env_id, rng):
    seed = int(rng.integers(2**31))
    assert run_pair(env_id, {}, seed, rng, episodes=1) == 500


def test_rware_with_overrides_matches(rng):
    config = {"max_steps": 120, "max_inactivity_steps": 60, "sensor_range": 2, "reward_type": "GLOBAL"}
    import rware as pkg

    theirs = dict(config, reward_type=pkg.RewardType.GLOBAL)
    ours = pfmarl.parallel_env("rware-small-2ag-v2", **config)
    package = package_env("rware-small-2ag-v2", theirs)
    o1, _ = ours.reset(seed=9)
    o2, _ = package.reset(seed=9)
    done, steps = False, 0
    while not done:
        actions = rng.integers(5, size=2)
        o1, r1, t1, _, _ = ours.step({"agent_0": int(actions[0]), "agent_1": int(actions[1])})
        o2, r2, done, _, _ = package.step(tuple(int(a) for a in actions))
        np.testing.assert_array_equal(o1["agent_1"], o2[1])
        assert [r1["agent_0"], r1["agent_1"]] == [np.float32(r) for r in r2]
        assert t1["agent_0"] == done
        steps += 1
    assert steps <= 120


@pytest.mark.parametrize("env_id", ["Foraging-2s-8x8-2p-2f-v3", "rware-tiny-2ag-v2"])
def test_vector_env_oracle_is_the_package_with_autoreset(env_id, rng):
    """Env i of an oracle vector env is the package's env reset with seed s + i,
    then reset() (unseeded) after every end: next-step autoreset."""
    num, seed = 3, 77
    venv = pfmarl.vector_env(env_id, num, condition="oracle", seed=seed, max_steps=60) if env_id.startswith(
        "rware"
    ) else pfmarl.vector_env(env_id, num, condition="oracle", seed=seed)
    packages = [
        package_env(env_id, {"max_steps": 60}) if env_id.startswith("rware") else gym.make(env_id)
        for _ in range(num)
    ]
    obs, _ = venv.reset(seed=seed)
    for i, p in enumerate(packages):
        o, _ = p.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], np.stack(o))
    pending = np.zeros(num, bool)
    ends = 0
    for _ in range(200):
        actions = rng.integers(venv.n_actions, size=(num, venv.n_agents))
        obs, rewards, term, trunc, _ = venv.step(actions)
        for i, p in enumerate(packages):
            if pending[i]:
                o, _ = p.reset()
                assert rewards[i].sum() == 0 and not term[i] and not trunc[i]
            else:
                o, r, done, _, _ = p.step(tuple(int(a) for a in actions[i]))
                np.testing.assert_array_equal(rewards[i], np.asarray(r, np.float32))
                assert bool(term[i] or trunc[i]) == done
                ends += int(done)
            np.testing.assert_array_equal(obs[i], np.stack(o))
        pending = term | trunc
    assert ends >= 3
