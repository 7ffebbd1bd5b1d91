"""A PettingZoo ``ParallelEnv`` of an exact port (LBF or RWARE)."""

from __future__ import annotations

import functools
import json
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv as _PzParallelEnv

from . import _native
from ._config import Described, as_actions, check_seed, random_seed


class ParallelEnv(Described, _PzParallelEnv):
    """The exact port of ``env_id`` as a PettingZoo ``ParallelEnv``.

    ``reset(seed=s)`` gives exactly what the Python package's ``reset(seed=s)``
    gives, and every ``step`` the package's step: the same observations (float32),
    rewards, and ends. The packages report their step limits as ``done``, so the
    terminations here are the package's ``done`` and truncations are always False
    (``pfmarl.vector_env`` tells the two apart). ``infos[agent]["action_mask"]`` is
    the agent's valid actions (int8, 1 = valid; all ones for RWARE, which has no
    invalid actions), so PettingZoo's samplers respect it.
    """

    metadata = {"name": "pfmarl_parallel_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, env_id: str, **config: Any) -> None:
        overrides, low, high = self._describe(env_id, config)
        n, obs_len, n_actions = self.n_agents, self.obs_dim, self.n_actions
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self.render_mode = None
        low = np.asarray(low, dtype=np.float32)
        high = np.asarray(high, dtype=np.float32)
        self._obs_space = spaces.Box(low=low, high=high, shape=(obs_len,), dtype=np.float32)
        self._act_space = spaces.Discrete(n_actions)
        self._native = _native.Env(env_id, overrides)
        self._obs = np.zeros((n, obs_len), dtype=np.float32)
        self._rewards = np.zeros(n, dtype=np.float32)
        self._mask = np.zeros((n, n_actions), dtype=bool)
        self._reset_once = False

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        """Every agent's space: a float32 Box with the package's bounds."""
        self._index(agent)
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        """Every agent's space: Discrete(6) for LBF, Discrete(5) for RWARE."""
        self._index(agent)
        return self._act_space

    def _index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}") from None

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Starts an episode; ``seed=None`` continues the env's generator (a fresh
        random one on the first reset, as the packages draw from entropy)."""
        seed = check_seed(seed)
        if seed is None and not self._reset_once:
            seed = random_seed()
        self._native.reset(seed, self._obs, self._mask)
        self._reset_once = True
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """One joint step: ``actions`` maps every live agent to its action."""
        if not self.agents:
            raise RuntimeError("the episode is over: call reset() before step()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions has no action for {missing}")
        extra = [a for a in actions if a not in self.possible_agents]
        if extra:
            raise ValueError(f"actions names unknown agents {extra}")
        joint = as_actions(
            [actions[a] for a in self.possible_agents], (len(self.possible_agents),), self._act_space.n
        )
        _, _, done = self._native.step(joint, self._obs, self._rewards, self._mask)
        obs, infos = self._observations(), self._infos()
        rewards = {a: float(self._rewards[i]) for i, a in enumerate(self.agents)}
        terminations = {a: bool(done) for a in self.agents}
        truncations = {a: False for a in self.agents}
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> dict:
        """The full env state (the reference files' state object)."""
        return json.loads(self._native.state_json())

    def _observations(self) -> dict[str, np.ndarray]:
        return {a: self._obs[i].copy() for i, a in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict]:
        return {
            a: {"action_mask": self._mask[i].astype(np.int8)}
            for i, a in enumerate(self.possible_agents)
        }

    def close(self) -> None:
        """Nothing to release."""

    def render(self) -> None:
        """pfmarl does not render."""
        return None


def parallel_env(env_id: str, **config: Any) -> ParallelEnv:
    """The exact port of ``env_id`` as a PettingZoo ``ParallelEnv``.

    ``config`` overrides the package's constructor parameters by name, e.g.
    ``parallel_env("Foraging-8x8-2p-2f-v3", max_episode_steps=20)``.
    """
    return ParallelEnv(env_id, **config)
