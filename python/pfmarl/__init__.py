"""pfmarl: particle-filter state estimation for multi-agent RL.

Exact Rust ports of Level-Based Foraging (``lbforaging==2.0.0``) and the
Multi-Robot Warehouse (``rware==2.0.0``), and the particle filter of "Particle
Filter Guided State Estimation for MARL" as a SIMD filter bank, from Python:

- :func:`env_ids`: every registered env id.
- :func:`parallel_env`: a PettingZoo ``ParallelEnv`` of an exact port.
- :func:`vector_env`: a Gymnasium-style vector env whose observations are the
  clean, noisy, filtered or rounded ones.
- :class:`FilterBank`: the filter bank on numpy arrays.
- :class:`wrappers.FilteredObservations`: a filter on the real packages' envs.
- :func:`run_cell` and :mod:`experiment`: an experiment plan's cells, one at a
  time, for any scheduler (:mod:`ray_experiment` runs them on Ray).

See docs/python.md in the repository for the conventions.
"""

from __future__ import annotations

from . import _isa

_isa.check()

from . import _native  # noqa: E402
from .bank import FilterBank  # noqa: E402
from .pettingzoo_env import ParallelEnv, parallel_env  # noqa: E402
from .vector import VectorEnv, vector_env  # noqa: E402
from . import wrappers  # noqa: E402
from . import experiment  # noqa: E402
from .experiment import run_cell  # noqa: E402

__version__: str = _native.__version__

__all__ = [
    "FilterBank",
    "ParallelEnv",
    "VectorEnv",
    "env_ids",
    "experiment",
    "parallel_env",
    "run_cell",
    "vector_env",
    "wrappers",
]


def env_ids() -> list[str]:
    """Every env id pfmarl accepts: lbforaging's vector-observation ids, then rware's."""
    return list(_native.env_ids())
