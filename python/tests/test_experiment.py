"""Experiment cells from Python: run one by one, or as Ray tasks, both aggregate to
the same numbers; bad plans and cells are refused with clear errors."""

from __future__ import annotations

import json
import os

import pytest

import pfmarl
from pfmarl import experiment


def small_plan() -> dict:
    return experiment.plan(
        envs=["Foraging-2s-8x8-2p-2f-v3", "rware-tiny-2ag-v2"],
        conditions=["oracle", "filtered"],
        seeds=2,
        steps=2048,
        rware_steps=1024,
        envs_per_run=4,
        eval_episodes=4,
        filter={"particles": 64},
    )


def numbers(folder: str) -> dict:
    """experiment.json without its timing (wall time differs between runs)."""
    with open(os.path.join(folder, "experiment.json"), encoding="utf-8") as f:
        doc = json.load(f)
    assert len(doc.pop("timing")) == 8
    return doc


def test_cells_run_one_by_one_aggregate_and_resume(tmp_path):
    plan = small_plan()
    ids = experiment.cells(plan)
    assert len(ids) == 8 and ids[0] == "Foraging-2s-8x8-2p-2f-v3.oracle.s0"
    out = tmp_path / "one"
    assert experiment.prepare(plan, out) == ids
    record = pfmarl.run_cell(plan, ids[0], out)
    with open(record, encoding="utf-8") as f:
        cell = json.load(f)
    assert cell["id"] == ids[0] and len(cell["eval_returns"]) == 4
    assert cell["config"]["train"]["seed"] == 0
    # Finished cells are not handed out again.
    assert experiment.prepare(out / "plan.json", out) == ids[1:]
    with pytest.raises(ValueError, match="cells are not finished"):
        experiment.aggregate([out])
    for cell_id in ids[1:]:
        experiment.run_cell(out / "plan.json", cell_id, out, threads=2)
    md = experiment.aggregate([out])
    assert md.startswith("| env | condition | mean final return |")
    assert numbers(str(out))["rows"][0]["cells"] == ids[:2]


def test_a_different_plan_bad_fields_and_unknown_cells_are_refused(tmp_path):
    plan = small_plan()
    experiment.prepare(plan, tmp_path)
    with pytest.raises(ValueError, match="holds another experiment: its plan has seeds = 2, this one 3"):
        experiment.prepare({**plan, "seeds": 3}, tmp_path)
    with pytest.raises(ValueError, match="has no cell 'nope'"):
        experiment.run_cell(plan, "nope", tmp_path)
    with pytest.raises(ValueError, match="unknown plan field 'seedz'"):
        experiment.plan(seedz=3)
    with pytest.raises(ValueError, match="CartPole"):
        experiment.cells({**plan, "envs": ["CartPole-v1"]})
    with pytest.raises(ValueError, match="threads"):
        experiment.run_cell(plan, "x", tmp_path, threads=0)


def test_ray_tasks_aggregate_to_the_numbers_of_one_process(tmp_path):
    pytest.importorskip("ray")
    from pfmarl import ray_experiment

    plan = small_plan()
    one = tmp_path / "one"
    for cell_id in experiment.prepare(plan, one):
        experiment.run_cell(plan, cell_id, one)
    experiment.aggregate([one])
    plan_file = one / "plan.json"
    ray_out = tmp_path / "ray"
    assert ray_experiment.main(["--plan", str(plan_file), "--out", str(ray_out), "--num-cpus", "2"]) == 0
    assert numbers(str(ray_out)) == numbers(str(one))
