"""Kill calibrations at random moments on a cold JIT cache, then run them again (issue 10, item 1).

Each trial starts from an empty finite-element JIT folder and an empty result cache, as on a new machine: a 2D
``cellmap calibrate --mesh coarsest`` (3 points) is killed after a uniformly random delay with a random signal
(SIGKILL, SIGTERM or SIGINT), then the same command runs again to the end. A trial passes when the rerun exits 0,
its map equals the uninterrupted reference map, and a later run with an empty result cache (which needs every
compiled module) exits 0 and leaves no compile unfinished. The trial also records whether the kill came while a module was being compiled (the moment that
used to poison the cache) and whether the rerun had to redo a compile left by the dead process.

Writes ``kill_bench.csv`` here. Run from the project root:
``.venv/bin/python docs/benchmarks/kill_bench.py [--trials 20] [--max-delay-s 35] [--seed 0]``
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.cache import ResultCache  # noqa: E402
from cellmap.models.pair_map import PairMap  # noqa: E402

SIGNALS = [signal.SIGKILL, signal.SIGTERM, signal.SIGINT]


def calibrate_command(cache: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity",
            "ns/linear/one-way", "--velocity-mean-m-s", "0.05", "--distances-um", "21,30", "--workers", "1",
            "--cache-dir", str(cache), "--no-progress", "--json", "-o", str(out)]


def unfinished_compiles(jit_dir: Path) -> list[Path]:
    return [c for c in jit_dir.glob("*.c") if not c.with_suffix(".c.cached").exists()]


def run_trial(trial: int, delay_s: float, sig: signal.Signals, reference: PairMap) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = os.environ | {"CELLMAP_JIT_DIR": str(tmp / "jit")}
        command = calibrate_command(tmp / "cache", tmp / "map.csv")
        victim = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay_s)
        finished_before_kill = victim.poll() is not None
        victim.send_signal(sig)
        victim.wait()
        mid_compile = bool(unfinished_compiles(tmp / "jit"))
        started = time.perf_counter()
        rerun = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
        row = {"trial": trial, "signal": sig.name, "delay_s": round(delay_s, 2),
               "finished_before_kill": finished_before_kill, "killed_mid_compile": mid_compile,
               "rerun_exit": rerun.returncode, "rerun_wall_s": round(time.perf_counter() - started, 1),
               "rerun_redid_compile": "left unfinished by a killed run" in rerun.stderr,
               "load_1min": round(os.getloadavg()[0], 2)}
        if rerun.returncode == 0:
            got = PairMap.load(tmp / "map.csv")
            row["max_psi_difference"] = float(np.max(np.abs(got.psi["psi_mis"] - reference.psi["psi_mis"])))
            row["from_cache"] = json.loads(rerun.stdout)["from_cache"]
        else:
            row["error"] = rerun.stderr.strip().splitlines()[-1][:200] if rerun.stderr.strip() else ""
        entries = list(ResultCache(tmp / "cache").entries())
        row["cache_entries"] = len(entries)
        # a rerun served from the cache may not need the module the kill left unfinished; a later run with
        # an empty result cache needs every module, so any poisoned one would fail it
        later = subprocess.run(calibrate_command(tmp / "cache-later", tmp / "later.csv"), cwd=ROOT, env=env,
                               capture_output=True, text=True)
        row["later_run_exit"] = later.returncode
        row["unfinished_after"] = len(unfinished_compiles(tmp / "jit"))
        row["passed"] = (rerun.returncode == 0 and row.get("max_psi_difference", 1.0) < 1e-9
                         and later.returncode == 0 and row["unfinished_after"] == 0)
        return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--max-delay-s", type=float, default=35.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "kill_bench.csv")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    # a shell's background job starts with SIGINT ignored, and children inherit that; a handler is reset to
    # the default on exec, so the runs under test take Ctrl-C as a user's terminal gives it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with tempfile.TemporaryDirectory() as tmp:
        env = os.environ | {"CELLMAP_JIT_DIR": str(Path(tmp) / "jit")}
        subprocess.run(calibrate_command(Path(tmp) / "cache", Path(tmp) / "ref.csv"), cwd=ROOT, env=env,
                       check=True, capture_output=True)
        reference = PairMap.load(Path(tmp) / "ref.csv")
    rows = []
    for trial in range(args.trials):
        row = run_trial(trial, rng.uniform(0.5, args.max_delay_s), rng.choice(SIGNALS), reference)
        rows.append(row)
        print(json.dumps(row), flush=True)
        fields = sorted({k for r in rows for k in r})
        tmp_out = args.out.with_suffix(".csv.tmp")
        with tmp_out.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp_out, args.out)
    failed = [r for r in rows if not r["passed"]]
    print(f"{len(rows)} kills ({sum(r['killed_mid_compile'] for r in rows)} mid-compile), "
          f"{sum(r['rerun_redid_compile'] for r in rows)} reruns redid a dead compile, {len(failed)} failed reruns")


if __name__ == "__main__":
    main()
