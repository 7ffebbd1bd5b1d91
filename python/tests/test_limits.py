"""Requests that cannot fit the machine are refused at once, and memory stays flat
under load."""

import os
import time

import numpy as np
import pytest

import pfmarl

LBF = "Foraging-2s-8x8-2p-2f-v3"


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: pfmarl.FilterBank(LBF, 64, particles=1_000_000_000),
         "64 filters x 1000000000 particles need about"),
        (lambda: pfmarl.FilterBank(LBF, 100_000_000, particles=4096),
         "100000000 filters x 4096 particles need about"),
        (lambda: pfmarl.vector_env(LBF, 200, particles=100_000_000),
         "200 filters x 100000000 particles need about"),
        (lambda: pfmarl.FilterBank(LBF, 64, particles=4096, max_memory="1M"),
         r"the memory limit is 1.0 MB \(--max-memory\)"),
    ],
)
def test_memory_that_does_not_fit_is_a_memory_error_before_any_allocation(make, message):
    before, t0 = rss_bytes(), time.perf_counter()
    with pytest.raises(MemoryError, match=message):
        make()
    assert time.perf_counter() - t0 < 1.0
    assert rss_bytes() - before < 50 * 2**20


def test_absurd_thread_counts_are_refused():
    for make in (
        lambda: pfmarl.FilterBank(LBF, 4, threads=100_000),
        lambda: pfmarl.vector_env(LBF, 4, threads=100_000),
    ):
        with pytest.raises(ValueError, match="100000 threads is more than 4x this machine's"):
            make()
    with pytest.raises(ValueError, match="memory size"):
        pfmarl.FilterBank(LBF, 4, max_memory="lots")
    # Enough memory by the override: the bank is made.
    pfmarl.FilterBank(LBF, 4, particles=64, max_memory=2**30).reset(np.zeros((4, 2, 12)))


def test_memory_stays_flat_over_many_episodes_through_the_vector_env():
    venv = pfmarl.vector_env(LBF, 16, condition="filtered", particles=512, seed=1, max_episode_steps=5)
    venv.reset(seed=1)
    actions = np.zeros((16, 2), np.int64)
    episodes = 0
    warm = None
    for step in range(3000):
        _, _, term, trunc, _ = venv.step(actions)
        episodes += int((term | trunc).sum())
        if step == 300:
            warm = rss_bytes()
    end = rss_bytes()
    assert episodes >= 16 * 450
    assert end - warm < 2 * 2**20, f"resident memory grew from {warm} to {end} over {episodes} episodes"
