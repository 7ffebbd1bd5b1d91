"""The particle-filter bank on numpy arrays."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from . import _native
from ._config import (
    as_actions,
    as_observations,
    check_positive_int,
    check_probability,
    check_seed,
    memory_bytes,
    Described,
    guided_pairs,
    mutation_tuple,
    optional_float,
)


class FilterBank(Described):
    """``filters`` independent particle filters of ``env_id`` (the paper's
    Algorithm 1 over SIMD particle batches), updated in parallel in Rust with the
    GIL released. Results are bit-identical whatever ``threads`` is.

    ``reset(obs)`` starts every filter from its first joint noisy observation,
    ``obs`` float32 ``(filters, n_agents, obs_dim)``; ``update(actions, obs)``
    takes the joint actions that led to ``obs`` (int ``(filters, n_agents)``) and
    returns the exact observation of each filter's estimate, float32 ``(filters,
    n_agents, obs_dim)``. That array is the bank's own buffer, overwritten by the
    next update (``copy=True`` returns copies).

    Parameters: ``particles`` J, ``alpha`` (the paper variant's weight memory, 0.5 by
    default; the guided filter has none and refuses one), ``beta`` (the fraction
    kept each update), ``mutation`` (``{"step", "attribute", "redraw"}``
    probabilities), ``init`` (``"observation"`` or ``"prior"``), ``estimate``
    (``"map"``, the highest-weight particle; ``"mode"``, the weighted mode; or
    ``"views"``, each agent the view of largest pooled weight among the 64 heaviest
    particles, more often right than the MAP's at 64 observations per filter and step),
    ``seed``; ``variant`` (``"guided"``, the default: pfmarl's filter, likelihood
    weights accumulated over updates, copies resampled by weight and moved toward the
    observation, its likelihood scaled to ``noise_sigma``, the noise of the
    observations the bank is fed, ``alpha`` not used; or ``"paper"``, the paper's
    Algorithm 1 exactly); ``miss_prob``, the probability that those observations
    report a visible entity as unseen (with misses the guided filter moves copies
    toward the observation at every update, not only where no particle explains
    it; LBF only, as RWARE's observations have no entities to miss); ``guided`` sets the guided filter's own parameters by the names
    ``pfmarl sweep --param`` takes, ``_`` or ``-`` alike (``tempering``, ``copy_weight``,
    ``propose``, ``propose_early``, ``propose_burst``, ``rebuild``, ``misfit``,
    ``dither``; docs/filter.md, Variants), in the dict's order over the defaults for
    ``noise_sigma``, e.g. ``guided={"dither": 1}``. ``config`` overrides the package's constructor parameters.

    A bank that cannot fit is refused here, before anything is allocated:
    ``MemoryError`` when its particles would need more than the machine's available
    memory (or ``max_memory``: bytes, or a size like ``"8G"``), ``ValueError`` for
    more than 4 threads per logical core.
    """

    def __init__(
        self,
        env_id: str,
        filters: int,
        *,
        particles: int = 1024,
        alpha: float | None = None,
        beta: float = 0.5,
        mutation: dict[str, float] | None = None,
        init: str = "observation",
        seed: int = 0,
        threads: int | None = None,
        estimate: str = "map",
        copy: bool = False,
        max_memory: int | str | None = None,
        variant: str = "guided",
        noise_sigma: float = 0.5,
        miss_prob: float = 0.0,
        guided: dict[str, float] | None = None,
        **config: Any,
    ) -> None:
        filters = check_positive_int(filters, "filters")
        particles = check_positive_int(particles, "particles")
        seed = check_seed(seed)
        if seed is None:
            raise ValueError("seed must be an int")
        if threads is not None:
            threads = check_positive_int(threads, "threads")
        overrides, _, _ = self._describe(env_id, config)
        n, obs_len = self.n_agents, self.obs_dim
        self._native = _native.FilterBank(
            env_id,
            overrides,
            filters,
            particles,
            optional_float(alpha),
            float(beta),
            mutation_tuple(mutation),
            init,
            seed,
            threads,
            estimate,
            memory_bytes(max_memory),
            variant,
            float(noise_sigma),
            check_probability(miss_prob, "miss_prob"),
            guided_pairs(guided),
        )
        self.filters = filters
        self.particles = particles
        self.copy = copy
        self._shape = (filters, n, obs_len)
        self._out = np.zeros(self._shape, dtype=np.float32)
        self._ready = False

    def reset(self, obs: Any) -> np.ndarray:
        """Starts every filter from its first joint observation; returns the
        estimates' observations."""
        self._native.reset(as_observations(obs, self._shape))
        self._ready = True
        self._native.estimate_obs(self._out)
        return self._out.copy() if self.copy else self._out

    def update(self, actions: Any, obs: Any) -> np.ndarray:
        """One filter update from the joint actions and the new joint observations."""
        self._require()
        joint = as_actions(actions, (self.filters, self.n_agents), self.n_actions)
        self._native.update(joint, as_observations(obs, self._shape), self._out)
        return self._out.copy() if self.copy else self._out

    def map_states(self) -> list[dict]:
        """Each filter's estimated state: LBF ``positions``, ``levels``, ``food``;
        RWARE ``agents``, ``shelves``, ``request_queue`` (the reference files' form)."""
        self._require()
        return json.loads(self._native.states_json())

    def weights(self) -> np.ndarray:
        """The particles' weights, float32 ``(filters, particles)`` (a copy)."""
        self._require()
        out = np.zeros((self.filters, self.particles), dtype=np.float32)
        self._native.weights(out)
        return out

    def marginals(self) -> dict[str, np.ndarray]:
        """LBF only: per filter, the weighted probability that food stands on each
        cell, ``"food"`` ``(filters, rows, cols)``, and that each agent does,
        ``"agents"`` ``(filters, n_agents, rows, cols)``."""
        self._require()
        if self.family != "lbf":
            raise ValueError("marginals() is defined for LBF filters only")
        rows, cols = self.config["field_size"]
        food = np.zeros((self.filters, rows, cols), dtype=np.float64)
        agents = np.zeros((self.filters, self.n_agents, rows, cols), dtype=np.float64)
        self._native.marginals(food, agents)
        return {"food": food, "agents": agents}

    def _require(self) -> None:
        if not self._ready:
            raise RuntimeError("call reset(obs) before using the bank")
