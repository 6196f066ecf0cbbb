"""The README's demo: make the example image, then run ``cellmap analyze`` on it into ``demo-out/``.

Uses the embedded default pair map (3D hemisphere, E = 10 kPa, 0.2 m/s at 10 µm height), so it runs
without waiting for the solver (``--no-simulate``). It writes ``demo-out/example.tif`` (with its ground-truth
labels), then ``demo-out/analysis/``: ``cells.csv`` (ψ and the effective stress per cell), ``overlay.png``,
``overlay.svg`` and ``run.json`` (everything needed to reproduce the run).
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = Path("demo-out")


def main() -> int:
    OUT.mkdir(exist_ok=True)
    image = OUT / "example.tif"
    subprocess.run([sys.executable, str(HERE / "make_example_image.py"), str(image)], check=True)
    command = [sys.executable, "-m", "cellmap.cli", "analyze", str(image), "--flow-angle-deg", "0",
               "--velocity-at-height-m-s", "0.2", "--height-um", "10", "--shape", "hemisphere",
               "--young-pa", "10000", "--rule", "critical", "--no-simulate", "-o", str(OUT / "analysis")]
    print("$ cellmap " + " ".join(command[3:]), flush=True)
    return subprocess.call(command, cwd=Path.cwd(), env=None)


if __name__ == "__main__":
    sys.exit(main())
