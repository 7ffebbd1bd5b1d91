"""The filter bank on numpy arrays."""

import os
import signal
import time
import warnings

import numpy as np
import pytest

import pfmarl

LBF = "Foraging-2s-8x8-2p-2f-v3"


def noisy_episode(env_id, num, steps, seed, sigma=0.5):
    """Noisy observations, actions and clean observations from a noisy vector env."""
    venv = pfmarl.vector_env(env_id, num, condition="noisy", noise_sigma=sigma, seed=seed, copy=True)
    obs, info = venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = [(None, obs, info["clean_obs"])]
    for _ in range(steps):
        actions = rng.integers(venv.n_actions, size=(num, venv.n_agents))
        obs, _, term, trunc, info = venv.step(actions)
        if (term | trunc).any():
            break
        frames.append((actions, obs, info["clean_obs"]))
    return frames


@pytest.mark.parametrize("env_id", [LBF, "rware-tiny-2ag-v2"])
def test_bank_is_the_vector_envs_filter(env_id):
    """The bank fed the noisy env's observations gives the filtered env's
    observations: two paths through the core, one answer."""
    frames = noisy_episode(env_id, 3, 25, seed=4)
    filtered = pfmarl.vector_env(env_id, 3, condition="filtered", particles=200, seed=4, copy=True)
    bank = pfmarl.FilterBank(env_id, 3, particles=200, seed=4)
    obs, _ = filtered.reset(seed=4)
    np.testing.assert_array_equal(bank.reset(frames[0][1]), obs)
    for actions, noisy, _ in frames[1:]:
        obs, *_ = filtered.step(actions)
        np.testing.assert_array_equal(bank.update(actions, noisy), obs)


@pytest.mark.parametrize("env_id", [LBF, "rware-tiny-2ag-v2"])
def test_pooled_views_are_the_same_on_both_paths_and_the_map_with_one_particle(env_id):
    """estimate="views" reaches the core on both paths (bank and vector env agree,
    step for step, threads apart), and with one particle it is the MAP's observation."""
    frames = noisy_episode(env_id, 3, 20, seed=6)
    filtered = pfmarl.vector_env(
        env_id, 3, condition="filtered", particles=200, seed=6, estimate="views", copy=True
    )
    bank = pfmarl.FilterBank(env_id, 3, particles=200, seed=6, estimate="views", threads=2)
    single = pfmarl.FilterBank(env_id, 3, particles=1, seed=6, estimate="views")
    single_map = pfmarl.FilterBank(env_id, 3, particles=1, seed=6)
    obs, _ = filtered.reset(seed=6)
    np.testing.assert_array_equal(bank.reset(frames[0][1]), obs)
    np.testing.assert_array_equal(single.reset(frames[0][1]), single_map.reset(frames[0][1]))
    for actions, noisy, _ in frames[1:]:
        obs, *_ = filtered.step(actions)
        np.testing.assert_array_equal(bank.update(actions, noisy), obs)
        np.testing.assert_array_equal(
            single.update(actions, noisy), single_map.update(actions, noisy)
        )
    with pytest.raises(ValueError, match="views"):
        pfmarl.FilterBank(env_id, 3, estimate="view")


def test_estimates_find_the_clean_observation_without_noise():
    frames = noisy_episode(LBF, 8, 30, seed=1, sigma=0.0)
    bank = pfmarl.FilterBank(LBF, 8, particles=512, seed=1)
    est = bank.reset(frames[0][1])
    exact = total = 0
    for actions, noisy, clean in frames[1:]:
        est = bank.update(actions, noisy)
        exact += int((est == clean).all(axis=2).sum())
        total += clean.shape[0] * clean.shape[1]
    assert exact / total > 0.9, exact / total


@pytest.mark.parametrize("env_id", [LBF, "rware-tiny-2ag-v2"])
def test_the_guided_variant_is_the_vector_envs_too_and_beats_the_papers(env_id):
    """variant="guided" reaches the core on both paths (bank and vector env agree),
    it is both paths' default, and its estimates are exact more often than the
    paper's on the same frames."""
    frames = noisy_episode(env_id, 4, 25, seed=6)
    # The vector env's default filter: it must be the guided bank's.
    filtered = pfmarl.vector_env(env_id, 4, condition="filtered", particles=256, seed=6,
                                 copy=True)
    obs, _ = filtered.reset(seed=6)
    banks = {v: pfmarl.FilterBank(env_id, 4, particles=256, seed=6, variant=v) for v in ("paper", "guided")}
    banks["default"] = pfmarl.FilterBank(env_id, 4, particles=256, seed=6, copy=True)
    exact = dict.fromkeys(banks, 0)
    for v, bank in banks.items():
        est = bank.reset(frames[0][1])
        if v != "paper":
            np.testing.assert_array_equal(est, obs)
    for actions, noisy, clean in frames[1:]:
        obs, *_ = filtered.step(actions)
        for v, bank in banks.items():
            est = bank.update(actions, noisy)
            if v != "paper":
                np.testing.assert_array_equal(est, obs)
            exact[v] += int((est == clean).all(axis=2).sum())
    assert exact["guided"] > exact["paper"], exact
    with pytest.raises(ValueError, match="variant"):
        pfmarl.FilterBank(env_id, 1, variant="best")
    # alpha is the paper filter's: with the guided one it is refused, not ignored.
    with pytest.raises(ValueError, match='pass variant="paper"'):
        pfmarl.FilterBank(env_id, 1, alpha=0.5)
    pfmarl.FilterBank(env_id, 1, alpha=0.5, variant="paper")


