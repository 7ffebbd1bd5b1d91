"""The vector env: shapes, conditions, autoreset, final observations, zero copy,
threads, seeds."""

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import pfmarl

LBF = "Foraging-2s-8x8-2p-2f-v3"


def rollout(venv, steps, seed=0, rng_seed=1):
    rng = np.random.default_rng(rng_seed)
    obs, _ = venv.reset(seed=seed)
    out = [obs.copy()]
    for _ in range(steps):
        obs, rew, term, trunc, info = venv.step(
            rng.integers(venv.n_actions, size=(venv.num_envs, venv.n_agents))
        )
        out.append(np.concatenate([obs.ravel(), rew.ravel(), term, trunc]))
    return out


def test_shapes_dtypes_and_declared_autoreset():
    venv = pfmarl.vector_env(LBF, 4, particles=64)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = venv.reset(seed=5)
    assert obs.shape == (4, 2, venv.obs_dim) and obs.dtype == np.float32
    assert info["clean_obs"].shape == obs.shape
    assert info["action_mask"].shape == (4, 2, 6) and info["action_mask"].dtype == bool
    assert venv.observation_space.shape == obs.shape
    assert venv.single_observation_space.contains(obs[0])
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert rew.shape == (4, 2) and rew.dtype == np.float32
    assert term.shape == trunc.shape == (4,) and term.dtype == bool


@pytest.mark.parametrize("env_id", [LBF, "rware-tiny-2ag-v2"])
def test_conditions_against_the_clean_observation(env_id):
    rng = np.random.default_rng(0)
    envs = {
        c: pfmarl.vector_env(env_id, 3, condition=c, noise_sigma=0.4, particles=256, seed=2)
        for c in ("oracle", "noisy", "filtered", "rounded")
    }
    outs = {c: v.reset(seed=2) for c, v in envs.items()}
    exact = {c: 0 for c in envs}
    total = 0
    for _ in range(40):
        actions = rng.integers(envs["oracle"].n_actions, size=(3, envs["oracle"].n_agents))
        outs = {c: v.step(actions) for c, v in envs.items()}
        clean = outs["oracle"][4]["clean_obs"]
        # Every condition steps the same envs (same seeds, same actions).
        for c in envs:
            np.testing.assert_array_equal(outs[c][4]["clean_obs"], clean)
            exact[c] += int((outs[c][0] == clean).all(axis=2).sum())
        total += clean.shape[0] * clean.shape[1]
        np.testing.assert_array_equal(outs["oracle"][0], clean)
        rounded = outs["rounded"][0]
        np.testing.assert_array_equal(rounded, np.round(rounded))
    assert exact["oracle"] == total
    assert exact["noisy"] == 0
    # The filter's estimate is an exact observation of a state; it should beat
    # rounding the noisy observation entry by entry.
    assert exact["filtered"] > exact["rounded"], exact


def test_next_step_autoreset_and_final_obs():
    venv = pfmarl.vector_env(LBF, 2, condition="oracle", seed=0, max_episode_steps=4)
    venv.reset(seed=0)
    zeros = np.zeros((2, 2), dtype=np.int64)
    for t in range(1, 5):
        obs, rew, term, trunc, info = venv.step(zeros)
    assert (trunc | term).all(), "the step limit ends both episodes at step 4"
    assert trunc.all() or term.any()
    np.testing.assert_array_equal(info["final_obs"], obs)
    assert info["_final_obs"].all()
    final = obs.copy()
    obs, rew, term, trunc, info = venv.step(np.full((2, 2), 5))  # actions ignored
    assert not (term | trunc).any() and (rew == 0).all() and "final_obs" not in info
    assert not np.array_equal(obs, final), "the reset started new episodes"
    state = venv.states()[0]
    assert state["current_step"] == 0


def test_lbf_step_limit_is_a_truncation_and_collected_food_a_termination():
    venv = pfmarl.vector_env(LBF, 16, condition="oracle", seed=3)
    venv.reset(seed=3)
    rng = np.random.default_rng(3)
    seen_term = seen_trunc = False
    for _ in range(400):
        mask = venv._mask
        # Load when possible, else move at random: some episodes clear the field.
        actions = np.where(mask[:, :, 5], 5, rng.integers(1, 5, size=(16, 2)))
        _, _, term, trunc, _ = venv.step(actions)
        assert not (term & trunc).any()
        seen_term |= term.any()
        seen_trunc |= trunc.any()
    assert seen_term and seen_trunc


def test_results_do_not_depend_on_threads():
    a = rollout(pfmarl.vector_env(LBF, 5, particles=300, threads=1), 60)
    b = rollout(pfmarl.vector_env(LBF, 5, particles=300, threads=2), 60)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_seeds_repeat_and_differ():
    a = rollout(pfmarl.vector_env(LBF, 2, particles=64, seed=1), 20, seed=1)
    b = rollout(pfmarl.vector_env(LBF, 2, particles=64, seed=9), 20, seed=1)
    c = rollout(pfmarl.vector_env(LBF, 2, particles=64, seed=1), 20, seed=2)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)  # reset(seed=1) decides, not the constructor
    assert any(not np.array_equal(x, y) for x, y in zip(a, c))


