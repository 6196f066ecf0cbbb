"""How fast this machine is right now: a fixed piece of CPU work, timed, for the rows of the speed benchmarks.

The sessions' machines differ (session 12's ran the same ``cellmap psi`` 1.6 times longer than session 13's) and
one machine's speed drifts by tens of percent within minutes (a shared host). A benchmark that records
:func:`probe_s` beside each of its runs lets a reader tell a slower code from a slower minute, and compare figures
measured on different machines.

    .venv/bin/python docs/benchmarks/machine_probe.py      # prints the CPU model and three probes
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np


def probe_s() -> float:
    """Wall seconds of a fixed single-threaded job: a pure-Python loop (the interpreter, as imports and the
    pipeline's Python are) and a numpy sort of 10⁶ floats (memory), about 0.3 s on session 13's machine."""
    values = np.random.default_rng(0).random(1_000_000)
    start = time.perf_counter()
    total = 0
    for k in range(2_000_000):
        total += k & 7
    np.sort(values)
    return time.perf_counter() - start


def cpu_model() -> str:
    """The CPU's model name and BogoMIPS from /proc/cpuinfo (the processor name elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or "unknown"
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    return f"{fields.get('model name', 'unknown')} (BogoMIPS {fields.get('bogomips', '?')})"


if __name__ == "__main__":
    print(cpu_model())
    print(" ".join(f"{probe_s():.3f}" for _ in range(3)), "s")
