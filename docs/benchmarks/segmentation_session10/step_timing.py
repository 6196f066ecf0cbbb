"""Session 10: seconds per training step of the shipped recipe's network on all 43 usiigaci-train images, with 1
and 2 torch threads, interleaved in one command (run at normal priority, so niced jobs get little CPU).

    .venv/bin/python docs/benchmarks/segmentation_session10/step_timing.py [ROUNDS] [STEPS_TIMED]

Each run trains from step 0 and is stopped once STEPS_TIMED steps after the first progress report (step 50,
which absorbs the warm-up) are done; the per-step time is the time between the two reports over their steps.
Writes segmentation_session10_step_timing.json beside this directory. Only usiigaci-train is read.
"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from cellmap.bench.segmentation import load_training_set
from cellmap.segmentation_cnn import CNN_DEFAULTS
from cellmap.training_cnn import fit_network, prepare_pair

HERE = Path(__file__).resolve().parent
rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 2
timed_steps = int(sys.argv[2]) if len(sys.argv) > 2 else 100


class Enough(Exception):
    """Raised from the progress callback once the timed steps are done."""


def seconds_per_step(pairs, threads: int) -> tuple[float, float]:
    """Wall and CPU seconds per step between the step-50 report and STEPS_TIMED steps later."""
    marks = {}

    def progress(done, total, msg=""):
        if done == 50:
            marks["start"] = (time.perf_counter(), time.process_time())
        elif done == 50 + timed_steps:
            marks["end"] = (time.perf_counter(), time.process_time())
            raise Enough

    try:
        fit_network(pairs, settings=CNN_DEFAULTS, seed=0, train_settings={"steps": 2400}, threads=threads,
                    progress=progress)
    except Enough:
        pass
    (w0, c0), (w1, c1) = marks["start"], marks["end"]
    return (w1 - w0) / timed_steps, (c1 - c0) / timed_steps


items = load_training_set(Path("/work/shared/data"))
pairs = [prepare_pair(it["data"], it["truth"], pixel_size_um=0.87, settings=CNN_DEFAULTS) for it in items]
runs = []
for r in range(rounds):
    for threads in (1, 2):
        wall, cpu = seconds_per_step(pairs, threads)
        runs.append(dict(round=r, threads=threads, wall_s_per_step=round(wall, 4), cpu_s_per_step=round(cpu, 4),
                         load=round(os.getloadavg()[0], 2)))
        print(runs[-1], flush=True)
summary = {t: float(np.median([x["wall_s_per_step"] for x in runs if x["threads"] == t])) for t in (1, 2)}
out = dict(timed_steps=timed_steps, n_images=len(pairs), runs=runs, median_wall_s_per_step=summary,
           speedup_2_threads=round(summary[1] / summary[2], 3))
(HERE.parent / "segmentation_session10_step_timing.json").write_text(json.dumps(out, indent=1))
print(json.dumps(out["median_wall_s_per_step"]), "speedup", out["speedup_2_threads"])
