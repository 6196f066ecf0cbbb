"""The overlay step of warm `cellmap analyze` on BBBC039 K12_s7, two checkouts against each other (issue 14).

    python docs/benchmarks/overlay_ab.py BASE_CHECKOUT NEW_CHECKOUT [--rounds 3] [--repeats 3]

Each round runs BASE then NEW, each in its own process: one warm-up analyze, then ``--repeats`` analyses whose
``timings.overlay_s`` (wall) and the CPU time of the overlay step (this process plus the forked SVG writer) are
kept. Rounds interleave the two so that the load of a shared machine falls on both. Prints the medians and
their ratio, and writes ``overlay_ab.json`` beside this file.
"""

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

IMAGE = "/work/shared/data/bbbc039/images/K12_s7.tif"
CHILD = r'''
import json, os, resource, sys
root, repeats, image = sys.argv[1], int(sys.argv[2]), sys.argv[3]
sys.path.insert(0, root)
os.chdir(root)
import cellmap.pipeline as pl
assert pl.__file__.startswith(root), pl.__file__
original, cpu = pl._write_overlay, []
def timed(*a, **k):
    s0, c0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    original(*a, **k)
    s1, c1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu.append(s1.ru_utime + s1.ru_stime - s0.ru_utime - s0.ru_stime + c1.ru_utime + c1.ru_stime
               - c0.ru_utime - c0.ru_stime)
pl._write_overlay = timed
wall = [pl.analyze(image, f"/tmp/overlay-ab-{os.getpid()}", no_simulate=True, say=lambda s: None)["timings"]
        ["overlay_s"] for _ in range(repeats + 1)]
print(json.dumps({"wall_s": wall[1:], "cpu_s": cpu[1:]}))
'''


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base")
    parser.add_argument("new")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    runs = {"base": {"wall_s": [], "cpu_s": []}, "new": {"wall_s": [], "cpu_s": []}}
    for _ in range(args.rounds):
        for name in ("base", "new"):
            root = str(Path(getattr(args, name)).resolve())
            out = subprocess.run([sys.executable, "-c", CHILD, root, str(args.repeats), IMAGE], check=True,
                                 capture_output=True, text=True).stdout
            for key, values in json.loads(out.strip().splitlines()[-1]).items():
                runs[name][key] += values
    result = {name: {f"median_{k}": statistics.median(v) for k, v in r.items()} | r for name, r in runs.items()}
    for key in ("wall_s", "cpu_s"):
        result[f"ratio_new_over_base_{key}"] = result["new"][f"median_{key}"] / result["base"][f"median_{key}"]
    Path(__file__).with_name("overlay_ab.json").write_text(json.dumps(result, indent=1) + "\n")
    for key in ("wall_s", "cpu_s"):
        print(f"overlay {key}: base median {result['base'][f'median_{key}']:.3f}, new median "
              f"{result['new'][f'median_{key}']:.3f}, new/base {result[f'ratio_new_over_base_{key}']:.3f}")


if __name__ == "__main__":
    main()
