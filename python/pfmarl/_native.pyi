"""Type stubs of pfmarl's native module (the Rust half; see pfmarl/__init__.py)."""

from typing import Optional

import numpy as np
import numpy.typing as npt

__version__: str

def env_ids() -> list[str]: ...
def compiled_features() -> list[str]: ...
def parse_size(text: str) -> int: ...
def experiment_prepare(plan: str, origin: str, out_dir: str) -> list[str]: ...
def experiment_default_plan() -> str: ...
def experiment_cells(plan: str, origin: str) -> list[str]: ...
def experiment_run_cell(
    plan: str, origin: str, cell_id: str, out_dir: str, threads: int
) -> str: ...
def experiment_aggregate(dirs: list[str], out_dir: str) -> str: ...
def describe(
    env_id: str, overrides: str = "{}"
) -> tuple[str, str, int, int, int, list[float], list[float]]: ...

class Env:
    def __init__(self, env_id: str, overrides: str = "{}") -> None: ...
    def reset(
        self, seed: Optional[int], obs: npt.NDArray[np.float32], mask: npt.NDArray[np.bool_]
    ) -> None: ...
    def step(
        self,
        actions: npt.NDArray[np.int64],
        obs: npt.NDArray[np.float32],
        rewards: npt.NDArray[np.float32],
        mask: npt.NDArray[np.bool_],
    ) -> tuple[bool, bool, bool]: ...
    def state_json(self) -> str: ...

#: (obs, clean, rewards, terminated, truncated, mask) of a vector env.
Buffers = tuple[
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
]

class VectorEnv:
    def __init__(
        self,
        env_id: str,
        overrides: str,
        num_envs: int,
        condition: str,
        noise: tuple[float, float, float],
        filter: tuple[int, Optional[float], float, tuple[float, float, float], str],
        estimate: str,
        seed: int,
        threads: Optional[int],
        max_memory: Optional[int] = None,
        variant: str = "guided",
        mask: str = "env",
        guided: list[tuple[str, float]] = [],
    ) -> None: ...
    def reset(self, seed: Optional[int], bufs: Buffers) -> None: ...
    def step(self, actions: npt.NDArray[np.int64], bufs: Buffers) -> None: ...
    def states_json(self) -> str: ...

class FilterBank:
    def __init__(
        self,
        env_id: str,
        overrides: str,
        filters: int,
        particles: int,
        alpha: Optional[float],
        beta: float,
        mutation: tuple[float, float, float],
        init: str,
        seed: int,
        threads: Optional[int],
        estimate: str,
        max_memory: Optional[int] = None,
        variant: str = "guided",
        noise_sigma: float = 0.5,
        miss_prob: float = 0.0,
        guided: list[tuple[str, float]] = [],
    ) -> None: ...
    def reset(self, obs: npt.NDArray[np.float32]) -> None: ...
    def update(
        self,
        actions: npt.NDArray[np.int64],
        obs: npt.NDArray[np.float32],
        out: npt.NDArray[np.float32],
    ) -> None: ...
    def estimate_obs(self, out: npt.NDArray[np.float32]) -> None: ...
    def weights(self, out: npt.NDArray[np.float32]) -> None: ...
    def states_json(self) -> str: ...
    def marginals(self, food: npt.NDArray[np.float64], agents: npt.NDArray[np.float64]) -> None: ...

class Noise:
    def __init__(
        self,
        env_id: str,
        overrides: str,
        sigma: float,
        miss_prob: float,
        flip_prob: float,
        seed: int,
    ) -> None: ...
    def restart(self, index: int) -> None: ...
    def apply(self, clean: npt.NDArray[np.float32], out: npt.NDArray[np.float32]) -> None: ...
