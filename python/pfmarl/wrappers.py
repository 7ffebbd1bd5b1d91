"""A pfmarl filter on the real packages' envs."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from . import _native
from ._config import overrides_json
from .bank import FilterBank

_LBF_PARAMS = (
    "players", "min_player_level", "max_player_level", "min_food_level", "max_food_level",
    "field_size", "max_num_food", "sight", "max_episode_steps", "force_coop",
    "normalize_reward", "grid_observation", "observe_agent_levels", "penalty",
)
_RWARE_PARAMS = (
    "shelf_columns", "column_height", "shelf_rows", "n_agents", "msg_bits", "sensor_range",
    "request_queue_size", "max_inactivity_steps", "max_steps", "reward_type", "layout",
    "observation_type", "image_observation_layers", "image_observation_directional",
    "normalised_coordinates",
)


def _lbf_config(env: Any) -> dict[str, Any]:
    """The constructor parameters of an lbforaging ForagingEnv, read off the object."""
    return {
        "players": len(env.players),
        "min_player_level": [int(v) for v in env.min_player_level],
        "max_player_level": [int(v) for v in env.max_player_level],
        "min_food_level": [int(v) for v in env.min_food_level],
        "max_food_level": None if env.max_food_level is None else [int(v) for v in env.max_food_level],
        "field_size": [int(v) for v in env.field.shape],
        "max_num_food": int(env.max_num_food),
        "sight": int(env.sight),
        "max_episode_steps": int(env._max_episode_steps),
        "force_coop": bool(env.force_coop),
        "normalize_reward": bool(env._normalize_reward),
        "grid_observation": bool(env._grid_observation),
        "observe_agent_levels": bool(env._observe_agent_levels),
        "penalty": float(env.penalty),
    }


def _rware_layout(env: Any) -> str:
    """A Warehouse's map as a layout string (x shelf, . highway, g goal)."""
    rows = []
    height, width = env.grid_size
    goals = {tuple(g) for g in env.goals}
    for y in range(height):
        rows.append(
            "".join(
                "g" if (x, y) in goals else ("." if env.highways[y, x] else "x")
                for x in range(width)
            )
        )
    return "\n".join(rows)


def _rware_config(env: Any) -> dict[str, Any]:
    """The constructor parameters of an rware Warehouse, read off the object."""
    obs_type = "FLATTENED" if env.fast_obs else ("DICT" if env.fast_obs is False else "IMAGE")
    if getattr(env, "image_obs", None):
        obs_type = "IMAGE"
    return {
        "shelf_columns": 3,
        "column_height": 8,
        "shelf_rows": 1,
        "n_agents": int(env.n_agents),
        "msg_bits": int(env.msg_bits),
        "sensor_range": int(env.sensor_range),
        "request_queue_size": int(env.request_queue_size),
        "max_inactivity_steps": env.max_inactivity_steps,
        "max_steps": env.max_steps,
        "reward_type": env.reward_type.name,
        "layout": _rware_layout(env),
        "observation_type": obs_type,
        "normalised_coordinates": bool(env.normalised_coordinates),
    }


def mirror(env: gym.Env) -> tuple[str, dict[str, Any]]:
    """The pfmarl env id and config overrides that mirror a package env.

    Prefers the constructor kwargs gymnasium recorded (``env.spec.kwargs``); reads
    the object's attributes for an env built without ``gymnasium.make``.
    """
    inner = env.unwrapped
    module = type(inner).__module__
    if module.startswith("lbforaging"):
        base, names = "Foraging-8x8-2p-1f-v3", _LBF_PARAMS
        config = _lbf_config(inner)
    elif module.startswith("rware"):
        base, names = "rware-tiny-1ag-v2", _RWARE_PARAMS
        config = _rware_config(inner)
    else:
        raise TypeError(
            f"FilteredObservations wraps lbforaging and rware envs; got {type(inner).__name__} "
            f"from {module}"
        )
    spec = getattr(env, "spec", None) or getattr(inner, "spec", None)
    if spec is not None and spec.kwargs and set(spec.kwargs) - {"render_mode"} <= set(names):
        kwargs = {k: v for k, v in spec.kwargs.items() if k != "render_mode"}
        # A layout string overrides the shelf parameters; keep the recorded ones otherwise.
        if module.startswith("rware") and not kwargs.get("layout"):
            kwargs.pop("layout", None)
        config = kwargs
    return base, config


class FilteredObservations(gym.Wrapper):
    """Adds pfmarl's noise model to a package env's observations, runs a pfmarl
    particle filter on the noisy ones, and hands the agents the exact observation
    of the filter's estimate, in the package's own format (a tuple of float32
    arrays, one per agent). ``info["noisy_obs"]`` and ``info["clean_obs"]`` hold
    the noisy and the package's clean observations, ``(n_agents, obs_dim)``.

    The config is read from the wrapped env; one pfmarl cannot mirror (LBF grid
    observations, RWARE image or dict observations, message bits) is refused with
    the reason. Noise streams are keyed by ``seed`` and the episode number.
    """

    def __init__(
        self,
        env: gym.Env,
        *,
        noise_sigma: float = 0.5,
        miss_prob: float = 0.0,
        flip_prob: float = 0.0,
        particles: int = 1024,
        seed: int = 0,
        **filter_config: Any,
    ) -> None:
        super().__init__(env)
        base, config = mirror(env)
        self.pfmarl_config = config
        overrides = overrides_json(config)
        # describe() refuses what pfmarl cannot mirror, with the reason.
        _, _, n, obs_len, _, _, _ = _native.describe(base, overrides)
        self._noise = _native.Noise(base, overrides, float(noise_sigma), float(miss_prob), float(flip_prob), int(seed))
        # The guided filter's likelihood assumes the noise this wrapper adds.
        self._bank = FilterBank(base, 1, particles=particles, seed=seed, noise_sigma=float(noise_sigma),
                                miss_prob=float(miss_prob), **filter_config, **config)
        self._shape = (n, obs_len)
        self._clean = np.zeros(self._shape, dtype=np.float32)
        self._noisy = np.zeros(self._shape, dtype=np.float32)
        self._episode = 0

    def _observe(self, obs: Any) -> None:
        self._clean[:] = np.stack([np.asarray(o, dtype=np.float32) for o in obs])
        self._noise.apply(self._clean, self._noisy)

    def _result(self, filtered: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(filtered[0, i].copy() for i in range(self._shape[0]))

    def _info(self, info: dict) -> dict:
        info = dict(info)
        info["noisy_obs"] = self._noisy.copy()
        info["clean_obs"] = self._clean.copy()
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Resets the package env, then starts the filter from the first noisy observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._noise.restart(self._episode)
        self._episode += 1
        self._observe(obs)
        filtered = self._bank.reset(self._noisy[None])
        return self._result(filtered), self._info(info)

    def step(self, actions: Any):
        """Steps the package env, then updates the filter with the actions and the noisy observation."""
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        self._observe(obs)
        joint = np.asarray(actions, dtype=np.int64).reshape(1, self._shape[0])
        filtered = self._bank.update(joint, self._noisy[None])
        return self._result(filtered), rewards, terminated, truncated, self._info(info)
