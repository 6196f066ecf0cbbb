"""Session 13: `--members 1` against the code before `--members` existed (commit 82494ed's training_cnn.py):
the same ONNX bytes, settings and record on three tiny recipes (plain, contact map, touching weight and gap).

    OMP_NUM_THREADS=1 .venv/bin/python docs/benchmarks/segmentation_session13/n1_identity.py
"""
import hashlib
import importlib.util
import subprocess
import tempfile
from pathlib import Path

from cellmap import training_cnn as new
from cellmap.segmentation_synthetic import phase_scene

with tempfile.TemporaryDirectory() as folder:
    old_path = Path(folder) / "old_training_cnn.py"
    old_path.write_text(subprocess.run(["git", "show", "82494ed:cellmap/training_cnn.py"], capture_output=True,
                                       text=True, check=True).stdout)
    spec = importlib.util.spec_from_file_location("old_training_cnn", old_path)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
TINY = {"steps": 30, "batch_size": 2, "crop_px": 64, "base_channels": 4}
scenes = [phase_scene(shape=(200, 200), pixel_size_um=0.87, n_cells=7, seed=k) for k in (1, 2)]
args = ([s.image for s in scenes], [s.labels for s in scenes])
for extra in ({}, {"contact_weight": 5, "contact_reach_um": 3.0}, {"boundary_weight": 10, "touching_gap": 1}):
    a = old.train_network(*args, pixel_size_um=0.87, seed=0, train_settings={**TINY, **extra}, threads=1)
    b = new.train_network(*args, pixel_size_um=0.87, seed=0, train_settings={**TINY, **extra}, threads=1, members=1)
    same_record = ({k: v for k, v in a.metadata.items() if k != "fit_seconds"}
                   == {k: v for k, v in b.metadata.items() if k != "fit_seconds"})
    print(extra or "plain", hashlib.sha256(a.onnx).hexdigest()[:16], hashlib.sha256(b.onnx).hexdigest()[:16],
          "bytes equal", a.onnx == b.onnx, "settings equal", a.settings == b.settings, "record equal", same_record)
