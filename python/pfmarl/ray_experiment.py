"""Run an experiment plan's cells as Ray tasks, then aggregate them.

    python -m pfmarl.ray_experiment --plan PLAN.json --out DIR [--address ADDR]

Without ``--address`` a local Ray starts with ``--num-cpus`` CPUs (2 by default);
with it, the tasks go to that cluster (``auto`` for the one this machine belongs
to). Every task calls :func:`pfmarl.experiment.run_cell` on one unfinished cell,
writing into ``DIR`` (a file system the workers share); cells already finished in
``DIR`` are skipped, so a run that stopped resumes. When all are done the folder is
aggregated as ``pfmarl aggregate DIR`` would, to the same numbers as a one-process
``pfmarl experiment`` run of the plan.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pfmarl.ray_experiment",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("--plan", required=True, help="a plan file (plan.json)")
    parser.add_argument("--out", required=True, help="the experiment folder")
    parser.add_argument(
        "--address", default=None, help="an existing Ray cluster (default: start a local one)"
    )
    parser.add_argument(
        "--num-cpus", type=int, default=2, help="CPUs of the local Ray (default 2)"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="filter-bank threads per task (default 1)"
    )
    args = parser.parse_args(argv)
    if args.threads < 1 or args.num_cpus < 1:
        parser.error("--threads and --num-cpus must be at least 1")
    try:
        import ray
    except ImportError:
        print("error: Ray is not installed (pip install ray)", file=sys.stderr)
        return 2

    from . import experiment

    plan_path = os.path.abspath(args.plan)
    out = os.path.abspath(args.out)
    try:
        todo = experiment.prepare(plan_path, out)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    total = len(experiment.cells(plan_path))
    print(f"ray_experiment: {len(todo)} of {total} cells to run into {out}")

    if args.address is None:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=args.address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=args.threads)(experiment.run_cell)
        pending = {task.remote(plan_path, cell, out, args.threads): cell for cell in todo}
        failed = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            try:
                ray.get(ready[0])
                print(f"  done {cell} ({len(todo) - len(pending)}/{len(todo)})")
            except Exception as e:  # noqa: BLE001 - a task's error is reported, others go on
                failed.append(cell)
                print(f"  failed {cell}: {e}", file=sys.stderr)
    finally:
        ray.shutdown()
    if failed:
        print(f"error: {len(failed)} cells failed; run again to retry them", file=sys.stderr)
        return 1
    print(experiment.aggregate([out]), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