def test_weights_states_and_marginals():
    frames = noisy_episode(LBF, 2, 5, seed=2)
    bank = pfmarl.FilterBank(LBF, 2, particles=128, seed=2)
    bank.reset(frames[0][1])
    for actions, noisy, _ in frames[1:]:
        bank.update(actions, noisy)
    w = bank.weights()
    assert w.shape == (2, 128) and w.dtype == np.float32 and (w >= 0).all()
    states = bank.map_states()
    assert len(states) == 2 and len(states[0]["positions"]) == 2
    m = bank.marginals()
    assert m["food"].shape == (2, 8, 8) and m["agents"].shape == (2, 2, 8, 8)
    np.testing.assert_allclose(m["agents"].sum(axis=(2, 3)), 1.0, rtol=1e-9)
    # The MAP particle's agent cells carry weight in the marginals.
    for f, s in enumerate(states):
        for a, pos in enumerate(s["positions"]):
            r, c = (pos["row"], pos["col"]) if isinstance(pos, dict) else pos
            assert m["agents"][f, a, r, c] > 0
    rw = pfmarl.FilterBank("rware-tiny-2ag-v2", 1, particles=32)
    rw.reset(np.zeros((1, 2, rw.obs_dim), np.float32))
    with pytest.raises(ValueError, match="LBF"):
        rw.marginals()