def test_returned_arrays_are_the_buffers_unless_copy():
    venv = pfmarl.vector_env(LBF, 2, condition="noisy")
    obs0, info0 = venv.reset(seed=0)
    obs1, rew1, *_ , info1 = venv.step(np.zeros((2, 2), np.int64))
    assert obs0 is obs1 and info0["clean_obs"] is info1["clean_obs"]
    assert np.shares_memory(obs1, venv._obs)
    copying = pfmarl.vector_env(LBF, 2, condition="noisy", copy=True)
    o0, _ = copying.reset(seed=0)
    o1, *_ = copying.step(np.zeros((2, 2), np.int64))
    assert o0 is not o1 and not np.shares_memory(o1, copying._obs)
    np.testing.assert_array_equal(o1, obs1)


def test_bad_input_is_refused_with_the_argument_named():
    venv = pfmarl.vector_env(LBF, 2, particles=32)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 2), np.int64))
    venv.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 2\)"):
        venv.step(np.zeros((3, 2), np.int64))
    with pytest.raises(ValueError, match=r"actions\[1, 0\] = 6 is not an action: expected 0 to 5"):
        venv.step(np.array([[0, 0], [6, 0]]))
    with pytest.raises(ValueError, match="integers"):
        venv.step(np.full((2, 2), 0.5))
    for kwargs, message in [
        ({"condition": "psychic"}, "condition"),
        ({"noise_sigma": -1.0}, "noise_sigma"),
        ({"miss_prob": 2.0}, "miss_prob"),
        ({"particles": 0}, "particles"),
        ({"alpha": 1.0, "variant": "paper"}, "alpha = 1 must be in"),
        # The guided filter (the default) has no alpha: refused, not ignored.
        ({"alpha": 0.5}, "pass variant=\"paper\""),
        ({"beta": 0.0}, "beta"),
        ({"estimate": "mean"}, "estimate"),
        ({"threads": 100000}, "threads"),
        ({"players": "two"}, "players"),
        ({"feild_size": 3}, "feild_size"),
    ]:
        with pytest.raises(ValueError, match=message):
            pfmarl.vector_env(LBF, 2, **kwargs)
    with pytest.raises(ValueError, match="unknown env id 'CartPole-v1'.*pfmarl envs"):
        pfmarl.vector_env("CartPole-v1", 2)
    with pytest.raises(ValueError, match="num_envs"):
        pfmarl.vector_env(LBF, 0)
    # A kind of noise the env's observations cannot carry is refused, not run as 0.
    with pytest.raises(ValueError, match="miss_prob = 0.1, but these observations have no entity slots"):
        pfmarl.vector_env("rware-tiny-2ag-v2", 2, miss_prob=0.1)
    with pytest.raises(ValueError, match="flip_prob = 0.1, but these observations have no binary features"):
        pfmarl.vector_env(LBF, 2, flip_prob=0.1)


def _round(x):
    # Rust's f32::round: halves away from zero.
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def _view_mask(obs, rows, cols, n_food):
    """lbforaging's valid-action rule read off one agent's vector observation:
    moves into food or off a grid edge the view shows are refused, LOAD needs
    adjacent food (the scalar reference of ``mask="observed"``)."""
    v = _round(obs)
    food = {(int(v[3 * k]), int(v[3 * k + 1])) for k in range(n_food) if v[3 * k + 2] >= 1}
    agents = v[3 * n_food:].reshape(-1, 3)
    seen = [a for a in agents if a[0] >= 0]
    r, c = (int(seen[0][0]), int(seen[0][1])) if seen else (0, 0)
    around = [(r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)]
    moves = [r > 0, r + 1 < rows, c > 0, c + 1 < cols]
    return np.array(
        [True] + [ok and cell not in food for ok, cell in zip(moves, around)]
        + [any(cell in food for cell in around)]
    )


@pytest.mark.parametrize(
    "env_id, condition, same",
    [("Foraging-8x8-2p-2f-v3", "oracle", True), (LBF, "noisy", False), (LBF, "filtered", False)],
)
def test_observed_masks_follow_what_the_agents_see(env_id, condition, same):
    kw = dict(condition=condition, noise_sigma=1.0, particles=128, seed=3)
    env_mask = pfmarl.vector_env(env_id, 4, **kw)
    observed = pfmarl.vector_env(env_id, 4, mask="observed", **kw)
    assert observed.mask == "observed"
    rng = np.random.default_rng(3)
    (_, a), (obs, b) = env_mask.reset(seed=3), observed.reset(seed=3)
    differ = 0
    for _ in range(60):
        for e in range(4):
            for i in range(2):
                expected = _view_mask(obs[e, i], 8, 8, 2)
                np.testing.assert_array_equal(b["action_mask"][e, i], expected)
        differ += int((a["action_mask"] != b["action_mask"]).any(axis=2).sum())
        actions = rng.integers(6, size=(4, 2))
        a = env_mask.step(actions)[4]
        obs, *_, b = observed.step(actions)
    # A view as large as the grid shows every edge: clean views give the env's
    # mask; noisy readings and estimates do not always.
    assert (differ == 0) == same, differ


def test_an_unknown_mask_is_refused():
    with pytest.raises(ValueError, match="mask"):
        pfmarl.vector_env(LBF, 1, mask="true")
