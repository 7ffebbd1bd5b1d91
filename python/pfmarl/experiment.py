"""Experiments as plans of independent cells, from Python.

A plan (the ``plan.json`` that ``pfmarl experiment`` writes, or a dict of the same
fields) expands into cells with stable ids; a cell is one PPO training run and its
evaluations, and depends on nothing but the plan and its id. Any scheduler can run
the cells in any order, in any number of processes or machines sharing the output
folder (or with folders of their own), and :func:`aggregate` merges the results into
the same numbers as one ``pfmarl experiment`` run. :mod:`pfmarl.ray_experiment` runs
them as Ray tasks.

See docs/experiments.md in the repository for the plan's fields and the files.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping, Optional, Sequence, Union

from . import _native

#: A plan: a path to a plan file, or the plan's fields as a mapping.
PlanLike = Union[str, "os.PathLike[str]", Mapping[str, Any]]

__all__ = ["PlanLike", "aggregate", "cells", "plan", "prepare", "run_cell"]


def plan(**fields: Any) -> dict[str, Any]:
    """A plan with pfmarl's defaults (those of ``pfmarl experiment``), ``fields`` laid
    over them; a mapping value (``noise``, ``filter``, ``ppo``) updates the default
    mapping instead of replacing it. ``plan(envs=["rware-tiny-2ag-v2"], seeds=5,
    filter={"particles": 256})``. Checked when it is used."""
    base: dict[str, Any] = json.loads(_native.experiment_default_plan())
    for key, value in fields.items():
        if key not in base:
            raise ValueError(f"unknown plan field {key!r}: expected one of {', '.join(base)}")
        if isinstance(value, Mapping) and isinstance(base[key], dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return base


def _plan_text(plan: PlanLike) -> tuple[str, str]:
    """The plan's JSON text and what to call it in errors."""
    if isinstance(plan, Mapping):
        return json.dumps(plan), "<plan given as a mapping>"
    if isinstance(plan, (str, os.PathLike)):
        path = os.fspath(plan)
        with open(path, encoding="utf-8") as f:
            return f.read(), path
    raise TypeError(f"plan must be a path or a mapping, not {type(plan).__name__}")


def cells(plan: PlanLike) -> list[str]:
    """Every cell id of ``plan``, in its order (env, point, condition, seed)."""
    return list(_native.experiment_cells(*_plan_text(plan)))


def prepare(plan: PlanLike, out_dir: Union[str, "os.PathLike[str]"]) -> list[str]:
    """Make ``out_dir`` the folder of ``plan`` and return its unfinished cell ids.

    Writes ``out_dir/plan.json``, or checks that the one there is the same plan
    (``ValueError`` naming the first field that differs otherwise), so that finished
    cells are reused.
    """
    text, origin = _plan_text(plan)
    return list(_native.experiment_prepare(text, origin, os.fspath(out_dir)))


def run_cell(
    plan: PlanLike,
    cell_id: str,
    out_dir: Union[str, "os.PathLike[str]"],
    threads: int = 1,
) -> str:
    """Train and evaluate one cell into ``out_dir/cells/<cell_id>/``.

    The folder appears whole or not at all (written under a temporary name, synced,
    renamed), so a killed task leaves nothing a later run mistakes for a result.
    ``threads`` is the filter bank's thread count (results do not depend on it). The
    GIL is released while the cell runs. Returns the path of the cell's ``cell.json``.
    """
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    text, origin = _plan_text(plan)
    return str(
        _native.experiment_run_cell(text, origin, str(cell_id), os.fspath(out_dir), threads)
    )


def aggregate(
    dirs: Sequence[Union[str, "os.PathLike[str]"]],
    out_dir: Optional[Union[str, "os.PathLike[str]"]] = None,
) -> str:
    """Merge the finished cells of ``dirs`` (folders of one plan) into ``out_dir``.

    Writes ``experiment.md``, ``experiment.json``, ``cells.csv``, ``episodes.csv`` and
    the curve plots, as ``pfmarl aggregate`` does; ``out_dir`` defaults to the first
    folder. Raises ``ValueError`` when a cell of the plan is missing or two folders
    disagree. Returns the Markdown table.
    """
    if isinstance(dirs, (str, os.PathLike)):
        dirs = [dirs]
    paths = [os.fspath(d) for d in dirs]
    if not paths:
        raise ValueError("aggregate needs at least one experiment folder")
    out = paths[0] if out_dir is None else os.fspath(out_dir)
    return str(_native.experiment_aggregate(paths, out))
