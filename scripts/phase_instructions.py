#!/usr/bin/env python3
"""Instructions per particle-update, phase by phase, counted by callgrind.

Instruction counts are stable on shared VMs where wall time is not. This runs

    valgrind --tool=callgrind target/release/pfmarl bench --env ID --threads 1 \\
        --filters F --updates N

for N = 10 and N = 30 (`--from S`: S and S + 20) and reads each phase's inclusive count (every phase of a
filter update is a function of its own, kept out of line), so that
instructions per particle-update = (I30 - I10) / (20 x F x J) cancels the
recording of the workload and the filters' start.

    python3 scripts/phase_instructions.py                          # LBF 8x8 reference
    python3 scripts/phase_instructions.py --env rware-tiny-2ag-v2 --json
    python3 scripts/phase_instructions.py --variant guided            # the guided filter

Needs valgrind and the CLI built (`cargo build --release`); about a minute per
workload at J = 4096.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Phase name -> the filter's functions that make it (either branch of the update:
# in place when beta >= 1/2, through the second buffer below).
PHASES = [
    ("motion + inverse observation + logits", ["ParticleFilter<*>::motion_logits"]),
    ("weight blend", ["particle_filter::blend", "particle_filter::accumulate"]),
    ("selection", ["ParticleFilter<*>::select_in_place", "ParticleFilter<*>::select_into_back"]),
    ("compaction", ["ParticleFilter<*>::compact_in_place", "ParticleFilter<*>::gather_into_back"]),
    ("refill (copies + mutation)", ["ParticleFilter<*>::refill_in_place", "ParticleFilter<*>::refill_back_and_swap",
                                    "ParticleFilter<*>::refill_guided_in_place"]),
]
WHOLE = "ParticleFilter<*>::step"


def pattern(name: str) -> re.Pattern:
    """A function name with `<*>` matching any generic argument, as a whole symbol."""
    body = re.escape(name).replace(re.escape("<*>"), r"<[^ ]*?>")
    return re.compile(r"(?:^|:)" + body + r"$")


def inclusive_counts(out_file: pathlib.Path) -> dict[str, int]:
    """Inclusive instruction count of every function callgrind_annotate lists."""
    text = subprocess.run(
        ["callgrind_annotate", "--inclusive=yes", "--threshold=100", str(out_file)],
        check=True, capture_output=True, text=True,
    ).stdout
    # A function's own line ends with its object file in brackets; the lines without
    # it split the same count by the source file of the code inlined into it.
    counts: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"^\s*([\d,]+)\s+(?:\([^)]*\)\s+)?\S+?:(\S.*?) \[[^\]]+\]\s*$", line)
        if m:
            counts[m.group(2)] = counts.get(m.group(2), 0) + int(m.group(1).replace(",", ""))
    return counts


def phase_counts(counts: dict[str, int]) -> dict[str, int]:
    result = {}
    for name, funcs in PHASES + [("update", [WHOLE])]:
        pats = [pattern(f) for f in funcs]
        result[name] = sum(c for sym, c in counts.items() if any(p.search(sym) for p in pats))
    return result


def run(cli: str, env: str, filters: int, particles: int, updates: int, variant: str,
        tmp: pathlib.Path) -> dict[str, int]:
    out = tmp / f"callgrind.{updates}.out"
    subprocess.run(
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", cli, "bench", "--env", env,
         "--threads", "1", "--filters", str(filters), "--particles", str(particles),
         "--updates", str(updates), "--variant", variant, "--json"],
        check=True, capture_output=True, text=True,
    )
    return phase_counts(inclusive_counts(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Foraging-2s-8x8-2p-2f-v3")
    ap.add_argument("--filters", type=int, default=8)
    ap.add_argument("--particles", type=int, default=4096)
    ap.add_argument("--cli", default=str(ROOT / "target" / "release" / "pfmarl"))
    ap.add_argument("--variant", default="paper", choices=["paper", "guided"], help="the filter variant")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--from", dest="start", type=int, default=10,
                    help="count updates START+1..START+20 (default 10; the guided variant proposes on "
                         "every copy in each filter's first 16 updates, so --from 20 gives its steady state)")
    args = ap.parse_args()
    if args.start < 1:
        sys.exit("error: --from must be at least 1")
    for tool in ("valgrind", "callgrind_annotate"):
        if shutil.which(tool) is None:
            sys.exit(f"error: {tool} not found (apt install valgrind)")
    if not pathlib.Path(args.cli).exists():
        sys.exit(f"error: {args.cli} not found; run `cargo build --release` first or pass --cli")
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        i10 = run(args.cli, args.env, args.filters, args.particles, args.start, args.variant, tmp)
        i30 = run(args.cli, args.env, args.filters, args.particles, args.start + 20, args.variant, tmp)
    per = 20 * args.filters * args.particles
    phases = {name: (i30[name] - i10[name]) / per for name, _ in PHASES}
    whole = (i30["update"] - i10["update"]) / per
    if whole <= 0:
        sys.exit("error: no filter updates found in the profile (were the phase functions inlined?)")
    result = {
        "env": args.env,
        "variant": args.variant,
        "filters": args.filters,
        "particles": args.particles,
        "updates_counted": [args.start + 1, args.start + 20],
        "instructions_per_particle_update": whole,
        "phases": phases,
        "unattributed": whole - sum(phases.values()),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.env}: {args.filters} filters x {args.particles} particles, 1 thread, callgrind, "
          f"updates {args.start + 1}-{args.start + 20}\n")
    print("| phase | instructions per particle-update | share |")
    print("|---|---|---|")
    for name, v in phases.items():
        print(f"| {name} | {v:.1f} | {100 * v / whole:.1f}% |")
    print(f"| the update's own (outside the phases) | {result['unattributed']:.1f} | "
          f"{100 * result['unattributed'] / whole:.1f}% |")
    print(f"| whole update | {whole:.1f} | 100% |")


if __name__ == "__main__":
    main()
