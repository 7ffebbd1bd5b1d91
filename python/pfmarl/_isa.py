"""The CPU check that runs before the native module loads.

The native module is compiled for x86-64-v3 (AVX2, FMA, BMI1/2, ...): the SIMD
width of its kernels is fixed at compile time. Loading it on a CPU without those
instructions would crash the interpreter with SIGILL at the first kernel, so
``import pfmarl`` reads the CPU's flags first and raises an ``ImportError`` that
names what is missing. The native module checks again as it initialises (the
only check on systems without ``/proc/cpuinfo``).
"""

from __future__ import annotations

import os
import platform

#: The features of the x86-64-v3 build, in the native module's (Rust's) names,
#: with the name ``/proc/cpuinfo`` uses for each.
CHECKED = {
    "sse3": "pni",
    "ssse3": "ssse3",
    "sse4.1": "sse4_1",
    "sse4.2": "sse4_2",
    "popcnt": "popcnt",
    "avx": "avx",
    "avx2": "avx2",
    "fma": "fma",
    "bmi1": "bmi1",
    "bmi2": "bmi2",
    "lzcnt": "abm",
    "movbe": "movbe",
    "f16c": "f16c",
}


def cpu_flags() -> set[str] | None:
    """The flags of the first CPU in ``/proc/cpuinfo``, or None where there is none."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        return None
    return None


def missing(flags: set[str] | None = None) -> list[str]:
    """The build's features this CPU lacks (empty when unknown or none)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return []
    flags = cpu_flags() if flags is None else flags
    if flags is None:
        return []
    return [rust for rust, linux in CHECKED.items() if linux not in flags]


def check() -> None:
    """Raise ImportError if this CPU lacks an instruction the build uses.

    ``PFMARL_SKIP_CPU_CHECK=1`` skips the flag test (for a module built for an
    older ``target-cpu``); the native module's own check still runs.
    """
    if os.environ.get("PFMARL_SKIP_CPU_CHECK") == "1":
        return
    lacking = missing()
    if lacking:
        raise ImportError(
            "pfmarl's native module uses CPU instructions this machine lacks ("
            + ", ".join(lacking)
            + "); rebuild it for this CPU: "
            'RUSTFLAGS="-C target-cpu=native" pip install ./python '
            "(set PFMARL_SKIP_CPU_CHECK=1 for a build made that way)"
        )
