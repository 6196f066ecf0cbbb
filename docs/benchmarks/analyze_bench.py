"""Warm and cold ``cellmap analyze``: wall time of whole command-line runs, start-up included.

Warm: the embedded default map answers (``--no-simulate``, nothing to compute); each repeat is a fresh
``cellmap analyze`` process on a BBBC039 image, as a user runs it. Cold: a flow no map or cache entry has
(0.5 m/s at 10 µm: Re 7.7, beyond the embedded family; an empty cache folder), without ``--no-simulate``: the run must calibrate, and the
benchmark records how soon it says what it must compute and how long that will take, then stops it (the
full 3D calibration is the calibration benchmark's business).

With ``--baseline CHECKOUT`` (another checkout of cellmap, e.g. ``git worktree add --detach ../base main``) each
warm repeat runs this tree and then the baseline, alternately in the same minutes, so that the load of a
shared machine falls on both; the baseline runs from a folder that links its ``cellmap``, ``core``, ``models``
and ``fsi`` as this venv's editable install lays them out, with this venv's packages.

Writes ``analyze_bench.csv`` and ``analyze_bench.png`` here. Run from the project root:
``.venv/bin/python docs/benchmarks/analyze_bench.py [--repeats 7] [--images K12_s7.tif,A02_s1.tif]
[--baseline ../base]``
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from machine_probe import cpu_model, probe_s

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
IMAGES = ROOT.parent / "shared" / "data" / "bbbc039" / "images"


def _cpu_of_children() -> float:
    usage = os.times()
    return usage.children_user + usage.children_system


#: The stages of ``run.json`` timings kept per warm run (the rest of the wall time is start-up and imports).
STAGES = ("read_s", "segment_measure_s", "pair_data_s", "psi_s", "table_s", "overlay_s", "total_s")


def package_folder(checkout: Path, folder: Path) -> Path:
    """A folder whose ``cellmap`` package is ``checkout``'s, laid out as the editable install maps it
    (``cellmap.core`` = ``core/`` ...): run with it as the current folder, Python imports that code."""
    package = folder / "cellmap"
    package.mkdir(parents=True)
    for entry in (checkout / "cellmap").iterdir():
        if entry.name != "__pycache__":
            (package / entry.name).symlink_to(entry.resolve())
    for sub in ("core", "models", "fsi"):
        (package / sub).symlink_to((checkout / sub).resolve())
    return folder


def warm_runs(image: Path, repeats: int, codes: dict[str, Path]) -> list[dict]:
    """``repeats`` warm analyses of ``image`` by each code (name → folder to run in), alternately, after one
    untimed run of each (it fills the caches: Python's bytecode of cellmap, matplotlib's font list).

    The runs may write bytecode (``PYTHONDONTWRITEBYTECODE`` is dropped from their environment): a user's
    second run finds cellmap compiled, as pip compiles an installed package; without it every run compiles
    cellmap's modules again (about 0.4 s here).
    """
    rows = []
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(-1, repeats):
            for code, cwd in codes.items():
                probe = probe_s()  # the machine's speed this minute (machine_probe.py)
                cpu0, t0 = _cpu_of_children(), time.perf_counter()
                subprocess.run([sys.executable, "-m", "cellmap.cli", "analyze", str(image), "--no-simulate", "-o",
                                f"{tmp}/out-{code}"], cwd=cwd, check=True, capture_output=True, env=env)
                if i < 0:
                    continue
                wall, cpu = time.perf_counter() - t0, _cpu_of_children() - cpu0
                timings = json.loads(Path(f"{tmp}/out-{code}/run.json").read_text(encoding="utf-8"))["timings"]
                rows.append({"case": "warm", "code": code, "image": image.name, "repeat": i, "wall_s": wall,
                             "cpu_s": cpu, "load_1min": os.getloadavg()[0], "probe_s": probe}
                            | {k: float(timings.get(k, float("nan"))) for k in STAGES})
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
    return {"case": "cold", "code": "this", "image": image.name, "repeat": 0, "wall_s": said, "cpu_s": float("nan"),
            "load_1min": os.getloadavg()[0], "estimate_min": float(minutes.group(1)) if minutes else float("nan"),
            "points": int(points.group(1)) if points else -1, "message": line.strip()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--images", default="A02_s1.tif", help="comma-separated BBBC039 image names")
    parser.add_argument("--baseline", type=Path, help="another checkout of cellmap, run alternately with this one")
    parser.add_argument("--no-cold", dest="cold", action="store_false", help="skip the cold run")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cellmap.core.atomicio import write_bytes_atomic, write_text_atomic

    images = [IMAGES / name.strip() for name in args.images.split(",") if name.strip()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        codes = {"this": ROOT}
        if args.baseline is not None:
            codes["baseline"] = package_folder(args.baseline.resolve(), Path(tmp) / "baseline")
        for image in images:
            rows += warm_runs(image, args.repeats, codes)
    cold = [cold_run(images[0])] if args.cold else []
    cols = ["case", "code", "image", "repeat", "wall_s", "cpu_s", "load_1min", "probe_s", *STAGES]
    lines = [",".join(cols)] + [",".join(f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, ""))
                                         for c in cols) for r in rows + cold]
    write_text_atomic(HERE / "analyze_bench.csv", "\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, len(images), figsize=(4.2 * len(images) + 0.5, 3.4), squeeze=False, sharey=True)
    summary = []
    for ax, image in zip(axes[0], images):
        for k, code in enumerate(codes):
            mine = [r for r in rows if r["image"] == image.name and r["code"] == code]
            walls = np.array([r["wall_s"] for r in mine])
            cpus = np.array([r["cpu_s"] for r in mine])
            name = "this branch" if code == "this" else "baseline"
            ax.plot(np.arange(len(walls)), walls, "o-", color=f"C{k}",
                    label=f"{name}: wall, median {np.median(walls):.2f} s")
            ax.plot(np.arange(len(cpus)), cpus, "s:", color=f"C{k}", alpha=0.6,
                    label=f"{name}: CPU, median {np.median(cpus):.2f} s")
            probes = [r["probe_s"] for r in mine]
            summary.append(f"{image.name} {name}: median wall {np.median(walls):.3f} s, median CPU "
                           f"{np.median(cpus):.3f} s over {len(walls)} runs (machine probe median "
                           f"{np.median(probes):.3f} s)")
        if len(codes) > 1:
            ratio = np.median([r["wall_s"] for r in rows if r["image"] == image.name and r["code"] == "this"]) / \
                np.median([r["wall_s"] for r in rows if r["image"] == image.name and r["code"] == "baseline"])
            summary.append(f"{image.name}: this / baseline median wall {ratio:.2f}")
        ax.axhline(3.0, color="C3", lw=1, label="goal: 3 s wall")
        load = np.mean([r["load_1min"] for r in rows if r["image"] == image.name])
        ax.set_title(f"warm analyze, BBBC039 {image.name}\n(mean 1-min load {load:.1f} on 2 cores)", fontsize=9)
        ax.set_xlabel("repeat (fresh process each)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("s")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    write_bytes_atomic(HERE / "analyze_bench.png", buf.getvalue())
    print("\n".join(lines))
    print(cpu_model())
    print("\n".join(summary))
    if cold:
        print(f"cold: said what it must compute after {cold[0]['wall_s']:.2f} s: {cold[0]['message']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