def test_bank_threads_do_not_change_results():
    frames = noisy_episode(LBF, 6, 20, seed=3)
    outs = []
    for threads in (1, 2):
        bank = pfmarl.FilterBank(LBF, 6, particles=256, seed=3, threads=threads, copy=True)
        seq = [bank.reset(frames[0][1])]
        seq += [bank.update(a, o) for a, o, _ in frames[1:]]
        outs.append((seq, bank.weights()))
    for x, y in zip(outs[0][0], outs[1][0]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_bad_input_raises_value_errors_naming_the_argument():
    bank = pfmarl.FilterBank(LBF, 2, particles=16)
    shape = (2, 2, bank.obs_dim)
    with pytest.raises(RuntimeError, match="reset"):
        bank.update(np.zeros((2, 2)), np.zeros(shape))
    with pytest.raises(ValueError, match=r"obs must have shape \(2, 2, 12\)"):
        bank.reset(np.zeros((2, 12)))
    bad = np.zeros(shape, np.float32)
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"obs\[1, 0, 3\] is nan; observations must be finite"):
        bank.reset(bad)
    bank.reset(np.zeros(shape, np.float32))
    bad[1, 0, 3] = np.inf
    with pytest.raises(ValueError, match="finite"):
        bank.update(np.zeros((2, 2), np.int64), bad)
    with pytest.raises(ValueError, match=r"actions\[0, 1\] = 9 is not an action: expected 0 to 5"):
        bank.update(np.array([[0, 9], [0, 0]]), np.zeros(shape))
    with pytest.raises(ValueError, match="actions must have shape"):
        bank.update(np.zeros(4, np.int64), np.zeros(shape))
    with pytest.raises(ValueError, match="mutation"):
        pfmarl.FilterBank(LBF, 2, mutation={"jump": 0.1})
    with pytest.raises(ValueError, match="init"):
        pfmarl.FilterBank(LBF, 2, init="truth")
    with pytest.raises(ValueError, match="filters"):
        pfmarl.FilterBank(LBF, 0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the platform has no fork")
def test_a_forked_child_updates_its_copy_of_the_bank_without_the_helpers():
    """A child made by fork has the bank's memory but not its helper threads: it
    updates on its own thread (it would wait for the helpers forever otherwise),
    with the parent's results."""
    frames = noisy_episode(LBF, 4, 6, seed=2)
    bank = pfmarl.FilterBank(LBF, 4, particles=200, seed=2, threads=2, copy=True)
    bank.reset(frames[0][1])
    bank.update(frames[1][0], frames[1][1])
    read, write = os.pipe()
    with warnings.catch_warnings():
        # Python warns that forking a process with threads may deadlock: the point here.
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.close(read)
            out = bank.update(frames[2][0], frames[2][1])
            os.write(write, out.astype(np.float32).tobytes())
            code = 0
        finally:
            os._exit(code)
    os.close(write)
    deadline = time.monotonic() + 60
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("the forked child hung in update()")
        time.sleep(0.02)
    with os.fdopen(read, "rb") as r:
        got = np.frombuffer(r.read(), dtype=np.float32)
    assert os.waitstatus_to_exitcode(status) == 0
    expected = bank.update(frames[2][0], frames[2][1])
    np.testing.assert_array_equal(got.reshape(expected.shape), expected)


def test_a_bank_told_of_misses_is_the_vector_envs_filter_with_them():
    """The guided filter proposes at every late update where the observations miss
    entities: the bank given ``miss_prob`` is the filtered env's filter, which knows its
    noise, and the bank not given it differs once the early updates are over."""
    num, seed = 2, 5
    noisy = pfmarl.vector_env(LBF, num, condition="noisy", miss_prob=0.2, seed=seed, copy=True)
    filtered = pfmarl.vector_env(
        LBF, num, condition="filtered", miss_prob=0.2, particles=200, seed=seed, copy=True
    )
    told = pfmarl.FilterBank(LBF, num, particles=200, seed=seed, miss_prob=0.2)
    blind = pfmarl.FilterBank(LBF, num, particles=200, seed=seed)
    obs, _ = noisy.reset(seed=seed)
    want, _ = filtered.reset(seed=seed)
    np.testing.assert_array_equal(told.reset(obs), want)
    blind.reset(obs)
    rng = np.random.default_rng(seed)
    differs = False
    for _ in range(40):
        actions = rng.integers(noisy.n_actions, size=(num, noisy.n_agents))
        obs, _, term, trunc, _ = noisy.step(actions)
        want, *_ = filtered.step(actions)
        if (term | trunc).any():
            break
        np.testing.assert_array_equal(told.update(actions, obs), want)
        differs |= not np.array_equal(blind.update(actions, obs), want)
    assert differs
    with pytest.raises(ValueError, match="miss_prob"):
        pfmarl.FilterBank(LBF, 1, miss_prob=1.5)
    # RWARE's observations have no entity slots to miss.
    with pytest.raises(ValueError, match="miss_prob = 0.1, but these observations have no entity slots"):
        pfmarl.FilterBank("rware-tiny-2ag-v2", 1, miss_prob=0.1)


def test_guided_parameters_reach_the_filter_on_both_paths():
    """``guided`` sets the guided filter's parameters by their sweep names: the
    default's own value changes nothing, another one changes the estimates, and the
    bank and the vector env given it agree step by step."""
    num, seed, sigma = 2, 7, 1.0
    frames = noisy_episode(LBF, num, 25, seed=seed, sigma=sigma)
    kw = dict(particles=200, seed=seed, noise_sigma=sigma)
    default = pfmarl.FilterBank(LBF, num, copy=True, **kw)
    # At sigma 1 the default dither's width is 4 sigma - 1 = 3 and the copy weight 0.3.
    same = pfmarl.FilterBank(LBF, num, copy=True, guided={"dither": 3, "copy-weight": 0.3}, **kw)
    narrow = pfmarl.FilterBank(LBF, num, copy=True, guided={"dither": 1}, **kw)
    filtered = pfmarl.vector_env(
        LBF, num, condition="filtered", copy=True, guided={"dither": 1}, **kw
    )
    obs, _ = filtered.reset(seed=seed)
    first = frames[0][1]
    want = default.reset(first)
    np.testing.assert_array_equal(same.reset(first), want)
    np.testing.assert_array_equal(narrow.reset(first), obs)
    differs = False
    for actions, noisy, _ in frames[1:]:
        obs, *_ = filtered.step(actions)
        want = default.update(actions, noisy)
        np.testing.assert_array_equal(same.update(actions, noisy), want)
        est = narrow.update(actions, noisy)
        np.testing.assert_array_equal(est, obs)
        differs |= not np.array_equal(est, want)
    assert differs, "dither 1 gave the default's estimates at every step"


def test_bad_guided_parameters_are_refused_with_the_names():
    with pytest.raises(ValueError, match="unknown parameter 'alpha'.*copy_weight.*dither"):
        pfmarl.FilterBank(LBF, 1, guided={"alpha": 0.5})
    with pytest.raises(ValueError, match="dither"):
        pfmarl.FilterBank(LBF, 1, guided={"dither": -1})
    with pytest.raises(ValueError, match="whole number"):
        pfmarl.FilterBank(LBF, 1, guided={"propose_early": 1.5})
    with pytest.raises(ValueError, match='variant = "paper" has none'):
        pfmarl.FilterBank(LBF, 1, variant="paper", guided={"dither": 2})
    with pytest.raises(ValueError, match="unknown parameter"):
        pfmarl.vector_env(LBF, 1, guided={"sigma": 1.0})
    with pytest.raises(TypeError, match="dict"):
        pfmarl.FilterBank(LBF, 1, guided="dither")
    with pytest.raises(TypeError, match="number"):
        pfmarl.FilterBank(LBF, 1, guided={"dither": "wide"})
