"""Warm and cold ``cellmap analyze``: wall time of whole command-line runs, start-up included.

Warm: the embedded default map answers (``--no-simulate``, nothing to compute); each repeat is a fresh
``cellmap analyze`` process on a BBBC039 image, as a user runs it. Cold: a flow no map or cache entry has
(0.5 m/s at 10 µm: Re 7.7, beyond the embedded family; an empty cache folder), without ``--no-simulate``: the run must calibrate, and the
benchmark records how soon it says what it must compute and how long that will take, then stops it (the
full 3D calibration is the calibration benchmark's business).

Writes ``analyze_bench.csv`` and ``analyze_bench.png`` here. Run from the project root:
``.venv/bin/python docs/benchmarks/analyze_bench.py [--repeats 7]``
"""

from __future__ import annotations

import argparse
import io
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
IMAGES = ROOT.parent / "shared" / "data" / "bbbc039" / "images"


def _cpu_of_children() -> float:
    usage = os.times()
    return usage.children_user + usage.children_system


def warm_runs(image: Path, repeats: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            cpu0, t0 = _cpu_of_children(), time.perf_counter()
            subprocess.run([sys.executable, "-m", "cellmap.cli", "analyze", str(image), "--no-simulate", "-o",
                            f"{tmp}/out"], cwd=ROOT, check=True, capture_output=True)
            rows.append({"case": "warm", "image": image.name, "repeat": i, "wall_s": time.perf_counter() - t0,
                         "cpu_s": _cpu_of_children() - cpu0, "load_1min": os.getloadavg()[0]})
    return rows


def cold_run(image: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "cellmap.cli", "analyze", str(image), "--velocity-at-height-m-s",
                                 "0.5", "--height-um", "10", "--cache-dir", f"{tmp}/cache", "--workers", "1",
                                 "-o", f"{tmp}/out"], cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                text=True)
        line = ""
        for line in proc.stderr:
            if "calibrating" in line:
                break
        said = time.perf_counter() - t0
        proc.kill()
        proc.wait()
        proc.stderr.close()
    minutes = re.search(r"about (\d+) min", line)
    points = re.search(r"at least (\d+) of (\d+) points", line)
    return {"case": "cold", "image": image.name, "repeat": 0, "wall_s": said, "cpu_s": float("nan"),
            "load_1min": os.getloadavg()[0], "estimate_min": float(minutes.group(1)) if minutes else float("nan"),
            "points": int(points.group(1)) if points else -1, "message": line.strip()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--image", default="A02_s1.tif")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cellmap.core.atomicio import write_bytes_atomic, write_text_atomic

    image = IMAGES / args.image
    rows = warm_runs(image, args.repeats)
    cold = cold_run(image)
    cols = ["case", "image", "repeat", "wall_s", "cpu_s", "load_1min"]
    lines = [",".join(cols)] + [",".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                                for r in rows + [cold]]
    write_text_atomic(HERE / "analyze_bench.csv", "\n".join(lines) + "\n")
    walls = np.array([r["wall_s"] for r in rows])
    cpus = np.array([r["cpu_s"] for r in rows])
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    ax.plot(np.arange(len(walls)), walls, "o-", label="wall time")
    ax.plot(np.arange(len(cpus)), cpus, "s--", label="CPU time (user + system)")
    ax.axhline(3.0, color="C3", lw=1, label="goal: 3 s wall")
    ax.axhline(np.median(walls), color="0.4", lw=0.8, ls=":", label=f"median wall {np.median(walls):.2f} s")
    ax.set_xlabel("repeat (fresh process each)")
    ax.set_ylabel("s")
    ax.set_title(f"warm cellmap analyze on BBBC039 {image.name} (load {np.mean([r['load_1min'] for r in rows]):.1f} "
                 "on 2 cores)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    write_bytes_atomic(HERE / "analyze_bench.png", buf.getvalue())
    print("\n".join(lines))
    print(f"warm median wall {np.median(walls):.3f} s, median CPU {np.median(cpus):.3f} s; cold: said what it "
          f"must compute after {cold['wall_s']:.2f} s: {cold['message']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
