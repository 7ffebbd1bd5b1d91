"""A Gymnasium-style vector env over pfmarl's lock-step runner."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector import VectorEnv as _GymVectorEnv

from . import _native
from ._config import (
    as_actions,
    check_positive_int,
    check_probability,
    check_seed,
    memory_bytes,
    Described,
    guided_pairs,
    mutation_tuple,
    optional_float,
)

CONDITIONS = ("oracle", "noisy", "filtered", "rounded")
MASKS = ("env", "observed")


class VectorEnv(Described, _GymVectorEnv):
    """``num_envs`` exact envs of ``env_id`` stepped in lock step in Rust, with
    what the agents see under ``condition``:

    - ``"oracle"``: the clean observation;
    - ``"noisy"``: the clean one through the noise model (Gaussian ``noise_sigma``
      on every entry, ``miss_prob`` per visible entity, ``flip_prob`` per binary
      feature);
    - ``"filtered"``: ``h_j(estimate)``, the exact observation of each env's
      particle-filter estimate, updated from the noisy observations (``variant``
      ``"guided"``, the default, pfmarl's filter with likelihood weights scaled to
      ``noise_sigma``, resampling and guided copies, or ``"paper"``, the paper's
      Algorithm 1 exactly); ``estimate`` picks the estimate (``"map"``, ``"mode"``,
      or ``"views"``: each agent the view of largest pooled weight among the 64
      heaviest particles); ``guided`` sets the guided filter's own parameters by the names
      ``pfmarl sweep --param`` takes, ``_`` or ``-`` alike (``tempering``, ``copy_weight``,
      ``propose``, ``propose_early``, ``propose_burst``, ``rebuild``, ``misfit``,
      ``dither``; docs/filter.md, Variants), in the dict's order over the defaults for
      ``noise_sigma``, e.g. ``guided={"dither": 1}``.
    - ``"rounded"``: the noisy observation rounded and clipped to the valid range.

    Shapes: ``obs`` and ``infos["clean_obs"]`` are float32 ``(num_envs, n_agents,
    obs_dim)``, ``actions`` int ``(num_envs, n_agents)``, ``rewards`` float32
    ``(num_envs, n_agents)``, ``terminations`` / ``truncations`` bool
    ``(num_envs,)``, ``infos["action_mask"]`` bool ``(num_envs, n_agents,
    n_actions)``: the env's valid actions (``mask="env"``, the MARL convention), or
    with ``mask="observed"`` the valid actions each agent's observation under
    ``condition`` shows (LBF: food and grid edges as seen; an edge the agent's view
    cannot show counts as open; RWARE has no invalid actions).

    Ends follow Gymnasium: ``terminations`` marks a terminal state (LBF: all food
    collected), ``truncations`` a limit (the step limit; RWARE's inactivity limit),
    and autoreset is next-step (``metadata["autoreset_mode"]``): the step after an
    env's episode ends resets that env, ignores its actions, and reports reward 0
    and no end. The observation returned with an end is the final one; it is also
    in ``infos["final_obs"]`` (rows of envs that ended, ``infos["_final_obs"]``
    says which).

    The returned arrays are the env's own buffers, overwritten by the next
    ``step``/``reset`` (no copies in the hot path); ``copy=True`` returns copies.
    Results do not depend on ``threads``.

    A run that cannot fit the machine is refused before anything is allocated:
    ``MemoryError`` when the filters would need more than the available memory
    (or ``max_memory``, bytes or a size like ``"8G"``), ``ValueError`` for more than
    4 threads per logical core.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        *,
        condition: str = "filtered",
        noise_sigma: float = 0.5,
        miss_prob: float = 0.0,
        flip_prob: float = 0.0,
        particles: int = 1024,
        alpha: float | None = None,
        beta: float = 0.5,
        estimate: str = "map",
        mutation: dict[str, float] | None = None,
        init: str = "observation",
        seed: int = 0,
        threads: int | None = None,
        copy: bool = False,
        max_memory: int | str | None = None,
        variant: str = "guided",
        mask: str = "env",
        guided: dict[str, float] | None = None,
        **config: Any,
    ) -> None:
        num_envs = check_positive_int(num_envs, "num_envs")
        if condition not in CONDITIONS:
            raise ValueError(f"condition = {condition!r}: expected one of {CONDITIONS}")
        if mask not in MASKS:
            raise ValueError(f"mask = {mask!r}: expected one of {MASKS}")
        seed = check_seed(seed)
        if seed is None:
            raise ValueError("seed must be an int (the seed of the first reset)")
        if threads is not None:
            threads = check_positive_int(threads, "threads")
        noise_sigma = float(noise_sigma)
        if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
            raise ValueError(f"noise_sigma = {noise_sigma} must be a finite number >= 0")
        overrides, low, high = self._describe(env_id, config)
        n, obs_len, n_actions = self.n_agents, self.obs_dim, self.n_actions
        self._native = _native.VectorEnv(
            env_id,
            overrides,
            num_envs,
            condition,
            (noise_sigma, check_probability(miss_prob, "miss_prob"), check_probability(flip_prob, "flip_prob")),
            (check_positive_int(particles, "particles"), optional_float(alpha), float(beta), mutation_tuple(mutation), init),
            estimate,
            seed,
            threads,
            memory_bytes(max_memory),
            variant,
            mask,
            guided_pairs(guided),
        )
        self.condition = condition
        self.mask = mask
        self.num_envs = num_envs
        if condition == "noisy":
            low = np.full(obs_len, -np.inf, dtype=np.float32)
            high = np.full(obs_len, np.inf, dtype=np.float32)
        low = np.broadcast_to(np.asarray(low, dtype=np.float32), (n, obs_len))
        high = np.broadcast_to(np.asarray(high, dtype=np.float32), (n, obs_len))
        self.single_observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.single_action_space = spaces.MultiDiscrete(np.full(n, n_actions))
        self.observation_space = spaces.Box(
            low=np.broadcast_to(low, (num_envs, n, obs_len)),
            high=np.broadcast_to(high, (num_envs, n, obs_len)),
            dtype=np.float32,
        )
        self.action_space = spaces.MultiDiscrete(np.full((num_envs, n), n_actions))
        self.copy = copy
        self._obs = np.zeros((num_envs, n, obs_len), dtype=np.float32)
        self._clean = np.zeros_like(self._obs)
        self._rewards = np.zeros((num_envs, n), dtype=np.float32)
        self._terminated = np.zeros(num_envs, dtype=bool)
        self._truncated = np.zeros(num_envs, dtype=bool)
        self._mask = np.zeros((num_envs, n, n_actions), dtype=bool)
        self._final_obs = np.zeros_like(self._obs)
        self._final_mask = np.zeros(num_envs, dtype=bool)
        self._was_reset = False

    def _buffers(self) -> tuple[np.ndarray, ...]:
        return (self._obs, self._clean, self._rewards, self._terminated, self._truncated, self._mask)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets every env: with ``seed=s``, env i resets with ``s + i`` (the
        package's ``reset(seed=s + i)``) and the noise and filters restart from
        ``s``; with None, the first reset uses the constructor's seed and later
        ones continue each env's generator."""
        seed = check_seed(seed)
        self._native.reset(seed, self._buffers())
        self._was_reset = True
        self._final_mask[:] = False
        return self._out(self._obs), self._infos()

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every env (the GIL is released while Rust steps them)."""
        if not self._was_reset:
            raise RuntimeError("call reset() before step()")
        joint = as_actions(actions, (self.num_envs, self.n_agents), self.n_actions)
        self._native.step(joint, self._buffers())
        np.logical_or(self._terminated, self._truncated, out=self._final_mask)
        if self._final_mask.any():
            self._final_obs[self._final_mask] = self._obs[self._final_mask]
        return (
            self._out(self._obs),
            self._out(self._rewards),
            self._out(self._terminated),
            self._out(self._truncated),
            self._infos(),
        )

    def _out(self, a: np.ndarray) -> np.ndarray:
        return a.copy() if self.copy else a

    def _infos(self) -> dict[str, Any]:
        infos = {"clean_obs": self._out(self._clean), "action_mask": self._out(self._mask)}
        if self._final_mask.any():
            infos["final_obs"] = self._out(self._final_obs)
            infos["_final_obs"] = self._out(self._final_mask)
        return infos

    def states(self) -> list[dict]:
        """The envs' true states (the reference files' state objects)."""
        return json.loads(self._native.states_json())

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release beyond what Python frees."""


def vector_env(env_id: str, num_envs: int, **kwargs: Any) -> VectorEnv:
    """A vector of ``num_envs`` envs of ``env_id``; the keywords are
    :class:`VectorEnv`'s: ``condition="filtered"``, ``noise_sigma=0.5``,
    ``miss_prob=0.0``, ``flip_prob=0.0``, ``particles=1024``, ``alpha`` (``variant="paper"`` only; 0.5),
    ``beta=0.5``, ``estimate="map"``, ``seed=0``, ``threads=None``, ``mutation``,
    ``init``, ``copy``, ``max_memory``, ``variant="guided"``, ``mask="env"``, ``guided``, and the
    package's constructor parameters."""
    return VectorEnv(env_id, num_envs, **kwargs)
