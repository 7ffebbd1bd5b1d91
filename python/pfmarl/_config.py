"""Shared argument handling: config overrides, seeds and plain checks."""

from __future__ import annotations

import enum
import json
import secrets
from typing import Any, Mapping

import numpy as np


def _plain(value: Any) -> Any:
    """A JSON-ready form of a constructor argument (numpy scalars and arrays,
    tuples, the packages' enums by name)."""
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def overrides_json(config: Mapping[str, Any]) -> str:
    """The constructor overrides as the JSON object the native module reads."""
    return json.dumps({k: _plain(v) for k, v in config.items()})


class Described:
    """What the module's classes share: the env id and what it resolved to."""

    env_id: str
    #: ``"lbf"`` or ``"rware"``.
    family: str
    #: The full constructor config (the package's parameter names).
    config: dict[str, Any]
    n_agents: int
    obs_dim: int
    n_actions: int

    def _describe(self, env_id: str, config: Mapping[str, Any]) -> tuple[str, list, list]:
        """Resolves `env_id` with `config` overrides (refused with a ValueError that
        names what is wrong); returns the overrides' JSON and the observation bounds."""
        from . import _native

        overrides = overrides_json(config)
        family, config_json, n, obs_len, n_actions, low, high = _native.describe(env_id, overrides)
        self.env_id, self.family, self.config = env_id, family, json.loads(config_json)
        self.n_agents, self.obs_dim, self.n_actions = n, obs_len, n_actions
        return overrides, low, high


def random_seed() -> int:
    """A fresh seed for an env reset without one (as the packages draw from entropy)."""
    return secrets.randbits(63)


def check_seed(seed: Any, name: str = "seed") -> int | None:
    """None, or a non-negative int below 2**64."""
    if seed is None:
        return None
    if isinstance(seed, (bool, float)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be an int or None, got {type(seed).__name__}")
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ValueError(f"{name} = {seed} must be in [0, 2**64)")
    return seed


def check_probability(value: float, name: str) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} = {value} must be in [0, 1]")
    return value


def check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def optional_float(value: float | None) -> float | None:
    """``None`` (the core's default) or the value as a float."""
    return None if value is None else float(value)


def mutation_tuple(mutation: Mapping[str, float] | None) -> tuple[float, float, float]:
    """The mutation rates as (step, attribute, redraw); None keeps the defaults."""
    rates = {"step": 0.5, "attribute": 0.2, "redraw": 0.3}
    if mutation is not None:
        unknown = set(mutation) - set(rates)
        if unknown:
            raise ValueError(
                f"unknown mutation rate(s) {sorted(unknown)}: expected step, attribute, redraw"
            )
        rates.update({k: float(v) for k, v in mutation.items()})
    return rates["step"], rates["attribute"], rates["redraw"]


def guided_pairs(guided: Mapping[str, float] | None) -> list[tuple[str, float]]:
    """The guided filter's parameters as (name, value) pairs, in the mapping's order;
    the names are checked by the native module."""
    if guided is None:
        return []
    if not isinstance(guided, Mapping):
        raise TypeError(f"guided must be a dict of parameter names to numbers, got {type(guided).__name__}")
    pairs = []
    for name, value in guided.items():
        if not isinstance(name, str):
            raise TypeError(f"guided: parameter names are strings, got {name!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise TypeError(f"guided: {name} must be a number, got {type(value).__name__}")
        pairs.append((name, float(value)))
    return pairs


def as_actions(actions: Any, shape: tuple[int, ...], n_actions: int) -> np.ndarray:
    """Actions as a C-contiguous int64 array of `shape`, each in 0..n_actions."""
    try:
        arr = np.asarray(actions)
    except Exception as e:  # a ragged list, an object that is no array
        raise ValueError(f"actions must be an integer array of shape {shape}: {e}") from None
    if arr.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {arr.shape}")
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise ValueError(f"actions must be integers, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= n_actions):
        bad = np.argwhere((arr < 0) | (arr >= n_actions))[0]
        raise ValueError(
            f"actions{_index(bad)} = {arr[tuple(bad)]} is not an action: expected 0 to {n_actions - 1}"
        )
    return np.ascontiguousarray(arr, dtype=np.int64)


def as_observations(obs: Any, shape: tuple[int, ...], name: str = "obs") -> np.ndarray:
    """Observations as a C-contiguous float32 array of `shape`, every value finite."""
    arr = np.asarray(obs, dtype=np.float32)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}{_index(bad)} is {arr[tuple(bad)]}; observations must be finite")
    return np.ascontiguousarray(arr)


def _index(at: np.ndarray) -> str:
    """An array index as Python writes it, `[1, 0]` (not numpy's `np.int64(1)` reprs)."""
    return str([int(i) for i in at])


def memory_bytes(max_memory: Any) -> int | None:
    """``max_memory`` as bytes: None (the machine's available memory), an int of
    bytes, or a size string such as ``"8G"`` or ``"512M"``."""
    if max_memory is None:
        return None
    if isinstance(max_memory, str):
        from . import _native

        return int(_native.parse_size(max_memory))
    if isinstance(max_memory, bool) or not isinstance(max_memory, (int, np.integer)) or max_memory < 1:
        raise ValueError(f"max_memory must be a positive number of bytes or a size like '8G', got {max_memory!r}")
    return int(max_memory)
